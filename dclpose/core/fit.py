"""The fit score of a pose: the fraction of observed points near the posed model (what an answer's
``fit_score`` is, and what the rotation search of ``dclpose.core.hypotheses`` maximises).

Units metres; poses map object -> camera, ``X_cam = R @ X_obj + t``.
"""

from __future__ import annotations

import numpy as np

from dclpose.core.spatial import fraction_within, nearest_other_distances

#: the fit threshold as a fraction of the object's diameter (raised to the model points' spacing)
FIT_THRESHOLD_FRACTION = 0.05


def median_spacing_m(points_m: np.ndarray) -> float:
    """Returns the median nearest-neighbour distance between the points (their sampling spacing)."""
    p = np.asarray(points_m, np.float64)
    return 0.0 if len(p) < 2 else float(np.median(nearest_other_distances(p)))


def fit_threshold_m(diameter_m: float, spacing_m: float) -> float:
    """Returns 0.05 x diameter, raised to the model points' spacing when that is coarser."""
    return max(FIT_THRESHOLD_FRACTION * float(diameter_m), float(spacing_m))


def fit_score(
    points_cam_m: np.ndarray, model_points_m: np.ndarray, R: np.ndarray, t_m: np.ndarray, threshold_m: float
) -> float:
    """Returns the fraction of observed points within threshold_m of the posed model points."""
    posed = np.asarray(model_points_m, np.float64) @ np.asarray(R, np.float64).T + t_m  # (N_Y, 3) camera frame
    obs = np.asarray(points_cam_m, np.float64)
    with np.errstate(over="ignore", invalid="ignore"):  # absurd (finite) inputs: no fit, not a warning
        return fraction_within(obs, posed, threshold_m)
