"""POST /v1/pose: one frame, 1..n targets, as multipart/form-data or application/json."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from dclpose.api.models import PoseResponse
from dclpose.runtime.frames import parse_json_request, parse_spec
from dclpose.service.deps import EngineDep, PoseSlotDep, require_api_key
from dclpose.service.problems import ProblemError
from dclpose.service.routes.common import file_bytes, problems, read_form

router = APIRouter(tags=["pose"], dependencies=[Depends(require_api_key)])

MULTIPART_DOC = """\
Parts: `request` (JSON, the FrameSpec schema), `rgb` (PNG/JPEG), `depth` (16-bit PNG or raw
uint16 `.npy` with `depth_unit: "scaled"` + `depth_scale_mm`, or float32 `.npy` in metres with
`depth_unit: "m"`), and one PNG part per mask, named as `targets[].mask` says. Send crops with
`crop_offset_xy` (K stays the full image's) to save upload and decoding. Example:

    curl -F request='{"K": [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1], "depth_unit": "scaled",
                      "depth_scale_mm": 1.0, "targets": [{"object_id": 1, "mask": "mask_0"}],
                      "options": {"t_unit": "mm"}}' \\
         -F rgb=@rgb.png -F depth=@depth.png -F mask_0=@mask_0.png http://127.0.0.1:8080/v1/pose
"""

OPENAPI_BODY = {
    "requestBody": {
        "required": True,
        "description": MULTIPART_DOC,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["request", "rgb", "depth"],
                    "properties": {
                        "request": {"$ref": "#/components/schemas/FrameSpec"},
                        "rgb": {
                            "type": "string",
                            "format": "binary",
                            "description": "PNG or JPEG, 8-bit, or a raw uint8 (H, W, 3) .npy in RGB order",
                        },
                        "depth": {
                            "type": "string",
                            "format": "binary",
                            "description": "16-bit PNG or uint16 .npy ('scaled'), or float32 .npy in metres ('m')",
                        },
                        "mask_0": {
                            "type": "string",
                            "format": "binary",
                            "description": "a mask PNG (non-zero = object), of the images' size. Mask "
                            "parts are named as targets[].mask says: mask_0 is the "
                            "name the examples use; any other name is sent the same way",
                        },
                    },
                    "additionalProperties": {
                        "type": "string",
                        "format": "binary",
                        "description": "mask PNGs, named by targets[].mask",
                    },
                },
                "encoding": {"request": {"contentType": "application/json"}, "mask_0": {"contentType": "image/png"}},
            },
            "application/json": {"schema": {"$ref": "#/components/schemas/JsonPoseRequest"}},
        },
    }
}


async def _read_multipart(request: Request, max_parts: int):
    form = await read_form(request, max_parts)
    try:
        raw = form.get("request")  # read_form refused a part sent twice
        if raw is None:
            raise ProblemError("missing_part", "no 'request' part (the JSON frame spec)", "request")
        if not isinstance(raw, str):
            raw = (await raw.read()).decode("utf-8", errors="replace")
        spec = parse_spec(raw)
        rgb = await file_bytes(form, "rgb", "the colour image")
        depth = await file_bytes(form, "depth", "the depth image")
        masks = {}
        for name in {t.mask for t in spec.targets}:
            if name in ("rgb", "depth", "request"):
                raise ProblemError("validation_error", f"a mask cannot be called {name!r}", "targets")
            if form.get(name) is not None:
                masks[name] = await file_bytes(form, name, "a mask")
        return spec, rgb, depth, masks
    finally:
        await form.close()


@router.post(
    "/v1/pose",
    response_model=PoseResponse,
    summary="Estimate the 6D pose of 1..n objects in one RGB-D frame",
    responses=problems(400, 401, 404, 413, 415, 422, 503),
    openapi_extra=OPENAPI_BODY,
)
async def estimate_pose(request: Request, engine: EngineDep, slot: PoseSlotDep) -> dict:
    """Returns R, t (object -> camera: X_cam = R X_obj + t), confidences, fit scores and warnings.

    Each target names an object of the catalogue and a mask image. Units are never guessed:
    `depth_unit` is required, and `t_unit` (default m) is echoed in every result. Under load a
    request is refused (503 `queue_full`, `Retry-After`) before its body is read.
    """
    # admitted (slot) before anything below reads the body
    t0 = time.perf_counter()
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        spec, rgb, depth, masks = await _read_multipart(request, engine.config.max_targets + 8)
    elif ctype == "application/json":
        raw = await request.body()
        spec, rgb, depth, masks = await run_in_threadpool(parse_json_request, raw)
    else:
        raise ProblemError(
            "unsupported_media_type",
            f"Content-Type {ctype or '(none)'!r}: send multipart/form-data or application/json",
        )
    slot.hold(len(spec.targets))  # admitted as one target; now it counts as what it asks for
    engine.check_request(spec)
    need = engine.frame_memory(spec, rgb, depth, masks)  # image headers only: refuses before decoding
    # the encoded parts stay held while the frame is decoded and estimated: they count against the pool too
    need += len(rgb) + len(depth) + sum(len(m) for m in masks.values())
    timing: dict[str, float] = {}
    async with engine.reserve_memory(need):  # decoded, estimated and answered in one thread-pool call
        body = await engine.estimate(spec, (rgb, depth, masks), request.state.request_id, request.url.path, timing, t0)
    timing["total"] = (time.perf_counter() - t0) * 1e3
    body["timing_ms"] = {k: round(v, 3) for k, v in timing.items()}
    return body
