"""Service settings, read from the environment (prefix ``POSE_``) by pydantic-settings.

The most used ones are also flags of ``dclpose serve`` (a flag overrides its variable). Lists
(``POSE_API_KEYS``) are comma-separated. Settings are built in the entry point (``get_settings``),
never at import time.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from dclpose.runtime.config import RuntimeSettings
from dclpose.runtime.sessions import SessionConfig, available_cpus  # noqa: F401 (re-exported)
from dclpose.service.engine import EngineConfig

_E = EngineConfig()


class Settings(RuntimeSettings):
    """All knobs of one service process: the runtime's (``RuntimeSettings``: model folder, threads,
    limits, ICP, warnings) and the service's (HTTP, batching, memory pool, onboarding, auth, logs).
    Every field is a ``POSE_*`` environment variable; defaults come from ``RuntimeConfig`` and
    ``EngineConfig``, written once there."""

    model_config = SettingsConfigDict(env_prefix="POSE_", extra="ignore")

    host: str = Field("127.0.0.1", description="address to listen on (the container's entry point sets 0.0.0.0)")
    port: int = Field(8080, ge=0, le=65535, description="TCP port to listen on")
    workers: int = Field(
        1,
        ge=1,
        le=64,
        description="service processes sharing the port (each loads the model and runs its own graph; "
        "on 2 cores, 2 processes of 1 graph thread serve more objects per second than 1 of 2). With more "
        "than 1, POST /v1/objects is refused (each process holds its own catalogue): onboard with 1",
    )

    onboard_dir: Path | None = Field(
        None, description="where onboarded objects (mesh + features) are kept; default <model_dir>/onboarded"
    )
    max_batch: int = Field(_E.max_batch, ge=1, le=256, description="targets per onnxruntime call")
    max_queue_delay_ms: float = Field(
        _E.max_queue_delay_ms, ge=0, le=1000, description="longest wait for a batch to fill"
    )
    queue_limit: int = Field(
        _E.queue_limit,
        ge=1,
        description="targets of the pose requests in progress (upload to answer) at or beyond which "
        "a new request is refused before its body is read: 503 queue_full",
    )
    max_upload_bytes: int = Field(32 * 1024 * 1024, ge=1024, description="request body limit (413 above)")
    memory_pool_mb: float = Field(
        _E.memory_pool_bytes / 2**20,
        gt=0,
        le=65536,
        description="all pose requests in flight together: "
        "each reserves its decoded bytes + its largest possible preprocessing working set "
        "before decoding; a request that does not fit waits (memory_wait_s), then 503 memory_busy",
    )
    memory_wait_s: float = Field(_E.memory_wait_s, ge=0, le=3600, description="longest wait for room in memory_pool_mb")
    max_concurrent_onboarding: int = Field(
        _E.max_concurrent_onboarding,
        ge=1,
        le=64,
        description="onboardings (mesh check, sampling, "
        "encoding) at once; more answer 503 onboarding_busy with Retry-After",
    )
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="accepted keys (Authorization: Bearer or X-API-Key); empty = open"
    )
    # slow or stuck clients (service.server, service.middleware)
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="a connection whose request line and headers "
        "have not all arrived this long after it opened (or after its last answer) is closed",
    )
    request_timeout_s: float = Field(
        60.0,
        gt=0,
        le=3600,
        description="the whole request body must arrive within "
        "this time of the headers; else 408 request_timeout and the connection is closed",
    )
    keep_alive_s: float = Field(5.0, gt=0, le=3600, description="an idle keep-alive connection is closed after this")
    limit_concurrency: int = Field(
        256,
        ge=0,
        description="open connections + requests in progress above which uvicorn answers 503 at once; 0 = unlimited",
    )
    log_format: Literal["json", "text"] = "json"
    log_level: str = "INFO"
    load_in_background: bool = Field(
        True, description="answer /livez while loading; /readyz is 503 until loaded and warmed"
    )

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v):
        if isinstance(v, str):
            return [k.strip() for k in v.split(",") if k.strip()]
        return v

    @property
    def intra_op_threads(self) -> int:
        return SessionConfig(self.threads).intra_op_threads

    @property
    def onboard_path(self) -> Path | None:
        if self.onboard_dir is not None:
            return self.onboard_dir
        return None if self.model_dir is None else self.model_dir / "onboarded"


@lru_cache
def get_settings() -> Settings:
    """Returns the process's settings, read from the environment once."""
    return Settings()
