"""Proposes an object's symmetries from its mesh, in ``models_info.json`` form, for a person to confirm.

``detect_symmetries(mesh_m)`` tries rotations that could map the surface onto itself and keeps each
one that does within ``max_rel_error`` of the diameter:

- candidate axes: the principal axes of the surface's area-weighted second moment (every rotation
  symmetry axis is one: the moment is invariant under the symmetry), the coordinate axes, and,
  because equal moments leave the principal axes arbitrary (a cube, a sphere), the dominant
  face-normal directions and their pairwise and triple sums / differences (a cube's face, edge
  and vertex axes);
- on each axis: a continuous symmetry (eight probe turns at golden-ratio multiples of 2 pi, no
  multiple of 2 pi / n for n <= 12), else turns of 2 pi / n for n = 2 .. 12;
- flips (180 deg) about axes perpendicular to an axis found, and, where the two other moments are
  equal (an axis of revolution or of order >= 3), a scan of the perpendicular plane (3 deg steps,
  refined) for the 2-fold axes of a dihedral symmetry;
- the discrete rotations found are closed into their group (all products, as BOP lists every
  element but the identity) and every element is measured again.

Rotations are about the bounding-box centre (BOP models are centred on it) or, where that differs,
the area-weighted surface centroid, which every symmetry fixes (a triangular prism's bounding-box
centre is off its axis): the better of the two for each rotation. The translation that makes it a
rotation about that point is in the 4x4 (``t = c - R c``, mm) or the continuous ``offset`` (mm).

The criterion is the one ``tests/test_synth.py::test_declared_symmetries_are_the_turns_that_keep_the_surface``
holds the demo objects' declared symmetries to: the largest distance from a transformed surface
sample to the surface, relative to the diameter, below 3 % (the default ``max_rel_error`` 0.03).
That test measures to the nearest of 20,000 random samples, which adds the sampling gaps (on the
demo objects 1.3-2.9 % of the diameter from the sampling alone: the lego brick's quarter turns
measure 2.8 % there and 0.2 % to its triangles); here the distance is to the triangles themselves,
so it hardly depends on the sampling: to the closest face of the ``n_reference`` random surface
samples within a grid cube or so of the point (and the closest facing the way the point's
transformed normal does: the right side of a thin wall), then walking to a closer face sharing a
corner while there is one. It is never below the true distance and equals it unless the walk stops
in a local minimum (a T-junction, a thin feature finer than the samples: on the demo lego brick it
reads 0.8 % for a true 0.2 %), and points within 5 % of the bound of the surface are not walked
(their distance is an upper bound). The transformed points are ``n_query`` gap-free samples (one
per cube of side sqrt(area / n_query) and facing: a small feature that breaks a symmetry is hit)
in random order; a candidate stops being measured once the largest distance over the first
128 / 512 of them exceeds the bound, or one of them is certainly farther (its nearest sample is
farther than the bound plus the samples' covering radius): the recorded error is then only known
to exceed the bound (``complete=False``).

numpy only (``dclpose.core.spatial`` for the diameter and the covering radius; no scipy).
Cost: bounded by the sample counts and the number of candidates (at most ~22 axes x (8 probe turns +
11 orders), two centres, a few perpendicular scans, and the group's elements). Measured on the
2-core development machine (shared with other jobs, wall time, defaults): 0.4-1.8 s for each demo
object (15k-57k faces); for 100k-face meshes 0.5-1.5 s (a subdivided bunny, 75k faces; a
subdivided mug, 141k), 4-5 s for an 82k-face icosphere (every axis is continuous; 2 s of it the
diameter's budget) and 5-7 s for a 100k-face 25,000-sided cylinder (sliver faces: long walks).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dclpose.core.mesh import mesh_diameter, triangle_areas
from dclpose.core.ply import Mesh
from dclpose.core.spatial import DiameterBudgetExceeded, extreme_indices, max_pairwise_distance, nearest_distances
from dclpose.core.symmetry import axis_angle_matrix
from dclpose.core.units import MM_PER_M

__all__ = ["SymmetryCandidate", "SymmetryProposal", "detect_symmetries", "DEFAULT_MAX_REL_ERROR"]

#: the bound of tests/test_synth.py on the demo objects' declared symmetries (3 % of the diameter)
DEFAULT_MAX_REL_ERROR = 0.03
MAX_ORDER = 12
#: probe turns of the continuous test: golden-ratio multiples of 2 pi (none a multiple of 2 pi / n, n <= 12)
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
CONTINUOUS_PROBES = tuple(2.0 * math.pi * ((k * _GOLDEN) % 1.0) for k in range(1, 9))
#: prefixes of the query points after which a candidate over the bound stops being measured
_STAGES = (128, 512)
#: the largest finite rotation group in 3-D is the icosahedral one (60 elements)
MAX_GROUP = 60
#: CPU seconds the exact vertex diameter may take before the samples' diameter is used instead
DIAMETER_CPU_S = 2.0
#: side of the grid cubes that find the samples near a point, in sample spacings
GRID_CELL = 1.5
#: steps of the walk from the nearest samples' faces to a closer face sharing a corner
MAX_WALK = 24
#: faces looked at around one vertex in a step of the walk (a cone's apex may have thousands)
MAX_RING = 256
#: points nearer the surface than this fraction of the bound are not walked (their distance is an upper bound)
WALK_ABOVE = 0.05
_SCAN_STEP = math.radians(3.0)


@dataclass(frozen=True)
class SymmetryCandidate:
    """One rotation tried, with its measured error.

    Attributes:
        kind: ``"discrete"`` (a turn) or ``"continuous"`` (every turn about ``axis``).
        axis: unit axis (object frame).
        angle_deg: the turn (discrete), None for continuous.
        centre_mm: the point the axis goes through (object frame, mm).
        max_rel_error: largest transformed-sample-to-surface distance / diameter (for continuous:
            the largest over the probe turns). Where ``complete`` is False the measurement stopped
            once it was over the bound: the true error is larger than the bound, not this value.
        p99_rel_error: the 99th percentile of the same distances (None where not complete).
        complete: all the query points were measured.
        accepted: ``max_rel_error`` is within the bound and the rotation is in the proposal.
        source: where the axis came from (``coordinate axis``, ``principal axis``, ``face normals``,
            ``perpendicular scan``, ``perpendicular``, ``group closure``).
        transform_mm: the 4x4 row-major transform, translation in mm (discrete), else None.
    """

    kind: str
    axis: tuple[float, ...]
    angle_deg: float | None
    centre_mm: tuple[float, ...]
    max_rel_error: float
    p99_rel_error: float | None
    complete: bool
    accepted: bool
    source: str
    transform_mm: tuple[float, ...] | None = None

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class SymmetryProposal:
    """What :func:`detect_symmetries` proposes, in BOP's ``models_info.json`` form (millimetres).

    Attributes:
        symmetries_discrete: flattened row-major 4x4 transforms, translation in mm.
        symmetries_continuous: ``[{"axis": [x, y, z], "offset": [x, y, z] mm}]``.
        candidates: the accepted rotations (each with its error), then the nearest misses.
        diameter_mm: the diameter the errors are relative to.
        max_rel_error: the bound used.
        notes: what a person confirming the proposal should know.
        seconds: wall time of the detection.
    """

    symmetries_discrete: list[list[float]]
    symmetries_continuous: list[dict[str, list[float]]]
    candidates: list[SymmetryCandidate]
    diameter_mm: float
    max_rel_error: float
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def is_symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)

    def models_info_entry(self) -> dict[str, Any]:
        """The symmetry keys of a models_info.json entry (absent where empty, as BOP writes them)."""
        out: dict[str, Any] = {}
        if self.symmetries_discrete:
            out["symmetries_discrete"] = [list(t) for t in self.symmetries_discrete]
        if self.symmetries_continuous:
            out["symmetries_continuous"] = [dict(c) for c in self.symmetries_continuous]
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            **self.models_info_entry(),
            "diameter_mm": self.diameter_mm,
            "max_rel_error": self.max_rel_error,
            "candidates": [c.to_json() for c in self.candidates],
            "notes": list(self.notes),
            "seconds": self.seconds,
        }


# ----------------------------------------------------------------------------- geometry
def _sample_faces(v: np.ndarray, f: np.ndarray, areas: np.ndarray, n: int, rng: np.random.Generator):
    """n area-weighted surface points and the face each lies on (sample_surface's method)."""
    cdf = np.cumsum(areas) / areas.sum()
    face = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(f) - 1)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return np.einsum("nk,nkd->nd", bary, v[f[face]]), face


def _even_samples(dense: np.ndarray, face: np.ndarray, normals: np.ndarray, area: float, n: int, rng):
    """About n of the points ``dense`` (with their faces) without the gaps of random sampling: one
    per cube of side sqrt(area / n) and facing (the sign of the normal's largest component: the two
    sides of a wall thinner than a cube keep a sample each), in random order (every prefix is a
    random subset)."""
    h = math.sqrt(area / n)
    cells = np.floor((dense - dense.min(0)) / h).astype(np.int64)
    nrm = normals[face]
    big = np.argmax(np.abs(nrm), axis=1)
    facing = 2 * big + (nrm[np.arange(len(nrm)), big] > 0)
    _, first = np.unique(np.concatenate([cells, facing[:, None]], axis=1), axis=0, return_index=True)
    keep = rng.permutation(first)
    return dense[keep], face[keep]


def _surface_moments(v: np.ndarray, f: np.ndarray, areas: np.ndarray):
    """(area-weighted centroid (3,), second moment about it (3, 3)) of the surface, exact per triangle."""
    tri = v[f]  # (F, 3, 3)
    s = tri.sum(axis=1)
    total = areas.sum()
    centroid = (areas[:, None] * s).sum(0) / (3.0 * total)
    m = (np.einsum("f,fki,fkj->ij", areas, tri, tri) + np.einsum("f,fi,fj->ij", areas, s, s)) / (12.0 * total)
    return centroid, m - np.outer(centroid, centroid)


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    d = p - (a + t[..., None] * ab)
    return np.sqrt((d * d).sum(-1))


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(...,) exact distance from points p to triangles (a, b, c), all (..., 3); degenerate
    triangles are measured by their edges."""
    ab, ac, ap = b - a, c - a, p - a
    d00, d01, d11 = (ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)
    d20, d21 = (ap * ab).sum(-1), (ap * ac).sum(-1)
    denom = d00 * d11 - d01 * d01
    good = denom > 1e-12 * np.maximum(d00 * d11, 1e-300)
    safe = np.where(good, denom, 1.0)
    bv = (d11 * d20 - d01 * d21) / safe
    bw = (d00 * d21 - d01 * d20) / safe
    inside = good & (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
    n = np.cross(ab, ac)
    plane = np.abs((ap * n).sum(-1)) / np.sqrt(np.where(good, (n * n).sum(-1), 1.0))
    edges = np.minimum(np.minimum(_segment_distance(p, a, b), _segment_distance(p, b, c)), _segment_distance(p, c, a))
    return np.where(inside, plane, edges)


class _TriangleTable:
    """Per-face constants of :func:`point_triangle_distance` in one (F, 19) array (one gather per
    query), so a distance costs three dot products."""

    def __init__(self, tri: np.ndarray):
        a, ab, ac = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        d00, d01, d11 = (ab * ab).sum(1), (ab * ac).sum(1), (ac * ac).sum(1)
        denom = d00 * d11 - d01 * d01
        good = denom > 1e-12 * np.maximum(d00 * d11, 1e-300)
        inv = np.where(good, 1.0 / np.where(good, denom, 1.0), 0.0)
        n = np.cross(ab, ac)
        n = np.where(good[:, None], n / np.where(good, np.linalg.norm(n, axis=1), 1.0)[:, None], 0.0)
        cols = [a, ab, ac, n, d00[:, None], d01[:, None], d11[:, None], inv[:, None], good[:, None]]
        self.t = np.ascontiguousarray(np.concatenate(cols, axis=1), np.float64)

    def distances(self, p: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Distances from points p (..., 3) to faces (...) (broadcast)."""
        t = self.t[faces]
        ap = p - t[..., 0:3]
        d20 = np.einsum("...i,...i->...", ap, t[..., 3:6])
        d21 = np.einsum("...i,...i->...", ap, t[..., 6:9])
        dn = np.einsum("...i,...i->...", ap, t[..., 9:12])
        ap2 = np.einsum("...i,...i->...", ap, ap)
        d00, d01, d11, inv = t[..., 12], t[..., 13], t[..., 14], t[..., 15]
        bv = (d11 * d20 - d01 * d21) * inv
        bw = (d00 * d21 - d01 * d20) * inv
        inside = (t[..., 16] > 0) & (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
        tiny = 1e-300
        s = np.clip(d20 / np.maximum(d00, tiny), 0.0, 1.0)  # edge a-b
        e = ap2 - s * (2.0 * d20 - s * d00)
        s = np.clip(d21 / np.maximum(d11, tiny), 0.0, 1.0)  # edge a-c
        e = np.minimum(e, ap2 - s * (2.0 * d21 - s * d11))
        bc2 = d00 - 2.0 * d01 + d11  # edge b-c, from b: bp . bc = d21 - d20 - ab . bc
        bpbc = d21 - d20 - (d01 - d00)
        s = np.clip(bpbc / np.maximum(bc2, tiny), 0.0, 1.0)
        e = np.minimum(e, ap2 - 2.0 * d20 + d00 - s * (2.0 * bpbc - s * bc2))
        return np.sqrt(np.maximum(np.where(inside, dn * dn, e), 0.0))


def _group_argmin(values: np.ndarray, counts: np.ndarray):
    """(index into values (G,) or -1, minimum (G,) or inf) per group, the values laid out group by
    group with ``counts`` (G,) each."""
    g = len(counts)
    arg = np.full(g, -1, np.int64)
    low = np.full(g, np.inf)
    has = counts > 0
    if not has.any():
        return arg, low
    starts = (np.cumsum(counts) - counts)[has]
    low[has] = np.minimum.reduceat(values, starts)
    owner = np.repeat(np.arange(g), counts)
    hit = np.flatnonzero(values == low[owner])
    first = hit[np.r_[True, owner[hit][1:] != owner[hit][:-1]]]
    arg[owner[first]] = first
    return arg, low


def _gather(ptr_lo: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The concatenated index ranges [lo, lo + count) (a CSR gather)."""
    total = int(counts.sum())
    return np.repeat(ptr_lo - (np.cumsum(counts) - counts), counts) + np.arange(total)


_OFFSETS = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], np.int64)


class _Grid:
    """Points hashed into cubes: the points in the 27 cubes around a query are all the points within
    one cube side of it (and maybe more)."""

    def __init__(self, pts: np.ndarray, cell: float):
        self.pts, self.cell = pts, cell
        self.origin = pts.min(0)
        g = np.floor((pts - self.origin) / cell).astype(np.int64) + 1  # >= 1: the neighbours stay >= 0
        self.dims = g.max(0) + 2
        key = self._key(g)
        self.order = np.argsort(key, kind="stable")
        self.keys = key[self.order]

    def _key(self, g: np.ndarray) -> np.ndarray:
        return (g[..., 0] * self.dims[1] + g[..., 1]) * self.dims[2] + g[..., 2]

    def around(self, x: np.ndarray):
        """(counts (M,), points (n,)): for each query the indices of the points in its 27 cubes,
        laid out query by query."""
        g = np.floor((x - self.origin) / self.cell).astype(np.int64) + 1
        nb = g[:, None, :] + _OFFSETS[None]
        inside = ((nb >= 0) & (nb < self.dims)).all(-1).reshape(-1)
        key = self._key(nb).reshape(-1)
        lo = np.searchsorted(self.keys, key, "left")
        counts = np.where(inside, np.searchsorted(self.keys, key, "right") - lo, 0)
        return counts.reshape(len(x), 27).sum(1), self.order[_gather(lo, counts)]


class _Surface:
    """The reference samples (with their faces), the query points and the face adjacency of a mesh."""

    def __init__(self, v, f, areas, n_reference: int, n_query: int, rng, sure_above: float):
        self.table = _TriangleTable(v[f])
        self.tri = v[f]
        _, vid = np.unique(v, axis=0, return_inverse=True)  # corners matched by position (STL soups too)
        self.face_vid = vid.reshape(-1)[f]
        corners = self.face_vid.reshape(-1)
        order = np.argsort(corners, kind="stable")
        self.ring_faces = order // 3  # faces around each (welded) vertex, grouped by vertex
        self.ring_ptr = np.searchsorted(corners[order], np.arange(int(corners.max()) + 2))
        area = float(areas.sum())
        self.ref, self.ref_face = _sample_faces(v, f, areas, n_reference, rng)
        dense, face = _sample_faces(v, f, areas, 4 * n_query, rng)
        self.query, qface = _even_samples(dense, face, self.table.t[:, 9:12], area, n_query, rng)
        self.query_normals = self.table.t[qface, 9:12]
        self.grid = _Grid(self.ref, GRID_CELL * math.sqrt(area / len(self.ref)))
        # covering radius of the reference samples (with a margin): every surface point has one
        # this near, so a point farther than it + b from every sample is farther than b from the surface
        probe, _ = _sample_faces(v, f, areas, 2000, rng)
        counts, near = self.grid.around(probe)
        diff = probe[np.repeat(np.arange(len(probe)), counts)] - self.ref[near]
        low = np.sqrt(_group_argmin(np.einsum("ij,ij->i", diff, diff), counts)[1])
        far = ~(low <= self.grid.cell)  # not within a cube side: measured exactly
        if far.any():
            low[far] = nearest_distances(probe[far], self.ref)
        self.cover = 1.5 * float(low.max())
        # a point with no sample within this side is certainly farther than sure_above from the surface
        self.coarse = _Grid(self.ref, max(sure_above + self.cover, self.grid.cell))

    def _start(self, x: np.ndarray, nx: np.ndarray):
        """(face (M,), its distance (M,), facing face (M,), its distance (M,), distance to the
        nearest sample (M,)): the closest of the faces of the samples in the grid cubes around each
        point (of the nearest sample's face, by a coarser grid, for a point with no sample within a
        cube side), and the closest of those facing like ``nx`` (inf where none); the nearest
        sample's distance is exact, or inf where it is farther than the coarse grid's side."""
        counts, near = self.grid.around(x)
        owner = np.repeat(np.arange(len(x)), counts)
        diff = x[owner] - self.ref[near]
        _, nearest2 = _group_argmin(np.einsum("ij,ij->i", diff, diff), counts)
        cand = self.ref_face[near]
        dist = self.table.distances(x[owner], cand)
        arg, best = _group_argmin(dist, counts)
        face = np.zeros(len(x), np.int64)
        face[arg >= 0] = cand[arg[arg >= 0]]
        facing = np.einsum("ij,ij->i", self.table.t[cand, 9:12], nx[owner]) > 0
        arg2, best2 = _group_argmin(np.where(facing, dist, np.inf), counts)
        best2[arg2 < 0] = np.inf
        face2 = np.zeros(len(x), np.int64)
        face2[arg2 >= 0] = cand[arg2[arg2 >= 0]]
        nearest = np.sqrt(nearest2)
        far = np.flatnonzero(~(nearest <= self.grid.cell))  # the grid's nearest may not be the nearest
        if len(far):  # the coarse grid: exact up to its cube side, beyond that "farther than the side"
            counts, near = self.coarse.around(x[far])
            owner = np.repeat(far, counts)
            diff = x[owner] - self.ref[near]
            arg, low2 = _group_argmin(np.einsum("ij,ij->i", diff, diff), counts)
            found = arg >= 0
            nearest[far] = np.where(found & (low2 <= self.coarse.cell**2), np.sqrt(low2), np.inf)
            f2 = self.ref_face[near[arg[found]]]
            hit = far[found]
            d2 = self.table.distances(x[hit], f2)
            closer = d2 < best[hit]
            face[hit[closer]], best[hit[closer]] = f2[closer], d2[closer]
            lost = far[~found & ~np.isfinite(best[far])]
            best[lost] = self.coarse.cell - self.cover  # no sample near: at least this far from the surface
        return face, best, face2, best2, nearest

    def distances(self, x: np.ndarray, nx: np.ndarray, walk_above: float, sure_above: float):
        """(distances (M,), sure) from points x (with the normals nx they should meet) to the surface.

        The distance is to the closest of the faces of the samples near the point, then, for the
        points farther than ``walk_above``, of the faces reached by walking to a closer face
        around a corner while there is one, from that face and from the closest facing like ``nx``
        (the right side of a wall thinner than the sampling): never below the true distance, and
        equal to it but where both walks stop in local minima. ``sure``: some point is certainly
        farther than ``sure_above`` (its nearest sample is farther than that plus the covering
        radius); the walks are then skipped.
        """
        face, best, face2, best2, nearest = self._start(x, nx)
        if float(nearest.max()) > sure_above + self.cover:
            return best, True
        m = len(x)
        walk = np.flatnonzero(best > walk_above)  # the others are close enough to the surface already
        second = walk[np.isfinite(best2[walk]) & (face2[walk] != face[walk])]
        who = np.concatenate([walk, second])  # the point each walker measures
        at, d = np.concatenate([face[walk], face2[second]]), np.concatenate([best[walk], best2[second]])
        active = np.arange(len(who))
        for _ in range(MAX_WALK):  # move to a closer face around a corner of the current one while there is one
            if not len(active):
                break
            counts, cand = self._rings(at[active])
            arg, dn = _group_argmin(self.table.distances(x[np.repeat(who[active], counts)], cand), counts)
            better = dn < d[active]
            active = active[better]
            at[active], d[active] = cand[arg[better]], dn[better]
        out = best.copy()
        np.minimum.at(out, who, d)
        assert len(out) == m
        return out, False

    def _rings(self, faces: np.ndarray):
        """(counts (n,), faces): the faces around the corners of each given face (at most MAX_RING
        per corner), laid out face by face."""
        corners = self.face_vid[faces].reshape(-1)
        starts = self.ring_ptr[corners]
        counts = np.minimum(self.ring_ptr[corners + 1] - starts, MAX_RING)
        return counts.reshape(-1, 3).sum(1), self.ring_faces[_gather(starts, counts)]


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    return axis_angle_matrix(axis, angle)


def _canon(axis: np.ndarray) -> np.ndarray:
    """Unit axis with its largest component positive (a line has two directions)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    return -a if a[np.argmax(np.abs(a))] < 0 else a


def _perpendicular_basis(a: np.ndarray):
    """Two unit vectors spanning the plane perpendicular to a, the first the coordinate axis most
    perpendicular to a projected on the plane (so a z-axis gets x, y)."""
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    u = e - (e @ a) * a
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def _normal_clusters(tri: np.ndarray, faces: np.ndarray, max_clusters: int = 6, min_fraction: float = 0.02):
    """Dominant face-normal directions (lines) of the sampled faces: area-weighted modes."""
    t = tri[faces]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    norm = np.linalg.norm(n, axis=1)
    n = n[norm > 0] / norm[norm > 0, None]
    if len(n) == 0:
        return []
    k = np.arange(600) + 0.5  # Fibonacci directions on the sphere (~8 deg apart)
    z = 1.0 - 2.0 * k / 600
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z * z)
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    out: list[np.ndarray] = []
    bins = np.argmax(np.abs(n @ dirs.T), axis=1)  # a line: n and -n in one bin
    left = np.ones(len(n), bool)
    cos10 = math.cos(math.radians(10.0))
    while len(out) < max_clusters and left.any():
        counts = np.bincount(bins[left], minlength=len(dirs))
        best = int(np.argmax(counts))
        if counts[best] < min_fraction * len(n):
            break
        near = left & (np.abs(n @ dirs[best]) >= cos10)
        w, vecs = np.linalg.eigh(n[near].T @ n[near])
        out.append(_canon(vecs[:, -1]))
        left &= np.abs(n @ out[-1]) < cos10
    return out


# ----------------------------------------------------------------------------- the search
class _Search:
    def __init__(self, surface: _Surface, centres: list[np.ndarray], diameter: float, bound: float):
        self.s = surface
        self.centres = centres
        self.d = diameter
        self.bound = bound
        self.n_evals = 0
        #: how far apart the centres are, relative to the diameter
        self.centre_gap = max((float(np.linalg.norm(c - centres[0])) for c in centres), default=0.0) / diameter

    def measure(self, R: np.ndarray, centre: np.ndarray, limit: int | None = None, stop: bool = True):
        """(max rel error, p99 rel error or None, complete) of x -> R (x - c) + c over the query points."""
        q = self.s.query if limit is None else self.s.query[:limit]
        x = (q - centre) @ R.T + centre
        nx = self.s.query_normals[: len(q)] @ R.T
        worst, done = 0.0, 0
        parts = []
        for end in [*[s for s in _STAGES if s < len(x)], len(x)]:
            dist, sure = self.s.distances(
                x[done:end], nx[done:end], WALK_ABOVE * self.bound * self.d, self.bound * self.d
            )
            dist = dist / self.d
            self.n_evals += end - done
            parts.append(dist)
            worst = max(worst, float(dist.max()))
            if sure:  # some point is certainly over the bound, whatever its upper-bound distance says
                worst = max(worst, math.nextafter(self.bound, math.inf))
            done = end
            if stop and (sure or worst > self.bound) and done < len(x):
                return worst, None, False
        all_d = np.concatenate(parts)
        return worst, float(np.percentile(all_d, 99)), limit is None

    def best_centre(self, R: np.ndarray, **kw):
        """The centre with the smaller error (tries the next only while over the bound, and while
        it can be within: moving the centre by c moves the points by at most |(I - R) c| <= 2 |c|)."""
        best = None
        for c in self.centres:
            m = self.measure(R, c, **kw)
            if best is None or m[0] < best[1][0]:
                best = (c, m)
            if m[0] <= self.bound or m[0] - 2.0 * self.centre_gap > self.bound:
                break
        assert best is not None
        return best

    def continuous(self, axis: np.ndarray):
        """(centre, max rel error over the probe turns, p99, complete) of every turn about the axis."""
        best = None
        for c in self.centres:
            worst, p99, complete = 0.0, 0.0, True
            for angle in CONTINUOUS_PROBES:
                e, p, comp = self.measure(_rotation(axis, angle), c)
                worst, complete = max(worst, e), complete and comp
                p99 = max(p99, p) if p is not None else p99
                if worst > self.bound:
                    break
            m = (c, worst, p99 if complete else None, complete and worst <= self.bound)
            if best is None or m[1] < best[1]:
                best = m
            if worst <= self.bound:
                break
        assert best is not None
        return best


def _candidate(kind, axis, angle, centre, m, accepted, source, R=None) -> SymmetryCandidate:
    err, p99, complete = m
    T = None
    if R is not None:
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = (centre - R @ centre) * MM_PER_M
        T = tuple(_clean(x) for x in M.reshape(-1))
    return SymmetryCandidate(
        kind=kind,
        axis=tuple(_clean(x) for x in axis),
        angle_deg=None if angle is None else round(math.degrees(angle), 6),
        centre_mm=tuple(_clean(x * MM_PER_M) for x in centre),
        max_rel_error=float(err),
        p99_rel_error=None if p99 is None else float(p99),
        complete=bool(complete),
        accepted=bool(accepted),
        source=source,
        transform_mm=T,
    )


def _clean(x: float) -> float:
    """Rounds off float noise (1e-9) so axis-aligned results read as 0, 1 and -1."""
    r = round(float(x), 9)
    return 0.0 if r == 0 else r


def _dedupe_axes(axes: list[tuple[np.ndarray, str]], tol_deg: float) -> list[tuple[np.ndarray, str]]:
    out: list[tuple[np.ndarray, str]] = []
    cos_tol = math.cos(math.radians(tol_deg))
    for a, src in axes:
        a = _canon(a)
        if all(abs(float(a @ b)) < cos_tol for b, _ in out):
            out.append((a, src))
    return out


def _same_rotation(A: np.ndarray, B: np.ndarray, tol: float = 0.05) -> bool:
    return float(np.abs(A - B).max()) < tol


def _closure(gens: list[np.ndarray]) -> list[np.ndarray] | None:
    """The rotation group generated (identity first); None if it exceeds MAX_GROUP elements."""
    group = [np.eye(3)]
    frontier = [np.eye(3)]
    while frontier:
        new = []
        for g in frontier:
            for h in gens:
                p = h @ g
                if not any(_same_rotation(p, q) for q in group):
                    u, _, vt = np.linalg.svd(p)  # keep it orthonormal
                    p = u @ vt
                    group.append(p)
                    new.append(p)
                    if len(group) > MAX_GROUP:
                        return None
        frontier = new
    return group


def _axis_angle(R: np.ndarray):
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))
    if angle < 1e-9:
        return np.array([0.0, 0.0, 1.0]), 0.0
    if math.pi - angle < 1e-6:  # a flip: the axis is the eigenvector of eigenvalue +1
        w, vecs = np.linalg.eigh((R + R.T) / 2.0)
        return _canon(vecs[:, -1]), math.pi
    a = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * math.sin(angle))
    return a / np.linalg.norm(a), angle


def detect_symmetries(
    mesh_m: Mesh,
    max_rel_error: float = DEFAULT_MAX_REL_ERROR,
    *,
    n_query: int = 2000,
    n_reference: int = 32000,
    max_order: int = MAX_ORDER,
    diameter_m: float | None = None,
    seed: int = 0,
) -> SymmetryProposal:
    """Proposes the mesh's symmetries (see the module doc); the mesh is in metres, the output in mm.

    Args:
        mesh_m: the object's mesh (metres, any origin; BOP models are centred on the bounding box).
        max_rel_error: the bound on the largest sample-to-surface distance after a symmetry, as a
            fraction of the diameter (0.01 .. 0.03 sensible; the demo objects' test uses 0.03).
        n_query: about how many gap-free surface samples are transformed and measured.
        n_reference: random surface samples that find the faces near a transformed point.
        max_order: the largest n of the 2 pi / n turns tried (>= 2).
        diameter_m: the object's diameter if known (else the exact vertex diameter, or the samples'
            where that takes over DIAMETER_CPU_S).
        seed: the sampling seed (the same seed, the same proposal).
    """
    t0 = time.perf_counter()
    if not 0 < max_rel_error < 0.5:
        raise ValueError(f"max_rel_error must be in (0, 0.5), got {max_rel_error!r}")
    if max_order < 2:
        raise ValueError(f"max_order must be >= 2, got {max_order}")
    if n_query < 100 or n_reference < 1000:
        raise ValueError(f"need n_query >= 100 and n_reference >= 1000, got {n_query} and {n_reference}")
    v = np.asarray(mesh_m.vertices, np.float64).reshape(-1, 3)
    f = np.asarray(mesh_m.faces, np.int64).reshape(-1, 3)
    if len(f) == 0 or not np.isfinite(v).all():
        raise ValueError("the mesh needs finite vertices and at least one face")
    areas = triangle_areas(v, f)
    if not areas.sum() > 0:
        raise ValueError("the mesh has no faces with positive area")
    notes: list[str] = []
    rng = np.random.default_rng(seed)
    lo, hi = v.min(0), v.max(0)
    bbox_centre = (lo + hi) / 2.0
    centroid, moment = _surface_moments(v, f, areas)
    # work relative to the bounding-box centre (rotation centres and samples alike)
    shift = bbox_centre
    vs = v - shift
    if diameter_m is None:
        try:
            diameter_m = mesh_diameter(vs[np.unique(f)], DIAMETER_CPU_S)
        except DiameterBudgetExceeded:  # a finely tessellated round mesh: samples and extreme vertices
            pts = np.concatenate([_sample_faces(vs, f, areas, 2000, rng)[0], vs[extreme_indices(vs)]])
            diameter_m = max_pairwise_distance(pts)
            notes.append(
                f"the exact vertex diameter took over {DIAMETER_CPU_S:g} CPU s: the errors are relative to the "
                "diameter of 2000 surface samples and the extreme vertices (at most slightly smaller)"
            )
    d = float(diameter_m)
    if not d > 0:
        raise ValueError("the mesh has zero diameter")
    surface = _Surface(vs, f, areas, n_reference, n_query, rng, max_rel_error * d)
    centres = [np.zeros(3)]
    if np.linalg.norm(centroid - shift) > 1e-4 * d:
        centres.append(centroid - shift)
    search = _Search(surface, centres, d, max_rel_error)

    # ---- candidate axes
    w, vecs = np.linalg.eigh(moment)
    principal = [vecs[:, i] for i in range(3)]
    scale = max(float(w.max()), 1e-300)
    degenerate_plane = []  # principal axes whose two other moments are equal (revolution / order >= 3)
    for i in range(3):
        j, k = [m for m in range(3) if m != i]
        if abs(w[j] - w[k]) < 0.02 * scale:
            degenerate_plane.append(i)
    isotropic = len(degenerate_plane) == 3
    clusters = _normal_clusters(surface.tri, surface.ref_face[:3000])
    combos = []
    top = clusters[:3]
    for i in range(len(top)):
        for j in range(i + 1, len(top)):
            if abs(float(top[i] @ top[j])) < 0.99:
                combos += [top[i] + top[j], top[i] - top[j]]
    if len(top) == 3:
        combos += [top[0] + s1 * top[1] + s2 * top[2] for s1 in (1, -1) for s2 in (1, -1)]
    raw = [(e, "coordinate axis") for e in np.eye(3)]
    raw += [(p, "principal axis") for p in principal]
    raw += [(c, "face normals") for c in clusters]
    raw += [(c, "face normals (sum)") for c in combos if np.linalg.norm(c) > 1e-6]
    axes = _dedupe_axes(raw, 0.5)

    # ---- rotations about each axis
    tried: list[SymmetryCandidate] = []
    found: list[dict] = []  # {"axis", "order" or "continuous", "centre", "err", "source"}
    for a, src in axes:
        c, err, p99, ok = search.continuous(a)
        if ok:
            found.append({"axis": a, "continuous": True, "centre": c, "err": err, "p99": p99, "source": src})
            tried.append(_candidate("continuous", a, None, c, (err, p99, True), True, src))
            continue
        tried.append(_candidate("continuous", a, None, c, (err, p99, False), False, src))
        best_n, best = 0, None
        for n in range(2, max_order + 1):
            R = _rotation(a, 2.0 * math.pi / n)
            c, m = search.best_centre(R)
            tried.append(_candidate("discrete", a, 2.0 * math.pi / n, c, m, False, src, R))
            if m[0] <= max_rel_error:
                best_n, best = n, (c, m)
        if best is not None:
            found.append({"axis": a, "order": best_n, "centre": best[0], "err": best[1][0], "source": src})

    # ---- one representative per axis line (the smallest error; a coordinate axis wins within 10 % of the bound)
    def rank(it: dict):
        bonus = 0.0 if it["source"] == "coordinate axis" else 0.1 * max_rel_error
        return (not it.get("continuous", False), it["err"] + bonus)

    reps: list[dict] = []
    for item in sorted(found, key=rank):
        if all(abs(float(item["axis"] @ r["axis"])) < math.cos(math.radians(5.0)) for r in reps):
            reps.append(item)

    # ---- flips perpendicular to the axes found, and 2-fold axes in degenerate planes
    flips: list[dict] = [r for r in reps if r.get("order") == 2]
    scan_axes: list[tuple[np.ndarray, int]] = []  # (axis, order of the turns about it; 0: continuous)
    for r in reps:
        scan_axes.append((r["axis"], 0 if r.get("continuous") else int(r["order"])))
    if not isotropic:
        for i in degenerate_plane:
            if all(abs(float(principal[i] @ a)) < 0.999 for a, _ in scan_axes):
                scan_axes.append((principal[i], 1))
    for a, n in scan_axes:
        if any(abs(float(fl["axis"] @ a)) < 0.02 for fl in flips):
            continue  # a perpendicular flip is already known
        u, w2 = _perpendicular_basis(a)
        if n == 0:  # revolution: one perpendicular direction stands for all
            b, src = u, "perpendicular"
        else:  # the flips of a dihedral symmetry of order n repeat every pi / n

            def flip_error(t: float, u=u, w2=w2) -> float:
                R = _rotation(math.cos(t) * u + math.sin(t) * w2, math.pi)
                return search.measure(R, np.zeros(3), limit=_STAGES[0], stop=False)[0]

            thetas = np.arange(0.0, math.pi / n, _SCAN_STEP)
            t_best = float(thetas[int(np.argmin([flip_error(t) for t in thetas]))])
            t_best = _refine(flip_error, t_best, _SCAN_STEP)
            b, src = math.cos(t_best) * u + math.sin(t_best) * w2, "perpendicular scan"
        R = _rotation(b, math.pi)
        c, m = search.best_centre(R)
        tried.append(_candidate("discrete", _canon(b), math.pi, c, m, False, src, R))
        if m[0] <= max_rel_error:
            flips.append({"axis": _canon(b), "order": 2, "centre": c, "err": m[0], "source": src})

    # ---- the proposal
    continuous = [r for r in reps if r.get("continuous")]
    disc_out: list[list[float]] = []
    cont_out: list[dict[str, list[float]]] = []
    accepted: list[SymmetryCandidate] = []
    left_out: list[SymmetryCandidate] = []  # group elements over the bound (object frame already)
    if continuous:
        chosen = continuous[:1]
        if len(continuous) > 1:
            isotropic_axes = [continuous[0]]
            for r in continuous[1:]:
                if all(abs(float(r["axis"] @ s["axis"])) < 0.1 for s in isotropic_axes):
                    isotropic_axes.append(r)
            chosen = isotropic_axes[:3]
            notes.append(
                "sphere-like: the surface is kept by turns about several axes (every rotation about the centre); "
                "BOP's models_info can only list axes, so the proposal lists "
                f"{len(chosen)} perpendicular continuous axes"
            )
        for r in chosen:
            a, c = r["axis"], r["centre"] + shift  # c: a point of the axis, object frame
            offset = c - (c @ a) * a  # the point of the axis nearest the origin
            cont_out.append({"axis": [_clean(x) for x in a], "offset": [_clean(x * MM_PER_M) for x in offset]})
            accepted.append(_candidate("continuous", a, None, c, (r["err"], r["p99"], True), True, r["source"]))
        if len(chosen) == 1:
            perp = [fl for fl in flips if abs(float(fl["axis"] @ chosen[0]["axis"])) < 0.02]
            if perp:
                fl = min(perp, key=lambda it: (it["source"] not in ("coordinate axis",), it["err"]))
                R = _rotation(fl["axis"], math.pi)
                m = search.measure(R, fl["centre"], stop=False)
                cand = _candidate("discrete", fl["axis"], math.pi, fl["centre"] + shift, m, True, fl["source"], R)
                disc_out.append(list(cand.transform_mm or ()))
                accepted.append(cand)
    else:
        gens = [_rotation(r["axis"], 2.0 * math.pi / r["order"]) for r in reps]
        gens += [_rotation(fl["axis"], math.pi) for fl in flips]
        group = _closure(gens) if gens else [np.eye(3)]
        if group is None:
            notes.append(f"the turns found generate more than {MAX_GROUP} rotations: listed as found, not closed")
            group = [np.eye(3), *gens]
        for R in group[1:]:
            a, angle = _axis_angle(R)
            c, m = search.best_centre(R, stop=False)
            ok = m[0] <= max_rel_error
            cand = _candidate("discrete", a, angle, c + shift, m, ok, "group closure", R)
            if ok:
                disc_out.append(list(cand.transform_mm or ()))
                accepted.append(cand)
            else:
                left_out.append(cand)
                notes.append(
                    f"the product turn of {math.degrees(angle):.1f} deg about {np.round(a, 3).tolist()} "
                    f"moves the surface by {m[0]:.1%} of the diameter: left out (the turns found are not a group)"
                )
    if isotropic and not continuous:
        notes.append(
            "all three moments of the surface are equal (a cube-like or sphere-like shape): the axes tried are the "
            "coordinate axes and the dominant face normals; an axis outside those would be missed"
        )
    # the translations in `tried` are about the shifted frame: move them to the object frame
    misses = [_shifted(c, shift) for c in tried if c.max_rel_error > max_rel_error] + left_out
    misses = sorted(misses, key=lambda c: c.max_rel_error)[:12]
    return SymmetryProposal(
        symmetries_discrete=disc_out,
        symmetries_continuous=cont_out,
        candidates=accepted + misses,
        diameter_mm=round(d * MM_PER_M, 9),
        max_rel_error=float(max_rel_error),
        notes=notes,
        seconds=round(time.perf_counter() - t0, 3),
    )


def _shifted(c: SymmetryCandidate, shift: np.ndarray) -> SymmetryCandidate:
    """A candidate measured in the bounding-box frame, in the object frame."""
    from dataclasses import replace

    centre = np.asarray(c.centre_mm) / MM_PER_M + shift
    T = None
    if c.transform_mm is not None:
        M = np.asarray(c.transform_mm, np.float64).reshape(4, 4)
        M[:3, 3] = (centre - M[:3, :3] @ centre) * MM_PER_M
        T = tuple(_clean(x) for x in M.reshape(-1))
    return replace(c, centre_mm=tuple(_clean(x * MM_PER_M) for x in centre), transform_mm=T)


def _refine(fn, t0: float, step: float, iters: int = 10) -> float:
    """Golden-section search for the minimum of fn on [t0 - step, t0 + step]."""
    a, b = t0 - step, t0 + step
    g = _GOLDEN
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = fn(x1), fn(x2)
    for _ in range(iters):
        if f1 < f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - g * (b - a)
            f1 = fn(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + g * (b - a)
            f2 = fn(x2)
    return x1 if f1 < f2 else x2
