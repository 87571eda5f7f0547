"""Exact nearest-neighbour and farthest-pair distances in plain numpy (no scipy).

The service needs the diameter of an uploaded mesh (onboarding); the clients' metrics need
nearest-neighbour distances (ADD-S, Chamfer) where scipy is not installed. Both are exact here. A squared distance is
computed as ``(dx*dx + dy*dy) + dz*dz`` in float64 and the square root is taken last: the same
operations in the same order as scipy's ``cKDTree.query`` and ``cdist``, so the results agree with
scipy's to the last bit (``tests/test_spatial.py`` checks that against scipy where it is installed).

- :func:`nearest_distances` is brute force in row chunks: O(M * N) work and O(chunk) memory, which
  is milliseconds for the points of a model (3 ms for 512 x 512, 36 ms for 2000 x 2000 on this
  2-core machine; scipy's cKDTree, used by dclpose.core.metrics where installed, is 8-15x faster).
- :func:`max_pairwise_distance` is a branch and bound over pairs of point boxes, with a lower
  bound from extreme points first. Box-to-box bounds are monotone in floating point (a bound is
  never below a distance computed inside it), so pruning never drops the farthest pair.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = [
    "nearest_distances",
    "nearest_distances_gemm",
    "fraction_within",
    "max_pairwise_distance",
    "extreme_indices",
    "DiameterBudgetExceeded",
]

# the 6 face and 4 body diagonals of the unit cube: with the 3 axes, they probe a 3-D point set's extremes
_FACE_DIAGONALS = [[1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1], [0, 1, 1], [0, 1, -1]]
_DIAGONALS_3D = np.array(_FACE_DIAGONALS + [[1, 1, 1], [1, 1, -1], [1, -1, 1], [1, -1, -1]], np.float64)


def extreme_indices(p: np.ndarray) -> np.ndarray:
    """Indices of the points of ``p`` (N, dim) at the minimum, then the maximum, along each axis and,
    in 3-D, along the 10 diagonals of the unit cube (duplicates kept)."""
    dirs = np.eye(p.shape[1])
    if p.shape[1] == 3:
        dirs = np.concatenate([dirs, _DIAGONALS_3D])
    proj = p @ dirs.T
    return np.concatenate([proj.argmin(axis=0), proj.argmax(axis=0)])


class DiameterBudgetExceeded(ValueError):
    """max_pairwise_distance needed more CPU time than its ``max_cpu_s`` budget."""


#: elements of the (rows x N) block of squared distances computed at once (8 MB of float64)
CHUNK_ELEMENTS = 1 << 20
#: largest number of point pairs compared by brute force in one branch-and-bound leaf
_LEAF_PAIRS = 1 << 20


def _as_points(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] == 0:
        raise ValueError(f"{name} must have shape (N, D) with D >= 1, got shape {a.shape}")
    return a


def _query_and_points(query, points) -> tuple[np.ndarray, np.ndarray]:
    """(query, points) as float64 (M, D) and (N, D) arrays; ValueError unless D agrees and N > 0."""
    q = _as_points(query, "query")
    p = _as_points(points, "points")
    if q.shape[1] != p.shape[1]:
        raise ValueError(f"query and points must have the same dimension, got {q.shape} and {p.shape}")
    if len(p) == 0:
        raise ValueError("points must not be empty")
    return q, p


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) squared distances, summed coordinate by coordinate (see the module doc)."""
    d = a[:, None, 0] - b[None, :, 0]
    s = d * d
    for k in range(1, a.shape[1]):
        d = a[:, None, k] - b[None, :, k]
        s += d * d
    return s


def nearest_distances(query, points, chunk_elements: int = CHUNK_ELEMENTS) -> np.ndarray:
    """(M,) float64: for each query point (M, D) the distance to its nearest point of ``points`` (N, D).

    Exact (brute force in chunks of rows); equals ``scipy.spatial.cKDTree(points).query(query)[0]``.
    """
    q, p = _query_and_points(query, points)
    out = np.empty(len(q), np.float64)
    rows = max(1, int(chunk_elements) // len(p))
    for s in range(0, len(q), rows):
        out[s : s + rows] = _sq_dists(q[s : s + rows], p).min(axis=1)
    return np.sqrt(out)


def nearest_distances_gemm(query, points) -> np.ndarray:
    """(M,) float64: like :func:`nearest_distances`, about 4x faster for a few hundred points (one
    matrix product instead of per-coordinate differences), for hot paths (the service's fit score).

    Both clouds are first centred on the points' centroid, so the expanded form |q|^2 + |p|^2 - 2 q.p
    only cancels at the clouds' own scale (an object, not its distance from the camera); the nearest
    point it picks is then re-measured in the difference form. The distance returned is exact to
    the point chosen, which is the nearest unless two lie within rounding (~1e-15 of the cloud's
    size squared) of each other: not bit-equal to scipy, unlike :func:`nearest_distances`.
    """
    q, p = _query_and_points(query, points)
    c = p.mean(axis=0)
    qc, pc = q - c, p - c
    d2 = (qc * qc).sum(1)[:, None] + (pc * pc).sum(1)[None, :] - 2.0 * (qc @ pc.T)
    nearest = p[np.argmin(d2, axis=1)]
    return np.sqrt(((q - nearest) ** 2).sum(1))


#: float32 rounding of one squared distance in the expanded form, relative to |q|^2 + |p|^2 (a bound:
#: 2^-24 per operation, a handful of operations, with a wide margin)
_F32_EXPANDED_REL = 64 * 2.0**-24


def fraction_within(query, points, radius: float) -> float:
    """The fraction of query points (M, D) whose nearest point of ``points`` (N, D) is within ``radius``
    (distance <= radius): the same decision as ``nearest_distances(query, points) <= radius``, 5-8x
    faster for a few hundred points (the service's fit score, every request).

    The squared distances are ranked in float32 (the expanded form on centred clouds, one matrix
    product); a point whose float32 nearest distance lies within the float32 rounding bound of the
    radius is decided again in float64 (:func:`nearest_distances`), so no decision differs from the
    exact one. Non-finite inputs are decided in float64 too (NaN: not within). 0.0 for no query point.
    """
    q, p = _query_and_points(query, points)
    if len(q) == 0:
        return 0.0
    r2 = float(radius) ** 2
    c = p.mean(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        qc = (q - c).astype(np.float32)
        pc = (p - c).astype(np.float32)
        qq = np.einsum("ij,ij->i", qc, qc)
        pp = np.einsum("ij,ij->i", pc, pc)
        d2 = qc @ pc.T
        d2 *= -2.0
        d2 += pp[None, :]
        d2 += qq[:, None]
        m = d2.min(axis=1).astype(np.float64)
        tol = _F32_EXPANDED_REL * (qq.astype(np.float64) + float(pp.max()))
        inside = m <= r2 - tol
        unsure = ~(inside | (m > r2 + tol))  # near the radius, or not finite
    n_in = int(inside.sum())
    if unsure.any():
        n_in += int(np.count_nonzero(nearest_distances(q[unsure], p) <= radius))
    return n_in / len(q)


def nearest_other_distances(points, chunk_elements: int = CHUNK_ELEMENTS) -> np.ndarray:
    """(N,) float64: for each point the distance to its nearest *other* point (a point cloud's
    sampling spacing; duplicates give 0). Exact, in chunks of rows, differences summed per coordinate."""
    p = _as_points(points, "points")
    if len(p) < 2:
        raise ValueError(f"need at least 2 points, got {len(p)}")
    out = np.empty(len(p), np.float64)
    rows = max(1, int(chunk_elements) // len(p))
    for s in range(0, len(p), rows):
        d2 = _sq_dists(p[s : s + rows], p)
        d2[np.arange(len(d2)), np.arange(s, s + len(d2))] = np.inf
        out[s : s + rows] = d2.min(axis=1)
    return np.sqrt(out)


def _box_gap_sq(lo_a, hi_a, lo_b, hi_b) -> float:
    """Squared largest distance between a point of box a and a point of box b."""
    d = np.maximum(hi_a - lo_b, hi_b - lo_a)  # both >= 0 for the boxes of point sets
    s = d[0] * d[0]
    for k in range(1, len(d)):
        s += d[k] * d[k]
    return float(s)


def _node(p: np.ndarray, idx: np.ndarray):
    q = p[idx]
    return idx, q.min(axis=0), q.max(axis=0)


def _split(p: np.ndarray, node):
    """Splits a node's points in two along their box's longest side (both halves non-empty)."""
    idx, lo, hi = node
    axis = int(np.argmax(hi - lo))
    x = p[idx, axis]
    left = x < 0.5 * (lo[axis] + hi[axis])
    n_left = int(left.sum())
    if n_left == 0 or n_left == len(idx):  # a side of a few ulps: split at the median instead
        order = np.argsort(x, kind="stable")
        half = len(idx) // 2
        return _node(p, idx[order[:half]]), _node(p, idx[order[half:]])
    return _node(p, idx[left]), _node(p, idx[~left])


def _lower_bound_sq(p: np.ndarray) -> float:
    """A squared distance actually attained by a pair of ``p``: extremes along axes and diagonals,
    then a few farthest-point sweeps from the best pair's ends."""
    return _farthest_pair_sq(p, np.unique(extreme_indices(p)))


def _farthest_pair_sq(p: np.ndarray, cand: np.ndarray) -> float:
    """The largest squared distance among the points ``p[cand]``, then raised by a few
    farthest-point sweeps over all of ``p`` from one end of that pair: a distance two points of
    ``p`` attain."""
    d2 = _sq_dists(p[cand], p[cand])
    i, _ = np.unravel_index(int(np.argmax(d2)), d2.shape)
    best = float(d2.max())
    a = int(cand[i])
    for _ in range(4):  # sweep: the farthest point from a, then from that one, ...
        row = _sq_dists(p[a : a + 1], p)[0]
        b = int(np.argmax(row))
        if float(row[b]) <= best:
            break
        best, a = float(row[b]), b
    return best


#: relative slack of the radial filter (far above float64 rounding of the distances it compares)
_RADIAL_SLACK = 1e-9


def _far_candidates(p: np.ndarray, best_sq: float) -> np.ndarray:
    """The points that can be an end of a pair farther than sqrt(best_sq) apart.

    For any centre c, |a - b| <= |a - c| + |b - c| <= |a - c| + R with R = max |x - c|, so a point
    with |a - c| + R < sqrt(best_sq) has no partner farther than the best pair already attained and
    is dropped. Exact: the comparison keeps a relative slack of 1e-9 (rounding only keeps more points)
    and both ends of the farthest pair always pass. Done about two centres (the bounding box's and
    the centroid), it leaves the outer rim of round and ring-shaped meshes (a torus, a cylinder's
    rims), where the box-pair search below is slowest."""
    best = np.sqrt(best_sq) * (1.0 - _RADIAL_SLACK)
    for centre in (0.5 * (p.min(axis=0) + p.max(axis=0)), p.mean(axis=0)):
        r = np.sqrt(_sq_dists(p, centre[None])[:, 0])
        keep = r + r.max() >= best
        if keep.sum() < len(p):
            p = p[keep]
        if len(p) < 2:
            break
    return p


def max_pairwise_distance(points, max_cpu_s: float | None = None) -> float:
    """The largest distance between two of ``points`` (N, D); 0.0 for fewer than two points.

    Exact; equals ``scipy.spatial.distance.cdist(points, points).max()``. Work grows with how many
    point pairs lie close to the diameter: milliseconds for CAD meshes of 10^5 vertices, more for
    a finely tessellated sphere (where every vertex is on the convex hull).

    ``max_cpu_s`` bounds the work: DiameterBudgetExceeded once the calling thread has spent more CPU
    seconds than that in the search (``time.thread_time``, so other threads' load does not count);
    None = no bound.
    """
    p = _as_points(points, "points")
    if len(p) < 2:
        return 0.0
    if not np.isfinite(p).all():
        raise ValueError("points must be finite")
    n_points = len(p)
    best = _lower_bound_sq(p)
    p = _far_candidates(p, best)
    root = _node(p, np.arange(len(p)))
    # each stack entry is a pair of nodes (index set, box min, box max); the same node twice
    # stands for the pairs within one set
    stack = [(root, root)]
    t_end = None if max_cpu_s is None else time.thread_time() + max_cpu_s
    while stack:
        if t_end is not None and time.thread_time() > t_end:
            raise DiameterBudgetExceeded(
                f"the exact diameter of these {n_points} points needs more than {max_cpu_s:g} CPU seconds"
            )
        a, b = stack.pop()
        if _box_gap_sq(a[1], a[2], b[1], b[2]) <= best:
            continue  # no pair here is farther than the best one found
        if len(a[0]) * len(b[0]) <= _LEAF_PAIRS:
            best = max(best, float(_sq_dists(p[a[0]], p[b[0]]).max()))
            continue
        if a is b:
            a1, a2 = _split(p, a)
            stack.extend([(a1, a1), (a2, a2), (a1, a2)])  # the cross pair is popped first
        elif len(a[0]) >= len(b[0]):
            a1, a2 = _split(p, a)
            stack.extend([(a1, b), (a2, b)])
        else:
            b1, b2 = _split(p, b)
            stack.extend([(a, b1), (a, b2)])
    return float(np.sqrt(best))
