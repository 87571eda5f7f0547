"""Tests for dclpose.core.metrics: ADD / ADD-S, AUC, errors, Chamfer, MSSD / MSPD, summary."""

import numpy as np
import pytest

from dclpose.core import metrics as M
from dclpose.core.rotations import axis_angle_to_matrix, random_rotations

TOL = {"exact": 1e-12, "auc_bruteforce": 1e-3, "nn": 1e-9}

RZ90 = axis_angle_to_matrix([0, 0, np.pi / 2])
RZ180 = np.diag([-1.0, -1.0, 1.0])


def _rz(deg):
    return axis_angle_to_matrix([0, 0, np.radians(deg)])


@pytest.fixture(scope="module")
def cloud():
    """An asymmetric 500-point cloud of ~10 cm, metres."""
    return np.random.default_rng(0).uniform(-0.05, 0.05, (500, 3)) * [1.0, 0.6, 0.3]


@pytest.fixture(scope="module")
def cylinder():
    """Points on a cylinder about z, radius 4 cm, every 1 degree at 5 heights, metres."""
    a = np.radians(np.arange(360.0))
    ring = np.stack([0.04 * np.cos(a), 0.04 * np.sin(a), np.zeros_like(a)], axis=1)
    return np.concatenate([ring + [0, 0, z] for z in np.linspace(-0.05, 0.05, 5)])


# --- ADD / ADD-S -----------------------------------------------------------------------------


def test_add_identical_poses_is_zero(cloud):
    R, t = random_rotations(1, 1)[0], np.array([0.1, -0.2, 0.8])
    assert M.add_m(R, t, R, t, cloud) == 0.0
    assert M.adds_m(R, t, R, t, cloud) == 0.0


def test_add_of_translation_offset_is_its_norm(cloud):
    R, t = random_rotations(1, 2)[0], np.array([0.0, 0.0, 0.7])
    dt = np.array([0.003, -0.004, 0.012])  # norm 0.013
    assert abs(M.add_m(R, t + dt, R, t, cloud) - 0.013) < TOL["exact"]
    # BOP-style (3, 1) translations are accepted
    assert abs(M.add_m(R, (t + dt)[:, None], R, t[:, None], cloud) - 0.013) < TOL["exact"]


def test_adds_never_exceeds_add(cloud):
    rng = np.random.default_rng(3)
    Rs = random_rotations(20, rng)
    for R_est, R_gt in zip(Rs[:10], Rs[10:]):
        t_est, t_gt = rng.normal(0, 0.02, 3) + [0, 0, 1], np.array([0, 0, 1.0])
        add = M.add_m(R_est, t_est, R_gt, t_gt, cloud)
        adds = M.adds_m(R_est, t_est, R_gt, t_gt, cloud)
        assert 0 <= adds <= add + TOL["exact"]


def test_adds_of_rotation_about_symmetry_axis(cylinder):
    R_gt, t = random_rotations(1, 4)[0], np.array([0.05, 0.0, 0.9])
    R_est = R_gt @ _rz(37.0)  # a turn about the object z (symmetry) axis, on the 1-deg grid
    assert M.adds_m(R_est, t, R_gt, t, cylinder) < TOL["nn"]
    assert abs(M.add_m(R_est, t, R_gt, t, cylinder) - 2 * 0.04 * np.sin(np.radians(18.5))) < 1e-12
    # off the sampling grid: nearest point at most half a step (0.5 deg of arc) away
    R_est = R_gt @ _rz(37.5)
    assert M.adds_m(R_est, t, R_gt, t, cylinder) <= 0.04 * np.radians(0.5) + TOL["nn"]
    assert M.add_or_adds_m(R_est, t, R_gt, t, cylinder, symmetric=True) < 1e-3
    assert M.add_or_adds_m(R_est, t, R_gt, t, cylinder, symmetric=False) > 0.02


# --- AUC -------------------------------------------------------------------------------------


def _auc_bruteforce(d, max_m=0.1, steps=200_000):
    """Midpoint-rule integral of accuracy(tau) = fraction of d <= tau, in percent."""
    taus = (np.arange(steps) + 0.5) * (max_m / steps)
    acc = np.searchsorted(np.sort(d), taus, side="right") / len(d)
    return 100.0 * acc.mean()


def _vocap(d, max_m=0.1):
    """Transcription of DenseFusion's MATLAB VOCap (right-endpoint steps), in percent."""
    rec = np.sort(np.where(d > max_m, np.inf, d))
    prec = np.arange(1, len(d) + 1) / len(d)
    keep = np.isfinite(rec)
    rec, prec = rec[keep], prec[keep]
    if rec.size == 0:
        return 0.0
    mrec = np.concatenate([[0.0], rec, [max_m]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return 100.0 * np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_m


def test_auc_known_cases():
    assert M.auc_adds(np.zeros(7)) == 100.0
    assert M.auc_adds(np.array([0.1, 0.2, np.inf])) == 0.0
    assert abs(M.auc_adds(np.array([0.05])) - 50.0) < TOL["exact"]
    # half the frames at 5 cm, half failed: accuracy 0.5 on [0.05, 0.1] -> 25 %
    assert abs(M.auc_adds(np.array([0.05, 0.05, np.inf, 0.3])) - 25.0) < TOL["exact"]
    assert abs(M.auc_adds(np.array([0.01]), max_threshold_m=0.02) - 50.0) < TOL["exact"]


def test_auc_exact_matches_bruteforce_integration():
    rng = np.random.default_rng(5)
    d = np.concatenate([rng.uniform(0, 0.15, 200), [0.0, 0.0, np.inf], rng.uniform(0, 0.01, 20)])
    exact = M.auc_adds(d)
    assert abs(exact - _auc_bruteforce(d)) < TOL["auc_bruteforce"]
    # DenseFusion's VOCap is this integral plus a right-endpoint bias of d_k / (n M).
    d_k = d[d <= 0.1].max()
    assert abs(_vocap(d) - (exact + 100 * d_k / (len(d) * 0.1))) < 1e-9


# --- rotation / translation / Chamfer --------------------------------------------------------


def test_rotation_and_translation_errors():
    assert abs(M.rotation_error_deg(RZ90, np.eye(3)) - 90.0) < 1e-9
    assert abs(M.rotation_error_deg(RZ180, np.eye(3)) - 180.0) < 1e-9
    assert M.rotation_error_deg(np.stack([RZ90, RZ90]), np.eye(3)).shape == (2,)
    assert abs(M.translation_error_m([0.0, 0.03, 1.0], [0.04, 0.0, 1.0]) - 0.05) < TOL["exact"]
    assert abs(M.translation_error_m(np.array([[0.0], [0.0], [0.1]]), np.zeros(3)) - 0.1) < 1e-15
    np.testing.assert_allclose(M.translation_error_m(np.ones((4, 3)), np.zeros(3)), np.sqrt(3))


def test_chamfer():
    grid = np.stack(np.meshgrid(*[np.arange(4.0)] * 3), -1).reshape(-1, 3)  # 1 m spacing
    assert M.chamfer_distance_m(grid, grid) == 0.0
    assert abs(M.chamfer_distance_m(grid, grid + [0.1, 0, 0]) - 0.1) < TOL["exact"]
    # asymmetric sets: A = {0}, B = {0, 1 m}: (0 + (0 + 1) / 2) / 2 = 0.25
    assert abs(M.chamfer_distance_m([[0, 0, 0]], [[0, 0, 0], [1, 0, 0]]) - 0.25) < TOL["exact"]


# --- MSSD / MSPD -------------------------------------------------------------------------------

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def _mssd_loop(R_e, t_e, R_g, t_g, pts, sR, st):
    """bop_toolkit pose_error.mssd, written as its loop."""
    es = []
    for Rs, ts in zip(sR, st):
        gt = pts @ (R_g @ Rs).T + (R_g @ ts + t_g)
        es.append(np.linalg.norm(pts @ R_e.T + t_e - gt, axis=1).max())
    return min(es)


def test_mssd_mspd_discrete_half_turn(cloud):
    R_gt, t = random_rotations(1, 6)[0], np.array([0.02, -0.01, 0.8])
    R_est = R_gt @ RZ180  # the flipped pose
    syms_R, syms_t = np.stack([np.eye(3), RZ180]), np.zeros((2, 3))
    assert M.mssd_m(R_est, t, R_gt, t, cloud, syms_R, syms_t) < TOL["nn"]
    assert M.mspd_px(R_est, t, R_gt, t, cloud, K, syms_R, syms_t) < 1e-6
    no_sym = M.mssd_m(R_est, t, R_gt, t, cloud)
    assert no_sym > 0.05 and M.mspd_px(R_est, t, R_gt, t, cloud, K) > 10
    assert abs(no_sym - _mssd_loop(R_est, t, R_gt, t, cloud, syms_R[:1], syms_t[:1])) < 1e-12


def test_mssd_symmetry_with_offset_and_reference_loop(cloud):
    # rotation symmetry about the z axis through c = (1 cm, 0, 0): S p = R_s p + (c - R_s c)
    c = np.array([0.01, 0.0, 0.0])
    sR = np.stack([_rz(a) for a in range(0, 360, 30)])
    st = c - sR @ c
    R_gt, t_gt = random_rotations(1, 7)[0], np.array([0.0, 0.0, 0.9])
    R_est, t_est = R_gt @ sR[4], R_gt @ st[4] + t_gt  # GT composed with a symmetry
    assert M.mssd_m(R_est, t_est, R_gt, t_gt, cloud, sR, st) < TOL["nn"]
    rng = np.random.default_rng(8)
    R_est, t_est = random_rotations(1, rng)[0], t_gt + rng.normal(0, 0.01, 3)
    ref = _mssd_loop(R_est, t_est, R_gt, t_gt, cloud, sR, st)
    assert abs(M.mssd_m(R_est, t_est, R_gt, t_gt, cloud, sR, st) - ref) < 1e-12


def test_mspd_known_shift():
    pts = np.random.default_rng(9).uniform(-0.05, 0.05, (50, 3)) * [1, 1, 0]  # plane z = 0
    t = np.array([0.0, 0.0, 1.0])
    e = M.mspd_px(np.eye(3), t + [0.002, 0, 0], np.eye(3), t, pts, K)
    assert abs(e - 600.0 * 0.002) < 1e-9  # fx * dx / z on the plane at depth 1 m


def test_recalls_known():
    assert M.mssd_recall([0.0, np.inf], 1.0) == 50.0
    assert M.mssd_recall([0.12], [1.0]) == 80.0  # below 0.15 ... 0.50
    assert M.mssd_recall([0.1], [1.0]) == 80.0  # strict '<': 0.10 does not count
    assert M.mssd_recall([0.012, 0.0], [0.1, 0.1]) == 90.0  # (8 + 10) / 20
    assert M.mspd_recall([12.0], 640) == 80.0  # below 15 ... 50 px
    assert M.mspd_recall([12.0], 1280) == 90.0  # thresholds 10 ... 100 px
    assert M.mspd_recall([12.0, 60.0], [640, 1280]) == 60.0  # (8 + 4) / 20


# --- summary -------------------------------------------------------------------------------------


def _records():
    r = M.PoseErrorRecord
    return [
        r(obj_id=1, adds_m=0.0, add_m=0.005, symmetric=False, diameter_m=0.1, re_deg=10.0, te_m=0.001, mssd_m=0.012),
        r(obj_id=1, adds_m=0.03, add_m=0.2, symmetric=False, diameter_m=0.1, re_deg=30.0, te_m=0.003, mssd_m=0.0),
        dict(obj_id=2, adds_m=0.001, add_m=1.0, symmetric=True, diameter_m=0.2, re_deg=1.0, te_m=0.01, visib_fract=0.9),
        dict(obj_id=2, adds_m=0.002, add_m=1.0, symmetric=True, diameter_m=0.2, re_deg=2.0, te_m=0.02),
        dict(obj_id=2, adds_m=0.5, add_m=1.0, symmetric=True, diameter_m=0.2, re_deg=90.0, te_m=0.03),
        dict(obj_id=3, adds_m=0.0, add_m=0.0, symmetric=False, diameter_m=0.1, re_deg=0.0, te_m=0.0, visib_fract=0.05),
    ]


def test_summarize_counts_and_means():
    table = M.summarize(_records(), min_visib_fract=0.1)
    assert [r["obj_id"] for r in table.rows] == [1, 2] and [r["n"] for r in table.rows] == [2, 3]
    o1, o2 = table.rows
    expect1 = dict(
        adds_auc=85.0,
        adds_lt_2cm=50.0,
        add_s_lt_0_1d=50.0,
        re_mean_deg=20.0,
        re_median_deg=20.0,
        te_mean_mm=2.0,
        mssd_recall=90.0,
    )
    expect2 = dict(
        adds_auc=(99 + 98) / 3,
        adds_lt_2cm=200 / 3,
        add_s_lt_0_1d=200 / 3,
        re_mean_deg=31.0,
        re_median_deg=2.0,
        te_mean_mm=20.0,
        mssd_recall=None,
    )
    for row, expect in ((o1, expect1), (o2, expect2)):
        for k, v in expect.items():
            assert row[k] == v if v is None else abs(row[k] - v) < 1e-9, (row["obj_id"], k)
    assert table.mean["n"] == 5 and table.mean["obj_id"] == "mean over objects"
    assert abs(table.mean["adds_auc"] - (85.0 + 197 / 3) / 2) < 1e-9
    assert abs(table.mean["te_mean_mm"] - 11.0) < 1e-9
    assert table.mean["mssd_recall"] == 90.0  # objects without MSSD are skipped
    assert "mspd_recall" not in table.columns and "mssd_recall" in table.columns
    assert len(M.summarize(_records()).rows) == 3  # no visibility filter


def test_format_markdown_has_units():
    md = M.format_markdown(M.summarize(_records()))
    lines = md.splitlines()
    assert len(lines) == 2 + 3 + 1
    for unit in [
        "ADD-S AUC (%, 0-10 cm)",
        "ADD-S < 2 cm (%)",
        "ADD(-S) < 0.1 d (%)",
        "(deg)",
        "TE mean (mm)",
        "MSSD recall (%)",
    ]:
        assert unit in lines[0]
    assert lines[-1].startswith("| mean over objects | 6 |")
    assert all(line.count("|") == lines[0].count("|") for line in lines)


# --- errors -------------------------------------------------------------------------------------


def test_bad_shapes_raise(cloud):
    eye3, t = np.eye(3), np.zeros(3)
    with pytest.raises(ValueError, match=r"got shape \(3, 4\)"):
        M.add_m(np.zeros((3, 4)), t, eye3, t, cloud)
    with pytest.raises(ValueError, match=r"got shape \(4,\)"):
        M.adds_m(eye3, np.zeros(4), eye3, t, cloud)
    with pytest.raises(ValueError, match=r"got shape \(10, 2\)"):
        M.add_m(eye3, t, eye3, t, np.zeros((10, 2)))
    with pytest.raises(ValueError, match=r"got shape \(2, 2\)"):
        M.auc_adds(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"got shape \(0, 3\)"):
        M.chamfer_distance_m(np.zeros((0, 3)), cloud)
    with pytest.raises(ValueError, match=r"got shape \(2, 3\)"):
        M.mssd_m(eye3, t, eye3, t, cloud, np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"got shape \(1, 3\)"):
        M.mssd_m(eye3, t, eye3, t, cloud, np.stack([eye3, eye3]), np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"got shape \(2, 2\)"):
        M.mspd_px(eye3, t, eye3, t, cloud, np.eye(2))
    with pytest.raises(ValueError, match=r"got shape \(3,\)"):
        M.mssd_recall([0.1, 0.2], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="NaN"):
        M.auc_adds([np.nan])
    with pytest.raises(ValueError, match="at least one record"):
        M.summarize([])
