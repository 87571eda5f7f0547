"""The loaded service: the runtime (``dclpose.runtime.PoseRuntime``) with the service's micro-batcher,
memory pool and onboarding slots around it.

All inference logic is the runtime's; the Engine only schedules it: one thread-pool call per
request runs ``decode``, ``prepare_all``, waits for the batched ``run`` in the batcher's thread
(``MicroBatcher.submit_blocking``) and runs ``finish_all``. Routes hold no logic beyond parsing.
Route tests build an Engine around a fake ``PoseNetwork`` and hand it over ``dependency_overrides``.

Admission happens before a request's body is read (``pose_slot``, ``onboarding_slot``, taken by
the routes' dependencies in ``dclpose.service.deps``): under overload a refused request costs its
headers and a 503, not an upload, a decode and a preprocessing.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import threading
import time
from dataclasses import dataclass

from starlette.concurrency import run_in_threadpool

from dclpose.api.models import FrameSpec
from dclpose.runtime.catalog import ObjectCatalog
from dclpose.runtime.config import HypothesisPolicy, IcpConfig, RuntimeConfig, WarningLimits
from dclpose.runtime.estimator import PoseRuntime, TargetFailure
from dclpose.runtime.network import PoseNetwork
from dclpose.runtime.pipeline import Prepared
from dclpose.runtime.sessions import SessionConfig
from dclpose.service.batcher import BatcherStopped, MicroBatcher
from dclpose.service.metrics import Metrics
from dclpose.service.problems import ProblemError, problem_body

log = logging.getLogger(__name__)

#: requests reserving at least this much give freed memory back to the OS when they end (malloc_trim)
TRIM_BYTES = 16 * 2**20


def _load_malloc_trim():
    try:
        return ctypes.CDLL("libc.so.6").malloc_trim  # glibc only
    except (OSError, AttributeError):
        return None


_MALLOC_TRIM = _load_malloc_trim()


def release_memory() -> bool:
    """Returns freed heap memory to the OS (glibc ``malloc_trim(0)``); False where unavailable."""
    if _MALLOC_TRIM is None:
        return False
    _MALLOC_TRIM(0)
    return True


_R = RuntimeConfig()


@dataclass
class EngineConfig:
    """The service's scheduling knobs, and the runtime's (defaults: RuntimeConfig's)."""

    max_batch: int = 1  # targets per graph call (POSE_MAX_BATCH)
    max_queue_delay_ms: float = 0.0  # longest wait for a batch to fill
    queue_limit: int = 64  # targets in progress at or beyond this: a new request answers 503 queue_full
    memory_pool_bytes: int = 384 * 2**20  # all requests in flight (POSE_MEMORY_POOL_MB)
    memory_wait_s: float = 10.0
    max_concurrent_onboarding: int = 1  # POSE_MAX_CONCURRENT_ONBOARDING
    # the runtime's
    max_image_pixels: int = _R.max_image_pixels
    max_targets: int = _R.max_targets
    max_decoded_bytes: int = _R.max_decoded_bytes  # per request (POSE_MAX_DECODED_MB)
    limits: WarningLimits = _R.limits
    icp: IcpConfig = _R.icp
    hypotheses: HypothesisPolicy = _R.hypotheses
    session: SessionConfig = _R.session
    blas_threads: int = _R.blas_threads

    def runtime_config(self) -> RuntimeConfig:
        return RuntimeConfig(
            session=self.session,
            blas_threads=self.blas_threads,
            max_image_pixels=self.max_image_pixels,
            max_decoded_bytes=self.max_decoded_bytes,
            max_targets=self.max_targets,
            limits=self.limits,
            icp=self.icp,
            hypotheses=self.hypotheses,
        )


class Engine:
    """Everything a request needs once the model is loaded."""

    def __init__(
        self,
        network: PoseNetwork,
        catalog: ObjectCatalog,
        config: EngineConfig,
        metrics: Metrics | None = None,
        onboarding=None,
        info: dict | None = None,
    ):
        self.runtime = PoseRuntime(network, catalog, config.runtime_config())
        self.config = config
        self.metrics = metrics or Metrics()
        self.onboarding = onboarding  # service.onboarding.OnboardStore or None
        self.info = info or {}
        self.batcher = MicroBatcher(  # unbounded: pose_slot bounds the work in progress, before the body
            self._run_batch,
            config.max_batch,
            config.max_queue_delay_ms / 1e3,
            None,
            on_batch=self._observe_batch,
            workers=config.session.streams,
        )
        if onboarding is not None:
            onboarding.on_entry = self.runtime.prepare_entry  # onboarded objects get their ICP model at once
        # The ICP models (~0.3 s an object) are built after the service is ready, in the background:
        # they were most of the cold start (2.4 of 3.8 s in the container). A request that needs one
        # not built yet builds it, or waits for it (CatalogEntry.icp_model is built once, under a lock).
        self.icp_build_s: float | None = None  # seconds, once the background build is done
        self._icp_thread = threading.Thread(target=self._warm_icp, name="icp-warm-up", daemon=True)
        self._icp_thread.start()
        self.memory_in_use = 0  # bytes reserved by the pose requests in flight (event loop only)
        self.pose_in_progress = 0  # targets of the admitted POST /v1/pose (event loop only): pose_slot
        self.onboarding_in_progress = 0  # POST /v1/objects in progress (event loop only)
        self._memory_freed: asyncio.Condition | None = None

    def _warm_icp(self) -> None:
        try:
            self.icp_build_s = self.runtime.warm_icp()
        except Exception:  # noqa: BLE001 - a model that fails is built (and reported) at its first request
            log.exception("building the ICP models in the background failed")
            return
        n = sum(e.available for e in self.runtime.catalog.entries())
        log.info("ICP models of %d objects built in %.0f ms (in the background)", n, self.icp_build_s * 1e3)

    def wait_icp_warm(self, timeout_s: float | None = None) -> bool:
        """Waits for the background ICP build; True if it is done."""
        self._icp_thread.join(timeout_s)
        return not self._icp_thread.is_alive()

    @property
    def network(self) -> PoseNetwork:
        return self.runtime.network

    @property
    def catalog(self) -> ObjectCatalog:
        return self.runtime.catalog

    @property
    def model_version(self) -> str:
        return self.network.model_version

    def close(self) -> None:
        self.batcher.stop()

    # ------------------------------------------------------------------ batching
    def _run_batch(self, batch: list[Prepared]) -> list[dict]:
        return self.runtime.run(batch)

    def _observe_batch(self, size: int, seconds: float, waits: list[float]) -> None:
        m = self.metrics
        m.batch_size.observe(size)
        m.inference.observe(seconds)
        for w in waits:
            m.queue_wait.observe(w)
        m.queue_depth.set(self.batcher.waiting)

    # ------------------------------------------------------------------ pose
    def check_request(self, spec: FrameSpec) -> None:
        """Checks what needs no image: target count and object ids (before decoding anything)."""
        self.runtime.check_targets(spec)

    def frame_memory(self, spec: FrameSpec, rgb: bytes, depth: bytes, masks: dict[str, bytes]) -> int:
        """Returns the bytes a request may hold at its peak, from the image headers (the runtime's
        ``frame_memory``)."""
        return self.runtime.frame_memory(spec, rgb, depth, masks)

    @contextlib.asynccontextmanager
    async def reserve_memory(self, nbytes: int):
        """Holds ``nbytes`` of the memory pool while the block runs; waits up to ``memory_wait_s`` for
        room, then ProblemError memory_busy (503, Retry-After). A request larger than the whole pool
        runs alone."""
        c = self.config
        nbytes = min(int(nbytes), c.memory_pool_bytes)
        if self._memory_freed is None:
            self._memory_freed = asyncio.Condition()
        cond = self._memory_freed

        def fits() -> bool:
            return self.memory_in_use + nbytes <= c.memory_pool_bytes

        async with cond:
            if not fits():
                try:
                    await asyncio.wait_for(cond.wait_for(fits), c.memory_wait_s)
                except asyncio.TimeoutError:
                    raise ProblemError(
                        "memory_busy",
                        f"this request needs {nbytes / 2**20:.0f} MiB and "
                        f"{self.memory_in_use / 2**20:.0f} of {c.memory_pool_bytes / 2**20:.0f} MiB are held by "
                        f"requests in progress (POSE_MEMORY_POOL_MB); retry shortly",
                        headers={"Retry-After": "1"},
                    ) from None
            self.memory_in_use += nbytes
        try:
            yield
        finally:
            async with cond:
                self.memory_in_use -= nbytes
                cond.notify_all()
            if nbytes >= TRIM_BYTES:
                await run_in_threadpool(release_memory)

    @contextlib.contextmanager
    def pose_slot(self):
        """Admits one POST /v1/pose before its body is read, and holds its place until it is answered
        (event loop only: no await between the check and the increment).

        A request is refused with ProblemError queue_full (503, Retry-After) when the admitted
        requests' targets already reach ``queue_limit``. It is admitted as one target (its body, and
        so its target count, is not known yet); ``PoseSlot.hold`` counts the rest once its spec is
        read. The slot is released however the request ends (answer, error, client disconnect)."""
        limit = self.config.queue_limit
        if self.pose_in_progress >= limit:
            retry = self.batcher.retry_after_s(self.pose_in_progress)
            raise ProblemError(
                "queue_full",
                f"{self.pose_in_progress} targets are in progress (POSE_QUEUE_LIMIT={limit}); retry in {retry} s",
                headers={"Retry-After": str(retry)},
            )
        slot = PoseSlot(self)
        self.pose_in_progress += 1
        try:
            yield slot
        finally:
            self.pose_in_progress -= slot.targets

    @contextlib.contextmanager
    def onboarding_slot(self):
        """Holds one of ``max_concurrent_onboarding`` slots (event loop only: no await between the
        check and the increment); ProblemError onboarding_busy (503, Retry-After) when all are taken."""
        limit = self.config.max_concurrent_onboarding
        if self.onboarding_in_progress >= limit:
            raise ProblemError(
                "onboarding_busy",
                f"{self.onboarding_in_progress} onboarding(s) in progress "
                f"(POSE_MAX_CONCURRENT_ONBOARDING={limit}); retry shortly",
                headers={"Retry-After": "5"},
            )
        self.onboarding_in_progress += 1
        try:
            yield
        finally:
            self.onboarding_in_progress -= 1

    async def estimate(
        self,
        spec: FrameSpec,
        parts: tuple[bytes, bytes, dict[str, bytes]],
        request_id: str,
        instance: str,
        timing: dict,
        t0: float,
    ) -> dict:
        """Returns the PoseResponse body of one request's encoded parts (rgb, depth, masks); fills
        timing (ms since ``t0``, the request's start, for the decode; each step's own time after it).

        The whole request runs in ONE thread-pool call (decode, preprocessing, the graph through
        the micro-batcher, ICP and fit score): a request crosses between the event loop and the
        threads once each way, where a call per step crossed four times (each crossing wakes the
        event loop; at one client that was a measurable part of the latency)."""
        return await run_in_threadpool(self._estimate_in_thread, spec, parts, request_id, instance, timing, t0)

    def _estimate_in_thread(
        self,
        spec: FrameSpec,
        parts: tuple[bytes, bytes, dict[str, bytes]],
        request_id: str,
        instance: str,
        timing: dict,
        t0: float,
    ) -> dict:
        frame = self.runtime.decode(spec, *parts)
        t1 = time.perf_counter()
        prepared = self.runtime.prepare_all(frame)
        t2 = time.perf_counter()
        jobs = [p for p in prepared if isinstance(p, Prepared)]
        try:  # admitted before its body was read (pose_slot): the queue takes every target
            outcomes = self.batcher.submit_blocking(jobs)
        except BatcherStopped as err:
            raise ProblemError("not_ready", str(err), headers={"Retry-After": "5"}) from None
        finally:
            self.metrics.queue_depth.set(self.batcher.waiting)
        t3 = time.perf_counter()
        by_index = {p.index: o.result for p, o in zip(jobs, outcomes)}
        results = []
        for i, r in enumerate(self.runtime.finish_all(frame, prepared, by_index)):
            if isinstance(r, TargetFailure):
                t, e = spec.targets[i], r.error
                self.metrics.targets.inc(outcome=e.kind)
                results.append(
                    {
                        "object_id": t.object_id,
                        "mask": t.mask,
                        "t_unit": spec.options.t_unit,
                        "error": problem_body(e.kind, e.detail, instance, request_id, e.field),
                    }
                )
            else:
                self.metrics.targets.inc(outcome="ok")
                results.append(r)
        t4 = time.perf_counter()
        timing.update(
            decode=(t1 - t0) * 1e3,
            preprocess=(t2 - t1) * 1e3,
            queue=max((o.queue_s for o in outcomes), default=0.0) * 1e3,
            inference=_distinct_batch_time(outcomes) * 1e3,
            postprocess=(t4 - t3) * 1e3,
        )
        return {"request_id": request_id, "model_version": self.model_version, "results": results}


class PoseSlot:
    """One admitted pose request's place in ``Engine.pose_in_progress``: 1 target until ``hold``."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.targets = 1

    def hold(self, n_targets: int) -> None:
        """Counts the request as ``n_targets`` (its spec, read after admission); never refuses: the
        request is already uploaded, so refusing it now would waste what admission saved."""
        n = max(int(n_targets), 1)
        self.engine.pose_in_progress += n - self.targets
        self.targets = n


def _distinct_batch_time(outcomes) -> float:
    """Returns the summed time of the distinct batches that ran these outcomes."""
    seen, total = set(), 0.0
    for o in outcomes:
        if o.batch_id not in seen:
            seen.add(o.batch_id)
            total += o.inference_s
    return total
