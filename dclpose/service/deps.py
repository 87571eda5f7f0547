"""FastAPI dependencies: the loaded engine, settings, metrics and the API-key check.

Route tests replace ``get_engine`` through ``app.dependency_overrides`` with an Engine built around
a fake network; nothing else needs faking.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request

from dclpose.service.engine import Engine
from dclpose.service.metrics import Metrics
from dclpose.service.problems import ProblemError
from dclpose.service.settings import Settings


def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def get_engine(request: Request) -> Engine:
    """Returns the loaded engine; ProblemError not_ready (503 + Retry-After) while loading."""
    engine = getattr(request.app.state, "engine", None)
    if engine is None:
        error = getattr(request.app.state, "load_error", None)
        detail = f"loading the model failed: {error}" if error else "the model is still loading"
        raise ProblemError("not_ready", detail, headers={"Retry-After": "5"})
    return engine


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
EngineDep = Annotated[Engine, Depends(get_engine)]


def _presented_key(request: Request) -> str | None:
    auth = request.headers.get("authorization")
    if auth and auth[:7].lower() == "bearer ":
        return auth[7:].strip()
    return request.headers.get("x-api-key")


def require_api_key(request: Request, settings: SettingsDep) -> None:
    """Refuses requests without a configured key (401); open when no keys are configured."""
    if not settings.api_keys:
        return
    key = _presented_key(request)
    if key is None or not any(hmac.compare_digest(key.encode(), k.encode()) for k in settings.api_keys):
        raise ProblemError(
            "unauthorized",
            "send a valid key as 'Authorization: Bearer <key>' or 'X-API-Key'"
            if key is None
            else "the API key is not valid",
            headers={"WWW-Authenticate": 'Bearer realm="pose"'},
        )
