"""The certified approximate diameter (dclpose.core.mesh.approximate_mesh_diameter_m) and how
onboarding uses it: the exact diameter within its CPU budget, else the bracket's upper end with an
``approximate_diameter`` warning; meshes up to 2,000,000 vertices (numpy only, base install)."""

from __future__ import annotations

import functools
import time
import tracemalloc

import numpy as np
import pytest

import dclpose.runtime.onboarding as onboarding
from dclpose.core.mesh import (
    DIAMETER_MAX_GAP,
    approximate_mesh_diameter_m,
    estimate_mesh_diameter_m,
    mesh_diameter,
    width_directions,
)
from dclpose.core.ply import Mesh
from dclpose.runtime.errors import PoseError


def brute_diameter(p: np.ndarray) -> float:
    p = np.asarray(p, np.float64)
    return float(max(np.sqrt(((p[i : i + 256, None] - p[None]) ** 2).sum(-1)).max() for i in range(0, len(p), 256)))


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def uv_sphere(side: int, radius: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere of side x side vertices (every vertex on the hull), faces of the grid."""
    th, ph = np.meshgrid(
        np.linspace(0.01, np.pi - 0.01, side), np.linspace(0, 2 * np.pi, side, endpoint=False), indexing="ij"
    )
    v = radius * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    r, c = np.meshgrid(np.arange(side - 1), np.arange(side), indexing="ij")
    a, b = r * side + c, r * side + (c + 1) % side
    d, e = a + side, b + side
    f = np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, d], -1).reshape(-1, 3)])
    return v, f


@functools.lru_cache(maxsize=1)
def clouds():
    """(name, points in metres, exact diameter): random clouds, boxes, spheres, thin needles and a
    dome, each rotated at random and moved off the origin."""
    rng = np.random.default_rng(1234)
    out = []
    for k in range(3):
        out.append((f"gaussian{k}", rng.normal(size=(2000, 3)) * [0.1, 0.03, 0.002]))
        out.append((f"uniform{k}", rng.uniform(-0.05, 0.05, size=(2000, 3))))
    g = np.linspace(-1, 1, 12)
    box = np.array([[x, y, z] for x in g for y in g for z in g if max(abs(x), abs(y), abs(z)) == 1])
    out.append(("box", box * [0.04, 0.03, 0.01]))
    out.append(("cube_corners", np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * 0.03))
    s = rng.normal(size=(3000, 3))
    out.append(("sphere", 0.05 * s / np.linalg.norm(s, axis=1, keepdims=True)))
    out.append(("uv_sphere", uv_sphere(40)[0]))
    t = rng.uniform(0, 1, size=(1500, 1))
    out.append(("needle", t * [0.2, 0, 0] + rng.normal(scale=1e-6, size=(1500, 3))))
    out.append(("needle_two_points", np.array([[0.0, 0.0, 0.0], [0.3, 1e-9, 0.0]])))
    dome = s[s[:, 2] > 0]
    out.append(("dome", 0.05 * dome / np.linalg.norm(dome, axis=1, keepdims=True)))
    out = [(n, (p @ random_rotation(rng).T) + rng.uniform(-1, 1, 3)) for n, p in out]
    return tuple((n, p, mesh_diameter(p)) for n, p in out)


def test_the_directions_cover_every_direction_within_their_proven_radius():
    d, cos_cover = width_directions()
    assert d.shape == (768, 3) and not d.flags.writeable and not cos_cover.flags.writeable
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-15)
    assert 1.0 / cos_cover.min() - 1.0 <= 0.00270 < DIAMETER_MAX_GAP  # the promised gap, with room
    u = np.random.default_rng(0).normal(size=(20_000, 3))
    u = np.concatenate([u, np.eye(3), [[1, 1, 1], [1, -1, 0]]])  # plus face centres, edges, corners
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    # every u is within its cell's radius of that cell's direction, up to sign
    for s in range(0, len(u), 2000):
        assert (np.abs(u[s : s + 2000] @ d.T) - cos_cover[None]).max(axis=1).min() >= -1e-15
    # the stated radius is each cell's own: its corners (the cell's farthest directions) are on the rim
    d1, c1 = width_directions(1)
    assert len(d1) == 3 and np.allclose(np.abs(d1), np.eye(3)) and np.allclose(c1, 1 / np.sqrt(3))


@pytest.mark.parametrize("ball", [True, False], ids=["ball", "widths"])
def test_the_bracket_holds_the_exact_diameter_within_the_gap(ball):
    for name, p, exact in clouds():
        if ball:  # once: the exact diameter is the brute-force one
            assert exact == pytest.approx(brute_diameter(p), rel=1e-12), name
        est = approximate_mesh_diameter_m(p, ball=ball)
        assert not est.exact and est.diameter_m == est.upper_m, name
        assert est.lower_m <= exact <= est.upper_m, (name, est, exact)
        assert est.upper_m / est.lower_m - 1 <= DIAMETER_MAX_GAP and est.relative_gap <= DIAMETER_MAX_GAP, name
        if not ball:
            assert est.method == "widths" and est.n_directions == 768, name


def test_a_round_but_asymmetric_mesh_takes_the_width_bound():
    shapes = {n: (p, exact) for n, p, exact in clouds()}
    p, exact = shapes["dome"]  # a half sphere: the ball about its box centre or centroid is 12 % loose
    est = approximate_mesh_diameter_m(p)
    assert est.method == "widths" and est.lower_m <= exact <= est.upper_m
    assert 0 < est.relative_gap <= DIAMETER_MAX_GAP
    sphere = approximate_mesh_diameter_m(shapes["sphere"][0])  # centrally symmetric: the ball is tight
    assert sphere.method == "ball" and sphere.relative_gap < 1e-3


def test_degenerate_and_invalid_vertices():
    assert approximate_mesh_diameter_m(np.zeros((1, 3))).diameter_m == 0.0
    assert approximate_mesh_diameter_m(np.ones((50, 3))).diameter_m == 0.0
    two = approximate_mesh_diameter_m(np.array([[0.0, 0, 0], [0.3, 0.4, 0]]))
    assert two.lower_m == pytest.approx(0.5, rel=1e-15) and two.lower_m <= 0.5 <= two.upper_m
    with pytest.raises(ValueError, match="finite"):
        approximate_mesh_diameter_m(np.array([[0.0, 0, 0], [np.nan, 0, 0]]))


def test_projections_are_chunked_not_one_n_by_k_matrix():
    p = np.random.default_rng(3).normal(size=(100_000, 3))
    p = 0.05 * p / np.linalg.norm(p, axis=1, keepdims=True)  # on a sphere: no vertex filtered out
    tracemalloc.start()
    est = approximate_mesh_diameter_m(p, ball=False)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert est.method == "widths" and est.lower_m <= 0.1 <= est.upper_m
    assert peak < 30 * 2**20, peak  # the (100k x 768) float64 projections alone would be 590 MiB
    small = approximate_mesh_diameter_m(p, ball=False, chunk_elements=1000)  # other blocks: the same bounds
    assert small.lower_m == est.lower_m and small.upper_m == pytest.approx(est.upper_m, rel=1e-14)  # (BLAS rounding)


def test_the_exact_path_is_unchanged_within_the_budget():
    rng = np.random.default_rng(5)
    for p in (rng.normal(size=(3000, 3)), uv_sphere(12)[0], rng.normal(size=(2, 3))):
        est = estimate_mesh_diameter_m(p, 20.0)
        assert est.exact and est.method == "exact" and est.n_directions == 0
        assert est.diameter_m == est.lower_m == est.upper_m == mesh_diameter(p)  # bit for bit
        assert est.diameter_m == pytest.approx(brute_diameter(p), rel=1e-12)
    over = estimate_mesh_diameter_m(p, -1.0)  # no search time at all: the bracket
    assert not over.exact and over.lower_m <= mesh_diameter(p) <= over.upper_m


def box_mesh_m(size_m: float = 0.08) -> Mesh:
    from mesh_fixtures import box_mesh_mm

    v, f = box_mesh_mm(size_m, size_m, size_m, np.float64)
    return Mesh(v, f.astype(np.int64))


def test_the_warning_is_there_iff_the_diameter_is_approximate(monkeypatch):
    d, warnings = onboarding.check_mesh_m(box_mesh_m(), "m")
    assert d == pytest.approx(0.08 * 3**0.5, rel=1e-15)
    assert "approximate_diameter" not in {w["code"] for w in warnings}
    monkeypatch.setattr(onboarding, "DIAMETER_CPU_S", -1.0)  # every exact search is over budget
    d, warnings = onboarding.check_mesh_m(box_mesh_m(), "m")
    (w,) = [w for w in warnings if w["code"] == "approximate_diameter"]
    assert 0.08 * 3**0.5 <= d <= 0.08 * 3**0.5 * (1 + DIAMETER_MAX_GAP)
    assert "certified bracket" in w["message"] and "decimate" in w["message"]
    assert [w["code"] for w in warnings][0] == "unseen_object"


def test_a_two_million_vertex_sphere_is_accepted_in_bounded_time():
    v, f = uv_sphere(1414)  # 1,999,396 vertices, every one on the hull: the exact search's worst case
    assert len(v) <= onboarding.MAX_VERTICES == 2_000_000
    t0 = time.thread_time()
    d, warnings = onboarding.check_mesh_m(Mesh(v, f), "mm")
    cpu_s = time.thread_time() - t0
    assert "approximate_diameter" in {w["code"] for w in warnings}
    # the UV sphere's farthest pair is two antipodal vertices, 2 r apart (to rounding)
    assert 0.1 * (1 - 1e-12) <= d <= 0.1 * (1 + DIAMETER_MAX_GAP)
    assert cpu_s < 4 * onboarding.DIAMETER_CPU_S + 10, cpu_s  # ~3 s here; was a refusal after 20 s


def test_the_vertex_cap_is_2_million_with_a_clear_refusal_above():
    v = np.zeros((2_000_001, 3))
    v[:3] = [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]
    with pytest.raises(PoseError) as e:
        onboarding.check_mesh_m(Mesh(v, np.array([[0, 1, 2]])), "m")
    assert e.value.kind == "bad_mesh" and e.value.field == "mesh"
    assert "2,000,001 vertices, over the limit of 2,000,000" in str(e.value)
