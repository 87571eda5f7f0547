"""RFC 9457 problem details: one stable ``type`` slug per kind of failure.

Every error the service answers is ``application/problem+json``::

    {"type": "/problems/too_few_points", "code": "too_few_points", "title": "...", "status": 422,
     "detail": "...", "instance": "/v1/pose", "request_id": "...", "field": "targets[0].mask"}

``code`` repeats the slug so clients need not parse the URI. Routes raise ``ProblemError``; the
handlers in ``dclpose.service.main`` render it. Kinds are listed once, here (``PROBLEMS``); a test checks
that docs/API.md lists every one.
"""

from __future__ import annotations

from dataclasses import dataclass

TYPE_PREFIX = "/problems/"
MEDIA_TYPE = "application/problem+json"


@dataclass(frozen=True)
class ProblemKind:
    status: int
    title: str


PROBLEMS: dict[str, ProblemKind] = {
    # request shape
    "validation_error": ProblemKind(422, "The request does not match the schema"),
    "bad_request": ProblemKind(400, "The request body is malformed"),
    "missing_units": ProblemKind(422, "A unit must be named explicitly"),
    "missing_part": ProblemKind(422, "A referenced multipart part or image is missing"),
    "unsupported_media_type": ProblemKind(415, "Send multipart/form-data or application/json"),
    "payload_too_large": ProblemKind(413, "The request body is over the size limit"),
    "request_timeout": ProblemKind(408, "The request body did not arrive in time"),
    # images
    "corrupt_image": ProblemKind(422, "An image could not be decoded"),
    "bad_depth_dtype": ProblemKind(422, "Depth must be a 16-bit PNG or a float32 .npy in metres"),
    "bad_dtype": ProblemKind(422, "An image has the wrong data type"),
    "image_too_large": ProblemKind(422, "An image has more pixels than allowed"),
    "shape_mismatch": ProblemKind(422, "Images and masks must have the same size"),
    "empty_crop": ProblemKind(422, "The crop has zero size"),
    # geometry (dclpose.core.preprocess.PreprocessError kinds, bad_intrinsics renamed)
    "bad_intrinsics": ProblemKind(422, "K is not a valid pinhole matrix"),
    "bad_depth_scale": ProblemKind(422, "depth_scale_mm must be a positive number"),
    "invalid_depth": ProblemKind(422, "Depth has NaN, infinite or negative values"),
    "empty_mask": ProblemKind(422, "A target's mask selects no pixel"),
    "too_few_points": ProblemKind(422, "Too few masked pixels have valid depth"),
    "bad_argument": ProblemKind(422, "An argument is out of range"),
    # objects
    "unknown_object": ProblemKind(404, "No such object"),
    "object_exists": ProblemKind(409, "An object with this id already exists"),
    "object_unavailable": ProblemKind(503, "The object's feature cache could not be loaded"),
    "bad_mesh": ProblemKind(422, "The mesh could not be read or is degenerate"),
    "onboarding_unavailable": ProblemKind(503, "Objects cannot be onboarded on this instance"),
    # access and capacity
    "unauthorized": ProblemKind(401, "A valid API key is required"),
    "not_found": ProblemKind(404, "No such resource"),
    "method_not_allowed": ProblemKind(405, "Method not allowed on this resource"),
    "queue_full": ProblemKind(503, "The inference queue is full; retry later"),
    "memory_busy": ProblemKind(503, "Too many large frames are in progress; retry later"),
    "onboarding_busy": ProblemKind(503, "Another object is being onboarded; retry later"),
    "not_ready": ProblemKind(503, "The model is not loaded yet"),
    "internal_error": ProblemKind(500, "Internal error (a bug; it has been logged)"),
}

# dclpose.core.preprocess.PreprocessError.kind -> problem slug
PREPROCESS_KINDS = {
    "shape_mismatch": "shape_mismatch", "empty_crop": "empty_crop", "bad_dtype": "bad_dtype",
    "bad_depth_scale": "bad_depth_scale", "invalid_depth": "invalid_depth",
    "invalid_intrinsics": "bad_intrinsics", "empty_mask": "empty_mask",
    "too_few_points": "too_few_points", "bad_argument": "bad_argument",
}


class ProblemError(Exception):
    """An expected failure answered as problem+json; ``kind`` is a key of ``PROBLEMS``."""

    def __init__(self, kind: str, detail: str, field: str | None = None,
                 headers: dict[str, str] | None = None):
        if kind not in PROBLEMS:
            raise KeyError(f"unknown problem kind {kind!r}")
        super().__init__(detail)
        self.kind = kind
        self.detail = detail
        self.field = field
        self.headers = headers or {}

    @property
    def status(self) -> int:
        return PROBLEMS[self.kind].status


def problem_body(kind: str, detail: str, instance: str, request_id: str | None,
                 field: str | None = None, status: int | None = None) -> dict:
    """Returns the problem+json document of one failure."""
    p = PROBLEMS[kind]
    body = {"type": TYPE_PREFIX + kind, "code": kind, "title": p.title, "status": status or p.status,
            "detail": detail, "instance": instance, "request_id": request_id}
    if field is not None:
        body["field"] = field
    return body


def field_path(*parts) -> str | None:
    """Returns a field path in the API's spelling: ("request", "targets", 0, "mask") -> request.targets[0].mask."""
    out = ""
    for p in parts:
        if p is None or p == "":
            continue
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out or None


def from_preprocess(err, field: str | None = None) -> ProblemError:
    """Returns the ProblemError of a dclpose.core PreprocessError."""
    return ProblemError(PREPROCESS_KINDS.get(err.kind, "bad_argument"), str(err), field)
