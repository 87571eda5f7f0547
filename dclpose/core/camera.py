"""Pinhole camera geometry: intrinsics checks, crops, back-projection and projection.

Pixel centres sit at integer coordinates (OpenCV / BOP): pixel (u, v) = (column, row) covers
[u - 0.5, u + 0.5) and its ray passes through ((u - cx) / fx, (v - cy) / fy, 1).
"""

from __future__ import annotations

import numpy as np


def check_K(K: np.ndarray) -> np.ndarray:
    """Returns K as a float64 (3, 3) array after checking it is a finite pinhole matrix.

    Raises:
        ValueError: if K is not 3x3 (or 9 values), has non-finite entries, non-positive focal
            lengths, a skew, or a last row other than (0, 0, 1).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (9,):
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3 (or 9 values row-major), got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("K has NaN or infinite entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    # the last row as np.allclose(K[2], (0, 0, 1)) decides it (rtol 1e-5, atol 1e-8), without its cost
    last = K[2].tolist()
    if (
        K[1, 0] != 0
        or K[0, 1] != 0
        or not (abs(last[0]) <= 1e-8 and abs(last[1]) <= 1e-8 and abs(last[2] - 1.0) <= 1e-8 + 1e-5)
    ):
        raise ValueError(f"K must be [[fx,0,cx],[0,fy,cy],[0,0,1]], got {K.tolist()}")
    return K


def crop_K(K: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """Returns the intrinsics of a crop whose top-left pixel is (x0, y0) in the full image."""
    K_crop = check_K(K).copy()
    K_crop[0, 2] -= x0
    K_crop[1, 2] -= y0
    return K_crop


def backproject_pixels(u: np.ndarray, v: np.ndarray, z_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Returns (N, 3) camera-frame points in metres for pixel columns u, rows v and depths z_m."""
    K = check_K(K)
    x = (np.asarray(u, np.float64) - K[0, 2]) / K[0, 0] * z_m
    y = (np.asarray(v, np.float64) - K[1, 2]) / K[1, 1] * z_m
    return np.stack([x, y, np.asarray(z_m, np.float64)], axis=-1)


def backproject_depth(
    depth_m: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray | None = None,
    crop_offset_xy: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Returns (points_cam_m (N, 3), pixels_vu (N, 2) int) for the masked pixels with depth > 0.

    Args:
        depth_m: (H, W) depth in metres along the optical axis; 0 = no measurement.
        K: (3, 3) intrinsics of the FULL image.
        mask: optional (H, W) bool; pixels outside it are skipped.
        crop_offset_xy: (x0, y0) of the crop's top-left pixel in the full image.

    Returns:
        points in the camera frame (metres) and the (row, column) of each point in the crop.
    """
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth_m.shape}")
    valid = depth_m > 0
    if mask is not None:
        if mask.shape != depth_m.shape:
            raise ValueError(f"mask shape {mask.shape} != depth shape {depth_m.shape}")
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    K_crop = crop_K(K, *crop_offset_xy)
    points = backproject_pixels(u, v, depth_m[v, u].astype(np.float64), K_crop)
    return points, np.stack([v, u], axis=1)


def project_points(points_cam_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Returns (N, 2) pixel coordinates (u = column, v = row) of camera-frame points.

    Points at or behind the camera (z <= 0) project to NaN.
    """
    points_cam_m = np.asarray(points_cam_m, dtype=np.float64)
    if points_cam_m.ndim != 2 or points_cam_m.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {points_cam_m.shape}")
    K = check_K(K)
    z = points_cam_m[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (points_cam_m[:, :2] / z[:, None]) * K[[0, 1], [0, 1]] + K[:2, 2]
    uv[z <= 0] = np.nan
    return uv


def transform_points(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Returns (N, 3) points mapped by X' = R X + t."""
    return np.asarray(points) @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
