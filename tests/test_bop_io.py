"""BOP readers/writers against fixtures in the real YCB-V / LM-O layouts (tests/bop_fixture.py)."""

import json

import cv2
import numpy as np
import pytest
from bop_fixture import H, W, write_lmo_like, write_ycbv_like

from dclpose.core import imageio
from dclpose.core.bop import (
    BopScene,
    BopSplit,
    CameraInfo,
    GtInfo,
    GtPose,
    ModelInfo,
    PoseResult,
    ResultsWriter,
    load_model,
    model_path,
    read_models_info,
    read_results_csv,
    read_scene_camera,
    read_scene_gt,
    read_scene_gt_info,
    write_models_info,
    write_results_csv,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
)
from dclpose.core.bop.results import HEADER
from dclpose.core.bop.scene import TargetFilter
from dclpose.core.symmetry import symmetry_transformations


@pytest.fixture(scope="module")
def ycbv(tmp_path_factory):
    return write_ycbv_like(tmp_path_factory.mktemp("bop") / "ycbv")


@pytest.fixture(scope="module")
def lmo(tmp_path_factory):
    return write_lmo_like(tmp_path_factory.mktemp("bop") / "lmo")


# ----------------------------------------------------------------------------- models
def test_models_info_in_metres(ycbv):
    infos = read_models_info(ycbv.root / "models" / "models_info.json")
    assert sorted(infos) == [13, 16]
    for oid, raw in ycbv.models_info.items():
        mi = infos[int(oid)]
        assert mi.obj_id == int(oid)
        assert mi.diameter_m == raw["diameter"] / 1000
        np.testing.assert_array_equal(mi.min_m, np.array([raw["min_x"], raw["min_y"], raw["min_z"]]) / 1000)
        np.testing.assert_array_equal(mi.size_m, np.array([raw["size_x"], raw["size_y"], raw["size_z"]]) / 1000)
        assert mi.is_symmetric
    axis, offset = infos[13].symmetries_continuous[0]
    np.testing.assert_array_equal(axis, [0, 0, 1])
    np.testing.assert_array_equal(offset, [0, 0, 0])
    assert len(infos[13].symmetries_discrete) == 0
    disc = infos[16].symmetries_discrete
    assert disc.shape == (1, 4, 4)
    np.testing.assert_array_equal(disc[0, :3, 3], [0.02, -0.0045, 0.0])
    np.testing.assert_allclose(disc[0, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    assert not ModelInfo(obj_id=3, diameter_m=0.1).is_symmetric


def test_models_info_write_round_trip(ycbv, tmp_path):
    infos = read_models_info(ycbv.root / "models" / "models_info.json")
    out = tmp_path / "models_info.json"
    write_models_info(out, infos)
    raw = json.loads(out.read_text())
    assert list(raw) == ["13", "16"]
    assert raw["16"]["symmetries_discrete"][0][3] == 20.0  # mm again
    assert raw["13"]["diameter"] == pytest.approx(ycbv.models_info["13"]["diameter"], abs=1e-9)
    again = read_models_info(out)
    np.testing.assert_allclose(again[16].symmetries_discrete, infos[16].symmetries_discrete)
    assert again[13].symmetries_continuous[0][0].tolist() == [0, 0, 1]


def test_load_model_converts_mm_to_m(ycbv, lmo):
    for fx in (ycbv, lmo):
        for oid, (v_mm, f) in fx.models_mm.items():
            assert model_path(fx.root / "models", oid).name == f"obj_{oid:06d}.ply"
            mesh = load_model(fx.root / "models", oid)
            np.testing.assert_array_equal(mesh.vertices, v_mm.astype(np.float64) / 1000)
            np.testing.assert_array_equal(mesh.faces, f)
            assert mesh.normals.shape == (8, 3)
    tex = load_model(ycbv.root / "models", 13)
    assert tex.uv.shape == (8, 2) and tex.colors is None
    assert tex.texture_file.endswith("obj_000013.png")
    assert imageio.read_rgb(tex.texture_file)[0, 0].tolist() == [255, 0, 0]
    coloured = load_model(lmo.root / "models", 1)
    assert coloured.colors.dtype == np.uint8 and coloured.uv is None


def test_symmetry_transformations():
    R, t = symmetry_transformations(None, [(np.array([0, 0, 1.0]), np.zeros(3))], max_sym_disc_step_rad=np.deg2rad(10))
    assert len(R) == 36
    np.testing.assert_allclose(R[0], np.eye(3))
    np.testing.assert_allclose(R[:, :, 2], np.tile([0, 0, 1.0], (36, 1)), atol=1e-12)  # about z
    np.testing.assert_allclose(R[:, 2, :], np.tile([0, 0, 1.0], (36, 1)), atol=1e-12)
    np.testing.assert_allclose(t, 0, atol=1e-15)
    d = np.eye(4)
    d[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    d[:3, 3] = [0.02, 0, 0]
    R2, t2 = symmetry_transformations([d], None)
    assert R2.shape == (2, 3, 3) and t2.shape == (2, 3)
    np.testing.assert_allclose(R2[1], d[:3, :3])
    np.testing.assert_allclose(t2[1], [0.02, 0, 0])
    # Combined: every discrete times every continuous sample; an offset axis stays fixed.
    R3, t3 = symmetry_transformations([d], [([0, 0, 2.0], [0.01, 0, 0])], max_sym_disc_step_rad=np.pi / 2)
    assert len(R3) == 8
    np.testing.assert_allclose(R3[2] @ [0.01, 0, 0.3] + t3[2], [0.01, 0, 0.3], atol=1e-15)


def test_model_info_symmetries_default_step(ycbv):
    infos = read_models_info(ycbv.root / "models" / "models_info.json")
    R, _ = infos[13].symmetry_transformations()
    assert len(R) == 315  # bop_toolkit's default (1 % of diameter)
    assert len(infos[16].symmetry_transformations()[0]) == 2
    R_mm, _ = infos[13].symmetry_transformations(max_disc_error_m=0.001)
    assert len(R_mm) == int(np.ceil(np.pi * infos[13].diameter_m / 0.001))


# ----------------------------------------------------------------------------- scenes
def test_ycbv_scene_camera_gt(ycbv):
    split = BopSplit(ycbv.root, "test")
    assert split.scene_ids() == [48]
    sc = split.scene(48)
    assert sc.scene_id == 48 and sc.im_ids() == [1, 2]
    for im_id in ycbv.im_ids:
        cam, raw = sc.camera(im_id), ycbv.cameras[im_id]
        np.testing.assert_array_equal(cam.K, np.array(raw["cam_K"]).reshape(3, 3))
        assert cam.depth_scale_mm == 0.1
        for gt, rg in zip(sc.gt(im_id), ycbv.gts[im_id]):
            assert gt.obj_id == rg["obj_id"]
            np.testing.assert_array_equal(gt.R, np.array(rg["cam_R_m2c"]).reshape(3, 3))
            np.testing.assert_array_equal(gt.t_m, np.array(rg["cam_t_m2c"]) / 1000)
        for gi, ri in zip(sc.gt_info(im_id), ycbv.gt_infos[im_id]):
            assert gi.bbox_obj_xywh == tuple(ri["bbox_obj"])
            assert gi.bbox_visib_xywh == tuple(ri["bbox_visib"])
            assert gi.px_count_visib == ri["px_count_visib"] and gi.visib_fract == ri["visib_fract"]
    cam1 = sc.camera(1)
    np.testing.assert_array_equal(cam1.t_w2c_m, np.array([100.5, -20.25, 700.0]) / 1000)
    assert cam1.R_w2c.shape == (3, 3)
    assert sc.camera(2).R_w2c is None
    with pytest.raises(KeyError, match="image 5"):
        sc.camera(5)


def test_images_depth_and_masks(ycbv, lmo):
    for fx, scale in ((ycbv, 0.1), (lmo, 1.0)):
        sc = BopScene(fx.scene_dir)
        for im_id in fx.im_ids:
            rgb = sc.rgb(im_id)
            assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
            np.testing.assert_array_equal(rgb, fx.rgb[im_id])
            raw = fx.depth_png[im_id]
            np.testing.assert_array_equal(sc.depth_raw(im_id), raw)
            d = sc.depth_m(im_id)
            assert d.dtype == np.float32
            np.testing.assert_array_equal(d, (raw.astype(np.float64) * scale / 1000).astype(np.float32))
            assert d[0, 0] == 0
            for gi in range(2):
                m, mv = sc.mask(im_id, gi), sc.mask_visib(im_id, gi)
                assert m.dtype == bool
                np.testing.assert_array_equal(m, fx.masks[(im_id, gi)])
                np.testing.assert_array_equal(mv, fx.masks_visib[(im_id, gi)])
    with pytest.raises(FileNotFoundError, match="000099"):
        BopScene(ycbv.scene_dir).rgb(99)


def test_jpg_rgb_is_found(tmp_path):
    fx = write_lmo_like(tmp_path / "lmo")
    p = fx.scene_dir / "rgb" / "000003.png"
    img = cv2.imread(str(p))
    p.unlink()
    cv2.imwrite(str(fx.scene_dir / "rgb" / "000003.jpg"), img)
    sc = BopScene(fx.scene_dir)
    assert sc.rgb_path(3).suffix == ".jpg"
    assert sc.rgb(3).shape == (H, W, 3)


def test_targets_and_filters(ycbv):
    split = BopSplit(ycbv.root, "test")
    all_t = list(split.targets())
    assert [(t.scene_id, t.im_id, t.gt_idx, t.obj_id) for t in all_t] == [
        (48, 1, 0, 13),
        (48, 1, 1, 16),
        (48, 2, 0, 13),
        (48, 2, 1, 16),
    ]
    np.testing.assert_array_equal(all_t[1].pose.t_m, np.array(ycbv.gts[1][1]["cam_t_m2c"]) / 1000)
    assert all_t[1].info.visib_fract == ycbv.gt_infos[1][1]["visib_fract"]
    assert [t.obj_id for t in split.targets(obj_ids=[16])] == [16, 16]
    visible = list(split.targets(min_visib_fract=0.5))
    assert {t.obj_id for t in visible} == {13}
    listed = list(split.targets(targets_file=split.default_targets_path))
    assert [(t.im_id, t.obj_id, t.inst_count) for t in listed] == [(1, 13, 1), (1, 16, 1), (2, 16, 1)]
    assert list(split.targets(scene_ids=[49])) == []


def test_targets_without_ground_truth(tmp_path):
    fx = write_ycbv_like(tmp_path / "ycbv")
    (fx.scene_dir / "scene_gt.json").unlink()
    (fx.scene_dir / "scene_gt_info.json").unlink()
    split = BopSplit(fx.root, "test")
    t = list(split.targets(targets_file=split.default_targets_path))
    assert [(x.im_id, x.obj_id, x.gt_idx, x.pose) for x in t] == [
        (1, 13, None, None),
        (1, 16, None, None),
        (2, 16, None, None),
    ]
    assert list(split.targets()) == []


def test_scene_writers_round_trip(tmp_path):
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    cams = {
        0: CameraInfo(np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]]), 0.1),
        7: CameraInfo(np.eye(3), 1.0, R_w2c=R, t_w2c_m=np.array([0.1, -0.2, 0.7])),
    }
    gts = {0: [GtPose(5, R, np.array([0.0125, -0.03025, 0.8]))], 7: []}
    infos = {0: [GtInfo((1, 2, 30, 40), (3, 4, 10, 20), 1200, 1100, 600, 0.5)], 7: []}
    write_scene_camera(tmp_path / "scene_camera.json", cams)
    write_scene_gt(tmp_path / "scene_gt.json", gts)
    write_scene_gt_info(tmp_path / "scene_gt_info.json", infos)
    raw_gt = json.loads((tmp_path / "scene_gt.json").read_text())
    assert raw_gt["0"][0]["cam_t_m2c"] == [12.5, -30.25, 800.0]  # millimetres on disk
    assert raw_gt["0"][0]["cam_R_m2c"] == R.reshape(-1).tolist()
    assert (tmp_path / "scene_gt.json").read_text().startswith('{\n  "0": [{"cam_R_m2c"')
    assert json.loads((tmp_path / "scene_camera.json").read_text())["7"]["cam_t_w2c"] == [100.0, -200.0, 700.0]
    c = read_scene_camera(tmp_path / "scene_camera.json")
    assert c[0].depth_scale_mm == 0.1 and c[0].R_w2c is None
    np.testing.assert_allclose(c[7].t_w2c_m, [0.1, -0.2, 0.7], rtol=0, atol=1e-15)
    g = read_scene_gt(tmp_path / "scene_gt.json")
    np.testing.assert_array_equal(g[0][0].t_m, np.array([12.5, -30.25, 800.0]) / 1000)
    assert g[7] == [] and g[0][0].obj_id == 5
    assert read_scene_gt_info(tmp_path / "scene_gt_info.json")[0] == infos[0]
    assert not list(tmp_path.glob("*.tmp"))


def test_bad_scene_json_names_file(tmp_path):
    p = tmp_path / "scene_gt.json"
    p.write_text('{"1": [{"cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1], "obj_id": 1}]}')
    with pytest.raises(ValueError, match="scene_gt.json image 1 gt 0"):
        read_scene_gt(p)
    p.write_text("{not json")
    with pytest.raises(ValueError, match="invalid JSON"):
        read_scene_gt(p)


# ----------------------------------------------------------------------------- results
def _results():
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    return [
        PoseResult(48, 1, 13, 0.9, R, np.array([0.0125, -0.03025, 0.8]), 0.25),
        PoseResult(48, 2, 16, 1.0, np.eye(3), np.array([0.1, 0.2, 0.3])),
    ]


def test_results_csv_round_trip(tmp_path):
    p = tmp_path / "dcl_ycbv-test.csv"
    write_results_csv(p, _results())
    lines = p.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert lines[1] == "48,1,13,0.9,0.0 -1.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0,12.5 -30.25 800.0,0.25"
    assert lines[2].endswith(",-1")
    back = read_results_csv(p)
    for a, b in zip(back, _results()):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time_s) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time_s)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_allclose(a.t_m, b.t_m, rtol=0, atol=1e-15)


def test_results_csv_header_and_errors(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t\n")
    with pytest.raises(ValueError, match="header"):
        read_results_csv(p)
    p.write_text(HEADER + "\n48,1,13,0.9,1 0 0 0 1 0 0 0 1,1 2 3,0.1\n48,1,13,0.9,1 0 0 0 1 0 0 1,1 2 3,0.1\n")
    with pytest.raises(ValueError, match=r"r\.csv:3: R must have 9 values"):
        read_results_csv(p)
    p.write_text(HEADER + "\n48,1,13,abc,1 0 0 0 1 0 0 0 1,1 2 3,0.1\n")
    with pytest.raises(ValueError, match=r"r\.csv:2:"):
        read_results_csv(p)


def test_results_writer_appends_and_resumes(tmp_path):
    p = tmp_path / "r.csv"
    r = _results()
    with ResultsWriter(p) as w:
        w.write(r[0])
    with open(p, "a") as f:
        f.write("48,2,16,0.5,1 0 0")  # a crash mid-row
    with ResultsWriter(p) as w:
        assert w.done_images() == {(48, 1)}
        w.write(r[1])
    back = read_results_csv(p)
    assert [(x.im_id, x.obj_id) for x in back] == [(1, 13), (2, 16)]
    assert p.read_text().count(HEADER) == 1


# ----------------------------------------------------------------------------- image io
def test_imageio_errors_and_bytes(tmp_path):
    with pytest.raises(FileNotFoundError):
        imageio.read_rgb(tmp_path / "missing.png")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="bad.png"):
        imageio.read_depth(bad)
    eight = tmp_path / "eight.png"
    cv2.imwrite(str(eight), np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="16-bit"):
        imageio.read_depth(eight)
    d = np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000
    imageio.write_depth(tmp_path / "d.png", d)
    np.testing.assert_array_equal(imageio.read_depth(tmp_path / "d.png"), d)
    np.testing.assert_array_equal(imageio.decode_depth(imageio.encode_depth(d)), d)
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[..., 0] = 200
    assert imageio.decode_rgb(imageio.encode_rgb(rgb))[0, 0].tolist() == [200, 0, 0]
    m = np.eye(3, dtype=bool)
    np.testing.assert_array_equal(imageio.decode_mask(imageio.encode_mask(m)), m)
    with pytest.raises(ValueError):
        imageio.decode_rgb(b"garbage")
    with pytest.raises(ValueError, match="65535"):
        imageio.write_depth(tmp_path / "e.png", np.array([[70000.0]]))


# ----------------------------------------------------------------------------- scene_gt_info from masks
def _strip_gt_info(fx, drop) -> None:
    """Rewrites the fixture's scene_gt_info.json without the fields in ``drop``."""
    raw = {str(i): [{k: v for k, v in e.items() if k not in drop} for e in lst] for i, lst in fx.gt_infos.items()}
    (fx.scene_dir / "scene_gt_info.json").write_text(json.dumps(raw))


def _expected(fx, im_id):
    return [
        GtInfo(
            tuple(e["bbox_obj"]),
            tuple(e["bbox_visib"]),
            e["px_count_all"],
            e["px_count_valid"],
            e["px_count_visib"],
            e["visib_fract"],
        )
        for e in fx.gt_infos[im_id]
    ]


@pytest.mark.parametrize(
    "drop",
    [
        ("visib_fract",),
        ("px_count_visib", "bbox_visib"),
        ("px_count_all", "bbox_obj", "px_count_valid", "visib_fract"),
        "file",
    ],
)
def test_missing_gt_info_fields_are_derived_from_the_masks(tmp_path, drop):
    fx = write_ycbv_like(tmp_path / "ycbv")
    if drop == "file":
        (fx.scene_dir / "scene_gt_info.json").unlink()
    else:
        _strip_gt_info(fx, drop)
    sc = BopScene(fx.scene_dir)
    for im_id in fx.im_ids:
        got = sc.gt_info(im_id)
        want = _expected(fx, im_id)
        for g, w in zip(got, want):
            assert (g.bbox_obj_xywh, g.bbox_visib_xywh, g.px_count_all, g.px_count_valid, g.px_count_visib) == (
                w.bbox_obj_xywh,
                w.bbox_visib_xywh,
                w.px_count_all,
                w.px_count_valid,
                w.px_count_visib,
            )
            assert abs(g.visib_fract - w.visib_fract) < 1e-12
    visible = list(BopSplit(fx.root, "test").targets(min_visib_fract=0.5))
    assert {t.obj_id for t in visible} == {13}


def test_underivable_gt_info_is_a_one_line_error_naming_file_and_field(tmp_path):
    fx = write_ycbv_like(tmp_path / "ycbv")
    _strip_gt_info(fx, ("visib_fract", "px_count_visib"))
    (fx.scene_dir / "mask_visib" / "000001_000000.png").unlink()
    with pytest.raises(ValueError) as e:
        BopScene(fx.scene_dir).gt_info(1)
    msg = str(e.value)
    assert "\n" not in msg and "scene_gt_info.json image 1 gt 0" in msg and "'px_count_visib'" in msg
    assert "mask_visib/000001_000000.png" in msg
    # no file and no masks: the filter that needs them names the file and the field
    (fx.scene_dir / "scene_gt_info.json").unlink()
    import shutil

    shutil.rmtree(fx.scene_dir / "mask_visib")
    split = BopSplit(fx.root, "test")
    assert [t.info for t in split.targets()] == [None] * 4  # nothing to filter: no info needed
    with pytest.raises(ValueError, match=r"scene_gt_info.json: no entry for image 1 gt 0 .*'visib_fract'"):
        split.counted_targets(TargetFilter())


def test_target_filter_is_one_definition_with_reasons(ycbv):
    split = BopSplit(ycbv.root, "test")
    counted, skipped = split.counted_targets()  # visib_fract >= 0.1 and >= 100 visible px
    assert [(t.im_id, t.obj_id) for t in counted] == [(1, 13), (2, 13)]
    assert dict(skipped) == {"px_count_visib < 100": 2}  # the mostly occluded object 16
    everything, none_skipped = split.counted_targets(TargetFilter.everything())
    assert len(everything) == 4 and not none_skipped
    strict, why = split.counted_targets(TargetFilter(0.5, None))
    assert [t.obj_id for t in strict] == [13, 13] and dict(why) == {"visib_fract < 0.5": 2}
    assert TargetFilter().reasons() == ["visib_fract < 0.1", "px_count_visib < 100"]
