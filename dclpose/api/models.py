"""Request and response bodies of the HTTP API (pydantic), with the examples OpenAPI shows.

Units are explicit everywhere: ``K`` in pixels, ``depth_unit`` + ``depth_scale_mm`` for depth,
``t_unit`` for the answer's translation, ``diameter_mm`` for objects. Unknown fields are refused
(a misspelt ``depth_scale`` must not silently fall back to a default).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

K_EXAMPLE = [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Target(Strict):
    object_id: int = Field(
        ...,
        ge=0,
        strict=True,
        description='object id of the catalogue (GET /v1/objects); a JSON integer ("2", 2.0 and true are refused)',
    )
    mask: str = Field(
        ...,
        min_length=1,
        max_length=128,
        description="name of the mask image: a multipart part, or a key of `masks` in JSON",
    )
    bbox_xywh: list[float] | None = Field(
        None,
        min_length=4,
        max_length=4,
        description="optional (x, y, w, h) in full-image pixels; the mask is restricted to it",
    )


class Options(Strict):
    t_unit: Literal["m", "mm"] = Field("m", description="unit of the answer's translation")
    seed: int = Field(0, ge=0, le=2**32 - 1, description="point-sampling seed; same inputs + seed = same answer")
    partial: bool = Field(False, description="report failed targets in the answer instead of failing the request")


def _frame_schema(examples: list[dict]):
    """Returns the json_schema_extra of a frame model: its examples, and depth_unit marked required
    (without null). The model itself lets it be absent so that its absence is answered as
    missing_units, with the units explained, rather than as a generic validation_error."""

    def extra(schema: dict) -> None:
        schema["examples"] = examples
        req = schema.setdefault("required", [])
        if "depth_unit" not in req:
            req.append("depth_unit")
        prop = schema.get("properties", {}).get("depth_unit")
        if prop is not None:
            prop.pop("default", None)
            options = [o for o in prop.pop("anyOf", []) if o.get("type") != "null"]
            if len(options) == 1:
                prop.update(options[0])

    return extra


class FrameSpec(Strict):
    """Everything about a frame except the image bytes (the multipart `request` part)."""

    K: list[float] | list[list[float]] = Field(
        ..., description="3x3 intrinsics of the FULL image, row-major: 9 numbers or 3 rows of 3"
    )
    depth_unit: Literal["scaled", "m"] | None = Field(
        None,
        description="required. 'scaled': 16-bit PNG or raw uint16 .npy, mm = value x depth_scale_mm; "
        "'m': float32 .npy in metres",
    )
    depth_scale_mm: float | None = Field(
        None, description="millimetres per depth unit (1.0 for mm PNGs, 0.1 for YCB-V); required with 'scaled'"
    )
    crop_offset_xy: tuple[float, float] = Field(
        (0.0, 0.0),
        description="(x0, y0) of the images' top-left pixel in the full image (for crops; K stays the full "
        "image's, and a crop holding every target pixel gets the full frame's answer)",
    )
    targets: list[Target] = Field(..., min_length=1)
    options: Options = Field(default_factory=Options)

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra=_frame_schema(
            [
                {
                    "K": K_EXAMPLE,
                    "depth_unit": "scaled",
                    "depth_scale_mm": 1.0,
                    "crop_offset_xy": [0, 0],
                    "targets": [{"object_id": 1, "mask": "mask_0"}, {"object_id": 5, "mask": "mask_1"}],
                    "options": {"t_unit": "mm", "seed": 0},
                }
            ]
        ),
    )


class JsonPoseRequest(FrameSpec):
    """The application/json form: FrameSpec plus base64 images."""

    rgb: str = Field(..., description="base64 PNG or JPEG, 8-bit RGB, or a raw uint8 (H, W, 3) .npy in RGB order")
    depth: str = Field(..., description="base64 16-bit PNG or uint16 .npy ('scaled'), or float32 .npy ('m')")
    masks: dict[str, str] = Field(..., description="mask name -> base64 PNG (non-zero = object)")

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra=_frame_schema(
            [
                {
                    "rgb": "<base64 PNG>",
                    "depth": "<base64 16-bit PNG>",
                    "masks": {"mask_0": "<base64 PNG>"},
                    "K": K_EXAMPLE,
                    "depth_unit": "scaled",
                    "depth_scale_mm": 1.0,
                    "targets": [{"object_id": 1, "mask": "mask_0"}],
                    "options": {"t_unit": "mm"},
                }
            ]
        ),
    )


class Warning_(BaseModel):
    """A note that does not fail the target (docs/API.md, "Warnings")."""

    code: str = Field(
        ...,
        description="few_points | depth_outliers | missing_depth | near_border | "
        "depth_out_of_range | low_fit | symmetric_object | unseen_object | "
        "mesh_off_centre | approximate_diameter | preprocess",
    )
    message: str = Field(..., description="for people; the code is the stable part")


class Problem(BaseModel):
    """RFC 9457 problem details (also used inside a target answer with options.partial)."""

    type: str
    code: str
    title: str
    status: int
    detail: str
    instance: str | None = None
    request_id: str | None = None
    field: str | None = None


class IcpRefinement(BaseModel):
    """What the ICP after the network did to this target's pose (``POSE_ICP``)."""

    applied: bool = Field(..., description="the answered pose is the ICP-refined one")
    reason: str | None = Field(
        None,
        description="why not applied: disabled | no_model | no_mesh | invalid_input | too_few_points | "
        "few_inliers | moved_too_far | rotated_too_far | residual_worse | poor_fit | fit_worse",
    )
    iterations: int = Field(..., description="Gauss-Newton updates made")
    moved_mm: float = Field(..., description="how far the refinement moved t (0 when not applied)")
    moved_deg: float = Field(..., description="how far it turned R (0 when not applied)")
    inlier_fraction: float | None = Field(None, description="observed points kept (non-zero weight) at the end")
    residual_before_mm: float | None = Field(
        None, description="median distance of the observed points to the model surface at the network's pose"
    )
    residual_after_mm: float | None = Field(None, description="the same at the refined pose")
    source: Literal["mesh", "points"] | None = Field(
        None, description="the model surface: the object's mesh, or its cached points when the mesh is unknown"
    )


class HypothesisSearch(BaseModel):
    """What the rotation search after the ICP did (``POSE_HYPOTHESES``, dclpose.core.hypotheses).

    Where the fit score is poor, other rotations about the object's centre are tried (144 rotations
    spread over SO(3) about the network's pose), the best-ranked ones refined by ICP on a few observed
    points and the best of those on all of them; the best fit is answered. ``refinement.icp`` is always the
    refinement of the network's own pose.
    """

    searched: bool = Field(..., description="the search ran for this target")
    reason: str | None = Field(None, description="why not searched: disabled | good_fit | icp_off | no_model | no_mesh")
    improved: bool = Field(..., description="the answered pose is a refined seed's, with a higher fit score")
    seeds: int = Field(..., description="rotations ranked")
    refined: int = Field(..., description="of them refined by ICP (coarse, on a subset of the observed points)")
    fit_before: float | None = Field(None, description="the fit score before the search")
    turned_deg: float = Field(..., description="angle between the rotation before and the answered one")


class Refinement(BaseModel):
    icp: IcpRefinement | None = None
    hypotheses: HypothesisSearch | None = None


class TargetPose(BaseModel):
    object_id: int
    mask: str
    R: list[list[float]] | None = Field(None, description="3x3 rotation object -> camera, row-major rows")
    t: list[float] | None = Field(None, description="translation object -> camera, in t_unit")
    t_unit: Literal["m", "mm"]
    quat_wxyz: list[float] | None = Field(None, description="the rotation as a unit quaternion, w >= 0")
    confidence: float | None = Field(None, description="the network's pose confidence (mean point confidence)")
    fit_score: float | None = Field(
        None, description="fraction of observed points within fit_threshold_mm of the posed model points"
    )
    fit_threshold_mm: float | None = None
    n_points: int | None = Field(None, description="masked pixels with valid depth that were used")
    refinement: Refinement | None = Field(None, description="what ran after the network (ICP, rotation search)")
    warnings: list[Warning_] = Field(default_factory=list)
    error: Problem | None = Field(None, description="why this target failed (options.partial only)")


class Timing(BaseModel):
    decode: float
    preprocess: float
    queue: float
    inference: float
    postprocess: float
    total: float


class PoseResponse(BaseModel):
    request_id: str
    model_version: str
    results: list[TargetPose]
    timing_ms: Timing

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "request_id": "7f3c9a0e2b6d4c1e9f8a7b6c5d4e3f2a",
                    "model_version": "dclnet-demo-0123456789ab",
                    "results": [
                        {
                            "object_id": 1,
                            "mask": "mask_0",
                            "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                            "t": [12.5, -40.2, 512.0],
                            "t_unit": "mm",
                            "quat_wxyz": [1, 0, 0, 0],
                            "confidence": 0.81,
                            "fit_score": 0.93,
                            "fit_threshold_mm": 5.6,
                            "n_points": 1840,
                            "refinement": {
                                "icp": {
                                    "applied": True,
                                    "reason": None,
                                    "iterations": 6,
                                    "moved_mm": 2.4,
                                    "moved_deg": 1.1,
                                    "inlier_fraction": 0.94,
                                    "residual_before_mm": 2.1,
                                    "residual_after_mm": 0.8,
                                    "source": "mesh",
                                },
                                "hypotheses": {
                                    "searched": False,
                                    "reason": "good_fit",
                                    "improved": False,
                                    "seeds": 0,
                                    "refined": 0,
                                    "fit_before": None,
                                    "turned_deg": 0.0,
                                },
                            },
                            "warnings": [],
                        }
                    ],
                    "timing_ms": {
                        "decode": 2.1,
                        "preprocess": 1.3,
                        "queue": 0.1,
                        "inference": 21.7,
                        "postprocess": 0.6,
                        "total": 26.3,
                    },
                }
            ]
        }
    )


class Symmetries(BaseModel):
    discrete: list[list[float]] = Field(
        default_factory=list, description="4x4 row-major transforms (16 numbers), translation in mm"
    )
    continuous: list[dict] = Field(default_factory=list, description="[{axis: [x, y, z], offset_mm: [x, y, z]}]")


class ObjectInfo(BaseModel):
    object_id: int
    diameter_mm: float
    symmetric: bool
    continuous_symmetry: bool
    symmetries: Symmetries | None = Field(None, description="as declared, where known")
    n_symmetry_transforms: int = Field(..., description="transforms used for ADD-S/MSSD (continuous ones sampled)")
    n_points: int
    source: Literal["export", "onboarded"]
    cache_status: str = Field(..., description="ok | rebuilt:<reason> | <status> when unavailable")
    available: bool
    mesh_sha256: str | None = None

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "object_id": 5,
                    "diameter_mm": 118.2,
                    "symmetric": True,
                    "continuous_symmetry": True,
                    "symmetries": {"discrete": [], "continuous": [{"axis": [0, 0, 1], "offset_mm": [0, 0, 0]}]},
                    "n_symmetry_transforms": 64,
                    "n_points": 512,
                    "source": "export",
                    "cache_status": "ok",
                    "available": True,
                    "mesh_sha256": "3b1f...",
                }
            ]
        }
    )


class ObjectList(BaseModel):
    objects: list[ObjectInfo]


class SymmetrySpec(Strict):
    """Symmetries of an onboarded object, in the mesh's unit (as mesh_unit says)."""

    symmetries_discrete: list[list[float]] = Field(
        default_factory=list, description="4x4 row-major transforms (16 numbers each), translation in mesh_unit"
    )
    symmetries_continuous: list[dict] = Field(
        default_factory=list, description="[{axis: [x, y, z], offset: [x, y, z] in mesh_unit}]"
    )


class Health(BaseModel):
    """The 200 answer of /livez and /readyz; a service that is not ready answers 503 not_ready (a Problem)."""

    status: Literal["ok"]
    detail: str | None = Field(
        None,
        description="always null in a 200: the 503 not_ready problem's detail says "
        "whether the model is still loading or why loading failed",
    )
    model_version: str | None = Field(None, description="the loaded model (/readyz only)")


class ObjectOnboarded(ObjectInfo):
    warnings: list[Warning_] = Field(default_factory=list)
