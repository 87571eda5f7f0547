"""Pose-error metrics in the style of bop_toolkit ``pose_error.py``, numpy only (scipy's
cKDTree speeds up the nearest-neighbour distances where it is installed).

Conventions: poses map object -> camera, ``X_cam = R @ X_obj + t``; every distance is in
metres (``_m``), image distances in pixels (``_px``), angles in degrees (``_deg``); every rate
(AUC, "< 2 cm", recalls) is a percentage in [0, 100]. ``t`` may be given as (3,) or (3, 1).
Definitions follow DenseFusion's YCB evaluation (ADD, ADD-S, AUC) and bop_toolkit (MSSD, MSPD).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Optional, Union

import numpy as np

from .rotations import geodesic_angle_deg
from .spatial import nearest_distances

#: BOP 2019 MSSD thresholds, as fractions of the object diameter (0.05, 0.10, ..., 0.50).
MSSD_THRESHOLD_FRACTIONS = np.round(np.arange(1, 11) * 0.05, 10)
#: BOP 2019 MSPD thresholds in pixels for a 640-pixel-wide image (5, 10, ..., 50).
MSPD_THRESHOLDS_PX_AT_640 = np.arange(1, 11) * 5.0


def _fixed(x, shapes: tuple, name: str) -> np.ndarray:
    """``x`` as float64 if its shape is one of ``shapes``; else ValueError naming the shape."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape not in shapes:
        raise ValueError(f"{name} must have shape {' or '.join(map(str, shapes))}, "
                         f"got shape {a.shape}")
    return a


def _points(points, name: str) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N >= 1, got shape {a.shape}")
    return a


def _pose_pair(R_est, t_est, R_gt, t_gt):
    """Checked (R_est, t_est, R_gt, t_gt) with R (3, 3) and t reshaped to (3,)."""
    rs, ts = ((3, 3),), ((3,), (3, 1))
    return (_fixed(R_est, rs, "R_est"), _fixed(t_est, ts, "t_est").reshape(3),
            _fixed(R_gt, rs, "R_gt"), _fixed(t_gt, ts, "t_gt").reshape(3))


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
    return cKDTree(points).query(query, k=1)[0]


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


def rotation_error_deg(R_est, R_gt) -> Union[float, np.ndarray]:
    """Return the geodesic rotation error in degrees, in [0, 180] (batched over (..., 3, 3))."""
    err = geodesic_angle_deg(R_est, R_gt)
    return float(err) if np.ndim(err) == 0 else err


def translation_error_m(t_est, t_gt) -> Union[float, np.ndarray]:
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


def _max_over_points_min_over_syms(R_est, t_est, R_gt, t_gt, points_m, syms_R, syms_t, proj):
    """min over symmetries S of max_p ||proj(pose_est p) - proj(pose_gt S p)||."""
    R_est, t_est, R_gt, t_gt = _pose_pair(R_est, t_est, R_gt, t_gt)
    pts = _points(points_m, "points_m")
    sr, st = _symmetries(syms_R, syms_t)
    est = proj(_transform(pts, R_est, t_est))  # (N, D)
    R_sym = R_gt @ sr  # (S, 3, 3): the GT pose composed with each symmetry
    t_sym = st @ R_gt.T + t_gt  # (S, 3)
    chunk = max(1, 2_000_000 // len(pts))  # bound memory to ~ 2e6 points per step
    best = np.inf
    for i in range(0, len(sr), chunk):
        gt = proj(np.einsum("sij,nj->sni", R_sym[i:i + chunk], pts) + t_sym[i:i + chunk, None])
        best = min(best, float(np.linalg.norm(gt - est, axis=-1).max(axis=-1).min()))
    return best


def mssd_m(R_est, t_est, R_gt, t_gt, points_m, syms_R=None, syms_t=None) -> float:
    """Return MSSD in metres: min over symmetries of the max 3D point distance (BOP 2019).

    e = min_{S in syms} max_p ||(R_est p + t_est) - (R_gt (R_S p + t_S) + t_gt)||.

    Args:
        R_est, R_gt: (3, 3); t_est, t_gt: (3,) or (3, 1), metres.
        points_m: (N, 3) model points (BOP uses the eval-model vertices), metres.
        syms_R: (S, 3, 3) symmetry rotations, identity included by the caller (None: identity).
        syms_t: (S, 3) symmetry offsets in metres (BOP's are mm: convert first; None: zeros).
    """
    return _max_over_points_min_over_syms(
        R_est, t_est, R_gt, t_gt, points_m, syms_R, syms_t, lambda x: x)


def mspd_px(R_est, t_est, R_gt, t_gt, points_m, K, syms_R=None, syms_t=None) -> float:
    """Return MSPD in pixels: min over symmetries of the max 2D projection distance (BOP 2019).

    e = min_{S in syms} max_p ||pi(K, R_est p + t_est) - pi(K, R_gt (R_S p + t_S) + t_gt)||,
    pi = perspective projection with intrinsics K. Args as :func:`mssd_m` plus
    K: (3, 3) camera intrinsics in pixels. Points must lie in front of the camera.
    """
    Km = _fixed(K, ((3, 3),), "K")

    def project(x):
        uvw = x @ Km.T
        return uvw[..., :2] / uvw[..., 2:3]

    return _max_over_points_min_over_syms(
        R_est, t_est, R_gt, t_gt, points_m, syms_R, syms_t, project)


def _mean_recall(errors, errors_name, scale, scale_name, thresholds_at_scale_1) -> float:
    """100 * mean over thresholds tau_k * scale_i of the fraction of errors_i < tau_k * scale_i.

    ``scale`` is a positive scalar or (N,) per error; strict '<' as bop_toolkit pose_matching.
    """
    e = _errors_1d(errors, errors_name)
    a = np.asarray(scale, dtype=np.float64)
    if a.shape not in ((), e.shape):
        raise ValueError(f"{scale_name} must be a scalar or have shape {e.shape}, "
                         f"got shape {a.shape}")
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
    return _mean_recall(errors_m, "errors_m", diameters_m, "diameters_m",
                        MSSD_THRESHOLD_FRACTIONS)


def mspd_recall(errors_px, image_width_px) -> float:
    """Return the BOP MSPD average recall in percent (0..100).

    Mean over tau in {5, 10, ..., 50} px x image_width / 640 of the fraction of errors < tau.
    errors_px: (N,) MSPD errors in pixels (a missed target: ``inf``); image_width_px: scalar
    or (N,) image widths in pixels.
    """
    return _mean_recall(errors_px, "errors_px", np.asarray(image_width_px, float) / 640.0,
                        "image_width_px / 640", MSPD_THRESHOLDS_PX_AT_640)


@dataclass
class PoseErrorRecord:
    """Errors of one pose estimate against its ground truth (metres, degrees, pixels)."""

    obj_id: Union[int, str]
    adds_m: float          # ADD-S, metres
    add_m: float           # ADD, metres
    symmetric: bool        # use ADD-S for "ADD(-S)"
    diameter_m: float      # object diameter, metres
    re_deg: float          # rotation error, degrees
    te_m: float            # translation error, metres
    mssd_m: Optional[float] = None
    mspd_px: Optional[float] = None
    image_width_px: float = 640.0  # for the MSPD thresholds
    visib_fract: Optional[float] = None

    @property
    def add_or_adds_m(self) -> float:
        """ADD-S if the object is symmetric, else ADD (metres)."""
        return self.adds_m if self.symmetric else self.add_m


#: Column key -> markdown header (with units), in display order.
HEADERS = {
    "obj_id": "object", "n": "n", "adds_auc": "ADD-S AUC (%, 0-10 cm)",
    "adds_lt_2cm": "ADD-S < 2 cm (%)", "add_s_lt_0_1d": "ADD(-S) < 0.1 d (%)",
    "re_mean_deg": "RE mean (deg)", "re_median_deg": "RE median (deg)",
    "te_mean_mm": "TE mean (mm)", "mssd_recall": "MSSD recall (%)",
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
        row["mssd_recall"] = mssd_recall([r.mssd_m for r in ok], [r.diameter_m for r in ok]) \
            if ok else None
    if "mspd_recall" in columns:
        ok = [r for r in recs if r.mspd_px is not None]
        row["mspd_recall"] = mspd_recall([r.mspd_px for r in ok],
                                         [r.image_width_px for r in ok]) if ok else None
    return row


def summarize(records: Iterable[Union[PoseErrorRecord, Mapping]],
              min_visib_fract: Optional[float] = None) -> SummaryTable:
    """Return a :class:`SummaryTable` of per-object metrics plus a 'mean over objects' row.

    Columns: n, ADD-S AUC (0-10 cm, %), ADD-S < 2 cm (%), ADD(-S) < 0.1 diameter (%; ADD-S
    for symmetric objects), mean / median rotation error (deg), mean translation error (mm),
    and MSSD / MSPD recall (%) when some record carries ``mssd_m`` / ``mspd_px``.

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
    absent = {k for k, f in (("mssd_recall", "mssd_m"), ("mspd_recall", "mspd_px"))
              if all(getattr(r, f) is None for r in recs)}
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
    lines = ["| " + " | ".join(HEADERS[c] for c in table.columns) + " |",
             "|" + "|".join("---" if c == "obj_id" else "---:" for c in table.columns) + "|"]
    def cell(v):
        return "-" if v is None else f"{v:.{digits}f}" if isinstance(v, float) else str(v)

    for row in table.all_rows():
        lines.append("| " + " | ".join(cell(row.get(c)) for c in table.columns) + " |")
    return "\n".join(lines)
