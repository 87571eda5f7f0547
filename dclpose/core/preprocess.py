"""The one function that turns an RGB-D crop and a mask into the network's observed inputs.

Training, evaluation, the HTTP service and the batch clients all call `preprocess_crop`, so the
inputs the network sees at serving time are the ones it was trained on by construction.

Normalisation (the network works in units of the object's diameter, so one network serves objects
of different sizes):

    points_norm = (points_cam_m - centre_m) / scale_m      centre_m = mean of the sampled points
    model_norm  = model_points_obj_m / scale_m             scale_m  = object diameter in metres
    t_m         = centre_m + scale_m * t_norm               (R is unchanged)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dclpose.core.camera import backproject_depth, check_K

DEPTH_DTYPES = (np.uint16, np.float32, np.float64)


class PreprocessError(ValueError):
    """A crop that cannot be turned into network inputs; `kind` is a stable slug for APIs."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class PreprocessWarning(str):
    """A note of ``preprocess_crop``: the message for people (the str itself) and a stable ``code``
    (``few_points``: fewer valid points than the network samples, some resampled; ``depth_outliers``:
    over 10 % of the masked points dropped as far from the median). Drivers key on the code."""

    code: str

    def __new__(cls, code: str, message: str):
        obj = super().__new__(cls, message)
        obj.code = code
        return obj


@dataclass(frozen=True)
class ObservedCloud:
    """Network inputs for one target plus what is needed to undo the normalisation.

    Attributes:
        points_norm: (N, 3) float32, (points_cam_m - centre_m) / scale_m.
        colors: (N, 3) float32 RGB in [0, 1].
        centre_m: (3,) float64 camera-frame centroid of the sampled points, metres.
        scale_m: the object's diameter in metres.
        n_valid: masked pixels with valid depth that survived the outlier filter.
        pixels_vu: (N, 2) int (row, column) in the crop of each sampled point.
        warnings: PreprocessWarning notes (str messages with a ``code``: few points, depth outliers).
    """

    points_norm: np.ndarray
    colors: np.ndarray
    centre_m: np.ndarray
    scale_m: float
    n_valid: int
    pixels_vu: np.ndarray
    warnings: tuple[PreprocessWarning, ...] = field(default=())

    @property
    def points_cam_m(self) -> np.ndarray:
        """Returns the (N, 3) sampled points back in the camera frame, metres."""
        return self.points_norm.astype(np.float64) * self.scale_m + self.centre_m


def _check_images(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> None:
    if depth.ndim != 2:
        raise PreprocessError("shape_mismatch", f"depth must be (H, W), got shape {depth.shape}")
    if depth.shape[0] == 0 or depth.shape[1] == 0:
        raise PreprocessError("empty_crop", f"the crop has zero size: depth shape {depth.shape}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise PreprocessError("shape_mismatch", f"rgb must be (H, W, 3), got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise PreprocessError("bad_dtype", f"rgb must be uint8, got {rgb.dtype}")
    if rgb.shape[:2] != depth.shape or mask.shape != depth.shape:
        raise PreprocessError(
            "shape_mismatch",
            f"rgb {rgb.shape[:2]}, depth {depth.shape} and mask {mask.shape} must have the same height and width",
        )
    if depth.dtype not in DEPTH_DTYPES:
        raise PreprocessError(
            "bad_dtype",
            f"depth must be uint16 (with depth_scale_mm) or float32/float64, got {depth.dtype}; "
            "8-bit depth is refused because it is almost always an image read by mistake",
        )


def depth_to_metres(depth: np.ndarray, depth_scale_mm: float) -> np.ndarray:
    """Returns float64 depth in metres from raw depth and its scale (mm per unit).

    Raises PreprocessError for a non-positive scale or NaN / infinite / negative values; missing
    measurements must be encoded as 0.
    """
    if not np.isfinite(depth_scale_mm) or depth_scale_mm <= 0:
        raise PreprocessError("bad_depth_scale", f"depth_scale_mm must be > 0, got {depth_scale_mm}")
    depth_m = depth.astype(np.float64) * (depth_scale_mm / 1000.0)
    if depth.dtype != np.uint16:
        bad = ~np.isfinite(depth_m)
        if bad.any():
            raise PreprocessError(
                "invalid_depth",
                f"depth has {int(bad.sum())} NaN or infinite values; encode missing depth as 0",
            )
        if (depth_m < 0).any():
            raise PreprocessError("invalid_depth", f"depth has {int((depth_m < 0).sum())} negative values")
    return depth_m


def preprocess_crop(
    rgb: np.ndarray,
    depth: np.ndarray,
    depth_scale_mm: float,
    mask: np.ndarray,
    K: np.ndarray,
    diameter_m: float,
    n_points: int,
    crop_offset_xy: tuple[float, float] = (0.0, 0.0),
    seed: int = 0,
    min_valid_points: int = 32,
    outlier_radius_factor: float = 1.0,
) -> ObservedCloud:
    """Returns the network's observed inputs for one masked target in an RGB-D crop.

    Args:
        rgb: (H, W, 3) uint8 RGB crop.
        depth: (H, W) uint16 raw depth, or float32/float64; times depth_scale_mm gives mm.
        depth_scale_mm: millimetres per depth unit (BOP's depth_scale; 1000 for depth in metres).
        mask: (H, W) bool (or 0/non-0) mask of the target in the crop.
        K: (3, 3) intrinsics of the full image the crop came from.
        diameter_m: the object's diameter in metres; the normalisation scale.
        n_points: N, the number of points the network takes.
        crop_offset_xy: (x0, y0) of the crop's top-left pixel in the full image.
        seed: sampling seed; the same inputs and seed give the same output.
        min_valid_points: fewer valid pixels than this is an error.
        outlier_radius_factor: points farther than this times the diameter from the median
            point are dropped (background leaking through a loose mask).

    Raises:
        PreprocessError: with kind in {shape_mismatch, empty_crop, bad_dtype, bad_depth_scale,
            invalid_depth, invalid_intrinsics, empty_mask, too_few_points, bad_argument}.
    """
    rgb, depth, mask = np.asarray(rgb), np.asarray(depth), np.asarray(mask)
    _check_images(rgb, depth, mask)
    try:
        K = check_K(K)
    except ValueError as err:
        raise PreprocessError("invalid_intrinsics", str(err)) from err
    if not np.isfinite(diameter_m) or diameter_m <= 0:
        raise PreprocessError("bad_argument", f"diameter_m must be > 0, got {diameter_m}")
    if n_points < 1:
        raise PreprocessError("bad_argument", f"n_points must be >= 1, got {n_points}")
    mask = mask.astype(bool)
    n_mask = int(mask.sum())
    if n_mask == 0:
        raise PreprocessError("empty_mask", "the mask selects no pixel")

    depth_m = depth_to_metres(depth, depth_scale_mm)
    points, pixels_vu = backproject_depth(depth_m, K, mask, crop_offset_xy)
    warnings: list[PreprocessWarning] = []
    if len(points) >= min_valid_points:
        dist = np.linalg.norm(points - np.median(points, axis=0), axis=1)
        keep = dist <= outlier_radius_factor * diameter_m
        n_dropped = int((~keep).sum())
        if n_dropped > 0.1 * len(points):
            warnings.append(
                PreprocessWarning("depth_outliers", f"{n_dropped} of {len(points)} points dropped as depth outliers")
            )
        points, pixels_vu = points[keep], pixels_vu[keep]
    n_valid = len(points)
    if n_valid < min_valid_points:
        raise PreprocessError(
            "too_few_points",
            f"only {n_valid} masked pixels have valid depth ({n_mask} masked); at least {min_valid_points} are needed",
        )

    rng = np.random.default_rng(seed)
    if n_valid >= n_points:
        idx = rng.choice(n_valid, size=n_points, replace=False)
    else:
        warnings.append(PreprocessWarning("few_points", f"only {n_valid} valid points; {n_points - n_valid} resampled"))
        idx = np.concatenate([np.arange(n_valid), rng.choice(n_valid, n_points - n_valid)])
        rng.shuffle(idx)
    points, pixels_vu = points[idx], pixels_vu[idx]
    colors = rgb[pixels_vu[:, 0], pixels_vu[:, 1]].astype(np.float32) / 255.0
    centre_m = points.mean(axis=0)
    points_norm = ((points - centre_m) / diameter_m).astype(np.float32)
    return ObservedCloud(points_norm, colors, centre_m, float(diameter_m), n_valid, pixels_vu, tuple(warnings))


def normalise_model_points(points_obj_m: np.ndarray, diameter_m: float) -> np.ndarray:
    """Returns (N, 3) float32 model points in the network's units (object frame / diameter)."""
    return (np.asarray(points_obj_m, np.float64) / diameter_m).astype(np.float32)


def denormalise_translation(t_norm: np.ndarray, centre_m: np.ndarray, scale_m: float) -> np.ndarray:
    """Returns the camera-frame translation in metres from the network's normalised one."""
    return np.asarray(centre_m, np.float64) + scale_m * np.asarray(t_norm, np.float64)


def normalise_translation(t_m: np.ndarray, centre_m: np.ndarray, scale_m: float) -> np.ndarray:
    """Returns the network-unit translation of a camera-frame translation in metres."""
    return (np.asarray(t_m, np.float64) - centre_m) / scale_m
