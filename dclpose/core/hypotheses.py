"""Rotation hypotheses after ICP: when the answered pose fits the observed points poorly, try other
rotations about the object's centre, refine the most promising ones, keep the best-fitting pose.

Why: the network's misses on weakly textured objects are gross rotation errors, not small ones
(``bench/failure_modes.py``: 88-100 % of the misses of four fine-tuned meshes are >= 30 deg off,
often near 180 deg), which ICP cannot repair from where it starts; the observed points do say that
the pose is wrong (a low fit score: on the demo objects it ranks a right answer above a wrong one
with AUROC 0.875, ``bench/fit_calibration.py``, docs/OWN_OBJECTS.md). The
search is the classic hypothesise-and-verify of model-based registration, seeded by the network:

1. Seeds: the network's rotation composed, in the object frame, with each of 144 rotations spread
   evenly over SO(3) (``spread_rotations``: every rotation within ~41 deg of one), all at the
   network's translation: the flips and turns a trained network confuses on weakly textured objects,
   and the unknown rotation of an object it never saw (onboarded only), alike.
2. Ranking: each seed's fraction of (a fixed, evenly spaced subset of) the observed points within the
   fit threshold of the model surface, from the ICP model's nearest-point grid: no refinement.
3. Coarse refinement: the ``top_k`` (48) best seeds are refined together (``refine_poses``, one
   vectorised ICP) on ``coarse_points`` (64) evenly spaced observed points for at most
   ``coarse_iterations`` (5) updates, with wider guard rails (``WIDE_ICP``: up to 90 deg and half
   the diameter from the seed), and ranked again by their fit on those points. A seed's first rank says little
   about where it ends: the right rotation is often not among the best few unrefined ones.
4. Verification: the ``final_k`` (2; 4 for an onboarded object) best coarse poses are refined on all
   observed points; a refinement the guard rails refuse is dropped; each survivor's fit score is
   measured as the answer's is (``score_fn``: all observed points, the posed model points).
5. The best survivor replaces the pose only if its fit score is higher than the pose's by at least
   ``min_gain`` (0.05).

A pose whose fit is not improved is returned unchanged: the search can only raise the fit score. It
can pick a wrong pose where a wrong one fits the view better (a near-symmetric turn of an object
seen from one side); docs/OWN_OBJECTS.md measures what it gains and loses. numpy only; units metres;
poses map object -> camera, ``X_cam = R @ X_obj + t``.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from dclpose.core.icp import IcpModel, IcpParams, refine_poses
from dclpose.core.rotations import geodesic_angle_deg, quat_wxyz_to_matrix

#: the ICP a seed is refined with: up to 90 deg and half the diameter from its seed, the first
#: iterations seeing pairs up to 0.2 x diameter away; the other guard rails are the default ones
WIDE_ICP = IcpParams(max_rotation_deg=90.0, max_move_fraction=0.5, max_trim_fraction=0.2)
#: the plastic ratio's relative for super-Fibonacci spirals: the real root of psi^4 = psi + 4
_PSI = 1.533751168755204288118041


HYPOTHESIS_MODES = ("auto", "always", "off")


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@functools.cache
def spread_rotations(n: int) -> np.ndarray:
    """Returns n rotations (n, 3, 3) spread evenly over SO(3), the identity first.

    Super-Fibonacci spirals (Alexa, CVPR 2022): deterministic and even. With 72, every rotation is
    within ~55 deg of one (random sets of 72 leave holes of 68-81 deg; tested), with 144 ~41 deg. The identity is
    prepended in place of the sample nearest to it, so the network's own rotation is always a seed.
    """
    if n < 1:
        raise ValueError(f"spread_rotations needs n >= 1, got {n}")
    s = np.arange(n) + 0.5
    r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    alpha, beta = 2.0 * np.pi * s / np.sqrt(2.0), 2.0 * np.pi * s / _PSI
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], axis=1)
    rots = quat_wxyz_to_matrix(q)
    nearest = int(np.argmax(np.abs(q[:, 0])))  # |w| largest: the smallest angle from the identity
    return _frozen(np.concatenate([np.eye(3)[None], np.delete(rots, nearest, axis=0)]))


@dataclass(frozen=True)
class HypothesisParams:
    """How many seeds are ranked on how many points, and how many of them are refined on how many."""

    score_points: int = 128  # observed points the seeds are ranked on (evenly spaced subset)
    top_k: int = 48  # best-ranked seeds refined (coarse, or on all points where coarse_points is 0)
    # coarse to fine: the top_k seeds are refined together on this many observed points (evenly
    # spaced) for at most coarse_iterations updates, ranked again by their fit on those, and the
    # best final_k refined on all points; 0: the top_k seeds are refined on all points
    coarse_points: int = 64
    coarse_iterations: int = 5
    final_k: int = 2
    # a refined seed replaces the pose only if its fit score is higher by this much: where a loose
    # mask lets background points in, a wrong rotation can fit them a little better than the right
    # one (the demo model's test_masks: 91.9 % without a minimum, 92.7 % with 0.05, under the search
    # of 2026-12-15 morning; bench/hypotheses_ab.py --min-gain, docs/OWN_OBJECTS.md)
    min_gain: float = 0.05
    icp: IcpParams = WIDE_ICP

    def __post_init__(self):
        if min(self.score_points, self.top_k, self.final_k) < 1 or self.coarse_points < 0:
            raise ValueError(f"score_points, top_k and final_k must be >= 1 and coarse_points >= 0: {self}")
        if self.coarse_iterations < 1:
            raise ValueError(f"coarse_iterations must be >= 1, got {self.coarse_iterations}")


@dataclass(frozen=True)
class HypothesisPolicy:
    """When the search runs and with which seeds.

    ``mode`` (``POSE_HYPOTHESES``): "auto" searches a target whose fit score is below ``min_fit``,
    "always" every target, "off" none. Every object gets ``seeds`` rotations spread over SO(3) about
    the network's pose; an object the network was trained on is searched with ``seen``, one it
    never saw (onboarded only) with ``unseen`` (more poses verified: its rotation is a guess).

    ``min_fit_refined`` (``POSE_HYPOTHESIS_FIT_REFINED``) and ``min_turn_deg``
    (``POSE_HYPOTHESIS_TURN_DEG``): for a trained object whose pose the ICP refined (its guard rails
    accepted the move) by turning the network's rotation less than ``min_turn_deg``, "auto" searches
    only below the lower bar ``min_fit_refined``. A fit between the two bars there is most often
    background bled in through a loose mask around a right pose, which no rotation fits better: on
    the demo model's segmenter-like masks 257 of 334 searches found nothing, and 250 of those 257
    poses were right already; the wrong poses the search does fix had mostly been turned far by the
    ICP, or refused by it (docs/BENCHMARKS.md 0.14). A pose the ICP refused, one it turned by
    ``min_turn_deg`` or more, and every onboarded object keep ``min_fit``. ``min_fit_refined`` >=
    ``min_fit`` is the rule before 2026-12-24 (the lower bar is never above ``min_fit``).
    """

    mode: str = "auto"
    min_fit: float = 0.95
    seeds: int = 144
    seen: HypothesisParams = field(default_factory=lambda: HypothesisParams(final_k=2))
    unseen: HypothesisParams = field(default_factory=lambda: HypothesisParams(final_k=4))
    min_fit_refined: float = 0.85
    min_turn_deg: float = 3.0

    def __post_init__(self):
        if self.mode not in HYPOTHESIS_MODES:
            raise ValueError(f"hypotheses mode must be one of {HYPOTHESIS_MODES}, got {self.mode!r}")
        if not 0.0 <= self.min_fit <= 1.0:
            raise ValueError(f"min_fit must be within [0, 1], got {self.min_fit}")
        if not 0.0 <= self.min_fit_refined <= 1.0:
            raise ValueError(f"min_fit_refined must be within [0, 1], got {self.min_fit_refined}")
        if not 0.0 <= self.min_turn_deg <= 180.0:
            raise ValueError(f"min_turn_deg must be within [0, 180], got {self.min_turn_deg}")
        if self.seeds < 2:
            raise ValueError(f"seeds must be >= 2 (the first is the network's own rotation), got {self.seeds}")

    def refining(self, top_k: int | None) -> HypothesisPolicy:
        """This policy with ``top_k`` seeds refined per search, trained and onboarded objects alike
        (``POSE_HYPOTHESIS_REFINE``; None: unchanged)."""
        if top_k is None:
            return self
        return replace(self, seen=replace(self.seen, top_k=top_k), unseen=replace(self.unseen, top_k=top_k))

    def bar(self, unseen: bool, icp_applied: bool, icp_turn_deg: float) -> float:
        """The fit below which "auto" searches: ``min_fit_refined`` (never above ``min_fit``) for a
        trained object the ICP refined by a turn under ``min_turn_deg``, else ``min_fit``."""
        if icp_applied and not unseen and icp_turn_deg < self.min_turn_deg:
            return min(self.min_fit_refined, self.min_fit)
        return self.min_fit

    def plan(
        self, fit: float, unseen: bool, icp_applied: bool, icp_turn_deg: float
    ) -> tuple[str | None, np.ndarray | None, HypothesisParams | None]:
        """Returns (reason not to search or None, the seed rotations, their params) for a pose's fit
        (``icp_applied``: the pose is the ICP's refinement of the network's; ``icp_turn_deg``: the
        angle it turned the network's rotation by)."""
        if self.mode == "off":
            return "disabled", None, None
        if self.mode == "auto" and fit >= self.bar(unseen, icp_applied, icp_turn_deg):
            return "good_fit", None, None
        return None, spread_rotations(self.seeds), self.unseen if unseen else self.seen


def not_searched(reason: str) -> dict:
    """The answer's refinement.hypotheses block of a target the search did not run on."""
    return {
        "searched": False,
        "reason": reason,
        "improved": False,
        "seeds": 0,
        "refined": 0,
        "fit_before": None,
        "turned_deg": 0.0,
    }


@dataclass(frozen=True)
class HypothesisResult:
    """The chosen pose and what the search did (``improved``: it replaced the input pose)."""

    R: np.ndarray
    t: np.ndarray
    fit: float
    fit_before: float
    improved: bool
    seeds: int
    refined: int
    turned_deg: float  # angle between the input and the answered rotation (0 when not improved)
    seconds: float

    def summary(self) -> dict:
        """The answer's refinement.hypotheses block (JSON-able)."""
        return {
            "searched": True,
            "reason": None,
            "improved": self.improved,
            "seeds": self.seeds,
            "refined": self.refined,
            "fit_before": round(self.fit_before, 4),
            "turned_deg": round(self.turned_deg, 3),
        }


def _evenly_spaced(points: np.ndarray, n: int) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).round().astype(int)]


def rank_seeds(model: IcpModel, points_cam_m: np.ndarray, R_seeds: np.ndarray, t_m: np.ndarray, radius_m: float):
    """Returns each seed's fraction (S,) of the points within radius_m of the model surface.

    ``t_m`` is one translation (3,) for every seed or one per seed (S, 3). The points go into the
    object frame of each seed (``(x - t) @ R``) and are looked up in the ICP model's grid (its
    nearest-point distance: within a voxel of the exact one, enough to rank).
    """
    x = np.asarray(points_cam_m, np.float64)
    t = np.asarray(t_m, np.float64).reshape(-1, 3)
    obj = np.einsum("snj,sjk->snk", x[None] - t[:, None], R_seeds)  # (S, n, 3): (x - t) @ R for each seed
    _, d2 = model.nearest(obj.reshape(-1, 3))
    return (d2.reshape(len(R_seeds), -1) <= radius_m * radius_m).mean(axis=1)


def search_rotations(
    model: IcpModel,
    points_cam_m,
    R_net,
    t_net_m,
    rotations_obj: np.ndarray,
    score_fn: Callable[[np.ndarray, np.ndarray], float],
    radius_m: float,
    R_pose,
    t_pose_m,
    fit_pose: float,
    params: HypothesisParams = HypothesisParams(),
) -> HypothesisResult:
    """Returns the best-fitting of the pose (R_pose, t_pose_m, fit_pose) and the refined seeds.

    ``R_net @ rotations_obj[k]`` at ``t_net_m`` are the seeds (the identity, if first, is skipped:
    the pose came from it); ``score_fn(R, t)`` is the answer's fit score of a pose; ``radius_m`` its
    threshold (the seeds are ranked with it).
    """
    t_start = time.perf_counter()
    x = np.asarray(points_cam_m, np.float64).reshape(-1, 3)
    R_net = np.asarray(R_net, np.float64).reshape(3, 3)
    t_net = np.asarray(t_net_m, np.float64).reshape(3)
    rots = np.asarray(rotations_obj, np.float64)
    if len(rots) and np.allclose(rots[0], np.eye(3)):
        rots = rots[1:]
    R_seeds = R_net[None] @ rots
    R_pose = np.asarray(R_pose, np.float64).reshape(3, 3)
    best = (float(fit_pose), R_pose, np.asarray(t_pose_m, np.float64).reshape(3))
    bar = float(fit_pose) + params.min_gain  # what a seed must reach to replace the pose
    refined, improved = 0, False
    if len(R_seeds) and len(x):
        ranks = rank_seeds(model, _evenly_spaced(x, params.score_points), R_seeds, t_net, radius_m)
        top = np.argsort(-ranks, kind="stable")[: params.top_k]
        R_try, t_try = R_seeds[top], np.repeat(t_net[None], len(top), axis=0)
        refined = len(top)
        if params.coarse_points and len(x) > params.coarse_points:
            xs = _evenly_spaced(x, params.coarse_points)
            icp_coarse = replace(params.icp, max_iterations=params.coarse_iterations)
            coarse = [r for r in refine_poses(model, xs, R_try, t_try, icp_coarse) if r.applied]
            if coarse:
                Rc, tc = np.stack([r.R for r in coarse]), np.stack([r.t for r in coarse])
                keep = np.argsort(-rank_seeds(model, xs, Rc, tc, radius_m), kind="stable")[: params.final_k]
                R_try, t_try = Rc[keep], tc[keep]
            else:
                R_try = R_try[:0]
        for res in refine_poses(model, x, R_try, t_try, params.icp) if len(R_try) else []:
            if not res.applied:
                continue
            f = float(score_fn(res.R, res.t))
            if f >= bar and f > best[0]:
                best, improved = (f, res.R, res.t), True
    turned = float(geodesic_angle_deg(R_pose, best[1])) if improved else 0.0
    return HypothesisResult(
        R=best[1],
        t=best[2],
        fit=best[0],
        fit_before=float(fit_pose),
        improved=improved,
        seeds=len(R_seeds),
        refined=refined,
        turned_deg=turned,
        seconds=time.perf_counter() - t_start,
    )


def search_if_needed(
    policy: HypothesisPolicy,
    model: IcpModel,
    points_cam_m,
    model_points_m,
    threshold_m: float,
    R_net,
    t_net_m,
    R_pose,
    t_pose_m,
    fit_pose: float,
    unseen: bool,
    icp_applied: bool,
    icp_turn_deg: float,
) -> tuple[np.ndarray, np.ndarray, float, dict, HypothesisResult | None]:
    """Returns (R, t, fit, the refinement.hypotheses block, the result or None) of one target.

    The policy decides from the pose's fit (and whether and how far the ICP turned it) whether to search; the
    fit score of a candidate is :func:`dclpose.core.fit.fit_score` of all observed points against
    ``model_points_m`` (the answer's).
    """
    from dclpose.core.fit import fit_score

    reason, rotations, params = policy.plan(fit_pose, unseen, icp_applied, icp_turn_deg)
    if reason is not None or rotations is None or params is None:
        return np.asarray(R_pose), np.asarray(t_pose_m), fit_pose, not_searched(reason or "disabled"), None
    obs = np.asarray(points_cam_m, np.float64)

    def score(R, t) -> float:
        return fit_score(obs, model_points_m, R, t, threshold_m)

    res = search_rotations(
        model, obs, R_net, t_net_m, rotations, score, threshold_m, R_pose, t_pose_m, fit_pose, params
    )
    return res.R, res.t, res.fit, res.summary(), res
