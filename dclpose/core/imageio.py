"""Image files and bytes: RGB (HxWx3 uint8, RGB order), 16-bit depth PNGs and boolean masks.

Two codecs behind one behaviour; OpenCV is optional (the service image has only Pillow):

- Decoding is Pillow's. It is as fast as OpenCV's on 640 x 480 colour, 16-bit depth and mask
  PNGs (measured, see deploy/README.md) and gives the same arrays, bit for bit, for every PNG
  kind (1/2/4/8/16-bit grey, palette, grey + alpha, 8/16-bit RGB(A), tRNS, interlaced); JPEG goes
  through libjpeg-turbo in both (identical on the frames measured here, not guaranteed across
  builds: the tests allow one grey level).
- Encoding is OpenCV's where it is installed (its fixed-filter PNG encoder is 1.3-3.5x faster than
  Pillow's adaptive-filter one on 640 x 480 frames), else Pillow's. Either PNG decodes to the same
  array; the bytes differ.

``codec="pillow"`` or ``codec="cv2"`` picks one explicitly (the tests compare them on the same
bytes). Decoded arrays follow OpenCV's ``IMREAD_UNCHANGED`` except for the channel order, which is
RGB(A) here: grey stays (H, W) uint8 or uint16 (1/2/4-bit grey scaled to 0..255), palette images
become RGB (RGBA with a tRNS chunk), grey + alpha becomes RGBA with the grey repeated, 16-bit
colour stays uint16. OpenCV's BGR order is converted inside this module and nowhere else.
Undecodable bytes and missing files raise (ValueError, FileNotFoundError) instead of giving None.
"""

from __future__ import annotations

import io
import os
import threading

import numpy as np

__all__ = [
    "read_rgb",
    "read_depth",
    "read_mask",
    "write_rgb",
    "write_depth",
    "write_mask",
    "decode_rgb",
    "decode_depth",
    "decode_mask",
    "encode_rgb",
    "encode_depth",
    "encode_mask",
    "available_codecs",
]

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
#: zlib level of Pillow-written PNGs: 1, like OpenCV's default (speed over size)
PILLOW_PNG_COMPRESS_LEVEL = 1


# ----------------------------------------------------------------------------- codecs
def _png_ihdr(data: bytes):
    """(bit depth, colour type) of PNG bytes, or None when they are not a PNG."""
    if len(data) >= 26 and data[:8] == PNG_MAGIC and data[12:16] == b"IHDR":
        return data[24], data[25]
    return None


class _PillowCodec:
    name = "pillow"

    def __init__(self):
        from PIL import Image  # noqa: PLC0415 (imported on first use, by _load)

        self.Image = Image
        Image.init()
        self.formats = {ext: fmt for ext, fmt in Image.registered_extensions().items() if fmt in Image.SAVE}

    def _open(self, data: bytes):
        fmt = ["PNG"] if data[:8] == PNG_MAGIC else ["JPEG"] if data[:3] == JPEG_MAGIC else None
        return self.Image.open(io.BytesIO(data), formats=fmt)

    def decode(self, data: bytes) -> np.ndarray | None:
        ihdr = _png_ihdr(data)
        if ihdr is not None and ihdr[0] == 16 and ihdr[1] in (2, 4, 6):
            return self._png16_colour(data, ihdr[1])
        im = None
        try:
            im = self._open(data)
            im.load()
        except Exception:  # any failure of Pillow's decoders means undecodable bytes
            if im is not None:
                im.close()
            return None
        with im:
            return self._array(im, png=ihdr is not None)

    def _array(self, im, png: bool) -> np.ndarray:
        mode = im.mode
        if mode in ("L", "RGBA"):
            return np.array(im)
        if mode == "RGB":  # libpng (OpenCV) turns a colour-key tRNS chunk into an alpha channel
            return np.array(im.convert("RGBA") if png and "transparency" in im.info else im)
        if mode.startswith("I;16") or (mode == "I" and png):  # 16-bit grey ("I" in old Pillow)
            return np.asarray(im).astype(np.uint16)
        if mode in ("I", "F"):
            return np.array(im)
        if mode == "1":
            return np.array(im.convert("L"))
        if mode in ("LA", "La", "PA") or (mode == "P" and "transparency" in im.info):
            return np.array(im.convert("RGBA"))
        return np.array(im.convert("RGB"))  # P, CMYK, YCbCr, ...

    def _png16_colour(self, data: bytes, colour_type: int) -> np.ndarray | None:
        """16-bit RGB / RGBA / grey + alpha PNGs at full precision.

        Pillow keeps only the high byte of 16-bit colour samples. Its PNG decoder unfilters the
        rows right whatever the raw mode (the filters depend only on the bits per pixel), so the
        same stream is decoded again with a raw mode of equal width that keeps the other bytes:
        RGB(A);16L reads each big-endian sample's low byte, and RGBA (4 x 8 bits) reads the
        4 bytes of a 16-bit grey + alpha pixel as they are.
        """
        try:
            if colour_type == 4:
                b = self._load_raw(data, "RGBA").astype(np.uint16)
                grey, alpha = (b[..., 0] << 8) | b[..., 1], (b[..., 2] << 8) | b[..., 3]
                return np.stack([grey, grey, grey, alpha], axis=-1)
            raw = "RGB" if colour_type == 2 else "RGBA"
            hi = self._load_raw(data, raw + ";16B")
            lo = self._load_raw(data, raw + ";16L")
            img = (hi.astype(np.uint16) << 8) | lo
            if colour_type == 2:
                with self._open(data) as im:
                    key = im.info.get("transparency")
                if isinstance(key, tuple) and len(key) == 3:  # tRNS colour key -> alpha, as libpng
                    alpha = np.where((img == np.array(key, np.uint16)).all(axis=-1), 0, 65535)
                    img = np.concatenate([img, alpha[..., None].astype(np.uint16)], axis=-1)
            return img
        except Exception:
            return None

    def _load_raw(self, data: bytes, rawmode: str) -> np.ndarray:
        with self._open(data) as im:
            if len(im.tile) != 1 or im.tile[0][0] != "zip":
                raise ValueError("not a single-stream PNG")
            t = im.tile[0]
            im.tile = [t._replace(args=rawmode) if hasattr(t, "_replace") else (t[0], t[1], t[2], rawmode)]
            im.load()
            return np.asarray(im)

    def encode(self, img: np.ndarray, ext: str, jpg_quality: int) -> bytes:
        fmt = self.formats.get(ext.lower())
        if fmt is None:
            raise ValueError(f"could not encode image as {ext} (unsupported extension)")
        opts = {}
        if fmt == "PNG":
            opts["compress_level"] = PILLOW_PNG_COMPRESS_LEVEL
        elif fmt == "JPEG":
            opts["quality"] = int(jpg_quality)
        buf = io.BytesIO()
        try:
            self.Image.fromarray(np.ascontiguousarray(img)).save(buf, format=fmt, **opts)
        except (OSError, ValueError, TypeError, KeyError) as e:
            raise ValueError(f"could not encode image as {ext}: {e}") from None
        return buf.getvalue()


class _Cv2Codec:
    name = "cv2"

    def __init__(self):
        import cv2  # noqa: PLC0415 (optional, the `cv` extra: imported on first use, by _load)

        self.cv2 = cv2

    def decode(self, data: bytes) -> np.ndarray | None:
        cv2 = self.cv2
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is not None and img.ndim == 3 and img.shape[2] in (3, 4):  # BGR(A) -> RGB(A)
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
        return img

    def encode(self, img: np.ndarray, ext: str, jpg_quality: int) -> bytes:
        cv2 = self.cv2
        if img.ndim == 3 and img.shape[2] == 3:
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpg_quality)] if ext.lower() in (".jpg", ".jpeg") else []
        try:
            ok, buf = cv2.imencode(ext, np.ascontiguousarray(img), params)
        except cv2.error as e:
            raise ValueError(f"could not encode image as {ext}: {e}") from None
        if not ok:
            raise ValueError(f"could not encode image as {ext}")
        return buf.tobytes()


_CODECS: dict[str, object] = {}
_CODEC_ERRORS: dict[str, str] = {}
_LOCK = threading.Lock()
_FACTORIES = {"pillow": _PillowCodec, "cv2": _Cv2Codec}


def _load(name: str):
    """The codec ``name``, created (its library imported) on first use; None if not importable."""
    with _LOCK:
        if name not in _CODECS and name not in _CODEC_ERRORS:
            try:
                _CODECS[name] = _FACTORIES[name]()
            except ImportError as e:
                _CODEC_ERRORS[name] = str(e)
        return _CODECS.get(name)


def available_codecs() -> tuple[str, ...]:
    """The codecs whose library imports here ("pillow", "cv2")."""
    return tuple(n for n in _FACTORIES if _load(n) is not None)


def _codec(name: str | None, role: str):
    """The codec called ``name``, or the default for ``role`` ("decode": Pillow first,
    "encode": OpenCV first); ImportError naming what to install when none is importable."""
    if name is not None:
        if name not in _FACTORIES:
            raise ValueError(f"unknown image codec {name!r}: use one of {sorted(_FACTORIES)}")
        order: tuple[str, ...] = (name,)
    else:
        order = ("pillow", "cv2") if role == "decode" else ("cv2", "pillow")
    for n in order:
        c = _load(n)
        if c is not None:
            return c
    why = "; ".join(f"{n}: {_CODEC_ERRORS.get(n)}" for n in order)
    raise ImportError(f"no image codec can be imported ({why}): install pillow (a base dependency)")


# ----------------------------------------------------------------------------- conversion
def _as_rgb(img: np.ndarray, what: str) -> np.ndarray:
    if img.dtype != np.uint8:
        raise ValueError(f"{what}: expected an 8-bit colour image, got dtype {img.dtype}")
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    if img.ndim == 3 and img.shape[2] == 3:
        return img
    if img.ndim == 3 and img.shape[2] == 4:
        return np.ascontiguousarray(img[:, :, :3])
    raise ValueError(f"{what}: unsupported image shape {img.shape}")


def _as_depth(img: np.ndarray, what: str) -> np.ndarray:
    if img.ndim != 2:
        raise ValueError(f"{what}: a depth image must have one channel, got shape {img.shape}")
    if img.dtype != np.uint16:
        raise ValueError(f"{what}: a depth image must be 16-bit unsigned, got dtype {img.dtype}")
    return img


def _as_mask(img: np.ndarray, what: str) -> np.ndarray:
    if img.ndim == 3:
        img = img[:, :, :3].max(axis=2) if img.shape[2] >= 3 else img[:, :, 0]
    if img.ndim != 2:
        raise ValueError(f"{what}: unsupported mask shape {img.shape}")
    return img > 0


# ----------------------------------------------------------------------------- files
def _imread(path, what: str, codec: str | None) -> np.ndarray:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} file not found: {path}")
    with open(path, "rb") as f:
        data = f.read()
    img = _codec(codec, "decode").decode(data) if data else None
    if img is None:
        raise ValueError(f"could not decode {what} file (corrupt or unsupported format): {path}")
    return img


def read_rgb(path, *, codec: str | None = None) -> np.ndarray:
    """HxWx3 uint8 RGB. Grey images are repeated to three channels, alpha is dropped."""
    return _as_rgb(_imread(path, "image", codec), str(path))


def read_depth(path, *, codec: str | None = None) -> np.ndarray:
    """HxW uint16 raw depth values (multiply by the camera's depth scale for millimetres)."""
    return _as_depth(_imread(path, "depth", codec), str(path))


def read_mask(path, *, codec: str | None = None) -> np.ndarray:
    """HxW bool: any non-zero pixel is inside."""
    return _as_mask(_imread(path, "mask", codec), str(path))


def _imwrite(path, img: np.ndarray, jpg_quality: int, codec: str | None) -> None:
    path = os.fspath(path)
    parent = os.path.dirname(path) or "."
    if not os.path.isdir(parent):
        raise FileNotFoundError(f"directory does not exist: {parent}")
    ext = os.path.splitext(path)[1]
    try:
        data = _codec(codec, "encode").encode(img, ext, jpg_quality) if ext else None
    except ValueError as e:
        raise ValueError(f"could not write image {path}: {e}") from None
    if data is None:
        raise ValueError(f"could not write image {path} (unsupported extension?)")
    with open(path, "wb") as f:
        f.write(data)


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected HxWx3 uint8 RGB, got {rgb.dtype} {rgb.shape}")
    return np.ascontiguousarray(rgb)


def _check_depth(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"expected an HxW depth image, got shape {depth.shape}")
    if depth.dtype == np.uint16:
        return depth
    if not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
        raise ValueError(f"depth must be numeric, got dtype {depth.dtype}")
    if not np.all(np.isfinite(depth)):
        raise ValueError("depth contains NaN or infinite values")
    r = np.rint(depth)
    if r.size and (r.min() < 0 or r.max() > 65535):
        raise ValueError(f"depth values outside [0, 65535]: [{r.min()}, {r.max()}]")
    return r.astype(np.uint16)


def _check_mask(mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"expected an HxW mask, got shape {mask.shape}")
    return np.where(mask.astype(bool), 255, 0).astype(np.uint8)


def _png_only(path) -> None:
    if not os.fspath(path).lower().endswith(".png"):
        raise ValueError(f"only PNG is lossless for this data: {path}")


def write_rgb(path, rgb: np.ndarray, jpg_quality: int = 95, *, codec: str | None = None) -> None:
    """Writes HxWx3 uint8 RGB; the format follows the extension (.png, .jpg, .tif)."""
    _imwrite(path, _check_rgb(rgb), jpg_quality, codec)


def write_depth(path, depth: np.ndarray, *, codec: str | None = None) -> None:
    """Writes a 16-bit PNG. Non-uint16 input is rounded; out-of-range values raise."""
    _png_only(path)
    _imwrite(path, _check_depth(depth), 95, codec)


def write_mask(path, mask: np.ndarray, *, codec: str | None = None) -> None:
    """Writes an 8-bit PNG with 0 / 255."""
    _png_only(path)
    _imwrite(path, _check_mask(mask), 95, codec)


# ----------------------------------------------------------------------------- bytes
def _imdecode(data: bytes, what: str, codec: str | None) -> np.ndarray:
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) == 0:
        raise ValueError(f"{what}: no image bytes given")
    img = _codec(codec, "decode").decode(bytes(data))
    if img is None:
        raise ValueError(f"{what}: could not decode image bytes (corrupt or unsupported format)")
    return img


def decode_rgb(data: bytes, *, codec: str | None = None) -> np.ndarray:
    return _as_rgb(_imdecode(data, "rgb", codec), "rgb")


def decode_depth(data: bytes, *, codec: str | None = None) -> np.ndarray:
    return _as_depth(_imdecode(data, "depth", codec), "depth")


def decode_mask(data: bytes, *, codec: str | None = None) -> np.ndarray:
    return _as_mask(_imdecode(data, "mask", codec), "mask")


def encode_rgb(rgb: np.ndarray, ext: str = ".png", jpg_quality: int = 95, *, codec: str | None = None) -> bytes:
    return _codec(codec, "encode").encode(_check_rgb(rgb), ext, jpg_quality)


def encode_depth(depth: np.ndarray, *, codec: str | None = None) -> bytes:
    return _codec(codec, "encode").encode(_check_depth(depth), ".png", 95)


def encode_mask(mask: np.ndarray, *, codec: str | None = None) -> bytes:
    return _codec(codec, "encode").encode(_check_mask(mask), ".png", 95)
