"""Memory and concurrency bounds of the pose service: image sizes and decoded bytes checked from the
headers before decoding, the per-target preprocessing bound, the in-flight memory pool, the onboarding
slot, and the settings that wire them. bench/memory_probe.py measures the same bounds on a real
uvicorn (docs/API.md, "Memory")."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_service_support import (
    N_OBS,
    H,
    K,
    W,
    box_ply_bytes,
    fake_engine,
    frame_arrays,
    multipart,
    npy_bytes,
    patch_features,
    spec,
)

import dclpose.runtime.frames
from dclpose.api.models import FrameSpec
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb
from dclpose.core.preprocess import preprocess_crop
from dclpose.runtime.catalog import CatalogEntry
from dclpose.runtime.frames import decode_frame, decoded_bytes
from dclpose.runtime.pipeline import PREPROCESS_BYTES_PX, WarningLimits, prepare_target
from dclpose.service.deps import get_engine
from dclpose.service.loader import engine_config
from dclpose.service.main import create_app
from dclpose.service.problems import MEDIA_TYPE, PoseError
from dclpose.service.settings import Settings


def make_client(tmp_path, **engine_kw):
    app = create_app(Settings(max_upload_bytes=8_000_000))
    engine = fake_engine(tmp_path, metrics=app.state.metrics, **engine_kw)
    app.dependency_overrides[get_engine] = lambda: engine
    return app, engine


def problem(r, status, code, field=None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(MEDIA_TYPE)
    body = r.json()
    assert body["code"] == code, body
    if field is not None:
        assert body.get("field") == field, body
    return body


def many_masks(n: int) -> tuple[dict, dict]:
    _, _, mask = frame_arrays()
    m = encode_mask(mask)
    req = spec(targets=[{"object_id": 1, "mask": f"mask_{i}"} for i in range(n)])
    return req, {f"mask_{i}": m for i in range(n)}


@pytest.fixture
def no_decoding(monkeypatch):
    """Fails the test if any image is decoded."""

    def boom(*a, **k):
        raise AssertionError("an image was decoded")

    for name in ("decode_rgb", "decode_depth", "decode_mask"):
        monkeypatch.setattr(dclpose.runtime.frames, name, boom)


def test_defaults_fit_the_shipped_memory_limit():
    s = Settings()
    assert s.max_image_pixels == 4096 * 3072
    assert s.max_decoded_mb == 128 and s.memory_pool_mb == 384
    # the largest image: rgb + depth + one mask fits one request's budget
    assert s.max_image_pixels * (3 + 2 + 1) <= s.max_decoded_mb * 2**20
    # the pool holds at least one request at both of its limits (decoded + preprocessing)
    assert 2 * s.max_decoded_mb <= s.memory_pool_mb
    c = engine_config(Settings(max_decoded_mb=10, memory_pool_mb=30, memory_wait_s=0.5, max_concurrent_onboarding=2))
    assert (c.max_decoded_bytes, c.memory_pool_bytes, c.memory_wait_s, c.max_concurrent_onboarding) == (
        10 * 2**20,
        30 * 2**20,
        0.5,
        2,
    )


def test_decoded_bytes_from_the_headers_alone(no_decoding):
    rgb, depth, mask = frame_arrays()
    req, masks = many_masks(3)
    fs = FrameSpec.model_validate(req)
    total, px = decoded_bytes(fs, encode_rgb(rgb), encode_depth(depth), masks, 10**9)
    assert px == H * W and total == H * W * (3 + 2 + 3)
    # float32 .npy depth counts 4 bytes a pixel; a mask named twice counts once
    req2 = spec(
        depth_unit="m",
        depth_scale_mm=None,
        targets=[{"object_id": 1, "mask": "mask_0"}, {"object_id": 2, "mask": "mask_0"}],
    )
    total, _ = decoded_bytes(
        FrameSpec.model_validate(req2),
        encode_rgb(rgb),
        npy_bytes(depth.astype(np.float32) / 1000),
        {"mask_0": masks["mask_0"]},
        10**9,
    )
    assert total == H * W * (3 + 4 + 1)


def test_too_many_decoded_bytes_is_refused_before_decoding(tmp_path, no_decoding):
    budget = H * W * (3 + 2 + 2)  # rgb + depth + two masks
    app, engine = make_client(tmp_path, max_decoded_bytes=budget)
    req, masks = many_masks(3)
    with TestClient(app) as c:
        body = problem(c.post("/v1/pose", files=multipart(req, masks=masks)), 422, "image_too_large", "body")
        assert "POSE_MAX_DECODED_MB" in body["detail"] and "3 masks" in body["detail"]
    engine.close()


def test_one_image_over_the_pixel_limit_is_refused_before_decoding(tmp_path, no_decoding):
    app, engine = make_client(tmp_path, max_image_pixels=H * W - 1)
    with TestClient(app) as c:
        body = problem(c.post("/v1/pose", files=multipart()), 422, "image_too_large", "rgb")
        assert "POSE_MAX_IMAGE_PIXELS" in body["detail"]
    engine.close()


def test_header_sizes_that_disagree_are_refused_before_decoding(tmp_path, no_decoding):
    app, engine = make_client(tmp_path)
    small = encode_mask(np.ones((H // 2, W), bool))
    with TestClient(app) as c:
        problem(c.post("/v1/pose", files=multipart(masks={"mask_0": small})), 422, "shape_mismatch", "targets[0].mask")
    engine.close()


def test_the_issue_request_is_refused_from_its_headers(tmp_path, no_decoding):
    """4096 x 4096 all-zero rgb, depth and 64 masks (the hostile run's 1.1 MB request): refused by
    the pixel limit, and with the limit raised, by the decoded-bytes budget; nothing decoded."""
    n = 4096
    zeros_rgb = encode_rgb(np.zeros((n, n, 3), np.uint8))
    zeros_depth = encode_depth(np.zeros((n, n), np.uint16))
    m = encode_mask(np.zeros((n, n), bool))
    req = spec(targets=[{"object_id": 1, "mask": f"mask_{i}"} for i in range(64)])
    masks = {f"mask_{i}": m for i in range(64)}
    fs = FrameSpec.model_validate(req)
    with pytest.raises(PoseError) as e:
        decode_frame(fs, zeros_rgb, zeros_depth, masks, Settings().max_image_pixels, 128 * 2**20)
    assert e.value.kind == "image_too_large" and e.value.field == "rgb"
    with pytest.raises(PoseError) as e:
        decode_frame(fs, zeros_rgb, zeros_depth, masks, n * n, 128 * 2**20)
    assert e.value.kind == "image_too_large" and e.value.field == "body" and "64 masks" in e.value.detail


def test_a_target_is_preprocessed_on_its_masks_box_with_the_same_result():
    rgb, depth, mask = frame_arrays()
    fs = FrameSpec.model_validate(spec(crop_offset_xy=[7, 3]))
    frame = decode_frame(fs, encode_rgb(rgb), encode_depth(depth), {"mask_0": encode_mask(mask)}, 10**9)
    entry = CatalogEntry(1, "export", "ok", patch_features(1), 0.1)
    prep = prepare_target(frame, 0, entry, N_OBS, 0, WarningLimits(), max_work_bytes=128 * 2**20)
    full = preprocess_crop(rgb, depth, 1.0, mask, np.reshape(K, (3, 3)), 0.1, N_OBS, (7.0, 3.0), 0)
    np.testing.assert_allclose(prep.cloud.points_cam_m, full.points_cam_m, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(prep.cloud.colors, full.colors)
    assert prep.cloud.n_valid == full.n_valid


def test_a_mask_box_too_large_to_preprocess_is_refused(tmp_path):
    _, _, mask = frame_arrays()
    mask[2, 2] = True  # one stray pixel: the box grows to 27 x 35 px
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    area = (rows[-1] - rows[0] + 1) * (cols[-1] - cols[0] + 1)
    assert area * PREPROCESS_BYTES_PX > H * W * 6  # over the work bound, under the decoded one
    masks = {"mask_0": encode_mask(mask)}
    app, engine = make_client(tmp_path, max_decoded_bytes=int(area * PREPROCESS_BYTES_PX) - 1)
    with TestClient(app) as c:
        body = problem(c.post("/v1/pose", files=multipart(masks=masks)), 422, "image_too_large", "targets[0].mask")
        assert "bounding box" in body["detail"]
    engine.close()
    app, engine = make_client(tmp_path, max_decoded_bytes=int(area * PREPROCESS_BYTES_PX))
    with TestClient(app) as c:
        assert c.post("/v1/pose", files=multipart(masks=masks)).status_code == 200
    engine.close()


def test_nan_depth_outside_the_masks_box_is_still_invalid_depth(tmp_path):
    app, engine = make_client(tmp_path)
    _, depth, _ = frame_arrays()
    d = depth.astype(np.float32) / 1000
    d[-1, -1] = np.nan  # far from the object's box
    req = spec(depth_unit="m", depth_scale_mm=None, options={"partial": True})
    with TestClient(app) as c:
        r = c.post("/v1/pose", files=multipart(req, depth=npy_bytes(d)))
        assert r.status_code == 200, r.text
        assert r.json()["results"][0]["error"]["code"] == "invalid_depth"
    engine.close()


def test_the_memory_pool_waits_then_answers_memory_busy(tmp_path):
    engine = fake_engine(tmp_path, memory_pool_bytes=100, memory_wait_s=0.2)

    async def run():
        order = []
        async with engine.reserve_memory(80):
            assert engine.memory_in_use == 80
            with pytest.raises(PoseError) as e:  # 80 + 30 > 100: waits 0.2 s, then 503
                async with engine.reserve_memory(30):
                    pass
            assert e.value.kind == "memory_busy" and e.value.headers["Retry-After"] == "1"

            async def second():
                async with engine.reserve_memory(30):
                    order.append("second")

            task = asyncio.create_task(second())
            await asyncio.sleep(0.05)
            order.append("first done")
        await asyncio.wait_for(task, 1.0)  # woken when the first released its bytes
        assert order == ["first done", "second"]
        async with engine.reserve_memory(10**9):  # larger than the pool: runs alone, capped
            assert engine.memory_in_use == 100
        assert engine.memory_in_use == 0

    asyncio.run(run())
    engine.close()


def test_a_pose_request_holds_its_memory_while_it_runs(tmp_path):
    app, engine = make_client(tmp_path)
    seen = []
    real = engine.estimate

    async def spy(*a, **k):
        seen.append(engine.memory_in_use)
        return await real(*a, **k)

    engine.estimate = spy
    files = multipart()
    encoded = sum(len(part[1]) for name, part in files.items() if name != "request")
    with TestClient(app) as c:
        assert c.post("/v1/pose", files=files).status_code == 200
    # decoded images + the preprocessing working set + the encoded parts, held until the answer
    assert seen == [H * W * (3 + 2 + 1) + H * W * PREPROCESS_BYTES_PX + encoded] and engine.memory_in_use == 0
    engine.close()


def test_a_pose_request_is_decoded_estimated_and_finished_in_one_pool_thread(tmp_path, monkeypatch):
    """The pose path crosses from the event loop into the thread pool once: decode, preprocessing
    and the ICP / fit score run in the same thread, and the graph in the batcher's."""
    import threading

    import anyio.to_thread

    calls = []
    real_run_sync = anyio.to_thread.run_sync

    async def counting_run_sync(fn, *a, **k):
        calls.append(getattr(fn, "__name__", repr(fn)))
        return await real_run_sync(fn, *a, **k)

    monkeypatch.setattr(anyio.to_thread, "run_sync", counting_run_sync)
    app, engine = make_client(tmp_path)

    async def the_engine():  # the service's get_engine is async too: a sync override is a thread hop
        return engine

    app.dependency_overrides[get_engine] = the_engine
    rt, seen = engine.runtime, {}

    def spy(name, fn):
        def wrapped(*a, **k):
            seen[name] = threading.get_ident()
            return fn(*a, **k)

        return wrapped

    rt.decode = spy("decode", rt.decode)
    rt.prepare_all = spy("prepare", rt.prepare_all)
    rt.finish_all = spy("finish", rt.finish_all)
    engine.batcher.run_batch = spy("graph", engine.batcher.run_batch)
    with TestClient(app) as c:
        calls.clear()
        r = c.post("/v1/pose", files=multipart())
        assert r.status_code == 200, r.text
        assert len(calls) == 1, calls  # one thread-pool call for the whole request
        loop_thread = c.portal.call(threading.get_ident)
    assert set(seen) == {"decode", "prepare", "finish", "graph"}
    assert seen["decode"] == seen["prepare"] == seen["finish"] != loop_thread
    assert seen["graph"] not in (seen["decode"], loop_thread)
    assert set(r.json()["timing_ms"]) == {"decode", "preprocess", "queue", "inference", "postprocess", "total"}
    engine.close()


def test_a_full_memory_pool_answers_503_memory_busy(tmp_path):
    app, engine = make_client(tmp_path, memory_pool_bytes=10**6, memory_wait_s=0.0)
    engine.memory_in_use = 10**6  # held by requests in progress
    with TestClient(app) as c:
        r = c.post("/v1/pose", files=multipart())
        problem(r, 503, "memory_busy")
        assert r.headers["retry-after"] == "1"
    engine.memory_in_use = 0
    engine.close()


def test_onboarding_beyond_the_concurrency_limit_is_503(tmp_path):
    app, engine = make_client(tmp_path, max_concurrent_onboarding=1)
    files = {"mesh": ("box.ply", box_ply_bytes(), "application/octet-stream"), "mesh_unit": (None, "mm")}
    with TestClient(app) as c:
        engine.onboarding_in_progress = 1  # one running
        r = c.post("/v1/objects", files=files)
        problem(r, 503, "onboarding_busy")
        assert r.headers["retry-after"] == "5"
        engine.onboarding_in_progress = 0
        r = c.post("/v1/objects", files=files)
        assert r.status_code == 201, r.text
        assert engine.onboarding_in_progress == 0  # released after it finished
        r = c.post(
            "/v1/objects",
            files={"mesh": ("x.ply", b"not a mesh", "application/octet-stream"), "mesh_unit": (None, "mm")},
        )
        assert r.status_code == 422 and engine.onboarding_in_progress == 0  # released after a failure too
    engine.close()


def test_openapi_and_problem_kinds_know_the_new_codes(tmp_path):
    from dclpose.service.problems import PROBLEMS

    assert PROBLEMS["memory_busy"].status == 503 and PROBLEMS["onboarding_busy"].status == 503
    assert json.loads(json.dumps(Settings().model_dump(mode="json")))["max_decoded_mb"] == 128


def test_a_mesh_whose_exact_diameter_is_too_expensive_gets_the_certified_upper_bound(tmp_path, monkeypatch):
    import dclpose.runtime.onboarding

    app, engine = make_client(tmp_path)
    files = {"mesh": ("box.ply", box_ply_bytes(), "application/octet-stream"), "mesh_unit": (None, "mm")}
    with TestClient(app) as c:
        r = c.post("/v1/objects", files=files)  # within the budget: exact, no warning about it
        assert r.status_code == 201, r.text
        assert "approximate_diameter" not in {w["code"] for w in r.json()["warnings"]}
        assert r.json()["diameter_mm"] == pytest.approx(80 * 3**0.5, rel=1e-6)

        monkeypatch.setattr(dclpose.runtime.onboarding, "DIAMETER_CPU_S", -1.0)  # any search is over budget
        r = c.post("/v1/objects", files=files)
        assert r.status_code == 201, r.text
        body = r.json()
        codes = [w["code"] for w in body["warnings"]]
        assert codes.count("approximate_diameter") == 1 and "unseen_object" in codes
        (w,) = [w for w in body["warnings"] if w["code"] == "approximate_diameter"]
        assert "CPU seconds" in w["message"] and "bracket" in w["message"]
        # the bracket's upper end: never below the exact 80 sqrt(3) mm, at most 0.3 % above it
        assert 80 * 3**0.5 * (1 - 1e-6) <= body["diameter_mm"] <= 80 * 3**0.5 * 1.003
        assert engine.onboarding_in_progress == 0
    engine.close()


def test_a_mesh_over_the_vertex_cap_is_bad_mesh_naming_the_cap(tmp_path, monkeypatch):
    import dclpose.runtime.onboarding

    assert dclpose.runtime.onboarding.MAX_VERTICES == 2_000_000
    monkeypatch.setattr(dclpose.runtime.onboarding, "MAX_VERTICES", 7)  # the 8-vertex box is over it
    app, engine = make_client(tmp_path)
    files = {"mesh": ("box.ply", box_ply_bytes(), "application/octet-stream"), "mesh_unit": (None, "mm")}
    with TestClient(app) as c:
        body = problem(c.post("/v1/objects", files=files), 422, "bad_mesh", "mesh")
        assert "8 vertices, over the limit of 7" in body["detail"] and engine.onboarding_in_progress == 0
    engine.close()
