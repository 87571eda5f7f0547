"""The three steps of one target: prepare (preprocess + checks), the batched network call, finish
(de-normalise, ICP refinement, quaternion, fit score, warnings). All blocking numpy; the engine runs
them off the event loop.

The ICP (``dclpose.core.icp.refine_pose``, ``POSE_ICP``) refines the network's pose against the object's
model surface with the observed points the network saw (``ObservedCloud.points_cam_m``); then the
rotation search (``dclpose.core.hypotheses``, ``POSE_HYPOTHESES``) tries other rotations where the
fit is poor. The fit score is computed on the pose that is answered.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dclpose.core.bop.models import MM_PER_M
from dclpose.core.fit import fit_score
from dclpose.core.hypotheses import HypothesisPolicy, not_searched, search_if_needed
from dclpose.core.icp import IcpResult, refine_pose
from dclpose.core.preprocess import ObservedCloud, PreprocessError, denormalise_translation, preprocess_crop
from dclpose.core.rotations import matrix_to_quat_wxyz
from dclpose.runtime.catalog import CatalogEntry
from dclpose.runtime.config import ICP_MODES, IcpConfig, WarningLimits  # noqa: F401 (ICP_MODES re-exported)
from dclpose.runtime.errors import PoseError, from_preprocess
from dclpose.runtime.frames import MAX_COORD_PX, Frame
from dclpose.runtime.network import PoseNetwork

MISSING_DEPTH_FRACTION = 0.5
#: peak bytes preprocess_crop allocates per pixel of its crop when every pixel is masked with depth
#: (float64 depth, indices, points, distances: 114 B/px measured with tracemalloc on a full 1000 x 1000 mask)
PREPROCESS_BYTES_PX = 120


@dataclass
class Prepared:
    """One target ready for the network."""

    index: int
    entry: CatalogEntry
    cloud: ObservedCloud
    warnings: list[dict] = field(default_factory=list)


def _warn(code: str, message: str) -> dict:
    return {"code": code, "message": message}


def _preprocess_warnings(cloud: ObservedCloud) -> list[dict]:
    """Returns preprocess_crop's notes as answer warnings (their codes are dclpose.core's)."""
    return [_warn(getattr(w, "code", "preprocess"), str(w)) for w in cloud.warnings]


def _border_warning(mask: np.ndarray, border_px: int) -> dict | None:
    if border_px <= 0:
        return None
    H, W = mask.shape
    b = border_px
    if mask[:b].any() or mask[H - b :].any() or mask[:, :b].any() or mask[:, W - b :].any():
        return _warn(
            "near_border",
            f"the mask reaches within {b} px of the image edge: the object may be truncated and its pose less certain",
        )
    return None


def _bbox_mask(mask: np.ndarray, bbox_xywh, crop_offset_xy, field: str) -> np.ndarray:
    x, y, w, h = (float(v) for v in bbox_xywh)
    if not (np.isfinite([x, y, w, h]).all() and w > 0 and h > 0):
        raise PoseError("validation_error", f"bbox_xywh must have w, h > 0, got {list(bbox_xywh)}", field)
    if max(abs(x), abs(y), w, h) > MAX_COORD_PX:
        raise PoseError(
            "bad_argument", f"bbox_xywh values must be within +-{MAX_COORD_PX:g} px, got {list(bbox_xywh)}", field
        )
    x0, y0 = crop_offset_xy
    c0, r0 = int(np.floor(x - x0)), int(np.floor(y - y0))
    c1, r1 = int(np.ceil(x - x0 + w)), int(np.ceil(y - y0 + h))
    box = np.zeros_like(mask)
    box[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = True
    return mask & box


def prepare_target(
    frame: Frame,
    index: int,
    entry: CatalogEntry,
    n_obs: int,
    seed: int,
    limits: WarningLimits,
    max_work_bytes: int | None = None,
) -> Prepared:
    """Returns the target's network inputs and pre-network warnings; PoseError if unusable."""
    t = frame.spec.targets[index]
    mask = frame.masks[t.mask]
    if t.bbox_xywh is not None:
        mask = _bbox_mask(mask, t.bbox_xywh, frame.spec.crop_offset_xy, f"targets[{index}].bbox_xywh")
    if frame.depth_problem is not None:
        raise PoseError("invalid_depth", frame.depth_problem, f"targets[{index}]")
    # preprocess the mask's bounding box only (views, no copy): the same points in the same order as
    # the full image (back-projection adds the crop offset), without full-image float64 depth per target
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows):
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    else:  # empty mask: preprocess_crop names it (before any per-pixel work)
        r0, c0, (r1, c1) = 0, 0, mask.shape
    area = (r1 - r0) * (c1 - c0)
    if len(rows) and max_work_bytes is not None and area * PREPROCESS_BYTES_PX > max_work_bytes:
        raise PoseError(
            "image_too_large",
            f"the mask's bounding box is {c1 - c0}x{r1 - r0} px; preprocessing "
            f"it may need {area * PREPROCESS_BYTES_PX / 2**20:.0f} MiB, over the per-request limit of "
            f"{max_work_bytes / 2**20:g} MiB (POSE_MAX_DECODED_MB): send the images at a lower "
            "resolution (and scale K)",
            f"targets[{index}].mask",
        )
    x0, y0 = frame.spec.crop_offset_xy
    try:
        cloud = preprocess_crop(
            frame.rgb[r0:r1, c0:c1],
            frame.depth[r0:r1, c0:c1],
            frame.depth_scale_mm,
            mask[r0:r1, c0:c1],
            frame.K,
            entry.diameter_m,
            n_obs,
            (float(x0) + c0, float(y0) + r0),
            seed,
        )
    except PreprocessError as err:
        raise from_preprocess(err, f"targets[{index}]") from None
    if not (np.isfinite(cloud.points_norm).all() and np.isfinite(cloud.centre_m).all()):
        raise PoseError(
            "bad_argument",
            "the back-projected points are not finite: check K, depth_scale_mm and crop_offset_xy",
            f"targets[{index}]",
        )
    warnings = _preprocess_warnings(cloud)
    n_mask = int(mask.sum())
    n_depth = int(np.count_nonzero(frame.depth[r0:r1, c0:c1][mask[r0:r1, c0:c1]] > 0))
    if n_mask and 1.0 - n_depth / n_mask > MISSING_DEPTH_FRACTION:
        warnings.append(
            _warn("missing_depth", f"{100 * (1 - n_depth / n_mask):.0f} % of the mask's pixels have no depth")
        )
    w = _border_warning(mask, limits.border_px)
    if w:
        warnings.append(w)
    z = float(cloud.centre_m[2])
    lo, hi = limits.depth_range_m
    if not lo <= z <= hi:
        warnings.append(
            _warn(
                "depth_out_of_range",
                f"the target is at {z:.3f} m, outside the expected {lo:g}-{hi:g} m: check depth_unit / depth_scale_mm",
            )
        )
    return Prepared(index, entry, cloud, warnings)


def run_network(network: PoseNetwork, batch: list[Prepared]) -> list[dict]:
    """Returns one {R, t_norm, conf_obs, pose_confidence} per target, in one or more graph calls."""
    step = network.max_graph_batch or len(batch)
    out: list[dict] = []
    for s in range(0, len(batch), step):
        part = batch[s : s + step]
        res = network.pose(
            np.stack([p.cloud.points_norm for p in part]),
            np.stack([p.cloud.colors for p in part]),
            np.stack([p.entry.require_features().features for p in part]),
            np.stack([p.entry.points_norm for p in part]),
        )
        for k in range(len(part)):
            out.append({name: np.asarray(v[k]) for name, v in res.items()})
    return out


def _icp_block(reason: str | None = None, res=None, source: str | None = None) -> dict:
    """Returns the answer's refinement.icp object."""
    if res is None:
        return {
            "applied": False,
            "reason": reason,
            "iterations": 0,
            "moved_mm": 0.0,
            "moved_deg": 0.0,
            "inlier_fraction": None,
            "residual_before_mm": None,
            "residual_after_mm": None,
            "source": source,
        }
    out = res.summary()
    if reason is not None:  # refined, then refused here (auto: the fit got worse)
        out.update(applied=False, reason=reason, moved_mm=0.0, moved_deg=0.0)
    out["source"] = source
    return out


def refine_target(
    prep: Prepared, R: np.ndarray, t_m: np.ndarray, icp: IcpConfig
) -> tuple[np.ndarray, np.ndarray, dict, IcpResult | None]:
    """Returns (R, t_m, the refinement.icp block, the IcpResult or None) of the network's pose."""
    if icp.mode == "off":
        return R, t_m, _icp_block("disabled"), None
    model = prep.entry.icp_model()
    if model is None:
        return R, t_m, _icp_block("no_model"), None
    if icp.mode == "auto" and model.source != "mesh":
        return R, t_m, _icp_block("no_mesh", source=model.source), None
    res = refine_pose(model, prep.cloud.points_cam_m, R, t_m, icp.params)
    if not res.applied:
        return R, t_m, _icp_block(res=res, source=model.source), res
    return res.R, res.t, _icp_block(res=res, source=model.source), res


#: refinement.icp reasons that leave the search without a model surface (or told not to use one)
_NO_SEARCH = {"disabled": "icp_off", "no_model": "no_model", "no_mesh": "no_mesh"}


def search_target(
    prep: Prepared,
    R_net: np.ndarray,
    t_net_m: np.ndarray,
    R: np.ndarray,
    t_m: np.ndarray,
    fit: float,
    tau: float,
    icp_info: dict,
    policy: HypothesisPolicy,
) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """Returns (R, t_m, fit, the refinement.hypotheses block) after the rotation search, if it runs."""
    if policy.mode == "off":
        return R, t_m, fit, not_searched("disabled")
    if not icp_info["applied"] and icp_info["reason"] in _NO_SEARCH:
        return R, t_m, fit, not_searched(_NO_SEARCH[icp_info["reason"]])
    model = prep.entry.icp_model()
    if model is None:
        return R, t_m, fit, not_searched("no_model")
    f = prep.entry.require_features()
    R, t_m, fit, block, _ = search_if_needed(
        policy,
        model,
        prep.cloud.points_cam_m,
        f.points_m,
        tau,
        R_net,
        t_net_m,
        R,
        t_m,
        fit,
        prep.entry.source == "onboarded",
        bool(icp_info["applied"]),
        float(icp_info.get("moved_deg") or 0.0),
    )
    return R, t_m, fit, block


def finish_target(
    prep: Prepared,
    result: dict,
    t_unit: str,
    mask_name: str,
    limits: WarningLimits,
    icp: IcpConfig = IcpConfig(),
    hypotheses: HypothesisPolicy = HypothesisPolicy(),
) -> dict:
    """Returns the TargetPose body of one target."""
    R = np.asarray(result["R"], np.float64).reshape(3, 3)
    t_m = denormalise_translation(
        np.asarray(result["t_norm"], np.float64).reshape(3), prep.cloud.centre_m, prep.cloud.scale_m
    )
    entry = prep.entry
    features = entry.require_features()
    warnings = list(prep.warnings)
    if not (np.isfinite(R).all() and np.isfinite(t_m).all()):
        raise PoseError("internal_error", f"the network returned a non-finite pose for target {prep.index}")
    tau = entry.fit_threshold_m()
    R_icp, t_icp, icp_info, res = refine_target(prep, R, t_m, icp)
    fit = fit_score(prep.cloud.points_cam_m, features.points_m, R_icp, t_icp, tau)
    if icp.mode == "auto" and res is not None and res.applied:
        fit_net = fit_score(prep.cloud.points_cam_m, features.points_m, R, t_m, tau)
        if fit < fit_net:  # keep the network's pose
            icp_info = _icp_block("fit_worse", res, icp_info["source"])
            fit = fit_net
            R_icp, t_icp = R, t_m
    R, t_m, fit, hyp_info = search_target(prep, R, t_m, R_icp, t_icp, fit, tau, icp_info, hypotheses)
    if fit < limits.min_fit_score:
        warnings.append(
            _warn(
                "low_fit",
                f"only {100 * fit:.0f} % of the observed points lie within "
                f"{tau * 1e3:.1f} mm of the posed model: the pose is likely wrong",
            )
        )
    if entry.source == "onboarded":
        warnings.append(
            _warn(
                "unseen_object",
                "the object was onboarded, not trained on: the network never saw "
                "it, and such poses are far less accurate (docs/API.md, POST /v1/objects)",
            )
        )
    f = features
    if f.continuous:
        warnings.append(
            _warn("symmetric_object", "the object has a continuous symmetry: the rotation about its axis is arbitrary")
        )
    elif f.symmetric:
        warnings.append(
            _warn("symmetric_object", f"the object is symmetric: the pose is one of {len(f.syms_R)} equivalent poses")
        )
    scale = MM_PER_M if t_unit == "mm" else 1.0
    return {
        "object_id": entry.obj_id,
        "mask": mask_name,
        "R": R.tolist(),
        "t": (t_m * scale).tolist(),
        "t_unit": t_unit,
        "quat_wxyz": matrix_to_quat_wxyz(R).tolist(),
        "confidence": float(np.asarray(result["pose_confidence"]).reshape(())),
        "fit_score": fit,
        "fit_threshold_mm": tau * 1e3,
        "n_points": int(prep.cloud.n_valid),
        "refinement": {"icp": icp_info, "hypotheses": hyp_info},
        "warnings": warnings,
    }
