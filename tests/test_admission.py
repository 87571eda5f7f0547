"""Admission before the body: POST /v1/pose and POST /v1/objects are admitted or refused (503 +
Retry-After, problem+json) before a byte of their body is read, and the slot they hold is given back
however the request ends (answer, 4xx, 5xx, body timeout, client gone mid-upload or mid-inference).

Fake network, as in the route tests; the socket-level tests run a real uvicorn on 127.0.0.1
configured as ``dclpose serve`` configures it, every wait bounded.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import httpx
import pytest
from clients_support import ThreadServer, wait_ready
from fastapi.testclient import TestClient
from test_service_routes import assert_problem
from test_service_support import FakeNetwork, box_ply_bytes, fake_engine, multipart, spec

from dclpose.service.deps import get_engine
from dclpose.service.main import create_app
from dclpose.service.problems import MEDIA_TYPE
from dclpose.service.settings import Settings


def make_app(tmp_path, settings: Settings | None = None, **engine_kw):
    app = create_app(settings or Settings(log_format="text"))
    engine = fake_engine(tmp_path, metrics=app.state.metrics, **engine_kw)
    app.dependency_overrides[get_engine] = lambda: engine
    return app, engine


class BodyWatch:
    """An ASGI wrapper that records every ``http.request`` message the app pulls from ``receive``."""

    def __init__(self, app):
        self.app, self.reads = app, []

    async def __call__(self, scope, receive, send):
        async def watched():
            message = await receive()
            if message["type"] == "http.request":
                self.reads.append((scope.get("path"), len(message.get("body", b""))))
            return message

        await self.app(scope, watched if scope["type"] == "http" else receive, send)


def wait_for(cond, timeout_s: float = 5.0, what: str = "the condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not hold within {timeout_s} s")
        time.sleep(0.01)


def raw_request(files: dict) -> bytes:
    """The bytes of a multipart POST /v1/pose (built by httpx), for socket-level tests."""
    req = httpx.Request("POST", "http://127.0.0.1/v1/pose", files=files)
    body = req.read()
    head = f"POST /v1/pose HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {req.headers['content-type']}\r\n"
    return (head + f"Content-Length: {len(body)}\r\n\r\n").encode() + body


def read_response(sock: socket.socket, limit_s: float = 5.0) -> tuple[bytes, bytes]:
    """Returns (head, body) of one HTTP response with a Content-Length."""
    sock.settimeout(limit_s)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            raise AssertionError(f"connection closed before a response ({data[:200]!r})")
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next(
        int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")
    )
    while len(body) < length:
        body += sock.recv(65536)
    return head, body


# ----------------------------------------------------------------------------- refused before the body
def test_a_refused_pose_request_is_answered_without_its_body_being_read(tmp_path):
    app, engine = make_app(tmp_path, queue_limit=2)
    watch = BodyWatch(app)
    with TestClient(watch) as c:
        engine.pose_in_progress = 2  # two targets in progress: full
        consumed = []

        def body():  # a streaming body that records whether anything pulled it
            consumed.append(True)
            yield b"x" * 1000

        r = c.post("/v1/pose", content=body(), headers={"content-type": "multipart/form-data; boundary=x"})
        body_doc = assert_problem(r, 503, "queue_full")
        assert r.headers["content-type"].startswith(MEDIA_TYPE) and int(r.headers["retry-after"]) >= 1
        assert "POSE_QUEUE_LIMIT=2" in body_doc["detail"]
        assert watch.reads == [] and consumed == []
        assert engine.pose_in_progress == 2  # a refused request holds nothing
        # health probes, metrics and reads are not admission-controlled
        assert c.get("/livez").status_code == 200 and c.get("/readyz").status_code == 200
        assert c.get("/v1/objects").status_code == 200 and c.get("/metrics").status_code == 200
        engine.pose_in_progress = 0
        assert c.post("/v1/pose", files=multipart()).status_code == 200
        assert watch.reads and engine.pose_in_progress == 0
    engine.close()


def test_a_refused_onboarding_is_answered_without_its_body_being_read(tmp_path):
    app, engine = make_app(tmp_path, max_concurrent_onboarding=1)
    watch = BodyWatch(app)
    files = {"mesh": ("box.ply", box_ply_bytes(), "application/octet-stream"), "mesh_unit": (None, "mm")}
    with TestClient(watch) as c:
        engine.onboarding_in_progress = 1
        r = c.post("/v1/objects", files=files)
        assert_problem(r, 503, "onboarding_busy")
        assert r.headers["retry-after"] == "5" and watch.reads == []
        engine.onboarding_in_progress = 0
        assert c.post("/v1/objects", files=files).status_code == 201 and engine.onboarding_in_progress == 0
    engine.close()


def test_the_api_key_and_readiness_are_checked_before_admission(tmp_path):
    app, engine = make_app(tmp_path, Settings(api_keys="k1", log_format="text"), queue_limit=1)
    with TestClient(app) as c:
        engine.pose_in_progress = 1
        assert_problem(c.post("/v1/pose", files=multipart()), 401, "unauthorized")  # not a 503: no slot asked
        r = c.post("/v1/pose", files=multipart(), headers={"X-API-Key": "k1"})
        assert_problem(r, 503, "queue_full")
        engine.pose_in_progress = 0
    engine.close()
    app = create_app(Settings())  # no model: not_ready, and nothing to admit to
    with TestClient(app) as c:
        assert_problem(c.post("/v1/pose", files=multipart()), 503, "not_ready")


# ----------------------------------------------------------------------------- slots under real concurrency
@pytest.fixture
def gated(tmp_path):
    """A real uvicorn around a fake network that blocks in inference until ``gate`` is set."""
    settings = Settings(request_timeout_s=1.0, header_timeout_s=2.0, log_format="text")
    net = FakeNetwork()
    net.gate = threading.Event()
    app, engine = make_app(tmp_path, settings, network=net, queue_limit=3)
    with ThreadServer(app, settings=settings) as srv:
        wait_ready(srv.url, timeout_s=10)
        srv.engine, srv.net = engine, net
        yield srv
        net.gate.set()
    engine.close()


def test_admitted_requests_hold_their_targets_and_later_ones_are_refused_at_once(gated):
    engine, net = gated.engine, gated.net
    two = spec(targets=[{"object_id": 1, "mask": "mask_0"}, {"object_id": 1, "mask": "mask_0"}])
    results: dict[str, int] = {}

    def post(name, req):
        results[name] = httpx.post(gated.url + "/v1/pose", files=multipart(req), timeout=20).status_code

    a = threading.Thread(target=post, args=("a", two))
    a.start()
    wait_for(lambda: len(net.batches) == 1, what="the first request reaching inference")
    assert engine.pose_in_progress == 2  # admitted as 1, counted as its 2 targets once its spec was read
    b = threading.Thread(target=post, args=("b", spec()))
    b.start()
    wait_for(lambda: engine.pose_in_progress == 3, what="the second request being admitted")
    t0 = time.monotonic()
    r = httpx.post(gated.url + "/v1/pose", files=multipart(), timeout=20)  # 3 of 3: refused
    assert time.monotonic() - t0 < 2.0
    assert r.status_code == 503 and r.json()["code"] == "queue_full" and int(r.headers["retry-after"]) >= 1
    assert r.headers["content-type"].startswith(MEDIA_TYPE)
    net.gate.set()
    a.join(20)
    b.join(20)
    assert results == {"a": 200, "b": 200}
    wait_for(lambda: engine.pose_in_progress == 0, what="every slot released")


def test_the_503_comes_before_the_body_is_sent_and_the_connection_stays_usable(gated):
    """A client that sends only its headers is refused at once (the service would wait up to
    POSE_REQUEST_TIMEOUT_S for a body it reads); the body sent afterwards is discarded and the
    connection serves the next request."""
    engine = gated.engine
    engine.pose_in_progress = 3
    raw = raw_request(multipart())
    head_end = raw.index(b"\r\n\r\n") + 4
    with socket.create_connection(("127.0.0.1", gated.port), timeout=5) as sock:
        t0 = time.monotonic()
        sock.sendall(raw[:head_end])  # the headers, no body
        head, body = read_response(sock)
        assert time.monotonic() - t0 < 0.9  # before the 1 s body timeout could have fired
        assert head.startswith(b"HTTP/1.1 503") and b"retry-after:" in head.lower()
        assert json.loads(body)["code"] == "queue_full"
        engine.pose_in_progress = 0
        sock.sendall(raw[head_end:])  # the body after all: discarded by the server
        sock.sendall(b"GET /livez HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        head, body = read_response(sock)
        assert head.startswith(b"HTTP/1.1 200") and json.loads(body)["status"] == "ok"
    # a client that asks before sending its body (Expect: 100-continue) is refused without a 100
    engine.pose_in_progress = 3
    with socket.create_connection(("127.0.0.1", gated.port), timeout=5) as sock:
        sock.sendall(raw[: head_end - 2] + b"Expect: 100-continue\r\n\r\n")
        head, body = read_response(sock)
        assert head.startswith(b"HTTP/1.1 503") and json.loads(body)["code"] == "queue_full"
    engine.pose_in_progress = 0
    with socket.create_connection(("127.0.0.1", gated.port), timeout=5) as sock:  # admitted: 100, then 200
        gated.net.gate.set()
        sock.sendall(raw[: head_end - 2] + b"Expect: 100-continue\r\n\r\n")
        sock.settimeout(5)
        interim = b""
        while b"\r\n\r\n" not in interim:
            interim += sock.recv(1)
        assert interim.startswith(b"HTTP/1.1 100")
        sock.sendall(raw[head_end:])
        head, body = read_response(sock)
        assert head.startswith(b"HTTP/1.1 200"), head


# ----------------------------------------------------------------------------- no slot leaks
def test_slots_are_released_after_every_kind_of_failure(tmp_path):
    app, engine = make_app(tmp_path, Settings(max_upload_bytes=4096, log_format="text"), queue_limit=4)
    with TestClient(app, raise_server_exceptions=False) as c:
        assert_problem(c.post("/v1/pose", files=multipart(rgb=b"not an image")), 422, "corrupt_image")
        assert engine.pose_in_progress == 0
        assert_problem(c.post("/v1/pose", files=multipart(request="{")), 422, "validation_error")
        assert engine.pose_in_progress == 0
        bad = spec(targets=[{"object_id": 99, "mask": "mask_0"}] * 3)
        assert_problem(c.post("/v1/pose", files=multipart(bad)), 404, "unknown_object")
        assert engine.pose_in_progress == 0  # held as 3 targets, all given back

        def chunks():  # over max_upload_bytes while streaming: 413 from the middleware
            for _ in range(10):
                yield b"x" * 1000

        r = c.post("/v1/pose", content=chunks(), headers={"content-type": "application/json"})
        assert_problem(r, 413, "payload_too_large")
        assert engine.pose_in_progress == 0
        assert_problem(
            c.post("/v1/pose", content=b"x", headers={"content-type": "text/plain"}), 415, "unsupported_media_type"
        )
        assert engine.pose_in_progress == 0
        engine.runtime.network.fail = RuntimeError("boom")  # a bug in inference: 500
        assert_problem(c.post("/v1/pose", files=multipart()), 500, "internal_error")
        assert engine.pose_in_progress == 0
        engine.runtime.network.fail = None
        for _ in range(6):  # more requests than the limit, one after another: every slot came back
            assert c.post("/v1/pose", files=multipart()).status_code == 200
        assert engine.pose_in_progress == 0
    engine.close()


def test_slots_are_released_after_a_body_timeout_and_client_disconnects(gated):
    engine, net = gated.engine, gated.net
    raw = raw_request(multipart())
    head_end = raw.index(b"\r\n\r\n") + 4
    # 1. the body never completes: 408 after POSE_REQUEST_TIMEOUT_S (1 s), slot released
    with socket.create_connection(("127.0.0.1", gated.port), timeout=5) as sock:
        sock.sendall(raw[: head_end + 10])
        head, body = read_response(sock)
        assert head.startswith(b"HTTP/1.1 408") and json.loads(body)["code"] == "request_timeout"
    wait_for(lambda: engine.pose_in_progress == 0, what="the slot of the timed-out request released")
    # 2. the client goes away mid-upload
    with socket.create_connection(("127.0.0.1", gated.port), timeout=5) as sock:
        sock.sendall(raw[: head_end + 50])
        wait_for(lambda: engine.pose_in_progress == 1, what="the upload being admitted")
    wait_for(lambda: engine.pose_in_progress == 0, what="the slot of the abandoned upload released")
    # 3. the client goes away while its target is in inference
    with socket.create_connection(("127.0.0.1", gated.port), timeout=5) as sock:
        sock.sendall(raw)
        wait_for(lambda: len(net.batches) == 1, what="the request reaching inference")
        assert engine.pose_in_progress == 1
    net.gate.set()
    wait_for(lambda: engine.pose_in_progress == 0, what="the slot of the abandoned request released")
    assert httpx.post(gated.url + "/v1/pose", files=multipart(), timeout=10).status_code == 200
    assert engine.pose_in_progress == 0
