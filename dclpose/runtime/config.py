"""Every default of inference, written once: ``RuntimeConfig`` (and the settings it is read from).

``RuntimeConfig`` is what ``PoseRuntime`` runs under. ``RuntimeSettings`` reads the same knobs from
``POSE_*`` environment variables (pydantic-settings) with these defaults; the service's ``Settings``
extends it with its HTTP knobs, and the Ray engine reads it directly, so both run with one set of
defaults.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, cast

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from dclpose.core.hypotheses import HYPOTHESIS_MODES, HypothesisParams, HypothesisPolicy  # noqa: F401 (re-exported)
from dclpose.core.icp import IcpParams
from dclpose.runtime.sessions import SessionConfig

ICP_MODES = ("auto", "on", "off")
MIB = 2**20


@dataclass(frozen=True)
class IcpConfig:
    """``mode`` (``POSE_ICP``): "on" refines every target (with the object's mesh where the runtime
    knows it, else its cached points); "auto" only objects with a mesh, and keeps the refined pose
    only if the fit score does not drop; "off" answers the network's pose."""

    mode: str = "on"
    params: IcpParams = IcpParams()


@dataclass(frozen=True)
class WarningLimits:
    """When a pose answer carries a warning: fit score below ``min_fit_score`` (``low_fit``), target
    depth outside ``depth_range_m`` (``depth_out_of_range``), mask within ``border_px`` of the image
    edge (``near_border``)."""

    min_fit_score: float = 0.5
    depth_range_m: tuple[float, float] = (0.1, 3.0)
    border_px: int = 2


@dataclass(frozen=True)
class RuntimeConfig:
    """Everything ``PoseRuntime`` needs beyond the artefact folder."""

    # the product default: openvino bf16 where it is installed on an AMX / AVX512-BF16 CPU, else
    # onnxruntime fp32 (accuracy of each in docs/RESULTS.md, speed in docs/BENCHMARKS.md)
    session: SessionConfig = SessionConfig(backend="auto", precision="auto")
    blas_threads: int = 1  # numpy's BLAS threads (sessions.limit_blas_threads); 0 leaves them as they are
    max_image_pixels: int = 4096 * 3072  # the largest colour mode of common RGB-D cameras (Azure Kinect)
    max_decoded_bytes: int = 128 * MIB  # per frame: decoded images + each target's preprocessing
    max_targets: int = 64  # per frame
    limits: WarningLimits = field(default_factory=WarningLimits)
    icp: IcpConfig = field(default_factory=IcpConfig)
    # the rotation search after the ICP (dclpose.core.hypotheses; docs/OWN_OBJECTS.md measures it)
    hypotheses: HypothesisPolicy = field(default_factory=HypothesisPolicy)


_D = RuntimeConfig()


class RuntimeSettings(BaseSettings):
    """The runtime's knobs as ``POSE_*`` environment variables (defaults: ``RuntimeConfig``'s)."""

    model_config = SettingsConfigDict(env_prefix="POSE_", extra="ignore")

    model_dir: Path | None = Field(None, description="artefact folder: manifest.json, *.onnx, features/")
    models_dir: Path | None = Field(
        None,
        description="BOP models folder of the exported objects (models_info.json + PLYs in mm): "
        "verifies their mesh hashes and rebuilds stale features; default <model_dir>/models "
        "if present, else features are verified without their meshes",
    )
    cache_dir: Path | None = Field(
        None,
        description="writable folder for rebuilt feature-cache entries when the "
        "model folder's features/ is read-only (POSE_CACHE_DIR)",
    )
    threads: int = Field(
        _D.session.threads, ge=0, description="intra-op threads of the graphs; 0 = the CPUs this process may use"
    )
    infer_streams: int = Field(
        _D.session.streams,
        ge=1,
        le=64,
        description="pose-graph calls that may run at once (openvino: overlapping calls run side by "
        "side on a share of the threads each, a lone call on all of them; docs/BENCHMARKS.md)",
    )
    ort_spinning: bool = Field(
        _D.session.spinning,
        description="onnxruntime intra-op threads busy-wait between "
        "calls (off by default: on 2 cores spinning threads slow decoding and preprocessing, "
        "p50 at concurrency 1 was 69 ms with it and 44 ms without, docs/BENCHMARKS.md)",
    )
    backend: Literal["auto", "onnxruntime", "openvino"] = Field(
        cast(Literal["auto", "onnxruntime", "openvino"], _D.session.backend),  # SessionConfig: a plain str
        description="inference backend of the graphs: onnxruntime, openvino (the 'openvino' extra; "
        "the container's only one), or auto: openvino where installed on a CPU with native bf16 "
        "(AMX / AVX512-BF16) or where onnxruntime is absent, else onnxruntime",
    )
    precision: Literal["auto", "fp32", "bf16", "int8"] = Field(
        cast(Literal["auto", "fp32", "bf16", "int8"], _D.session.precision),
        description="pose graph precision: fp32; bf16 (openvino on AMX / AVX512-BF16 CPUs: matrix "
        "products in bf16, the rest fp32); int8 (the artefact folder's int8 graph, if exported); "
        "auto: bf16 where the backend and CPU give it, else fp32",
    )
    pose_variant: Literal["fp32", "int8"] | None = Field(
        None,
        description="deprecated: POSE_PRECISION (fp32 or int8) replaces it; where it is set and "
        "POSE_PRECISION is auto, it is taken as the precision",
    )
    blas_threads: int = Field(
        _D.blas_threads,
        ge=0,
        description="numpy's BLAS (OpenBLAS) threads in this process; 0 = leave them as they are. 1 by "
        "default: more only busy-wait on the cores the graphs need (docs/BENCHMARKS.md)",
    )
    max_image_pixels: int = Field(
        _D.max_image_pixels,
        ge=1,
        description="width x height limit of any image "
        "(default 4096 x 3072, the largest colour mode of common RGB-D cameras, e.g. Azure Kinect)",
    )
    max_decoded_mb: float = Field(
        _D.max_decoded_bytes / MIB,
        gt=0,
        le=65536,
        description="per request: the "
        "decoded rgb + depth + masks (from the image headers, before decoding) and each "
        "target's preprocessing working set (120 bytes per pixel of its mask's box) must "
        "fit; else 422 image_too_large",
    )
    max_targets: int = Field(_D.max_targets, ge=1, description="targets per pose request")
    icp: Literal["auto", "on", "off"] = Field(
        cast(Literal["auto", "on", "off"], _D.icp.mode),  # IcpConfig keeps it as a plain str
        description="ICP refinement after the network (dclpose.core.icp): 'on' every target (against "
        "the object's mesh where known, else its cached points), 'auto' only objects with a "
        "mesh and only where the fit score does not drop, 'off' the network's pose",
    )
    hypotheses: Literal["auto", "always", "off"] = Field(
        cast(Literal["auto", "always", "off"], _D.hypotheses.mode),
        description="rotation search after the ICP (dclpose.core.hypotheses): 'auto' for a target "
        "whose fit score is below hypothesis_fit, 'always' every target, 'off' none; needs the ICP "
        "(not with icp 'off'). 144 rotations spread over SO(3) about the network's pose are ranked, the "
        "best hypothesis_refine refined coarse and the best 2 of those (4 for an onboarded object) on "
        "all points; the pose with the best fit score is answered",
    )
    hypothesis_fit: float = Field(
        _D.hypotheses.min_fit, ge=0, le=1, description="'auto' searches targets whose fit score is below this"
    )
    hypothesis_fit_refined: float = Field(
        _D.hypotheses.min_fit_refined,
        ge=0,
        le=1,
        description="... but a trained object whose pose the ICP refined, turning it less than "
        "hypothesis_turn_deg, only below this (never above hypothesis_fit): a fit between the two is most "
        "often background bled in through a loose mask around a right pose (docs/BENCHMARKS.md 0.14); "
        "set it to hypothesis_fit for the rule before 2026-12-24",
    )
    hypothesis_turn_deg: float = Field(
        _D.hypotheses.min_turn_deg,
        ge=0,
        le=180,
        description="an ICP turn of the network's rotation from which hypothesis_fit applies again (degrees)",
    )
    hypothesis_refine: int = Field(
        _D.hypotheses.seen.top_k,
        ge=1,
        le=143,
        description="seeds refined (coarse, on 64 observed points) per search, of 143: more finds more "
        "of the right poses at more CPU (docs/BENCHMARKS.md 0.9)",
    )
    min_fit_score: float = Field(
        _D.limits.min_fit_score, ge=0, le=1, description="below this a 'low_fit' warning is added"
    )
    depth_range_m: tuple[float, float] = Field(
        _D.limits.depth_range_m, description="median target depth outside -> warning"
    )
    border_px: int = Field(
        _D.limits.border_px, ge=0, description="a mask this close to the image edge is reported as truncated"
    )

    def model_post_init(self, context, /) -> None:
        if self.pose_variant is not None:
            logging.getLogger(__name__).warning(
                "POSE_POSE_VARIANT is deprecated: set POSE_PRECISION=%s instead%s",
                self.pose_variant,
                "" if self.precision == "auto" else f" (POSE_PRECISION={self.precision} wins)",
            )

    def runtime_config(self) -> RuntimeConfig:
        return RuntimeConfig(
            session=SessionConfig(
                self.threads,
                self.ort_spinning,
                backend=self.backend,
                precision=self.effective_precision,
                streams=self.infer_streams,
            ),
            blas_threads=self.blas_threads,
            max_image_pixels=self.max_image_pixels,
            max_decoded_bytes=int(self.max_decoded_mb * MIB),
            max_targets=self.max_targets,
            limits=WarningLimits(self.min_fit_score, self.depth_range_m, self.border_px),
            icp=IcpConfig(self.icp),
            hypotheses=HypothesisPolicy(
                self.hypotheses,
                self.hypothesis_fit,
                min_fit_refined=self.hypothesis_fit_refined,
                min_turn_deg=self.hypothesis_turn_deg,
            ).refining(self.hypothesis_refine),
        )

    @property
    def effective_precision(self) -> str:
        """precision, or the deprecated pose_variant where only that was set."""
        if self.pose_variant is not None and self.precision == "auto":
            return self.pose_variant
        return self.precision

    @property
    def models_path(self) -> Path | None:
        """models_dir, else <model_dir>/models where it has a models_info.json, else None."""
        if self.models_dir is not None:
            return self.models_dir
        if self.model_dir is not None and (self.model_dir / "models" / "models_info.json").is_file():
            return self.model_dir / "models"
        return None
