"""Hostile inputs: each once answered 500 (or was silently accepted) and must be a clear
problem+json 4xx, after which the service still answers. Fake network, as in the route tests;
the slow-client tests run a real uvicorn on 127.0.0.1 with 1 s timeouts.
"""

import json
import socket
import time

import httpx
import numpy as np
import pytest
from clients_support import ThreadServer, wait_ready
from fastapi.testclient import TestClient
from test_service_routes import assert_problem, make_client
from test_service_support import box_ply_bytes, fake_engine, frame_arrays, json_body, multipart, npy_bytes, spec

from dclpose.service.deps import get_engine
from dclpose.service.main import create_app
from dclpose.service.settings import Settings

DEEP = 100_000


@pytest.fixture
def client(tmp_path):
    app, engine = make_client(tmp_path)
    with TestClient(app) as c:
        c.engine = engine
        yield c
    engine.close()


def still_answers(client):
    assert client.get("/readyz").status_code == 200
    assert client.post("/v1/pose", files=multipart()).status_code == 200


def deep_json(n: int = DEEP) -> str:
    return "[" * n + "]" * n


def ascii_ply(face_line: str, n_faces: str = "1") -> bytes:
    return (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n"
        f"0 0 0\n100 0 0\n0 100 0\n{face_line}\n"
    ).encode()


def npy_header_only(shape, dtype="<f8") -> bytes:
    """A .npy file whose header declares ``shape`` but holds (almost) no data."""
    header = repr({"descr": dtype, "fortran_order": False, "shape": tuple(shape)}).encode()
    header += b" " * (63 - (10 + len(header)) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + b"\0" * 64


# ----------------------------------------------------------------------------- 1. once 500s
def test_a_huge_bbox_is_422_bad_argument(client):
    s = spec(targets=[{"object_id": 1, "mask": "mask_0", "bbox_xywh": [1e308, 0, 1e308, 10]}])
    assert_problem(client.post("/v1/pose", files=multipart(s)), 422, "bad_argument", "targets[0].bbox_xywh")
    still_answers(client)


def test_an_npy_header_declaring_a_huge_array_is_refused_before_allocating(client):
    s = spec(depth_unit="m", depth_scale_mm=None)
    r = client.post("/v1/pose", files=multipart(s, depth=npy_header_only((10**6, 10**6))))
    assert_problem(r, 422, "image_too_large", "depth")
    # a header that lies about the data it carries is corrupt, not read past its end
    r = client.post("/v1/pose", files=multipart(s, depth=npy_header_only((48, 64), "<f4")))
    assert_problem(r, 422, "corrupt_image", "depth")
    # the same for raw uint16 depth ('scaled')
    r = client.post("/v1/pose", files=multipart(depth=npy_header_only((10**6, 10**6), "<u2")))
    assert_problem(r, 422, "image_too_large", "depth")
    r = client.post("/v1/pose", files=multipart(depth=npy_header_only((48, 64), ">u2")))
    assert_problem(r, 422, "corrupt_image", "depth")
    still_answers(client)


def test_raw_rgb_npy_is_decoded_as_the_png_and_refused_by_name_when_wrong(client):
    a_rgb = frame_arrays()[0]
    png = client.post("/v1/pose", files=multipart())
    raw = client.post("/v1/pose", files=multipart(rgb=npy_bytes(a_rgb)))
    assert raw.status_code == png.status_code == 200
    assert raw.json()["results"] == png.json()["results"]
    h, w, _ = a_rgb.shape
    for data, code in (
        (npy_header_only((10**6, 10**6, 3), "|u1"), "image_too_large"),  # before allocating
        (npy_header_only((h, w, 3), "|u1"), "corrupt_image"),  # a header that lies about its data
        (npy_bytes(a_rgb.astype("<u2")), "bad_dtype"),
        (npy_bytes(a_rgb.astype("<f4") / 255), "bad_dtype"),
        (npy_bytes(a_rgb[..., 0]), "shape_mismatch"),  # grey
        (npy_bytes(np.dstack([a_rgb, a_rgb[..., :1]])), "shape_mismatch"),  # RGBA
        (npy_bytes(a_rgb[:0]), "corrupt_image"),  # zero size
        (npy_header_only((h, w, 3), "|O"), "bad_dtype"),  # pickled objects: never loaded
    ):
        assert_problem(client.post("/v1/pose", files=multipart(rgb=data)), 422, code, "rgb")
    # not the depth's size: named on the depth, as for a PNG (the colour image is the reference)
    r = client.post("/v1/pose", files=multipart(rgb=npy_bytes(a_rgb[: h // 2])))
    assert_problem(r, 422, "shape_mismatch", "depth")
    still_answers(client)


def test_json_nested_100000_deep_as_the_body_is_422(client):
    r = client.post("/v1/pose", content=deep_json(), headers={"content-type": "application/json"})
    assert_problem(r, 422, "validation_error")
    # inside a field, too (the depth scan skips brackets in strings: base64 images pass)
    body = json.dumps(json_body()).replace('"options": {', '"options": {"x": ' + deep_json() + ", ", 1)
    r = client.post("/v1/pose", content=body, headers={"content-type": "application/json"})
    assert_problem(r, 422, "validation_error")
    still_answers(client)


def test_json_nested_100000_deep_as_the_request_part_is_422(client):
    assert_problem(client.post("/v1/pose", files=multipart(deep_json())), 422, "validation_error", "request")
    still_answers(client)


def test_json_nested_100000_deep_as_symmetries_is_422(client):
    r = client.post(
        "/v1/objects", files={"mesh": ("box.ply", box_ply_bytes())}, data={"mesh_unit": "mm", "symmetries": deep_json()}
    )
    assert_problem(r, 422, "validation_error", "symmetries")
    still_answers(client)


@pytest.mark.parametrize("count", ["inf", "-1", "nan", "2.5", "99999999"])
def test_an_ascii_ply_with_a_bad_face_count_is_422_bad_mesh(client, count):
    r = client.post("/v1/objects", files={"mesh": ("bad.ply", ascii_ply(f"{count} 0 1 2"))}, data={"mesh_unit": "mm"})
    assert_problem(r, 422, "bad_mesh", "mesh")
    still_answers(client)


@pytest.mark.parametrize("n_faces", ["inf", "-1", "99999999999", "１"])
def test_an_ascii_ply_with_a_bad_element_count_is_422_bad_mesh(client, n_faces):
    r = client.post("/v1/objects", files={"mesh": ("bad.ply", ascii_ply("3 0 1 2", n_faces))}, data={"mesh_unit": "mm"})
    assert_problem(r, 422, "bad_mesh", "mesh")
    still_answers(client)


def test_a_valid_ascii_ply_still_onboards(client):
    r = client.post("/v1/objects", files={"mesh": ("ok.ply", ascii_ply("3 0 1 2"))}, data={"mesh_unit": "mm"})
    assert r.status_code in (201, 422), r.text  # one triangle may be too thin to sample; never a 500
    if r.status_code == 422:
        assert r.json()["code"] == "bad_mesh"


# ----------------------------------------------------------------------------- 2. strict parsing
@pytest.mark.parametrize("object_id", ["1", 1.0, True])
def test_object_id_must_be_a_json_integer(client, object_id):
    s = spec(targets=[{"object_id": object_id, "mask": "mask_0"}])
    assert_problem(client.post("/v1/pose", files=multipart(s)), 422, "validation_error", "request.targets[0].object_id")
    assert_problem(
        client.post("/v1/pose", json=json_body(targets=s["targets"])), 422, "validation_error", "targets[0].object_id"
    )


@pytest.mark.parametrize("name", ["rgb", "request", "depth", "mask_0"])
def test_a_multipart_part_sent_twice_is_refused(client, name):
    files = list(multipart().items())
    files.append(next(kv for kv in files if kv[0] == name))
    body = assert_problem(client.post("/v1/pose", files=files), 422, "validation_error", name)
    assert "2 times" in body["detail"]


def test_an_onboarding_part_sent_twice_is_refused(client):
    files = [("mesh", ("box.ply", box_ply_bytes())), ("mesh_unit", (None, "mm")), ("mesh_unit", (None, "m"))]
    assert_problem(client.post("/v1/objects", files=files), 422, "validation_error", "mesh_unit")


def test_duplicate_json_keys_are_refused(client):
    raw = json.dumps(spec())
    dup = raw[:-1] + ', "depth_scale_mm": 0.1}'
    body = assert_problem(client.post("/v1/pose", files=multipart(dup)), 422, "validation_error", "request")
    assert "depth_scale_mm" in body["detail"]
    raw = json.dumps(json_body())
    r = client.post(
        "/v1/pose",
        content=raw[:-1] + ', "K": [1, 0, 0, 0, 1, 0, 0, 0, 1]}',
        headers={"content-type": "application/json"},
    )
    assert_problem(r, 422, "validation_error")
    nested = json.dumps(spec()).replace('"t_unit": "mm"', '"t_unit": "mm", "t_unit": "m"')
    assert_problem(client.post("/v1/pose", files=multipart(nested)), 422, "validation_error", "request")


@pytest.mark.parametrize("offset", [[1e5, 0], [0, -1e5], [1e308, 0], [-1e308, -1e308], [-1000, 0]])
def test_an_implausible_crop_offset_is_422_bad_argument(client, offset):
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(crop_offset_xy=offset))), 422, "bad_argument", "crop_offset_xy"
    )


def test_a_plausible_crop_offset_is_accepted(client):
    r = client.post("/v1/pose", files=multipart(spec(crop_offset_xy=[600, 400])))
    assert r.status_code == 200, r.text


@pytest.mark.parametrize(
    "K",
    [
        [1e-300, 0, 31.5, 0, 1e-300, 23.5, 0, 0, 1],
        [1e300, 0, 31.5, 0, 1e300, 23.5, 0, 0, 1],
        [60, 0, 1e300, 0, 60, 23.5, 0, 0, 1],
    ],
)
def test_absurd_intrinsics_are_422_bad_intrinsics(client, K):
    assert_problem(client.post("/v1/pose", files=multipart(spec(K=K))), 422, "bad_intrinsics", "K")


@pytest.mark.parametrize("scale", [1e300, 1e-300])
def test_an_absurd_depth_scale_is_422_bad_depth_scale(client, scale):
    assert_problem(
        client.post("/v1/pose", files=multipart(spec(depth_scale_mm=scale))), 422, "bad_depth_scale", "depth_scale_mm"
    )


# ----------------------------------------------------------------------------- 4. schema
def test_openapi_lists_masks_required_units_and_the_api_key(client):
    s = client.get("/openapi.json").json()
    mp = s["paths"]["/v1/pose"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert "mask_0" in mp["schema"]["properties"] and mp["schema"]["additionalProperties"]["format"] == "binary"
    for name in ("FrameSpec", "JsonPoseRequest"):
        assert "depth_unit" in s["components"]["schemas"][name]["required"]
    schemes = s["components"]["securitySchemes"]
    assert schemes["bearerAuth"]["scheme"] == "bearer" and schemes["apiKeyHeader"]["name"] == "X-API-Key"
    assert s["paths"]["/v1/pose"]["post"]["security"][:2] == [{"bearerAuth": []}, {"apiKeyHeader": []}]
    assert "security" not in s["paths"]["/readyz"]["get"]


def test_options_and_405_name_every_allowed_method(client):
    r = client.options("/v1/objects")
    assert r.status_code == 204 and not r.content
    assert {m.strip() for m in r.headers["allow"].split(",")} >= {"GET", "POST"}
    r = client.delete("/v1/objects")
    assert_problem(r, 405, "method_not_allowed")
    assert {m.strip() for m in r.headers["allow"].split(",")} >= {"GET", "POST"}
    assert client.options("/no/such/path").status_code == 404


# ----------------------------------------------------------------------------- 3. slow clients
@pytest.fixture
def slow_server(tmp_path):
    settings = Settings(header_timeout_s=1.0, request_timeout_s=1.0, keep_alive_s=1.0, log_format="text")
    app = create_app(settings)
    engine = fake_engine(tmp_path, metrics=app.state.metrics)
    app.dependency_overrides[get_engine] = lambda: engine
    with ThreadServer(app, settings=settings) as srv:
        wait_ready(srv.url, timeout_s=10)
        yield srv
    engine.close()


def _read_until_closed(sock: socket.socket, limit_s: float = 5.0) -> tuple[bytes, float]:
    """Returns (everything received, seconds until the server closed); bounded by limit_s."""
    t0 = time.monotonic()
    sock.settimeout(limit_s)
    data = b""
    while time.monotonic() - t0 < limit_s:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        except ConnectionResetError:
            return data, time.monotonic() - t0
        if not chunk:
            return data, time.monotonic() - t0
        data += chunk
    raise AssertionError(f"the server did not close the connection within {limit_s} s (got {data[:200]!r})")


def test_a_client_stuck_mid_headers_is_closed(slow_server):
    with socket.create_connection(("127.0.0.1", slow_server.port), timeout=5) as sock:
        sock.sendall(b"POST /v1/pose HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Ty")
        data, dt = _read_until_closed(sock)
    assert dt < 3.0 and data == b""
    with socket.create_connection(("127.0.0.1", slow_server.port), timeout=5) as sock:  # says nothing at all
        _, dt = _read_until_closed(sock)
    assert dt < 3.0
    assert httpx.get(slow_server.url + "/readyz", timeout=5).status_code == 200


def test_a_body_shorter_than_its_content_length_is_408_then_closed(slow_server):
    with socket.create_connection(("127.0.0.1", slow_server.port), timeout=5) as sock:
        sock.sendall(
            b"POST /v1/pose HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b'Content-Length: 1000\r\n\r\n{"K": [1,'
        )
        data, dt = _read_until_closed(sock)
    assert dt < 3.0
    head, _, body = data.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 408"), data[:300]
    assert b"connection: close" in head.lower()
    assert json.loads(body)["code"] == "request_timeout"
    with socket.create_connection(("127.0.0.1", slow_server.port), timeout=5) as sock:  # multipart, too
        sock.sendall(
            b"POST /v1/pose HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; "
            b"boundary=xyz\r\nContent-Length: 5000\r\n\r\n--xyz\r\nContent-Disposition: form-data; "
            b'name="request"\r\n\r\n{'
        )
        data, dt = _read_until_closed(sock)
    assert dt < 3.0 and data.startswith(b"HTTP/1.1 408"), data[:300]
    assert httpx.get(slow_server.url + "/readyz", timeout=5).status_code == 200


def test_health_probes_answer_while_stuck_connections_hold_every_slot(tmp_path):
    # limit_concurrency counts open connections, stuck ones included: the probes must not be refused
    settings = Settings(header_timeout_s=3.0, limit_concurrency=5, log_format="text")
    app = create_app(settings)
    engine = fake_engine(tmp_path, metrics=app.state.metrics)
    app.dependency_overrides[get_engine] = lambda: engine
    with ThreadServer(app, settings=settings) as srv:
        wait_ready(srv.url, timeout_s=10)
        stuck = [socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(8)]
        try:
            for s in stuck:
                s.sendall(b"GET /v1/objects HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never the blank line
            time.sleep(0.3)
            with httpx.Client(timeout=5) as c:
                assert c.get(srv.url + "/v1/objects").status_code == 503  # the limit holds for the API ...
                assert c.get(srv.url + "/readyz").status_code == 200  # ... not for the probes
                assert c.get(srv.url + "/livez").status_code == 200
        finally:
            for s in stuck:
                s.close()
    engine.close()


def test_normal_requests_pass_the_timeouts(slow_server):
    with httpx.Client(base_url=slow_server.url, timeout=10) as c:  # keep-alive: several on one connection
        for _ in range(3):
            r = c.post("/v1/pose", files=multipart())
            assert r.status_code == 200, r.text
        assert c.get("/readyz").status_code == 200
