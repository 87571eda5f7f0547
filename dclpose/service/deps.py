"""FastAPI dependencies: the loaded engine, settings, metrics, the API-key check and admission.

Route tests replace ``get_engine`` through ``app.dependency_overrides`` with an Engine built around
a fake network; nothing else needs faking.

Admission (``PoseSlotDep``, ``OnboardingSlotDep``) runs after the API key and the engine's
readiness and before the route reads a byte of the body (the routes declare no body parameter, so
FastAPI reads nothing first): a request refused with 503 + Retry-After costs its headers only. The
slot is held until the answer has been sent (``scope="request"``) and released however the request
ends: answered, failed, timed out or abandoned by its client.
"""

from __future__ import annotations

import hmac
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import Depends, Request

from dclpose.service.engine import Engine, PoseSlot
from dclpose.service.metrics import Metrics
from dclpose.service.problems import ProblemError
from dclpose.service.settings import Settings

# Every dependency is ``async def``: FastAPI runs a plain ``def`` dependency in the thread pool, a
# round trip through a worker thread for what is an attribute lookup (three per pose request).


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def get_engine(request: Request) -> Engine:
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


# async: they run on the event loop, where the slot counters live (no thread between check and count)
async def admit_pose(engine: EngineDep) -> AsyncIterator[PoseSlot]:
    """Admits a POST /v1/pose before its body is read (``Engine.pose_slot``: 503 queue_full)."""
    with engine.pose_slot() as slot:
        yield slot


async def admit_onboarding(engine: EngineDep) -> AsyncIterator[None]:
    """Admits a POST /v1/objects before its body is read (``Engine.onboarding_slot``: 503 onboarding_busy)."""
    with engine.onboarding_slot():
        yield


PoseSlotDep = Annotated[PoseSlot, Depends(admit_pose, scope="request")]
OnboardingSlotDep = Annotated[None, Depends(admit_onboarding, scope="request")]


def _presented_key(request: Request) -> str | None:
    auth = request.headers.get("authorization")
    if auth and auth[:7].lower() == "bearer ":
        return auth[7:].strip()
    return request.headers.get("x-api-key")


async def require_api_key(request: Request, settings: SettingsDep) -> None:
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
