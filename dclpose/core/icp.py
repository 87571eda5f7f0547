"""Robust point-to-plane ICP after the network: refines (R, t) of one object against its model surface.

numpy only (the serving path has no scipy). Units are metres; poses map object -> camera,
``X_cam = R @ X_obj + t`` (``dclpose/core/__init__.py``).

The model side is built ONCE per object (:func:`build_icp_model` from the CAD mesh, or
:func:`build_icp_model_from_points` from a point sample such as the feature cache's points), in the
object frame, and never re-posed: every iteration moves the observed points into the object frame
with the current pose instead.

- Surface: an area-weighted dense sample of the mesh (the method of ``dclpose.core.mesh.sample_surface``,
  re-done here because the normals need each sample's face), thinned to about ``n_points`` evenly
  spread points (8000 by default: ~2 mm apart on the demo's 12-20 cm objects) by keeping one sample
  per cell of a spacing grid; each point carries its face's unit normal, turned outwards when the
  mesh's signed volume says its winding is inward.
- Nearest lookup: a voxel grid (80 cells along the longest side) over the model's bounding box plus
  a margin of 0.1 x diameter stores, for every cell, the index of the model point nearest to the
  cell's centre: exact for the cells next to a model point (each point seeds the 3x3x3 block around
  its cell), propagated to the others by forward and backward sweeps along each axis and one pass
  over the 26 neighbours (a vector distance transform). A query takes its cell's point and that
  point's ``k`` nearest model points (a table built once) and keeps the nearest of them, so a lookup
  is O(N * k) and agrees with the brute-force nearest neighbour to within a voxel (tested; exact
  for 95-98 % of the points near the surface). Points outside the grid use the nearest boundary
  cell: they are beyond ``max_trim`` of the surface and get no weight anyway.
- Fit: Gauss-Newton on the point-to-plane residual ``n . (y - p)`` with a small Levenberg damping,
  the rotation about the object's origin in units of length (times the points' RMS radius). The
  normal equations are solved in their eigenbasis and directions weaker than ``null_ratio`` x the
  strongest get no update: the ones the surface leaves (nearly) unconstrained, e.g. the in-plane
  motion of one flat face, the translation along the edge of two, the rotation about a
  continuous-symmetry axis. Continuous symmetry therefore needs no special case, only the BOP
  convention that its axis passes through the model's origin: a can or a torus keeps the network's
  angle about its axis (tested on a noisy cylinder: it moves < 0.05 deg) instead of drifting with
  the noise. Discrete symmetries need nothing either: nearest-point matching converges to the
  nearest of the equivalent poses, which is as valid as any other.
- Robustness: each pair's distance to the model is the distance to its surfel (a disc of half the
  spacing about the model point, in its tangent plane); pairs beyond ``trim_k`` times the median of
  those distances get weight zero and the others a Tukey biweight, so background points bled in
  through a loose mask are dropped. The trim distance starts at ``max_trim`` (0.1 x diameter) and
  shrinks by at most half per iteration, so the first steps see every plausible pair (a small face
  a few mm off is not trimmed away before it could pull the pose). Pairs whose model normal faces
  away from the camera (by more than ``facing_cos``) are dropped too, where the model's normals are
  oriented: a point the camera sees cannot lie on a back face. The weights are continuous in the
  inputs (no hard jumps between two nearly equal inputs).
- Guard rails (:func:`refine_pose` then returns the input pose with ``applied=False`` and a
  ``reason``): invalid input, fewer than ``min_points`` observed points, an inlier fraction below
  ``min_inlier_fraction``, a move over ``max_move_fraction`` x diameter or ``max_rotation_deg``, a
  median surface distance (``residual_*_mm``) that got worse, or one still over
  ``max_residual_fraction`` x diameter (at least ``max_residual_m``) after the refinement: no fit.

- Many starts at once (:func:`refine_poses`, the rotation search's): the K poses share every numpy
  call, as (3, K, N) arrays, and a pose leaves the batch when it stops; each result equals what
  :func:`refine_pose` gives from its start alone (to rounding; tested). ``refine_pose`` is the
  batch of one.

Cost (bench/icp_bench.py, one core, measured on a shared 2-core machine): 1.8 ms CPU per object for
512 observed points (the demo network's N), 2.4 ms for 1000, 3.2 ms for 1500, 10 iterations at
most (7 on average with the stopping thresholds of then, 5-6.5 since they were loosened to 0.1 mm /
0.06 deg); a model takes 0.15-0.3 s CPU to build and 1-2.3 MB. At 512 points the loop is bound by
numpy's per-call cost, not by arithmetic, so the hot loop counts calls: one gather for the three
coordinates of the candidates, one for points and normals, no reduction over an axis of 3 (2.79 ->
2.35 ms CPU per object on the AVX2-only EPYC, 2026-12-24, results equal to the last bit).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .mesh import triangle_areas

__all__ = [
    "IcpModel",
    "IcpParams",
    "IcpResult",
    "build_icp_model",
    "build_icp_model_from_points",
    "refine_pose",
    "refine_poses",
    "REASONS",
]

#: reason codes of a result that was not applied (``IcpResult.reason``)
REASONS = (
    "invalid_input",
    "too_few_points",
    "few_inliers",
    "moved_too_far",
    "rotated_too_far",
    "residual_worse",
    "poor_fit",
)

_DIAG = np.arange(3)
_ALL = slice(None)  # every active pose (refine_poses)
_SEED_RADIUS = 1  # cells: every model point seeds the exact nearest of the (2r+1)^3 block around it
_CLEANUP_PASSES = 1
_CLEANUP_OFFSETS = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)]


@dataclass(frozen=True)
class IcpParams:
    """Settings of :func:`refine_pose` (lengths as fractions of the diameter or in metres)."""

    # 6 was measured on 2026-12-24: 13-20 % fewer updates, the demo splits within 0.1 point, but a
    # fine-tuned model lost a target (docs/BENCHMARKS.md 0.14): 10 stays
    max_iterations: int = 10
    trim_k: float = 4.0  # zero weight beyond trim_k x the median surface distance
    min_trim_m: float = 1e-3  # ... but never below this (or 1 % of the diameter, the larger)
    max_trim_fraction: float = 0.1  # ... and never above this x diameter
    facing_cos: float = 0.3  # drop pairs whose (oriented) model normal faces away more than this
    damping: float = 1e-3  # Levenberg damping, relative to the largest eigenvalue of the normal equations
    null_ratio: float = 1e-3  # directions weaker than this x the strongest are not updated
    min_points: int = 16
    min_inlier_fraction: float = 0.3
    max_move_fraction: float = 0.15  # of the diameter
    max_rotation_deg: float = 20.0
    worse_tolerance_m: float = 5e-5  # the residual may grow by this much (float noise) before it counts
    max_residual_fraction: float = 0.03  # a refined median surface distance above this x diameter ...
    max_residual_m: float = 2e-3  # ... (and above this) is no fit: the input pose is kept
    # stop when an update moves the points' centroid less than this and rotates less than that: 0.1 mm
    # and 0.06 deg, far below what any metric resolves. 10x tighter (until 2026-12-15) cost a third more
    # iterations for the same ADD(-S) on every demo split (docs/BENCHMARKS.md 0.8)
    stop_translation_m: float = 1e-4
    stop_rotation_rad: float = 1e-3


@dataclass(frozen=True)
class IcpResult:
    """The refined pose (or the input one, when ``applied`` is False) and what happened.

    Attributes:
        R: (3, 3) float64 rotation object -> camera; t: (3,) float64 translation, metres.
        iterations: Gauss-Newton updates made.
        moved_mm: |t_out - t_in| in mm; moved_deg: the angle of R_out R_in^T (0 when not applied).
        inlier_fraction: observed points with a non-zero weight at the refined pose.
        residual_before_mm / residual_after_mm: median distance of the observed points to the model
            surface (their surfels) at the input / refined pose, mm.
        applied: whether (R, t) is the refined pose; reason: None, or why not (one of REASONS).
        converged: the last update was below the stopping thresholds.
        seconds: wall time of the call.
    """

    R: np.ndarray
    t: np.ndarray
    iterations: int
    moved_mm: float
    moved_deg: float
    inlier_fraction: float
    residual_before_mm: float
    residual_after_mm: float
    applied: bool
    reason: str | None
    converged: bool = False
    seconds: float = 0.0

    def summary(self) -> dict:
        """Returns the JSON-able fields the service reports (rounded)."""
        return {
            "applied": bool(self.applied),
            "reason": self.reason,
            "iterations": int(self.iterations),
            "moved_mm": round(float(self.moved_mm), 4),
            "moved_deg": round(float(self.moved_deg), 4),
            "inlier_fraction": _round_or_none(self.inlier_fraction),
            "residual_before_mm": _round_or_none(self.residual_before_mm),
            "residual_after_mm": _round_or_none(self.residual_after_mm),
        }


def _round_or_none(x: float) -> float | None:
    return round(float(x), 4) if np.isfinite(x) else None


@dataclass(frozen=True, eq=False)
class IcpModel:
    """One object's model surface and nearest-point lookup, object frame, metres.

    Attributes:
        points: (M, 3) float64 surface points; normals: (M, 3) float64 unit normals.
        neighbours: (M, K) int32, each point's K nearest model points (itself first).
        grid: (nx, ny, nz) int32, the model point nearest to each cell's centre.
        origin: (3,) the grid's lower corner; voxel: the cell size, metres.
        diameter_m: the object's diameter; spacing_m: the points' median nearest-neighbour distance.
        oriented: the normals point outwards (the back-face test is used only then).
        source: "mesh" or "points"; build_s: seconds the build took.
    """

    points: np.ndarray
    normals: np.ndarray
    neighbours: np.ndarray
    grid: np.ndarray
    origin: np.ndarray
    voxel: float
    diameter_m: float
    spacing_m: float
    oriented: bool
    source: str
    build_s: float = 0.0
    # Derived in __post_init__: the flat grid, 1 / voxel and the transposed points / normals.
    _flat: np.ndarray = field(init=False, repr=False)
    _inv_voxel: float = field(init=False, repr=False)
    _PT: np.ndarray = field(init=False, repr=False)  # (3, M) for the hot loop
    _NT: np.ndarray = field(init=False, repr=False)
    _PNT: np.ndarray = field(init=False, repr=False)  # (6, M): points over normals, one take for both
    _PT32: np.ndarray = field(init=False, repr=False)  # (3, M) float32, for ranking the candidates

    def __post_init__(self):
        g = self.grid
        object.__setattr__(self, "_flat", np.ascontiguousarray(g).reshape(-1))
        object.__setattr__(self, "_inv_voxel", 1.0 / float(self.voxel))
        pn = np.ascontiguousarray(np.concatenate([self.points.T, self.normals.T]))
        object.__setattr__(self, "_PNT", pn)
        object.__setattr__(self, "_PT", pn[:3])  # views of one (6, M) array
        object.__setattr__(self, "_NT", pn[3:])
        object.__setattr__(self, "_PT32", pn[:3].astype(np.float32))

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + self.normals.nbytes + self.neighbours.nbytes + self.grid.nbytes)

    def cell_nearest(self, query: np.ndarray) -> np.ndarray:
        """(N,) int: the grid's stored point for each query's cell (no refinement)."""
        return self._cells(np.asarray(query, np.float64).T)

    def nearest(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Returns (index (N,) int, squared distance (N,) float64) of each query's nearest model point.

        The cell's point and its K nearest model points are compared: exact in practice near the
        surface, within a fraction of the voxel elsewhere (``tests/test_icp.py``).
        """
        qT = np.ascontiguousarray(np.asarray(query, np.float64).T)
        idx = self._nearest_T(qT)
        d = self._PT.take(idx, axis=1) - qT
        return idx, np.einsum("ij,ij->j", d, d)

    def _cells(self, qT: np.ndarray) -> np.ndarray:
        g = ((qT - self.origin[:, None]) * self._inv_voxel).astype(np.intp)
        # truncation rounds (-1, 0) up to 0, where the clip would put it anyway
        return self._flat.take(np.ravel_multi_index(g, self.grid.shape, mode="clip"))

    def _nearest_T(self, qT: np.ndarray) -> np.ndarray:
        """The nearest model point's index (N,) of (3, N) queries; the candidates are ranked in
        float32 (half the traffic): the caller measures the winner in float64."""
        cand = self.neighbours.take(self._cells(qT), axis=0)  # (N, K)
        d = self._PT32.take(cand, axis=1)  # (3, N, K): one gather for the three coordinates
        d -= qT.astype(np.float32)[:, :, None]
        d *= d
        d2 = d[0] + d[1]  # (a summed over the axis of 3 costs 10x more in numpy)
        d2 += d[2]
        # the row-wise argmin picked out of the flat candidates (take_along_axis costs more in Python)
        n, k = cand.shape
        return cand.take(d2.argmin(axis=1) + np.arange(0, n * k, k))


# ----------------------------------------------------------------------------- building
def _face_normals(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, bool]:
    """Unit face normals, turned outwards when the signed volume says so; (normals, oriented)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(b - a, c - a)
    norm = np.linalg.norm(cr, axis=1, keepdims=True)
    n = cr / np.maximum(norm, 1e-300)
    signed_volume = float(np.einsum("ij,ij->", a, np.cross(b, c))) / 6.0
    lo, hi = v.min(axis=0), v.max(axis=0)
    box = float(np.prod(np.maximum(hi - lo, 1e-12)))
    oriented = abs(signed_volume) > 0.05 * box  # a closed, consistently wound mesh
    if signed_volume < 0:
        n = -n
    return n, oriented


def _sample_with_normals(v, f, n_points: int, seed: int):
    """Evenly spread surface points (about n_points) with their faces' normals."""
    areas = triangle_areas(v, f)
    total = float(areas.sum())
    if not total > 0:
        raise ValueError("the mesh has no faces with positive area")
    normals_f, oriented = _face_normals(v, f)
    rng = np.random.default_rng(seed)
    n_dense = 8 * n_points
    cdf = np.cumsum(areas) / total
    face = np.minimum(np.searchsorted(cdf, rng.random(n_dense), side="right"), len(f) - 1)
    r1, r2 = np.sqrt(rng.random(n_dense)), rng.random(n_dense)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", bary, v[f[face]])
    # one sample per cell of a spacing grid: even coverage (about one cell per s^2 of surface)
    s = np.sqrt(total / n_points)
    keep = _one_per_cell(pts, s)
    return pts[keep], normals_f[face[keep]], oriented, s


def _one_per_cell(pts: np.ndarray, cell: float) -> np.ndarray:
    """Indices of the first point in each occupied cell, in input order."""
    k = np.floor((pts - pts.min(axis=0)) / cell).astype(np.int64)
    dims = k.max(axis=0) + 1
    key = (k[:, 0] * dims[1] + k[:, 1]) * dims[2] + k[:, 2]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def _knn(points: np.ndarray, k: int, cell: float | None = None, reach: int = 1) -> np.ndarray:
    """(M, k) int32 indices of each point's k nearest points (itself first).

    Brute force in chunks for small sets; with ``cell`` (the points' sampling cell, about one point
    per cell) a spatial hash: each point is compared with the points of the (2 reach + 1)^3 hash cells
    around it (exact whenever its k nearest lie within reach cells, which even sampling makes the rule).
    """
    p = np.asarray(points, np.float64)
    m = len(p)
    k = min(k, m)
    if cell is None or m <= 2048:
        return _knn_brute(p, k)
    q = np.floor((p - p.min(axis=0)) / cell).astype(np.int64) + reach  # free layers of cells around
    dims = q.max(axis=0) + reach + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    order = np.argsort(key, kind="stable")
    uk, start, count = np.unique(key[order], return_index=True, return_counts=True)
    width = int(count.max())
    r = range(-reach, reach + 1)
    offs = np.array([(i * dims[1] + j) * dims[2] + kk for i in r for j in r for kk in r])
    nk = key[:, None] + offs[None, :]  # (M, (2 reach + 1)^3)
    pos = np.minimum(np.searchsorted(uk, nk), len(uk) - 1)
    hit = uk[pos] == nk
    st = np.where(hit, start[pos], 0)
    ct = np.where(hit, count[pos], 0)
    slot = np.arange(width)
    valid = slot[None, None, :] < ct[:, :, None]  # (M, cells, width)
    cand = order[np.where(valid, st[:, :, None] + slot[None, None, :], 0)].reshape(m, -1)
    d = p[cand] - p[:, None, :]
    d2 = np.einsum("mcd,mcd->mc", d, d)
    d2[~valid.reshape(m, -1)] = np.inf
    d2[cand == np.arange(m)[:, None]] = -1.0  # itself first
    kk = min(k, d2.shape[1])
    part = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
    part = np.take_along_axis(part, np.argsort(np.take_along_axis(d2, part, axis=1), axis=1), axis=1)
    out = np.take_along_axis(cand, part, axis=1).astype(np.int32)
    bad = ~np.isfinite(np.take_along_axis(d2, part, axis=1))  # fewer than k points around: pad
    out[bad] = np.broadcast_to(out[:, :1], out.shape)[bad]
    return out


def _knn_brute(p: np.ndarray, k: int, chunk: int = 1024) -> np.ndarray:
    m = len(p)
    sq = (p * p).sum(1)
    out = np.empty((m, k), np.int32)
    for s in range(0, m, chunk):
        d2 = sq[s : s + chunk, None] + sq[None, :] - 2.0 * (p[s : s + chunk] @ p.T)
        rows = np.arange(len(d2))
        d2[rows, s + rows] = -1.0  # itself first
        part = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < m else np.tile(np.arange(m), (len(d2), 1))
        order = np.argsort(np.take_along_axis(d2, part, axis=1), axis=1)
        out[s : s + chunk] = np.take_along_axis(part, order, axis=1)
    return out


def _nearest_grid(points: np.ndarray, origin: np.ndarray, voxel: float, shape) -> np.ndarray:
    """(nx, ny, nz) int32: the index of the point nearest to each cell centre (see the module doc)."""
    nx, ny, nz = shape
    m = len(points)
    P = np.vstack([points, np.full((1, 3), 1e6)]).astype(np.float64)  # index m: "none yet", far away
    # exact seeds: every point offers itself to the (2r+1)^3 block of cells around its own
    home = np.floor((points - origin) / voxel).astype(np.int64)
    delta = points - (origin + (home + 0.5) * voxel)  # the point from its home cell's centre
    strides = np.array([ny * nz, nz, 1], np.int64)
    dims = np.array(shape, np.int64)
    r = range(-_SEED_RADIUS, _SEED_RADIUS + 1)
    flats, d2s, owners = [], [], []
    owner_all = np.arange(m)
    for o in [(i, j, k) for i in r for j in r for k in r]:
        cell = home + o
        ok = ((cell >= 0) & (cell < dims)).all(axis=1)
        d = np.asarray(o, np.float64) * voxel - delta[ok]  # cell centre - point
        d2s.append(np.einsum("ij,ij->i", d, d))
        flats.append(cell[ok] @ strides)
        owners.append(owner_all[ok])
    flat, d2, owner = np.concatenate(flats), np.concatenate(d2s), np.concatenate(owners)
    best = np.full(nx * ny * nz, np.inf)
    np.minimum.at(best, flat, d2)
    win = d2 == best[flat]
    grid = np.full(nx * ny * nz, m, np.int64)
    grid[flat[win]] = owner[win]
    grid = grid.reshape(shape)
    # propagation, in float32 with the cell centres as broadcast axes (no (nx, ny, nz, 3) arrays)
    grid = grid.astype(np.int32)
    Px, Py, Pz = (np.ascontiguousarray(P[:, i], np.float32) for i in range(3))
    C = [
        (origin[a] + (np.arange(shape[a]) + 0.5) * voxel)
        .astype(np.float32)
        .reshape([-1 if k == a else 1 for k in range(3)])
        for a in range(3)
    ]

    def dist2(cx, cy, cz, idx):
        d = cx - Px.take(idx)
        out = d * d
        d = cy - Py.take(idx)
        out += d * d
        d = cz - Pz.take(idx)
        out += d * d
        return out

    best = dist2(C[0], C[1], C[2], grid)

    def update(dst, cand):
        dc = dist2(C[0][dst[0]], C[1][:, dst[1]], C[2][:, :, dst[2]], cand)
        better = dc < best[dst]
        grid[dst][better] = cand[better]
        best[dst][better] = dc[better]

    # forward and backward sweeps along each axis: each cell tries its predecessor's point
    for axis in range(3):
        n = shape[axis]
        for i, j in [(i, i - 1) for i in range(1, n)] + [(i, i + 1) for i in range(n - 2, -1, -1)]:
            dst = tuple(slice(i, i + 1) if k == axis else slice(None) for k in range(3))
            src = tuple(slice(j, j + 1) if k == axis else slice(None) for k in range(3))
            update(dst, grid[src])
    # clean-up: every cell also tries its 26 neighbours' points (fixes most of what the sweeps miss)
    for _ in range(_CLEANUP_PASSES):
        for off in _CLEANUP_OFFSETS:
            dst = tuple(slice(max(o, 0), s + min(o, 0)) for o, s in zip(off, shape))
            src = tuple(slice(max(-o, 0), s + min(-o, 0)) for o, s in zip(off, shape))
            update(dst, grid[src])
    grid[grid == m] = 0  # cannot happen with a point in the grid (every cell gets one); a guard
    return grid


def _assemble(
    points,
    normals,
    diameter_m: float,
    oriented: bool,
    source: str,
    t0: float,
    grid_cells: int,
    margin_fraction: float,
    k_neighbours: int,
    knn_cell: float | None = None,
) -> IcpModel:
    points = np.ascontiguousarray(points, np.float64)
    normals = np.ascontiguousarray(normals, np.float64)
    if len(points) < 4:
        raise ValueError(f"an ICP model needs at least 4 points, got {len(points)}")
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise ValueError("the model points or normals are not finite")
    d = float(diameter_m)
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"diameter_m must be > 0, got {diameter_m}")
    neighbours = _knn(points, k_neighbours, knn_cell)
    nn = points[neighbours[:, min(1, neighbours.shape[1] - 1)]] - points
    spacing = float(np.median(np.linalg.norm(nn, axis=1)))
    margin = max(margin_fraction * d, 2.0 * spacing)
    lo = points.min(axis=0) - margin
    ext = points.max(axis=0) + margin - lo
    voxel = float(ext.max()) / grid_cells
    shape = tuple(int(x) for x in np.maximum(np.ceil(ext / voxel).astype(int), 1))
    grid = _nearest_grid(points, lo, voxel, shape)
    return IcpModel(
        points=points,
        normals=normals,
        neighbours=neighbours,
        grid=grid,
        origin=lo,
        voxel=voxel,
        diameter_m=d,
        spacing_m=spacing,
        oriented=bool(oriented),
        source=source,
        build_s=time.perf_counter() - t0,
    )


def build_icp_model(
    vertices_m,
    faces,
    diameter_m: float,
    n_points: int = 8000,
    seed: int = 0,
    grid_cells: int = 80,
    margin_fraction: float = 0.1,
    k_neighbours: int = 8,
) -> IcpModel:
    """Returns the ICP model of a triangle mesh (vertices in metres, object frame).

    Args:
        vertices_m: (V, 3) vertices, metres; faces: (F, 3) vertex indices.
        diameter_m: the object's diameter (thresholds and guard rails scale with it).
        n_points: about how many surface points to keep (evenly spread).
        seed: the sampling seed (the same mesh and seed give the same model).
        grid_cells: cells along the longest side of the padded bounding box.
        margin_fraction: the grid's margin around the bounding box, x diameter.
        k_neighbours: model points compared per query (its cell's point and that one's neighbours).
    """
    t0 = time.perf_counter()
    v = np.asarray(vertices_m, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape}, {f.shape}")
    pts, nrm, oriented, cell = _sample_with_normals(v, f, int(n_points), seed)
    return _assemble(
        pts, nrm, diameter_m, oriented, "mesh", t0, grid_cells, margin_fraction, k_neighbours, knn_cell=1.5 * cell
    )


def build_icp_model_from_points(
    points_m, diameter_m: float, normals=None, grid_cells: int = 80, margin_fraction: float = 0.1, k_neighbours: int = 8
) -> IcpModel:
    """Returns the ICP model of surface points alone (e.g. the feature cache's N_Y points).

    Normals, when not given, come from the plane of each point's k nearest neighbours (PCA); they
    are not oriented, so the back-face test is off for such a model.
    """
    t0 = time.perf_counter()
    p = np.asarray(points_m, np.float64).reshape(-1, 3)
    if normals is None:
        nb = _knn(p, max(k_neighbours, 6))
        q = p[nb] - p[nb].mean(axis=1, keepdims=True)
        cov = np.einsum("mki,mkj->mij", q, q)
        _, vecs = np.linalg.eigh(cov)
        normals = vecs[:, :, 0]
        oriented = False
    else:
        normals = np.asarray(normals, np.float64).reshape(-1, 3)
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        oriented = True
    return _assemble(p, normals, diameter_m, oriented, "points", t0, grid_cells, margin_fraction, k_neighbours)


# ----------------------------------------------------------------------------- fitting
def _rodrigues(w: np.ndarray) -> np.ndarray:
    """(K, 3) rotation vectors -> (K, 3, 3) rotation matrices."""
    if len(w) == 1:  # the served ICP's case: scalars are cheaper than the stacked arithmetic below
        th1 = math.sqrt(float(w[0] @ w[0]))
        if th1 < 1e-12:
            return np.eye(3)[None]
        kx, ky, kz = w[0] / th1
        Kx = np.array([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])
        return (np.eye(3) + math.sin(th1) * Kx + (1.0 - math.cos(th1)) * (Kx @ Kx))[None]
    th = np.sqrt((w * w).sum(axis=1))
    small = th < 1e-12
    k = w / np.where(small, 1.0, th)[:, None]
    s, c1 = np.sin(th), 1.0 - np.cos(th)
    # R = I + sin(th) [k]x + (1 - cos(th)) [k]x^2, with [k]x^2 = k k^T - I
    out = (c1[:, None, None] * k[:, :, None]) * k[:, None, :]
    sk = s[:, None] * k
    out[:, 0, 1] -= sk[:, 2]
    out[:, 0, 2] += sk[:, 1]
    out[:, 1, 2] -= sk[:, 0]
    out[:, 1, 0] += sk[:, 2]
    out[:, 2, 0] -= sk[:, 1]
    out[:, 2, 1] += sk[:, 0]
    out[:, _DIAG, _DIAG] += (1.0 - c1)[:, None]
    if small.any():
        out[small] = np.eye(3)
    return out


def _row_medians(a: np.ndarray) -> np.ndarray:
    """``np.median(a, axis=1)`` of a (K, N) array, equal to the last bit, for a quarter of its Python
    overhead (it runs twice per ICP call)."""
    m = a.shape[1] // 2
    if a.shape[1] % 2:
        return np.partition(a, m, axis=1)[:, m]
    q = np.partition(a, (m - 1, m), axis=1)
    return (q[:, m - 1] + q[:, m]) * 0.5


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """(K,) angles between (K, 3, 3) rotations, degrees."""
    c = (np.einsum("kij,kij->k", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


class _Pairs:
    """Correspondences of the observed points at K poses, with their weights.

    Arrays are (3, K, N) (coordinates first, so the K x N queries are one (3, K*N) lookup) or
    (K, N); ``c`` (K,) is each pose's trim distance.
    """

    __slots__ = ("y", "n", "r", "surf", "w", "c")

    def __init__(
        self,
        model: IcpModel,
        xT: np.ndarray,
        inv_range: np.ndarray | None,
        R: np.ndarray,
        t: np.ndarray,
        params: IcpParams,
        half_spacing: float,
        trims: tuple[float, float],
        c_prev: np.ndarray,
    ):
        K, N = len(R), xT.shape[1]
        # R^T x for every pose in one product: row (i, k) of the (3K, 3) left factor is R_k[:, i]
        xr = (R.transpose(2, 0, 1).reshape(3 * K, 3) @ xT).reshape(3, K, N)
        y = xr - np.einsum("kj,kji->ik", t, R)[:, :, None]  # object frame: R^T (x - t)
        pn = model._PNT.take(model._nearest_T(y.reshape(3, K * N)), axis=1).reshape(6, K, N)
        n = pn[3:]  # the nearest model points' normals (and pn[:3] the points)
        yp = y - pn[:3]
        r = np.einsum("ikn,ikn->kn", yp, n)  # point-to-plane
        rr = r * r
        tang = np.einsum("ikn,ikn->kn", yp, yp)
        tang -= rr
        np.maximum(tang, 0.0, out=tang)
        np.sqrt(tang, out=tang)
        tang -= half_spacing
        np.maximum(tang, 0.0, out=tang)
        tang *= tang
        tang += rr
        surf = np.sqrt(tang, out=tang)  # distance to the surfel
        m = N // 2
        # the trim distance: trim_k x the median, shrinking from the widest (max_trim) by at most half per
        # iteration, so the first steps see every plausible pair (a small face a few mm off included)
        med = np.partition(surf, m, axis=1)[:, m]
        c = np.minimum(np.maximum(np.maximum(params.trim_k * med, 0.5 * c_prev), trims[0]), trims[1])
        w = surf * (1.0 / c)[:, None]
        w *= w
        np.subtract(1.0, w, out=w)
        np.maximum(w, 0.0, out=w)
        w *= w  # Tukey biweight, zero beyond c
        if inv_range is not None:
            # the camera ray of each point in the object frame is R^T x: a seen point lies on a front face;
            # the factor is 1 up to facing_cos and 0 from facing_cos + 0.2 (np.clip costs more in Python)
            f = np.einsum("ikn,ikn->kn", n, xr)
            f *= inv_range
            np.subtract(params.facing_cos + 0.2, f, out=f)
            f *= 5.0
            np.maximum(f, 0.0, out=f)
            np.minimum(f, 1.0, out=f)
            w *= f
        self.y, self.n, self.r, self.surf, self.w, self.c = y, n, r, surf, w, c

    def subset(self, keep: np.ndarray) -> _Pairs:
        """The pairs of the poses ``keep`` (indices or a mask over K)."""
        out = object.__new__(_Pairs)
        out.y, out.n = self.y[:, keep], self.n[:, keep]
        out.r, out.surf, out.w, out.c = self.r[keep], self.surf[keep], self.w[keep], self.c[keep]
        return out


def _step(
    pairs: _Pairs, lever: np.ndarray, damping: float, null_ratio: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One damped Gauss-Newton update per pose of the object-frame points, y' = dR y + dt.

    Returns (ok (K,) bool: a pair has a weight and the equations a scale, dR (K, 3, 3), dt (K, 3),
    how far the weighted centroid moved (K,)); where ``ok`` is False the update is the identity.

    The normal equations are solved in their eigenbasis: directions with an eigenvalue below
    ``null_ratio`` x the largest are ones the surface does not pin down (the in-plane motion of a
    plane, the rotation about a continuous-symmetry axis, or nearly so: a faceted can) and get no
    update at all, so noise cannot make them drift; the others get a Levenberg-damped step. The
    rotation is about the object's origin (where BOP puts symmetry axes), so a symmetry rotation is
    one such direction on its own rather than a mix of rotation and translation.
    """
    w = pairs.w
    ws = w.sum(axis=1)
    y, n = pairs.y, pairs.n
    K, N = w.shape
    a = y * (1.0 / lever)[:, None]
    A = np.empty((K, 7, N))  # the 6 Jacobian rows and the residual: one product gives H and A r
    np.multiply(a[1], n[2], out=A[:, 0])  # y x n, in units of length
    A[:, 0] -= a[2] * n[1]
    np.multiply(a[2], n[0], out=A[:, 1])
    A[:, 1] -= a[0] * n[2]
    np.multiply(a[0], n[1], out=A[:, 2])
    A[:, 2] -= a[1] * n[0]
    A[:, 3:6] = n.transpose(1, 0, 2)
    A[:, 6] = pairs.r
    Aw = A[:, :6] * w[:, None, :]
    HB = Aw @ A.transpose(0, 2, 1)  # (K, 6, 7): H = A W A^T and A W r
    vals, vecs = np.linalg.eigh(HB[:, :, :6])
    top = vals[:, -1]
    ok = (ws > 0) & (top > 0)
    # the directions the surface constrains get a damped step, the others none
    keep = vals > null_ratio * top[:, None]
    inv = np.divide(1.0, vals + damping * top[:, None], out=np.zeros_like(vals), where=keep)
    g = (HB[:, None, :, 6] @ vecs)[:, 0]  # the gradient in the eigenbasis
    x = -(vecs @ (g * inv)[:, :, None])[:, :, 0]
    if not ok.all():
        x[~ok] = 0.0
        ws = np.where(ok, ws, 1.0)
    dR = _rodrigues(x[:, :3] / lever[:, None])
    ybar = np.einsum("ikn,kn->ki", y, w) / ws[:, None]
    dm = (dR @ ybar[:, :, None])[:, :, 0] + x[:, 3:] - ybar
    return ok, dR, x[:, 3:], np.sqrt(np.einsum("ki,ki->k", dm, dm))


def refine_pose(model: IcpModel, points_cam_m, R, t_m, params: IcpParams = IcpParams()) -> IcpResult:
    """Returns the ICP-refined pose of observed camera-frame points (metres) from an initial (R, t).

    The input pose comes back unchanged, with ``applied=False`` and a ``reason``, when the guard
    rails say the refinement cannot be trusted (see the module docstring).
    """
    R = np.asarray(R, np.float64).reshape(1, 3, 3)
    t = np.asarray(t_m, np.float64).reshape(1, 3)
    return refine_poses(model, points_cam_m, R, t, params)[0]


def refine_poses(model: IcpModel, points_cam_m, R, t_m, params: IcpParams = IcpParams()) -> list[IcpResult]:
    """Returns :func:`refine_pose` of the same observed points from each of K initial poses at once.

    ``R`` (K, 3, 3), ``t_m`` (K, 3). Each result is what ``refine_pose`` gives for its pose (the
    same arithmetic, vectorised over the poses: equal to rounding, tested); the poses still
    iterating share every numpy call, so K poses cost far less than K calls. ``seconds`` of each
    result is the wall time of the whole call.
    """
    t_start = time.perf_counter()
    R0 = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t0 = np.asarray(t_m, np.float64).reshape(-1, 3)
    if len(R0) != len(t0):
        raise ValueError(f"{len(R0)} rotations for {len(t0)} translations")
    x = np.asarray(points_cam_m, np.float64).reshape(-1, 3)
    K = len(R0)
    nan = np.full(K, np.nan)
    before, after, inliers = nan.copy(), nan.copy(), nan.copy()
    iterations = np.zeros(K, np.int64)
    converged = np.zeros(K, bool)
    reasons: list[str | None] = [None] * K

    pose_ok = (
        np.isfinite(R0).all(axis=(1, 2))
        & np.isfinite(t0).all(axis=1)
        & (np.abs(np.linalg.det(R0) - 1.0) <= 1e-3 if K else np.zeros(0, bool))
    )
    if not np.isfinite(x).all():
        pose_ok[:] = False
    for i in np.flatnonzero(~pose_ok):
        reasons[i] = "invalid_input"
    live = np.flatnonzero(pose_ok)
    if len(live) and len(x) < params.min_points:
        for i in live:
            reasons[i] = "too_few_points"
        live = live[:0]
    Rc, tc = R0.copy(), t0.copy()
    if len(live):
        d = model.diameter_m
        trims = (max(params.min_trim_m, 0.01 * d), max(params.max_trim_fraction * d, params.min_trim_m))
        h = 0.5 * model.spacing_m
        # rotations are scaled by the points' RMS distance from the object's origin (at the input pose)
        xo = np.einsum("nj,kji->kni", x, R0[live]) - np.einsum("kj,kji->ki", t0[live], R0[live])[:, None]
        lever = np.zeros(K)
        lever[live] = np.maximum(np.sqrt(np.einsum("kni,kni->kn", xo, xo).mean(axis=1)), 1e-3)
        xT = np.ascontiguousarray(x.T)
        inv_range = None
        if model.oriented and params.facing_cos < 1.0:
            inv_range = 1.0 / np.maximum(np.sqrt(np.einsum("ij,ij->i", x, x)), 1e-12)

        # the poses still iterating, compacted: their indices, rotations, translations, levers, pairs
        act, Ra, ta, la = live, R0[live], t0[live], lever[live]
        pairs = _Pairs(model, xT, inv_range, Ra, ta, params, h, trims, np.full(len(act), 2.0 * trims[1]))
        before[act] = _row_medians(pairs.surf)

        def stop(sel, n_iter: int) -> None:
            """Records the poses ``sel`` (of the active ones) as stopped where they are, after n_iter updates."""
            ks, P = act[sel], pairs.subset(sel) if sel is not _ALL else pairs
            Rc[ks], tc[ks], iterations[ks] = Ra[sel], ta[sel], n_iter
            after[ks] = _row_medians(P.surf)
            inliers[ks] = np.mean(P.w > 0, axis=1)

        it = 0
        while True:
            if it == params.max_iterations:
                stop(_ALL, it)  # the iteration budget ran out
                break
            ok, dR, dt, moved = _step(pairs, la, params.damping, params.null_ratio)
            if not ok.all():  # a pose whose update failed (no weighted pair) stops where it is
                stop(~ok, it)
                act, Ra, ta, la, pairs = act[ok], Ra[ok], ta[ok], la[ok], pairs.subset(ok)
                dR, dt, moved = dR[ok], dt[ok], moved[ok]
                if not len(act):
                    break
            it += 1
            Ra = Ra @ dR.transpose(0, 2, 1)
            ta = ta - (Ra @ dt[:, :, None])[:, :, 0]
            pairs = _Pairs(model, xT, inv_range, Ra, ta, params, h, trims, pairs.c)
            # 3 - trace(dR) = 2 (1 - cos angle) ~ angle^2
            done = (moved < params.stop_translation_m) & ((3.0 - np.einsum("kii->k", dR)) < params.stop_rotation_rad**2)
            if done.all():
                converged[act] = True
                stop(_ALL, it)
                break
            if done.any():
                converged[act[done]] = True
                stop(done, it)
                act, Ra, ta, la, pairs = act[~done], Ra[~done], ta[~done], la[~done], pairs.subset(~done)
        # re-orthonormalise (a product of exact rotations; this only removes rounding)
        u, _, vt = np.linalg.svd(Rc[live])
        Rc[live] = u @ vt
    moved_mm = np.linalg.norm(tc - t0, axis=1) * 1e3
    moved_deg = _angle_deg(R0, Rc)
    seconds = time.perf_counter() - t_start
    out = []
    for k in range(K):
        reason = reasons[k]
        if reason is None:
            reason = _refused(
                params, model.diameter_m, Rc[k], tc[k], inliers[k], moved_mm[k], moved_deg[k], before[k], after[k]
            )
        applied = reason is None  # the refined pose; else the input pose, unmoved
        out.append(
            IcpResult(
                Rc[k] if applied else R0[k].copy(),
                tc[k] if applied else t0[k].copy(),
                int(iterations[k]),
                float(moved_mm[k]) if applied else 0.0,
                float(moved_deg[k]) if applied else 0.0,
                float(inliers[k]),
                float(before[k]) * 1e3,
                float(after[k]) * 1e3,
                applied,
                reason,
                bool(converged[k]),
                seconds,
            )
        )
    return out


def _refused(params: IcpParams, d: float, R, t, inliers, moved_mm, moved_deg, before, after) -> str | None:
    """The guard rail a refined pose fails (one of REASONS), or None."""
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        return "invalid_input"
    if inliers < params.min_inlier_fraction:
        return "few_inliers"
    if moved_mm > params.max_move_fraction * d * 1e3:
        return "moved_too_far"
    if moved_deg > params.max_rotation_deg:
        return "rotated_too_far"
    if after > before + params.worse_tolerance_m:
        return "residual_worse"
    if after > max(params.max_residual_fraction * d, params.max_residual_m):
        return "poor_fit"
    return None
