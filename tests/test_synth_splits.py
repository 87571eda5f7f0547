"""The realistic test splits: segmenter-like masks, sensor depth and varied cameras (tiny renders)."""

import json
from dataclasses import replace

import numpy as np
import pybullet as p
import pybullet_data
import pytest
from scipy.spatial import cKDTree

from dclpose.core.bop.models import load_model
from dclpose.core.bop.scene import BopScene, BopSplit
from dclpose.core.camera import backproject_depth
from dclpose.core.imageio import read_mask
from dclpose.core.mesh import sample_surface
from dclpose.synth.cli import generate
from dclpose.synth.cli import main as synth_main
from dclpose.synth.masks import MaskNoise, bleed_fraction
from dclpose.synth.noise import DepthNoise
from dclpose.synth.render import Light, PinholeCamera, look_at, render
from dclpose.synth.scenes import CameraVariety, SceneConfig

SMALL = replace(
    SceneConfig(),
    width=160,
    height=120,
    frames_per_scene=2,
    objects_per_scene=(6, 6),
    distractors_per_scene=(2, 2),
    distance_m=(0.4, 0.6),
)
VARIETY = CameraVariety(resolutions=((160, 120), (224, 126)), distance_m=(0.3, 0.7))


# ----------------------------------------------------------------------------- principal point
@pytest.fixture(scope="module")
def plane_client():
    c = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
    p.loadURDF("plane.urdf", physicsClientId=c)
    yield c
    p.disconnect(c)


@pytest.mark.parametrize(
    "W, H, fov, shift", [(160, 120, 60.0, (9, -5)), (224, 126, 45.0, (-11, 6)), (97, 131, 68.0, (4, 7))]
)
def test_off_centre_principal_point_matches_the_rendered_plane(plane_client, W, H, fov, shift):
    eye = np.array([0.5, 0.3, 0.6])
    R, _ = look_at(eye, [0.0, 0.0, 0.0])
    roll = 0.7
    R = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]]) @ R
    cam = PinholeCamera(W, H, fov, R, -R @ eye, pp_shift_px=shift)
    rgb, depth_m, seg = render(cam, Light(shadow=False), plane_client)
    assert rgb.shape == (H, W, 3) and depth_m.shape == seg.shape == (H, W)
    K = cam.K
    assert K[0, 2] == W / 2 + shift[0] and K[1, 2] == H / 2 - 1 + shift[1]
    v, u = np.mgrid[0:H, 0:W]

    def err(K):
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1) @ R
        hit = depth_m > 0
        return np.abs(depth_m - (-eye[2] / rays[..., 2]))[hit]

    e = err(K)
    assert e.mean() < 2e-5 and e.max() < 5e-4
    centred = K.copy()
    centred[0, 2], centred[1, 2] = W / 2, H / 2 - 1
    assert err(centred).mean() > 10 * e.mean()  # the shift is real, not absorbed somewhere


# ----------------------------------------------------------------------------- mask noise
@pytest.fixture(scope="module")
def mask_split(tmp_path_factory):
    root = tmp_path_factory.mktemp("masks")
    cfg = replace(SMALL, mask_noise=MaskNoise.segmenter())
    summary = generate(root, "test_masks", 1, cfg, seed=3, workers=1, progress=False)
    clean = tmp_path_factory.mktemp("clean")
    generate(clean, "test_masks", 1, SMALL, seed=3, workers=1, progress=False)
    return root, clean, summary


def _masks(scene: BopScene, im_id: int, gt_idx: int):
    name = f"{im_id:06d}_{gt_idx:06d}.png"
    return scene.mask_visib(im_id, gt_idx), read_mask(scene.dir / "mask_visib_gt" / name), scene.mask(im_id, gt_idx)


def test_mask_visib_holds_segmenter_masks_and_mask_visib_gt_the_exact_ones(mask_split):
    root, clean, _ = mask_split
    scene, ref = BopScene(root / "test_masks" / "000000"), BopScene(clean / "test_masks" / "000000")
    assert sorted(p.name for p in (scene.dir / "mask_visib").iterdir()) == sorted(
        p.name for p in (scene.dir / "mask_visib_gt").iterdir()
    )
    n_visible = n_changed = 0
    for im_id in scene.im_ids():
        depth = scene.depth_m(im_id)
        np.testing.assert_array_equal(scene.rgb(im_id), ref.rgb(im_id))  # frames do not depend on mask noise
        np.testing.assert_array_equal(depth, ref.depth_m(im_id))
        for gt_idx, info in enumerate(scene.gt_info(im_id)):
            given, true, full = _masks(scene, im_id, gt_idx)
            np.testing.assert_array_equal(true, ref.mask_visib(im_id, gt_idx))
            np.testing.assert_array_equal(full, ref.mask(im_id, gt_idx))  # mask/ stays the silhouette
            assert not (true & ~full).any()
            # ground truth from the TRUE masks
            assert info.px_count_visib == true.sum()
            ys, xs = np.nonzero(true)
            if len(xs):
                assert list(info.bbox_visib_xywh) == [xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1]
                n_visible += 1
                n_changed += not np.array_equal(given, true)
                assert given.any()  # a visible object always keeps a mask
                assert not (given & ~true & (depth == 0)).any()  # bleeds only onto pixels with depth
            else:
                assert not given.any()
    assert n_visible >= 6 and n_changed >= 0.6 * n_visible
    assert scene.gt_info(0) == ref.gt_info(0)


def test_bleed_fraction_is_recorded_and_plausible(mask_split):
    root, _, summary = mask_split
    gen = json.loads((root / "test_masks" / "generation.json").read_text())
    stats = gen["stats"]["mask_noise"]["all_visible"]
    assert summary["mask_noise"]["all_visible"] == stats
    scene = BopScene(root / "test_masks" / "000000")
    fr = [
        bleed_fraction(*_masks(scene, im, g)[:2])
        for im in scene.im_ids()
        for g, info in enumerate(scene.gt_info(im))
        if info.px_count_visib > 0
    ]
    assert stats["masks"] == len(fr)
    assert stats["bleed_fraction_mean"] == pytest.approx(np.mean(fr), abs=1e-4)
    # 160 x 120 objects are ~4x smaller than at 640 x 480, so a few px is a larger fraction
    assert 0.01 < stats["bleed_fraction_mean"] < 0.4
    assert 0.0 <= stats["missed_fraction_mean"] < 0.3 and 0.5 < stats["iou_mean"] < 1.0
    assert gen["config"]["mask_noise"]["p_neighbour"] == MaskNoise.segmenter().p_neighbour


# ----------------------------------------------------------------------------- camera variety
@pytest.fixture(scope="module")
def cam_split(tmp_path_factory):
    root = tmp_path_factory.mktemp("cam")
    cfg = replace(SMALL, camera_variety=VARIETY, objects_per_scene=(5, 5), distractors_per_scene=(0, 1))
    summary = generate(root, "test_cam", 3, cfg, seed=4, workers=1, progress=False)
    return root, summary


def test_camera_variety_draws_intrinsics_per_scene_within_range(cam_split):
    root, summary = cam_split
    assert not (root / "camera.json").exists()  # no one camera for the dataset
    split = BopSplit(root, "test_cam")
    Ks, sizes = [], []
    for sid in split.scene_ids():
        scene = split.scene(sid)
        raw = json.loads((scene.dir / "scene_camera.json").read_text())
        per_scene = {(e["width"], e["height"], tuple(e["cam_K"])) for e in raw.values()}
        assert len(per_scene) == 1  # drawn once per scene
        ((W, H, K),) = per_scene
        K = np.asarray(K).reshape(3, 3)
        assert (W, H) in VARIETY.resolutions
        for im_id in scene.im_ids():  # the resolution is the drawn one, in every image and mask
            assert scene.rgb(im_id).shape == (H, W, 3) and scene.depth_raw(im_id).shape == (H, W)
            assert scene.mask(im_id, 0).shape == scene.mask_visib(im_id, 0).shape == (H, W)
            np.testing.assert_allclose(scene.camera(im_id).K, K)
        fov = np.rad2deg(2 * np.arctan(H / (2 * K[1, 1])))
        assert VARIETY.fov_v_deg[0] <= fov <= VARIETY.fov_v_deg[1] and K[0, 0] == K[1, 1]
        sx, sy = K[0, 2] - W / 2, K[1, 2] - (H / 2 - 1)
        assert sx == int(sx) and abs(sx) <= VARIETY.pp_shift_fract * W
        assert sy == int(sy) and abs(sy) <= VARIETY.pp_shift_fract * H
        Ks.append(K)
        sizes.append((W, H))
    assert not np.allclose(Ks[0], Ks[1]) and not np.allclose(Ks[1], Ks[2])
    assert sum(summary["cameras"]["images_by_size"].values()) == 6


def test_camera_variety_ground_truth_matches_depth_with_the_per_image_K(cam_split):
    root, _ = cam_split
    split = BopSplit(root, "test_cam")
    rng = np.random.default_rng(0)
    surface, checked, scenes_checked = {}, 0, set()
    for sid in split.scene_ids():
        scene = split.scene(sid)
        for im_id in scene.im_ids():
            cam, depth_m = scene.camera(im_id), scene.depth_m(im_id)
            for gt_idx, (gt, info) in enumerate(zip(scene.gt(im_id), scene.gt_info(im_id))):
                if info.px_count_visib < 50:
                    continue
                if gt.obj_id not in surface:  # a tree in the model frame, once per object
                    mesh = load_model(root / "models", gt.obj_id)
                    surface[gt.obj_id] = cKDTree(sample_surface(mesh.vertices, mesh.faces, 400_000, rng)[0])
                points, _ = backproject_depth(depth_m, cam.K, scene.mask_visib(im_id, gt_idx))
                dist, _ = surface[gt.obj_id].query((points - gt.t_m) @ gt.R)  # R^T (X - t), row-wise
                assert dist.mean() <= 1e-3, (sid, im_id, gt.obj_id, dist.mean())
                checked += 1
                scenes_checked.add(sid)
    assert checked >= 10 and len(scenes_checked) == 3


def test_camera_variety_per_frame_and_for_a_train_split(tmp_path):
    cfg = replace(
        SMALL,
        frames_per_scene=3,
        objects_per_scene=(3, 3),
        distractors_per_scene=(0, 0),
        camera_variety=replace(VARIETY, per_frame=True),
        color_jitter=0.15,
    )
    generate(tmp_path, "train_cam", 1, cfg, seed=5, workers=1, progress=False)
    raw = json.loads((tmp_path / "train_cam" / "000000" / "scene_camera.json").read_text())
    assert len({tuple(e["cam_K"]) for e in raw.values()}) == 3
    assert len(list(BopSplit(tmp_path, "train_cam").targets())) == 9


# ----------------------------------------------------------------------------- sensor depth + CLI
def test_sensor_depth_noise_on_a_rendered_split(tmp_path):
    cfg = replace(SMALL, frames_per_scene=1)
    generate(tmp_path / "clean", "test_noisy", 1, cfg, seed=2, workers=1, progress=False)
    generate(
        tmp_path / "noisy",
        "test_noisy",
        1,
        replace(cfg, depth_noise=DepthNoise.sensor()),
        seed=2,
        workers=1,
        progress=False,
    )
    a, b = (BopScene(tmp_path / r / "test_noisy" / "000000") for r in ("clean", "noisy"))
    np.testing.assert_array_equal(a.rgb(0), b.rgb(0))  # same scene and camera, only the depth differs
    da, db = a.depth_m(0), b.depth_m(0)
    both = (da > 0) & (db > 0)
    assert 0.0005 < np.median(np.abs(da - db)[both]) < 0.005
    assert ((da > 0) & (db == 0)).sum() > 0.005 * (da > 0).sum()  # holes
    info_a, info_b = a.gt_info(0), b.gt_info(0)
    assert all(x.px_count_visib == y.px_count_visib for x, y in zip(info_a, info_b))
    assert all(y.px_count_valid <= x.px_count_valid for x, y in zip(info_a, info_b))  # valid = with depth


def test_cli_realistic_options(tmp_path, capsys):
    synth_main(
        [
            "--out",
            str(tmp_path),
            "--split",
            "test_cam",
            "--scenes",
            "1",
            "--frames-per-scene",
            "1",
            "--objects",
            "1",
            "5",
            "--objects-per-scene",
            "2",
            "2",
            "--distractors",
            "0",
            "0",
            "--camera-variety",
            "--mask-noise",
            "--depth-noise",
            "sensor",
            "--workers",
            "1",
        ]
    )
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["scenes_rendered"] == 1 and "mask_noise" in out and "cameras" in out
    gen = json.loads((tmp_path / "test_cam" / "generation.json").read_text())
    assert gen["config"]["camera_variety"]["resolutions"] == [[640, 480], [1280, 720]]
    assert gen["config"]["depth_noise"]["disparity_step_m2"] == DepthNoise.sensor().disparity_step_m2
    assert not (tmp_path / "camera.json").exists()
    synth_main(
        [
            "--out",
            str(tmp_path),
            "--split",
            "plain",
            "--scenes",
            "1",
            "--frames-per-scene",
            "1",
            "--width",
            "64",
            "--height",
            "48",
            "--objects",
            "1",
            "--objects-per-scene",
            "1",
            "1",
            "--depth-noise",
            "--workers",
            "1",
        ]
    )  # the bare flag still means the basic model
    gen = json.loads((tmp_path / "plain" / "generation.json").read_text())
    assert gen["config"]["depth_noise"] == json.loads(json.dumps(DepthNoise().__dict__))
    assert json.loads((tmp_path / "camera.json").read_text())["width"] == 64
