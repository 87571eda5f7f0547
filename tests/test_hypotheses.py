"""The rotation search after the ICP (dclpose.core.hypotheses): its seed set, its ranking, that it
repairs a flipped pose the ICP cannot (coarse to fine, and refining on all points), and that it
never answers a worse fit than it was given.

Views are the ICP tests' (test_icp.view): a dense visible sample of the committed duck mesh.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_icp import demo_mesh, diameter, view

from dclpose.core.fit import fit_score, fit_threshold_m, median_spacing_m
from dclpose.core.hypotheses import (
    HypothesisParams,
    HypothesisPolicy,
    not_searched,
    rank_seeds,
    search_if_needed,
    search_rotations,
    spread_rotations,
)
from dclpose.core.icp import build_icp_model, refine_pose
from dclpose.core.mesh import sample_surface
from dclpose.core.rotations import axis_angle_to_matrix, geodesic_angle_deg, is_rotation_matrix, random_rotations
from dclpose.core.spatial import nearest_distances


def _distinct(rots: np.ndarray, min_deg: float) -> bool:
    d = geodesic_angle_deg(rots[:, None], rots[None])
    return bool((d[~np.eye(len(rots), dtype=bool)] > min_deg).all())


# measured (3000 random probes): 79.9 / 54.4 / 40.8 / 36.5 deg; five sets of random rotations of
# 24 / 72 / 200 leave 94-118 / 68-81 / 52-58 deg
@pytest.mark.parametrize("n, bound_deg", [(24, 85.0), (72, 58.0), (144, 46.0), (200, 40.0)])
def test_spread_rotations_cover_so3(n, bound_deg):
    S = spread_rotations(n)
    assert S.shape == (n, 3, 3) and is_rotation_matrix(S).all()
    np.testing.assert_array_equal(S[0], np.eye(3))
    assert _distinct(S, 5.0)
    probe = random_rotations(3000, np.random.default_rng(0))
    nearest = geodesic_angle_deg(probe[:, None], S[None]).min(axis=1)
    assert nearest.max() < bound_deg
    np.testing.assert_array_equal(spread_rotations(n), S)  # deterministic
    with pytest.raises(ValueError):
        spread_rotations(0)


@pytest.fixture(scope="module")
def duck():
    v, f = demo_mesh()
    d = diameter(v)
    model = build_icp_model(v, f, d)
    points_m = sample_surface(v, f, 512, np.random.default_rng(0))[0]  # the feature cache's N_Y points
    return v, f, d, model, np.asarray(points_m, np.float64)


def _case(duck, seed: int):
    v, f, d, model, pts = duck
    rng = np.random.default_rng(seed)
    R = random_rotations(1, rng)[0]
    t = np.array([0.01, -0.02, 0.6])
    obs = view(v, f, R, t, rng, n_points=512)
    tau = fit_threshold_m(d, median_spacing_m(pts))
    return R, t, obs, tau


def test_rank_seeds_is_the_fraction_within_the_threshold(duck):
    _, _, _, model, pts = duck
    R, t, obs, tau = _case(duck, 1)
    seeds = R[None] @ spread_rotations(8)
    ranks = rank_seeds(model, obs, seeds, t, tau)
    for k, Rs in enumerate(seeds):
        x_obj = (obs - t) @ Rs
        exact = np.mean(nearest_distances(x_obj, model.points) <= tau)
        assert abs(ranks[k] - exact) < 0.03  # the grid lookup is within a voxel of the exact distance
    assert np.argmax(ranks) == 0  # the true rotation ranks first
    # one translation per seed: a seed moved off by 3 x the threshold loses its points
    ts = np.repeat(t[None], len(seeds), axis=0)
    ts[0] += [3 * tau, 0.0, 0.0]
    moved = rank_seeds(model, obs, seeds, ts, tau)
    np.testing.assert_array_equal(moved[1:], ranks[1:])
    assert moved[0] < 0.5 * ranks[0]


@pytest.mark.parametrize(
    "seed, params",
    [
        (2, HypothesisParams()),  # the default: 48 seeds coarse on 64 points, the best 2 on all
        (3, HypothesisParams()),
        (4, HypothesisParams()),
        (2, HypothesisParams(top_k=8, coarse_points=0)),  # no coarse stage: 8 seeds on all points
    ],
)
def test_a_flipped_pose_is_repaired_where_the_icp_cannot(duck, seed, params):
    _, _, d, model, pts = duck
    R_true, t_true, obs, tau = _case(duck, seed)
    flip = axis_angle_to_matrix(np.array([0.0, 0.0, np.pi]))  # 180 deg about the object's z
    R_net = R_true @ flip @ axis_angle_to_matrix(np.array([0.05, -0.04, 0.03]))  # plus a few degrees
    t_net = t_true + np.array([0.004, -0.003, 0.005])
    icp = refine_pose(model, obs, R_net, t_net)
    R0, t0 = (icp.R, icp.t) if icp.applied else (R_net, t_net)
    assert geodesic_angle_deg(R0, R_true) > 90  # the ICP alone stays flipped
    fit0 = fit_score(obs, pts, R0, t0, tau)

    res = search_rotations(
        model,
        obs,
        R_net,
        t_net,
        spread_rotations(144),
        lambda R, t: fit_score(obs, pts, R, t, tau),
        tau,
        R0,
        t0,
        fit0,
        params,
    )
    assert res.improved and res.fit > fit0
    assert geodesic_angle_deg(res.R, R_true) < 2.0
    assert np.linalg.norm(res.t - t_true) < 0.01 * d
    assert res.seeds == 143 and res.refined == params.top_k
    assert res.turned_deg == pytest.approx(float(geodesic_angle_deg(R0, res.R)), abs=1e-6)
    assert is_rotation_matrix(res.R)


def test_a_right_pose_is_kept(duck):
    _, _, _, model, pts = duck
    R_true, t_true, obs, tau = _case(duck, 5)
    icp = refine_pose(model, obs, R_true, t_true)
    fit0 = fit_score(obs, pts, icp.R, icp.t, tau)

    res = search_rotations(
        model,
        obs,
        R_true,
        t_true,
        spread_rotations(144),
        lambda R, t: fit_score(obs, pts, R, t, tau),
        tau,
        icp.R,
        icp.t,
        fit0,
    )
    assert not res.improved and res.fit == fit0 and res.turned_deg == 0.0
    np.testing.assert_array_equal(res.R, icp.R)
    np.testing.assert_array_equal(res.t, icp.t)


def test_the_answered_fit_never_drops(duck):
    """Whatever the start, the search answers the pose it got or one with a strictly higher fit score."""
    _, _, _, model, pts = duck
    rng = np.random.default_rng(6)
    for seed in range(7, 12):
        _, t, obs, tau = _case(duck, seed)
        R_start = random_rotations(1, rng)[0]
        fit0 = fit_score(obs, pts, R_start, t, tau)

        def score(R, t_, obs=obs, tau=tau):
            return fit_score(obs, pts, R, t_, tau)

        res = search_rotations(
            model, obs, R_start, t, spread_rotations(24), score, tau, R_start, t, fit0, HypothesisParams(top_k=2)
        )
        assert res.fit >= fit0
        assert res.fit == pytest.approx(fit_score(obs, pts, res.R, res.t, tau))
        assert res.improved == (res.fit > fit0)


def test_the_policy_picks_when_and_which_seeds():
    p = HypothesisPolicy()
    assert p.mode == "auto" and p.min_fit == 0.95
    # a pose the ICP refused: the network's, searched below min_fit
    assert p.plan(0.95, unseen=False, icp_applied=False, icp_turn_deg=0.0)[0] == "good_fit"
    reason, rots, params = p.plan(0.94, unseen=False, icp_applied=False, icp_turn_deg=0.0)
    assert reason is None and rots is spread_rotations(144) and (params.top_k, params.final_k) == (48, 2)
    assert (params.coarse_points, params.coarse_iterations) == (64, 5)
    reason, rots, params = p.plan(0.99, unseen=True, icp_applied=False, icp_turn_deg=0.0)
    assert reason == "good_fit"
    reason, rots, params = HypothesisPolicy("always").plan(1.0, unseen=True, icp_applied=True, icp_turn_deg=0.0)
    assert reason is None and len(rots) == 144 and (params.top_k, params.final_k) == (48, 4)
    assert HypothesisPolicy("off").plan(0.0, unseen=True, icp_applied=False, icp_turn_deg=0.0)[0] == "disabled"
    for bad in (
        lambda: HypothesisPolicy("sometimes"),
        lambda: HypothesisPolicy("auto", 1.5),
        lambda: HypothesisPolicy(min_fit_refined=-0.1),
        lambda: HypothesisPolicy(min_turn_deg=181.0),
        lambda: HypothesisPolicy(seeds=1),
        lambda: HypothesisParams(top_k=0),
        lambda: HypothesisParams(final_k=0),
        lambda: HypothesisParams(coarse_points=-1),
        lambda: HypothesisParams(coarse_iterations=0),
    ):
        with pytest.raises(ValueError):
            bad()


def test_a_refined_pose_turned_little_is_searched_only_below_the_lower_bar():
    """Background bled in through a loose mask lowers the fit of a right pose (the ICP refined it
    and barely turned it): searched below min_fit_refined only. A pose the ICP turned far, one it
    refused and an onboarded object's keep min_fit (docs/BENCHMARKS.md 0.14)."""
    p = HypothesisPolicy(min_fit=0.95, min_fit_refined=0.85, min_turn_deg=4.0)  # explicit, not the defaults
    assert p.plan(0.90, unseen=False, icp_applied=True, icp_turn_deg=3.9)[0] == "good_fit"
    assert p.plan(0.84, unseen=False, icp_applied=True, icp_turn_deg=3.9)[0] is None
    assert p.plan(0.90, unseen=False, icp_applied=True, icp_turn_deg=4.0)[0] is None  # turned far
    assert p.plan(0.90, unseen=False, icp_applied=False, icp_turn_deg=0.0)[0] is None  # refused
    assert p.plan(0.90, unseen=True, icp_applied=True, icp_turn_deg=0.0)[0] is None  # onboarded
    assert p.plan(0.95, unseen=False, icp_applied=True, icp_turn_deg=30.0)[0] == "good_fit"
    # the lower bar is never above min_fit: POSE_HYPOTHESIS_FIT=0.8 searches below 0.8 everywhere
    low = HypothesisPolicy(min_fit=0.8, min_fit_refined=0.85)
    assert low.bar(False, True, 0.0) == low.bar(False, False, 0.0) == 0.8
    # min_fit_refined = min_fit: the rule before 2026-12-24 (the fit alone decides)
    old = HypothesisPolicy(min_fit=0.95, min_fit_refined=0.95)
    assert all(old.bar(u, a, d) == 0.95 for u in (False, True) for a in (False, True) for d in (0.0, 10.0))


def test_search_if_needed_returns_the_answer_block(duck):
    _, _, _, model, pts = duck
    R_true, t, obs, tau = _case(duck, 13)
    fit0 = fit_score(obs, pts, R_true, t, tau)
    R, t2, fit, block, res = search_if_needed(
        HypothesisPolicy("auto", min_fit=0.0), model, obs, pts, tau, R_true, t, R_true, t, fit0, False, True, 0.0
    )
    assert res is None and block == not_searched("good_fit") and fit == fit0
    R, t2, fit, block, res = search_if_needed(
        HypothesisPolicy("always"), model, obs, pts, tau, R_true, t, R_true, t, fit0, False, True, 0.0
    )
    assert res is not None and block["searched"] and block["seeds"] == 143 and block["refined"] == 48
    assert set(block) == set(not_searched("x"))
