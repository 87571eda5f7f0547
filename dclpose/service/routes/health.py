"""Probes: /livez (process up, never touches the model), /readyz (loaded, cache verified, warmed),
and the Open Inference Protocol aliases /v2/health/live and /v2/health/ready."""

from __future__ import annotations

from fastapi import APIRouter

from dclpose.api.models import Health
from dclpose.service.deps import EngineDep
from dclpose.service.routes.common import problems

router = APIRouter(tags=["health"])


@router.get("/livez", response_model=Health, summary="Liveness: the process answers")
@router.get("/v2/health/live", response_model=Health, include_in_schema=False)
async def livez() -> dict:
    return {"status": "ok"}


@router.get("/readyz", response_model=Health, summary="Readiness: 503 until loaded and warmed", responses=problems(503))
@router.get("/v2/health/ready", response_model=Health, include_in_schema=False, responses=problems(503))
async def readyz(engine: EngineDep) -> dict:
    return {"status": "ok", "model_version": engine.model_version}
