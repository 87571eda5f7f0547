"""Route tests for every endpoint and every problem kind, with a fake network (no model, fast).

The app is real (middleware, handlers, batcher, pipeline); only ``get_engine`` is overridden with
an Engine around ``FakeNetwork``. Status code first, then the body.
"""

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from test_service_support import (
    PATCH,
    FakeNetwork,
    H,
    W,
    box_obj_text,
    box_ply_bytes,
    expected_t_m,
    fake_engine,
    frame_arrays,
    json_body,
    multipart,
    npy_bytes,
    spec,
)

from dclpose.core.hypotheses import not_searched
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb
from dclpose.service.deps import get_engine
from dclpose.service.main import create_app
from dclpose.service.problems import MEDIA_TYPE, PROBLEMS
from dclpose.service.settings import Settings


def make_client(tmp_path, settings=None, **engine_kw):
    app = create_app(settings or Settings(max_upload_bytes=2_000_000))
    engine = fake_engine(tmp_path, metrics=app.state.metrics, **engine_kw)
    app.dependency_overrides[get_engine] = lambda: engine
    return app, engine


@pytest.fixture
def client(tmp_path):
    app, engine = make_client(tmp_path)
    with TestClient(app) as c:
        c.engine = engine
        yield c
    engine.close()


def assert_problem(r, status, code, field=None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(MEDIA_TYPE)
    body = r.json()
    assert body["code"] == code and body["type"] == f"/problems/{code}" and body["status"] == status
    assert body["title"] and body["detail"] and body["instance"].startswith("/")
    assert body["request_id"] == r.headers["x-request-id"]
    if field is not None:
        assert body.get("field") == field, body
    return body


# ----------------------------------------------------------------------------- health
def test_livez_answers_without_a_model(client):
    r = client.get("/livez")
    assert r.status_code == 200
    assert r.json()["status"] == "ok"
    assert client.get("/v2/health/live").status_code == 200


def test_readyz_is_503_not_ready_until_loaded(tmp_path):
    app = create_app(Settings())  # no model dir, no override: never ready
    with TestClient(app) as c:
        r = c.get("/readyz")
        body = assert_problem(r, 503, "not_ready")
        assert r.headers["retry-after"] == "5" and "POSE_MODEL_DIR" in body["detail"]
        assert_problem(c.get("/v2/health/ready"), 503, "not_ready")
        assert_problem(c.post("/v1/pose", files=multipart()), 503, "not_ready")


def test_readyz_turns_200_once_the_background_load_is_done(tmp_path, monkeypatch):
    import threading
    import time

    import dclpose.service.main

    gate, engines = threading.Event(), []

    def slow_load(settings, metrics):
        gate.wait(5)
        engines.append(fake_engine(tmp_path, metrics=metrics))
        return engines[0]

    monkeypatch.setattr(dclpose.service.main, "load_engine", slow_load)
    app = create_app(Settings(model_dir=tmp_path))
    with TestClient(app) as c:
        assert c.get("/livez").status_code == 200
        assert_problem(c.get("/readyz"), 503, "not_ready")
        assert "pose_ready 0" in c.get("/metrics").text
        gate.set()
        for _ in range(100):
            if c.get("/readyz").status_code == 200:
                break
            time.sleep(0.02)
        assert c.get("/readyz").status_code == 200
        assert c.post("/v1/pose", files=multipart()).status_code == 200
        assert "pose_ready 1" in c.get("/metrics").text


def test_readyz_is_200_when_loaded(client):
    r = client.get("/readyz")
    assert r.status_code == 200
    assert r.json() == {"status": "ok", "detail": None, "model_version": "fake-0001"}
    assert client.get("/v2/health/ready").status_code == 200


# ----------------------------------------------------------------------------- pose
def test_pose_multipart_returns_the_pose_and_its_scores(client):
    r = client.post("/v1/pose", files=multipart())
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model_version"] == "fake-0001" and body["request_id"] == r.headers["x-request-id"]
    (res,) = body["results"]
    assert res["object_id"] == 1 and res["mask"] == "mask_0" and res["t_unit"] == "mm"
    np.testing.assert_allclose(res["R"], np.eye(3), atol=1e-6)
    np.testing.assert_allclose(res["t"], expected_t_m() * 1000, atol=1e-3)
    np.testing.assert_allclose(res["quat_wxyz"], [1, 0, 0, 0], atol=1e-6)
    assert res["confidence"] == pytest.approx(0.75)
    assert res["fit_score"] == 1.0 and res["fit_threshold_mm"] == pytest.approx(11.43, abs=0.01)
    assert res["n_points"] == 100 and res["warnings"] == [] and res["error"] is None
    icp = res["refinement"]["icp"]  # the fake pose fits already: ICP runs and moves nothing
    assert icp["applied"] is True and icp["reason"] is None and icp["source"] == "points"
    assert icp["moved_mm"] < 1e-3 and icp["moved_deg"] < 1e-3 and icp["iterations"] >= 1
    assert res["refinement"]["hypotheses"] == not_searched("good_fit")  # fit 1.0: nothing to search
    assert set(body["timing_ms"]) == {"decode", "preprocess", "queue", "inference", "postprocess", "total"}
    assert all(v >= 0 for v in body["timing_ms"].values())


class OffsetNetwork(FakeNetwork):
    """The fake pose 3 mm too far from the camera (t_norm z = 0.03 diameters of 0.1 m)."""

    def pose(self, points_obs, colors_obs, model_features, points_model):
        out = super().pose(points_obs, colors_obs, model_features, points_model)
        out["t_norm"][:, 2] = 0.03
        return out


def pose_one_target(tmp_path, network, **engine_kw) -> dict:
    """The one target's answer to the standard multipart request, from an engine with these settings."""
    app, engine = make_client(tmp_path, network=network, **engine_kw)
    with TestClient(app) as c:
        r = c.post("/v1/pose", files=multipart())
    engine.close()
    assert r.status_code == 200, r.text
    (res,) = r.json()["results"]
    return res


@pytest.mark.parametrize("mode", ["on", "off", "auto"])
def test_icp_refines_the_network_pose_unless_it_is_off(tmp_path, mode):
    from dclpose.runtime.pipeline import IcpConfig

    res = pose_one_target(tmp_path, OffsetNetwork(), icp=IcpConfig(mode))
    icp = res["refinement"]["icp"]
    network_t = expected_t_m() * 1000 + [0, 0, 3.0]
    keys = {
        "applied",
        "reason",
        "iterations",
        "moved_mm",
        "moved_deg",
        "inlier_fraction",
        "residual_before_mm",
        "residual_after_mm",
        "source",
    }
    assert set(icp) == keys
    if mode == "on":  # the observed patch lies at 500 mm: ICP takes the 3 mm back (the plane fixes z only)
        assert icp["applied"] is True and icp["moved_mm"] == pytest.approx(3.0, abs=0.05)
        assert icp["residual_before_mm"] == pytest.approx(3.0, abs=0.05) and icp["residual_after_mm"] < 0.05
        np.testing.assert_allclose(res["t"], expected_t_m() * 1000, atol=0.05)
        np.testing.assert_allclose(res["R"], np.eye(3), atol=1e-4)
        assert res["fit_score"] == 1.0
    else:  # off: the network's pose; auto: the fake objects have no mesh, so no ICP either
        assert icp == {
            "applied": False,
            "reason": "disabled" if mode == "off" else "no_mesh",
            "iterations": 0,
            "moved_mm": 0.0,
            "moved_deg": 0.0,
            "inlier_fraction": None,
            "residual_before_mm": None,
            "residual_after_mm": None,
            "source": None if mode == "off" else "points",
        }
        np.testing.assert_allclose(res["t"], network_t, atol=1e-3)
        np.testing.assert_allclose(res["R"], np.eye(3), atol=1e-6)
    hyp = res["refinement"]["hypotheses"]  # on: the refined fit is 1.0; else no model surface to search
    assert hyp == not_searched({"on": "good_fit", "off": "icp_off", "auto": "no_mesh"}[mode])


TURN_X_90 = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32)


class TurnedNetwork(FakeNetwork):
    """The fake pose turned 90 deg about the object's x: the flat patch seen edge-on, a gross miss."""

    def pose(self, points_obs, colors_obs, model_features, points_model):
        out = super().pose(points_obs, colors_obs, model_features, points_model)
        out["R"][:] = TURN_X_90
        return out


@pytest.mark.parametrize("mode", ["auto", "off"])
def test_the_rotation_search_repairs_a_turned_pose_unless_it_is_off(tmp_path, mode):
    from dclpose.runtime.config import HypothesisPolicy

    res = pose_one_target(tmp_path, TurnedNetwork(), hypotheses=HypothesisPolicy(mode))
    hyp = res["refinement"]["hypotheses"]
    R = np.asarray(res["R"])
    if mode == "off":
        assert hyp == not_searched("disabled")
        assert res["fit_score"] < 0.5 and "low_fit" in {w["code"] for w in res["warnings"]}
        np.testing.assert_allclose(R, TURN_X_90, atol=1e-4)
        return
    assert hyp["searched"] is True and hyp["improved"] is True and hyp["reason"] is None
    assert hyp["seeds"] == 143 and hyp["refined"] == 48 and hyp["fit_before"] < 0.5
    assert res["fit_score"] == 1.0 and "low_fit" not in {w["code"] for w in res["warnings"]}
    assert abs(abs(R[2, 2]) - 1.0) < 1e-3  # the patch faces the camera again (its normal is the object's z)
    # back by at least the quarter turn: any rotation that brings the patch's normal from the image
    # plane onto the camera axis turns by >= 90 deg; which of the patch's in-plane twins it answers
    # is the search's choice (they fit alike)
    turned = float(np.degrees(np.arccos(np.clip((np.trace(R @ TURN_X_90.T) - 1) / 2, -1, 1))))
    assert hyp["turned_deg"] == pytest.approx(turned, abs=0.01) and hyp["turned_deg"] >= 89.0
    np.testing.assert_allclose(res["t"], expected_t_m() * 1000, atol=0.5)


def test_pose_json_with_base64_images_gives_the_multipart_answer(client):
    a = client.post("/v1/pose", files=multipart()).json()["results"]
    r = client.post("/v1/pose", json=json_body())
    assert r.status_code == 200, r.text
    assert r.json()["results"] == a


def test_pose_echoes_the_callers_request_id(client):
    r = client.post("/v1/pose", files=multipart(), headers={"X-Request-ID": "abc-123"})
    assert r.status_code == 200
    assert r.headers["x-request-id"] == "abc-123" and r.json()["request_id"] == "abc-123"
    r = client.get("/livez", headers={"X-Request-ID": "bad id with spaces"})
    assert r.headers["x-request-id"] != "bad id with spaces" and len(r.headers["x-request-id"]) == 32


def test_pose_in_metres_with_npy_depth(client):
    _, depth, _ = frame_arrays()
    req = spec(depth_unit="m", depth_scale_mm=None, options={"t_unit": "m"})
    r = client.post("/v1/pose", files=multipart(req, depth=npy_bytes(depth.astype(np.float32) / 1000)))
    assert r.status_code == 200, r.text
    (res,) = r.json()["results"]
    assert res["t_unit"] == "m"
    np.testing.assert_allclose(res["t"], expected_t_m(), atol=1e-6)


def test_raw_uint16_npy_depth_is_scaled_depth_with_the_png_answer(client):
    """A uint16 .npy is 'scaled' depth like a 16-bit PNG (nothing to decode); the answer is the PNG's,
    and it counts 2 bytes a pixel against the memory budget, as the PNG does."""
    from dclpose.api.models import FrameSpec
    from dclpose.runtime.frames import decoded_bytes

    _, depth, _ = frame_arrays()
    png = client.post("/v1/pose", files=multipart()).json()["results"][0]
    for raw in (npy_bytes(depth), npy_bytes(depth.astype(">u2")), npy_bytes(np.asfortranarray(depth))):
        r = client.post("/v1/pose", files=multipart(depth=raw))
        assert r.status_code == 200, r.text
        res = r.json()["results"][0]
        assert res["t"] == png["t"] and res["R"] == png["R"] and res["n_points"] == png["n_points"]
    r = client.post("/v1/pose", json=json_body(depth=__import__("base64").b64encode(npy_bytes(depth)).decode()))
    assert r.status_code == 200 and r.json()["results"][0]["t"] == png["t"]
    f = multipart(depth=npy_bytes(depth))
    total, px = decoded_bytes(
        FrameSpec.model_validate(spec()), f["rgb"][1], f["depth"][1], {"mask_0": f["mask_0"][1]}, 10**9
    )
    assert total == px * (3 + 2 + 1)


def test_npy_depth_whose_dtype_does_not_match_its_unit_is_bad_depth_dtype(client):
    _, depth, _ = frame_arrays()
    metres = spec(depth_unit="m", depth_scale_mm=None)
    body = assert_problem(
        client.post("/v1/pose", files=multipart(metres, depth=npy_bytes(depth))), 422, "bad_depth_dtype", "depth"
    )
    assert "uint16" in body["detail"] and "'scaled'" in body["detail"]
    body = assert_problem(
        client.post("/v1/pose", files=multipart(depth=npy_bytes(depth.astype(np.float32) / 1000))),
        422,
        "bad_depth_dtype",
        "depth",
    )
    assert "float depth is metres" in body["detail"]
    for wrong in (depth.astype(np.int16), depth.astype(np.uint32), depth.astype(np.uint8)):
        assert_problem(client.post("/v1/pose", files=multipart(depth=npy_bytes(wrong))), 422, "bad_depth_dtype")
    assert_problem(client.post("/v1/pose", files=multipart(depth=npy_bytes(depth[None]))), 422, "shape_mismatch")
    assert_problem(client.post("/v1/pose", files=multipart(depth=npy_bytes(depth)[:-10])), 422, "corrupt_image")
    still = client.post("/v1/pose", files=multipart(depth=npy_bytes(depth)))
    assert still.status_code == 200


def test_pose_several_targets_and_the_symmetry_warning(client):
    req = spec(targets=[{"object_id": 1, "mask": "mask_0"}, {"object_id": 2, "mask": "mask_0"}])
    r = client.post("/v1/pose", files=multipart(req))
    assert r.status_code == 200, r.text
    a, b = r.json()["results"]
    assert (a["object_id"], b["object_id"]) == (1, 2)
    assert [w["code"] for w in b["warnings"]] == ["symmetric_object"] and "axis" in b["warnings"][0]["message"]


def test_pose_warns_near_border_and_out_of_range(client):
    rgb, depth, mask = frame_arrays()
    depth[PATCH] = 50  # 5 cm: closer than the expected range
    corner = np.zeros_like(mask)
    corner[0:10, 0:10] = True
    depth[0:10, 0:10] = 500
    req = spec(targets=[{"object_id": 1, "mask": "mask_0"}, {"object_id": 1, "mask": "corner"}])
    r = client.post(
        "/v1/pose",
        files=multipart(
            req, depth=encode_depth(depth), masks={"mask_0": encode_mask(mask), "corner": encode_mask(corner)}
        ),
    )
    assert r.status_code == 200, r.text
    near, border = ({w["code"] for w in res["warnings"]} for res in r.json()["results"])
    assert near == {"depth_out_of_range"} and border == {"near_border"}


def test_pose_warns_about_a_poor_fit(client):
    rgb, depth, mask = frame_arrays()
    mask[15:33, 23:41] = True
    depth[PATCH] = 0
    depth[15:33, 23:32] = 500
    depth[15:33, 32:41] = 560  # a 6 cm step: half the points are off the flat model
    r = client.post("/v1/pose", files=multipart(depth=encode_depth(depth), masks={"mask_0": encode_mask(mask)}))
    assert r.status_code == 200, r.text
    res = r.json()["results"][0]
    assert res["fit_score"] < 0.5 and "low_fit" in {w["code"] for w in res["warnings"]}


def test_pose_warns_about_missing_depth(client):
    rgb, depth, mask = frame_arrays()
    mask[15:33, 23:41] = True  # 324 px, depth on the 100 px patch only
    r = client.post("/v1/pose", files=multipart(masks={"mask_0": encode_mask(mask)}))
    assert r.status_code == 200, r.text
    assert "missing_depth" in {w["code"] for w in r.json()["results"][0]["warnings"]}


def test_pose_bbox_restricts_the_mask(client):
    req = spec(targets=[{"object_id": 1, "mask": "mask_0", "bbox_xywh": [27, 19, 5, 10]}])
    r = client.post("/v1/pose", files=multipart(req))
    assert r.status_code == 200, r.text
    assert r.json()["results"][0]["n_points"] == 50


def test_pose_partial_reports_failed_targets(client):
    _, _, mask = frame_arrays()
    empty = encode_mask(np.zeros_like(mask))
    req = spec(
        targets=[{"object_id": 1, "mask": "mask_0"}, {"object_id": 1, "mask": "empty"}], options={"partial": True}
    )
    r = client.post("/v1/pose", files=multipart(req, masks={"mask_0": encode_mask(mask), "empty": empty}))
    assert r.status_code == 200, r.text
    ok, bad = r.json()["results"]
    assert ok["error"] is None and ok["R"] is not None
    assert bad["R"] is None and bad["error"]["code"] == "empty_mask" and bad["error"]["field"] == "targets[1]"


# ----------------------------------------------------------------------------- pose errors
def test_unknown_object_is_404(client):
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(targets=[{"object_id": 99, "mask": "mask_0"}]))),
        404,
        "unknown_object",
        "targets[0].object_id",
    )


def test_unavailable_object_is_503(client):
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(targets=[{"object_id": 3, "mask": "mask_0"}]))),
        503,
        "object_unavailable",
        "targets[0].object_id",
    )


def test_corrupt_image_is_422(client):
    assert_problem(client.post("/v1/pose", files=multipart(rgb=b"not an image")), 422, "corrupt_image", "rgb")
    png = encode_rgb(frame_arrays()[0])
    assert_problem(client.post("/v1/pose", files=multipart(rgb=png[:60])), 422, "corrupt_image", "rgb")
    assert_problem(client.post("/v1/pose", json=json_body(rgb="@@not base64@@")), 422, "corrupt_image", "rgb")


def test_eight_bit_depth_is_422_bad_depth_dtype(client):
    _, depth, _ = frame_arrays()
    eight_bit = encode_mask(depth > 0)
    assert_problem(client.post("/v1/pose", files=multipart(depth=eight_bit)), 422, "bad_depth_dtype", "depth")
    float64_png_as_m = spec(depth_unit="m", depth_scale_mm=None)
    assert_problem(client.post("/v1/pose", files=multipart(float64_png_as_m)), 422, "bad_depth_dtype", "depth")
    ints = spec(depth_unit="m", depth_scale_mm=None)
    assert_problem(
        client.post("/v1/pose", files=multipart(ints, depth=npy_bytes(depth.astype(np.int32)))),
        422,
        "bad_depth_dtype",
        "depth",
    )


def test_sixteen_bit_rgb_is_422_bad_dtype(client):
    _, depth, _ = frame_arrays()
    assert_problem(client.post("/v1/pose", files=multipart(rgb=encode_depth(depth))), 422, "bad_dtype", "rgb")


def test_missing_units_are_422(client):
    assert_problem(client.post("/v1/pose", files=multipart(spec(depth_unit=None))), 422, "missing_units", "depth_unit")
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(depth_scale_mm=None))), 422, "missing_units", "depth_scale_mm"
    )


def test_bad_depth_scale_is_422(client):
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(depth_scale_mm=-1.0))), 422, "bad_depth_scale", "depth_scale_mm"
    )


def test_bad_intrinsics_are_422(client):
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(K=[1, 0, 0, 0, -1, 0, 0, 0, 1]))), 422, "bad_intrinsics", "K"
    )
    assert_problem(client.post("/v1/pose", files=multipart(spec(K=[1, 2, 3]))), 422, "bad_intrinsics", "K")


def test_schema_violations_are_422_validation_error_with_the_field(client):
    s = spec()
    del s["K"]
    assert_problem(client.post("/v1/pose", files=multipart(s)), 422, "validation_error", "request.K")
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(depth_scale=1.0))), 422, "validation_error", "request.depth_scale"
    )
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(options={"t_unit": "cm"}))),
        422,
        "validation_error",
        "request.options.t_unit",
    )
    assert_problem(
        client.post(
            "/v1/pose",
            files=multipart(spec(targets=[])),
        ),
        422,
        "validation_error",
        "request.targets",
    )
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(targets=[{"object_id": -1, "mask": "m"}]))),
        422,
        "validation_error",
        "request.targets[0].object_id",
    )
    assert_problem(
        client.post("/v1/pose", json=json_body(targets=[{"object_id": 1}])), 422, "validation_error", "targets[0].mask"
    )
    assert_problem(client.post("/v1/pose", files=multipart("{not json")), 422, "validation_error", "request")
    assert_problem(
        client.post("/v1/pose", content=b"{", headers={"content-type": "application/json"}), 422, "validation_error"
    )
    body = json_body()
    del body["masks"]
    assert_problem(client.post("/v1/pose", json=body), 422, "validation_error", "masks")
    bad_box = spec(targets=[{"object_id": 1, "mask": "mask_0", "bbox_xywh": [0, 0, 0, 5]}])
    assert_problem(client.post("/v1/pose", files=multipart(bad_box)), 422, "validation_error", "targets[0].bbox_xywh")


def test_missing_parts_are_422(client):
    assert_problem(client.post("/v1/pose", files=multipart(masks={})), 422, "missing_part", "targets[0].mask")
    files = multipart()
    del files["depth"]
    assert_problem(client.post("/v1/pose", files=files), 422, "missing_part", "depth")
    files = multipart()
    del files["request"]
    assert_problem(client.post("/v1/pose", files=files), 422, "missing_part", "request")
    files = multipart()
    files["rgb"] = (None, "text, not a file")
    assert_problem(client.post("/v1/pose", files=files), 422, "missing_part", "rgb")


def test_shape_mismatch_is_422(client):
    small = encode_mask(np.ones((H // 2, W // 2), bool))
    assert_problem(
        client.post("/v1/pose", files=multipart(masks={"mask_0": small})), 422, "shape_mismatch", "targets[0].mask"
    )
    assert_problem(
        client.post("/v1/pose", files=multipart(depth=encode_depth(np.zeros((H, W + 1), np.uint16)))),
        422,
        "shape_mismatch",
        "depth",
    )


def test_empty_mask_and_too_few_points_are_422(client):
    mask = np.zeros((H, W), bool)
    assert_problem(
        client.post("/v1/pose", files=multipart(masks={"mask_0": encode_mask(mask)})), 422, "empty_mask", "targets[0]"
    )
    mask[20:23, 30:33] = True  # 9 pixels < 32
    assert_problem(
        client.post("/v1/pose", files=multipart(masks={"mask_0": encode_mask(mask)})),
        422,
        "too_few_points",
        "targets[0]",
    )


def test_invalid_depth_is_422(client):
    _, depth, _ = frame_arrays()
    d = depth.astype(np.float32) / 1000
    d[0, 0] = np.nan
    req = spec(depth_unit="m", depth_scale_mm=None)
    assert_problem(
        client.post("/v1/pose", files=multipart(req, depth=npy_bytes(d))), 422, "invalid_depth", "targets[0]"
    )


def test_too_many_pixels_is_422(tmp_path):
    app, engine = make_client(tmp_path, max_image_pixels=100)
    with TestClient(app) as c:
        assert_problem(c.post("/v1/pose", files=multipart()), 422, "image_too_large", "rgb")
    engine.close()


def test_body_over_the_limit_is_413(tmp_path):
    app, engine = make_client(tmp_path, settings=Settings(max_upload_bytes=4096))
    with TestClient(app) as c:
        big = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
        assert_problem(c.post("/v1/pose", files=multipart(rgb=encode_rgb(big))), 413, "payload_too_large")

        def chunks():  # no Content-Length: counted as it streams
            for _ in range(10):
                yield b"x" * 1000

        r = c.post("/v1/pose", content=chunks(), headers={"content-type": "application/json"})
        assert_problem(r, 413, "payload_too_large")
    engine.close()


def test_unsupported_media_type_is_415(client):
    assert_problem(
        client.post("/v1/pose", content=b"x", headers={"content-type": "text/plain"}), 415, "unsupported_media_type"
    )


def test_malformed_multipart_is_400(client):
    r = client.post("/v1/pose", content=b"--x\r\nbroken", headers={"content-type": "multipart/form-data"})
    assert_problem(r, 400, "bad_request")


def test_api_keys_are_required_when_configured(tmp_path):
    app, engine = make_client(tmp_path, settings=Settings(api_keys="k1, k2"))
    with TestClient(app) as c:
        r = c.post("/v1/pose", files=multipart())
        assert_problem(r, 401, "unauthorized")
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert_problem(c.get("/v1/objects", headers={"X-API-Key": "nope"}), 401, "unauthorized")
        assert c.post("/v1/pose", files=multipart(), headers={"Authorization": "Bearer k2"}).status_code == 200
        assert c.get("/v1/objects", headers={"X-API-Key": "k1"}).status_code == 200
        assert c.get("/livez").status_code == 200 and c.get("/metrics").status_code == 200
    engine.close()


def test_queue_full_is_503_with_retry_after(tmp_path):
    """Admission before the body (tests/test_admission.py has the concurrent cases): the limit counts
    the targets of the requests in progress; an admitted request is never refused afterwards."""
    app, engine = make_client(tmp_path, queue_limit=1)
    with TestClient(app) as c:
        req = spec(targets=[{"object_id": 1, "mask": "mask_0"}, {"object_id": 1, "mask": "mask_0"}])
        assert c.post("/v1/pose", files=multipart(req)).status_code == 200  # admitted, then counted as 2
        engine.pose_in_progress = 1  # one target in progress
        r = c.post("/v1/pose", files=multipart(req))
        assert_problem(r, 503, "queue_full")
        assert int(r.headers["retry-after"]) >= 1
        engine.pose_in_progress = 0
        assert c.post("/v1/pose", files=multipart()).status_code == 200
        assert engine.pose_in_progress == 0
    engine.close()


def test_a_bug_is_a_logged_500_problem_never_a_crash(tmp_path, caplog):
    app, engine = make_client(tmp_path, network=FakeNetwork(fail=RuntimeError("boom")))
    with TestClient(app, raise_server_exceptions=False) as c:
        body = assert_problem(c.post("/v1/pose", files=multipart()), 500, "internal_error")
        assert "RuntimeError" in body["detail"] and "boom" not in body["detail"]
        assert c.get("/livez").status_code == 200
    assert any("unhandled error" in rec.getMessage() for rec in caplog.records)
    engine.close()


def test_unknown_route_and_method_are_problems(client):
    assert_problem(client.get("/v1/nope"), 404, "not_found")
    assert_problem(client.get("/v1/pose"), 405, "method_not_allowed")


def test_every_problem_kind_has_a_status_and_title():
    assert all(400 <= p.status < 600 and p.title for p in PROBLEMS.values())


# ----------------------------------------------------------------------------- objects
def test_list_objects(client):
    r = client.get("/v1/objects")
    assert r.status_code == 200
    objs = {o["object_id"]: o for o in r.json()["objects"]}
    assert sorted(objs) == [1, 2, 3]
    assert objs[1]["diameter_mm"] == 100.0 and objs[1]["available"] and objs[1]["cache_status"] == "ok"
    assert objs[2]["symmetric"] and objs[2]["continuous_symmetry"] and objs[2]["n_symmetry_transforms"] == 2
    assert not objs[3]["available"] and objs[3]["cache_status"] == "corrupt"


def test_get_object(client):
    r = client.get("/v1/objects/2")
    assert r.status_code == 200
    assert r.json()["cache_status"] == "rebuilt:stale_encoder" and r.json()["source"] == "export"


def test_get_unknown_object_is_404(client):
    assert_problem(client.get("/v1/objects/42"), 404, "unknown_object", "object_id")


def test_get_object_with_a_bad_id_is_422(client):
    assert_problem(client.get("/v1/objects/abc"), 422, "validation_error", "path.object_id")


def test_onboard_a_ply_in_mm_then_estimate_with_it(client, tmp_path):
    sym = {"symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]}
    r = client.post(
        "/v1/objects",
        files={"mesh": ("box.ply", box_ply_bytes(80.0))},
        data={"mesh_unit": "mm", "object_id": "10", "symmetries": json.dumps(sym)},
    )
    assert r.status_code == 201, r.text
    body = r.json()
    assert r.headers["location"] == "/v1/objects/10"
    assert body["object_id"] == 10 and body["source"] == "onboarded" and body["available"]
    assert body["diameter_mm"] == pytest.approx(80 * 3**0.5, rel=1e-5)
    assert body["symmetries"]["discrete"][0][5] == -1 and body["symmetric"]
    assert "unseen_object" in {w["code"] for w in body["warnings"]}
    assert client.get("/v1/objects/10").status_code == 200
    # its ICP model was built from the mesh while onboarding, not by the pose request
    assert client.engine.catalog.get(10).__dict__["_icp"].source == "mesh"
    r = client.post("/v1/pose", files=multipart(spec(targets=[{"object_id": 10, "mask": "mask_0"}])))
    assert r.status_code == 200, r.text
    # the fake pose puts the box's centre on the observed patch, 4 cm from its faces: no fit to refine
    icp = r.json()["results"][0]["refinement"]["icp"]
    assert icp["source"] == "mesh" and icp["applied"] is False and icp["reason"] == "poor_fit"
    # persisted: a fresh store finds it, verified against its mesh
    (entry,) = client.engine.onboarding.load()
    assert entry.obj_id == 10 and entry.cache_status == "ok" and entry.icp_model().source == "mesh"


def test_onboard_an_obj_in_metres_gets_the_next_id(client):
    r = client.post("/v1/objects", files={"mesh": ("cube.obj", box_obj_text(0.06).encode())}, data={"mesh_unit": "m"})
    assert r.status_code == 201, r.text
    assert r.json()["object_id"] == 4 and r.json()["diameter_mm"] == pytest.approx(60 * 3**0.5, rel=1e-6)


def test_onboard_without_mesh_unit_is_422_missing_units(client):
    assert_problem(
        client.post("/v1/objects", files={"mesh": ("box.ply", box_ply_bytes())}), 422, "missing_units", "mesh_unit"
    )


def test_onboard_with_an_unknown_part_is_422_and_the_schema_says_so(client):
    # a misspelt part (here "symmetry" for "symmetries") must not be ignored silently
    files = {"mesh": ("box.ply", box_ply_bytes(80.0)), "symmetry": (None, '{"symmetries_discrete": []}')}
    assert_problem(
        client.post("/v1/objects", files=files, data={"mesh_unit": "mm"}), 422, "validation_error", "symmetry"
    )
    body = client.get("/openapi.json").json()["paths"]["/v1/objects"]["post"]["requestBody"]
    assert body["content"]["multipart/form-data"]["schema"]["additionalProperties"] is False


def test_onboard_with_the_wrong_unit_is_422_bad_mesh(client):
    body = assert_problem(
        client.post("/v1/objects", files={"mesh": ("box.ply", box_ply_bytes(80.0))}, data={"mesh_unit": "m"}),
        422,
        "bad_mesh",
        "mesh_unit",
    )
    assert "millimetres" in body["detail"]


def test_onboard_a_corrupt_mesh_is_422_bad_mesh(client):
    assert_problem(
        client.post(
            "/v1/objects", files={"mesh": ("x.ply", b"ply\nformat ascii 1.0\nelement v")}, data={"mesh_unit": "mm"}
        ),
        422,
        "bad_mesh",
        "mesh",
    )
    assert_problem(
        client.post("/v1/objects", files={"mesh": ("x.obj", b"v 0 0 0\nv 1 1 1\n")}, data={"mesh_unit": "mm"}),
        422,
        "bad_mesh",
        "mesh",
    )
    assert_problem(
        client.post("/v1/objects", files={"mesh": ("x.stl", b"solid")}, data={"mesh_unit": "mm"}),
        422,
        "bad_mesh",
        "mesh",
    )


def test_onboard_an_existing_id_is_409(client):
    assert_problem(
        client.post(
            "/v1/objects", files={"mesh": ("box.ply", box_ply_bytes())}, data={"mesh_unit": "mm", "object_id": "1"}
        ),
        409,
        "object_exists",
        "object_id",
    )


def test_onboard_bad_symmetries_are_422(client):
    sym = {"symmetries_discrete": [[2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}
    assert_problem(
        client.post(
            "/v1/objects",
            files={"mesh": ("box.ply", box_ply_bytes())},
            data={"mesh_unit": "mm", "symmetries": json.dumps(sym)},
        ),
        422,
        "validation_error",
        "symmetries.symmetries_discrete[0]",
    )
    assert_problem(
        client.post(
            "/v1/objects",
            files={"mesh": ("box.ply", box_ply_bytes())},
            data={"mesh_unit": "mm", "symmetries": '{"sym": 1}'},
        ),
        422,
        "validation_error",
        "symmetries.sym",
    )


def test_onboard_needs_multipart(client):
    assert_problem(client.post("/v1/objects", json={"mesh": "x"}), 415, "unsupported_media_type")


# ----------------------------------------------------------------------------- metrics
def test_metrics_expose_requests_batches_and_errors(client):
    client.post("/v1/pose", files=multipart())
    client.get("/v1/objects/42")
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    # parsed: prometheus_client writes labels sorted by name (0.26) and numbers as floats (1.0, le="1.0")
    samples = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(r.text)
        for s in family.samples
    }

    def value(name, **labels):
        return samples.get((name, tuple(sorted(labels.items()))))

    assert value("pose_http_requests_total", route="/v1/pose", method="POST", status="200") == 1
    assert value("pose_http_requests_total", route="/v1/objects/{object_id}", method="GET", status="404") == 1
    assert value("pose_errors_total", type="unknown_object") == 1
    assert value("pose_batch_size_bucket", le="1.0") == 1 and value("pose_queue_wait_seconds_count") == 1
    assert value("pose_http_request_duration_seconds_bucket", route="/v1/pose", le="+Inf") == 1
    assert value("pose_targets_total", outcome="ok") == 1
    assert not any(name.endswith("_created") for name, _ in samples)


def test_openapi_documents_both_body_forms_and_problems(client):
    r = client.get("/openapi.json")
    assert r.status_code == 200
    doc = r.json()
    body = doc["paths"]["/v1/pose"]["post"]["requestBody"]["content"]
    assert {"multipart/form-data", "application/json"} <= set(body)
    assert "examples" in doc["components"]["schemas"]["FrameSpec"]
    assert MEDIA_TYPE in doc["paths"]["/v1/pose"]["post"]["responses"]["422"]["content"]
    assert "Target" in doc["components"]["schemas"]
