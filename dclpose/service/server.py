"""uvicorn with bounded waits for slow or stuck clients.

uvicorn's h11 protocol closes idle keep-alive connections (``timeout_keep_alive``) but waits for a
request's headers without limit: a client that opens a connection and sends half a request line
holds it forever. ``TimedH11Protocol`` arms a timer when a connection opens and when the first
byte of a later request arrives (the idle time between requests is ``timeout_keep_alive``'s), and
closes the connection if that request's headers are not complete when it fires
(``POSE_HEADER_TIMEOUT_S``). The time to receive the body is bounded in ``ServiceMiddleware``
(``POSE_REQUEST_TIMEOUT_S``: 408 then close), and ``limit_concurrency`` makes uvicorn answer 503
above that many connections + requests in progress, except to the health probes (``/livez``,
``/readyz``), which stay answered while stuck connections hold the slots
(``bench/slow_clients.py`` measures it).
"""

from __future__ import annotations

import asyncio
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from dclpose.service.settings import Settings

#: request lines of the health probes (docs/API.md): never refused by limit_concurrency
HEALTH_PROBES = (b"GET /livez ", b"GET /readyz ", b"HEAD /livez ", b"HEAD /readyz ")


class TimedH11Protocol(H11Protocol):
    """H11Protocol that closes a connection whose request headers take over ``header_timeout_s``."""

    header_timeout_s: float = 10.0

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None
        self._configured_limit = self.limit_concurrency

    def _arm_header_timer(self) -> None:
        self._cancel_header_timer()
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _cancel_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
            return  # the headers arrived (the body is the middleware's to time)
        # a warning, so a flood of stuck clients is rate-limited in the log (logs.RateLimitFilter)
        self.logger.warning(
            "closing a connection whose request headers did not arrive within %.1f s", self.header_timeout_s
        )
        try:
            self.conn.send(h11.ConnectionClosed())
        except h11.LocalProtocolError:
            pass
        self.transport.close()

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._arm_header_timer()

    def connection_lost(self, exc) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:
            if self._header_timer is None:
                self._arm_header_timer()  # the first byte of a keep-alive connection's next request
            # Health probes are exempt from limit_concurrency (it counts open connections, stuck ones
            # included): a probe refused with 503 during a flood of stuck connections would take the
            # instance out of service, which is what such a flood is after. Probes carry no body.
            probe = data.startswith(HEALTH_PROBES)
            self.limit_concurrency = None if probe else self._configured_limit
        super().data_received(data)

    def handle_events(self) -> None:
        super().handle_events()
        if self.conn.their_state is not h11.IDLE:  # the request line and headers are complete
            self._cancel_header_timer()


class EnvTimedH11Protocol(TimedH11Protocol):
    """TimedH11Protocol with the header timeout of the process's settings (``POSE_HEADER_TIMEOUT_S``):
    a module-level class, so that uvicorn can hand it to worker processes (they unpickle classes by
    name; the class ``timed_protocol`` makes is not importable)."""

    def __init__(self, *args, **kwargs) -> None:
        from dclpose.service.settings import get_settings

        super().__init__(*args, **kwargs)
        self.header_timeout_s = get_settings().header_timeout_s


def timed_protocol(header_timeout_s: float) -> type[TimedH11Protocol]:
    """Returns a TimedH11Protocol subclass with this header timeout (uvicorn takes a class)."""
    return type("TimedH11Protocol", (TimedH11Protocol,), {"header_timeout_s": float(header_timeout_s)})


def uvicorn_config(app, settings: Settings, host: str = "127.0.0.1", port: int = 8080, **extra) -> uvicorn.Config:
    """Returns the uvicorn Config of the service with the slow-client bounds of ``settings``; with
    ``settings.workers`` > 1 ``app`` must be an import string (each worker process imports it)."""
    workers = settings.workers
    kw: dict[str, Any] = dict(
        host=host,
        port=port,
        log_config=None,
        access_log=False,
        timeout_graceful_shutdown=10,
        workers=workers,
        http=EnvTimedH11Protocol if workers > 1 else timed_protocol(settings.header_timeout_s),
        timeout_keep_alive=settings.keep_alive_s,
        limit_concurrency=settings.limit_concurrency or None,
    )
    kw.update(extra)
    return uvicorn.Config(app, **kw)
