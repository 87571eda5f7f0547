"""``dclpose objects train``: own meshes -> checked, rendered, fine-tuned, evaluated and exported.

One tiny end-to-end run (``--preset tiny``: 160 x 120 images, a scene or two per split, 4 steps of
the tiny network) on an asymmetric L-shaped block, interrupted in the baseline stage and resumed;
the served folder then opens and answers a pose request for the new object. Plus the per-file
errors of broken meshes, symmetries.json and the stage bookkeeping, which render nothing.
"""

import json
import shutil

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from dclpose.core.bop.models import load_model, read_models_info
from dclpose.core.bop.scene import BopScene
from dclpose.core.camera import backproject_depth
from dclpose.objects import cli as objects_cli
from dclpose.objects import pipeline
from dclpose.objects.pipeline import (
    FIRST_NEW_ID,
    STAGES,
    TEST_SPLITS,
    PipelineError,
    describe_symmetries,
    face_color_atlas,
    make_config,
    parse_symmetries_json,
    run_pipeline,
)

NEW = FIRST_NEW_ID  # the L block's object id


def l_block_mm(arm_a=80.0, arm_b=50.0, width=20.0, height=30.0):
    """An L-shaped prism with unequal arms (no rotation keeps it), corner at the origin (not centred),
    with vertex colours: 12 vertices, 20 triangles, in millimetres."""
    poly = [(0, 0), (arm_a, 0), (arm_a, width), (width, width), (width, arm_b), (0, arm_b)]  # CCW
    n = len(poly)
    v = np.array([(x, y, z) for z in (0.0, height) for x, y in poly], np.float64)
    faces = []
    for k in range(1, n - 1):  # the L is star-shaped from its corner 0: fans for both caps
        faces += [(0, k + 1, k), (n, n + k, n + k + 1)]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, n + j), (i, n + j, n + i)]
    colors = np.array([(40 + 2 * x, 200 - 2 * y, 60 + 5 * z) for x, y, z in v], np.float64).clip(0, 255)
    return v, np.array(faces, np.int64), colors.astype(np.uint8)


def write_ascii_ply(path, v, f, colors=None):
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y"]
    lines += ["property float z"] + (
        ["property uchar red", "property uchar green", "property uchar blue"] * (colors is not None)
    )
    lines += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    for k, p in enumerate(v):
        lines.append(" ".join(f"{x:.6f}" for x in p) + ("" if colors is None else " " + " ".join(map(str, colors[k]))))
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def tiny_init(path, **overrides):
    """A random-init tiny network saved as a checkpoint (stands in for the demo weights)."""
    from dclpose.model.checkpoint import save_checkpoint
    from dclpose.model.config import DCLConfig, TrainConfig
    from dclpose.model.network import DCLNet

    torch.manual_seed(0)
    cfg = DCLConfig.tiny(**overrides)
    save_checkpoint(path, DCLNet(cfg), cfg, train=TrainConfig(preset="tiny"), schedule={"step": 0})
    return path


def tiny(meshes, out, **kw):
    kw.setdefault("workers", 1)
    kw.setdefault("threads", 1)
    kw.setdefault("progress", False)
    return make_config(meshes, out, "mm", "tiny", **kw)


# ----------------------------------------------------------------------------- the end-to-end run
@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Session 1 is interrupted in the baseline stage after its first test split, session 2 in the
    training after its first last.pt (step 2 of 4); session 3 resumes and finishes."""
    import dclpose.model.train as train_module

    root = tmp_path_factory.mktemp("own")
    meshes = root / "meshes"
    meshes.mkdir()
    write_ascii_ply(meshes / "l_block.ply", *l_block_mm())
    init = tiny_init(root / "init.pt")
    cfg = tiny(meshes, root / "out", init=init)
    out = root / "out"
    real_eval, real_save = pipeline.evaluate_split, train_module.save_checkpoint
    calls: list[tuple[str, str]] = []
    evaluated: list[tuple[str, str]] = []

    def interrupted(data, split, artifacts, out, icp, threads, *search):
        calls.append((out.parent.name, split))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_eval(data, split, artifacts, out, icp, threads, *search)

    def counting(data, split, artifacts, out, icp, threads, *search):
        summary = real_eval(data, split, artifacts, out, icp, threads, *search)
        evaluated.append((out.parent.name, split))
        return summary

    def stop_after_last_pt(path, *args, **kw):
        written = real_save(path, *args, **kw)
        if written.name == "last.pt":
            raise KeyboardInterrupt
        return written

    def statuses():
        return {s: v["status"] for s, v in json.loads((out / "state.json").read_text())["stages"].items()}

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "evaluate_split", interrupted)
        with pytest.raises(KeyboardInterrupt):
            run_pipeline(cfg)
    first = statuses()
    kept = (out / "eval" / "before" / "test" / "metrics.json").stat().st_mtime_ns
    scenes = (out / "data" / "train" / "000000" / "scene_gt_info.json").stat().st_mtime_ns
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "evaluate_split", counting)
        mp.setattr(train_module, "save_checkpoint", stop_after_last_pt)
        with pytest.raises(KeyboardInterrupt):
            run_pipeline(cfg)
    second = statuses()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "evaluate_split", counting)
        result = run_pipeline(cfg)
    return {
        "root": root,
        "cfg": cfg,
        "first": first,
        "second": second,
        "result": result,
        "evaluated": evaluated,
        "kept_mtime": kept,
        "scene_mtime": scenes,
    }


@pytest.mark.slow  # the module's one tiny run renders, trains and exports (~30 s)
def test_an_interrupted_run_resumes_the_interrupted_stage(run):
    out = run["root"] / "out"
    assert run["first"] == {s: "done" for s in STAGES[:4]} | {"baseline": "running"}
    assert run["second"] == {s: "done" for s in STAGES[:5]} | {"train": "running"}
    result = run["result"]
    assert result.skipped == list(STAGES[:5]) and result.ran == list(STAGES[5:])
    # the split evaluated before the interruption was kept, the rendered scenes too
    assert (out / "eval" / "before" / "test" / "metrics.json").stat().st_mtime_ns == run["kept_mtime"]
    assert (out / "data" / "train" / "000000" / "scene_gt_info.json").stat().st_mtime_ns == run["scene_mtime"]
    assert [s for when, s in run["evaluated"] if when == "before"] == list(TEST_SPLITS)  # test: read back
    assert [s for when, s in run["evaluated"] if when == "after"] == list(TEST_SPLITS)
    # the training resumed from last.pt at step 2: every step logged once
    rows = (out / "train" / "log.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[1]) for r in rows if r.startswith("train")] == [1, 2, 3, 4]
    state = json.loads((out / "state.json").read_text())
    assert all(state["stages"][s]["status"] == "done" for s in STAGES)
    sessions = {s: state["stages"][s]["sessions"] for s in STAGES}
    assert sessions == {s: 2 if s in ("baseline", "train") else 1 for s in STAGES}
    assert len(state["sessions"]) == 3 and state["sessions"][-1]["skipped"] == list(STAGES[:5])


@pytest.mark.slow  # the module's one tiny run renders, trains and exports (~30 s)
def test_every_stage_left_its_outputs(run):
    out = run["root"] / "out"
    summary = json.loads((out / "meshes" / "summary.json").read_text())
    (row,) = summary["objects"]
    assert row["obj_id"] == NEW and row["vertices"] == 12 and row["color_source"] == "vertex"
    np.testing.assert_allclose(row["size_mm"], [80, 50, 30], atol=1e-3)
    np.testing.assert_allclose(row["offset_mm"], [-40, -25, -15], atol=1e-3)  # centred on its bounding box
    sym = json.loads((out / "symmetries.json").read_text())
    assert sym["l_block.ply"]["source"] == "proposed" and sym["l_block.ply"]["frame"] == "centred"
    assert "symmetries_discrete" not in sym["l_block.ply"]  # the unequal arms: no turn keeps it

    data = out / "data"
    infos = read_models_info(data / "models" / "models_info.json")
    assert sorted(infos) == [5, NEW] and not infos[NEW].is_symmetric and infos[5].is_symmetric
    assert infos[NEW].diameter_m == pytest.approx(np.sqrt(80**2 + 50**2 + 30**2) / 1000, rel=1e-6)
    dense = load_model(data / "models", NEW)
    edges = np.linalg.norm(dense.vertices[dense.faces] - np.roll(dense.vertices[dense.faces], 1, axis=1), axis=2)
    assert edges.max() <= 0.003 + 1e-6 and len(dense.vertices) > 1000 and dense.colors is not None
    sim = data / "models_sim" / f"obj_{NEW:06d}"
    assert (sim / f"obj_{NEW:06d}.obj").is_file() and (sim / f"obj_{NEW:06d}.ply").is_file()
    assert any(p.suffix == ".png" for p in sim.iterdir())  # vertex colours drawn as a texture atlas
    for split in ("train", "train_replay", "val", *TEST_SPLITS):
        assert (data / split / "000000" / "scene_gt_info.json").is_file(), split
    replay = json.loads((data / "train_replay" / "000000" / "scene_gt.json").read_text())
    assert {g["obj_id"] for frame in replay.values() for g in frame} == {5}  # demo objects only
    state = json.loads((out / "state.json").read_text())
    assert "train,train_replay" in state["stages"]["train"]["result"]["command"]  # trained on it too
    assert (data / "test_masks" / "000000" / "mask_visib_gt").is_dir()  # --mask-noise
    gen = json.loads((data / "test_cam" / "generation.json").read_text())
    assert gen["config"]["camera_variety"] is not None and "cameras" in gen["stats"]
    assert json.loads((data / "test_noisy" / "generation.json").read_text())["config"]["depth_noise"] is not None
    for name in ("artifacts_init", "artifacts"):
        assert (out / name / "manifest.json").is_file()
    assert (out / "train" / "last.pt").is_file() and (out / "checkpoint" / "model.pt").is_file()
    for when in ("before", "after"):
        for split in TEST_SPLITS:
            assert (out / "eval" / when / split / "metrics.json").is_file()
        # evaluated as served: ICP, then the rotation search; before the fine-tune the new object is
        # searched as an onboarded one (spread seeds), after it as a trained one
        hyp = json.loads((out / "eval" / when / "test" / "metrics.json").read_text())["icp"]["hypotheses"]
        assert hyp["mode"] == "auto" and hyp["unseen_objects"] == ([NEW] if when == "before" else [])
    assert (out / "log.txt").stat().st_size > 0


@pytest.mark.slow  # the module's one tiny run renders, trains and exports (~30 s)
def test_the_rendered_ground_truth_of_the_new_object_is_its_model(run):
    """The pybullet OBJ (atlas-textured, metres) and the BOP model (dense PLY, mm) are one surface in
    one frame: the new object's rendered depth lies on its GT-posed model."""
    data = run["root"] / "out" / "data"
    model_mesh = load_model(data / "models", NEW)
    model, model_colors = model_mesh.vertices, model_mesh.colors
    checked = 0
    for split in ("train", "val", "test", "test_masks"):
        scene = BopScene(data / split / "000000")
        for im_id in scene.im_ids():
            depth_m, cam = scene.depth_m(im_id), scene.camera(im_id)
            for k, (gt, info) in enumerate(zip(scene.gt(im_id), scene.gt_info(im_id))):
                if gt.obj_id != NEW or info.px_count_visib < 50:
                    continue
                visib = scene.mask_visib(im_id, k) if split != "test_masks" else None
                if visib is None:
                    from dclpose.core.imageio import read_mask

                    visib = read_mask(scene.dir / "mask_visib_gt" / f"{im_id:06d}_{k:06d}.png")
                pts, _ = backproject_depth(depth_m, cam.K, visib)
                d, nearest = cKDTree(model @ gt.R.T + gt.t_m).query(pts)
                assert np.median(d) < 1.5e-3, (split, im_id, np.median(d))
                # drawn in its vertex colours (the atlas), not a uniform grey: the rendered chromaticity is
                # near the model's at the same surface points
                want = model_colors[nearest].astype(np.float64).mean(axis=0)
                got = scene.rgb(im_id)[visib].astype(np.float64).mean(axis=0)
                chroma = [x / x.sum() for x in (want, got, np.ones(3))]
                assert np.abs(chroma[1] - chroma[0]).sum() < 0.5 * np.abs(chroma[2] - chroma[0]).sum(), (got, want)
                checked += 1
    assert checked >= 2


@pytest.mark.slow  # the module's one tiny run renders, trains and exports (~30 s)
def test_the_report_has_numbers_before_and_after(run):
    out = run["root"] / "out"
    report = json.loads((out / "report.json").read_text())
    assert set(report["objects"]) == {"5", str(NEW)} and report["objects"][str(NEW)]["kind"] == "new"
    scored = 0
    for split in TEST_SPLITS:
        row = report["splits"][split]
        for when in ("before", "after"):
            for obj in row.get(when, {}).values():
                assert 0.0 <= obj["served"] <= 100.0 and 0.0 <= obj["network"] <= 100.0 and obj["n"] >= 1
                scored += 1
        assert set(row.get("before", {})) == set(row.get("after", {}))
    assert scored >= 4 and str(NEW) in report["splits"]["test"]["after"]
    assert set(report["stages"]) >= set(STAGES[:-1])  # the report's own time is in state.json
    assert all(report["stages"][s]["seconds"] >= 0 for s in STAGES[:-1]) and report["total_s"] > 0
    assert report["train"]["steps"] == 4 and report["init"]["sha256"]
    # the defaults of a fine-tune from an init: model backbone frozen, one refinement iteration, served so
    assert report["train"]["freeze"] == "model_backbone" and report["train"]["refine_iters"] == 1
    assert json.loads((out / "artifacts" / "manifest.json").read_text())["config"]["refine_iters"] == 1
    md = (out / "report.md").read_text()
    assert "l_block" in md and "before -> after" in md and "Wall time per stage" in md and "->" in md


@pytest.mark.slow  # the module's one tiny run renders, trains and exports (~30 s)
def test_the_artefact_folder_serves_the_new_object(run, tmp_path):
    from fastapi.testclient import TestClient

    from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb
    from dclpose.runtime.loading import open_model
    from dclpose.service.main import create_app
    from dclpose.service.settings import Settings

    art = run["root"] / "out" / "artifacts"
    opened = open_model(art)
    assert opened.catalog.ids() == [5, NEW] and all(e.available for e in opened.catalog.entries())
    assert sorted(int(i) for i in opened.manifest.objects) == [5, NEW]
    assert (art / "models" / f"obj_{NEW:06d}.ply").is_file()  # the ICP's mesh

    data = run["root"] / "out" / "data"
    target = None
    for split in TEST_SPLITS[:1] + ("train", "val"):
        scene = BopScene(data / split / "000000")
        for im_id in scene.im_ids():
            for k, (gt, info) in enumerate(zip(scene.gt(im_id), scene.gt_info(im_id))):
                if gt.obj_id == NEW and info.px_count_visib >= 100 and target is None:
                    target = (scene, im_id, k)
    assert target is not None
    scene, im_id, k = target
    cam = scene.camera(im_id)
    request = {
        "K": cam.K.reshape(-1).tolist(),
        "depth_unit": "scaled",
        "depth_scale_mm": cam.depth_scale_mm,
        "targets": [{"object_id": NEW, "mask": "m"}],
        "options": {"t_unit": "mm", "seed": 7},
    }
    files = {
        "request": (None, json.dumps(request), "application/json"),
        "rgb": ("rgb.png", encode_rgb(scene.rgb(im_id)), "image/png"),
        "depth": ("depth.png", encode_depth(scene.depth_raw(im_id)), "image/png"),
        "m": ("m.png", encode_mask(scene.mask_visib(im_id, k)), "image/png"),
    }
    settings = Settings(model_dir=art, onboard_dir=tmp_path / "onboarded", threads=1, load_in_background=False)
    with TestClient(create_app(settings)) as c:
        objs = {o["object_id"]: o for o in c.get("/v1/objects").json()["objects"]}
        assert set(objs) == {5, NEW} and objs[NEW]["cache_status"] == "ok"
        r = c.post("/v1/pose", files=files)
        assert r.status_code == 200, r.text
        (res,) = r.json()["results"]
        assert res["object_id"] == NEW and np.asarray(res["R"]).shape == (3, 3) and len(res["t"]) == 3


@pytest.mark.slow  # the module's one tiny run renders, trains and exports (~30 s)
def test_a_rerun_skips_every_done_stage_and_from_stage_redoes_the_rest(run, capsys):
    root, cfg = run["root"], run["cfg"]
    again = run_pipeline(cfg)
    assert again.ran == [] and again.skipped == list(STAGES)
    redo = run_pipeline(make_config(cfg.meshes_dir, cfg.out, "mm", "tiny", init=cfg.init, from_stage="report"))
    assert redo.ran == ["report"] and redo.skipped == list(STAGES[:-1])
    assert (root / "out" / "report.md").is_file()
    # other settings for a done stage: refused, with the stage and the setting named
    with pytest.raises(PipelineError, match=r"stage 'train' .*steps.* --from-stage train"):
        run_pipeline(tiny(cfg.meshes_dir, cfg.out, init=cfg.init, steps=5))
    assert objects_cli.main(["status", str(root / "out")]) == 0
    text = capsys.readouterr().out
    assert all(f"  {s} " in text for s in STAGES) and "running" not in text


# ----------------------------------------------------------------------------- meshes and symmetries (no render)
def test_broken_meshes_get_one_error_each(tmp_path, capsys):
    meshes = tmp_path / "meshes"
    (meshes / "sub").mkdir(parents=True)
    write_ascii_ply(meshes / "good.ply", *l_block_mm())
    (meshes / "garbage.ply").write_text("this is not a mesh\n")
    (meshes / "sub" / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")  # no faces
    v, f, c = l_block_mm()
    write_ascii_ply(meshes / "in_metres.ply", v / 1000.0, f, c)  # 0.1 mm across as millimetres
    (meshes / "notes.txt").write_text("not a mesh: ignored")
    out = tmp_path / "out"
    rc = objects_cli.main(["train", str(meshes), "--unit", "mm", "--out", str(out), "--preset", "tiny"])
    err = capsys.readouterr().err
    assert rc == 2 and "3 of 4 mesh files cannot be used" in err
    assert "garbage.ply" in err and "sub/points.obj: " in err and "no triangles" in err
    assert "in_metres.ply" in err and "metres" in err and "good.ply:" not in err
    state = json.loads((out / "state.json").read_text())
    assert state["stages"]["meshes"]["status"] == "running"  # not done: a fixed folder reruns it
    # --skip-broken goes on with the good one
    res = run_pipeline(tiny(meshes, out, skip_broken=True, stop_after="meshes"))
    assert res.ran == ["meshes"]
    summary = json.loads((out / "meshes" / "summary.json").read_text())
    assert [o["file"] for o in summary["objects"]] == ["good.ply"] and len(summary["errors"]) == 3


def _box_ply(path, sx, sy, sz, corner=(0.0, 0.0, 0.0)):
    from mesh_fixtures import box_mesh_mm

    v, f = box_mesh_mm(sx, sy, sz, np.float64)
    write_ascii_ply(path, v + np.asarray(corner) + np.array([sx, sy, sz]) / 2, f)


def test_declared_symmetries_move_to_the_centred_frame_and_the_others_are_proposed(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    _box_ply(meshes / "box.ply", 60, 40, 20)  # corner at the origin: centring moves it by (-30, -20, -10)
    write_ascii_ply(meshes / "l_block.ply", *l_block_mm())
    write_ascii_ply(meshes / "can.ply", *l_block_mm())  # "declared" round, to check the frame conversion
    flip_x = [1, 0, 0, 0, 0, -1, 0, 40, 0, 0, -1, 20, 0, 0, 0, 1]  # 180 deg about x through (0, 20, 10): file frame
    (meshes / "symmetries.json").write_text(
        json.dumps(
            {
                "box": "detect",
                "l_block.ply": {},
                "can.ply": {
                    "symmetries_continuous": [{"axis": [0, 0, 2], "offset": [40, 25, 0]}],
                    "symmetries_discrete": [flip_x],
                },
            }
        )
    )
    out = tmp_path / "out"
    res = run_pipeline(tiny(meshes, out, stop_after="symmetries"))
    assert res.ran == ["meshes", "symmetries"]
    sym = json.loads((out / "symmetries.json").read_text())
    assert sym["l_block.ply"]["source"] == "declared" and "symmetries_discrete" not in sym["l_block.ply"]
    can = sym["can.ply"]
    assert can["source"] == "declared"
    np.testing.assert_allclose(can["symmetries_continuous"][0]["axis"], [0, 0, 1])
    np.testing.assert_allclose(can["symmetries_continuous"][0]["offset"], [0, 0, -15])  # (40, 25, 0) - centre
    T = np.asarray(can["symmetries_discrete"][0]).reshape(4, 4)
    # about x through (0, 20, 10) - (40, 25, 15) = (-40, -5, -5): t = c - R c = (0, -10, -10)
    np.testing.assert_allclose(T[:3, 3], [0, -10, -10], atol=1e-9)
    box = sym["box.ply"]
    assert box["source"] == "proposed" and len(box["symmetries_discrete"]) == 3  # 180 deg about x, y and z
    for t in box["symmetries_discrete"]:
        np.testing.assert_allclose(np.asarray(t).reshape(4, 4)[:3, 3], 0, atol=1e-6)
    assert describe_symmetries(box).count("180 deg") == 3
    report = json.loads((out / "symmetries_report.json").read_text())
    assert report["box.ply"]["candidates"] and report["can.ply"]["check_p95_rel_error"] > 0.05  # not round at all
    # a changed symmetries.json is noticed: the stage is named, --from-stage redoes it
    (meshes / "symmetries.json").write_text(json.dumps({"box": "detect"}))
    with pytest.raises(PipelineError, match="--from-stage symmetries"):
        run_pipeline(tiny(meshes, out, stop_after="symmetries"))
    res = run_pipeline(tiny(meshes, out, stop_after="symmetries", from_stage="symmetries"))
    assert res.ran == ["symmetries"] and res.skipped == ["meshes"]
    assert json.loads((out / "symmetries.json").read_text())["l_block.ply"]["source"] == "proposed"


def test_symmetries_json_errors_name_the_entry(tmp_path):
    objects = [{"obj_id": 9, "name": "a", "file": "a.ply", "offset_mm": [0, 0, 0]}]
    path = tmp_path / "symmetries.json"
    for content, match in (
        ({"b.ply": {}}, "names no mesh"),
        ({"a": {"symmetries_discrete": [[1, 0, 0]]}}, "16 numbers"),
        ({"a": {"symmetries_discrete": [[2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}}, "rotation"),
        ({"a": {"symmetries_continuous": [{"axis": [0, 0, 0]}]}}, "non-zero"),
        ({"a": {"frame": "world"}}, '"frame"'),
        ({"a": {"symmetry": []}}, "unknown keys"),
    ):
        path.write_text(json.dumps(content))
        with pytest.raises(PipelineError, match=match):
            parse_symmetries_json(path, objects)
    path.write_text(json.dumps({"a.ply": "detect"}))
    assert parse_symmetries_json(path, objects) == {9: None}


def test_the_vertex_colour_atlas_gives_each_face_its_mean_colour():
    from dclpose.core.mesh import _texture_lookup

    v, f, c = l_block_mm()
    av, af, uv, image = face_color_atlas(v, f, c)
    assert av.shape == (3 * len(f), 3) and np.array_equal(av[af], v[f])
    got = np.rint(_texture_lookup(image, uv) * 255).reshape(len(f), 3, 3)
    want = np.rint(c[f].astype(np.float64).mean(axis=1))
    assert np.abs(got - want[:, None, :]).max() <= 1


def test_the_command_is_registered_and_documented():
    from dclpose import cli

    assert cli.COMMANDS["objects"][0] == "dclpose.objects.cli"
    doc = (pipeline.Path(__file__).resolve().parents[1] / "docs" / "OWN_OBJECTS.md").read_text()
    for word in ("symmetries.json", "--from-stage", "--stop-after", "dclpose serve --model-dir", *STAGES):
        assert word in doc, word
    from test_api_contract import citation_drift

    assert not citation_drift(doc, pipeline.Path(__file__).resolve().parents[1] / "docs" / "OWN_OBJECTS.md")


def test_presets_and_settings_are_checked(tmp_path):
    with pytest.raises(PipelineError, match="--preset"):
        make_config(tmp_path, tmp_path / "o", "mm", "huge")
    with pytest.raises(PipelineError, match="--unit"):
        make_config(tmp_path, tmp_path / "o", "inch", "tiny")
    with pytest.raises(PipelineError, match="demo-objects"):
        make_config(tmp_path, tmp_path / "o", "mm", "tiny", demo_objects=(9,))
    assert make_config(tmp_path, tmp_path / "o", "mm", "demo", init="none").init is None
    cfg = make_config(tmp_path, tmp_path / "o", "mm", "demo")
    assert cfg.init == pipeline.DEFAULT_INIT and cfg.steps == 5000 and cfg.demo_objects == tuple(range(1, 9))
    with pytest.raises(PipelineError, match="replay-per-scene"):
        make_config(tmp_path, tmp_path / "o", "mm", "tiny", replay_per_scene=(0, 2))
    with pytest.raises(PipelineError, match="--freeze"):  # nothing to keep without an init
        make_config(tmp_path, tmp_path / "o", "mm", "demo", init="none", freeze="model_backbone")
    with pytest.raises(PipelineError, match="--freeze"):
        make_config(tmp_path, tmp_path / "o", "mm", "demo", freeze="everything")
    from dclpose.model.config import FREEZES

    assert pipeline.FREEZES == FREEZES  # the values dclpose train accepts
    # The defaults with an init: the model backbone frozen, one refinement iteration (a cheaper step)
    default = pipeline.Pipeline(cfg)
    assert cfg.freeze is None and cfg.train_freeze == "model_backbone" and default.train_refine_iters() == 1
    assert default.stage_key("train")["freeze"] == "model_backbone" and default.stage_key("train")["refine_iters"] == 1
    argv = default.train_argv()
    assert argv[argv.index("--freeze") + 1] == "model_backbone" and "refine_iters=1" in argv[argv.index("--set") :]
    # The earlier defaults, given: the keys of the runs made with them (a changed choice redoes the fine-tune)
    earlier = pipeline.Pipeline(make_config(tmp_path, tmp_path / "o", "mm", "demo", freeze="none", refine_iters=2))
    assert "freeze" not in earlier.stage_key("train") and "refine_iters" not in earlier.stage_key("train")
    assert "--freeze" not in earlier.train_argv()
    assert not any(a.startswith("refine_iters=") for a in earlier.train_argv())
    # From scratch: nothing to freeze, the network's own iterations
    scratch = pipeline.Pipeline(make_config(tmp_path, tmp_path / "o", "mm", "demo", init="none"))
    assert scratch.cfg.train_freeze == "none" and scratch.train_refine_iters() is None
    assert "freeze" not in scratch.stage_key("train") and "refine_iters" not in scratch.stage_key("train")
    # An init without a refiner keeps none by default (and refuses one asked for)
    bare = tiny_init(tmp_path / "bare.pt", refine_iters=0)
    no_refiner = pipeline.Pipeline(make_config(tmp_path, tmp_path / "o", "mm", "tiny", init=bare))
    no_refiner.check_refine_iters()
    assert no_refiner.train_refine_iters() is None and "refine_iters" not in no_refiner.stage_key("train")
    with pytest.raises(PipelineError, match="--refine-iters 1: 1 up to the 0"):
        pipeline.Pipeline(make_config(tmp_path, tmp_path / "o", "mm", "tiny", init=bare, refine_iters=1)).train_argv()
    with pytest.raises(PipelineError, match="--refine-iters"):
        make_config(tmp_path, tmp_path / "o", "mm", "demo", refine_iters=-1)
    with pytest.raises(PipelineError, match="--refine-iters 3: 1 up to the 2"):  # the init's refiner: 2 iterations
        pipeline.Pipeline(make_config(tmp_path, tmp_path / "o", "mm", "demo", refine_iters=3)).train_argv()
    with pytest.raises(PipelineError, match="--refine-iters 3"):  # refused before any stage runs
        pipeline.Pipeline(make_config(tmp_path, tmp_path / "early", "mm", "demo", refine_iters=3)).run()
    assert not (tmp_path / "early").exists()
    cheap = pipeline.Pipeline(make_config(tmp_path, tmp_path / "o", "mm", "demo", freeze="backbones", refine_iters=1))
    assert cheap.stage_key("train")["refine_iters"] == 1 and cheap.stage_key("train")["freeze"] == "backbones"
    argv = cheap.train_argv()
    assert "refine_iters=1" in argv[argv.index("--set") :] and argv[argv.index("--freeze") + 1] == "backbones"
    for scene in range(20):  # replay scenes: demo objects only, as many as asked
        ids = pipeline.scene_objects(0, "train_replay", scene, [9, 10, 11], list(range(1, 9)), cfg)
        assert set(ids) <= set(range(1, 9)) and 3 <= len(ids) <= 6
        mixed = pipeline.scene_objects(0, "train", scene, [9, 10, 11], list(range(1, 9)), cfg)
        assert {9, 10, 11} <= set(mixed) and 1 <= len(set(mixed) - {9, 10, 11}) <= 3
    shutil.rmtree(tmp_path / "o", ignore_errors=True)


def test_the_fine_tune_is_bf16_only_where_the_cpu_has_it(tmp_path, monkeypatch):
    """The demo preset's default precision follows the CPU (torch emulates bf16 without AMX /
    AVX512-BF16: 51 s a step against 1.4 s in fp32 on an AVX2-only EPYC); --bf16 / --no-bf16 win."""
    from dclpose.runtime import sessions

    for native in (True, False):
        monkeypatch.setattr(sessions, "cpu_has_native_bf16", lambda native=native: native)
        cfg = make_config(tmp_path, tmp_path / "o", "mm", "demo")
        assert cfg.bf16 is None and cfg.train_bf16 is native
        assert ("--bf16" in pipeline.Pipeline(cfg).train_argv()) is native
        assert pipeline.Pipeline(cfg).stage_key("train")["bf16"] is native  # a resumed run on another CPU redoes it
        for forced in (True, False):
            assert make_config(tmp_path, tmp_path / "o", "mm", "demo", bf16=forced).train_bf16 is forced
    assert make_config(tmp_path, tmp_path / "o", "mm", "tiny").train_bf16 is False
