"""The evaluation equals bop_toolkit's pose_error.py on a model's vertices: brute-force loops over
the vertices of BOP models on disk (read back by load_object_models) against pose_error_record,
bop_toolkit's MSSD / MSPD loops over its full symmetry set, and the symmetry-aware rotation error."""

import math

import numpy as np
import pytest
from mesh_fixtures import box_mesh_mm

from dclpose.core import metrics as M
from dclpose.core.bop.models import ModelInfo, write_models_info
from dclpose.core.evaluation import pose_error_record
from dclpose.core.mesh import subdivide_to_edge_length
from dclpose.core.objects import load_object_models
from dclpose.core.ply import write_ply
from dclpose.core.rotations import axis_angle_to_matrix, random_rotations

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 239.0], [0.0, 0.0, 1.0]])
ASYM, BOX, CAN = 1, 2, 3  # object ids: no symmetry; 180 deg about x, y, z; continuous about z + flip


def _flip(axis: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0 if i == axis else -1.0 for i in range(3)])
    return T


def _box(sx, sy, sz):
    return box_mesh_mm(sx, sy, sz, np.float64)


def _prism(radius, height, sections):
    a = 2 * np.pi * np.arange(sections) / sections
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    v = np.concatenate(
        [
            np.c_[ring, np.full(sections, -height / 2)],
            np.c_[ring, np.full(sections, height / 2)],
            [[0, 0, -height / 2], [0, 0, height / 2]],
        ]
    )
    f = []
    for i in range(sections):
        j = (i + 1) % sections
        f += [
            (i, j, sections + j),
            (i, sections + j, sections + i),
            (2 * sections, j, i),
            (2 * sections + 1, sections + i, sections + j),
        ]
    return v, np.array(f)


@pytest.fixture(scope="module")
def objects(tmp_path_factory):
    """Three BOP models (mm on disk) with ~1-2k vertices each, read back by load_object_models."""
    models = tmp_path_factory.mktemp("models") / "models"
    models.mkdir()
    rng = np.random.default_rng(0)
    v, f = _box(0.09, 0.05, 0.03)
    asym_v = v * (1 + 0.3 * rng.random((8, 3)))  # an irregular hexahedron: no symmetry
    meshes = {ASYM: (asym_v, f), BOX: _box(0.09, 0.05, 0.03), CAN: _prism(0.03, 0.1, 24)}
    infos = {}
    for obj_id, (v, f) in meshes.items():
        v, f, _ = subdivide_to_edge_length(v, f, 0.006)
        write_ply(models / f"obj_{obj_id:06d}.ply", v * 1000.0, f, float_type="double")
        d = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=2)))
        infos[obj_id] = ModelInfo(obj_id, d)
    infos[BOX] = ModelInfo(BOX, infos[BOX].diameter_m, symmetries_discrete=np.stack([_flip(a) for a in range(3)]))
    infos[CAN] = ModelInfo(
        CAN,
        infos[CAN].diameter_m,
        symmetries_discrete=_flip(0)[None],
        symmetries_continuous=[(np.array([0.0, 0.0, 1.0]), np.zeros(3))],
    )
    write_models_info(models / "models_info.json", infos)
    return load_object_models(models, 64)


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    for R_gt, dR in zip(random_rotations(n, rng), random_rotations(n, rng)):
        t_gt = np.array([0.02, -0.03, 0.6]) + rng.normal(0, 0.02, 3)
        small = axis_angle_to_matrix(rng.normal(0, 0.15, 3))
        yield R_gt @ (small if rng.random() < 0.7 else dR), t_gt + rng.normal(0, 0.01, 3), R_gt, t_gt


def _add_loop(R_e, t_e, R_g, t_g, pts):
    total = 0.0
    for p in pts:
        total += math.dist(R_e @ p + t_e, R_g @ p + t_g)
    return total / len(pts)


def _adds_loop(R_e, t_e, R_g, t_g, pts):
    """For each GT-posed vertex (Python loop), the nearest estimated-posed vertex (numpy over all)."""
    est = pts @ R_e.T + t_e
    total = 0.0
    for p in pts:
        g = R_g @ p + t_g
        total += float(np.sqrt(((est - g) ** 2).sum(axis=1)).min())
    return total / len(pts)


def _max_loop(R_e, t_e, R_g, t_g, pts, syms_R, syms_t, proj):
    """bop_toolkit pose_error.mssd / mspd, as its loop over the symmetries."""
    es = []
    for Rs, ts in zip(syms_R, syms_t):
        gt = proj(pts @ (R_g @ Rs).T + (R_g @ ts + t_g))
        es.append(np.linalg.norm(proj(pts @ R_e.T + t_e) - gt, axis=1).max())
    return min(es)


def _project(x):
    uvw = x @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


def test_models_are_scored_over_their_vertices(objects):
    for obj in objects.values():
        assert obj.eval_model is not None and 900 <= len(obj.eval_points_m) <= 3000
        assert obj.eval_points_m.shape[1] == 3 and obj.points_m.shape == (64, 3)
    assert len(objects[CAN].eval_model.syms_R) == 2 * 315  # bop_toolkit's set: flip x 315 steps
    assert len(objects[BOX].eval_model.syms_R) == 4 and objects[ASYM].symmetric is False


def test_add_and_adds_equal_brute_force_over_the_vertices(objects):
    for obj_id, obj in objects.items():
        pts = obj.eval_points_m
        for R_e, t_e, R_g, t_g in _poses(3, obj_id):
            rec = pose_error_record(R_e, t_e, R_g, t_g, obj, 0.5, K, 640)
            assert abs(rec.add_m - _add_loop(R_e, t_e, R_g, t_g, pts)) < 1e-9
            assert abs(rec.adds_m - _adds_loop(R_e, t_e, R_g, t_g, pts)) < 1e-9
            assert rec.add_or_adds_m == (rec.adds_m if obj_id in (BOX, CAN) else rec.add_m)


def test_mssd_mspd_equal_bop_toolkit_loops_over_the_full_symmetry_set(objects):
    for obj_id, obj in objects.items():
        ev = obj.eval_model
        for R_e, t_e, R_g, t_g in _poses(4, 10 + obj_id):
            rec = pose_error_record(R_e, t_e, R_g, t_g, obj, None, K, 640)
            ref_mssd = _max_loop(R_e, t_e, R_g, t_g, ev.points_m, ev.syms_R, ev.syms_t_m, lambda x: x)
            ref_mspd = _max_loop(R_e, t_e, R_g, t_g, ev.points_m, ev.syms_R, ev.syms_t_m, _project)
            assert abs(rec.mssd_m - ref_mssd) < 1e-12 and abs(rec.mspd_px - ref_mspd) < 1e-9
            # the branch and bound is exact whatever the probe subset
            probe = np.random.default_rng(obj_id).choice(len(ev.points_m), 7, replace=False)
            assert abs(M.mssd_m(R_e, t_e, R_g, t_g, ev.points_m, ev.syms_R, ev.syms_t_m, probe) - ref_mssd) < 1e-12


def test_mssd_of_a_pose_turned_by_a_symmetry_is_zero(objects):
    R_g, t_g = random_rotations(1, 3)[0], np.array([0.01, 0.02, 0.7])
    for obj_id in (BOX, CAN):
        ev = objects[obj_id].eval_model
        for k in (1, len(ev.syms_R) // 3, len(ev.syms_R) - 1):
            R_e, t_e = R_g @ ev.syms_R[k], R_g @ ev.syms_t_m[k] + t_g
            rec = pose_error_record(R_e, t_e, R_g, t_g, objects[obj_id], None, K, 640)
            assert rec.mssd_m < 1e-12 and rec.mspd_px < 1e-9
            assert rec.add_m > 1e-4  # the vertices did move (k = 1 of the can: 1.14 deg)
            # ADD-S is small, not 0: the triangulation (so the vertex set) is not itself symmetric
            assert rec.adds_m < 0.006


def test_rotation_error_is_symmetry_aware(objects):
    R_g, t = random_rotations(1, 4)[0], np.array([0.0, 0.0, 0.7])
    tilt = axis_angle_to_matrix([np.radians(5.0), 0, 0])
    box, can, asym = objects[BOX], objects[CAN], objects[ASYM]
    for S in box.eval_model.disc_R[1:]:  # each 180 deg turn of the box
        rec = pose_error_record(R_g @ S, t, R_g, t, box)
        assert rec.re_deg <= 1e-6 and abs(rec.re_raw_deg - 180.0) < 1e-6
        assert abs(pose_error_record(R_g @ S @ tilt, t, R_g, t, box).re_deg - 5.0) < 1e-9
    for angle in (37.3, 123.0, 359.1):  # any turn about the can's axis, on the sampling grid or not
        turn = axis_angle_to_matrix([0, 0, np.radians(angle)])
        assert pose_error_record(R_g @ turn, t, R_g, t, can).re_deg <= 1e-6
        flipped = R_g @ turn @ can.eval_model.disc_R[1]  # and upside down (the declared flip)
        assert pose_error_record(flipped, t, R_g, t, can).re_deg <= 1e-6
        assert abs(pose_error_record(R_g @ turn @ tilt, t, R_g, t, can).re_deg - 5.0) < 1e-9
    # an object without symmetry: the plain geodesic angle, equal to bop_toolkit's re
    rec = pose_error_record(R_g @ tilt, t, R_g, t, asym)
    assert abs(rec.re_deg - 5.0) < 1e-9 and abs(rec.re_raw_deg - 5.0) < 1e-6


def test_continuous_rotation_error_is_the_minimum_over_the_symmetry_group():
    """min over a fine sampling of R_gt R_z(theta) R_d of the geodesic angle -> the axis formula."""
    rng = np.random.default_rng(5)
    flip = np.diag([1.0, -1.0, -1.0])
    thetas = np.radians(np.arange(0.0, 360.0, 0.01))
    Rz = np.stack([axis_angle_to_matrix([0, 0, a]) for a in thetas])
    group = np.concatenate([Rz, Rz @ flip])
    for R_e, R_g in zip(random_rotations(5, rng), random_rotations(5, rng)):
        ref = M.rotation_error_deg(np.broadcast_to(R_e, group.shape), R_g @ group).min()
        got = M.rotation_error_sym_deg(R_e, R_g, np.stack([np.eye(3), flip]), [[0.0, 0.0, 1.0]])
        assert got <= ref + 1e-9 and ref - got < 0.01


def test_summary_uses_the_symmetry_aware_rotation_error(objects):
    R_g, t = random_rotations(1, 6)[0], np.array([0.0, 0.0, 0.7])
    turn = axis_angle_to_matrix([0, 0, np.radians(90.0)])
    recs = [pose_error_record(R_g @ turn, t, R_g, t, objects[CAN])]
    row = M.summarize(recs).rows[0]
    assert row["re_mean_deg"] <= 1e-6 and recs[0].re_raw_deg > 89.0
