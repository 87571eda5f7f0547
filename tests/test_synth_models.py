"""The generator's BOP models: dense, near-uniform vertices on exactly the original surface
(dclpose.core.mesh.subdivide_to_edge_length), the same diameter and box, the simulation meshes kept,
and the network's surface sampling statistically unchanged. No rendering."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dclpose.core.bop.models import load_model, read_models_info
from dclpose.core.mesh import edge_lengths, mesh_diameter, subdivide_to_edge_length, triangle_areas
from dclpose.core.objects import sample_object_model
from dclpose.synth.cli import main as synth_main
from dclpose.synth.objects import DEMO_OBJECTS, MODEL_MAX_EDGE_M, prepare_mesh

MAX_EDGE_MM = MODEL_MAX_EDGE_M * 1000.0
FLOAT32_MM = 1e-4  # the PLY stores float32 millimetres: ~1e-5 mm at 0.1 m


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    synth_main(["--out", str(root), "--models-only"])
    return root


def _surface_distance_upper_bound(points, v, f, chunk=256):
    """(M,) distance from each point to the mesh, through the triangles whose plane projection
    contains it (inf where none does): an upper bound of the true distance, equal to it on the
    surface."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    area2 = np.linalg.norm(n, axis=1)
    ok = area2 > 1e-14
    a, b, c, n, area2 = a[ok], b[ok], c[ok], n[ok] / area2[ok, None], area2[ok]
    out = np.full(len(points), np.inf)
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :]  # (m, 1, 3)
        h = np.einsum("mfk,fk->mf", p - a[None], n)  # signed plane distance
        q = p - h[..., None] * n[None]
        # barycentric coordinates of q in each triangle (in its plane)
        w = []
        for u0, u1 in ((b, c), (c, a), (a, b)):
            w.append(np.einsum("mfk,fk->mf", np.cross(u1[None] - u0[None], q - u0[None]), n))
        inside = (np.stack(w) / area2 >= -1e-5).all(axis=0)  # barycentric, float32-rounded vertices
        out[s : s + chunk] = np.where(inside, np.abs(h), np.inf).min(axis=1)
    return out


def test_edge_subdivision_keeps_the_surface_and_interpolates_linearly():
    rng = np.random.default_rng(0)
    v = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.002, 0.0], [0.05, 0.03, 0.04]])
    f = np.array([[0, 1, 2], [1, 3, 2], [0, 3, 1]])  # a sliver, and two ordinary triangles
    uv = rng.random((4, 2))
    colors = rng.integers(0, 256, (4, 3)).astype(np.float64)
    v2, f2, attrs = subdivide_to_edge_length(v, f, 0.003, {"uv": uv, "colors": colors})
    assert edge_lengths(v2, f2).max() <= 0.003
    np.testing.assert_array_equal(v2[:4], v)  # the input vertices first, unchanged
    assert abs(triangle_areas(v2, f2).sum() - triangle_areas(v, f).sum()) < 1e-15
    assert _surface_distance_upper_bound(v2, v, f).max() < 1e-12
    # winding kept: every new triangle faces the way its original one does
    n_old = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).sum(axis=0)
    n_new = np.cross(v2[f2[:, 1]] - v2[f2[:, 0]], v2[f2[:, 2]] - v2[f2[:, 0]]).sum(axis=0)
    np.testing.assert_allclose(n_new, n_old, atol=1e-15)
    # linear attributes: each new vertex's uv and colour are the barycentric mix of its face's corners
    for attr, corner in ((attrs["uv"], uv), (attrs["colors"], colors)):
        for k in np.random.default_rng(1).choice(len(v2), 50, replace=False):
            p = v2[k]
            for tri in f:
                A = np.vstack([v[tri].T, np.ones(3)])
                w = np.linalg.lstsq(A, np.r_[p, 1.0], rcond=None)[0]
                if (w >= -1e-9).all() and np.allclose(A @ w, np.r_[p, 1.0], atol=1e-12):
                    np.testing.assert_allclose(attr[k], w @ corner[tri], atol=1e-9)
                    break
            else:
                raise AssertionError(f"vertex {k} is on no face")
    # conforming: no edge is used by more than two triangles, and the boundary keeps its length
    assert _edge_uses(f2).max() == 2
    assert abs(_boundary_length(v2, f2) - _boundary_length(v, f)) < 1e-15


def _edge_uses(f):
    e = np.sort(np.stack([f, np.roll(f, -1, 1)], 2).reshape(-1, 2), 1)
    return np.unique(e, axis=0, return_counts=True)[1]


def _boundary_length(v, f):
    e = np.sort(np.stack([f, np.roll(f, -1, 1)], 2).reshape(-1, 2), 1)
    edges, uses = np.unique(e, axis=0, return_counts=True)
    return np.linalg.norm(v[edges[uses == 1, 0]] - v[edges[uses == 1, 1]], axis=1).sum()


def test_demo_models_are_dense_on_the_original_surface(dataset):
    infos = read_models_info(dataset / "models" / "models_info.json")
    rng = np.random.default_rng(0)
    for obj in DEMO_OBJECTS:
        coarse = prepare_mesh(obj)
        cv, cf = np.asarray(coarse.vertices), np.asarray(coarse.faces)
        dense = load_model(dataset / "models", obj.obj_id)
        v, f = dense.vertices, dense.faces
        assert 5000 <= len(v) <= 40000, (obj.name, len(v))
        assert edge_lengths(v, f).max() * 1000 <= MAX_EDGE_MM + FLOAT32_MM, obj.name
        # the original vertices are kept
        assert cKDTree(v).query(cv)[0].max() * 1000 < FLOAT32_MM, obj.name
        # every vertex lies on the original surface (all of them for the meshes with few faces)
        pick = np.arange(len(v)) if len(cf) <= 300 else rng.choice(len(v), 600, replace=False)
        dist = _surface_distance_upper_bound(v[pick], cv, cf)
        assert dist.max() <= 1e-4, (obj.name, dist.max())
        assert abs(triangle_areas(v, f).sum() / triangle_areas(cv, cf).sum() - 1) < 1e-5, obj.name
        # near-uniform: no cluster of vertices far denser than the edge bound
        spacing = cKDTree(v).query(v, k=2)[0][:, 1] * 1000
        assert 0.5 <= np.median(spacing) <= MAX_EDGE_MM, (obj.name, np.median(spacing))
        # models_info: the diameter and the box of the original mesh, which the dense mesh keeps
        info = infos[obj.obj_id]
        assert abs(info.diameter_m - mesh_diameter(cv)) < 1e-9
        assert abs(mesh_diameter(v) - info.diameter_m) < 1e-6, obj.name
        np.testing.assert_allclose(v.min(0), info.min_m, atol=1e-6)
        np.testing.assert_allclose(v.max(0) - v.min(0), info.size_m, atol=1e-6)
        # the simulation meshes: pybullet's OBJ and its PLY are the original mesh
        sim = load_model(dataset / "models_sim" / f"obj_{obj.obj_id:06d}", obj.obj_id)
        assert len(sim.vertices) == len(cv) and np.abs(sim.vertices - cv).max() < 1e-7
        assert (dataset / "models_sim" / f"obj_{obj.obj_id:06d}" / f"obj_{obj.obj_id:06d}.obj").is_file()


def test_network_sampling_is_statistically_unchanged(dataset):
    """sample_object_model samples the surface (area-weighted, then farthest points), not the
    vertices: on the dense mesh its points are as close to the coarse mesh's as two seeds are."""
    infos = read_models_info(dataset / "models" / "models_info.json")
    for obj_id in (1, 5, 7):  # textured duck, box, can
        dense = load_model(dataset / "models", obj_id)
        coarse = load_model(dataset / "models_sim" / f"obj_{obj_id:06d}", obj_id)
        a = sample_object_model(coarse, infos[obj_id], 512, seed=0)
        b = sample_object_model(coarse, infos[obj_id], 512, seed=1)
        c = sample_object_model(dense, infos[obj_id], 512, seed=0)

        def chamfer(p, q):
            return 0.5 * (cKDTree(q).query(p)[0].mean() + cKDTree(p).query(q)[0].mean())

        seeds, meshes = chamfer(a.points_m, b.points_m), chamfer(a.points_m, c.points_m)
        assert meshes < 1.3 * seeds, (obj_id, meshes, seeds)
        np.testing.assert_allclose(c.colors.mean(0), a.colors.mean(0), atol=0.02)
        np.testing.assert_allclose(c.points_m.mean(0), a.points_m.mean(0), atol=0.002)
        assert len(c.eval_points_m) == len(dense.vertices) and len(a.eval_points_m) == len(coarse.vertices)


def test_models_only_rewrites_the_objects_of_an_existing_dataset(tmp_path, capsys):
    synth_main(["--out", str(tmp_path), "--models-only", "--objects", "5", "7"])
    assert '"models_written": [5, 7]' in capsys.readouterr().out
    (tmp_path / "models" / "obj_000005.ply").unlink()
    synth_main(["--out", str(tmp_path), "--models-only"])  # the objects of its models_info.json
    out = capsys.readouterr().out
    assert '"models_written": [5, 7]' in out and '"max_edge_mm": 3.0' in out
    assert sorted(read_models_info(tmp_path / "models" / "models_info.json")) == [5, 7]
    assert (tmp_path / "models" / "obj_000005.ply").is_file() and not (tmp_path / "train").exists()
