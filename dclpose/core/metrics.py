"""Pose-error metrics equal to bop_toolkit ``pose_error.py``, numpy only (scipy's cKDTree and
ConvexHull speed them up where scipy is installed; the values do not depend on it).

Conventions: poses map object -> camera, ``X_cam = R @ X_obj + t``; every distance is in
metres (``_m``), image distances in pixels (``_px``), angles in degrees (``_deg``); every rate
(AUC, "< 2 cm", recalls) is a percentage in [0, 100]. ``t`` may be given as (3,) or (3, 1).

Definitions: ``add_m`` / ``adds_m`` / ``mssd_m`` / ``mspd_px`` are bop_toolkit's ``add`` / ``adi`` /
``mssd`` / ``mspd`` (the same formulas; score them over the model file's vertices, as BOP does:
``dclpose.core.evaluation.pose_error_record`` does); ``rotation_error_deg`` is its ``re`` (the raw
geodesic angle) and ``rotation_error_sym_deg`` the symmetry-aware one; ``translation_error_m`` its
``te``. "ADD(-S) < 0.1 d": ADD-S for objects with any declared symmetry (discrete or continuous),
else ADD, below 0.1 x the models_info diameter. The AUC is YCB-Video's as DenseFusion reports it:
the ADD-S accuracy-threshold curve over thresholds 0 .. 0.1 m, integrated exactly over the
sorted distances (:func:`auc_adds`). MSSD / MSPD recalls use BOP 2019's thresholds.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from .rotations import geodesic_angle_deg
from .spatial import extreme_indices, nearest_distances

#: BOP 2019 MSSD thresholds, as fractions of the object diameter (0.05, 0.10, ..., 0.50).
MSSD_THRESHOLD_FRACTIONS = np.round(np.arange(1, 11) * 0.05, 10)
#: BOP 2019 MSPD thresholds in pixels for a 640-pixel-wide image (5, 10, ..., 50).
MSPD_THRESHOLDS_PX_AT_640 = np.arange(1, 11) * 5.0
#: points x symmetries transformed at once in MSSD / MSPD (bounds the memory to ~ 50 MB a step)
_CHUNK_POINTS = 2_000_000
#: largest probe subset (points whose maxima bound MSSD / MSPD from below) without scipy
_PROBE_POINTS = 1024
#: probe points of the first, coarsest bound
_FEW_PROBES = 48


def _fixed(x, shapes: tuple, name: str) -> np.ndarray:
    """``x`` as float64 if its shape is one of ``shapes``; else ValueError naming the shape."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape not in shapes:
        raise ValueError(f"{name} must have shape {' or '.join(map(str, shapes))}, got shape {a.shape}")
    return a


def _points(points, name: str) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N >= 1, got shape {a.shape}")
    return a


def _pose_pair(R_est, t_est, R_gt, t_gt):
    """Checked (R_est, t_est, R_gt, t_gt) with R (3, 3) and t reshaped to (3,)."""
    rs, ts = ((3, 3),), ((3,), (3, 1))
    return (
        _fixed(R_est, rs, "R_est"),
        _fixed(t_est, ts, "t_est").reshape(3),
        _fixed(R_gt, rs, "R_gt"),
        _fixed(t_gt, ts, "t_gt").reshape(3),
    )


def _errors_1d(values, name: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N,) with N >= 1, got shape {a.shape}")
    if np.any(np.isnan(a)) or np.any(a < 0):
        raise ValueError(f"{name} of shape {a.shape} contains NaN or negative values")
    return a


def _nearest_m(query: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(M,) distance from each query point to its nearest point: scipy's cKDTree where scipy is
    installed (faster on large sets), else the exact numpy brute force (the same distances)."""
    try:
        from scipy.spatial import cKDTree  # optional (the `cv` extra): not needed to serve
    except ImportError:
        return nearest_distances(query, points)
    # exact nearest distances with any tree layout; this one builds fastest
    return cKDTree(points, balanced_tree=False, compact_nodes=False).query(query, k=1)[0]


def _transform(points_m: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return points_m @ R.T + t


def add_m(R_est, t_est, R_gt, t_gt, points_m) -> float:
    """Return ADD in metres: mean distance between corresponding model points in the two poses.

    Args:
        R_est, R_gt: (3, 3) rotations; t_est, t_gt: (3,) or (3, 1) translations in metres.
        points_m: (N, 3) model points in the object frame, metres.

    Returns:
        mean_p ||(R_est p + t_est) - (R_gt p + t_gt)||, metres (float).
    """
    R_est, t_est, R_gt, t_gt = _pose_pair(R_est, t_est, R_gt, t_gt)
    pts = _points(points_m, "points_m")
    diff = _transform(pts, R_est, t_est) - _transform(pts, R_gt, t_gt)
    return float(np.linalg.norm(diff, axis=1).mean())


def adds_m(R_est, t_est, R_gt, t_gt, points_m) -> float:
    """Return ADD-S in metres: mean over GT-posed points of the nearest estimated-posed point.

    mean_p min_q ||(R_gt p + t_gt) - (R_est q + t_est)|| over model points p, q (exact nearest
    neighbours); ADD-S <= ADD. Args and units as :func:`add_m`.
    """
    R_est, t_est, R_gt, t_gt = _pose_pair(R_est, t_est, R_gt, t_gt)
    pts = _points(points_m, "points_m")
    dist = _nearest_m(_transform(pts, R_gt, t_gt), _transform(pts, R_est, t_est))
    return float(np.mean(dist))


def add_or_adds_m(R_est, t_est, R_gt, t_gt, points_m, symmetric: bool) -> float:
    """Return ADD-S (metres) if ``symmetric`` else ADD (metres): the "ADD(-S)" of DenseFusion."""
    fn = adds_m if symmetric else add_m
    return fn(R_est, t_est, R_gt, t_gt, points_m)


def auc_adds(distances_m, max_threshold_m: float = 0.1) -> float:
    """Return the area under the accuracy-threshold curve on [0, max_threshold_m], in percent.

    accuracy(tau) = fraction of distances <= tau is a step function rising by 1/n at each
    sorted distance; its integral is exact in closed form, each distance d contributing
    max(0, M - d) / n:  AUC = 100 / M * mean_i max(0, M - d_i). Distances >= M (and ``inf``,
    e.g. a missed detection) contribute 0. DenseFusion's MATLAB ``VOCap`` takes the accuracy
    at the *right* end of each step, adding 100 * d_k / (n * M) (d_k: the largest distance
    below M; at most 100 / n points) to this exact value.

    Args:
        distances_m: (N,) ADD-S (or ADD) distances in metres, N >= 1, non-negative.
        max_threshold_m: upper end M of the threshold range, metres (0.1 in DenseFusion).

    Returns:
        AUC in percent, 0..100 (100 when every distance is 0).
    """
    d = _errors_1d(distances_m, "distances_m")
    if not max_threshold_m > 0:
        raise ValueError(f"max_threshold_m must be > 0, got {max_threshold_m!r}")
    m = float(max_threshold_m)
    return float(100.0 * np.mean(np.clip(m - d, 0.0, m)) / m)


def rotation_error_deg(R_est, R_gt) -> float | np.ndarray:
    """Return the geodesic rotation error in degrees, in [0, 180] (batched over (..., 3, 3)):
    bop_toolkit's ``re``, blind to symmetries (:func:`rotation_error_sym_deg` is not)."""
    err = geodesic_angle_deg(R_est, R_gt)
    return float(err) if np.ndim(err) == 0 else err


def _angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between vectors (..., 3), as atan2(|a x b|, a . b): accurate near 0."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def _geodesic_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) between (..., 3, 3) rotations, atan2 form (accurate near 0 and
    180: sin from the skew part of R_a^T R_b, cos from its trace)."""
    M = np.swapaxes(R_a, -1, -2) @ R_b
    skew = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1)
    return np.degrees(np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), 0.5 * (np.trace(M, axis1=-2, axis2=-1) - 1.0)))


def rotation_error_sym_deg(R_est, R_gt, syms_R=None, axes=None) -> float:
    """Return the symmetry-aware rotation error in degrees, in [0, 180].

    - No symmetry: the geodesic angle between R_est and R_gt.
    - Discrete symmetries only: min over S in ``syms_R`` of the geodesic angle between R_est and
      R_gt R_S (the poses the object cannot be told apart from).
    - A continuous symmetry about axis a (object frame): the rotation about a is unobservable,
      so the error is the angle between the axis in the camera frame as estimated and as true,
      min over the discrete symmetries S (flips: a 180 deg turn that maps a to -a makes the
      axis' sign irrelevant): min_S angle(R_gt a, R_est R_S^T a). This is exactly
      min over theta of the geodesic angle between R_est and R_gt R_a(theta) R_S. With several
      continuous axes, the minimum over the axes.

    Args:
        R_est, R_gt: (3, 3) object -> camera rotations.
        syms_R: (K, 3, 3) discrete symmetry rotations with the identity (None: identity only);
            without ``axes`` this may also be a full discretised set (continuous ones sampled).
        axes: (C, 3) continuous-symmetry axes in the object frame (None or empty: none).
    """
    R_est = _fixed(R_est, ((3, 3),), "R_est")
    R_gt = _fixed(R_gt, ((3, 3),), "R_gt")
    sr, _ = _symmetries(syms_R, None)
    ax = np.zeros((0, 3)) if axes is None else np.asarray(axes, np.float64).reshape(-1, 3)
    if len(ax) == 0:
        return float(_geodesic_deg(R_est, R_gt @ sr).min())
    ax = ax / np.linalg.norm(ax, axis=1, keepdims=True)
    true_axes = ax @ R_gt.T  # (C, 3): R_gt a
    est_axes = np.einsum("ij,sjk,ck->sci", R_est, np.swapaxes(sr, 1, 2), ax)  # (S, C, 3): R_est S^T a
    return float(_angle_between_deg(est_axes, true_axes[None]).min())


def translation_error_m(t_est, t_gt) -> float | np.ndarray:
    """Return ||t_est - t_gt|| in metres; t given as (3,), (3, 1) or batched (..., 3)."""
    a, b = np.asarray(t_est, np.float64), np.asarray(t_gt, np.float64)
    a, b = (x.reshape(3) if x.shape == (3, 1) else x for x in (a, b))
    for x, name in ((a, "t_est"), (b, "t_gt")):
        if x.ndim == 0 or x.shape[-1] != 3:
            raise ValueError(f"{name} must have shape (..., 3), got shape {x.shape}")
    err = np.linalg.norm(a - b, axis=-1)
    return float(err) if err.ndim == 0 else err


def chamfer_distance_m(points_a_m, points_b_m) -> float:
    """Return the symmetric Chamfer distance in metres between two point sets.

    CD = ( mean_{a in A} min_{b in B} ||a - b|| + mean_{b in B} min_{a in A} ||a - b|| ) / 2,
    i.e. the average of the two directed mean nearest-neighbour distances (not squared).

    Args:
        points_a_m: (N, 3) points, metres. points_b_m: (M, 3) points, metres.
    """
    a = _points(points_a_m, "points_a_m")
    b = _points(points_b_m, "points_b_m")
    d_ab = _nearest_m(a, b)
    d_ba = _nearest_m(b, a)
    return float(0.5 * (d_ab.mean() + d_ba.mean()))


def _symmetries(syms_R, syms_t):
    if syms_R is None:
        if syms_t is not None:
            raise ValueError("syms_t given without syms_R")
        return np.eye(3)[None], np.zeros((1, 3))
    sr = np.asarray(syms_R, dtype=np.float64)
    if sr.ndim != 3 or sr.shape[1:] != (3, 3) or sr.shape[0] == 0:
        raise ValueError(f"syms_R must have shape (S, 3, 3) with S >= 1, got shape {sr.shape}")
    st = np.zeros((sr.shape[0], 3)) if syms_t is None else np.asarray(syms_t, dtype=np.float64)
    if st.shape != (sr.shape[0], 3):
        raise ValueError(f"syms_t must have shape ({sr.shape[0]}, 3), got shape {st.shape}")
    return sr, st


def probe_indices(points_m) -> np.ndarray:
    """Indices of the points that bound MSSD / MSPD from below: the convex hull's vertices where
    scipy is installed (for MSSD the bound is then exact: a point distance between two rigid
    poses is convex in the point, so its maximum over the points is attained on the hull), else
    the extreme points along 13 directions and an even subset, at most ~1000 points.

    Any subset gives the same MSSD / MSPD; only the speed depends on it.
    """
    pts = _points(points_m, "points_m")
    try:
        from scipy.spatial import ConvexHull, QhullError  # optional (the `cv` extra)
    except ImportError:
        ConvexHull = None
    if ConvexHull is not None and len(pts) > 4:
        try:
            return np.sort(ConvexHull(pts).vertices).astype(np.int64)
        except (QhullError, ValueError):  # flat or degenerate point sets
            pass
    extremes = extreme_indices(pts)
    even = np.linspace(0, len(pts) - 1, min(len(pts), _PROBE_POINTS)).astype(np.int64)
    return np.unique(np.concatenate([extremes, even]))


def _sym_maxima(R_sym, t_sym, pts, est, proj) -> np.ndarray:
    """(S,) max over the points of ||proj(R_sym p + t_sym) - est||, chunked over symmetries."""
    chunk = max(1, _CHUNK_POINTS // len(pts))
    out = np.empty(len(R_sym))
    for i in range(0, len(R_sym), chunk):
        Rc = R_sym[i : i + chunk]
        # one matrix product for the chunk: columns 3s .. 3s+2 of W are R_s^T, so row n of
        # pts @ W holds (R_s p_n) for every s
        W = np.swapaxes(Rc, 1, 2).transpose(1, 0, 2).reshape(3, 3 * len(Rc))
        gt = proj((pts @ W).reshape(len(pts), len(Rc), 3) + t_sym[i : i + chunk])  # (N, s, D)
        d = gt - est[:, None, :]
        sq = d[..., 0] * d[..., 0]
        for k in range(1, d.shape[-1]):
            sq += d[..., k] * d[..., k]
        out[i : i + chunk] = np.sqrt(sq.max(axis=0))  # sqrt is monotone: the max of the norms
    return out


def _max_over_points_min_over_syms(R_est, t_est, R_gt, t_gt, points_m, syms_R, syms_t, proj, probe_idx=None):
    """min over symmetries S of max_p ||proj(pose_est p) - proj(pose_gt S p)|| (bop_toolkit's
    loop), computed exactly by branch and bound: a maximum over a subset of the points is a lower
    bound of the maximum over all of them. The symmetries are bounded over a few probe points,
    then, in increasing order of that bound, over the probe (``probe_idx``), then over every
    point, until the next bound is no lower than the best full maximum (no symmetry left out
    could beat it)."""
    R_est, t_est, R_gt, t_gt = _pose_pair(R_est, t_est, R_gt, t_gt)
    pts = _points(points_m, "points_m")
    sr, st = _symmetries(syms_R, syms_t)
    est = proj(_transform(pts, R_est, t_est))  # (N, D)
    R_sym = R_gt @ sr  # (S, 3, 3): the GT pose composed with each symmetry
    t_sym = st @ R_gt.T + t_gt  # (S, 3)
    if len(sr) == 1:
        return float(_sym_maxima(R_sym, t_sym, pts, est, proj)[0])
    probe = probe_indices(pts) if probe_idx is None else np.asarray(probe_idx, np.int64)
    few = probe[np.linspace(0, len(probe) - 1, min(len(probe), _FEW_PROBES)).astype(np.int64)]
    levels = [few, probe, None]  # None: every point

    def maxima(sel, level):
        idx = levels[level]
        return _sym_maxima(
            R_sym[sel], t_sym[sel], pts if idx is None else pts[idx], est if idx is None else est[idx], proj
        )

    bound = maxima(np.arange(len(sr)), 0)
    order = np.argsort(bound, kind="stable")
    best, start, size = np.inf, 0, 1
    while start < len(order) and bound[order[start]] < best:
        sel = order[start : start + size]
        for level in (1, 2):
            sel = sel[bound[sel] < best]
            if not len(sel):
                break
            bound[sel] = maxima(sel, level)
        if len(sel):
            best = min(best, float(bound[sel].min()))
        start, size = start + size, min(2 * size, 64)
    return best


def mssd_m(R_est, t_est, R_gt, t_gt, points_m, syms_R=None, syms_t=None, probe_idx=None) -> float:
    """Return MSSD in metres: min over symmetries of the max 3D point distance (BOP 2019).

    e = min_{S in syms} max_p ||(R_est p + t_est) - (R_gt (R_S p + t_S) + t_gt)||, bop_toolkit's
    ``mssd`` (computed without scoring every symmetry over every point: see
    :func:`probe_indices`; the value is the same).

    Args:
        R_est, R_gt: (3, 3); t_est, t_gt: (3,) or (3, 1), metres.
        points_m: (N, 3) model points (BOP uses the eval-model vertices), metres.
        syms_R: (S, 3, 3) symmetry rotations, identity included by the caller (None: identity).
        syms_t: (S, 3) symmetry offsets in metres (BOP's are mm: convert first; None: zeros).
        probe_idx: indices of points_m for the lower bounds (None: :func:`probe_indices`; pass
            them precomputed when scoring many poses of one object).
    """
    return _max_over_points_min_over_syms(R_est, t_est, R_gt, t_gt, points_m, syms_R, syms_t, lambda x: x, probe_idx)


def mspd_px(R_est, t_est, R_gt, t_gt, points_m, K, syms_R=None, syms_t=None, probe_idx=None) -> float:
    """Return MSPD in pixels: min over symmetries of the max 2D projection distance (BOP 2019).

    e = min_{S in syms} max_p ||pi(K, R_est p + t_est) - pi(K, R_gt (R_S p + t_S) + t_gt)||,
    pi = perspective projection with intrinsics K (bop_toolkit's ``mspd``). Args as
    :func:`mssd_m` plus K: (3, 3) camera intrinsics in pixels. Points must lie in front of the
    camera.
    """
    Km = _fixed(K, ((3, 3),), "K")

    def project(x):
        uvw = x @ Km.T
        return uvw[..., :2] / uvw[..., 2:3]

    return _max_over_points_min_over_syms(R_est, t_est, R_gt, t_gt, points_m, syms_R, syms_t, project, probe_idx)


def _mean_recall(errors, errors_name, scale, scale_name, thresholds_at_scale_1) -> float:
    """100 * mean over thresholds tau_k * scale_i of the fraction of errors_i < tau_k * scale_i.

    ``scale`` is a positive scalar or (N,) per error; strict '<' as bop_toolkit pose_matching.
    """
    e = _errors_1d(errors, errors_name)
    a = np.asarray(scale, dtype=np.float64)
    if a.shape not in ((), e.shape):
        raise ValueError(f"{scale_name} must be a scalar or have shape {e.shape}, got shape {a.shape}")
    if not np.all(a > 0):
        raise ValueError(f"{scale_name} must be positive, got {scale!r}")
    thresholds = thresholds_at_scale_1[:, None] * np.broadcast_to(a, e.shape)[None, :]
    return float(100.0 * np.mean(e[None, :] < thresholds))


def mssd_recall(errors_m, diameters_m) -> float:
    """Return the BOP MSSD average recall in percent (0..100).

    Mean over tau in {0.05, 0.10, ..., 0.50} x diameter of the fraction of errors < tau.
    errors_m: (N,) MSSD errors in metres (a missed target: ``inf``); diameters_m: scalar or
    (N,) object diameters in metres.
    """
    return _mean_recall(errors_m, "errors_m", diameters_m, "diameters_m", MSSD_THRESHOLD_FRACTIONS)


def mspd_recall(errors_px, image_width_px) -> float:
    """Return the BOP MSPD average recall in percent (0..100).

    Mean over tau in {5, 10, ..., 50} px x image_width / 640 of the fraction of errors < tau.
    errors_px: (N,) MSPD errors in pixels (a missed target: ``inf``); image_width_px: scalar
    or (N,) image widths in pixels.
    """
    return _mean_recall(
        errors_px,
        "errors_px",
        np.asarray(image_width_px, float) / 640.0,
        "image_width_px / 640",
        MSPD_THRESHOLDS_PX_AT_640,
    )


@dataclass
class PoseErrorRecord:
    """Errors of one pose estimate against its ground truth (metres, degrees, pixels).

    ``re_deg`` is the symmetry-aware rotation error (:func:`rotation_error_sym_deg`; equal to
    the geodesic angle for an object without symmetry); ``re_raw_deg`` the raw geodesic angle
    (bop_toolkit's ``re``), where the producer recorded it.
    """

    obj_id: int | str
    adds_m: float  # ADD-S, metres
    add_m: float  # ADD, metres
    symmetric: bool  # use ADD-S for "ADD(-S)"
    diameter_m: float  # object diameter, metres
    re_deg: float  # rotation error, degrees, symmetry-aware
    te_m: float  # translation error, metres
    mssd_m: float | None = None
    mspd_px: float | None = None
    image_width_px: float = 640.0  # for the MSPD thresholds
    visib_fract: float | None = None
    re_raw_deg: float | None = None  # raw geodesic rotation error, degrees

    @property
    def add_or_adds_m(self) -> float:
        """ADD-S if the object is symmetric, else ADD (metres)."""
        return self.adds_m if self.symmetric else self.add_m


#: Column key -> markdown header (with units), in display order. "RE sym.": the rotation error
#: is symmetry-aware (``PoseErrorRecord.re_deg``), not bop_toolkit's raw ``re``.
HEADERS = {
    "obj_id": "object",
    "n": "n",
    "adds_auc": "ADD-S AUC (%, 0-10 cm)",
    "adds_lt_2cm": "ADD-S < 2 cm (%)",
    "add_s_lt_0_1d": "ADD(-S) < 0.1 d (%)",
    "re_mean_deg": "RE sym. mean (deg)",
    "re_median_deg": "RE sym. median (deg)",
    "te_mean_mm": "TE mean (mm)",
    "mssd_recall": "MSSD recall (%)",
    "mspd_recall": "MSPD recall (%)",
}


@dataclass
class SummaryTable:
    """Per-object metrics: ``rows`` (one dict per object, sorted by obj_id) and ``mean``.

    ``mean`` is the 'mean over objects' row: obj_id "mean over objects", n the total count,
    each other column the unweighted mean of the object rows (skipping None). ``columns``
    lists the keys shown, in order (MSSD / MSPD only when some record has them).
    """

    columns: list
    rows: list
    mean: dict

    def all_rows(self) -> list:
        """Return the object rows followed by the mean row."""
        return self.rows + [self.mean]


def _object_row(obj_id, recs: list, columns: list) -> dict:
    def col(name):
        return np.array([getattr(r, name) for r in recs], dtype=np.float64)

    adds, add_s, diam, re = col("adds_m"), col("add_or_adds_m"), col("diameter_m"), col("re_deg")
    row = {
        "obj_id": obj_id,
        "n": len(recs),
        "adds_auc": auc_adds(adds, 0.1),
        "adds_lt_2cm": float(100.0 * np.mean(adds < 0.02)),
        "add_s_lt_0_1d": float(100.0 * np.mean(add_s < 0.1 * diam)),
        "re_mean_deg": float(re.mean()),
        "re_median_deg": float(np.median(re)),
        "te_mean_mm": float(1000.0 * col("te_m").mean()),
    }
    if "mssd_recall" in columns:
        ok = [r for r in recs if r.mssd_m is not None]
        row["mssd_recall"] = mssd_recall([r.mssd_m for r in ok], [r.diameter_m for r in ok]) if ok else None
    if "mspd_recall" in columns:
        ok = [r for r in recs if r.mspd_px is not None]
        row["mspd_recall"] = mspd_recall([r.mspd_px for r in ok], [r.image_width_px for r in ok]) if ok else None
    return row


def summarize(records: Iterable[PoseErrorRecord | Mapping], min_visib_fract: float | None = None) -> SummaryTable:
    """Return a :class:`SummaryTable` of per-object metrics plus a 'mean over objects' row.

    Columns: n, ADD-S AUC (%; YCB-Video's as DenseFusion reports it: thresholds 0 .. 0.1 m,
    exact integration over the sorted distances, :func:`auc_adds`), ADD-S < 2 cm (%),
    ADD(-S) < 0.1 diameter (%; ADD-S for objects with any symmetry), mean / median
    symmetry-aware rotation error (deg, ``re_deg``), mean translation error (mm), and MSSD / MSPD
    recall (%) when some record carries ``mssd_m`` / ``mspd_px``.

    Args:
        records: PoseErrorRecord instances or mappings with the same keys.
        min_visib_fract: if given, drop records whose ``visib_fract`` is below it (BOP uses
            0.1); records without ``visib_fract`` are kept.
    """
    recs = [r if isinstance(r, PoseErrorRecord) else PoseErrorRecord(**dict(r)) for r in records]
    if min_visib_fract is not None:
        recs = [r for r in recs if r.visib_fract is None or r.visib_fract >= min_visib_fract]
    if not recs:
        raise ValueError("summarize needs at least one record, got 0")
    absent = {
        k
        for k, f in (("mssd_recall", "mssd_m"), ("mspd_recall", "mspd_px"))
        if all(getattr(r, f) is None for r in recs)
    }
    columns = [c for c in HEADERS if c not in absent]
    by_obj: dict = {}
    for r in recs:
        by_obj.setdefault(r.obj_id, []).append(r)
    ids = sorted(by_obj, key=lambda k: (str(type(k)), k))
    rows = [_object_row(k, by_obj[k], columns) for k in ids]
    mean = {"obj_id": "mean over objects", "n": sum(row["n"] for row in rows)}
    for key in columns[2:]:
        vals = [row[key] for row in rows if row[key] is not None]
        mean[key] = float(np.mean(vals)) if vals else None
    return SummaryTable(columns=columns, rows=rows, mean=mean)


def format_markdown(table: SummaryTable, digits: int = 2) -> str:
    """Return ``table`` as a GitHub markdown table whose headers carry the units."""
    lines = [
        "| " + " | ".join(HEADERS[c] for c in table.columns) + " |",
        "|" + "|".join("---" if c == "obj_id" else "---:" for c in table.columns) + "|",
    ]

    def cell(v):
        return "-" if v is None else f"{v:.{digits}f}" if isinstance(v, float) else str(v)

    for row in table.all_rows():
        lines.append("| " + " | ".join(cell(row.get(c)) for c in table.columns) + " |")
    return "\n".join(lines)
