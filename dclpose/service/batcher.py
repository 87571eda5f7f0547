"""Micro-batching: targets from concurrent requests share one network call, off the event loop.

One worker thread owns the pose graph. It takes the oldest waiting target, waits at most
``max_delay_s`` for up to ``max_batch - 1`` more, runs them as one batch and hands each result back
to its request's event loop. ``max_batch = 1`` (the default: batching measured no throughput gain
on 2 cores) degenerates to a plain serial worker. With a ``queue_limit``, at most that many targets
wait and a submission that would overflow the queue is refused whole (``QueueFull``). The service
passes none: it bounds the work in progress before a request's body is read (``Engine.pose_slot``,
503 ``queue_full``), so the queue never refuses a request that was already uploaded and decoded.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)


class QueueFull(Exception):
    def __init__(self, waiting: int, retry_after_s: int):
        super().__init__(f"{waiting} targets are waiting")
        self.waiting = waiting
        self.retry_after_s = retry_after_s


class BatcherStopped(Exception):
    pass


@dataclass
class Outcome:
    """What one target got back: the result and where its time went."""

    result: Any
    queue_s: float
    inference_s: float
    batch_size: int
    batch_id: int


@dataclass
class _Job:
    """One payload and who waits for it: a request's event loop (``future`` + ``loop``, submit) or a
    thread (``waiter``, submit_blocking)."""

    payload: Any
    enqueued: float
    future: asyncio.Future | None = None
    loop: asyncio.AbstractEventLoop | None = None
    waiter: concurrent.futures.Future | None = None

    def cancelled(self) -> bool:
        if self.future is not None:
            return self.future.cancelled()
        return self.waiter is not None and self.waiter.cancelled()


def _resolve(fut: asyncio.Future, value=None, exc: BaseException | None = None) -> None:
    if fut.done():  # the request went away (client disconnect cancels the future)
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(value)


def _hand_back(job: _Job, value, exc) -> None:
    if job.waiter is not None:  # a waiting thread: wake it directly, no event loop in between
        if job.waiter.set_running_or_notify_cancel():  # False: it gave up (timeout) and cancelled
            if exc is not None:
                job.waiter.set_exception(exc)
            else:
                job.waiter.set_result(value)
        return
    assert job.loop is not None and job.future is not None
    try:
        job.loop.call_soon_threadsafe(_resolve, job.future, value, exc)
    except RuntimeError:  # the request's event loop is closed: nobody is waiting
        pass


class MicroBatcher:
    """Runs ``run_batch(payloads) -> results`` (same length) on a worker thread.

    Args:
        run_batch: blocking; called with 1..max_batch payloads.
        max_batch: most payloads per call.
        max_delay_s: longest wait after the first payload for the batch to fill.
        queue_limit: most payloads waiting (not counting the batch being run); None = unbounded.
        on_batch: called (batch_size, inference_s, queue_waits_s) after each batch (metrics).
        workers: threads that run batches (more than one: batches may run at once, for a graph
            that runs overlapping calls side by side, ``SessionConfig.streams``).
    """

    def __init__(
        self,
        run_batch: Callable[[list], Sequence],
        max_batch: int = 1,
        max_delay_s: float = 0.0,
        queue_limit: int | None = 64,
        on_batch: Callable[[int, float, list[float]], None] | None = None,
        name: str = "pose-batcher",
        workers: int = 1,
    ):
        if max_batch < 1 or (queue_limit is not None and queue_limit < 1) or max_delay_s < 0 or workers < 1:
            raise ValueError("need max_batch >= 1, queue_limit >= 1 (or None), max_delay_s >= 0, workers >= 1")
        self.run_batch, self.max_batch, self.max_delay_s = run_batch, max_batch, max_delay_s
        self.queue_limit, self.on_batch = queue_limit, on_batch
        self._pending: collections.deque[_Job] = collections.deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._mean_batch_s = 0.05  # running estimate for Retry-After
        self._batches = 0
        self._threads = [
            threading.Thread(target=self._loop, name=f"{name}-{i}" if workers > 1 else name, daemon=True)
            for i in range(workers)
        ]
        for t in self._threads:
            t.start()

    @property
    def waiting(self) -> int:
        return len(self._pending)

    @property
    def mean_batch_s(self) -> float:
        """A running estimate of one batch's time (seconds)."""
        return self._mean_batch_s

    def retry_after_s(self, ahead: int | None = None) -> int:
        """Returns a Retry-After estimate, at least 1 s: the time to run ``ahead`` targets (default:
        those waiting) and one more."""
        n = len(self._pending) if ahead is None else max(int(ahead), 0)
        batches = math.ceil((n + 1) / self.max_batch)
        return max(1, math.ceil(batches * self._mean_batch_s))

    def _enqueue(self, jobs: list[_Job]) -> None:
        with self._cond:
            if self._stopping:
                raise BatcherStopped("the service is shutting down")
            if self.queue_limit is not None and len(self._pending) + len(jobs) > self.queue_limit:
                raise QueueFull(len(self._pending), self.retry_after_s())
            self._pending.extend(jobs)
            self._cond.notify()

    def submit_blocking(self, payloads: Sequence, timeout_s: float | None = None) -> list[Outcome]:
        """``submit`` for a worker thread (never the event loop): blocks until every payload is run.

        The service's pose path runs decode, preprocessing and the ICP in one thread-pool call and
        waits here for the graph, so a request crosses between the event loop and the threads once
        each way instead of four times. ``timeout_s``: TimeoutError when a result takes longer
        (jobs not yet taken are dropped)."""
        if not payloads:
            return []
        now = time.perf_counter()
        waiters: list[concurrent.futures.Future] = [concurrent.futures.Future() for _ in payloads]
        self._enqueue([_Job(p, now, waiter=w) for p, w in zip(payloads, waiters)])
        deadline = None if timeout_s is None else now + timeout_s
        try:
            out = []
            for w in waiters:
                left = None if deadline is None else max(0.0, deadline - time.perf_counter())
                out.append(w.result(left))
            return out
        except BaseException:
            for w in waiters:  # jobs not yet taken by the worker need not run
                w.cancel()
            raise

    async def submit(self, payloads: Sequence) -> list[Outcome]:
        """Returns one Outcome per payload (in order); raises QueueFull or the batch's error."""
        if not payloads:
            return []
        loop = asyncio.get_running_loop()
        now = time.perf_counter()
        futures = [loop.create_future() for _ in payloads]
        self._enqueue([_Job(p, now, future=f, loop=loop) for p, f in zip(payloads, futures)])
        try:
            return list(await asyncio.gather(*futures))
        except BaseException:
            for f in futures:  # jobs not yet taken by the worker need not run
                f.cancel()
            raise

    def stop(self, timeout_s: float = 5.0) -> None:
        """Fails waiting jobs, lets the running batch finish and joins the worker."""
        with self._cond:
            self._stopping = True
            left = list(self._pending)
            self._pending.clear()
            self._cond.notify_all()
        for j in left:
            _hand_back(j, None, BatcherStopped("the service is shutting down"))
        deadline = time.perf_counter() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.perf_counter()))

    # ------------------------------------------------------------------ worker thread
    def _take_batch(self) -> list[_Job] | None:
        with self._cond:
            while True:
                while not self._pending and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return None
                deadline = self._pending[0].enqueued + self.max_delay_s
                while len(self._pending) < self.max_batch and not self._stopping:
                    remaining = deadline - time.perf_counter()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
                batch: list[_Job] = []
                while self._pending and len(batch) < self.max_batch:
                    job = self._pending.popleft()
                    if not job.cancelled():
                        batch.append(job)
                if batch:
                    return batch

    def _loop(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            t0 = time.perf_counter()
            waits = [t0 - j.enqueued for j in batch]
            try:
                results = list(self.run_batch([j.payload for j in batch]))
                if len(results) != len(batch):
                    raise RuntimeError(f"run_batch returned {len(results)} results for {len(batch)} inputs")
                exc = None
            except Exception as e:  # noqa: BLE001 - handed to the requests, which log it
                results, exc = [None] * len(batch), e
            dt = time.perf_counter() - t0
            with self._cond:  # several workers: batch ids stay distinct
                self._batches += 1
                batch_id = self._batches
                self._mean_batch_s = 0.8 * self._mean_batch_s + 0.2 * dt
            for job, res, wait in zip(batch, results, waits):
                value = None if exc else Outcome(res, wait, dt, len(batch), batch_id)
                _hand_back(job, value, exc)
            if self.on_batch is not None:
                try:
                    self.on_batch(len(batch), dt, waits)
                except Exception:  # noqa: BLE001 - metrics must not kill the worker
                    log.exception("on_batch callback failed")
