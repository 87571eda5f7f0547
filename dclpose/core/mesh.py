"""Mesh geometry helpers: surface sampling with colours, farthest point sampling, diameter (exact, or
a certified bracket within 0.3 % when the exact one is too slow), bbox, and edge-length subdivision
(dense vertices on the same surface, for vertex-based metrics).

Units follow the input (metres inside the code). numpy only (the serving path onboards meshes
without scipy).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .spatial import DiameterBudgetExceeded, _far_candidates, _farthest_pair_sq, _sq_dists, max_pairwise_distance

__all__ = [
    "sample_surface",
    "farthest_point_sample",
    "mesh_diameter",
    "DiameterEstimate",
    "width_directions",
    "approximate_mesh_diameter_m",
    "estimate_mesh_diameter_m",
    "bbox_extents",
    "triangle_areas",
    "edge_lengths",
    "subdivide_to_edge_length",
    "weld_vertices",
]

#: most refinement rounds of :func:`subdivide_to_edge_length` (each halves every long edge)
MAX_SUBDIVISION_ROUNDS = 40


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


def sample_surface(
    mesh_vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng: np.random.Generator,
    vertex_colors: np.ndarray | None = None,
    uv: np.ndarray | None = None,
    texture: np.ndarray | None = None,
):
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
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)  # (n, 3)
    tri = f[face_idx]  # (n, 3)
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


def mesh_diameter(vertices: np.ndarray, max_cpu_s: float | None = None) -> float:
    """The largest distance between two vertices (exact; :func:`dclpose.core.spatial.max_pairwise_distance`).

    0.0 for fewer than two distinct vertices; ValueError for NaN or infinite vertices;
    dclpose.core.spatial.DiameterBudgetExceeded after ``max_cpu_s`` CPU seconds (None: no bound).
    """
    return max_pairwise_distance(np.asarray(vertices, np.float64).reshape(-1, 3), max_cpu_s)


# ----------------------------------------------------------------------------- certified approximate diameter
#: grid cells per side of each of the three cube faces of :func:`width_directions` (3 * 16^2 = 768
#: directions; relative gap 1 / min cos(cover) - 1 = 0.269 %, under :data:`DIAMETER_MAX_GAP`)
DIAMETER_GRID_PER_FACE = 16
#: the grid lines of a face are at tan(w s) / tan(w), s uniform in [-1, 1]: w = pi/4 is the
#: equi-angular cube map, w -> 0 the uniform grid; 0.7 gives the smallest worst cell at 16 per side
_GRID_WARP = 0.7
#: the largest relative gap upper / lower - 1 of :func:`approximate_mesh_diameter_m` this module promises
DIAMETER_MAX_GAP = 0.003
#: elements of one (rows x directions) block of projections (2 MiB of float64, cache-sized)
WIDTH_CHUNK_ELEMENTS = 1 << 18
#: relative slack on the upper bounds (and absolute, on every width, as a fraction of the centred
#: points' extent sum_k max |x_k|): over 1000x the float64 rounding of a projection, a centring or a
#: distance, negligible next to the gap
_BOUND_SLACK = 1e-12


@dataclass(frozen=True)
class DiameterEstimate:
    """A mesh's diameter in metres (float64) and how it was obtained.

    ``method`` "exact": ``diameter_m == lower_m == upper_m`` is the exact largest vertex distance
    (:func:`mesh_diameter`). Otherwise (``exact`` False) the true diameter lies in
    ``[lower_m, upper_m]``, ``lower_m`` a distance two vertices attain and ``upper_m`` a proven bound
    with ``upper_m / lower_m - 1 <= DIAMETER_MAX_GAP``, and ``diameter_m`` is ``upper_m``;
    ``method`` says which bound gave ``upper_m``: "ball" (twice the radius of a ball holding the
    vertices) or "widths" (directional widths over ``n_directions`` directions).
    """

    diameter_m: float
    lower_m: float
    upper_m: float
    method: str = "exact"
    n_directions: int = 0

    @property
    def exact(self) -> bool:
        return self.method == "exact"

    @property
    def relative_gap(self) -> float:
        """upper_m / lower_m - 1 (0.0 when exact or for a single point)."""
        return self.upper_m / self.lower_m - 1.0 if self.lower_m > 0 else 0.0


@functools.lru_cache(maxsize=4)
def width_directions(per_face: int = DIAMETER_GRID_PER_FACE) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic cover of the directions (up to sign) by ``3 * per_face**2`` cells, each with
    the cosine of its proven angular radius: ``(directions (K, 3) unit float64, cos_cover (K,))``.

    Construction (a cube map): for each axis k, the face {x_k = 1, |x_j| <= 1} of the cube is cut
    by a per_face x per_face grid into quadrilaterals Q (grid lines at tan(0.7 s) /
    tan(0.7), s uniform in [-1, 1]); a cell is the cone over Q, its direction d the normalised sum
    of its four unit corner directions, and ``cos_cover`` = min over the four corners c of d . c / |c|.

    Proof that every unit vector u is within the angle arccos(cos_cover) of some cell's d, up to
    sign: let k maximise |u_k| and s = sign(u_k); then s u / |u_k| lies on the face x_k = 1, so in
    some Q. The vectors within an angle a < 90 deg of d form a convex cone, whose intersection with
    the face's plane is convex; if it holds Q's four corners (a = arccos(cos_cover)) it holds their
    convex hull Q, hence s u. (So the angle to d, quasi-convex on the plane, is largest over Q at a
    corner: ``cos_cover`` is the cell's exact angular radius, not an estimate.) Per_face 16 gives
    768 cells, none wider than 4.2 deg (1 / min cos_cover - 1 = 0.269 %); 768 Fibonacci-sphere
    directions with their antipodes leave 0.35 % (measured from their Delaunay facets), and their
    cover radius has no such elementary proof.

    Read-only arrays, cached per ``per_face``.
    """
    if per_face < 1:
        raise ValueError(f"per_face must be >= 1, got {per_face}")
    s = np.linspace(-1.0, 1.0, per_face + 1)
    t = np.tan(_GRID_WARP * s) / np.tan(_GRID_WARP)
    t[0], t[-1] = -1.0, 1.0  # the face's own edges, whatever tan rounds to
    dirs, coss = [], []
    for k in range(3):
        corners = []
        for di in (0, 1):
            for dj in (0, 1):
                a, b = np.meshgrid(t[di : per_face + di], t[dj : per_face + dj], indexing="ij")
                c = np.empty((a.size, 3))
                c[:, k] = 1.0
                c[:, (k + 1) % 3], c[:, (k + 2) % 3] = a.ravel(), b.ravel()
                corners.append(c / np.linalg.norm(c, axis=1, keepdims=True))
        d = corners[0] + corners[1] + corners[2] + corners[3]
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        dirs.append(d)
        coss.append(np.min([np.sum(c * d, axis=1) for c in corners], axis=0))
    directions, cos_cover = np.concatenate(dirs), np.concatenate(coss)
    directions.setflags(write=False)
    cos_cover.setflags(write=False)
    return directions, cos_cover


def _attained_sq(p: np.ndarray, directions: np.ndarray) -> float:
    """A squared distance two of the points ``p`` (N, 3) attain: the farthest pair among the extreme
    points along ``directions`` (k, 3), then farthest-point sweeps from one of its ends (each
    projection a contiguous matrix-vector product: no arg-reduction along the long axis of an (N, k)
    array, which numpy does slowly). The same arithmetic as :func:`mesh_diameter`'s distances, so
    never above the exact diameter it returns."""
    cand = []
    for d in directions:
        pr = p @ d
        cand += [int(np.argmin(pr)), int(np.argmax(pr))]
    return _farthest_pair_sq(p, np.unique(cand))


def _ball_bound(q: np.ndarray) -> float:
    """2 min_c max_x |x - c| over two centres c (bounding-box centre, centroid): for any c,
    |a - b| <= |a - c| + |c - b|. Tight for centrally symmetric point sets (spheres, boxes,
    cylinders about their middle), loose (up to 2 / sqrt(3)) otherwise."""
    r_sq = min(float(_sq_dists(q, c[None]).max()) for c in (0.5 * (q.min(axis=0) + q.max(axis=0)), q.mean(axis=0)))
    return 2.0 * float(np.sqrt(r_sq)) * (1.0 + _BOUND_SLACK)


def _width_bound(x: np.ndarray, per_face: int, chunk_elements: int) -> tuple[float, np.ndarray]:
    """max over the cells of :func:`width_directions` of width / cos(cover) for the centred points
    ``x`` (N, 3), and the widths (K,). Projections in (rows x K) blocks of ``chunk_elements``."""
    directions, cos_cover = width_directions(per_face)
    k = len(directions)
    hi = np.full(k, -np.inf)
    lo = np.full(k, np.inf)
    rows = max(1, int(chunk_elements) // k)
    for s in range(0, len(x), rows):
        proj = x[s : s + rows] @ directions.T  # (rows, K): never the whole (N, K)
        np.maximum(hi, proj.max(axis=0), out=hi)
        np.minimum(lo, proj.min(axis=0), out=lo)
    widths = hi - lo
    slack = _BOUND_SLACK * float(np.abs(x).max(axis=0).sum())
    return float(np.max((widths + slack) / cos_cover)) * (1.0 + _BOUND_SLACK), widths


def approximate_mesh_diameter_m(
    vertices_m: np.ndarray,
    per_face: int = DIAMETER_GRID_PER_FACE,
    chunk_elements: int = WIDTH_CHUNK_ELEMENTS,
    ball: bool = True,
) -> DiameterEstimate:
    """A certified bracket on the largest distance between two vertices (metres, float64), within
    :data:`DIAMETER_MAX_GAP` (0.3 %), for when :func:`mesh_diameter` would take too long. Time O(N)
    for a centrally symmetric mesh (~0.5 s for a 2M-vertex sphere), else O(N K) for K = 3 per_face^2
    directions (768: ~2 s for 2M vertices on one core); memory O(N + chunk_elements).

    Lower bound ``lower_m``: a distance two vertices attain (extreme vertices along 12 directions,
    later also along the 8 widest ones, then farthest-point sweeps).

    Upper bound, first (``ball``, "ball"): 2 max |x - c| about the bounding-box centre or the
    centroid, returned if within the gap of ``lower_m`` (a sphere, box, cylinder, needle centred on
    its middle). Else ("widths"): let a, b be a farthest pair, D = |b - a|, u = (b - a) / D and d
    the direction of a cell of :func:`width_directions` that holds u up to sign, with angular
    radius th. The width of the vertices along d, w(d) = max x.d - min x.d >= |(b - a).d| =
    D cos(angle(u, d)) >= D cos th, so D <= U = max over cells of w(d) / cos th(d). The widest
    direction's two extreme vertices are at least its width apart, so lower_m >= max w and
    U / lower_m - 1 <= 1 / min cos th - 1 = 0.269 % for per_face 16.

    Only the vertices that can end a farthest pair are used (the radial filter of
    :func:`dclpose.core.spatial.max_pairwise_distance`, which keeps both ends of every farthest
    pair: all either bound needs). No convex hull: this runs when the exact search ran out of time,
    which is when nearly every vertex is on the hull (a finely tessellated sphere), so a hull would
    cost seconds and drop nothing (and qhull's merging of near-coplanar facets may drop extreme
    points, which would void the width bound).

    Floating point: widths are of the points centred on their bounding box; the bounds are raised
    by 1e-12 relative (and each width by 1e-12 of the centred extent), over 1000x the rounding, so
    ``upper_m`` bounds the float64 exact diameter too. ValueError for NaN or infinite vertices.
    """
    p = np.asarray(vertices_m, np.float64).reshape(-1, 3)
    if not np.isfinite(p).all():
        raise ValueError("vertices must be finite")
    if len(p) < 2:
        return DiameterEstimate(0.0, 0.0, 0.0)
    best_sq = _attained_sq(p, width_directions(2)[0])
    if best_sq == 0.0:  # all vertices coincide
        return DiameterEstimate(0.0, 0.0, 0.0)
    q = _far_candidates(p, best_sq)
    upper = _ball_bound(q) if ball else np.inf
    lower = float(np.sqrt(best_sq))
    if upper <= lower * (1.0 + DIAMETER_MAX_GAP):
        return DiameterEstimate(upper, lower, upper, "ball")
    directions, _ = width_directions(per_face)
    x = q - 0.5 * (q.min(axis=0) + q.max(axis=0))
    width_upper, widths = _width_bound(x, per_face, chunk_elements)
    lower = float(np.sqrt(max(best_sq, _attained_sq(q, directions[np.argsort(widths)[-8:]]))))
    method = "widths" if width_upper < upper else "ball"
    upper = max(min(upper, width_upper), lower)  # max: only if rounding put a bound under an attained distance
    return DiameterEstimate(upper, lower, upper, method, len(directions))


def estimate_mesh_diameter_m(vertices_m: np.ndarray, max_cpu_s: float | None = None) -> DiameterEstimate:
    """The exact diameter (metres, float64) of the vertices if :func:`mesh_diameter` finds it within
    ``max_cpu_s`` CPU seconds of search (None: no bound), else :func:`approximate_mesh_diameter_m`'s
    certified bracket (``method``/``exact`` say which)."""
    v = np.asarray(vertices_m, np.float64).reshape(-1, 3)
    try:
        d = mesh_diameter(v, max_cpu_s)
    except DiameterBudgetExceeded:
        return approximate_mesh_diameter_m(v)
    return DiameterEstimate(d, d, d)


def bbox_extents(vertices: np.ndarray):
    """Axis-aligned bounding box as ``(min (3,), size (3,))`` (BOP's min_x.. and size_x..)."""
    p = np.asarray(vertices, np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("no vertices")
    lo = p.min(axis=0)
    return lo, p.max(axis=0) - lo


def edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) lengths of the edges (v0 v1, v1 v2, v2 v0) of every face, in the vertices' units."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    return np.linalg.norm(v[np.roll(f, -1, axis=1)] - v[f], axis=2)


def _split_long_edges(v: np.ndarray, f: np.ndarray, attrs: list, max_edge: float):
    """One refinement round of longest-edge bisection: the longest edge of every face longer than
    ``max_edge`` is split at its midpoint (one new vertex per edge, shared by the faces on both
    sides) and each face is re-triangulated by how many of its edges were split (1 -> 2, 2 -> 3,
    3 -> 4 triangles, winding kept). Returns (v, f, attrs, n_split)."""
    corner_a, corner_b = f, np.roll(f, -1, axis=1)  # (F, 3): edge k = (f_k, f_k+1)
    lo, hi = np.minimum(corner_a, corner_b), np.maximum(corner_a, corner_b)
    length = np.linalg.norm(v[corner_b] - v[corner_a], axis=2)
    longest = np.argmax(length, axis=1)
    marked = length[np.arange(len(f)), longest] > max_edge
    if not marked.any():
        return v, f, attrs, 0
    keys = lo * len(v) + hi  # (F, 3) edge ids
    uniq = np.unique(keys[marked, longest[marked]])
    pos = np.minimum(np.searchsorted(uniq, keys), len(uniq) - 1)
    too_long = uniq[pos] == keys  # split here, or by the face on the other side
    a, b = uniq // len(v), uniq % len(v)
    new_v = 0.5 * (v[a] + v[b])  # exact for linear attributes
    attrs = [np.concatenate([x, 0.5 * (x[a] + x[b])]) for x in attrs]
    mid = np.where(too_long, len(v) + pos, -1)  # midpoint of edge k, or -1
    v = np.concatenate([v, new_v])

    out = [f[~too_long.any(axis=1)]]
    n_split = too_long.sum(axis=1)
    for k in range(3):  # rotate each face so its split edges come first: edge 0, then edge 1
        i, j, l_ = f[:, k], f[:, (k + 1) % 3], f[:, (k + 2) % 3]
        m0, m1 = mid[:, k], mid[:, (k + 1) % 3]
        one = (n_split == 1) & (m0 >= 0)
        out.append(
            np.stack([np.stack([i[one], m0[one], l_[one]], 1), np.stack([m0[one], j[one], l_[one]], 1)], 1).reshape(
                -1, 3
            )
        )
        two = (n_split == 2) & (m0 >= 0) & (m1 >= 0)
        ii, jj, ll, a0, a1 = i[two], j[two], l_[two], m0[two], m1[two]
        # corner triangle at j, then the quad (i, m0, m1, l) cut along its shorter diagonal
        short = np.linalg.norm(v[a1] - v[ii], axis=1) <= np.linalg.norm(v[ll] - v[a0], axis=1)
        quad = np.where(
            short[:, None, None],
            np.stack([np.stack([ii, a0, a1], 1), np.stack([ii, a1, ll], 1)], 1),
            np.stack([np.stack([ii, a0, ll], 1), np.stack([a0, a1, ll], 1)], 1),
        )
        out.append(np.stack([a0, jj, a1], 1))
        out.append(quad.reshape(-1, 3))
    three = n_split == 3
    i, j, l_ = f[three, 0], f[three, 1], f[three, 2]
    m0, m1, m2 = mid[three, 0], mid[three, 1], mid[three, 2]
    out.append(
        np.stack(
            [np.stack([i, m0, m2], 1), np.stack([m0, j, m1], 1), np.stack([m2, m1, l_], 1), np.stack([m0, m1, m2], 1)],
            1,
        ).reshape(-1, 3)
    )
    return v, np.concatenate(out), attrs, len(uniq)


class _Builder:
    """Vertices (with attributes) of a mesh being refined: the originals first, new ones appended
    (arrays grown by doubling, so a vertex's position can be read while the mesh is built)."""

    def __init__(self, v: np.ndarray, attrs: list):
        self.n = len(v)
        cap = max(16, 2 * len(v))
        self.v = np.empty((cap, 3))
        self.v[: self.n] = v
        self.attrs = []
        for a in attrs:
            store = np.empty((cap,) + a.shape[1:])
            store[: self.n] = a
            self.attrs.append(store)

    def add(self, points: np.ndarray, attr_values: list) -> np.ndarray:
        """Appends (k, 3) points with their attribute rows; returns their indices."""
        k = len(points)
        if self.n + k > len(self.v):
            cap = 2 * (self.n + k)
            self.v = np.concatenate([self.v, np.empty((cap - len(self.v), 3))])
            self.attrs = [np.concatenate([a, np.empty((cap - len(a),) + a.shape[1:])]) for a in self.attrs]
        self.v[self.n : self.n + k] = points
        for store, a in zip(self.attrs, attr_values):
            store[self.n : self.n + k] = a
        self.n += k
        return np.arange(self.n - k, self.n)

    def arrays(self):
        return self.v[: self.n].copy(), [a[: self.n].copy() for a in self.attrs]


def _edge_chains(v: np.ndarray, f: np.ndarray, attrs: list, step: float, out: _Builder) -> dict:
    """(a, b) -> vertex indices from a to b: every edge cut into ceil(length / step) equal parts.

    The points are computed from the edge's end that comes first in (x, y, z) order, so an edge
    met twice (both of its faces, or two copies of it at a texture seam) gets the same points.
    """
    chains = {}
    for a, b in _unique_edges(f):
        p, q = (a, b) if tuple(v[a]) <= tuple(v[b]) else (b, a)
        n = max(1, int(np.ceil(np.linalg.norm(v[q] - v[p]) / step)))
        w = (np.arange(1, n) / n)[:, None]
        inner = out.add(v[p] + w * (v[q] - v[p]), [x[p] + w * (x[q] - x[p]) for x in attrs])
        chain = [p, *inner.tolist(), q]
        chains[(p, q)], chains[(q, p)] = chain, chain[::-1]
    return chains


def _unique_edges(f: np.ndarray) -> list:
    e = np.stack([f, np.roll(f, -1, axis=1)], axis=2).reshape(-1, 2)
    return [(int(a), int(b)) for a, b in np.unique(np.sort(e, axis=1), axis=0)]


def _zip_rows(upper: list, lower: list, v: np.ndarray) -> list:
    """Triangles between two rows (both ordered from the face's first side to its second) that
    share at most an end point: the shorter diagonal first, winding as the face's."""
    if upper[0] == lower[0]:
        upper = upper[1:]
    if upper and upper[-1] == lower[-1]:
        upper = upper[:-1]
    if not upper:  # both ends shared: a degenerate (zero-area) face
        return []
    tris, i, j = [], 0, 0
    while i < len(upper) - 1 or j < len(lower) - 1:
        down = i == len(upper) - 1 or (
            j < len(lower) - 1
            and np.sum((v[upper[i]] - v[lower[j + 1]]) ** 2) <= np.sum((v[upper[i + 1]] - v[lower[j]]) ** 2)
        )
        if down:
            tris.append((upper[i], lower[j], lower[j + 1]))
            j += 1
        else:
            tris.append((upper[i], lower[j], upper[i + 1]))
            i += 1
    return tris


def _fill_face(corners, chains: dict, step: float, out: _Builder) -> list:
    """Triangles covering one face with its edges' points and rows of interior points.

    The apex is the corner opposite the shortest edge; row r joins the ceil(r n1 / R)-th point of
    the side apex -> c1 to the ceil(r n2 / R)-th of the side apex -> c2 (R = max(n1, n2)); the last
    row is the base edge itself. Interior points are barycentric combinations of the corners.
    """
    c = [int(x) for x in corners]
    v = out.v
    lengths = [np.linalg.norm(v[c[(k + 1) % 3]] - v[c[k]]) for k in range(3)]
    k = (int(np.argmin(lengths)) + 2) % 3  # the corner opposite the shortest edge
    p0, p1, p2 = c[k], c[(k + 1) % 3], c[(k + 2) % 3]
    s1, s2, base = chains[(p0, p1)], chains[(p0, p2)], chains[(p1, p2)]
    n1, n2 = len(s1) - 1, len(s2) - 1
    R = max(n1, n2)
    rows = [[p0]]
    for r in range(1, R):
        a, b = s1[-(-r * n1 // R)], s2[-(-r * n2 // R)]
        m = max(1, int(np.ceil(np.linalg.norm(v[b] - v[a]) / step)))
        w = (np.arange(1, m) / m)[:, None]
        inner = out.add(v[a] + w * (v[b] - v[a]), [x[a] + w * (x[b] - x[a]) for x in out.attrs])
        v = out.v  # add() may have grown the arrays
        rows.append([a, *inner.tolist(), b])
    rows.append(base)
    tris = []
    for upper, lower in zip(rows[:-1], rows[1:]):
        tris += _zip_rows(upper, lower, out.v)
    return tris


def subdivide_to_edge_length(
    vertices: np.ndarray, faces: np.ndarray, max_edge: float, vertex_attributes: dict | None = None
):
    """Re-triangulates every face with near-uniform points so no edge is longer than ``max_edge``.

    Each edge is cut into ceil(length / max_edge) equal parts (the points shared by the faces on
    both sides: no T-junctions); each face is filled with rows of points between its two sides
    from the corner opposite its shortest edge, spaced at most ``max_edge`` (slivers get short
    rows across them, not copies of themselves); the few diagonals still longer than
    ``max_edge`` are then split at their midpoints. Every new vertex is a convex combination of
    its face's corners, so the surface is unchanged; the input vertices are kept, in order, as the
    first ``len(vertices)`` rows; face winding is kept.

    Args:
        vertices: (V, 3) positions, any unit. faces: (F, 3) vertex indices.
        max_edge: the largest edge length wanted, in the vertices' unit (> 0).
        vertex_attributes: name -> (V, ...) per-vertex arrays (colours, uv, ...), interpolated
            linearly in float64 (exact for linear attributes; round integer ones at the end).

    Returns:
        ``(vertices (V', 3) float64, faces (F', 3) int64, attributes {name: (V', ...) float64})``.
    """
    if not max_edge > 0:
        raise ValueError(f"max_edge must be > 0, got {max_edge!r}")
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape}, {f.shape}")
    vertex_attributes = vertex_attributes or {}
    names = list(vertex_attributes)
    attrs = [np.asarray(vertex_attributes[n], np.float64) for n in names]
    for n, x in zip(names, attrs):
        if len(x) != len(v):
            raise ValueError(f"vertex attribute {n!r} has {len(x)} rows for {len(v)} vertices")
    out = _Builder(v, attrs)
    chains = _edge_chains(v, f, attrs, max_edge, out)
    tris = []
    for corners in f:
        tris += _fill_face(corners, chains, max_edge, out)
    v2, attrs2 = out.arrays()
    f2 = np.asarray(tris, np.int64).reshape(-1, 3)
    for _ in range(MAX_SUBDIVISION_ROUNDS):
        v2, f2, attrs2, n_split = _split_long_edges(v2, f2, attrs2, max_edge)
        if n_split == 0:
            return v2, f2, dict(zip(names, attrs2))
    raise ValueError(f"edges still longer than {max_edge} after {MAX_SUBDIVISION_ROUNDS} rounds")


def weld_vertices(vertices: np.ndarray, faces: np.ndarray, vertex_attributes: dict | None = None):
    """Merges vertices whose position and attributes are all exactly equal (first copy kept).

    Returns ``(vertices, faces, attributes, index)`` with ``index`` (V,) mapping every input vertex to
    its output row; the first occurrences keep their relative order, so a vertex that had no
    duplicate before it keeps its position in the order.
    """
    v = np.asarray(vertices, np.float64)
    vertex_attributes = vertex_attributes or {}
    names = list(vertex_attributes)
    attrs = [np.asarray(vertex_attributes[n]) for n in names]
    key = np.concatenate([v] + [np.asarray(a, np.float64).reshape(len(v), -1) for a in attrs], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first, kind="stable")  # unique rows in order of first occurrence
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index = rank[inverse]
    keep = first[order]
    return (v[keep], index[np.asarray(faces, np.int64)], {n: a[keep] for n, a in zip(names, attrs)}, index)
