"""What several routes share: the problem responses OpenAPI lists and multipart helpers."""

from __future__ import annotations

from collections import Counter

from fastapi import Request
from starlette.datastructures import UploadFile

from dclpose.service.problems import MEDIA_TYPE, ProblemError

PROBLEM_SCHEMA = {"$ref": "#/components/schemas/Problem"}


def problems(*statuses: int) -> dict:
    """Returns the `responses` entries of these problem statuses."""
    words = {
        400: "Malformed body",
        401: "Missing or invalid API key",
        404: "Unknown object",
        409: "Object id taken",
        413: "Body over the size limit",
        415: "Unsupported content type",
        422: "Invalid content (see `code`)",
        503: "Not ready, queue full or object unavailable (Retry-After)",
    }
    return {
        s: {"description": words.get(s, "Problem"), "content": {MEDIA_TYPE: {"schema": PROBLEM_SCHEMA}}}
        for s in statuses
    }


async def read_form(request: Request, max_fields: int = 200):
    """Returns the multipart form; a body over the size limit surfaces as payload_too_large, a part
    name sent more than once is a validation_error (never last-wins)."""
    form = await request.form(max_files=max_fields, max_fields=max_fields, max_part_size=4 * 1024 * 1024)
    counts = Counter(name for name, _ in form.multi_items())
    dup = sorted(name for name, n in counts.items() if n > 1)
    if dup:
        await form.close()
        raise ProblemError(
            "validation_error",
            f"the part {dup[0]!r} was sent {counts[dup[0]]} times; each part "
            f"must be sent once" + (f" (also repeated: {dup[1:]})" if len(dup) > 1 else ""),
            dup[0],
        )
    return form


async def file_bytes(form, name: str, what: str) -> bytes:
    """Returns the bytes of a file part; missing_part if absent or sent as a plain field."""
    part = form.get(name)
    if part is None:
        raise ProblemError("missing_part", f"no '{name}' part ({what})", name)
    if not isinstance(part, UploadFile):
        raise ProblemError("missing_part", f"'{name}' must be a file part (with a filename), not a text field", name)
    return await part.read()


def text_field(form, name: str) -> str | None:
    """Returns a text part (or a small file part's UTF-8 text), None if absent."""
    part = form.get(name)
    if part is None or isinstance(part, str):
        return part
    part.file.seek(0)
    try:
        return part.file.read().decode("utf-8")
    except UnicodeDecodeError:
        raise ProblemError("validation_error", f"'{name}' must be UTF-8 text", name) from None
