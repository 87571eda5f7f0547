"""The outermost ASGI layer: request ids, the body-size limit, the body-time limit, metrics, access
logs, last-resort 500.

The body must arrive within ``request_timeout_s`` of the request's start (``POSE_REQUEST_TIMEOUT_S``):
a client that sends less than its Content-Length, or trickles its body, is answered 408
``request_timeout`` with ``Connection: close`` (uvicorn then closes the connection). The headers'
time is bounded in ``dclpose.service.server``.

A plain ASGI middleware (not BaseHTTPMiddleware) so the request id context variable is visible in
the route and streaming bodies are counted as they arrive.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
import uuid

from dclpose.service.logs import request_id_var
from dclpose.service.metrics import Metrics
from dclpose.service.problems import MEDIA_TYPE, PoseError, ProblemError, problem_body, status_of

log = logging.getLogger("dclpose.service.access")
_VALID_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
BODY_LIMITED_METHODS = ("POST", "PUT", "PATCH")


class PayloadTooLarge(ProblemError):
    def __init__(self, limit: int, detail: str | None = None):
        super().__init__("payload_too_large", detail or f"the request body is over {limit} bytes")


class RequestTimeout(ProblemError):
    def __init__(self, timeout_s: float, received: int):
        super().__init__(
            "request_timeout",
            f"the request body did not arrive within {timeout_s:g} s ({received} bytes received)",
            headers={"Connection": "close"},
        )


def _header(scope, name: bytes) -> str | None:
    for k, v in scope.get("headers", ()):
        if k.lower() == name:
            return v.decode("latin-1")
    return None


class ServiceMiddleware:
    def __init__(self, app, metrics: Metrics, max_body_bytes: int, request_timeout_s: float | None = None):
        self.app = app
        self.metrics = metrics
        self.max_body_bytes = max_body_bytes
        self.request_timeout_s = request_timeout_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = _header(scope, b"x-request-id")
        rid = given if given is not None and _VALID_ID.match(given) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        token = request_id_var.set(rid)
        t0 = time.perf_counter()
        status = {"code": 500, "started": False}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"]
                headers.append((b"x-request-id", rid.encode()))
                message = {**message, "headers": headers}
            await send(message)

        limit = self.max_body_bytes
        received = 0
        timeout_s = self.request_timeout_s
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        body_done = False

        async def receive_wrapper():
            nonlocal received, body_done
            if body_done or deadline is None:  # after the body: waits for a disconnect, unbounded
                message = await receive()
            else:
                try:
                    message = await asyncio.wait_for(receive(), max(deadline - time.monotonic(), 0.0))
                except asyncio.TimeoutError:
                    raise RequestTimeout(timeout_s, received) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise PayloadTooLarge(limit)
                if not message.get("more_body", False):
                    body_done = True
            return message

        try:
            length = _header(scope, b"content-length")
            if (
                scope["method"] in BODY_LIMITED_METHODS
                and length is not None
                and length.isdigit()
                and int(length) > limit
            ):
                await self._problem(
                    send_wrapper,
                    scope,
                    rid,
                    PayloadTooLarge(limit, f"Content-Length {length} is over the limit of {limit} bytes"),
                )
            else:
                await self.app(scope, receive_wrapper, send_wrapper)
        except Exception as exc:  # noqa: BLE001 - the last resort: no input may escape as a bare 500
            if isinstance(exc, PoseError):
                err = exc
            else:
                log.exception("unhandled error on %s %s", scope["method"], scope["path"])
                err = ProblemError("internal_error", f"{type(exc).__name__} while handling the request")
            if not status["started"]:
                await self._problem(send_wrapper, scope, rid, err)
        finally:
            dt = time.perf_counter() - t0
            route = scope.get("route")
            route_path = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.inc(route=route_path, method=scope["method"], status=str(status["code"]))
            self.metrics.latency.observe(dt, route=route_path)
            log.info(
                "%s %s %d %.1f ms",
                scope["method"],
                scope["path"],
                status["code"],
                dt * 1e3,
                extra={
                    "method": scope["method"],
                    "path": scope["path"],
                    "status": status["code"],
                    "duration_ms": round(dt * 1e3, 2),
                    "request_id": rid,
                },
            )
            request_id_var.reset(token)

    async def _problem(self, send, scope, rid: str, err: PoseError) -> None:
        self.metrics.errors.inc(type=err.kind)
        body = json.dumps(problem_body(err.kind, err.detail, scope["path"], rid, err.field)).encode()
        headers = [(b"content-type", MEDIA_TYPE.encode()), (b"content-length", str(len(body)).encode())]
        headers += [(k.lower().encode(), v.encode()) for k, v in err.headers.items()]
        if err.kind == "payload_too_large":
            headers.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": status_of(err), "headers": headers})
        await send({"type": "http.response.body", "body": body})
