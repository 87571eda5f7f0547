"""Service settings, read from the environment (prefix ``POSE_``) by pydantic-settings.

Every setting is also a CLI flag of ``python -m dclpose.service`` where it matters at start-up. Lists
(``POSE_API_KEYS``) are comma-separated. Settings are built in the entry point (``get_settings``),
never at import time.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


def available_cpus() -> int:
    """Returns the CPUs this process may run on (the container's, not the host's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """All knobs of one service process."""

    model_config = SettingsConfigDict(env_prefix="POSE_", extra="ignore")

    model_dir: Path | None = Field(None, description="artefact folder: manifest.json, *.onnx, features/")
    models_dir: Path | None = Field(
        None, description="BOP models folder of the exported objects (models_info.json + PLYs in mm): "
                          "verifies their mesh hashes and rebuilds stale features; default <model_dir>/models "
                          "if present, else features are verified without their meshes")
    onboard_dir: Path | None = Field(
        None, description="where onboarded objects (mesh + features) are kept; default <model_dir>/onboarded")
    threads: int = Field(0, ge=0, description="onnxruntime intra-op threads; 0 = the CPUs this process may use")
    ort_spinning: bool = Field(False, description="onnxruntime intra-op threads busy-wait between calls "
                               "(POSE_ORT_SPINNING; off by default: on 2 cores spinning threads slow decoding and preprocessing, "
                               "p50 at concurrency 1 was 69 ms with it and 44 ms without, docs/BENCHMARKS.md)")
    pose_variant: Literal["fp32", "int8"] = "fp32"
    max_batch: int = Field(1, ge=1, le=256, description="targets per onnxruntime call")
    max_queue_delay_ms: float = Field(0.0, ge=0, le=1000, description="longest wait for a batch to fill")
    queue_limit: int = Field(64, ge=1, description="targets waiting beyond this answer 503 queue_full")
    max_upload_bytes: int = Field(32 * 1024 * 1024, ge=1024, description="request body limit (413 above)")
    max_image_pixels: int = Field(4096 * 3072, ge=1, description="width x height limit of any image (default "
                                  "4096 x 3072, the largest colour mode of common RGB-D cameras, e.g. Azure Kinect)")
    max_decoded_mb: float = Field(128.0, gt=0, le=65536, description="per request: the decoded rgb + depth + masks "
                                  "(from the image headers, before decoding) and each target's preprocessing "
                                  "working set (120 bytes per pixel of its mask's box) must fit; else 422 image_too_large")
    memory_pool_mb: float = Field(384.0, gt=0, le=65536, description="all pose requests in flight together: "
                                  "each reserves its decoded bytes + its largest possible preprocessing working set "
                                  "before decoding; a request that does not fit waits (memory_wait_s), then 503 memory_busy")
    memory_wait_s: float = Field(10.0, ge=0, le=3600, description="longest wait for room in memory_pool_mb")
    max_concurrent_onboarding: int = Field(1, ge=1, le=64, description="onboardings (mesh check, sampling, "
                                           "encoding) at once; more answer 503 onboarding_busy with Retry-After")
    cache_dir: Path | None = Field(None, description="writable folder for rebuilt feature-cache entries when the "
                                   "model folder's features/ is read-only (POSE_CACHE_DIR)")
    max_targets: int = Field(64, ge=1, description="targets per pose request")
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="accepted keys (Authorization: Bearer or X-API-Key); empty = open")
    # slow or stuck clients (service.server, service.middleware)
    header_timeout_s: float = Field(10.0, gt=0, le=3600, description="a connection whose request line and headers "
                                    "have not all arrived this long after it opened (or after its last answer) is closed")
    request_timeout_s: float = Field(60.0, gt=0, le=3600, description="the whole request body must arrive within "
                                     "this time of the headers; else 408 request_timeout and the connection is closed")
    keep_alive_s: float = Field(5.0, gt=0, le=3600, description="an idle keep-alive connection is closed after this")
    limit_concurrency: int = Field(256, ge=0, description="open connections + requests in progress above which "
                                   "uvicorn answers 503 at once; 0 = unlimited")
    log_format: Literal["json", "text"] = "json"
    log_level: str = "INFO"
    load_in_background: bool = Field(
        True, description="answer /livez while loading; /readyz is 503 until loaded and warmed")
    icp: Literal["auto", "on", "off"] = Field(
        "on", description="ICP refinement after the network (dclpose.core.icp): 'on' every target (against the "
                          "object's mesh where known, else its cached points), 'auto' only objects with a mesh "
                          "and only where the fit score does not drop, 'off' the network's pose")
    # warnings
    min_fit_score: float = Field(0.5, ge=0, le=1, description="below this a 'low_fit' warning is added")
    depth_range_m: tuple[float, float] = Field((0.1, 3.0), description="median target depth outside -> warning")
    border_px: int = Field(2, ge=0, description="a mask this close to the image edge is reported as truncated")

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v):
        if isinstance(v, str):
            return [k.strip() for k in v.split(",") if k.strip()]
        return v

    @property
    def intra_op_threads(self) -> int:
        return self.threads or available_cpus()

    @property
    def models_path(self) -> Path | None:
        if self.models_dir is not None:
            return self.models_dir
        if self.model_dir is not None and (self.model_dir / "models" / "models_info.json").is_file():
            return self.model_dir / "models"
        return None

    @property
    def onboard_path(self) -> Path | None:
        if self.onboard_dir is not None:
            return self.onboard_dir
        return None if self.model_dir is None else self.model_dir / "onboarded"


@lru_cache
def get_settings() -> Settings:
    """Returns the process's settings, read from the environment once."""
    return Settings()
