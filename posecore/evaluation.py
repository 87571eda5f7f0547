"""The metric record of one pose estimate, shared by the model's evaluation and the clients (torch-free)."""

from __future__ import annotations

import numpy as np

from posecore.metrics import (PoseErrorRecord, add_m, adds_m, mspd_px, mssd_m, rotation_error_deg,
                              translation_error_m)
from posecore.objects import ObjectModel

__all__ = ["pose_error_record"]


def pose_error_record(R_est, t_est_m, R_gt, t_gt_m, obj: ObjectModel, visib_fract: float | None = None,
                      K: np.ndarray | None = None, image_width_px: float = 640.0) -> PoseErrorRecord:
    """Returns the metric record of one estimate: ADD, ADD-S, RE, TE, MSSD and (with K) MSPD.

    Args:
        R_est, R_gt: (3, 3) object -> camera rotations; t_est_m, t_gt_m: (3,) translations, metres.
        obj: the object's model points (metres), diameter and symmetry transforms.
        visib_fract: the instance's visible fraction (for visibility filters), if known.
        K: (3, 3) intrinsics of the full image (MSPD needs them); image_width_px: its width.
    """
    p = obj.points_m
    return PoseErrorRecord(
        obj_id=obj.obj_id, adds_m=adds_m(R_est, t_est_m, R_gt, t_gt_m, p),
        add_m=add_m(R_est, t_est_m, R_gt, t_gt_m, p), symmetric=obj.symmetric,
        diameter_m=obj.diameter_m, re_deg=float(rotation_error_deg(R_est, R_gt)),
        te_m=float(translation_error_m(t_est_m, t_gt_m)), visib_fract=visib_fract,
        mssd_m=mssd_m(R_est, t_est_m, R_gt, t_gt_m, p, obj.syms_R, obj.syms_t_m),
        mspd_px=None if K is None else mspd_px(R_est, t_est_m, R_gt, t_gt_m, p, K, obj.syms_R, obj.syms_t_m),
        image_width_px=image_width_px)
