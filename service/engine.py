"""The loaded service: network, object catalogue, batcher and the request-level pose pipeline.

Routes hold no logic beyond parsing: they call ``Engine.estimate`` and ``Engine.onboard``. Route
tests build an Engine around a fake ``PoseNetwork`` and hand it over ``dependency_overrides``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from starlette.concurrency import run_in_threadpool

from service.batcher import BatcherStopped, MicroBatcher, QueueFull
from service.catalog import ObjectCatalog
from service.inputs import Frame, decode_frame
from service.metrics import Metrics
from service.network import PoseNetwork
from service.pipeline import IcpConfig, Prepared, WarningLimits, finish_target, prepare_target, run_network
from service.problems import ProblemError, problem_body
from service.schemas import FrameSpec

log = logging.getLogger(__name__)


@dataclass
class EngineConfig:
    max_batch: int = 1
    max_queue_delay_ms: float = 0.0
    queue_limit: int = 64
    max_image_pixels: int = 4096 * 4096
    max_targets: int = 64
    limits: WarningLimits = WarningLimits()
    icp: IcpConfig = IcpConfig()


class Engine:
    """Everything a request needs once the model is loaded."""

    def __init__(self, network: PoseNetwork, catalog: ObjectCatalog, config: EngineConfig,
                 metrics: Metrics | None = None, onboarding=None, info: dict | None = None):
        self.network = network
        self.catalog = catalog
        self.config = config
        self.metrics = metrics or Metrics()
        self.onboarding = onboarding  # service.onboarding.OnboardStore or None
        self.info = info or {}
        self.batcher = MicroBatcher(self._run_batch, config.max_batch, config.max_queue_delay_ms / 1e3,
                                    config.queue_limit, on_batch=self._observe_batch)
        if onboarding is not None:
            onboarding.on_entry = self.prepare_entry  # onboarded objects get their ICP model at once
        self.icp_build_s = self.warm_icp()

    def prepare_entry(self, entry) -> None:
        """Builds what a catalogue entry needs beyond its features (its ICP model), once."""
        if self.config.icp.mode != "off" and entry.available:
            entry.icp_model()

    def warm_icp(self) -> float:
        """Builds every available entry's ICP model (once per entry); returns the seconds it took."""
        t0 = time.perf_counter()
        for e in self.catalog.entries():
            self.prepare_entry(e)
        return time.perf_counter() - t0

    @property
    def model_version(self) -> str:
        return self.network.model_version

    def close(self) -> None:
        self.batcher.stop()

    # ------------------------------------------------------------------ batching
    def _run_batch(self, batch: list[Prepared]) -> list[dict]:
        return run_network(self.network, batch)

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
        if len(spec.targets) > self.config.max_targets:
            raise ProblemError("validation_error", f"{len(spec.targets)} targets is over the limit of "
                               f"{self.config.max_targets}", "targets")
        for i, t in enumerate(spec.targets):
            self.catalog.usable(t.object_id, f"targets[{i}].object_id")

    def decode(self, spec: FrameSpec, rgb: bytes, depth: bytes, masks: dict[str, bytes]) -> Frame:
        return decode_frame(spec, rgb, depth, masks, self.config.max_image_pixels)

    def _prepare_all(self, frame: Frame) -> list[Prepared | ProblemError]:
        spec = frame.spec
        out: list[Prepared | ProblemError] = []
        for i, t in enumerate(spec.targets):
            entry = self.catalog.usable(t.object_id, f"targets[{i}].object_id")
            try:
                out.append(prepare_target(frame, i, entry, self.network.n_obs, spec.options.seed,
                                          self.config.limits))
            except ProblemError as err:
                if not spec.options.partial:
                    raise
                out.append(err)
        return out

    async def estimate(self, frame: Frame, request_id: str, instance: str, timing: dict) -> dict:
        """Returns the PoseResponse body for a decoded frame; fills timing (ms) as it goes."""
        spec = frame.spec
        t0 = time.perf_counter()
        prepared = await run_in_threadpool(self._prepare_all, frame)
        t1 = time.perf_counter()
        jobs = [p for p in prepared if isinstance(p, Prepared)]
        try:
            outcomes = await self.batcher.submit(jobs)
        except QueueFull as err:
            raise ProblemError("queue_full", f"{err.waiting} targets are waiting (limit "
                               f"{self.config.queue_limit}); retry in {err.retry_after_s} s",
                               headers={"Retry-After": str(err.retry_after_s)}) from None
        except BatcherStopped as err:
            raise ProblemError("not_ready", str(err), headers={"Retry-After": "5"}) from None
        finally:
            self.metrics.queue_depth.set(self.batcher.waiting)
        t2 = time.perf_counter()
        by_index = {p.index: o for p, o in zip(jobs, outcomes)}
        limits, icp = self.config.limits, self.config.icp

        def finish() -> list[dict]:
            results = []
            for i, p in enumerate(prepared):
                t = spec.targets[i]
                if isinstance(p, ProblemError):
                    self.metrics.targets.inc(outcome=p.kind)
                    results.append({"object_id": t.object_id, "mask": t.mask, "t_unit": spec.options.t_unit,
                                    "error": problem_body(p.kind, p.detail, instance, request_id, p.field)})
                    continue
                results.append(finish_target(p, by_index[i].result, spec.options.t_unit, t.mask, limits, icp))
                self.metrics.targets.inc(outcome="ok")
            return results

        results = await run_in_threadpool(finish)
        t3 = time.perf_counter()
        timing.update(
            preprocess=(t1 - t0) * 1e3,
            queue=max((o.queue_s for o in outcomes), default=0.0) * 1e3,
            inference=_distinct_batch_time(outcomes) * 1e3,
            postprocess=(t3 - t2) * 1e3,
        )
        return {"request_id": request_id, "model_version": self.model_version, "results": results}


def _distinct_batch_time(outcomes) -> float:
    """Returns the summed time of the distinct batches that ran these outcomes."""
    seen, total = set(), 0.0
    for o in outcomes:
        if o.batch_id not in seen:
            seen.add(o.batch_id)
            total += o.inference_s
    return total
