"""dclpose.core.icp: the robust point-to-plane ICP after the network (numpy only).

Synthetic partial views: a dense area-weighted surface sample of a mesh, posed in front of a
camera, back faces culled and self-occlusion resolved per pixel (a point z-buffer), with depth
noise along the viewing rays and, where asked, background points (a plane behind the object, or a
surface bled in on one side of its silhouette). The start pose is the true one perturbed by a few
mm and degrees, as the network's would be.
"""

import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest
from mesh_fixtures import box_mesh_mm

from dclpose.core.icp import (
    REASONS,
    IcpParams,
    build_icp_model,
    build_icp_model_from_points,
    refine_pose,
    refine_poses,
)
from dclpose.core.mesh import triangle_areas
from dclpose.core.rotations import axis_angle_to_matrix, geodesic_angle_deg
from dclpose.core.spatial import nearest_distances

ROOT = Path(__file__).resolve().parents[1]
DEMO_MESH = ROOT / "artifacts" / "demo" / "models" / "obj_000001.ply"  # the duck, committed
F_PX = 600.0


def box_mesh(half=(0.04, 0.03, 0.02)):
    return box_mesh_mm(*(2 * np.asarray(half, np.float64)), np.float64)


def cylinder_mesh(r=0.03, h=0.05, n=64):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    v = np.vstack([np.c_[ring, np.full(n, -h / 2)], np.c_[ring, np.full(n, h / 2)], [[0, 0, -h / 2], [0, 0, h / 2]]])
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return v, np.array(f)


def demo_mesh():
    assert DEMO_MESH.is_file(), f"{DEMO_MESH} is committed with the demo artefacts"
    from dclpose.core.feature_cache import load_mesh_m

    m = load_mesh_m(DEMO_MESH)
    return m.vertices, m.faces


MESHES = {"box": box_mesh, "cylinder": cylinder_mesh, "duck": demo_mesh}


def diameter(v):
    from dclpose.core.mesh import mesh_diameter

    return mesh_diameter(v)


def view(v, f, R, t, rng, n_points=1000, noise_m=0.3e-3, n_dense=150_000):
    """(n_points, 3) visible camera-frame points of the mesh at (R, t), one per pixel, with noise."""
    areas = triangle_areas(v, f)
    face = np.minimum(np.searchsorted(np.cumsum(areas) / areas.sum(), rng.random(n_dense)), len(f) - 1)
    r1, r2 = np.sqrt(rng.random(n_dense)), rng.random(n_dense)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    pts = np.einsum("nk,nkd->nd", bary, v[f[face]]) @ R.T + t
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    nrm = np.cross(b - a, c - a)
    if np.einsum("ij,ij->", a, np.cross(b, c)) < 0:  # inward winding
        nrm = -nrm
    front = np.einsum("ij,ij->i", nrm[face] @ R.T, pts) < 0
    pts = pts[front]
    pix = np.rint(F_PX * pts[:, 1] / pts[:, 2]).astype(np.int64) * 100_000 + np.rint(
        F_PX * pts[:, 0] / pts[:, 2]
    ).astype(np.int64)
    order = np.lexsort((pts[:, 2], pix))
    first = np.ones(len(order), bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    vis = pts[order[first]]
    vis = vis[rng.choice(len(vis), n_points, replace=len(vis) < n_points)]
    return vis + vis / np.linalg.norm(vis, axis=1, keepdims=True) * rng.normal(0, noise_m, (len(vis), 1))


def with_outliers(pts, kind, fraction, rng):
    """Adds background points: a plane 3 cm behind the object, or a surface bled in on its left side."""
    n = int(round(fraction / (1 - fraction) * len(pts)))
    u, w = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2]
    if kind == "plane_behind":
        z = np.full(n, pts[:, 2].max() + 0.03)
        uu = rng.uniform(u.min() - 0.2 * np.ptp(u), u.max() + 0.2 * np.ptp(u), n)
        ww = rng.uniform(w.min() - 0.2 * np.ptp(w), w.max() + 0.2 * np.ptp(w), n)
    else:  # "side_bleed": a band left of the silhouette, on a surface 1-2 cm behind the object's front
        uu = rng.uniform(u.min() - 0.25 * np.ptp(u), u.min() + 0.05 * np.ptp(u), n)
        ww = rng.uniform(w.min(), w.max(), n)
        z = pts[:, 2].min() + 0.015 + 0.2 * (uu - uu.min())
    out = np.stack([uu * z, ww * z, z], 1)
    return np.vstack([pts, out])


def scene(rng, name=None, distance=0.6):
    """A random pose in front of the camera. A box must show three faces and a cylinder its side and
    a cap: with fewer, a translation is not determined by the geometry at all (the ICP then keeps
    the start's value there, rightly, and the test could not tell the truth from it)."""
    from dclpose.core.rotations import random_rotations

    while True:
        R = random_rotations(1, rng)[0]
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), distance])
        d = np.abs(R.T @ (t / np.linalg.norm(t)))  # the viewing direction in the object frame
        if name == "box" and d.min() < 0.3 or name == "cylinder" and not 0.3 < d[2] < 0.9:
            continue
        return R, t


def perturb(R, t, rng, deg=3.0, mm=4.0):
    a = rng.normal(size=3)
    d = rng.normal(size=3)
    return (axis_angle_to_matrix(a / np.linalg.norm(a) * np.deg2rad(deg)) @ R, t + d / np.linalg.norm(d) * mm / 1e3)


@pytest.fixture(scope="module")
def models():
    out = {}
    for name, make in MESHES.items():
        v, f = make()
        out[name] = (v, f, build_icp_model(v, f, diameter(v)))
    return out


# ----------------------------------------------------------------------------- the lookup
@pytest.mark.parametrize("name", sorted(MESHES))
def test_nearest_lookup_agrees_with_brute_force_within_the_voxel(models, name):
    _, _, m = models[name]
    rng = np.random.default_rng(1)
    near = m.points[rng.choice(len(m.points), 3000)] + rng.normal(0, 0.003, (3000, 3))
    lo, hi = m.origin, m.origin + np.array(m.grid.shape) * m.voxel
    inside = rng.uniform(lo, hi, (3000, 3))
    outside = rng.uniform(lo - 0.05, hi + 0.05, (3000, 3))
    for q, tol in ((near, m.voxel), (inside, 1.5 * m.voxel), (outside, None)):
        idx, d2 = m.nearest(q)
        ref = nearest_distances(q, m.points)
        np.testing.assert_allclose(d2, ((m.points[idx] - q) ** 2).sum(1), rtol=1e-12, atol=1e-18)
        err = np.sqrt(d2) - ref
        assert err.min() >= -1e-12  # an actual model point: never nearer than the nearest
        if tol is not None:
            assert err.max() <= tol, (name, err.max() / m.voxel)
            assert np.mean(err <= 0.25 * m.voxel) > 0.97
    assert m.nbytes < 8e6 and m.oriented and m.source == "mesh"
    assert m.spacing_m < 0.03 * m.diameter_m  # a dense surface sample


# ----------------------------------------------------------------------------- refinement
@pytest.mark.parametrize("outliers", [None, "plane_behind", "side_bleed"])
@pytest.mark.parametrize("name", sorted(MESHES))
def test_recovers_a_perturbed_pose_from_a_partial_view(models, name, outliers):
    v, f, m = models[name]
    rng = np.random.default_rng(zlib.crc32(f"{name}-{outliers}".encode()))
    worst = []
    for _ in range(3):
        R, t = scene(rng, name)
        pts = view(v, f, R, t, rng)
        if outliers:
            pts = with_outliers(pts, outliers, 0.15, rng)
        R0, t0 = perturb(R, t, rng)
        res = refine_pose(m, pts, R0, t0)
        assert res.applied and res.reason is None, res
        assert res.residual_after_mm < res.residual_before_mm
        assert 0 < res.iterations <= IcpParams().max_iterations
        te = np.linalg.norm(res.t - t) * 1e3
        re = float(geodesic_angle_deg(res.R, R))
        if name == "cylinder":  # continuous symmetry about z: compare the axis, not the angle about it
            re = float(np.degrees(np.arccos(np.clip(res.R[:, 2] @ R[:, 2], -1, 1))))
        worst.append((te, re))
        assert abs(res.moved_mm - np.linalg.norm(res.t - t0) * 1e3) < 1e-9
        assert res.inlier_fraction > (0.8 if outliers else 0.9)
        np.testing.assert_allclose(res.R @ res.R.T, np.eye(3), atol=1e-12)
    te, re = np.max(worst, axis=0)
    assert te < 0.5 and re < 0.3, (name, outliers, worst)


def test_continuous_symmetry_keeps_the_angle_about_the_axis(models):
    """Point-to-plane has no say about the rotation about a cylinder's axis: it must not spin there."""
    v, f = cylinder_mesh(n=360)  # facets 1 deg apart: a near-continuous symmetry (64 facets lock in)
    m = build_icp_model(v, f, diameter(v))
    rng = np.random.default_rng(7)
    for _ in range(3):
        R, t = scene(rng, "cylinder")
        pts = view(v, f, R, t, rng, noise_m=1e-3)
        spin = axis_angle_to_matrix(np.array([0.0, 0.0, np.deg2rad(25.0)]))  # about the object's own axis
        R0, t0 = perturb(R @ spin, t, rng, deg=2.0, mm=3.0)
        res = refine_pose(m, pts, R0, t0)
        assert res.applied
        axis_err = np.degrees(np.arccos(np.clip(res.R[:, 2] @ R[:, 2], -1, 1)))
        assert axis_err < 0.3 and np.linalg.norm(res.t - t) * 1e3 < 0.5
        # the angle about the axis stays the start's (25 deg from the truth)
        Rrel = R.T @ res.R
        about = np.degrees(np.arctan2(Rrel[1, 0], Rrel[0, 0]))
        Rrel0 = R.T @ R0
        about0 = np.degrees(np.arctan2(Rrel0[1, 0], Rrel0[0, 0]))
        assert abs(about - about0) < 0.2, (about, about0)


def test_a_model_from_points_alone_refines_too(models):
    v, f, mesh_model = models["box"]
    m = build_icp_model_from_points(mesh_model.points[::3], mesh_model.diameter_m)
    assert m.source == "points" and not m.oriented
    rng = np.random.default_rng(3)
    R, t = scene(rng, "box")
    pts = view(v, f, R, t, rng)
    R0, t0 = perturb(R, t, rng)
    res = refine_pose(m, pts, R0, t0)
    assert res.applied
    assert np.linalg.norm(res.t - t) * 1e3 < 1.0 and geodesic_angle_deg(res.R, R) < 0.5


# ----------------------------------------------------------------------------- guard rails
def _unchanged(res, R0, t0, reason):
    assert not res.applied and res.reason == reason and reason in REASONS
    assert np.array_equal(res.R, R0) and np.array_equal(res.t, t0)
    assert res.moved_mm == 0.0 and res.moved_deg == 0.0


def test_guard_rails_keep_the_input_pose(models):
    v, f, m = models["box"]
    rng = np.random.default_rng(11)
    R, t = scene(rng, "box")
    pts = view(v, f, R, t, rng)
    R0, t0 = perturb(R, t, rng, deg=4.0, mm=4.0)
    # garbage: points anywhere in a 30 cm box around the object, or a pose half a metre off
    garbage = t + rng.uniform(-0.15, 0.15, (1000, 3))
    _unchanged(refine_pose(m, garbage, R0, t0), R0, t0, "few_inliers")
    _unchanged(refine_pose(m, pts, R0, t0 + [0.5, 0, 0]), R0, t0 + [0.5, 0, 0], "few_inliers")
    # invalid inputs
    bad = pts.copy()
    bad[3] = np.nan
    _unchanged(refine_pose(m, bad, R0, t0), R0, t0, "invalid_input")
    _unchanged(refine_pose(m, pts, 2 * R0, t0), 2 * R0, t0, "invalid_input")
    _unchanged(refine_pose(m, pts[:5], R0, t0), R0, t0, "too_few_points")
    # the bounds on the move, and a residual that must not grow
    _unchanged(refine_pose(m, pts, R0, t0, IcpParams(max_move_fraction=0.01)), R0, t0, "moved_too_far")
    _unchanged(refine_pose(m, pts, R0, t0, IcpParams(max_rotation_deg=1.0)), R0, t0, "rotated_too_far")
    res = refine_pose(m, pts, R0, t0, IcpParams(worse_tolerance_m=-1.0))
    _unchanged(res, R0, t0, "residual_worse")
    assert res.residual_after_mm < res.residual_before_mm  # reported even when not applied
    _unchanged(
        refine_pose(m, pts, R0, t0, IcpParams(max_residual_fraction=1e-4, max_residual_m=1e-5)), R0, t0, "poor_fit"
    )
    # the observed points of another shape: a flat patch through the box's middle
    g = np.linspace(-0.035, 0.035, 30)
    patch = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    patch = np.c_[patch, np.zeros(len(patch))] @ R.T + t
    res = refine_pose(m, patch, R, t)
    assert not res.applied and res.reason in ("poor_fit", "few_inliers", "moved_too_far", "rotated_too_far")
    # and the default bounds let this one through
    ok = refine_pose(m, pts, R0, t0)
    assert ok.applied and ok.moved_mm > 1.0 and ok.moved_deg > 1.0
    s = ok.summary()
    assert (
        set(s)
        == {
            "applied",
            "reason",
            "iterations",
            "moved_mm",
            "moved_deg",
            "inlier_fraction",
            "residual_before_mm",
            "residual_after_mm",
        }
        and s["applied"] is True
    )


@pytest.mark.parametrize("params", [IcpParams(), IcpParams(max_rotation_deg=90.0, max_move_fraction=0.5)])
def test_many_poses_at_once_are_each_the_single_refinement(models, params):
    """refine_poses vectorises the ICP over K starts of the same points: each of its results must be
    what refine_pose gives from that start alone, whichever way and whenever each start stops
    (converged, out of iterations, refused by a guard rail, invalid)."""
    v, f, m = models["duck"]
    rng = np.random.default_rng(21)
    R, t = scene(rng)
    pts = with_outliers(view(v, f, R, t, rng, n_points=600), "side_bleed", 0.15, rng)
    starts = [perturb(R, t, rng, deg=d, mm=mm) for d, mm in ((1, 1), (4, 4), (12, 8), (35, 10), (70, 20), (150, 5))]
    starts += [(R, t + [0.5, 0.0, 0.0]), (2 * R, t), (R, t)]  # few inliers, not a rotation, the truth
    Rs, ts = np.stack([s[0] for s in starts]), np.stack([s[1] for s in starts])
    batch = refine_poses(m, pts, Rs, ts, params)
    assert len(batch) == len(starts)
    reasons, iterations = set(), set()
    for k, (R0, t0) in enumerate(starts):
        one = refine_pose(m, pts, R0, t0, params)
        b = batch[k]
        assert (b.applied, b.reason, b.iterations, b.converged) == (
            one.applied,
            one.reason,
            one.iterations,
            one.converged,
        )
        np.testing.assert_allclose(b.R, one.R, atol=1e-12)
        np.testing.assert_allclose(b.t, one.t, atol=1e-12)
        for name in ("moved_mm", "moved_deg", "inlier_fraction", "residual_before_mm", "residual_after_mm"):
            np.testing.assert_allclose(getattr(b, name), getattr(one, name), atol=1e-9, equal_nan=True)
        reasons.add(b.reason)
        iterations.add(b.iterations)
    assert {None, "few_inliers", "invalid_input"} <= reasons and len(iterations) >= 3  # the cases differ
    assert refine_poses(m, pts, Rs[:0], ts[:0], params) == []
    with pytest.raises(ValueError):
        refine_poses(m, pts, Rs, ts[:2], params)


def test_deterministic_and_sized_per_object(models):
    v, f, m = models["box"]
    again = build_icp_model(v, f, m.diameter_m)
    for k in ("points", "normals", "neighbours", "grid", "origin"):
        assert np.array_equal(getattr(m, k), getattr(again, k))
    rng = np.random.default_rng(5)
    R, t = scene(rng, "box")
    pts = view(v, f, R, t, rng)
    R0, t0 = perturb(R, t, rng)
    a, b = refine_pose(m, pts, R0, t0), refine_pose(again, pts, R0, t0)
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
    with pytest.raises(ValueError):
        build_icp_model(v, f, 0.0)
    with pytest.raises(ValueError):
        build_icp_model(v[:3], np.array([[0, 1, 1]]), 0.1)  # no area


def test_icp_is_numpy_only():
    code = textwrap.dedent("""
        import sys
        from importlib.abc import MetaPathFinder

        class Block(MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "scipy", "cv2", "onnx", "onnxruntime", "trimesh"):
                    raise ImportError(name + " blocked")

        sys.meta_path.insert(0, Block())
        import numpy as np
        from dclpose.core.icp import build_icp_model, refine_pose
        v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.03
        f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        m = build_icp_model(v, f, 0.104, n_points=1000)
        pts = m.points[m.points[:, 2] < -0.029] + [0, 0, 0.5]
        r = refine_pose(m, pts, np.eye(3), np.array([0.001, 0, 0.5]))
        assert r.applied, r
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
