"""Typed Python client of the pose service (docs/API.md): ``PoseClient`` (sync) and ``AsyncPoseClient``.

Usage::

    from dclpose.clients import PoseClient, PoseTarget

    with PoseClient("http://127.0.0.1:8080", api_key="...") as client:
        answer = client.pose(rgb, depth_u16, K, [PoseTarget(1, mask)], depth_scale_mm=1.0)
        for r in answer.results:
            print(r.object_id, r.R, r.t_m, r.confidence, r.fit_score, [w.code for w in r.warnings])

Conventions: poses map object -> camera (``X_cam = R @ X_obj + t_m``); every length the client
returns is in metres (``t_m``, ``diameter_m``), whatever ``t_unit`` the request asked the service
for. Depth is sent as the service wants it, with the unit named: a uint16 array (or 16-bit PNG /
uint16 ``.npy`` bytes) with ``depth_scale_mm`` (millimetres per unit; a uint16 array goes as a raw
uint16 ``.npy`` by default, ``depth_format="png"`` for a 16-bit PNG), or a float32 / float64 array
in metres (sent as a float32 ``.npy``). Nothing is guessed: a uint16 depth without
``depth_scale_mm``, or a float depth with one, is a ``ValueError`` before anything is sent.

Cropping: by default ``pose`` cuts the images and masks to the union box of the targets plus a
16 px margin and sends that crop with its ``crop_offset_xy``; the service's answer is the one it
gives for the whole frame (``build_pose_request`` says how; ``crop=False`` sends the frame whole).

Retries: connection failures, timeouts, 429 and 503 (except the permanent 503s
``object_unavailable`` and ``onboarding_unavailable``) are retried up to
``RetryPolicy.max_attempts`` times in all, with exponential backoff and full jitter; a server's
``Retry-After`` is honoured (up to ``max_retry_after_s``). Only requests that cannot have been
processed are retried for the non-idempotent ``onboard`` (connection refused / connect timeout,
429, 503); ``pose`` is a pure function of its inputs and seed, so any of the above is retried.
Every attempt of one call carries the same ``X-Request-ID`` (given, or generated), so the
service's logs tie the attempts together. Failures raise ``PoseServiceError`` (problem+json
fields: ``status``, ``code``, ``detail``, ``request_id``); transport failures after the last
attempt raise its subclass ``PoseConnectionError`` (``status`` None, ``code`` ``connection_error``
or ``timeout``).

The wire format is ``dclpose.api.models``, the same pydantic models the service validates with and
documents (OpenAPI, docs/API.md): the JSON ``request`` part is built as an ``api.FrameSpec`` (so an
argument the contract refuses is a ``ValueError`` here, before anything is sent), and every answer is
validated as its ``api`` model (``PoseResponse``, ``ObjectInfo``, ``ObjectList``, ``ObjectOnboarded``,
``Problem``) before the client's own classes below are built from it: they add metres, numpy arrays and
the retry bookkeeping, and hold no field list of their own. A 200 answer that does not match its model
raises ``PoseServiceError`` with code ``invalid_answer`` (not retried).
"""

from __future__ import annotations

import asyncio
import inspect
import io
import random
import time
import uuid
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Concatenate, ParamSpec, TypedDict, TypeVar

import httpx
import numpy as np
from pydantic import ValidationError, create_model

from dclpose.api import models as api
from dclpose.core.imageio import decode_depth, decode_mask, decode_rgb, encode_depth, encode_mask, encode_rgb
from dclpose.core.units import MM_PER_M  # noqa: F401 (also re-exported here)

if TYPE_CHECKING:
    from typing_extensions import Unpack

__all__ = [
    "RetryPolicy",
    "PoseTarget",
    "PoseWarning",
    "Problem",
    "TargetPose",
    "PoseAnswer",
    "ObjectInfo",
    "PoseServiceError",
    "PoseConnectionError",
    "PoseClient",
    "AsyncPoseClient",
    "new_request_id",
]

DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=5.0)
P = ParamSpec("P")
R = TypeVar("R")
NPY_MAGIC = b"\x93NUMPY"


# ----------------------------------------------------------------------------- retries
@dataclass(frozen=True)
class RetryPolicy:
    """How often and how long to retry a call.

    Attributes:
        max_attempts: attempts in all, the first included (1 = never retry).
        backoff_s: base of the exponential backoff: the k-th retry waits uniform(0, min(max_backoff_s,
            backoff_s * 2**(k-1))) seconds ("full jitter"), when the server gave no Retry-After.
        max_backoff_s: cap of one backoff wait.
        max_retry_after_s: a server's Retry-After is waited (plus up to 10 % jitter) but at most this.
        deadline_s: no retry starts later than this many seconds after the call began (None: no limit).
        retry_statuses: HTTP statuses that are retried.
        permanent_codes: problem codes never retried even with a retried status.
    """

    max_attempts: int = 5
    backoff_s: float = 0.25
    max_backoff_s: float = 8.0
    max_retry_after_s: float = 60.0
    deadline_s: float | None = None
    retry_statuses: frozenset = frozenset({429, 503})
    permanent_codes: frozenset = frozenset({"object_unavailable", "onboarding_unavailable"})

    def __post_init__(self):
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {self.max_attempts}")
        if self.backoff_s < 0 or self.max_backoff_s < 0 or self.max_retry_after_s < 0:
            raise ValueError("backoff_s, max_backoff_s and max_retry_after_s must be >= 0")

    def is_retryable(self, err: PoseServiceError, idempotent: bool = True) -> bool:
        """Returns whether err may be retried (for a non-idempotent call: only if it was not processed)."""
        if isinstance(err, PoseConnectionError):
            return idempotent or err.not_sent
        return err.status in self.retry_statuses and err.code not in self.permanent_codes

    def delay_s(self, retry: int, retry_after_s: float | None, rng: random.Random) -> float:
        """Returns the wait before retry number ``retry`` (1 = the first retry), seconds."""
        if retry_after_s is not None:
            wait = min(max(retry_after_s, 0.0), self.max_retry_after_s)
            return wait * (1.0 + 0.1 * rng.random())
        return rng.uniform(0.0, min(self.max_backoff_s, self.backoff_s * 2 ** (retry - 1)))

    def next_delay_s(
        self, attempt: int, err: PoseServiceError, started: float, rng: random.Random, idempotent: bool = True
    ) -> float | None:
        """Returns the wait before the next attempt after ``attempt`` failed with err, or None to give up."""
        if attempt >= self.max_attempts or not self.is_retryable(err, idempotent):
            return None
        delay = self.delay_s(attempt, err.retry_after_s, rng)
        if self.deadline_s is not None and time.monotonic() - started + delay > self.deadline_s:
            return None
        return delay


# ----------------------------------------------------------------------------- errors
@dataclass(frozen=True)
class Problem:
    """An RFC 9457 problem document of the service (a failed call, or one failed target)."""

    status: int | None
    code: str
    title: str = ""
    detail: str = ""
    field: str | None = None
    request_id: str | None = None
    instance: str | None = None

    @classmethod
    def from_model(cls, p: api.Problem) -> Problem:
        return cls(**{f.name: getattr(p, f.name) for f in fields(cls)})

    @classmethod
    def from_json(cls, d: Mapping) -> Problem:
        """Returns the problem of a problem+json document (pydantic ValidationError if it is not one)."""
        return cls.from_model(api.Problem.model_validate(d))

    def to_json(self) -> dict:
        return asdict(self)


class PoseServiceError(Exception):
    """A call the service refused or failed (problem+json), after any retries.

    Attributes: status (HTTP status; None for transport failures), code (the problem's stable
    code, e.g. ``too_few_points``; ``http_<status>`` for a non-problem answer), detail, request_id,
    field, retry_after_s (from the Retry-After header), attempts (how many were made), problem.
    """

    def __init__(
        self,
        status: int | None,
        code: str,
        detail: str,
        request_id: str | None = None,
        field: str | None = None,
        retry_after_s: float | None = None,
        title: str = "",
        attempts: int = 1,
    ):
        where = f" [request {request_id}]" if request_id else ""
        super().__init__(f"{status or 'no answer'} {code}: {detail}{where}")
        self.status, self.code, self.detail, self.request_id = status, code, detail, request_id
        self.field, self.retry_after_s, self.title, self.attempts = field, retry_after_s, title, attempts

    @property
    def problem(self) -> Problem:
        return Problem(self.status, self.code, self.title, self.detail, self.field, self.request_id)

    @classmethod
    def from_response(cls, resp: httpx.Response, request_id: str | None) -> PoseServiceError:
        retry_after = parse_retry_after(resp.headers.get("retry-after"))
        rid = resp.headers.get("x-request-id") or request_id
        body = None
        if "json" in resp.headers.get("content-type", ""):
            try:
                body = resp.json()
            except ValueError:
                body = None
        try:  # an answer that is not an api.Problem document is reported as a plain HTTP error
            p = Problem.from_json(body) if isinstance(body, dict) else None
        except ValidationError:
            p = None
        if p is not None:
            return cls(
                resp.status_code, p.code, p.detail or p.title, p.request_id or rid, p.field, retry_after, p.title
            )
        text = resp.text[:300].strip() if resp.content else ""
        return cls(resp.status_code, f"http_{resp.status_code}", text or resp.reason_phrase, rid, None, retry_after)


class PoseConnectionError(PoseServiceError):
    """No HTTP answer: the connection failed or timed out. ``not_sent``: the request surely never
    reached the service (connection refused, connect or pool timeout)."""

    def __init__(self, code: str, detail: str, request_id: str | None, not_sent: bool, attempts: int = 1):
        super().__init__(None, code, detail, request_id, attempts=attempts)
        self.not_sent = not_sent

    @classmethod
    def from_exception(cls, exc: httpx.TransportError, request_id: str | None) -> PoseConnectionError:
        not_sent = isinstance(exc, (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout))
        code = "timeout" if isinstance(exc, httpx.TimeoutException) else "connection_error"
        return cls(code, f"{type(exc).__name__}: {exc}", request_id, not_sent)


def parse_retry_after(value: str | None) -> float | None:
    """Returns Retry-After in seconds (delta-seconds or an HTTP date), None if absent or unreadable."""
    if value is None or not value.strip():
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    from email.utils import parsedate_to_datetime

    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


# ----------------------------------------------------------------------------- answers
# Built from validated dclpose.api models: the field names, types and literals are the api's.
@dataclass(frozen=True)
class PoseWarning:
    code: str
    message: str

    @classmethod
    def from_model(cls, w: api.Warning_) -> PoseWarning:
        return cls(w.code, w.message)


def _warnings(ws: Iterable[api.Warning_]) -> tuple[PoseWarning, ...]:
    return tuple(PoseWarning.from_model(w) for w in ws)


def _array(values, shape: tuple[int, ...], scale: float = 1.0) -> np.ndarray | None:
    return None if values is None else np.asarray(values, np.float64).reshape(shape) * scale


@dataclass(frozen=True, eq=False)
class TargetPose:
    """One target's answer: ``X_cam = R @ X_obj + t_m``; R, t_m, quat_wxyz are None if ``error``."""

    object_id: int
    mask: str
    R: np.ndarray | None  # (3, 3)
    t_m: np.ndarray | None  # (3,) metres, whatever t_unit was asked
    quat_wxyz: np.ndarray | None  # (4,), w >= 0
    confidence: float | None
    fit_score: float | None
    fit_threshold_m: float | None
    n_points: int | None
    warnings: tuple[PoseWarning, ...] = ()
    error: Problem | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and self.R is not None

    @classmethod
    def from_model(cls, m: api.TargetPose) -> TargetPose:
        to_m = 1.0 / MM_PER_M if m.t_unit == "mm" else 1.0
        thr = m.fit_threshold_mm
        return cls(
            object_id=m.object_id,
            mask=m.mask,
            R=_array(m.R, (3, 3)),
            t_m=_array(m.t, (3,), to_m),
            quat_wxyz=_array(m.quat_wxyz, (4,)),
            confidence=m.confidence,
            fit_score=m.fit_score,
            fit_threshold_m=None if thr is None else thr / MM_PER_M,
            n_points=m.n_points,
            warnings=_warnings(m.warnings),
            error=None if m.error is None else Problem.from_model(m.error),
        )

    @classmethod
    def from_json(cls, d: Mapping) -> TargetPose:
        """Returns one result of a pose answer (pydantic ValidationError if it is not an api.TargetPose)."""
        return cls.from_model(api.TargetPose.model_validate(d))


# ``api.PoseResponse`` as the client reads it: ``timing_ms`` keeps whichever stages its producer
# timed (the service's ``api.Timing``; the Ray engine's answers have ``read`` and no ``queue``).
# Made with create_model: a subclass that redeclares a field with another type is what pydantic
# supports but a type checker refuses.
_PoseBody = create_model(
    "_PoseBody",
    __base__=api.PoseResponse,
    __module__=__name__,
    __doc__="``api.PoseResponse`` as the client reads it: ``timing_ms`` keeps whichever stages its producer timed.",
    timing_ms=(dict[str, float], ...),
)


@dataclass(frozen=True, eq=False)
class PoseAnswer:
    """The service's answer to one frame; ``raw`` is the JSON body as received, ``attempts`` the
    HTTP attempts made, ``elapsed_s`` the client-side time of the successful attempt."""

    request_id: str
    model_version: str
    results: list[TargetPose]
    timing_ms: dict[str, float]
    raw: dict = field(default_factory=dict, repr=False)
    attempts: int = 1
    elapsed_s: float = 0.0

    @classmethod
    def from_json(cls, d: Mapping, attempts: int = 1, elapsed_s: float = 0.0) -> PoseAnswer:
        """Returns the answer of a pose body (pydantic ValidationError if it is not an api.PoseResponse)."""
        m = _PoseBody.model_validate(d)
        return cls(
            request_id=m.request_id,
            model_version=m.model_version,
            results=[TargetPose.from_model(r) for r in m.results],
            timing_ms=dict(m.timing_ms),
            raw=dict(d),
            attempts=attempts,
            elapsed_s=elapsed_s,
        )


@dataclass(frozen=True, eq=False)
class ObjectInfo:
    """One catalogue entry (``GET /v1/objects/{id}``), lengths in metres; ``warnings`` only from onboarding."""

    object_id: int
    diameter_m: float
    symmetric: bool
    continuous_symmetry: bool
    symmetries: dict | None  # as the service declares them (translations in mm), None if unknown
    n_symmetry_transforms: int
    n_points: int
    source: str
    cache_status: str
    available: bool
    mesh_sha256: str | None = None
    warnings: tuple[PoseWarning, ...] = ()
    raw: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_model(cls, m: api.ObjectInfo, raw: Mapping | None = None) -> ObjectInfo:
        return cls(
            object_id=m.object_id,
            diameter_m=m.diameter_mm / MM_PER_M,
            symmetric=m.symmetric,
            continuous_symmetry=m.continuous_symmetry,
            symmetries=None if m.symmetries is None else m.symmetries.model_dump(mode="json"),
            n_symmetry_transforms=m.n_symmetry_transforms,
            n_points=m.n_points,
            source=m.source,
            cache_status=m.cache_status,
            available=m.available,
            mesh_sha256=m.mesh_sha256,
            warnings=_warnings(getattr(m, "warnings", ())),
            raw=dict(raw) if raw is not None else m.model_dump(mode="json"),
        )

    @classmethod
    def from_json(cls, d: Mapping) -> ObjectInfo:
        """Returns a catalogue entry (``api.ObjectOnboarded``: an ``api.ObjectInfo``, with its onboarding
        warnings where it has them); pydantic ValidationError if it is not one."""
        return cls.from_model(api.ObjectOnboarded.model_validate(d), d)


def _object_list(d: Mapping) -> list[ObjectInfo]:
    m = api.ObjectList.model_validate(d)
    return [ObjectInfo.from_model(o, raw) for o, raw in zip(m.objects, d["objects"])]


def _read(build, resp: httpx.Response, attempts: int = 1):
    """Returns build(JSON body) of a successful answer, build validating it as its api model;
    PoseServiceError ``invalid_answer`` if the body is not one (a service speaking another version of
    the contract, or something else answering at its URL)."""
    try:
        return build(resp.json())
    except ValidationError as err:
        first: dict[str, Any] = dict(err.errors()[0]) if err.errors() else {}
        where = ".".join(str(x) for x in first.get("loc", ())) or "the body"
        detail = f"the answer is not a valid {err.title}: {where}: {first.get('msg', err)}"
    except ValueError as err:  # not JSON
        detail = f"the answer is not JSON: {err}"
    rid = resp.headers.get("x-request-id") or resp.request.headers.get("x-request-id")
    raise PoseServiceError(resp.status_code, "invalid_answer", detail, rid, attempts=attempts)


# ----------------------------------------------------------------------------- requests
@dataclass(frozen=True, eq=False)
class PoseTarget:
    """One object to estimate: its catalogue id and its mask.

    ``mask``: an (H, W) array (non-zero = object), PNG bytes, or the name of an entry of the
    ``masks`` argument of ``pose``. ``bbox_xywh``: optional box in full-image pixels.
    """

    object_id: int
    mask: Any
    bbox_xywh: Sequence[float] | None = None


def new_request_id() -> str:
    return uuid.uuid4().hex


def _as_target(t) -> PoseTarget:
    if isinstance(t, PoseTarget):
        return t
    if isinstance(t, Mapping):
        return PoseTarget(int(t["object_id"]), t["mask"], t.get("bbox_xywh"))
    if isinstance(t, (tuple, list)) and len(t) in (2, 3):
        return PoseTarget(int(t[0]), t[1], t[2] if len(t) == 3 else None)
    raise TypeError(f"a target must be a PoseTarget, a mapping or (object_id, mask[, bbox]), got {type(t).__name__}")


def _png_mask(m, what: str) -> bytes:
    if isinstance(m, (bytes, bytearray, memoryview)):
        return bytes(m)
    a = np.asarray(m)
    if a.ndim != 2:
        raise ValueError(f"{what}: a mask must be (H, W), got shape {a.shape}")
    return encode_mask(a)


def _check_K(K) -> list[float]:
    k = np.asarray(K, np.float64)
    if k.shape not in ((3, 3), (9,)):
        raise ValueError(f"K must have shape (3, 3) or (9,), got shape {k.shape}")
    if not np.all(np.isfinite(k)):
        raise ValueError("K has non-finite values")
    return k.reshape(-1).tolist()


def _npy_dtype(data: bytes) -> np.dtype | None:
    """Returns the dtype a .npy's header declares (None if the header cannot be read: the service
    then names the problem)."""
    from numpy.lib import format as npy_format

    f = io.BytesIO(data)
    try:
        version = npy_format.read_magic(f)
        read = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
        _, _, dtype = read(f, max_header_size=4096)
    except (ValueError, OSError, EOFError, SyntaxError, TypeError):
        return None
    return dtype


def _is_uint16(dtype: np.dtype | None) -> bool:
    return dtype is not None and dtype.kind == "u" and dtype.itemsize == 2 and dtype.fields is None


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _depth_unit(depth, depth_scale_mm: float | None) -> tuple[str, float | None]:
    """Returns (depth_unit, depth_scale_mm) of a depth array or encoded bytes; ValueError for a
    depth whose unit would have to be guessed."""
    if isinstance(depth, (bytes, bytearray, memoryview)):
        data = bytes(depth[:4096])
        if data.startswith(NPY_MAGIC):
            if _is_uint16(_npy_dtype(data)):  # raw depth units, like a 16-bit PNG
                if depth_scale_mm is None:
                    raise ValueError("uint16 depth .npy bytes need depth_scale_mm (millimetres per depth unit)")
                return "scaled", float(depth_scale_mm)
            if depth_scale_mm is not None:
                raise ValueError("float depth .npy bytes are metres: do not pass depth_scale_mm")
            return "m", None
        if depth_scale_mm is None:
            raise ValueError("depth PNG bytes need depth_scale_mm (millimetres per depth unit)")
        return "scaled", float(depth_scale_mm)
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    if d.dtype == np.uint16:
        if depth_scale_mm is None:
            raise ValueError(
                "uint16 depth needs depth_scale_mm (millimetres per depth unit: 1.0 for mm, 0.1 for YCB-V)"
            )
        if not depth_scale_mm > 0:
            raise ValueError(f"depth_scale_mm must be > 0, got {depth_scale_mm}")
        return "scaled", float(depth_scale_mm)
    if d.dtype in (np.float32, np.float64):
        if depth_scale_mm is not None:
            raise ValueError("float depth is in metres; depth_scale_mm applies to uint16 depth only")
        return "m", None
    raise ValueError(f"depth must be uint16 (with depth_scale_mm) or float32/float64 metres, got dtype {d.dtype}")


def _depth_file(depth, depth_format: str) -> tuple:
    """Returns the httpx file tuple of a depth array (already checked by ``_depth_unit``) or bytes."""
    if isinstance(depth, (bytes, bytearray, memoryview)):
        data = bytes(depth)
        if data.startswith(NPY_MAGIC):
            return ("depth.npy", data, "application/octet-stream")
        return ("depth.png", data, "image/png")
    d = np.asarray(depth)
    if d.dtype == np.uint16:
        if depth_format == "png":
            return ("depth.png", encode_depth(d), "image/png")
        return ("depth.npy", _npy(d), "application/octet-stream")
    return ("depth.npy", _npy(d.astype(np.float32, copy=False)), "application/octet-stream")


def _depth_part(depth, depth_scale_mm: float | None, depth_format: str = "npy") -> tuple[str, float | None, tuple]:
    """Returns (depth_unit, depth_scale_mm, httpx file tuple) of a depth array or encoded bytes."""
    unit, scale = _depth_unit(depth, depth_scale_mm)
    return unit, scale, _depth_file(depth, depth_format)


def _rgb_format(rgb_format: str) -> str:
    """The RGB_FORMATS name of ``rgb_format`` (a leading dot and the case are ignored); ValueError otherwise."""
    fmt = str(rgb_format).lower().lstrip(".")
    fmt = "jpg" if fmt == "jpeg" else fmt
    if fmt not in RGB_FORMATS:
        raise ValueError(f"rgb_format must be one of {RGB_FORMATS}, got {rgb_format!r}")
    return fmt


def _rgb_part(rgb, rgb_format: str) -> tuple:
    if isinstance(rgb, (bytes, bytearray, memoryview)):
        data = bytes(rgb)
        if data.startswith(NPY_MAGIC):
            return ("rgb.npy", data, "application/octet-stream")
        kind = "image/jpeg" if data[:3] == b"\xff\xd8\xff" else "image/png"
        return ("rgb.jpg" if kind == "image/jpeg" else "rgb.png", data, kind)
    fmt = _rgb_format(rgb_format)
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) uint8 in RGB order, got {a.dtype} {a.shape}")
    if fmt == "npy":
        return ("rgb.npy", _npy(a), "application/octet-stream")
    return ("rgb." + fmt, encode_rgb(a, "." + fmt), "image/jpeg" if fmt == "jpg" else "image/png")


# ----------------------------------------------------------------------------- cropping
#: pixels added on every side of the targets' union box when the client crops (``crop_margin_px``);
#: at least the service's POSE_BORDER_PX (2), so ``near_border`` warnings are those of the full frame
DEFAULT_CROP_MARGIN_PX = 16
#: how a uint16 depth array goes on the wire: "npy" (raw uint16, nothing to decode) or "png";
#: chosen with bench/decode_bench.py (docs/API.md, "Depth formats")
DEFAULT_DEPTH_FORMAT = "npy"
DEPTH_FORMATS = ("npy", "png")
#: how an RGB array goes on the wire: "npy" (raw uint8 (H, W, 3), nothing to decode), "png" or "jpg"
#: (lossy); chosen with bench/decode_bench.py like the depth's (docs/API.md, "Image formats")
DEFAULT_RGB_FORMAT = "npy"
RGB_FORMATS = ("npy", "png", "jpg")
_MAX_COORD_PX = 65536.0  # the service's bound on crop offsets and boxes (dclpose.runtime.frames)


class _NoCrop(Exception):
    """The frame cannot be cropped on the client (undecodable bytes, sizes that disagree, an invalid
    box, no masked pixel): it is sent as given, and the service answers with its problem."""


def _is_bytes(x) -> bool:
    return isinstance(x, (bytes, bytearray, memoryview))


def _decoded_rgb(rgb) -> np.ndarray:
    if not _is_bytes(rgb):
        return np.asarray(rgb)
    data = bytes(rgb)
    try:
        if data.startswith(NPY_MAGIC):
            a = np.load(io.BytesIO(data), allow_pickle=False)
            if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
                raise ValueError(f"a {a.dtype} {a.shape} .npy")  # the service names what it wants
            return a
        return decode_rgb(data)
    except (ValueError, OSError, EOFError) as e:
        raise _NoCrop(f"rgb: {e}") from None


def _decoded_depth(depth) -> np.ndarray:
    if not _is_bytes(depth):
        return np.asarray(depth)
    data = bytes(depth)
    try:
        if data.startswith(NPY_MAGIC):
            d = np.load(io.BytesIO(data), allow_pickle=False)
            if not (_is_uint16(d.dtype) or (d.dtype.kind == "f" and d.dtype.itemsize in (4, 8))):
                raise ValueError(f"a {d.dtype} .npy")  # the service names what it wants
            return d.astype(np.uint16 if _is_uint16(d.dtype) else d.dtype.newbyteorder("="), copy=False)
        d = decode_depth(data)
    except (ValueError, OSError, EOFError) as e:
        raise _NoCrop(f"depth: {e}") from None
    if d.dtype != np.uint16 or d.ndim != 2:  # an 8-bit or colour PNG: the service says bad_depth_dtype
        raise _NoCrop(f"depth: a {d.dtype} {d.shape} PNG")
    return d


def _decoded_mask(mask) -> np.ndarray:
    if _is_bytes(mask):
        try:
            return decode_mask(bytes(mask))
        except (ValueError, OSError) as e:
            raise _NoCrop(f"mask: {e}") from None
    return np.asarray(mask)


def _box_px(bbox_xywh, offset: tuple[float, float], shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Returns (r0, r1, c0, c1) of a full-image box in the images' pixels, as the service cuts a mask
    to it (floor / ceil), clipped to the images."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    if not (np.isfinite([x, y, w, h]).all() and w > 0 and h > 0 and max(abs(x), abs(y), w, h) <= _MAX_COORD_PX):
        raise _NoCrop("an invalid bbox_xywh")  # the service names it
    c0, r0 = int(np.floor(x - offset[0])), int(np.floor(y - offset[1]))
    c1, r1 = int(np.ceil(x - offset[0] + w)), int(np.ceil(y - offset[1] + h))
    H, W = shape
    return max(r0, 0), min(max(r1, 0), H), max(c0, 0), min(max(c1, 0), W)


def _target_box(mask: np.ndarray, bbox_xywh, offset, shape) -> tuple[int, int, int, int] | None:
    """Returns the bounding box (r0, r1, c0, c1) of the pixels the service will use for a target (its
    mask, cut to its bbox_xywh), None when there is none."""
    r0, r1, c0, c1 = (0, shape[0], 0, shape[1]) if bbox_xywh is None else _box_px(bbox_xywh, offset, shape)
    if r1 <= r0 or c1 <= c0:
        return None
    sub = mask[r0:r1, c0:c1]
    rows, cols = np.flatnonzero(sub.any(axis=1)), np.flatnonzero(sub.any(axis=0))
    if not len(rows):
        return None
    return r0 + int(rows[0]), r0 + int(rows[-1]) + 1, c0 + int(cols[0]), c0 + int(cols[-1]) + 1


def crop_box(
    masks: Sequence[np.ndarray],
    bboxes: Sequence[Sequence[float] | None],
    shape: tuple[int, int],
    margin_px: int = DEFAULT_CROP_MARGIN_PX,
    crop_offset_xy: Sequence[float] = (0.0, 0.0),
) -> tuple[int, int, int, int] | None:
    """Returns (r0, r1, c0, c1): the union of the targets' boxes (each mask cut to its optional
    full-image ``bbox_xywh``, as the service cuts it) grown by ``margin_px`` and clipped to the image;
    None when no target has a pixel (nothing to crop to: the service names the empty mask)."""
    offset = (float(crop_offset_xy[0]), float(crop_offset_xy[1]))
    boxes = [b for m, bb in zip(masks, bboxes) if (b := _target_box(m, bb, offset, shape)) is not None]
    if not boxes:
        return None
    r0, r1 = min(b[0] for b in boxes), max(b[1] for b in boxes)
    c0, c1 = min(b[2] for b in boxes), max(b[3] for b in boxes)
    m = max(int(margin_px), 0)
    return max(r0 - m, 0), min(r1 + m, shape[0]), max(c0 - m, 0), min(c1 + m, shape[1])


def _cropped(rgb, depth, mask_data: dict[str, Any], bboxes: list[tuple[str, Any]], offset, margin_px: int):
    """Returns (rgb, depth, masks, crop offset) cut to the targets' union box, or None when the crop
    would be the whole image; raises _NoCrop when the frame cannot be cropped here."""
    rgb_a, depth_a = _decoded_rgb(rgb), _decoded_depth(depth)
    masks = {name: _decoded_mask(m) for name, m in mask_data.items()}
    shape = depth_a.shape[:2]
    if depth_a.ndim != 2 or rgb_a.shape[:2] != shape or any(m.shape != shape for m in masks.values()):
        raise _NoCrop("the images and masks differ in size")  # the service says shape_mismatch
    box = crop_box([masks[n] for n, _ in bboxes], [bb for _, bb in bboxes], shape, margin_px, offset)
    if box is None:
        raise _NoCrop("no target has a masked pixel")
    r0, r1, c0, c1 = box
    if (r0, r1, c0, c1) == (0, shape[0], 0, shape[1]):
        return None
    cut = (slice(r0, r1), slice(c0, c1))
    new_offset = (float(offset[0]) + c0, float(offset[1]) + r0)
    return rgb_a[cut], depth_a[cut], {n: m[cut] for n, m in masks.items()}, new_offset


def build_frame_spec(
    K,
    depth_unit: str,
    targets: Sequence[api.Target],
    *,
    depth_scale_mm: float | None = None,
    crop_offset_xy: Sequence[float] | None = None,
    seed: int = 0,
    partial: bool = False,
    t_unit: str = "m",
) -> api.FrameSpec:
    """Returns the ``request`` part of POST /v1/pose as the api model (pydantic ValidationError, a
    ValueError, for anything the contract refuses: an unknown t_unit, a negative seed, ...)."""
    spec = {
        "K": _check_K(K),
        "depth_unit": depth_unit,
        "targets": list(targets),
        "options": api.Options(t_unit=t_unit, seed=seed, partial=partial),
    }
    if depth_scale_mm is not None:
        spec["depth_scale_mm"] = depth_scale_mm
    if crop_offset_xy is not None:
        spec["crop_offset_xy"] = tuple(float(x) for x in crop_offset_xy)
    return api.FrameSpec(**spec)


class PoseOptions(TypedDict, total=False):
    """``build_pose_request``'s keyword arguments, which ``PoseClient.pose`` passes on."""

    depth_scale_mm: float | None
    masks: Mapping[str, Any] | None
    crop_offset_xy: Sequence[float] | None
    seed: int
    partial: bool
    t_unit: str
    rgb_format: str
    crop: bool
    crop_margin_px: int
    depth_format: str


def build_pose_request(
    rgb,
    depth,
    K,
    targets: Iterable,
    *,
    depth_scale_mm: float | None = None,
    masks: Mapping[str, Any] | None = None,
    crop_offset_xy: Sequence[float] | None = None,
    seed: int = 0,
    partial: bool = False,
    t_unit: str = "m",
    rgb_format: str = DEFAULT_RGB_FORMAT,
    crop: bool = True,
    crop_margin_px: int = DEFAULT_CROP_MARGIN_PX,
    depth_format: str = DEFAULT_DEPTH_FORMAT,
) -> dict:
    """Returns the httpx ``files`` of one multipart POST /v1/pose (checks shapes and units first; the
    ``request`` part is ``build_frame_spec``'s ``api.FrameSpec``, as JSON).

    ``crop`` (default): the images and masks are cut to the union box of the targets (each mask cut
    to its ``bbox_xywh`` where it has one, as the service cuts it) plus ``crop_margin_px`` on every
    side, and sent with the matching ``crop_offset_xy`` (added to a given one): the service answers
    exactly what it answers for the whole frame (same points, same seed: the same R, t), at a
    fraction of the bytes and of its decoding. Encoded inputs (PNG / JPEG / .npy bytes) are decoded
    here to be cut; a frame that cannot be cut here (undecodable bytes, sizes that disagree, no
    masked pixel) is sent as given, so the service names its problem. ``crop=False`` sends the
    images as given.

    ``depth_format``: how a uint16 depth array goes on the wire, ``"npy"`` (raw uint16 in a .npy,
    nothing for the service to decode; the default, measured in bench/decode_bench.py) or ``"png"``
    (16-bit PNG: fewer bytes, more CPU on both ends). Float depth is always a float32 .npy in metres;
    encoded depth bytes are sent as they are unless cropped.

    ``rgb_format``: how an RGB array goes on the wire, ``"npy"`` (raw uint8 (H, W, 3), nothing for the
    service to decode; the default, for the same reason as the depth's), ``"png"`` (lossless, fewer
    bytes: for links of 100 Mbit/s or slower) or ``"jpg"`` (lossy). Encoded colour bytes are sent as
    they are unless cropped; cut, they go in ``rgb_format``, PNG where that is ``"jpg"`` (a JPEG is
    not compressed twice).
    """
    options = api.Options(t_unit=t_unit, seed=seed, partial=partial)  # refuses a bad option before any encoding
    if depth_format not in DEPTH_FORMATS:
        raise ValueError(f"depth_format must be one of {DEPTH_FORMATS}, got {depth_format!r}")
    rgb_format = _rgb_format(rgb_format)
    unit, scale = _depth_unit(depth, depth_scale_mm)
    spec_targets, mask_data, boxes = [], {}, []
    for i, t in enumerate(_as_target(x) for x in targets):
        if isinstance(t.mask, str):
            name = t.mask
            if masks is None or name not in masks:
                raise ValueError(f"target {i} names mask {name!r}, which is not in masks")
            data = masks[name]
        else:
            name, data = f"mask_{i}", t.mask
        if name in ("rgb", "depth", "request"):
            raise ValueError(f"a mask cannot be called {name!r}")
        if name not in mask_data:
            if not _is_bytes(data) and np.asarray(data).ndim != 2:
                raise ValueError(f"target {i}: a mask must be (H, W), got shape {np.asarray(data).shape}")
            mask_data[name] = data
        entry: dict[str, Any] = {"object_id": int(t.object_id), "mask": name}
        if t.bbox_xywh is not None:
            entry["bbox_xywh"] = [float(x) for x in t.bbox_xywh]
        spec_targets.append(api.Target(**entry))
        boxes.append((name, t.bbox_xywh))
    if not spec_targets:
        raise ValueError("pose needs at least one target")
    offset = tuple(float(x) for x in crop_offset_xy) if crop_offset_xy is not None else None
    if crop:
        try:
            cut = _cropped(rgb, depth, mask_data, boxes, offset or (0.0, 0.0), crop_margin_px)
        except _NoCrop:
            cut = None
        if cut is not None:
            if _is_bytes(rgb) and rgb_format == "jpg":  # decoded to be cut: not compressed a second time
                rgb_format = "png"
            rgb, depth, mask_data, offset = cut
    spec = build_frame_spec(
        K,
        unit,
        spec_targets,
        depth_scale_mm=scale,
        crop_offset_xy=offset,
        seed=options.seed,
        partial=options.partial,
        t_unit=options.t_unit,
    )
    # exclude_unset: only what was given goes on the wire (the service applies its own defaults)
    files = {
        "request": (None, spec.model_dump_json(exclude_unset=True), "application/json"),
        "rgb": _rgb_part(rgb, rgb_format),
        "depth": _depth_file(depth, depth_format),
    }
    for name, data in mask_data.items():
        files[name] = (f"{name}.png", _png_mask(data, f"mask {name!r}"), "image/png")
    return files


def encode_multipart(files: Mapping[str, tuple]) -> tuple[bytes, str]:
    """Returns (body, Content-Type) of the multipart form of httpx ``files`` (``build_pose_request``'s),
    encoded once by httpx's own encoder: a call sends it as one ``content`` (httpx's streamed
    ``files=`` costs the client a third more CPU a request here, a write per part) and every retry
    sends the same bytes."""
    req = httpx.Request("POST", "http://localhost/", files=files)
    return req.read(), req.headers["Content-Type"]


def _onboard_parts(
    mesh, mesh_unit: str, object_id: int | None = None, symmetries: Mapping | None = None, filename: str | None = None
) -> tuple[dict, dict]:
    if mesh_unit not in ("mm", "m"):
        raise ValueError(f"mesh_unit must be 'mm' or 'm', got {mesh_unit!r}")
    if isinstance(mesh, (str, Path)):
        path = Path(mesh)
        data, filename = path.read_bytes(), filename or path.name
    else:
        data = bytes(mesh)
    if filename is None:
        raise ValueError("pass filename (e.g. 'part.ply' or 'part.obj') with mesh bytes: the format follows it")
    form = {"mesh_unit": mesh_unit}
    if object_id is not None:
        form["object_id"] = str(int(object_id))
    if symmetries is not None:  # api.SymmetrySpec: a misspelt key is a ValueError here, not a 422 later
        form["symmetries"] = api.SymmetrySpec.model_validate(symmetries).model_dump_json(exclude_unset=True)
    return form, {"mesh": (filename, data, "application/octet-stream")}


def _auth_headers(api_key: str | None, headers: Mapping[str, str] | None) -> dict:
    out = {"Accept": "application/json"}
    if api_key:
        out["Authorization"] = f"Bearer {api_key}"
    out.update(headers or {})
    return out


def _timeout(timeout) -> httpx.Timeout:
    if isinstance(timeout, httpx.Timeout):
        return timeout
    return httpx.Timeout(float(timeout), connect=min(5.0, float(timeout)))


# ----------------------------------------------------------------------------- clients
class _Base:
    def __init__(
        self,
        base_url: str,
        api_key: str | None,
        timeout,
        retry: RetryPolicy | None,
        headers: Mapping[str, str] | None,
        rng: random.Random | None,
    ):
        self.base_url = str(base_url).rstrip("/")
        self.retry = retry or RetryPolicy()
        self._headers = _auth_headers(api_key, headers)
        self._timeout = _timeout(timeout)
        self._rng = rng or random.Random()

    def _prepare(self, request_id: str | None) -> tuple[str, dict]:
        rid = request_id or new_request_id()
        return rid, {**self._headers, "X-Request-ID": rid}


_Outcome = httpx.Response | httpx.TransportError


class _Attempts:
    """The attempts of one call: the same ``X-Request-ID`` on each, and the retry policy's delay
    before the next (or the PoseServiceError of the last)."""

    def __init__(self, client: _Base, request_id: str | None, idempotent: bool):
        self.rid, self.headers = client._prepare(request_id)
        self.retry, self.rng, self.idempotent = client.retry, client._rng, idempotent
        self.started, self.n = time.monotonic(), 0

    def start(self) -> float:
        """Counts one more attempt; returns its start (``time.perf_counter``)."""
        self.n += 1
        return time.perf_counter()

    def delay_after(self, failed: _Outcome) -> float:
        """Returns the seconds to wait after a failed attempt; raises its PoseServiceError when none is left."""
        if isinstance(failed, httpx.Response):
            err = PoseServiceError.from_response(failed, self.rid)
        else:
            err = PoseConnectionError.from_exception(failed, self.rid)
        err.attempts = self.n
        delay = self.retry.next_delay_s(self.n, err, self.started, self.rng, self.idempotent)
        if delay is None:
            raise err
        return delay


def _async_twin(
    sync: Callable[Concatenate[Any, P], R],
) -> Callable[[Callable], Callable[Concatenate[Any, P], Awaitable[R]]]:
    """Gives an ``AsyncPoseClient`` method the arguments of its ``PoseClient`` twin (for type
    checkers and ``inspect.signature``); the method itself takes them as ``*args, **kw``."""

    def wrap(method: Callable) -> Callable[Concatenate[Any, P], Awaitable[R]]:
        method.__signature__ = inspect.signature(sync)  # type: ignore[attr-defined]
        return method

    return wrap


class PoseClient(_Base):
    """Synchronous client of one service URL; thread-safe (one pooled ``httpx.Client``).

    Args:
        base_url: e.g. ``http://127.0.0.1:8080``.
        api_key: sent as ``Authorization: Bearer <key>`` (None: no key).
        timeout: seconds per attempt (connect at most 5 s), or an ``httpx.Timeout``.
        retry: a ``RetryPolicy`` (default: 5 attempts, backoff 0.25 s doubling up to 8 s).
        transport: an httpx transport (tests), headers: extra headers for every call.
    """

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout=DEFAULT_TIMEOUT,
        retry: RetryPolicy | None = None,
        headers: Mapping[str, str] | None = None,
        transport: httpx.BaseTransport | None = None,
        rng: random.Random | None = None,
        sleep=time.sleep,
    ):
        super().__init__(base_url, api_key, timeout, retry, headers, rng)
        self._sleep = sleep
        self._http = httpx.Client(base_url=self.base_url, timeout=self._timeout, transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(
        self,
        method: str,
        path: str,
        *,
        ok=(200,),
        idempotent: bool = True,
        request_id: str | None = None,
        headers: Mapping[str, str] | None = None,
        **kw,
    ) -> tuple[httpx.Response, int, float]:
        """Returns (response, attempts, seconds of the last attempt); raises PoseServiceError.
        ``headers`` go with the client's own (key, X-Request-ID) on every attempt."""
        tries = _Attempts(self, request_id, idempotent)
        sent = {**tries.headers, **(headers or {})}
        while True:
            t0 = tries.start()
            try:
                outcome: _Outcome = self._http.request(method, path, headers=sent, **kw)
            except httpx.TransportError as exc:
                outcome = exc
            if isinstance(outcome, httpx.Response) and outcome.status_code in ok:
                return outcome, tries.n, time.perf_counter() - t0
            self._sleep(tries.delay_after(outcome))

    def pose(
        self, rgb, depth, K, targets: Iterable, *, request_id: str | None = None, **options: Unpack[PoseOptions]
    ) -> PoseAnswer:
        """Returns the poses of the targets in one RGB-D frame (``POST /v1/pose``, multipart).

        Args:
            rgb: (H, W, 3) uint8 RGB, or PNG / JPEG / uint8 (H, W, 3) .npy bytes.
            depth: (H, W) uint16 with ``depth_scale_mm``, (H, W) float32/64 metres, or PNG / .npy bytes.
            K: (3, 3) or (9,) intrinsics of the full image, pixels.
            targets: PoseTarget (or {"object_id", "mask"} / (object_id, mask)) per object.
            options: the keywords of ``build_pose_request`` (``PoseOptions``, checked by type checkers):
            depth_scale_mm: millimetres per unit of a uint16 depth image.
            masks: name -> mask for targets that name their mask.
            crop_offset_xy: (x0, y0) of the images in the full image, when sending crops.
            seed: point-sampling seed (same inputs + seed = same answer).
            partial: report a failed target in its ``error`` instead of failing the call.
            t_unit: the unit the service answers in (the client converts to metres either way).
            crop: cut the images and masks to the targets' union box + ``crop_margin_px`` (default
                True, 16 px) before sending, with the matching ``crop_offset_xy``: the same answer as
                the whole frame, for a fraction of the bytes and of the service's decoding.
                ``crop=False`` sends the images as given.
            depth_format: ``"npy"`` (default: raw uint16, nothing to decode) or ``"png"`` for a
                uint16 depth array.
            rgb_format: ``"npy"`` (default: raw uint8, nothing to decode), ``"png"`` or ``"jpg"``
                for an RGB array (and for cut colour bytes).
        """
        body, ctype = encode_multipart(build_pose_request(rgb, depth, K, targets, **options))
        resp, attempts, elapsed = self._call(
            "POST", "/v1/pose", content=body, headers={"Content-Type": ctype}, request_id=request_id
        )
        return _read(lambda d: PoseAnswer.from_json(d, attempts, elapsed), resp, attempts)

    def objects(self) -> list[ObjectInfo]:
        """Returns the catalogue (``GET /v1/objects``)."""
        resp, _, _ = self._call("GET", "/v1/objects")
        return _read(_object_list, resp)

    def object(self, object_id: int) -> ObjectInfo:
        """Returns one object (``GET /v1/objects/{id}``); PoseServiceError 404 unknown_object if absent."""
        resp, _, _ = self._call("GET", f"/v1/objects/{int(object_id)}")
        return _read(ObjectInfo.from_json, resp)

    def onboard(
        self,
        mesh,
        mesh_unit: str,
        object_id: int | None = None,
        symmetries: Mapping | None = None,
        filename: str | None = None,
    ) -> ObjectInfo:
        """Onboards a CAD model (``POST /v1/objects``) and returns its entry, with warnings.

        Args:
            mesh: a path to a PLY / OBJ file, or its bytes (then ``filename`` names the format).
            mesh_unit: ``mm`` or ``m``, the unit of the mesh's coordinates (required: never guessed).
            symmetries: ``{"symmetries_discrete": [[16 numbers]], "symmetries_continuous":
                [{"axis": [...], "offset": [...]}]}``, translations in mesh_unit.
        """
        form, files = _onboard_parts(mesh, mesh_unit, object_id, symmetries, filename)
        resp, _, _ = self._call("POST", "/v1/objects", ok=(201,), idempotent=False, data=form, files=files)
        return _read(ObjectInfo.from_json, resp)

    def live(self) -> bool:
        """Returns True if ``/livez`` answers 200 (False on any failure; never retried)."""
        try:
            return self._http.get("/livez", headers=self._headers).status_code == 200
        except httpx.TransportError:
            return False

    def ready(self) -> bool:
        """Returns True if ``/readyz`` answers 200: model loaded, caches verified, warmed up (never retried)."""
        try:
            return self._http.get("/readyz", headers=self._headers).status_code == 200
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.25) -> None:
        """Blocks until ``ready()``; TimeoutError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while not self.ready():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.base_url} not ready after {timeout_s} s")
            self._sleep(poll_s)


class AsyncPoseClient(_Base):
    """The asyncio twin of ``PoseClient``: the same arguments, the same answers, ``await`` each call."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout=DEFAULT_TIMEOUT,
        retry: RetryPolicy | None = None,
        headers: Mapping[str, str] | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        rng: random.Random | None = None,
    ):
        super().__init__(base_url, api_key, timeout, retry, headers, rng)
        self._http = httpx.AsyncClient(base_url=self.base_url, timeout=self._timeout, transport=transport)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncPoseClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def _call(
        self,
        method: str,
        path: str,
        *,
        ok=(200,),
        idempotent: bool = True,
        request_id: str | None = None,
        headers: Mapping[str, str] | None = None,
        **kw,
    ) -> tuple[httpx.Response, int, float]:
        """See ``PoseClient._call``."""
        tries = _Attempts(self, request_id, idempotent)
        sent = {**tries.headers, **(headers or {})}
        while True:
            t0 = tries.start()
            try:
                outcome: _Outcome = await self._http.request(method, path, headers=sent, **kw)
            except httpx.TransportError as exc:
                outcome = exc
            if isinstance(outcome, httpx.Response) and outcome.status_code in ok:
                return outcome, tries.n, time.perf_counter() - t0
            await asyncio.sleep(tries.delay_after(outcome))

    @_async_twin(PoseClient.pose)
    async def pose(self, *args, **kw) -> PoseAnswer:
        """See ``PoseClient.pose``."""
        request_id = kw.pop("request_id", None)
        body, ctype = encode_multipart(build_pose_request(*args, **kw))
        resp, attempts, elapsed = await self._call(
            "POST", "/v1/pose", content=body, headers={"Content-Type": ctype}, request_id=request_id
        )
        return _read(lambda d: PoseAnswer.from_json(d, attempts, elapsed), resp, attempts)

    async def objects(self) -> list[ObjectInfo]:
        resp, _, _ = await self._call("GET", "/v1/objects")
        return _read(_object_list, resp)

    async def object(self, object_id: int) -> ObjectInfo:
        resp, _, _ = await self._call("GET", f"/v1/objects/{int(object_id)}")
        return _read(ObjectInfo.from_json, resp)

    @_async_twin(PoseClient.onboard)
    async def onboard(self, *args, **kw) -> ObjectInfo:
        """See ``PoseClient.onboard``."""
        form, files = _onboard_parts(*args, **kw)
        resp, _, _ = await self._call("POST", "/v1/objects", ok=(201,), idempotent=False, data=form, files=files)
        return _read(ObjectInfo.from_json, resp)

    async def live(self) -> bool:
        try:
            return (await self._http.get("/livez", headers=self._headers)).status_code == 200
        except httpx.TransportError:
            return False

    async def ready(self) -> bool:
        try:
            return (await self._http.get("/readyz", headers=self._headers)).status_code == 200
        except httpx.TransportError:
            return False

    async def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.25) -> None:
        deadline = time.monotonic() + timeout_s
        while not await self.ready():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.base_url} not ready after {timeout_s} s")
            await asyncio.sleep(poll_s)
