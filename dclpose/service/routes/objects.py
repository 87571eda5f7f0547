"""GET /v1/objects, GET /v1/objects/{object_id}, POST /v1/objects (onboard a CAD model)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from dclpose.api.models import ObjectInfo, ObjectList, ObjectOnboarded, SymmetrySpec
from dclpose.runtime.frames import load_json, validation_problem
from dclpose.service.deps import EngineDep, OnboardingSlotDep, require_api_key
from dclpose.service.problems import ProblemError
from dclpose.service.routes.common import file_bytes, problems, read_form, text_field

router = APIRouter(tags=["objects"], dependencies=[Depends(require_api_key)])

ONBOARD_DOC = """\
Parts: `mesh` (a PLY or OBJ file), `mesh_unit` (`mm` or `m`, required: the unit of the mesh's
coordinates), optional `object_id` (default: the next free id) and optional `symmetries` (JSON,
the SymmetrySpec schema, translations and offsets in `mesh_unit`). The mesh is sampled and encoded
once and cached; the object is then usable in POST /v1/pose. The network was trained on a fixed
set of objects: poses of onboarded objects it never saw are less accurate.

    curl -F mesh=@part.ply -F mesh_unit=mm -F object_id=42 \\
         -F symmetries='{"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}' \\
         http://127.0.0.1:8080/v1/objects
"""

ONBOARD_PARTS = {"mesh", "mesh_unit", "object_id", "symmetries"}

ONBOARD_BODY = {
    "requestBody": {
        "required": True,
        "description": ONBOARD_DOC,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["mesh", "mesh_unit"],
                    "additionalProperties": False,
                    "properties": {
                        "mesh": {"type": "string", "format": "binary", "description": "PLY or OBJ"},
                        "mesh_unit": {"type": "string", "enum": ["mm", "m"]},
                        "object_id": {"type": "integer", "minimum": 1},
                        "symmetries": {"$ref": "#/components/schemas/SymmetrySpec"},
                    },
                },
                "encoding": {"symmetries": {"contentType": "application/json"}},
            }
        },
    }
}


@router.get(
    "/v1/objects", response_model=ObjectList, summary="List the objects the service knows", responses=problems(401, 503)
)
def list_objects(engine: EngineDep) -> dict:
    engine.catalog.refresh()  # objects the other worker processes onboarded
    return {"objects": [e.describe() for e in engine.catalog.entries()]}


@router.get(
    "/v1/objects/{object_id}",
    response_model=ObjectInfo,
    summary="One object: diameter, symmetries, cache",
    responses=problems(401, 404, 422, 503),
)
def get_object(object_id: int, engine: EngineDep) -> dict:
    return engine.catalog.get(object_id, "object_id").describe()


def _parse_onboard_fields(form) -> tuple[str, int | None, SymmetrySpec]:
    unit = text_field(form, "mesh_unit")
    if unit is None or not unit.strip():
        raise ProblemError(
            "missing_units",
            "mesh_unit is required ('mm' or 'm'): the unit of the mesh's coordinates is never guessed",
            "mesh_unit",
        )
    unit = unit.strip()
    if unit not in ("mm", "m"):
        raise ProblemError("validation_error", f"mesh_unit must be 'mm' or 'm', got {unit!r}", "mesh_unit")
    raw_id = text_field(form, "object_id")
    obj_id = None
    if raw_id is not None and raw_id.strip():
        try:
            obj_id = int(raw_id)
        except ValueError:
            raise ProblemError(
                "validation_error", f"object_id must be an integer, got {raw_id!r}", "object_id"
            ) from None
        if not 1 <= obj_id <= 2**31 - 1:
            raise ProblemError("validation_error", f"object_id must be in 1..2^31-1, got {obj_id}", "object_id")
    raw_sym = text_field(form, "symmetries")
    sym = SymmetrySpec()
    if raw_sym is not None and raw_sym.strip():
        data = load_json(raw_sym, "symmetries", "symmetries")
        try:
            sym = SymmetrySpec.model_validate(data)
        except ValidationError as e:
            raise validation_problem(e, "symmetries") from None
    return unit, obj_id, sym


@router.post(
    "/v1/objects",
    status_code=201,
    response_model=ObjectOnboarded,
    summary="Onboard a CAD model",
    responses=problems(400, 401, 409, 413, 415, 422, 503),
    openapi_extra=ONBOARD_BODY,
)
async def onboard_object(request: Request, response: Response, engine: EngineDep, _slot: OnboardingSlotDep) -> dict:
    # admitted (_slot: bounded, the mesh check, sampling and encoding take a core each) before the body is read
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "multipart/form-data":
        raise ProblemError("unsupported_media_type", f"Content-Type {ctype or '(none)'!r}: send multipart/form-data")
    if engine.onboarding is None:
        raise ProblemError(
            "onboarding_unavailable", "this instance has no folder for onboarded objects (set POSE_ONBOARD_DIR)"
        )
    form = await read_form(request, 8)
    try:
        unknown = sorted(set(form.keys()) - ONBOARD_PARTS)
        if unknown:  # the schema says additionalProperties: false; a typo must not be ignored
            raise ProblemError(
                "validation_error",
                f"unknown part {unknown[0]!r}; the parts are {', '.join(sorted(ONBOARD_PARTS))}",
                unknown[0],
            )
        unit, obj_id, sym = _parse_onboard_fields(form)
        mesh = await file_bytes(form, "mesh", "the PLY or OBJ file")
        part = form.get("mesh")
        filename = getattr(part, "filename", None)
    finally:
        await form.close()
    if obj_id is not None and obj_id in engine.catalog:
        raise ProblemError("object_exists", f"object {obj_id} already exists; choose another object_id", "object_id")
    entry, warnings = await run_in_threadpool(
        engine.onboarding.onboard, engine.catalog, mesh, filename, unit, obj_id, sym
    )
    response.headers["Location"] = f"/v1/objects/{entry.obj_id}"
    return {**entry.describe(), "warnings": warnings}
