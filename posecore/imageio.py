"""Image files and bytes: RGB (HxWx3 uint8, RGB order), 16-bit depth PNGs and boolean masks.

OpenCV reads and writes BGR; the conversion happens here and nowhere else. ``cv2.imread`` returns
``None`` for missing or undecodable files; these functions raise instead.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

__all__ = [
    "read_rgb", "read_depth", "read_mask", "write_rgb", "write_depth", "write_mask",
    "decode_rgb", "decode_depth", "decode_mask", "encode_rgb", "encode_depth", "encode_mask",
]


# ----------------------------------------------------------------------------- conversion
def _as_rgb(img: np.ndarray, what: str) -> np.ndarray:
    if img.dtype != np.uint8:
        raise ValueError(f"{what}: expected an 8-bit colour image, got dtype {img.dtype}")
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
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
def _imread(path, what: str) -> np.ndarray:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} file not found: {path}")
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"could not decode {what} file (corrupt or unsupported format): {path}")
    return img


def read_rgb(path) -> np.ndarray:
    """HxWx3 uint8 RGB. Grey images are repeated to three channels, alpha is dropped."""
    return _as_rgb(_imread(path, "image"), str(path))


def read_depth(path) -> np.ndarray:
    """HxW uint16 raw depth values (multiply by the camera's depth scale for millimetres)."""
    return _as_depth(_imread(path, "depth"), str(path))


def read_mask(path) -> np.ndarray:
    """HxW bool: any non-zero pixel is inside."""
    return _as_mask(_imread(path, "mask"), str(path))


def _imwrite(path, img: np.ndarray, params=()) -> None:
    path = os.fspath(path)
    parent = os.path.dirname(path) or "."
    if not os.path.isdir(parent):
        raise FileNotFoundError(f"directory does not exist: {parent}")
    try:
        ok = cv2.imwrite(path, img, list(params))
    except cv2.error as e:
        raise ValueError(f"could not write image {path}: {e}") from None
    if not ok:
        raise ValueError(f"could not write image {path} (unsupported extension?)")


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected HxWx3 uint8 RGB, got {rgb.dtype} {rgb.shape}")
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)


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


def write_rgb(path, rgb: np.ndarray, jpg_quality: int = 95) -> None:
    """Writes HxWx3 uint8 RGB; the format follows the extension (.png, .jpg, .tif)."""
    params = ()
    if os.fspath(path).lower().endswith((".jpg", ".jpeg")):
        params = (cv2.IMWRITE_JPEG_QUALITY, int(jpg_quality))
    _imwrite(path, _check_rgb(rgb), params)


def write_depth(path, depth: np.ndarray) -> None:
    """Writes a 16-bit PNG. Non-uint16 input is rounded; out-of-range values raise."""
    _png_only(path)
    _imwrite(path, _check_depth(depth))


def write_mask(path, mask: np.ndarray) -> None:
    """Writes an 8-bit PNG with 0 / 255."""
    _png_only(path)
    _imwrite(path, _check_mask(mask))


# ----------------------------------------------------------------------------- bytes
def _imdecode(data: bytes, what: str) -> np.ndarray:
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) == 0:
        raise ValueError(f"{what}: no image bytes given")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{what}: could not decode image bytes (corrupt or unsupported format)")
    return img


def decode_rgb(data: bytes) -> np.ndarray:
    return _as_rgb(_imdecode(data, "rgb"), "rgb")


def decode_depth(data: bytes) -> np.ndarray:
    return _as_depth(_imdecode(data, "depth"), "depth")


def decode_mask(data: bytes) -> np.ndarray:
    return _as_mask(_imdecode(data, "mask"), "mask")


def _imencode(ext: str, img: np.ndarray, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    if not ok:
        raise ValueError(f"could not encode image as {ext}")
    return buf.tobytes()


def encode_rgb(rgb: np.ndarray, ext: str = ".png", jpg_quality: int = 95) -> bytes:
    params = (cv2.IMWRITE_JPEG_QUALITY, int(jpg_quality)) if ext.lower() in (".jpg", ".jpeg") else ()
    return _imencode(ext, _check_rgb(rgb), params)


def encode_depth(depth: np.ndarray) -> bytes:
    return _imencode(".png", _check_depth(depth))


def encode_mask(mask: np.ndarray) -> bytes:
    return _imencode(".png", _check_mask(mask))
