"""``PoseRuntime``: a frame and its targets in, one pose (or one error) per target out.

``estimate_frame`` is the whole synchronous path every driver runs: check the targets against the
catalogue, prepare each (preprocessing + pre-network warnings), run the pose graph on the prepared
ones, finish each (de-normalise, ICP, fit score, warnings). The service runs the same three steps
with its micro-batcher between them (``prepare_all`` / ``run`` / ``finish_all``); the Ray engine
calls ``estimate_frame``. Results are the API's ``TargetPose`` bodies; a target that fails carries
its ``PoseError`` (with ``partial``) and drivers render it as their users expect.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from dclpose.api.models import FrameSpec
from dclpose.runtime.catalog import CatalogEntry, ObjectCatalog
from dclpose.runtime.config import RuntimeConfig
from dclpose.runtime.errors import PoseError
from dclpose.runtime.frames import Frame, check_frame, decode_frame
from dclpose.runtime.network import PoseNetwork
from dclpose.runtime.pipeline import PREPROCESS_BYTES_PX, Prepared, finish_target, prepare_target, run_network


@dataclass
class TargetFailure:
    """A target that could not be estimated (only with ``options.partial``)."""

    index: int
    error: PoseError


@dataclass
class FrameResult:
    """``results[i]`` is target i's TargetPose body, or a TargetFailure; ``timing_ms`` per step."""

    results: list[dict | TargetFailure]
    timing_ms: dict[str, float]


class PoseRuntime:
    """The network and object catalogue of one artefact folder, under one RuntimeConfig."""

    def __init__(self, network: PoseNetwork, catalog: ObjectCatalog, config: RuntimeConfig = RuntimeConfig()):
        self.network = network
        self.catalog = catalog
        self.config = config

    @property
    def model_version(self) -> str:
        return self.network.model_version

    # ------------------------------------------------------------------ objects
    def prepare_entry(self, entry: CatalogEntry) -> None:
        """Builds what a catalogue entry needs beyond its features (its ICP model), once."""
        if self.config.icp.mode != "off" and entry.available:
            entry.icp_model()

    def warm_icp(self) -> float:
        """Builds every available entry's ICP model (once per entry); returns the seconds it took."""
        t0 = time.perf_counter()
        for e in self.catalog.entries():
            self.prepare_entry(e)
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ frames
    def check_targets(self, spec: FrameSpec) -> None:
        """Checks what needs no image: the target count and object ids (before decoding anything)."""
        if len(spec.targets) > self.config.max_targets:
            raise PoseError(
                "validation_error",
                f"{len(spec.targets)} targets is over the limit of {self.config.max_targets}",
                "targets",
            )
        for i, t in enumerate(spec.targets):
            self.catalog.usable(t.object_id, f"targets[{i}].object_id")

    def frame_memory(self, spec: FrameSpec, rgb: bytes, depth: bytes, masks: dict[str, bytes]) -> int:
        """Returns the bytes a frame may hold at its peak, from the image headers (nothing decoded):
        its decoded images + the largest preprocessing working set its size allows (both capped by
        ``max_decoded_bytes``); PoseError image_too_large (and the other header checks) first."""
        c = self.config
        decoded, px = check_frame(spec, rgb, depth, masks, c.max_image_pixels, c.max_decoded_bytes)
        return decoded + min(px * PREPROCESS_BYTES_PX, c.max_decoded_bytes)

    def decode(self, spec: FrameSpec, rgb: bytes, depth: bytes, masks: dict[str, bytes]) -> Frame:
        """Returns the decoded, checked frame (encoded rgb / depth / masks as the API takes them)."""
        return decode_frame(spec, rgb, depth, masks, self.config.max_image_pixels, self.config.max_decoded_bytes)

    def prepare_all(self, frame: Frame) -> list[Prepared | TargetFailure]:
        """Preprocesses every target; a failing one raises, or with ``options.partial`` is kept as a
        TargetFailure."""
        spec = frame.spec
        out: list[Prepared | TargetFailure] = []
        for i, t in enumerate(spec.targets):
            entry = self.catalog.usable(t.object_id, f"targets[{i}].object_id")
            try:
                out.append(
                    prepare_target(
                        frame,
                        i,
                        entry,
                        self.network.n_obs,
                        spec.options.seed,
                        self.config.limits,
                        self.config.max_decoded_bytes,
                    )
                )
            except PoseError as err:
                if not spec.options.partial:
                    raise
                out.append(TargetFailure(i, err))
        return out

    def run(self, batch: list[Prepared]) -> list[dict]:
        """Returns the pose graph's outputs of each prepared target (one or more graph calls)."""
        return run_network(self.network, batch) if batch else []

    def finish_all(
        self, frame: Frame, prepared: list[Prepared | TargetFailure], outputs: dict[int, dict]
    ) -> list[dict | TargetFailure]:
        """Returns each target's TargetPose body (outputs: the graph's output by target index)."""
        spec = frame.spec
        results: list[dict | TargetFailure] = []
        for i, p in enumerate(prepared):
            if isinstance(p, TargetFailure):
                results.append(p)
                continue
            results.append(
                finish_target(
                    p,
                    outputs[i],
                    spec.options.t_unit,
                    spec.targets[i].mask,
                    self.config.limits,
                    self.config.icp,
                    self.config.hypotheses,
                )
            )
        return results

    def estimate_frame(self, frame: Frame) -> FrameResult:
        """Returns every target's pose (or failure) of a decoded frame, and the time of each step."""
        t0 = time.perf_counter()
        self.check_targets(frame.spec)
        prepared = self.prepare_all(frame)
        t1 = time.perf_counter()
        jobs = [p for p in prepared if isinstance(p, Prepared)]
        outputs = dict(zip((p.index for p in jobs), self.run(jobs)))
        t2 = time.perf_counter()
        results = self.finish_all(frame, prepared, outputs)
        t3 = time.perf_counter()
        return FrameResult(
            results, {"preprocess": (t1 - t0) * 1e3, "inference": (t2 - t1) * 1e3, "postprocess": (t3 - t2) * 1e3}
        )
