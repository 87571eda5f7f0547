"""Mesh geometry helpers: surface sampling with colours, farthest point sampling, diameter, bbox.

Units follow the input (metres inside the code). numpy only (the serving path onboards meshes
without scipy).
"""

from __future__ import annotations

import numpy as np

from .spatial import max_pairwise_distance

__all__ = ["sample_surface", "farthest_point_sample", "mesh_diameter", "bbox_extents",
           "triangle_areas"]


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) areas of the triangles."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _texture_lookup(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup; u to the right, v up (row = (1 - v) * (H - 1)). Returns (n, 3) in [0, 1]."""
    tex = np.asarray(texture)
    if tex.ndim == 2:
        tex = tex[:, :, None].repeat(3, axis=2)
    tex = tex[:, :, :3]
    scale = 255.0 if tex.dtype == np.uint8 else (65535.0 if tex.dtype == np.uint16 else 1.0)
    h, w = tex.shape[:2]
    u = np.clip(uv[:, 0], 0.0, 1.0)
    v = np.clip(uv[:, 1], 0.0, 1.0)
    x = u * (w - 1)
    y = (1.0 - v) * (h - 1)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    t = tex.astype(np.float64)
    top = t[y0, x0] * (1 - fx) + t[y0, x1] * fx
    bot = t[y1, x0] * (1 - fx) + t[y1, x1] * fx
    return (top * (1 - fy) + bot * fy) / scale


def sample_surface(mesh_vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator,
                   vertex_colors: np.ndarray | None = None, uv: np.ndarray | None = None,
                   texture: np.ndarray | None = None):
    """Samples ``n`` points uniformly (area-weighted) on a triangle mesh.

    Colours come from the texture at the interpolated uv when both ``uv`` and ``texture`` (HxWx3
    uint8 RGB) are given, else from barycentric interpolation of ``vertex_colors`` ((V, 3) uint8 or
    float in [0, 1]), else 0.5 grey.

    Returns ``(points (n, 3) float64, colors (n, 3) float32 in [0, 1])``; the same ``rng`` state
    gives the same samples.
    """
    v = np.asarray(mesh_vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape}, {f.shape}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    areas = triangle_areas(v, f) if len(f) else np.zeros(0)
    total = areas.sum()
    if not total > 0:
        raise ValueError("mesh has no faces with positive area")
    cdf = np.cumsum(areas) / total
    face_idx = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(f) - 1)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)        # (n, 3)
    tri = f[face_idx]                                                     # (n, 3)
    points = np.einsum("nk,nkd->nd", bary, v[tri])

    if uv is not None and texture is not None:
        uvi = np.einsum("nk,nkd->nd", bary, np.asarray(uv, np.float64)[tri])
        colors = _texture_lookup(texture, uvi)
    elif vertex_colors is not None:
        vc = np.asarray(vertex_colors)
        vc = vc[:, :3].astype(np.float64) / (255.0 if vc.dtype == np.uint8 else 1.0)
        colors = np.einsum("nk,nkd->nd", bary, vc[tri])
    else:
        colors = np.full((n, 3), 0.5)
    return points, np.clip(colors, 0.0, 1.0).astype(np.float32)


def farthest_point_sample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices (n,) int64 of a farthest point sampling of ``points`` (N, D), random start.

    O(n * N). ``n`` must not exceed N.
    """
    p = np.asarray(points, np.float64)
    m = len(p)
    if n > m:
        raise ValueError(f"cannot pick {n} points out of {m}")
    if n <= 0:
        return np.zeros(0, np.int64)
    idx = np.empty(n, np.int64)
    idx[0] = rng.integers(m)
    d2 = np.sum((p - p[idx[0]]) ** 2, axis=1)
    for i in range(1, n):
        idx[i] = int(np.argmax(d2))
        np.minimum(d2, np.sum((p - p[idx[i]]) ** 2, axis=1), out=d2)
    return idx


def mesh_diameter(vertices: np.ndarray) -> float:
    """The largest distance between two vertices (exact; :func:`posecore.spatial.max_pairwise_distance`).

    0.0 for fewer than two distinct vertices; ValueError for NaN or infinite vertices.
    """
    return max_pairwise_distance(np.asarray(vertices, np.float64).reshape(-1, 3))


def bbox_extents(vertices: np.ndarray):
    """Axis-aligned bounding box as ``(min (3,), size (3,))`` (BOP's min_x.. and size_x..)."""
    p = np.asarray(vertices, np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("no vertices")
    lo = p.min(axis=0)
    return lo, p.max(axis=0) - lo
