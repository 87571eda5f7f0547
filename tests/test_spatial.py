"""dclpose.core.spatial (numpy only) against scipy's cKDTree / cdist, and the metrics without scipy."""

import builtins

import numpy as np
import pytest

from dclpose.core import metrics as M
from dclpose.core.mesh import mesh_diameter
from dclpose.core.rotations import quat_wxyz_to_matrix
from dclpose.core.spatial import max_pairwise_distance, nearest_distances

scipy_spatial = pytest.importorskip("scipy.spatial", reason="scipy is not installed (the `cv` extra)")
from scipy.spatial.distance import cdist  # noqa: E402


def point_sets():
    rng = np.random.default_rng(11)
    sphere = rng.normal(size=(3000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    box = rng.uniform(-1, 1, (8000, 3))
    box[np.arange(len(box)), rng.integers(0, 3, len(box))] = rng.choice([-1.0, 1.0], len(box))
    return {
        "normal": rng.normal(size=(700, 3)),
        "sphere": sphere * 0.07,
        "box_surface": box * [0.03, 0.05, 0.11],
        "elongated": rng.normal(size=(5000, 3)) * [1e-3, 1e-2, 2.0],
        "flat": np.c_[rng.uniform(size=(900, 2)), np.zeros(900)],
        "line": np.outer(np.linspace(-1, 2, 300), [1.0, 2.0, 2.0]),
        "duplicates": np.repeat(rng.normal(size=(40, 3)), 30, axis=0),
        "integer_grid": np.stack(np.meshgrid(*[np.arange(12.0)] * 3), -1).reshape(-1, 3),
        "far_offset": rng.normal(size=(800, 3)) * 0.05 + [1e3, -2e3, 5e2],
        "two": np.array([[0.0, 0, 0], [1e-9, 0, 0]]),
        "one": np.array([[1.0, 2.0, 3.0]]),
    }


def cdist_max(p: np.ndarray) -> float:
    return max(float(cdist(p[s : s + 1000], p).max()) for s in range(0, len(p), 1000))


@pytest.mark.parametrize("name", sorted(point_sets()))
def test_max_pairwise_distance_equals_cdist(name):
    p = point_sets()[name]
    ref = cdist_max(p)
    assert max_pairwise_distance(p) == ref
    assert mesh_diameter(p) == ref


def test_max_pairwise_distance_in_other_dimensions_and_edge_cases():
    rng = np.random.default_rng(5)
    for d in (1, 2, 5):
        p = rng.normal(size=(600, d))
        assert max_pairwise_distance(p) == float(cdist(p, p).max())
    assert max_pairwise_distance(np.zeros((0, 3))) == 0.0
    assert max_pairwise_distance(np.ones((5, 3))) == 0.0
    with pytest.raises(ValueError, match="finite"):
        max_pairwise_distance(np.array([[0.0, 0, 0], [np.nan, 0, 0]]))
    with pytest.raises(ValueError, match="shape"):
        max_pairwise_distance(np.zeros(3))


@pytest.mark.parametrize("name", ["normal", "sphere", "box_surface", "flat", "duplicates", "far_offset"])
def test_nearest_distances_equal_ckdtree(name):
    p = point_sets()[name]
    rng = np.random.default_rng(1)
    q = p[rng.integers(0, len(p), 512)] + rng.normal(scale=0.01, size=(512, 3))
    ref = scipy_spatial.cKDTree(p).query(q, k=1)[0]
    got = nearest_distances(q, p)
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(nearest_distances(q, p, chunk_elements=len(p) * 7 + 3), ref)  # ragged chunks
    assert np.all(nearest_distances(p[:50], p) == 0.0)


def test_nearest_distances_checks_its_input():
    with pytest.raises(ValueError, match="empty"):
        nearest_distances(np.zeros((2, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="same dimension"):
        nearest_distances(np.zeros((2, 3)), np.zeros((4, 2)))
    assert nearest_distances(np.zeros((0, 3)), np.zeros((4, 3))).shape == (0,)


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    R = quat_wxyz_to_matrix(rng.normal(size=(n, 4)))  # uniform rotations (normalised inside)
    return R, rng.normal(scale=0.05, size=(n, 3)) + [0, 0, 0.6]


def test_metrics_give_the_same_adds_and_chamfer_without_scipy(monkeypatch):
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(1500, 3)) * [0.02, 0.04, 0.06]
    R, t = _poses(6, 3)
    with_scipy = [M.adds_m(R[i], t[i], R[0], t[0], pts) for i in range(6)]
    cd = M.chamfer_distance_m(pts, pts[:700] + 0.001)
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name.split(".")[0] == "scipy":
            raise ImportError(f"no module named {name!r} (blocked by the test)")
        return real_import(name, *args, **kwargs)

    calls = []

    def spy(query, points):
        calls.append(len(query))
        return nearest_distances(query, points)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    monkeypatch.setattr(M, "nearest_distances", spy)
    with pytest.raises(ImportError):
        import scipy.spatial  # noqa: F401  (the block works)
    assert [M.adds_m(R[i], t[i], R[0], t[0], pts) for i in range(6)] == with_scipy
    assert M.chamfer_distance_m(pts, pts[:700] + 0.001) == cd
    assert calls == [1500] * 6 + [1500, 700]  # the numpy fallback gave every distance
    assert with_scipy[0] == 0.0


def _ring(n, rng, noise=0.0):
    """A torus-like ring (the shape the radial pre-filter prunes to its outer rim)."""
    u, v = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 2 * np.pi, n)
    p = np.stack([(0.1 + 0.03 * np.cos(v)) * np.cos(u), (0.1 + 0.03 * np.cos(v)) * np.sin(u), 0.03 * np.sin(v)], 1)
    return p + noise * rng.standard_normal(p.shape)


@pytest.mark.parametrize("seed", range(6))
def test_the_radial_filter_keeps_the_exact_diameter_against_brute_force(seed):
    """Small sets (brute force is cheap) of the shapes the filter prunes hardest: rings, a cylinder's
    rims, an off-centre cloud and exact ties (a regular polygon): bit-equal to the brute-force max."""
    rng = np.random.default_rng(seed)
    k = np.arange(12) * (2 * np.pi / 12)
    sets = [
        _ring(1500, rng),
        _ring(1500, rng, 1e-4),
        np.concatenate([_ring(800, rng) * [1, 1, 0.1], rng.normal(0, 0.01, (300, 3))]),
        rng.normal(0, 1, (1200, 3)) * [5, 1, 0.2] + [100, -3, 7],
        np.stack([np.cos(k), np.sin(k), np.zeros(12)], 1),  # ties: 6 farthest pairs
        np.repeat(rng.normal(0, 1, (50, 3)), 4, axis=0),
    ]  # duplicated points
    for p in sets:
        assert max_pairwise_distance(p) == cdist_max(p)


def test_the_diameter_of_a_large_ring_is_fast():
    import time

    p = _ring(300_000, np.random.default_rng(0))
    t0 = time.process_time()
    d = max_pairwise_distance(p)
    assert time.process_time() - t0 < 20  # about 1 s here; a 100k torus took 5.7 s before the radial filter
    assert 0.2599 < d <= 0.26


def test_the_diameter_search_stops_at_its_cpu_budget():
    from dclpose.core.spatial import DiameterBudgetExceeded

    i = np.arange(20_000) + 0.5  # a Fibonacci sphere: every point on the hull, nothing pruned
    phi, th = np.arccos(1 - 2 * i / len(i)), np.pi * (1 + 5**0.5) * i
    p = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    with pytest.raises(DiameterBudgetExceeded):
        max_pairwise_distance(p, max_cpu_s=-1.0)
    small = p[::100]
    assert max_pairwise_distance(small, max_cpu_s=60.0) == cdist_max(small)


def test_nearest_other_distances_equals_the_brute_force_loop():
    from dclpose.core.spatial import nearest_other_distances

    rng = np.random.default_rng(5)
    p = rng.normal(size=(300, 3)) * 0.05 + 10.0  # far from the origin: where the expanded form cancels
    expect = np.array([min(np.linalg.norm(p[i] - p[j]) for j in range(len(p)) if j != i) for i in range(len(p))])
    got = nearest_other_distances(p, chunk_elements=1000)
    assert np.allclose(got, expect, rtol=0, atol=1e-12)
    assert nearest_other_distances(np.array([[0.0, 0, 0], [0, 0, 0], [1, 0, 0]]))[0] == 0.0  # duplicates


def test_the_gemm_nearest_distances_equal_the_exact_ones_far_from_the_origin():
    from dclpose.core.spatial import nearest_distances_gemm

    rng = np.random.default_rng(11)
    for offset in (0.0, 0.8, 1e3):  # 1 km: the uncentred expanded form would lose millimetres here
        q = rng.normal(size=(300, 3)) * 0.05 + offset
        p = rng.normal(size=(200, 3)) * 0.05 + offset
        np.testing.assert_allclose(nearest_distances_gemm(q, p), nearest_distances(q, p), rtol=0, atol=1e-12)
    assert np.all(nearest_distances_gemm(p[:20], p) == 0.0)  # a point of the cloud: exactly 0
    with pytest.raises(ValueError, match="empty"):
        nearest_distances_gemm(q, np.zeros((0, 3)))


def test_fraction_within_decides_every_point_as_the_exact_distances_do():
    from dclpose.core.spatial import fraction_within

    rng = np.random.default_rng(12)
    for offset in (0.0, 0.6, 1e3):
        p = rng.normal(size=(512, 3)) * 0.04 + offset
        q = rng.normal(size=(400, 3)) * 0.05 + offset
        for r in (0.001, 0.004, 0.02):
            exact = float(np.mean(nearest_distances(q, p) <= r))
            assert fraction_within(q, p, r) == exact
    # points at the radius to within float64 rounding: float32 cannot tell them apart, float64 can
    p = rng.normal(size=(300, 3)) * 0.04 + 0.5
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = 0.003
    q = p[:200] + d * (r * (1.0 + rng.choice([-1e-9, 1e-9], size=200)))[:, None]
    exact = float(np.mean(nearest_distances(q, p) <= r))
    assert 0.0 < exact < 1.0
    assert fraction_within(q, p, r) == exact


def test_fraction_within_handles_empty_and_non_finite_queries():
    from dclpose.core.spatial import fraction_within

    p = np.array([[0.0, 0, 0], [1, 0, 0]])
    assert fraction_within(np.zeros((0, 3)), p, 0.1) == 0.0
    q = np.array([[0.0, 0, 0.05], [np.nan, 0, 0], [np.inf, 0, 0], [1e30, 0, 0]])
    assert fraction_within(q, p, 0.1) == 0.25  # only the first is within; NaN is never within
    with pytest.raises(ValueError, match="empty"):
        fraction_within(q, np.zeros((0, 3)), 0.1)
