"""The metric record of one pose estimate, shared by the model's evaluation and the clients (torch-free).

The scores equal bop_toolkit's (``pose_error.py``): ADD, ADD-S (``adi``), MSSD and MSPD over the
model file's vertices (``ObjectModel.eval_points_m``), MSSD / MSPD over bop_toolkit's symmetry set
(continuous symmetries sampled at 1 % of the diameter), TE; the rotation error ``re_deg`` is
symmetry-aware (``dclpose.core.metrics.rotation_error_sym_deg``) and ``re_raw_deg`` is bop_toolkit's
``re``. "ADD(-S)" is ADD-S for an object with any declared symmetry, discrete or continuous.

Which ground-truth instances count (the visibility filter) is ``dclpose.core.bop.scene.TargetFilter``.
"""

from __future__ import annotations

import numpy as np

from dclpose.core.metrics import (
    PoseErrorRecord,
    add_m,
    adds_m,
    mspd_px,
    mssd_m,
    rotation_error_deg,
    rotation_error_sym_deg,
    translation_error_m,
)
from dclpose.core.objects import ObjectModel

__all__ = ["pose_error_record", "add_or_adds_eval_m"]


def add_or_adds_eval_m(R_est, t_est_m, R_gt, t_gt_m, obj: ObjectModel) -> float:
    """Returns ADD-S (symmetric object) or ADD over the object's evaluation vertices, metres."""
    fn = adds_m if obj.symmetric else add_m
    return fn(R_est, t_est_m, R_gt, t_gt_m, obj.eval_points_m)


def pose_error_record(
    R_est,
    t_est_m,
    R_gt,
    t_gt_m,
    obj: ObjectModel,
    visib_fract: float | None = None,
    K: np.ndarray | None = None,
    image_width_px: float = 640.0,
) -> PoseErrorRecord:
    """Returns the metric record of one estimate: ADD, ADD-S, RE (symmetry-aware and raw), TE, MSSD
    and (with K) MSPD.

    Args:
        R_est, R_gt: (3, 3) object -> camera rotations; t_est_m, t_gt_m: (3,) translations, metres.
        obj: the object: its evaluation vertices and symmetry set (``obj.eval_model``; without
            one, the N_Y points and the network's symmetry set), diameter and symmetry flag.
        visib_fract: the instance's visible fraction (for visibility filters), if known.
        K: (3, 3) intrinsics of the full image (MSPD needs them); image_width_px: its width.
    """
    ev = obj.eval_model
    p = obj.eval_points_m
    syms_R, syms_t = (obj.syms_R, obj.syms_t_m) if ev is None else (ev.syms_R, ev.syms_t_m)
    probe = None if ev is None else ev.probe_idx
    if ev is None:
        re_sym = rotation_error_sym_deg(R_est, R_gt, obj.syms_R)
    else:
        re_sym = rotation_error_sym_deg(R_est, R_gt, ev.disc_R, ev.axes)
    return PoseErrorRecord(
        obj_id=obj.obj_id,
        adds_m=adds_m(R_est, t_est_m, R_gt, t_gt_m, p),
        add_m=add_m(R_est, t_est_m, R_gt, t_gt_m, p),
        symmetric=obj.symmetric,
        diameter_m=obj.diameter_m,
        re_deg=re_sym,
        re_raw_deg=float(rotation_error_deg(R_est, R_gt)),
        te_m=float(translation_error_m(t_est_m, t_gt_m)),
        visib_fract=visib_fract,
        mssd_m=mssd_m(R_est, t_est_m, R_gt, t_gt_m, p, syms_R, syms_t, probe),
        mspd_px=None if K is None else mspd_px(R_est, t_est_m, R_gt, t_gt_m, p, K, syms_R, syms_t, probe),
        image_width_px=image_width_px,
    )
