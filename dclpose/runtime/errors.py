"""Domain errors of the runtime: one stable ``code`` per kind of failure, no HTTP.

Every expected failure of decoding, preprocessing, the catalogue or onboarding raises ``PoseError``
with a code from ``CODES``. Drivers decide what a code means to their users: the service maps each
to an HTTP status and a problem+json document (``dclpose.service.problems``; a test checks that it
maps every code here), the Ray engine writes it into the journal. Codes are part of the API
contract (docs/API.md lists them), so they are never renamed.
"""

from __future__ import annotations

#: code -> one line that says what went wrong (the service's problem title)
CODES: dict[str, str] = {
    # request shape
    "validation_error": "The request does not match the schema",
    "missing_units": "A unit must be named explicitly",
    "missing_part": "A referenced multipart part or image is missing",
    # images
    "corrupt_image": "An image could not be decoded",
    "bad_depth_dtype": (
        "Depth must be a 16-bit PNG or a uint16 .npy (depth_unit scaled), or a float32 .npy in metres (m)"
    ),
    "bad_dtype": "An image has the wrong data type",
    "image_too_large": "An image has more pixels than allowed",
    "shape_mismatch": "Images and masks must have the same size",
    "empty_crop": "The crop has zero size",
    # geometry (dclpose.core.preprocess.PreprocessError kinds, invalid_intrinsics renamed)
    "bad_intrinsics": "K is not a valid pinhole matrix",
    "bad_depth_scale": "depth_scale_mm must be a positive number",
    "invalid_depth": "Depth has NaN, infinite or negative values",
    "empty_mask": "A target's mask selects no pixel",
    "too_few_points": "Too few masked pixels have valid depth",
    "bad_argument": "An argument is out of range",
    # objects
    "unknown_object": "No such object",
    "object_exists": "An object with this id already exists",
    "object_unavailable": "The object's feature cache could not be loaded",
    "bad_mesh": "The mesh could not be read or is degenerate",
    "onboarding_unavailable": "Objects cannot be onboarded on this instance",
    # a bug
    "internal_error": "Internal error (a bug; it has been logged)",
}

# dclpose.core.preprocess.PreprocessError.kind -> code
PREPROCESS_KINDS = {
    "shape_mismatch": "shape_mismatch",
    "empty_crop": "empty_crop",
    "bad_dtype": "bad_dtype",
    "bad_depth_scale": "bad_depth_scale",
    "invalid_depth": "invalid_depth",
    "invalid_intrinsics": "bad_intrinsics",
    "empty_mask": "empty_mask",
    "too_few_points": "too_few_points",
    "bad_argument": "bad_argument",
}


class PoseError(Exception):
    """An expected failure: ``kind`` (the stable code), ``detail`` (for people), ``field`` (where, in
    the API's spelling, e.g. ``targets[0].mask``) and ``headers`` (a retry hint, for HTTP drivers)."""

    codes: dict[str, str] = CODES

    def __init__(self, kind: str, detail: str, field: str | None = None, headers: dict[str, str] | None = None):
        if kind not in self.codes:
            raise KeyError(f"unknown error code {kind!r}")
        super().__init__(detail)
        self.kind = kind
        self.detail = detail
        self.field = field
        self.headers = headers or {}

    @property
    def code(self) -> str:
        return self.kind

    def to_dict(self) -> dict:
        """Returns {code, title, detail[, field]}: the error in a driver-neutral form."""
        out = {"code": self.kind, "title": self.codes[self.kind], "detail": self.detail}
        if self.field is not None:
            out["field"] = self.field
        return out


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


def from_preprocess(err, field: str | None = None) -> PoseError:
    """Returns the PoseError of a dclpose.core PreprocessError."""
    return PoseError(PREPROCESS_KINDS.get(err.kind, "bad_argument"), str(err), field)
