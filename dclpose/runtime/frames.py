"""Request bytes -> arrays: the frame spec, the images (sniffed before decoding) and the masks.

Images are identified by their magic bytes, and a PNG's header is read before decoding so an
8-bit depth image, a 16-bit colour image or a decompression bomb is refused by name without
allocating it. Every failure is a PoseError naming the offending field.
"""

from __future__ import annotations

import base64
import binascii
import functools
import io
import json
import re
import struct
from dataclasses import dataclass

import numpy as np
from numpy.lib import format as npy_format
from pydantic import ValidationError

from dclpose.api.models import FrameSpec, JsonPoseRequest
from dclpose.core.camera import check_K
from dclpose.core.imageio import decode_depth, decode_mask, decode_rgb
from dclpose.runtime.errors import PoseError, field_path

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
NPY_MAGIC = b"\x93NUMPY"
PNG_GREY = 0
MAX_JSON_DEPTH = 32  # the deepest valid request nests 4 levels; RecursionError far below Python's limit
MAX_COORD_PX = 65536.0  # |crop offset| and bbox coordinates, in pixels
FOCAL_RANGE_PX = (1e-3, 1e7)  # fx, fy; |cx|, |cy| <= FOCAL_RANGE_PX[1]
DEPTH_SCALE_RANGE_MM = (1e-6, 1e4)  # depth_scale_mm (millimetres per depth unit)
_JSON_TOKEN = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"|[\[\]{}]')


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def json_depth(raw: bytes) -> int:
    """Returns the deepest nesting of [ and { in JSON text (brackets inside strings ignored)."""
    depth = deepest = 0
    for m in _JSON_TOKEN.finditer(raw):
        c = m.group()
        if c in (b"[", b"{"):
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_JSON_DEPTH:  # no need to scan further
                    return deepest
        elif c in (b"]", b"}"):
            depth -= 1
    return deepest


def load_json(raw: str | bytes, field: str | None, what: str):
    """Returns the parsed JSON; PoseError validation_error if malformed, nested deeper than
    MAX_JSON_DEPTH or holding a duplicated key (never last-wins)."""
    data = raw.encode("utf-8", errors="surrogatepass") if isinstance(raw, str) else bytes(raw)
    if json_depth(data) > MAX_JSON_DEPTH:
        raise PoseError("validation_error", f"{what} nests JSON deeper than {MAX_JSON_DEPTH} levels", field)
    try:
        return json.loads(data, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as e:
        raise PoseError(
            "validation_error",
            f"{what} has the key {e.args[0]!r} more than once in one object; each key must appear once",
            field,
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PoseError("validation_error", f"{what} is not valid JSON: {e}", field) from None
    except RecursionError:  # the depth scan should have caught it
        raise PoseError("validation_error", f"{what} nests JSON too deeply", field) from None


@dataclass(frozen=True)
class ImageHeader:
    format: str  # "png" | "jpeg" | "npy"
    width: int
    height: int
    bit_depth: int  # per channel; 0 when unknown (npy)
    colour_type: int  # PNG colour type, -1 otherwise


@dataclass
class Frame:
    """A decoded frame: (H, W, 3) uint8 RGB, (H, W) depth, masks by name, K (3, 3)."""

    rgb: np.ndarray
    depth: np.ndarray
    depth_scale_mm: float
    masks: dict[str, np.ndarray]
    K: np.ndarray
    spec: FrameSpec
    depth_problem: str | None = None  # float depth with NaN / inf / negative values (float_depth_problem)


def validation_problem(err: ValidationError, prefix: str = "") -> PoseError:
    """Returns a validation_error PoseError naming the first failing field."""
    first = err.errors()[0]
    field = field_path(prefix, *first.get("loc", ()))
    n = len(err.errors())
    more = f" (and {n - 1} more)" if n > 1 else ""
    return PoseError("validation_error", f"{field or 'body'}: {first.get('msg')}{more}", field)


def _jpeg_size(data: bytes) -> tuple[int, int, int]:
    """Returns (width, height, bits) from a JPEG's SOF marker."""
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            if i + 9 > len(data):
                break
            bits, h, w = struct.unpack(">BHH", data[i + 4 : i + 9])
            return w, h, bits
        i += 2 + length
    raise ValueError("no JPEG frame header")


def sniff(data: bytes, field: str) -> ImageHeader:
    """Returns the header of PNG, JPEG or .npy bytes; PoseError corrupt_image otherwise."""
    if not data:
        raise PoseError("corrupt_image", f"{field}: no bytes", field)
    try:
        if data.startswith(PNG_MAGIC):
            if data[12:16] != b"IHDR":
                raise ValueError("no IHDR chunk")
            w, h, bits, ctype = struct.unpack(">IIBB", data[16:26])
            return ImageHeader("png", w, h, bits, ctype)
        if data.startswith(JPEG_MAGIC):
            w, h, bits = _jpeg_size(data)
            return ImageHeader("jpeg", w, h, bits, -1)
        if data.startswith(NPY_MAGIC):
            return ImageHeader("npy", 0, 0, 0, -1)
    except (ValueError, struct.error) as e:
        raise PoseError("corrupt_image", f"{field}: truncated or corrupt header ({e})", field) from None
    raise PoseError("corrupt_image", f"{field}: not a PNG, JPEG or .npy file", field)


def _check_pixels(h: ImageHeader, field: str, max_pixels: int) -> None:
    if h.width * h.height > max_pixels:
        raise PoseError(
            "image_too_large", f"{field} is {h.width}x{h.height}, over the limit of {max_pixels} pixels", field
        )
    if h.format != "npy" and (h.width == 0 or h.height == 0):
        raise PoseError("corrupt_image", f"{field} has zero size {h.width}x{h.height}", field)


def decode_rgb_part(data: bytes, max_pixels: int, field: str = "rgb") -> np.ndarray:
    """Returns (H, W, 3) uint8 RGB from PNG, JPEG or raw ``.npy`` bytes (uint8 (H, W, 3), RGB order:
    nothing to decode)."""
    h = sniff(data, field)
    if h.format == "npy":
        return _decode_npy_rgb(data, max_pixels, field)
    if h.bit_depth != 8:
        raise PoseError("bad_dtype", f"{field} must be 8-bit, got {h.bit_depth}-bit", field)
    _check_pixels(h, field, max_pixels)
    try:
        return decode_rgb(data)
    except ValueError as e:
        raise PoseError("corrupt_image", f"{field}: {e}", field) from None


def decode_mask_part(data: bytes, max_pixels: int, field: str) -> np.ndarray:
    """Returns an (H, W) bool mask from PNG bytes (non-zero = object)."""
    h = sniff(data, field)
    if h.format != "png":
        raise PoseError(
            "bad_dtype", f"{field} must be a PNG (lossless); JPEG edges would leak into the mask, got {h.format}", field
        )
    _check_pixels(h, field, max_pixels)
    try:
        return decode_mask(data)
    except ValueError as e:
        raise PoseError("corrupt_image", f"{field}: {e}", field) from None


def _is_uint8(dtype: np.dtype) -> bool:
    return dtype.kind == "u" and dtype.itemsize == 1 and dtype.fields is None and dtype.subdtype is None


def _rgb_npy_shape(shape: tuple[int, ...], dtype: np.dtype, field: str) -> tuple[int, int]:
    """(width, height) of an RGB .npy's header; PoseError unless it is uint8 (H, W, 3) of nonzero size."""
    if not _is_uint8(dtype):
        raise PoseError("bad_dtype", f"{field}: an RGB .npy must hold uint8 (H, W, 3) in RGB order, got {dtype}", field)
    if len(shape) != 3 or shape[2] != 3:
        raise PoseError("shape_mismatch", f"{field}: an RGB .npy must be (H, W, 3) in RGB order, got {shape}", field)
    if shape[0] == 0 or shape[1] == 0:
        raise PoseError("corrupt_image", f"{field} has zero size {shape[1]}x{shape[0]}", field)
    return shape[1], shape[0]


def _decode_npy_rgb(data: bytes, max_pixels: int, field: str) -> np.ndarray:
    """Returns (H, W, 3) uint8 of raw .npy bytes; the header (dtype, shape, data length) is checked
    before anything is allocated."""
    shape, dtype, offset = _npy_header(data, field, "bad_dtype", "uint8 (H, W, 3) RGB")
    w, h = _rgb_npy_shape(shape, dtype, field)
    if w * h > max_pixels:
        raise PoseError(
            "image_too_large", f"{field} is {w}x{h} ({w * h} pixels), over the limit of {max_pixels} pixels", field
        )
    return np.ascontiguousarray(_load_npy(data, shape, dtype, offset, field), np.uint8)


def _load_npy(data: bytes, shape: tuple[int, ...], dtype: np.dtype, offset: int, field: str) -> np.ndarray:
    """The array of .npy bytes whose header said (shape, dtype, offset): refused as corrupt_image when
    the bytes hold less data than the header declares (never read past their end) or do not load."""
    got, need = len(data) - offset, int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if got < need:
        raise PoseError("corrupt_image", f"{field}: the .npy is truncated ({got} data bytes for shape {shape})", field)
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise PoseError("corrupt_image", f"{field}: corrupt .npy ({e})", field) from None


def _is_uint16(dtype: np.dtype) -> bool:
    return dtype.kind == "u" and dtype.itemsize == 2 and dtype.fields is None and dtype.subdtype is None


def _is_float(dtype: np.dtype) -> bool:
    return dtype.kind == "f" and dtype.itemsize in (4, 8) and dtype.fields is None and dtype.subdtype is None


def decode_depth_part(data: bytes, depth_unit: str, max_pixels: int, field: str = "depth") -> np.ndarray:
    """Returns (H, W) uint16 ('scaled': a 16-bit PNG or a uint16 .npy) or float32 metres ('m': a
    float32 .npy) depth.

    A .npy's header (dtype, shape, data length) is checked before anything is allocated; a dtype
    that does not match ``depth_unit`` is ``bad_depth_dtype``."""
    h = sniff(data, field)
    if h.format == "npy":
        return _decode_npy_depth(data, depth_unit, max_pixels, field)
    if depth_unit == "scaled":
        if h.format != "png" or h.bit_depth != 16 or h.colour_type != PNG_GREY:
            got = (
                f"a {h.bit_depth}-bit {h.format.upper()} (colour type {h.colour_type})"
                if h.format == "png"
                else f"a {h.format} file"
            )
            raise PoseError(
                "bad_depth_dtype",
                f"depth_unit 'scaled' needs a single-channel 16-bit PNG or a uint16 .npy, got "
                f"{got}; 8-bit depth is refused (almost always an image read by mistake)",
                field,
            )
        _check_pixels(h, field, max_pixels)
        try:
            return decode_depth(data)
        except ValueError:
            raise PoseError("corrupt_image", f"{field}: could not decode the 16-bit PNG", field) from None
    raise PoseError(
        "bad_depth_dtype",
        f"depth_unit 'm' needs a float32 .npy in metres, got a "
        f"{h.format.upper()} (send 16-bit PNGs with depth_unit 'scaled')",
        field,
    )


def _decode_npy_depth(data: bytes, depth_unit: str, max_pixels: int, field: str) -> np.ndarray:
    """Returns the depth of .npy bytes: uint16 for 'scaled', float32 metres for 'm'."""
    shape, dtype, offset = _npy_header(data, field)  # checked before anything is allocated
    if depth_unit == "scaled" and not _is_uint16(dtype):
        hint = " (float depth is metres: send it with depth_unit 'm')" if _is_float(dtype) else ""
        raise PoseError(
            "bad_depth_dtype",
            f"{field}: depth_unit 'scaled' needs a uint16 .npy (raw depth units, mm = value x "
            f"depth_scale_mm) or a 16-bit PNG, got a {dtype} .npy{hint}",
            field,
        )
    if depth_unit != "scaled" and not _is_float(dtype):
        hint = " (raw uint16 depth goes with depth_unit 'scaled' and depth_scale_mm)" if _is_uint16(dtype) else ""
        raise PoseError("bad_depth_dtype", f"{field}: the .npy must hold float32 metres, got {dtype}{hint}", field)
    if len(shape) != 2:
        raise PoseError("shape_mismatch", f"{field}: the .npy must be (H, W), got {shape}", field)
    size = shape[0] * shape[1]
    if size > max_pixels:
        raise PoseError(
            "image_too_large",
            f"{field} is {shape[1]}x{shape[0]} ({size} pixels), over the limit of {max_pixels} pixels",
            field,
        )
    arr = _load_npy(data, shape, dtype, offset, field)
    return np.ascontiguousarray(arr, np.uint16 if depth_unit == "scaled" else np.float32)


def float_depth_problem(depth: np.ndarray) -> str | None:
    """Returns why float depth is unusable (NaN, infinite or negative values), or None.

    Checked once for the whole image: each target is preprocessed on its mask's bounding box only,
    and reports this (as ``invalid_depth``) as preprocessing the full image did."""
    if depth.dtype == np.uint16:
        return None
    n_bad = int(np.count_nonzero(~np.isfinite(depth)))
    if n_bad:
        return f"depth has {n_bad} NaN or infinite values; encode missing depth as 0"
    n_neg = int(np.count_nonzero(depth < 0))
    return f"depth has {n_neg} negative values" if n_neg else None


#: bytes a .npy header parse can read: magic + version + length field (<= 12) + max_header_size (4096)
_NPY_HEADER_READ = 12 + 4096


def _npy_header(
    data: bytes,
    field: str,
    dtype_code: str = "bad_depth_dtype",
    wanted: str = "uint16 depth units ('scaled') or float32 metres ('m')",
) -> tuple[tuple[int, ...], np.dtype, int]:
    """Returns (shape, dtype, data offset) of .npy bytes from the header alone (parsed once per
    distinct header: a request's checks and its decode ask several times, and numpy parses the
    header's Python literal with ``ast``). An object dtype (pickled data) is ``dtype_code``, naming
    what the part must hold (``wanted``)."""
    try:
        shape, dtype, offset = _npy_header_cached(bytes(data[:_NPY_HEADER_READ]))
    except _NpyHeaderError as e:
        raise PoseError(e.code, f"{field}: {e}", field) from None
    if dtype.hasobject:
        raise PoseError(dtype_code, f"{field}: the .npy must hold {wanted}, got {dtype}", field)
    return shape, dtype, offset


class _NpyHeaderError(ValueError):
    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@functools.lru_cache(maxsize=64)
def _npy_header_cached(head: bytes) -> tuple[tuple[int, ...], np.dtype, int]:
    f = io.BytesIO(head)
    try:
        version = npy_format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = npy_format.read_array_header_1_0(f, max_header_size=4096)
        elif version in ((2, 0), (3, 0)):
            shape, _, dtype = npy_format.read_array_header_2_0(f, max_header_size=4096)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, OSError, EOFError, SyntaxError, TypeError) as e:
        raise _NpyHeaderError("corrupt_image", f"corrupt .npy header ({e})") from None
    return tuple(int(n) for n in shape), dtype, f.tell()


def parse_spec(raw: str | bytes, field: str = "request") -> FrameSpec:
    """Returns the FrameSpec of the multipart `request` part (JSON text)."""
    data = load_json(raw, field, field)
    try:
        return FrameSpec.model_validate(data)
    except ValidationError as e:
        raise validation_problem(e, field) from None


def parse_json_request(body: bytes) -> tuple[FrameSpec, bytes, bytes, dict[str, bytes]]:
    """Returns (spec, rgb bytes, depth bytes, mask bytes by name) of an application/json body."""
    data = load_json(body, None, "the body")
    try:
        req = JsonPoseRequest.model_validate(data)
    except ValidationError as e:
        raise validation_problem(e) from None

    def b64(s: str, field: str) -> bytes:
        try:
            return base64.b64decode(s, validate=True)
        except (binascii.Error, ValueError):
            raise PoseError("corrupt_image", f"{field} is not valid base64", field) from None

    spec = FrameSpec.model_validate(req.model_dump(exclude={"rgb", "depth", "masks"}))
    masks = {name: b64(v, f"masks.{name}") for name, v in req.masks.items()}
    return spec, b64(req.rgb, "rgb"), b64(req.depth, "depth"), masks


def check_units(spec: FrameSpec) -> float:
    """Returns the depth scale in mm per unit; PoseError missing_units / validation_error."""
    if spec.depth_unit is None:
        raise PoseError(
            "missing_units",
            "depth_unit is required: 'scaled' (16-bit PNG or uint16 .npy with depth_scale_mm) "
            "or 'm' (float32 .npy in metres); it is never guessed",
            "depth_unit",
        )
    if spec.depth_unit == "scaled":
        if spec.depth_scale_mm is None:
            raise PoseError(
                "missing_units",
                "depth_unit 'scaled' needs depth_scale_mm (millimetres per depth unit: 1.0 for mm PNGs, 0.1 for YCB-V)",
                "depth_scale_mm",
            )
        lo, hi = DEPTH_SCALE_RANGE_MM
        if not (np.isfinite(spec.depth_scale_mm) and spec.depth_scale_mm > 0):
            raise PoseError(
                "bad_depth_scale", f"depth_scale_mm must be > 0, got {spec.depth_scale_mm}", "depth_scale_mm"
            )
        if not lo <= spec.depth_scale_mm <= hi:
            raise PoseError(
                "bad_depth_scale",
                f"depth_scale_mm must be in [{lo:g}, {hi:g}] mm per depth unit, got {spec.depth_scale_mm:g}",
                "depth_scale_mm",
            )
        return float(spec.depth_scale_mm)
    if spec.depth_scale_mm is not None and spec.depth_scale_mm != 1000.0:
        raise PoseError(
            "validation_error",
            "depth_scale_mm applies to depth_unit 'scaled' only; 'm' depth is in metres",
            "depth_scale_mm",
        )
    return 1000.0


def check_intrinsics(spec: FrameSpec) -> np.ndarray:
    try:
        K = check_K(np.asarray(spec.K, np.float64))
    except ValueError as e:
        raise PoseError("bad_intrinsics", str(e), "K") from None
    lo, hi = FOCAL_RANGE_PX
    if not (lo <= K[0, 0] <= hi and lo <= K[1, 1] <= hi):
        raise PoseError(
            "bad_intrinsics", f"K focal lengths must be in [{lo:g}, {hi:g}] px, got fx={K[0, 0]:g}, fy={K[1, 1]:g}", "K"
        )
    if not (abs(K[0, 2]) <= hi and abs(K[1, 2]) <= hi):
        raise PoseError(
            "bad_intrinsics", f"K's principal point must be within {hi:g} px, got cx={K[0, 2]:g}, cy={K[1, 2]:g}", "K"
        )
    return K


def check_crop_offset(spec: FrameSpec, width: int | None = None, height: int | None = None) -> None:
    """Refuses a non-finite crop offset, one over MAX_COORD_PX, or a crop outside any plausible image."""
    off = spec.crop_offset_xy
    if not np.isfinite(off).all():
        raise PoseError("validation_error", f"crop_offset_xy must be finite, got {list(off)}", "crop_offset_xy")
    if max(abs(off[0]), abs(off[1])) > MAX_COORD_PX:
        raise PoseError(
            "bad_argument", f"crop_offset_xy must be within +-{MAX_COORD_PX:g} px, got {list(off)}", "crop_offset_xy"
        )
    if (
        width is not None
        and height is not None
        and not (off[0] + width > 0 and off[0] < MAX_COORD_PX and off[1] + height > 0 and off[1] < MAX_COORD_PX)
    ):
        raise PoseError(
            "bad_argument",
            f"a {width}x{height} crop at {list(off)} lies outside the full image (0..{MAX_COORD_PX:g} px)",
            "crop_offset_xy",
        )


MIB = 1024 * 1024
#: decoded bytes per pixel: rgb (H, W, 3) uint8, 'scaled' depth (H, W) uint16 (16-bit PNG or uint16
#: .npy), 'm' depth float32 (a float .npy), a mask bool
RGB_BYTES_PX, DEPTH_PNG_BYTES_PX, DEPTH_NPY_BYTES_PX, MASK_BYTES_PX = 3, 2, 4, 1


def _header_size(data: bytes, field: str) -> tuple[int, int]:
    """Returns (width, height) from an image's header alone (PNG IHDR, JPEG SOF, .npy header: (H, W, 3)
    uint8 for rgb, (H, W) for depth)."""
    h = sniff(data, field)
    if h.format != "npy":
        return h.width, h.height
    if field == "rgb":
        return _rgb_npy_shape(*_npy_header(data, field, "bad_dtype", "uint8 (H, W, 3) RGB")[:2], field)
    shape, _, _ = _npy_header(data, field)
    if len(shape) != 2:
        raise PoseError("shape_mismatch", f"{field}: the .npy must be (H, W), got {shape}", field)
    return shape[1], shape[0]


def decoded_bytes(
    spec: FrameSpec,
    rgb: bytes,
    depth: bytes,
    masks: dict[str, bytes],
    max_pixels: int,
    max_decoded_bytes: int | None = None,
) -> tuple[int, int]:
    """Returns (bytes the decoded frame will hold: rgb + depth + every mask a target uses, pixels per
    image), read from the image headers alone, before anything is decoded.

    PoseError ``image_too_large`` when one image has over ``max_pixels`` pixels or the total is over
    ``max_decoded_bytes``, ``shape_mismatch`` when the headers disagree on the size."""
    sizes = {"rgb": _header_size(rgb, "rgb"), "depth": _header_size(depth, "depth")}
    used = sorted({t.mask for t in spec.targets if t.mask in masks})
    for name in used:
        field = next(f"targets[{i}].mask" for i, t in enumerate(spec.targets) if t.mask == name)
        sizes[field] = _header_size(masks[name], field)
    for field, (w, h) in sizes.items():
        if w * h > max_pixels:
            raise PoseError(
                "image_too_large",
                f"{field} is {w}x{h} ({w * h} pixels), over the limit of {max_pixels} pixels (POSE_MAX_IMAGE_PIXELS)",
                field,
            )
    w, h = sizes["rgb"]
    for field, size in sizes.items():
        if size != (w, h):
            raise PoseError(
                "shape_mismatch",
                f"{field} is {size[0]}x{size[1]}, rgb is {w}x{h}; every image and mask must have the same size",
                field,
            )
    px = w * h
    depth_px = DEPTH_PNG_BYTES_PX
    if depth.startswith(NPY_MAGIC) and not _is_uint16(_npy_header(depth, "depth")[1]):
        depth_px = DEPTH_NPY_BYTES_PX  # float .npy: float32 metres; a uint16 .npy stays 2 bytes a pixel
    total = px * (RGB_BYTES_PX + depth_px + MASK_BYTES_PX * len(used))
    if max_decoded_bytes is not None and total > max_decoded_bytes:
        raise PoseError(
            "image_too_large",
            f"the decoded frame would hold {total / MIB:.1f} MiB ({w}x{h}: rgb "
            f"{px * RGB_BYTES_PX / MIB:.1f} + depth {px * depth_px / MIB:.1f} + {len(used)} masks x "
            f"{px * MASK_BYTES_PX / MIB:.1f} MiB), over the per-request limit of {max_decoded_bytes / MIB:g} MiB "
            "(POSE_MAX_DECODED_MB): send smaller crops (with crop_offset_xy) or fewer masks per request",
            "body",
        )
    return total, px


def check_frame(
    spec: FrameSpec,
    rgb: bytes,
    depth: bytes,
    masks: dict[str, bytes],
    max_pixels: int,
    max_decoded_bytes: int | None = None,
) -> tuple[int, int]:
    """Checks everything that needs no decoding (units, K, crop offset, mask references, image sizes
    from their headers); returns :func:`decoded_bytes`."""
    check_units(spec)
    check_intrinsics(spec)
    check_crop_offset(spec)
    for i, t in enumerate(spec.targets):
        if t.mask not in masks:
            raise PoseError(
                "missing_part",
                f"targets[{i}].mask names {t.mask!r}, but no such mask was sent (have {sorted(masks)})",
                f"targets[{i}].mask",
            )
    return decoded_bytes(spec, rgb, depth, masks, max_pixels, max_decoded_bytes)


def decode_frame(
    spec: FrameSpec,
    rgb: bytes,
    depth: bytes,
    masks: dict[str, bytes],
    max_pixels: int,
    max_decoded_bytes: int | None = None,
) -> Frame:
    """Returns the decoded frame after checking units, K, part references and sizes (from the
    headers, before decoding: :func:`decoded_bytes`)."""
    check_frame(spec, rgb, depth, masks, max_pixels, max_decoded_bytes)
    scale = check_units(spec)
    assert spec.depth_unit is not None  # check_units raised missing_units otherwise
    K = check_intrinsics(spec)
    rgb_img = decode_rgb_part(rgb, max_pixels)
    depth_img = decode_depth_part(depth, spec.depth_unit, max_pixels)
    if depth_img.shape != rgb_img.shape[:2]:
        raise PoseError(
            "shape_mismatch",
            f"depth is {depth_img.shape[1]}x{depth_img.shape[0]}, rgb is "
            f"{rgb_img.shape[1]}x{rgb_img.shape[0]}; they must match",
            "depth",
        )
    check_crop_offset(spec, depth_img.shape[1], depth_img.shape[0])
    decoded = {}
    used = {t.mask for t in spec.targets}
    for name in sorted(used):
        field = next(f"targets[{i}].mask" for i, t in enumerate(spec.targets) if t.mask == name)
        m = decode_mask_part(masks[name], max_pixels, field)
        if m.shape != depth_img.shape:
            raise PoseError(
                "shape_mismatch",
                f"mask {name!r} is {m.shape[1]}x{m.shape[0]}, the images are {depth_img.shape[1]}x{depth_img.shape[0]}",
                field,
            )
        decoded[name] = m
    return Frame(rgb_img, depth_img, scale, decoded, K, spec, float_depth_problem(depth_img))
