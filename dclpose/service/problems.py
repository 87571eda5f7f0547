"""RFC 9457 problem details: one stable ``type`` slug per kind of failure.

Every error the service answers is ``application/problem+json``::

    {"type": "/problems/too_few_points", "code": "too_few_points", "title": "...", "status": 422,
     "detail": "...", "instance": "/v1/pose", "request_id": "...", "field": "targets[0].mask"}

``code`` repeats the slug so clients need not parse the URI. The runtime raises ``PoseError`` with
a code of ``dclpose.runtime.errors.CODES``; routes raise ``ProblemError`` (the service's own kinds as
well); the handlers in ``dclpose.service.main`` render both. ``PROBLEMS`` maps every code to a status;
a test checks that docs/API.md lists every one.
"""

from __future__ import annotations

from dataclasses import dataclass

from dclpose.runtime.errors import CODES, PoseError, field_path, from_preprocess  # noqa: F401 (re-exported)

TYPE_PREFIX = "/problems/"
MEDIA_TYPE = "application/problem+json"


@dataclass(frozen=True)
class ProblemKind:
    status: int
    title: str


#: HTTP status of every runtime error code (dclpose.runtime.errors.CODES, titles from there)
RUNTIME_STATUS: dict[str, int] = {
    "validation_error": 422,
    "missing_units": 422,
    "missing_part": 422,
    "corrupt_image": 422,
    "bad_depth_dtype": 422,
    "bad_dtype": 422,
    "image_too_large": 422,
    "shape_mismatch": 422,
    "empty_crop": 422,
    "bad_intrinsics": 422,
    "bad_depth_scale": 422,
    "invalid_depth": 422,
    "empty_mask": 422,
    "too_few_points": 422,
    "bad_argument": 422,
    "unknown_object": 404,
    "object_exists": 409,
    "object_unavailable": 503,
    "bad_mesh": 422,
    "onboarding_unavailable": 503,
    "internal_error": 500,
}

#: the service's own kinds: request framing, access and capacity
SERVICE_PROBLEMS: dict[str, ProblemKind] = {
    "bad_request": ProblemKind(400, "The request body is malformed"),
    "unsupported_media_type": ProblemKind(415, "Send multipart/form-data or application/json"),
    "payload_too_large": ProblemKind(413, "The request body is over the size limit"),
    "request_timeout": ProblemKind(408, "The request body did not arrive in time"),
    "unauthorized": ProblemKind(401, "A valid API key is required"),
    "not_found": ProblemKind(404, "No such resource"),
    "method_not_allowed": ProblemKind(405, "Method not allowed on this resource"),
    "queue_full": ProblemKind(503, "The inference queue is full; retry later"),
    "memory_busy": ProblemKind(503, "Too many large frames are in progress; retry later"),
    "onboarding_busy": ProblemKind(503, "Another object is being onboarded; retry later"),
    "not_ready": ProblemKind(503, "The model is not loaded yet"),
}

PROBLEMS: dict[str, ProblemKind] = {
    **{code: ProblemKind(RUNTIME_STATUS[code], title) for code, title in CODES.items()},
    **SERVICE_PROBLEMS,
}


class ProblemError(PoseError):
    """An expected failure answered as problem+json; ``kind`` is a key of ``PROBLEMS`` (the runtime's
    codes and the service's own). The handlers catch ``PoseError``, so runtime errors are answered
    the same way."""

    codes = {k: p.title for k, p in PROBLEMS.items()}

    @property
    def status(self) -> int:
        return PROBLEMS[self.kind].status


def status_of(err: PoseError) -> int:
    """Returns the HTTP status of any PoseError (the runtime's or the service's)."""
    return PROBLEMS[err.kind].status


def problem_body(
    kind: str, detail: str, instance: str, request_id: str | None, field: str | None = None, status: int | None = None
) -> dict:
    """Returns the problem+json document of one failure."""
    p = PROBLEMS[kind]
    body = {
        "type": TYPE_PREFIX + kind,
        "code": kind,
        "title": p.title,
        "status": status or p.status,
        "detail": detail,
        "instance": instance,
        "request_id": request_id,
    }
    if field is not None:
        body["field"] = field
    return body
