"""The synthetic generator writes correct BOP data: ground truth checked against rendered depth."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dclpose.core.bop.models import load_model, read_models_info
from dclpose.core.bop.scene import BopScene, BopSplit
from dclpose.core.camera import backproject_depth
from dclpose.core.mesh import sample_surface
from dclpose.synth.cli import generate
from dclpose.synth.cli import main as synth_main
from dclpose.synth.objects import DEMO_OBJECTS
from dclpose.synth.scenes import SceneConfig

CFG = replace(
    SceneConfig(), width=320, height=240, frames_per_scene=2, objects_per_scene=(8, 8), distractors_per_scene=(2, 2)
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    summary = generate(root, "test", 1, CFG, seed=7, workers=1, progress=False)
    assert summary["frames_rendered"] == 2
    return root


def test_demo_object_set_is_real_sized_with_declared_symmetries(dataset):
    infos = read_models_info(dataset / "models" / "models_info.json")
    assert sorted(infos) == [o.obj_id for o in DEMO_OBJECTS] and len(infos) == 8
    for info in infos.values():
        assert 0.05 <= info.size_m.max() <= 0.25
        assert info.diameter_m >= info.size_m.max()
    assert any(len(i.symmetries_continuous) for i in infos.values())
    assert any(len(i.symmetries_discrete) and not len(i.symmetries_continuous) for i in infos.values())
    assert sum(not i.is_symmetric for i in infos.values()) >= 4


def _turn(axis: int, quarter_turns: int) -> np.ndarray:
    a = quarter_turns * np.pi / 2
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = np.cos(a)
    R[i, j], R[j, i] = -np.sin(a), np.sin(a)
    return R


def test_declared_symmetries_are_the_turns_that_keep_the_surface(dataset):
    """Each declared discrete symmetry keeps the sampled surface within 3 % of the diameter, and no
    quarter or half turn about a model axis does so for an object declared without symmetry."""
    infos = read_models_info(dataset / "models" / "models_info.json")
    rng = np.random.default_rng(0)
    for oid, info in infos.items():
        model = load_model(dataset / "models", oid)
        pts = sample_surface(model.vertices, model.faces, 20000, rng)[0]
        tree = cKDTree(pts)
        bound = 0.03 * info.diameter_m
        for T in info.symmetries_discrete:
            dev = tree.query(pts @ T[:3, :3].T + T[:3, 3])[0].max()
            assert dev < bound, f"object {oid}: declared symmetry moves the surface by {dev * 1000:.1f} mm"
        if not info.is_symmetric:
            for axis in range(3):
                for k in (1, 2):
                    dev = tree.query(pts @ _turn(axis, k).T)[0].max()
                    assert dev > bound, f"object {oid} is near-symmetric ({dev * 1000:.1f} mm) but declares none"


def test_ground_truth_matches_rendered_depth_within_1mm(dataset):
    """Back-project each object's visible depth; its mean distance to the GT-posed model <= 1 mm."""
    scene = BopScene(dataset / "test" / "000000")
    rng = np.random.default_rng(0)
    surface = {}
    checked = set()
    for im_id in scene.im_ids():
        cam = scene.camera(im_id)
        depth_m = scene.depth_m(im_id)
        for gt_idx, (gt, info) in enumerate(zip(scene.gt(im_id), scene.gt_info(im_id))):
            visib = scene.mask_visib(im_id, gt_idx)
            assert not (visib & ~scene.mask(im_id, gt_idx)).any()
            assert 0.0 <= info.visib_fract <= 1.0
            if info.px_count_visib < 50:
                continue
            if gt.obj_id not in surface:
                mesh = load_model(dataset / "models", gt.obj_id)
                pts, _ = sample_surface(mesh.vertices, mesh.faces, 400_000, rng)
                surface[gt.obj_id] = pts
            points_cam, _ = backproject_depth(depth_m, cam.K, visib)
            posed = surface[gt.obj_id] @ gt.R.T + gt.t_m
            dist, _ = cKDTree(posed).query(points_cam)
            assert dist.mean() <= 1e-3, (gt.obj_id, dist.mean())
            checked.add(gt.obj_id)
    assert len(checked) >= 6  # most objects are visible in at least one of the two views


def test_split_reads_back_with_the_bop_reader(dataset):
    targets = list(BopSplit(dataset, "test").targets())
    assert len(targets) == 2 * 8
    assert {t.obj_id for t in targets} == {o.obj_id for o in DEMO_OBJECTS}
    scene = BopScene(dataset / "test" / "000000")
    cam = scene.camera(0)
    assert cam.depth_scale_mm == pytest.approx(0.1)
    assert scene.rgb(0).shape == (240, 320, 3)


def test_rerun_skips_complete_scenes_and_is_deterministic(dataset, tmp_path):
    again = generate(dataset, "test", 1, CFG, seed=7, workers=1, progress=False)
    assert again["scenes_rendered"] == 0 and again["scenes_skipped"] == 1
    fresh = generate(tmp_path, "test", 1, CFG, seed=7, workers=1, progress=False)
    assert fresh["scenes_rendered"] == 1
    a, b = BopScene(dataset / "test" / "000000"), BopScene(tmp_path / "test" / "000000")
    np.testing.assert_array_equal(a.depth_m(1), b.depth_m(1))
    np.testing.assert_allclose(a.gt(1)[0].t_m, b.gt(1)[0].t_m)


def test_train_and_test_splits_come_from_different_scenes(tmp_path):
    cfg = replace(CFG, frames_per_scene=1, objects_per_scene=(3, 3))
    generate(tmp_path, "train", 1, cfg, seed=0, workers=1, progress=False)
    generate(tmp_path, "test", 1, cfg, seed=0, workers=1, progress=False)
    tr, te = BopScene(tmp_path / "train" / "000000"), BopScene(tmp_path / "test" / "000000")
    assert not np.allclose(tr.gt(0)[0].t_m, te.gt(0)[0].t_m)


def test_cli_with_noise_and_two_workers(tmp_path, capsys):
    synth_main(
        [
            "--out",
            str(tmp_path),
            "--split",
            "train",
            "--scenes",
            "2",
            "--frames-per-scene",
            "1",
            "--width",
            "96",
            "--height",
            "72",
            "--depth-noise",
            "--color-jitter",
            "0.2",
            "--objects",
            "1",
            "5",
            "7",
            "--objects-per-scene",
            "2",
            "3",
            "--workers",
            "2",
        ]
    )
    assert '"scenes_rendered": 2' in capsys.readouterr().out
    split = BopSplit(tmp_path, "train")
    assert {t.obj_id for t in split.targets()} <= {1, 5, 7}
