"""The client library without a model: retries against scripted fake servers on 127.0.0.1, error
mapping, request building (units), the multi-URL pool and the resumable journal."""

import asyncio
import io
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from clients_support import ScriptedApp, ThreadServer, free_port

from dclpose.clients.balancer import EndpointPool
from dclpose.clients.client import (
    AsyncPoseClient,
    PoseClient,
    PoseConnectionError,
    PoseServiceError,
    PoseTarget,
    RetryPolicy,
    build_pose_request,
    parse_retry_after,
)
from dclpose.clients.journal import JournalError, ResultJournal, read_journal
from dclpose.core.bop.results import HEADER, read_results_csv

H, W = 24, 32
K = [50.0, 0, 15.5, 0, 50.0, 11.5, 0, 0, 1]
FAST = RetryPolicy(max_attempts=3, backoff_s=0.01, max_backoff_s=0.02)


def frame():
    rgb = np.full((H, W, 3), 100, np.uint8)
    depth = np.zeros((H, W), np.uint16)
    depth[8:16, 10:20] = 500
    mask = depth > 0
    return rgb, depth, mask


def problem(code: str, status: int, detail: str = "it failed", field=None, request_id="srv-id") -> bytes:
    body = {
        "type": f"/problems/{code}",
        "code": code,
        "status": status,
        "title": code.replace("_", " "),
        "detail": detail,
        "instance": "/v1/pose",
        "request_id": request_id,
    }
    if field:
        body["field"] = field
    return json.dumps(body).encode()


PROBLEM = {"content-type": "application/problem+json"}
JSON = {"content-type": "application/json"}


def answer(t_unit="mm", request_id="rid-1") -> bytes:
    t = [10.0, -20.0, 500.0] if t_unit == "mm" else [0.01, -0.02, 0.5]
    return json.dumps(
        {
            "request_id": request_id,
            "model_version": "fake-1",
            "results": [
                {
                    "object_id": 1,
                    "mask": "mask_0",
                    "R": np.eye(3).tolist(),
                    "t": t,
                    "t_unit": t_unit,
                    "quat_wxyz": [1, 0, 0, 0],
                    "confidence": 0.8,
                    "fit_score": 0.9,
                    "fit_threshold_mm": 5.0,
                    "n_points": 80,
                    "warnings": [{"code": "near_border", "message": "touches the edge"}],
                    "error": None,
                }
            ],
            "timing_ms": {"decode": 1, "preprocess": 1, "queue": 0, "inference": 5, "postprocess": 1, "total": 8},
        }
    ).encode()


def pose_call(client, **kw):
    rgb, depth, mask = frame()
    return client.pose(rgb, depth, K, [PoseTarget(1, mask)], depth_scale_mm=1.0, **kw)


# ----------------------------------------------------------------------------- retries
def test_503_with_retry_after_is_retried_after_the_wait_then_answers():
    app = ScriptedApp(
        [
            (503, {**PROBLEM, "Retry-After": "1"}, problem("queue_full", 503)),
            (503, {**PROBLEM, "Retry-After": "1"}, problem("queue_full", 503)),
            (200, JSON, answer()),
        ]
    )
    with ThreadServer(app) as srv, PoseClient(srv.url, retry=RetryPolicy(max_attempts=4)) as c:
        a = pose_call(c, request_id="mine-1")
    assert [p for _, p, _ in app.requests] == ["/v1/pose"] * 3
    assert {h["x-request-id"] for _, _, h in app.requests} == {"mine-1"}  # one id for all attempts
    gaps = np.diff(app.times)
    assert np.all(gaps >= 0.95) and np.all(gaps < 3.0), gaps  # Retry-After honoured, with little jitter
    assert a.attempts == 3 and a.model_version == "fake-1"
    r = a.results[0]
    np.testing.assert_allclose(r.t_m, [0.01, -0.02, 0.5])  # mm answer -> metres
    assert r.R.shape == (3, 3) and r.quat_wxyz.shape == (4,) and r.fit_threshold_m == pytest.approx(0.005)
    assert [w.code for w in r.warnings] == ["near_border"] and r.ok


def test_retries_are_bounded_and_the_last_error_is_raised():
    app = ScriptedApp([(503, {**PROBLEM, "Retry-After": "0"}, problem("queue_full", 503, request_id="srv-9"))])
    with ThreadServer(app) as srv, PoseClient(srv.url, retry=FAST) as c:
        with pytest.raises(PoseServiceError) as e:
            pose_call(c)
    assert len(app.requests) == 3
    err = e.value
    assert (err.status, err.code, err.request_id, err.attempts, err.retry_after_s) == (503, "queue_full", "srv-9", 3, 0)


def test_permanent_503_and_4xx_are_not_retried():
    app = ScriptedApp([(503, PROBLEM, problem("object_unavailable", 503))])
    with ThreadServer(app) as srv, PoseClient(srv.url, retry=FAST) as c:
        with pytest.raises(PoseServiceError) as e:
            pose_call(c)
        assert e.value.code == "object_unavailable" and len(app.requests) == 1
    app = ScriptedApp([(422, PROBLEM, problem("too_few_points", 422, "only 12 pixels", "targets[0]"))])
    with ThreadServer(app) as srv, PoseClient(srv.url, retry=FAST) as c:
        with pytest.raises(PoseServiceError) as e:
            pose_call(c)
    err = e.value
    assert (err.status, err.code, err.detail, err.field, err.request_id) == (
        422,
        "too_few_points",
        "only 12 pixels",
        "targets[0]",
        "srv-id",
    )
    assert len(app.requests) == 1


def test_async_client_retries_429_and_converts_units():
    app = ScriptedApp([(429, {**PROBLEM, "Retry-After": "0"}, problem("queue_full", 429)), (200, JSON, answer("m"))])

    async def go(url):
        async with AsyncPoseClient(url, retry=FAST, api_key="k3y") as c:
            rgb, depth, mask = frame()
            a = await c.pose(rgb, depth.astype(np.float32) / 1000, K, [(1, mask)])
            return a, await c.live()

    with ThreadServer(app) as srv:
        a, live = asyncio.run(go(srv.url))
    assert a.attempts == 2 and live  # /livez answers 200 from the script's last entry
    np.testing.assert_allclose(a.results[0].t_m, [0.01, -0.02, 0.5])
    assert app.requests[0][2]["authorization"] == "Bearer k3y"


def test_connection_refused_is_retried_then_raised_as_a_connection_error():
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    t0 = time.monotonic()
    with PoseClient(url, retry=FAST, timeout=2) as c:
        with pytest.raises(PoseConnectionError) as e:
            pose_call(c)
        assert not c.live() and not c.ready()
    assert e.value.status is None and e.value.code == "connection_error" and e.value.attempts == 3
    assert e.value.not_sent and time.monotonic() - t0 < 5


def test_non_problem_errors_and_retry_after_dates_are_mapped():
    app = ScriptedApp([(502, {"content-type": "text/html"}, b"<html>bad gateway</html>")])
    with ThreadServer(app) as srv, PoseClient(srv.url, retry=FAST) as c:
        with pytest.raises(PoseServiceError) as e:
            c.objects()
    assert (e.value.status, e.value.code) == (502, "http_502") and "bad gateway" in e.value.detail
    assert e.value.request_id == app.requests[0][2]["x-request-id"]  # the id the client sent
    assert parse_retry_after("3") == 3.0 and parse_retry_after(None) is None and parse_retry_after("soon") is None
    assert 0 <= parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") < 1  # in the past: no wait


def test_policy_backoff_is_exponential_capped_and_jittered():
    import random

    p = RetryPolicy(max_attempts=10, backoff_s=0.1, max_backoff_s=0.5, max_retry_after_s=2.0)
    rng = random.Random(0)
    waits = [[p.delay_s(k, None, rng) for _ in range(200)] for k in (1, 2, 3, 6)]
    assert max(waits[0]) <= 0.1 and max(waits[1]) <= 0.2 and max(waits[2]) <= 0.4 and max(waits[3]) <= 0.5
    assert min(waits[3]) < 0.1 < max(waits[3])  # full jitter
    assert 2.0 <= p.delay_s(1, 30.0, rng) <= 2.2  # Retry-After capped
    assert 1.0 <= p.delay_s(1, 1.0, rng) <= 1.1


# ----------------------------------------------------------------------------- requests
def test_pose_request_names_every_unit_and_refuses_ambiguous_depth():
    rgb, depth, mask = frame()
    files = build_pose_request(
        rgb,
        depth,
        np.reshape(K, (3, 3)),
        [PoseTarget(5, mask, (1, 2, 3, 4)), (7, "m")],
        depth_scale_mm=0.1,
        masks={"m": mask},
        seed=3,
        partial=True,
        t_unit="mm",
    )
    spec = json.loads(files["request"][1])
    assert spec["depth_unit"] == "scaled" and spec["depth_scale_mm"] == 0.1 and spec["K"] == K
    assert spec["targets"] == [
        {"object_id": 5, "mask": "mask_0", "bbox_xywh": [1, 2, 3, 4]},
        {"object_id": 7, "mask": "m"},
    ]
    assert spec["options"] == {"t_unit": "mm", "seed": 3, "partial": True}
    assert {"rgb", "depth", "mask_0", "m"} <= files.keys()
    f = build_pose_request(rgb, depth.astype(np.float32) / 1000, K, [(1, mask)])
    assert json.loads(f["request"][1])["depth_unit"] == "m" and "depth_scale_mm" not in json.loads(f["request"][1])
    assert np.load(io.BytesIO(f["depth"][1])).dtype == np.float32
    with pytest.raises(ValueError, match="depth_scale_mm"):
        build_pose_request(rgb, depth, K, [(1, mask)])  # uint16 without its scale
    with pytest.raises(ValueError, match="metres"):
        build_pose_request(rgb, depth.astype(np.float32), K, [(1, mask)], depth_scale_mm=1.0)
    with pytest.raises(ValueError, match="dtype"):
        build_pose_request(rgb, depth.astype(np.uint8), K, [(1, mask)], depth_scale_mm=1.0)
    with pytest.raises(ValueError, match="K"):
        build_pose_request(rgb, depth, [1, 2, 3], [(1, mask)], depth_scale_mm=1.0)
    with pytest.raises(ValueError, match="not in masks"):
        build_pose_request(rgb, depth, K, [(1, "nope")], depth_scale_mm=1.0)


def _sent(files, part):
    data = files[part][1]
    if data.startswith(b"\x93NUMPY"):
        return np.load(io.BytesIO(data))
    from dclpose.core.imageio import decode_depth, decode_mask, decode_rgb

    return {"rgb": decode_rgb, "depth": decode_depth}.get(part, decode_mask)(data)


def test_pose_request_is_cut_to_the_targets_union_box_by_default():
    from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb

    H2, W2 = 120, 160
    rgb = np.arange(H2 * W2 * 3, dtype=np.uint32).reshape(H2, W2, 3).astype(np.uint8)
    depth = np.zeros((H2, W2), np.uint16)
    a, b = np.zeros((H2, W2), bool), np.zeros((H2, W2), bool)
    a[40:50, 30:45], b[60:70, 90:100] = True, True
    depth[a | b] = 700
    files = build_pose_request(rgb, depth, K, [(1, a), (2, b)], depth_scale_mm=1.0)
    spec = json.loads(files["request"][1])
    assert spec["crop_offset_xy"] == [30 - 16, 40 - 16]  # the union box, 16 px around
    cut = (slice(24, 86), slice(14, 116))
    np.testing.assert_array_equal(_sent(files, "depth"), depth[cut])
    assert _sent(files, "depth").dtype == np.uint16 and files["depth"][0] == "depth.npy"
    np.testing.assert_array_equal(_sent(files, "rgb"), rgb[cut])
    np.testing.assert_array_equal(_sent(files, "mask_0"), a[cut])
    np.testing.assert_array_equal(_sent(files, "mask_1"), b[cut])
    # the margin is clipped at the image edge; an offset given is added to
    edge = np.zeros((H2, W2), bool)
    edge[0:5, 150:160] = True
    f = build_pose_request(rgb, depth, K, [(1, edge)], depth_scale_mm=1.0, crop_offset_xy=(100, 50), crop_margin_px=3)
    assert json.loads(f["request"][1])["crop_offset_xy"] == [100 + 147, 50]
    assert _sent(f, "depth").shape == (8, 13)
    # a bbox-only target (the mask is everything): cut to the box as the service cuts the mask
    everything = np.ones((H2, W2), bool)
    f = build_pose_request(
        rgb, depth, K, [PoseTarget(3, everything, (20.5, 10.0, 30.0, 20.0))], depth_scale_mm=1.0, crop_margin_px=0
    )
    spec = json.loads(f["request"][1])
    assert spec["crop_offset_xy"] == [20, 10] and spec["targets"][0]["bbox_xywh"] == [20.5, 10.0, 30.0, 20.0]
    assert _sent(f, "mask_0").shape == (20, 31)  # columns floor(20.5)..ceil(50.5), rows 10..30
    # encoded inputs are decoded and cut too; depth_format="png" sends a 16-bit PNG
    f = build_pose_request(
        encode_rgb(rgb), encode_depth(depth), K, [(1, encode_mask(a))], depth_scale_mm=1.0, depth_format="png"
    )
    assert f["depth"][0] == "depth.png" and _sent(f, "depth").shape == (10 + 32, 15 + 32)
    np.testing.assert_array_equal(_sent(f, "rgb"), rgb[24:66, 14:61])
    # crop=False: as given
    f = build_pose_request(rgb, depth, K, [(1, a)], depth_scale_mm=1.0, crop=False)
    assert "crop_offset_xy" not in json.loads(f["request"][1]) and _sent(f, "depth").shape == (H2, W2)
    with pytest.raises(ValueError, match="depth_format"):
        build_pose_request(rgb, depth, K, [(1, a)], depth_scale_mm=1.0, depth_format="tiff")


def test_a_frame_the_client_cannot_cut_is_sent_as_given_for_the_service_to_judge():
    from dclpose.core.imageio import encode_depth, encode_mask

    rgb, depth, mask = frame()
    for kw in (
        dict(rgb=b"not an image"),  # undecodable: the service says corrupt_image
        dict(targets=[(1, np.zeros((H, W), bool))]),  # no masked pixel: empty_mask
        dict(targets=[(1, np.ones((H // 2, W), bool))]),  # sizes disagree: shape_mismatch
        dict(targets=[PoseTarget(1, mask, (float("nan"), 0, 5, 5))]),  # invalid box: validation_error
        dict(depth=encode_mask(depth > 0)),  # an 8-bit depth PNG: bad_depth_dtype
    ):
        args = dict(rgb=rgb, depth=depth, K=K, targets=[(1, mask)], depth_scale_mm=1.0) | kw
        f = build_pose_request(**args)
        assert "crop_offset_xy" not in json.loads(f["request"][1])
        if isinstance(args["rgb"], bytes):
            assert f["rgb"][1] == args["rgb"]
    # uint16 .npy bytes are 'scaled' depth (they need a scale); float .npy bytes are metres
    u16 = io.BytesIO()
    np.save(u16, depth)
    f = build_pose_request(rgb, u16.getvalue(), K, [(1, mask)], depth_scale_mm=0.1, crop=False)
    spec = json.loads(f["request"][1])
    assert spec["depth_unit"] == "scaled" and spec["depth_scale_mm"] == 0.1 and f["depth"][1] == u16.getvalue()
    with pytest.raises(ValueError, match="depth_scale_mm"):
        build_pose_request(rgb, u16.getvalue(), K, [(1, mask)])
    assert encode_depth(depth)  # PNG bytes still need the scale too
    with pytest.raises(ValueError, match="depth_scale_mm"):
        build_pose_request(rgb, encode_depth(depth), K, [(1, mask)])


def test_pool_spreads_over_urls_and_avoids_a_dead_one():
    a, b = ScriptedApp([(200, JSON, answer())]), ScriptedApp([(200, JSON, answer())])
    rgb, depth, mask = frame()
    kw = dict(rgb=rgb, depth=depth, K=K, targets=[(1, mask)], depth_scale_mm=1.0)
    with ThreadServer(a) as sa, ThreadServer(b) as sb:
        pool = EndpointPool([sa.url, sb.url], retry=FAST, strategy="round-robin")
        urls = [pool.pose(**kw)[1] for _ in range(4)]
        pool.close()
        assert urls == [sa.url, sb.url, sa.url, sb.url]
        dead = f"http://127.0.0.1:{free_port()}"
        pool = EndpointPool([dead, sa.url], retry=RetryPolicy(max_attempts=3, backoff_s=0.5, max_backoff_s=0.5))
        got = [pool.pose(**kw) for _ in range(4)]
        pool.close()
    assert all(url == sa.url for _, url in got)
    assert pool.endpoints[0].calls == 1  # marked down after its failure, then avoided
    assert sorted(a.attempts for a, _ in got) == [1, 1, 1, 2]  # one retry, at once to the live URL


# ----------------------------------------------------------------------------- journal
def _rec(im: int) -> dict:
    return {"scene_id": 0, "im_id": im, "frame": f"f{im}", "status": "ok"}


ROWS = {i: [f"0,{i},{o},0.5,1 0 0 0 1 0 0 0 1,1.5 2.5 {400 + o},0.01" for o in (1, 5)] for i in range(3)}


def _expected(ims) -> str:
    return "\n".join([HEADER] + [r for i in ims for r in ROWS[i]]) + "\n"


def test_journal_resumes_from_every_state_a_kill_can_leave(tmp_path):
    jl, csv = tmp_path / "r.jsonl", tmp_path / "r.csv"
    with ResultJournal(jl, csv) as j:
        j.append(_rec(0), ROWS[0])
        j.append(_rec(1), ROWS[1])
        with pytest.raises(JournalError):
            ResultJournal(jl, csv)  # a second run on the same outputs is refused
    full = csv.read_text()
    assert full == _expected([0, 1])
    # killed while writing image 1's CSV rows: half of them on disk
    csv.write_text(full[: len(full) - 30])
    with ResultJournal(jl, csv) as j:
        assert set(j.done) == {(0, 0), (0, 1)} and j.repaired == "appended"
    assert csv.read_text() == full
    # killed between the journal line and the CSV rows, with a half-written journal line after it
    csv.write_text(_expected([0]))
    with open(jl, "ab") as f:
        f.write(b'{"scene_id": 0, "im_id": 2, "csv_r')
    with ResultJournal(jl, csv) as j:
        assert set(j.done) == {(0, 0), (0, 1)}
        j.append(_rec(2), ROWS[2])
    assert csv.read_text() == _expected([0, 1, 2])
    assert [r["im_id"] for r in read_journal(jl)] == [0, 1, 2]
    assert [(r.im_id, r.obj_id) for r in read_results_csv(csv)] == [(i, o) for i in range(3) for o in (1, 5)]
    # killed before the header was complete
    jl2, csv2 = tmp_path / "s.jsonl", tmp_path / "s.csv"
    csv2.write_text(HEADER[:10])
    ResultJournal(jl2, csv2).close()
    assert csv2.read_text() == HEADER + "\n"


def test_journal_refuses_a_csv_it_did_not_write_unless_asked_to_rebuild(tmp_path):
    jl, csv = tmp_path / "r.jsonl", tmp_path / "r.csv"
    with ResultJournal(jl, csv) as j:
        j.append(_rec(0), ROWS[0])
    csv.write_text(_expected([0, 1]))  # rows the journal does not know
    with pytest.raises(JournalError, match="does not match"):
        ResultJournal(jl, csv)
    with ResultJournal(jl, csv, rebuild_csv=True) as j:
        assert j.repaired == "rewritten"
    assert csv.read_text() == _expected([0])
    with open(jl, "ab") as f:  # a corrupt line in the middle is not a crash: refuse
        f.write(b"garbage\n" + json.dumps({**_rec(1), "csv_rows": []}).encode() + b"\n")
    with pytest.raises(JournalError, match="corrupt"):
        ResultJournal(jl, csv)
    assert os.path.getsize(jl) > 0


def test_the_demo_defaults_point_at_the_bundled_model():
    # `make demo` runs the demo with no flags: its defaults must name the committed artefacts
    from dclpose.clients import demo

    repo = Path(__file__).resolve().parents[1]
    assert demo.DEFAULT_ARTIFACTS == repo / "artifacts" / "demo"
    assert (demo.DEFAULT_ARTIFACTS / "manifest.json").is_file()
    assert demo.DEFAULT_FRAMES.parent == repo / "data"
