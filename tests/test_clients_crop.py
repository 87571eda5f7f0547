"""The client crops by default, and the real service answers the crop exactly as it answers the
whole frame: same R, t, confidence, points and warnings (a random-init tiny model on a rendered BOP
frame, served by the real app with uvicorn on 127.0.0.1; the recipe of tests/test_service_e2e.py).

Covered: several targets (their union box), a bbox-only target (a mask that covers the whole image,
cut by its ``bbox_xywh``), encoded inputs (PNG bytes, decoded and cut by the client), uint16 depth as
a raw .npy or a PNG, and images that are already a crop (an offset the client adds to)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from clients_support import ThreadServer, build_artefacts, real_service_app, wait_ready

from dclpose.clients.client import PoseClient, PoseTarget, build_pose_request
from dclpose.core.bop.scene import BopScene
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb

pytestmark = pytest.mark.slow
MIN_PX = 60


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory):
    return build_artefacts(tmp_path_factory.mktemp("crop"), n_frames=2)


@pytest.fixture(scope="module")
def service(artefacts):
    with ThreadServer(real_service_app(artefacts)) as srv:
        wait_ready(srv.url, timeout_s=60)
        yield srv.url


def frame(root, im_index=0):
    scene = BopScene(root / "test" / "000000")
    im = scene.im_ids()[im_index]
    cam = scene.camera(im)
    targets, seen = [], set()
    for k, gt in enumerate(scene.gt(im)):
        m = scene.mask_visib(im, k)
        if m.sum() >= MIN_PX and gt.obj_id not in seen:
            seen.add(gt.obj_id)
            targets.append(PoseTarget(gt.obj_id, m))
    assert len(targets) >= 2, "the rendered frame should show at least two objects"
    return scene.rgb(im), scene.depth_raw(im), cam, targets


def assert_same_answer(a, b):
    assert len(a.results) == len(b.results)
    for r, s in zip(a.results, b.results):
        assert r.ok and s.ok and r.object_id == s.object_id
        np.testing.assert_allclose(r.R, s.R, rtol=0, atol=1e-9)
        np.testing.assert_allclose(r.t_m, s.t_m, rtol=0, atol=1e-9)
        assert r.confidence == pytest.approx(s.confidence, abs=1e-9)
        assert r.n_points == s.n_points and r.fit_score == pytest.approx(s.fit_score, abs=1e-12)
        assert [w.code for w in r.warnings] == [w.code for w in s.warnings]


def request_spec(files) -> dict:
    return json.loads(files["request"][1])


def test_a_cropped_request_answers_exactly_as_the_whole_frame(service, artefacts):
    rgb, depth, cam, targets = frame(artefacts)
    kw = dict(depth_scale_mm=cam.depth_scale_mm, seed=3, t_unit="mm")
    cropped = build_pose_request(rgb, depth, cam.K, targets, **kw)
    spec = request_spec(cropped)
    x0, y0 = spec["crop_offset_xy"]
    sent = np.load(__import__("io").BytesIO(cropped["depth"][1]))
    assert sent.dtype == np.uint16 and spec["depth_unit"] == "scaled"  # raw uint16 .npy by default
    sent_rgb = np.load(__import__("io").BytesIO(cropped["rgb"][1]))  # and raw uint8 (H, W, 3) colour
    assert cropped["rgb"][0] == "rgb.npy" and sent_rgb.dtype == np.uint8 and sent_rgb.shape == (*sent.shape, 3)
    h, w = sent.shape
    assert np.array_equal(sent_rgb, rgb[int(y0) : int(y0) + h, int(x0) : int(x0) + w])
    assert h * w < depth.size  # really cut
    # the union box of the masks + 16 px, clipped to the image
    rows = np.flatnonzero(np.any([t.mask.any(axis=1) for t in targets], axis=0))
    cols = np.flatnonzero(np.any([t.mask.any(axis=0) for t in targets], axis=0))
    assert (y0, x0) == (max(rows[0] - 16, 0), max(cols[0] - 16, 0))
    assert (y0 + h, x0 + w) == (min(rows[-1] + 17, depth.shape[0]), min(cols[-1] + 17, depth.shape[1]))
    with PoseClient(service) as c:
        whole = c.pose(rgb, depth, cam.K, targets, crop=False, **kw)
        crop = c.pose(rgb, depth, cam.K, targets, **kw)  # the default
        crop_png = c.pose(rgb, depth, cam.K, targets, depth_format="png", rgb_format="png", **kw)
        whole_npy = c.pose(rgb, depth, cam.K, targets, crop=False, rgb_format=".NPY", **kw)
        as_bytes = c.pose(
            encode_rgb(rgb),
            encode_depth(depth),
            cam.K,
            [PoseTarget(t.object_id, encode_mask(t.mask)) for t in targets],
            **kw,
        )  # encoded inputs: decoded and cut by the client
    for other in (crop, crop_png, whole_npy, as_bytes):
        assert_same_answer(whole, other)
    png = build_pose_request(rgb, depth, cam.K, targets, rgb_format="png", **kw)["rgb"]
    assert png[0] == "rgb.png" and png[1].startswith(b"\x89PNG")
    with pytest.raises(ValueError, match="rgb_format"):
        build_pose_request(rgb, depth, cam.K, targets, rgb_format="tiff", **kw)
    assert "crop_offset_xy" not in request_spec(build_pose_request(rgb, depth, cam.K, targets, crop=False, **kw))


def test_a_bbox_only_target_is_cropped_to_its_box(service, artefacts):
    """A detector gives boxes only: the mask is the whole image and bbox_xywh cuts it (as the service
    cuts it); the client crops to the box, not to the all-ones mask."""
    rgb, depth, cam, targets = frame(artefacts)
    t = targets[0]
    r, c = np.nonzero(t.mask)
    box = [float(c.min()) - 2.5, float(r.min()) - 3.0, float(c.max() - c.min()) + 6.0, float(r.max() - r.min()) + 6.0]
    everything = np.ones(depth.shape, bool)
    target = PoseTarget(t.object_id, everything, box)
    kw = dict(depth_scale_mm=cam.depth_scale_mm, seed=1, partial=True)
    files = build_pose_request(rgb, depth, cam.K, [target], crop_margin_px=4, **kw)
    x0, y0 = request_spec(files)["crop_offset_xy"]
    sent = np.load(__import__("io").BytesIO(files["depth"][1]))
    assert (x0, y0) == (max(np.floor(box[0]) - 4, 0), max(np.floor(box[1]) - 4, 0))
    assert sent.shape[1] <= np.ceil(box[2]) + 1 + 8 and sent.shape[0] <= np.ceil(box[3]) + 1 + 8
    with PoseClient(service) as cl:
        whole = cl.pose(rgb, depth, cam.K, [target], crop=False, **kw)
        crop = cl.pose(rgb, depth, cam.K, [target], crop_margin_px=4, **kw)
    assert_same_answer(whole, crop)


def test_images_that_are_already_a_crop_are_cut_further(service, artefacts):
    rgb, depth, cam, targets = frame(artefacts, 1)
    off = (7, 5)  # the caller's images start at (7, 5) of the full image
    cut = (slice(off[1], None), slice(off[0], None))
    tg = [PoseTarget(t.object_id, t.mask[cut]) for t in targets]
    kw = dict(depth_scale_mm=cam.depth_scale_mm, crop_offset_xy=off, seed=2)
    files = build_pose_request(rgb[cut], depth[cut], cam.K, tg, **kw)
    x0, y0 = request_spec(files)["crop_offset_xy"]
    assert x0 >= off[0] and y0 >= off[1]
    with PoseClient(service) as c:
        whole = c.pose(rgb[cut], depth[cut], cam.K, tg, crop=False, **kw)
        crop = c.pose(rgb[cut], depth[cut], cam.K, tg, **kw)
        full = c.pose(
            rgb,
            depth,
            cam.K,
            [PoseTarget(t.object_id, t.mask) for t in targets],
            seed=2,
            depth_scale_mm=cam.depth_scale_mm,
            crop=False,
        )
    assert_same_answer(whole, crop)
    assert_same_answer(full, crop)  # and both are the full frame's answer


def test_the_graph_vs_service_benchmark_runs_against_a_real_service(service, artefacts, tmp_path):
    """bench/graph_vs_service.py end to end on the tiny model (service_bench.py once rotted unnoticed):
    its ratios are the medians it reports, and the service's stages add up to less than its total."""
    from bench_support import load_bench

    out = tmp_path / "gvs.json"
    argv = ["--artifacts", str(artefacts / "art"), "--bop", str(artefacts / "test" / "000000"), "--url", service]
    assert (
        load_bench("graph_vs_service").main(
            [*argv, "--threads", "1", "--rounds", "2", "--per-round", "2", "--json", str(out)]
        )
        == 0
    )
    res = json.loads(out.read_text())
    assert res["graph_p50_ms"] > 0 and res["e2e_p50_ms"] > 0
    assert res["e2e_over_graph"] == pytest.approx(res["e2e_p50_ms"] / res["graph_p50_ms"], rel=1e-3)
    stages = res["server_timing_p50_ms"]
    assert res["inference_over_graph"] == pytest.approx(stages["inference"] / res["graph_p50_ms"], rel=1e-3)
    assert stages["inference"] > 0 and stages["total"] >= stages["inference"]


def test_the_service_benchmark_runs_end_to_end(artefacts, tmp_path):
    """bench/service_bench.py on the tiny model, every step at its shortest: it crashed at its first
    step for days once (an API it called had changed) without any test noticing."""
    from bench_support import load_bench

    out = tmp_path / "sb"
    argv = ["--artifacts", str(artefacts / "art"), "--data", str(artefacts), "--split", "test", "--threads", "1"]
    argv += ["--configs", "1:0", "--duration", "1", "--short-duration", "1", "--overload-duration", "1"]
    argv += ["--overload-clients", "4", "--repeats", "2", "--min-px", str(MIN_PX), "--out", str(out)]
    assert load_bench("service_bench").main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    points = res["configs"][0]["points"]
    assert [p["clients"] for p in points] == [1, 4, 16]
    assert all(p["requests_ok"] > 0 and set(p["status_counts"]) == {"200"} for p in points)
    assert res["raw_after_c1"] and res["overload"]["alive_after"]
    assert "end-to-end / pose graph" in (out / "tables.md").read_text()
