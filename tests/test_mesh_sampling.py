"""Surface sampling, colours, farthest point sampling, diameter and bounding box."""

import numpy as np
import pytest

from dclpose.core.mesh import bbox_extents, farthest_point_sample, mesh_diameter, sample_surface, triangle_areas


def unit_cube():
    v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return v, f


def test_points_lie_on_cube_surface():
    v, f = unit_cube()
    pts, col = sample_surface(v, f, 3000, np.random.default_rng(0))
    assert pts.shape == (3000, 3) and col.shape == (3000, 3) and col.dtype == np.float32
    a = np.abs(pts)
    assert np.all(a <= 0.5 + 1e-12)
    np.testing.assert_allclose(a.max(axis=1), 0.5, atol=1e-12)  # on one face each
    np.testing.assert_array_equal(col, 0.5)  # grey without colours
    # Six equal faces get roughly equal shares.
    face_axis = np.argmax(a, axis=1) * 2 + (np.take_along_axis(pts, np.argmax(a, 1)[:, None], 1)[:, 0] > 0)
    counts = np.bincount(face_axis, minlength=6)
    assert np.all(np.abs(counts / 3000 - 1 / 6) < 0.03)


def test_deterministic_for_a_given_rng():
    v, f = unit_cube()
    a = sample_surface(v, f, 100, np.random.default_rng(7))
    b = sample_surface(v, f, 100, np.random.default_rng(7))
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], sample_surface(v, f, 100, np.random.default_rng(8))[0])


def test_area_weighting():
    v = np.array(
        [
            [0, 0, 0],
            [1, 0, 0],
            [0, 1, 0],  # area 0.5
            [5, 0, 0],
            [8, 0, 0],
            [5, 3, 0.0],
        ]
    )  # area 4.5
    f = np.array([[0, 1, 2], [3, 4, 5]])
    np.testing.assert_allclose(triangle_areas(v, f), [0.5, 4.5])
    pts, _ = sample_surface(v, f, 20000, np.random.default_rng(1))
    frac_small = np.mean(pts[:, 0] < 2)
    assert abs(frac_small - 0.1) < 0.01
    # Uniform inside a triangle: the mean of the samples is the centroid.
    np.testing.assert_allclose(pts[pts[:, 0] >= 5].mean(0), [6, 1, 0], atol=0.03)


def test_vertex_colour_interpolation():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    f = np.array([[0, 1, 2]])
    c = np.array([[255, 0, 0], [255, 0, 0], [255, 0, 0]], np.uint8)
    _, col = sample_surface(v, f, 50, np.random.default_rng(0), vertex_colors=c)
    np.testing.assert_allclose(col, np.tile([1, 0, 0], (50, 1)))
    c2 = np.array([[0, 0, 0], [255, 0, 0], [0, 0, 0]], np.uint8)
    pts, col = sample_surface(v, f, 50, np.random.default_rng(0), vertex_colors=c2)
    np.testing.assert_allclose(col[:, 0], pts[:, 0], atol=1e-6)  # red = barycentric weight


def test_texture_lookup_on_a_quad():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = v[:, :2].copy()  # u = x, v = y
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[:2, :2] = (255, 0, 0)  # top-left: red   (v high, u low)
    tex[:2, 2:] = (0, 255, 0)  # top-right: green
    tex[2:] = (0, 0, 255)  # bottom: blue    (v low)
    pts, col = sample_surface(v, f, 4000, np.random.default_rng(3), uv=uv, texture=tex)
    x, y = pts[:, 0], pts[:, 1]
    np.testing.assert_allclose(col[(y > 0.75) & (x < 0.25)], [[1, 0, 0]] * int(np.sum((y > 0.75) & (x < 0.25))))
    np.testing.assert_allclose(col[(y > 0.75) & (x > 0.75)], [[0, 1, 0]] * int(np.sum((y > 0.75) & (x > 0.75))))
    np.testing.assert_allclose(col[y < 0.25], [[0, 0, 1]] * int(np.sum(y < 0.25)))


def test_zero_area_mesh_raises():
    with pytest.raises(ValueError, match="positive area"):
        sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10, np.random.default_rng(0))


def test_farthest_point_sample_picks_extremes():
    rng = np.random.default_rng(0)
    cluster = rng.normal(scale=0.01, size=(1000, 3))
    corners = np.array([[5, 0, 0], [-5, 0, 0], [0, 5, 0], [0, 0, 5.0]])
    pts = np.concatenate([cluster, corners])
    idx = farthest_point_sample(pts, 5, np.random.default_rng(1))
    assert idx.dtype == np.int64 and len(set(idx.tolist())) == 5
    assert set(range(1000, 1004)) <= set(idx.tolist())
    np.testing.assert_array_equal(idx, farthest_point_sample(pts, 5, np.random.default_rng(1)))
    with pytest.raises(ValueError):
        farthest_point_sample(pts, 2000, rng)


def test_diameter_and_bbox():
    v, _ = unit_cube()
    assert mesh_diameter(v) == pytest.approx(np.sqrt(3), abs=1e-12)
    square = np.array([[x, y, 0.0] for x in np.linspace(0, 1, 7) for y in np.linspace(0, 1, 7)])
    assert mesh_diameter(square) == pytest.approx(np.sqrt(2), abs=1e-12)  # coplanar
    line = np.outer(np.linspace(-1, 2, 20), [1.0, 2.0, 2.0])
    assert mesh_diameter(line) == pytest.approx(9.0, abs=1e-12)  # collinear
    pts = np.random.default_rng(0).normal(size=(500, 3))
    brute = np.max(np.linalg.norm(pts[:, None] - pts[None], axis=2))
    assert mesh_diameter(pts) == pytest.approx(brute, abs=1e-12)
    assert mesh_diameter(pts[:3]) == pytest.approx(np.max(np.linalg.norm(pts[:3, None] - pts[None, :3], axis=2)))
    lo, size = bbox_extents(v + [1, 2, 3])
    np.testing.assert_array_equal(lo, [0.5, 1.5, 2.5])
    np.testing.assert_array_equal(size, [1, 1, 1])
