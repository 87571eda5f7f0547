"""Pose overlays: a posed model's outline, its 3D bounding box and axes drawn on an RGB image."""

from __future__ import annotations

import cv2
import numpy as np

from dclpose.core.camera import project_points, transform_points

GT_COLOR = (0, 220, 0)
EST_COLOR = (255, 60, 200)


def _to_int_pixels(uv: np.ndarray) -> np.ndarray:
    return np.round(np.nan_to_num(uv, nan=-1e4)).astype(np.int32)


def model_outline_mask(
    points_obj_m: np.ndarray, R: np.ndarray, t_m: np.ndarray, K: np.ndarray, shape: tuple[int, int], radius_px: int = 2
) -> np.ndarray:
    """Returns the (H, W) bool silhouette of densely sampled model points posed by (R, t)."""
    mask: np.ndarray = np.zeros(shape, np.uint8)
    uv = _to_int_pixels(project_points(transform_points(R, t_m, points_obj_m), K))
    ok = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < shape[1]) & (uv[:, 1] < shape[0])
    mask[uv[ok, 1], uv[ok, 0]] = 1
    if radius_px > 0:
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1,) * 2))
        mask = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (radius_px,) * 2))
    return mask.astype(bool)


def draw_pose(
    rgb: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t_m: np.ndarray,
    points_obj_m: np.ndarray,
    color: tuple[int, int, int] = GT_COLOR,
    axis_length_m: float | None = None,
    label: str | None = None,
    thickness: int = 2,
) -> np.ndarray:
    """Returns a copy of rgb with the posed model's outline, 3D box and xyz axes (red, green, blue)."""
    out = np.ascontiguousarray(rgb.copy())
    H, W = out.shape[:2]
    mask = model_outline_mask(points_obj_m, R, t_m, K, (H, W))
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, color, thickness, lineType=cv2.LINE_AA)

    lo, hi = points_obj_m.min(axis=0), points_obj_m.max(axis=0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = _to_int_pixels(project_points(transform_points(R, t_m, corners), K))
    for a, b in [(0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7)]:
        cv2.line(out, tuple(map(int, c[a])), tuple(map(int, c[b])), color, 1, lineType=cv2.LINE_AA)

    length = axis_length_m or 0.5 * float(np.max(hi - lo))
    axes = np.vstack([np.zeros(3), np.eye(3) * length])
    ax = _to_int_pixels(project_points(transform_points(R, t_m, axes), K))
    for k, axis_color in enumerate([(230, 30, 30), (30, 200, 30), (40, 80, 255)]):
        cv2.line(out, tuple(map(int, ax[0])), tuple(map(int, ax[k + 1])), axis_color, thickness, lineType=cv2.LINE_AA)
    if label:
        org = (int(np.clip(c[:, 0].min(), 0, W - 1)), int(np.clip(c[:, 1].min() - 4, 10, H - 1)))
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, lineType=cv2.LINE_AA)
    return out
