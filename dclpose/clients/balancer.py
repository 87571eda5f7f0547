"""Spread pose calls over one or several service URLs: least-busy or round-robin, with retries.

Each URL has its own ``PoseClient`` that makes one attempt per call; the retry loop lives here
(the same ``RetryPolicy`` decisions as the client's own loop), so a retry may go to another URL:
an endpoint that failed with a retryable error is avoided until its backoff (or ``Retry-After``)
has passed, as long as another one is available.
"""

from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass, replace

from dclpose.clients.client import PoseAnswer, PoseClient, PoseServiceError, RetryPolicy, new_request_id

STRATEGIES = ("least-busy", "round-robin")


@dataclass
class _Endpoint:
    url: str
    client: PoseClient
    in_flight: int = 0
    down_until: float = 0.0
    calls: int = 0
    failures: int = 0
    consecutive_failures: int = 0


class EndpointPool:
    """Thread-safe: many threads may call ``pose`` at once; ``stop`` (set) cuts retry waits short."""

    def __init__(
        self,
        urls: list[str],
        api_key: str | None = None,
        timeout_s: float = 30.0,
        retry: RetryPolicy | None = None,
        strategy: str = "least-busy",
        stop: threading.Event | None = None,
        rng: random.Random | None = None,
    ):
        if not urls:
            raise ValueError("EndpointPool needs at least one URL")
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        self.retry = retry or RetryPolicy()
        self.api_key, self.timeout_s = api_key, timeout_s
        single = replace(self.retry, max_attempts=1)
        self.endpoints = [
            _Endpoint(u, PoseClient(u, api_key=api_key, timeout=timeout_s, retry=single)) for u in dict.fromkeys(urls)
        ]
        self.strategy = strategy
        self.stop = stop or threading.Event()
        self._rng = rng or random.Random()
        self._lock = threading.Lock()
        self._next = 0

    def close(self) -> None:
        for e in self.endpoints:
            e.client.close()

    def _acquire(self) -> _Endpoint:
        with self._lock:
            now = time.monotonic()
            up = [e for e in self.endpoints if e.down_until <= now] or [min(self.endpoints, key=lambda e: e.down_until)]
            if self.strategy == "round-robin":
                e = up[self._next % len(up)]
                self._next += 1
            else:  # least-busy; ties go round the list so idle endpoints share the work
                self._next += 1
                k = self._next % len(up)
                e = min(up[k:] + up[:k], key=lambda x: x.in_flight)
            e.in_flight += 1
            e.calls += 1
            return e

    def _release(self, e: _Endpoint, err: PoseServiceError | None) -> bool:
        """Books the end of a call; after a failure marks the endpoint down and returns whether
        another endpoint is up now (then the retry goes there at once)."""
        with self._lock:
            e.in_flight -= 1
            if err is None:
                e.consecutive_failures = 0
                return False
            e.failures += 1
            e.consecutive_failures += 1
            p = self.retry
            down_s = (
                err.retry_after_s if err.retry_after_s is not None else p.backoff_s * 2 ** (e.consecutive_failures - 1)
            )
            now = time.monotonic()
            e.down_until = max(
                e.down_until,
                now + min(down_s, p.max_retry_after_s if err.retry_after_s is not None else p.max_backoff_s),
            )
            return any(x is not e and x.down_until <= now for x in self.endpoints)

    def pose(self, **kwargs) -> tuple[PoseAnswer, str]:
        """Returns (answer, url) of ``PoseClient.pose(**kwargs)`` on some endpoint, retrying as the policy says.

        A failed endpoint is avoided for its backoff (or Retry-After); the retry goes at once to
        another endpoint that is up, else waits the policy's delay. Raises the last
        PoseServiceError when the policy gives up (or ``stop`` is set while waiting).
        """
        started, attempt = time.monotonic(), 0
        request_id = kwargs.pop("request_id", None) or new_request_id()  # the same id on every attempt
        while True:
            attempt += 1
            e = self._acquire()
            try:
                answer = e.client.pose(request_id=request_id, **kwargs)
            except PoseServiceError as err:
                err.attempts = attempt
                delay = self.retry.next_delay_s(attempt, err, started, self._rng)
                other_up = self._release(e, err)
                if delay is None:
                    raise
                if self.stop.wait(0.0 if other_up else delay):
                    raise
                continue
            self._release(e, None)
            return replace(answer, attempts=attempt), e.url
