"""dclpose.objects.symmetry_detect proposes the symmetries a mesh really has (numpy meshes built here),
and recovers the demo objects' declared ones (data/demo/models, where present)."""

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mesh_fixtures import box_mesh_mm

from dclpose.core.bop.models import load_model, read_models_info
from dclpose.core.ply import Mesh
from dclpose.objects.symmetry_detect import detect_symmetries, point_triangle_distance

ROOT = Path(__file__).resolve().parents[1]
DEMO_MODELS = ROOT / "data" / "demo" / "models"
FAST = {"n_query": 1000, "n_reference": 12000}  # the defaults are 2000 / 32000; these shapes need fewer


def box_m(sx, sy, sz, centre=(0.0, 0.0, 0.0)) -> Mesh:
    v, f = box_mesh_mm(sx, sy, sz, np.float64)
    return Mesh(v * 1e-3 + np.asarray(centre), f.astype(np.int64))


def cylinder_m(radius, height, sections) -> Mesh:
    """A closed cylinder about z, caps as fans around their centres (millimetres in, metres out)."""
    a = 2 * np.pi * np.arange(sections) / sections
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    lo = np.concatenate([ring, np.full((sections, 1), -height / 2)], 1)
    hi = np.concatenate([ring, np.full((sections, 1), height / 2)], 1)
    v = np.concatenate([lo, hi, [[0, 0, -height / 2], [0, 0, height / 2]]]) * 1e-3
    i = np.arange(sections)
    j = (i + 1) % sections
    n = sections
    faces = np.concatenate(
        [
            np.stack([i, j, n + j], 1),
            np.stack([i, n + j, n + i], 1),
            np.stack([np.full(n, 2 * n), j, i], 1),
            np.stack([np.full(n, 2 * n + 1), n + i, n + j], 1),
        ]
    )
    return Mesh(v, faces.astype(np.int64))


def uv_sphere_m(radius, rings=24, segments=48) -> Mesh:
    theta = np.pi * np.arange(1, rings) / rings
    phi = 2 * np.pi * np.arange(segments) / segments
    t, p = np.meshgrid(theta, phi, indexing="ij")
    body = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1]], body, [[0, 0, -1]]]) * radius * 1e-3
    faces = []
    idx = lambda r, s: 1 + r * segments + (s % segments)  # noqa: E731
    for s in range(segments):
        faces.append((0, idx(0, s), idx(0, s + 1)))
        faces.append((len(v) - 1, idx(rings - 2, s + 1), idx(rings - 2, s)))
        for r in range(rings - 2):
            faces += [(idx(r, s), idx(r + 1, s), idx(r + 1, s + 1)), (idx(r, s), idx(r + 1, s + 1), idx(r, s + 1))]
    return Mesh(v, np.asarray(faces, np.int64))


def joined(*meshes: Mesh) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]), np.concatenate([m.faces + o for m, o in zip(meshes, offsets)])
    )


def rotations(proposal) -> np.ndarray:
    return np.asarray(proposal.symmetries_discrete, np.float64).reshape(-1, 4, 4)


def half_turn(axis: int) -> np.ndarray:
    return np.diag([1.0 if i == axis else -1.0 for i in range(3)])


def contains(Rs: np.ndarray, R: np.ndarray, tol: float = 1e-6) -> bool:
    return any(np.abs(X - R).max() < tol for X in Rs)


def test_a_box_has_the_three_half_turns():
    p = detect_symmetries(box_m(100, 60, 40), **FAST)
    T = rotations(p)
    assert len(T) == 3 and not p.symmetries_continuous
    for axis in range(3):
        assert contains(T[:, :3, :3], half_turn(axis))
    np.testing.assert_allclose(T[:, :3, 3], 0.0, atol=1e-6)  # mm
    accepted = [c for c in p.candidates if c.accepted]
    assert len(accepted) == 3 and all(c.complete and c.max_rel_error < 1e-3 for c in accepted)
    assert p.models_info_entry() == {"symmetries_discrete": p.symmetries_discrete}


def test_a_cylinder_is_continuous_about_its_axis_with_a_perpendicular_flip():
    p = detect_symmetries(cylinder_m(30, 100, 48), **FAST)
    assert len(p.symmetries_continuous) == 1
    c = p.symmetries_continuous[0]
    assert abs(c["axis"][2]) > 0.9999 and np.allclose(c["offset"], 0.0, atol=1e-6)
    (T,) = rotations(p)
    axis = np.linalg.eigh((T[:3, :3] + T[:3, :3].T) / 2)[1][:, -1]
    assert np.isclose(np.trace(T[:3, :3]), -1.0) and abs(axis[2]) < 1e-6  # a half turn about an axis in xy
    np.testing.assert_allclose(T[:3, 3], 0.0, atol=1e-6)


def test_a_sphere_is_continuous_about_every_axis():
    p = detect_symmetries(uv_sphere_m(50), **FAST)
    assert not p.symmetries_discrete
    axes = np.array([c["axis"] for c in p.symmetries_continuous])
    assert len(axes) == 3 and np.allclose(np.abs(axes @ axes.T), np.eye(3), atol=1e-6)
    assert any("sphere-like" in n for n in p.notes)


def test_an_asymmetric_mesh_has_none():
    v = np.array([[0, 0, 0], [80, 0, 0], [10, 50, 0], [20, 15, 60]], np.float64) * 1e-3
    p = detect_symmetries(Mesh(v, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])), **FAST)
    assert not p.is_symmetric and not p.symmetries_discrete and not p.symmetries_continuous
    assert p.candidates and all(c.max_rel_error > 0.03 for c in p.candidates)  # the nearest misses, measured


def test_a_small_feature_breaks_the_symmetry_only_above_the_bound():
    box = box_m(100, 60, 40)  # diameter 124.6 mm: the bound is 3.7 mm
    bump = box_m(12, 12, 6, centre=(0.025, 0.01, 0.023))  # 6 mm proud of the top, off-centre
    assert not detect_symmetries(joined(box, bump), **FAST).is_symmetric
    low = box_m(12, 12, 1.6, centre=(0.025, 0.01, 0.0208))  # 1.6 mm: within the bound
    p = detect_symmetries(joined(box, low), **FAST)
    assert len(p.symmetries_discrete) == 3
    assert all(0.005 < c.max_rel_error < 0.03 for c in p.candidates if c.accepted)  # the bump is measured


def test_a_rotation_axis_off_the_bounding_box_centre_gets_its_translation():
    """An equilateral prism centred on its bounding box: its 3-fold axis goes through the centroid
    (10 mm off the box centre), so the transforms carry t = c - R c; each maps the vertices onto
    themselves."""
    prism = cylinder_m(40, 50, 3)
    v = prism.vertices - (prism.vertices.min(0) + prism.vertices.max(0)) / 2
    prism = Mesh(v, prism.faces)
    p = detect_symmetries(prism, **FAST)
    T = rotations(p)
    assert len(T) == 5 and not p.symmetries_continuous  # the dihedral group D3 without the identity
    rim = v[:6]  # the 6 corners
    for M in T:
        moved = rim @ M[:3, :3].T + M[:3, 3] / 1000.0
        assert np.abs(moved[:, None] - rim[None]).sum(-1).min(1).max() < 1e-9
    assert np.abs(T[:, :3, 3]).max() > 1.0  # mm: not all about the box centre


def test_the_proposal_reads_back_as_models_info(tmp_path):
    p = detect_symmetries(cylinder_m(30, 100, 48), **FAST)
    entry = {"diameter": p.diameter_mm, **p.models_info_entry()}
    (tmp_path / "models_info.json").write_text(json.dumps({"1": entry}))
    info = read_models_info(tmp_path / "models_info.json")[1]
    R, t = info.symmetry_transformations()
    assert len(info.symmetries_continuous) == 1 and len(info.symmetries_discrete) == 1
    assert len(R) == 2 * 315 and np.abs(t).max() < 1e-9
    json.dumps(p.to_json())  # the confirmation report is JSON


def test_point_triangle_distance_is_exact():
    rng = np.random.default_rng(0)
    a, b, c = rng.normal(size=(3, 3))
    bary = rng.dirichlet(np.ones(3), size=200_000)
    dense = bary @ np.stack([a, b, c])
    pts = rng.normal(size=(50, 3)) * 2
    d = point_triangle_distance(pts, a[None], b[None], c[None])
    brute = np.sqrt(((pts[:, None] - dense[None]) ** 2).sum(-1)).min(1)
    assert np.all(d <= brute + 1e-12) and np.all(brute - d < 0.02)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="max_rel_error"):
        detect_symmetries(box_m(10, 10, 10), max_rel_error=0.0)
    with pytest.raises(ValueError, match="face"):
        detect_symmetries(Mesh(np.zeros((3, 3)), np.zeros((0, 3), np.int64)))
    with pytest.raises(ValueError, match="finite"):
        detect_symmetries(Mesh(np.full((3, 3), np.nan), np.array([[0, 1, 2]])))


def test_it_runs_with_numpy_alone():
    """No scipy, no trimesh: the detector is numpy only (the base install can run it)."""
    code = textwrap.dedent(
        """
        import sys
        from importlib.abc import MetaPathFinder
        class Block(MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("scipy", "trimesh", "torch", "cv2"):
                    raise ImportError(name)
        sys.meta_path.insert(0, Block())
        sys.path.insert(0, "tests")
        import numpy as np
        from mesh_fixtures import box_mesh_mm
        from dclpose.core.ply import Mesh
        from dclpose.objects.symmetry_detect import detect_symmetries
        v, f = box_mesh_mm(100, 60, 40, np.float64)
        p = detect_symmetries(Mesh(v * 1e-3, f.astype(np.int64)), n_query=500, n_reference=4000)
        assert len(p.symmetries_discrete) == 3, p
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


@pytest.mark.skipif(not (DEMO_MODELS / "models_info.json").is_file(), reason="data/demo/models not generated")
def test_the_demo_objects_declared_symmetries_are_recovered():
    """The proposal equals the declared symmetries of data/demo/models (models_info.json): the same
    discrete rotations (for an object with a continuous axis: the same axis and a perpendicular
    flip, all of which are equivalent), nothing for the asymmetric objects."""
    infos = read_models_info(DEMO_MODELS / "models_info.json")
    for oid, info in infos.items():
        p = detect_symmetries(load_model(DEMO_MODELS, oid), diameter_m=info.diameter_m, **FAST)
        T = rotations(p)
        T[:, :3, 3] /= 1000.0
        where = f"object {oid}: proposed {p.models_info_entry()}"
        assert len(p.symmetries_continuous) == len(info.symmetries_continuous), where
        if info.symmetries_continuous:
            (axis, offset), c = info.symmetries_continuous[0], p.symmetries_continuous[0]
            assert abs(float(np.dot(axis / np.linalg.norm(axis), c["axis"]))) > 0.999, where
            assert np.allclose(np.asarray(c["offset"]) / 1000.0, offset, atol=1e-4), where
            assert len(T) == len(info.symmetries_discrete) == 1, where
            flip_axis = np.linalg.eigh((T[0, :3, :3] + T[0, :3, :3].T) / 2)[1][:, -1]
            assert np.isclose(np.trace(T[0, :3, :3]), -1.0) and abs(float(flip_axis @ axis)) < 1e-3, where
        else:
            assert len(T) == len(info.symmetries_discrete), where
            for D in info.symmetries_discrete:
                assert contains(T[:, :3, :3], D[:3, :3], 1e-3), where
        for D in T:
            assert np.abs(D[:3, 3]).max() < 1e-4, where  # about the bounding-box centre, as declared
        assert all(c.max_rel_error < 0.03 for c in p.candidates if c.accepted), where
        assert math.isfinite(p.seconds)
