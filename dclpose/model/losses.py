"""DCL-Net training objective (paper Sec. 3.4), in normalised units (metres / scale_m).

    L = w_p2p L_p2p + w_c2c L_c2c + w_pose L_pose + w_conf L_conf + w_refine L_refine

Non-symmetric objects (paper Eqs. 8-11):
    L_p2p  = mean_i ||p~_i^Xo - R*^T (p_i^Xc - t*)||
    L_c2c  = mean_j ||p~_j^Yc - (R* p_j^Yo + t*)||
    L_pose = mean_j ||R p_j^Yo + t - (R* p_j^Yo + t*)||           (= ADD / scale)
    L_conf = mean over both sets of sigma(d, s) = d s - w log s, with d measured against the
             *predicted* pose: d_i = ||p~_i^Xo - R^T (p_i^Xc - t)||, d_j = ||p~_j^Yc - (R p_j^Yo + t)||.
             d is detached (as in the official code): L_conf trains the confidences only. Its
             minimum over s is at s = w / d, so s -> 1 where d < w (1 % of the diameter).
    L_refine = mean over the K refinement iterations of their L_pose.
Terms whose inputs the configuration does not produce (no P2P / C2C reconstruction, no
confidence, no refinement) are 0.

Continuous symmetries (``sym_continuous``): the L2 distances become nearest-point distances, as in
DenseFusion. L_pose is ADD-S: the mean over GT-posed model points of the distance to the nearest
predicted-posed point. The reconstruction targets are ambiguous under the symmetry, so (as the
official code does) each reconstruction term is 0.5 * (distance to the nearest point of the
symmetry-invariant set + L2 to its target under the detached *predicted* pose):
    L_p2p  = 0.5 mean_i (min_k ||p~_i^Xo - p_k^Yo|| + ||p~_i^Xo - R^T (p_i^Xc - t)||)
    L_c2c  = 0.5 mean_j (min_k ||p~_j^Yc - (R* p_k^Yo + t*)|| + ||p~_j^Yc - (R p_j^Yo + t)||)
All of these are unchanged when the GT pose is replaced by a symmetric one.

Discrete symmetries (``R_sym``, ``t_sym_norm``: object-frame transforms mapping the model onto
itself, padded by repeating the identity): the GT candidates are (R* R_s, R* t_s + t*); L_pose and
L_refine take the minimum over the candidates, and the reconstruction terms use the candidate
nearest (in ADD) to the head's pose.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import DCLConfig
from .geometry import inverse_transform_points, transform_points


def nearest_distance(query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Distance (B, N) from each query point (B, N, 3) to its nearest reference point (B, M, 3).

    The nearest index comes from the fast |a|^2 + |b|^2 - 2ab form without gradient; the distance
    is then recomputed exactly to that point (so it is accurate near 0 and differentiable).
    """
    with torch.no_grad():
        sq_q, sq_r = (query * query).sum(-1, keepdim=True), (ref * ref).sum(-1).unsqueeze(1)
        d2 = sq_q + sq_r - 2.0 * query @ ref.transpose(1, 2)  # (B, N, M)
        idx = d2.argmin(dim=-1)  # (B, N)
    nearest = torch.gather(ref, 1, idx.unsqueeze(-1).expand(-1, -1, 3))  # (B, N, 3)
    return (query - nearest).norm(dim=-1)


def add_distance(R, t, R_gt, t_gt, points: torch.Tensor) -> torch.Tensor:
    """ADD per sample (B,): mean_j ||(R p_j + t) - (R* p_j + t*)||, in the units of the points.

    R, R_gt (B, 3, 3); t, t_gt (B, 3); points (B, N, 3) in the object frame.
    """
    return (transform_points(points, R, t) - transform_points(points, R_gt, t_gt)).norm(dim=-1).mean(dim=1)


def adds_distance(R, t, R_gt, t_gt, points: torch.Tensor) -> torch.Tensor:
    """ADD-S per sample (B,): mean over GT-posed points of the distance to the nearest estimated one."""
    return nearest_distance(transform_points(points, R_gt, t_gt), transform_points(points, R, t)).mean(dim=1)


def symmetric_candidates(R_gt, t_gt, R_sym=None, t_sym=None):
    """GT candidates (B, S, 3, 3), (B, S, 3): (R* R_s, R* t_s + t*); S = 1 (the GT) without R_sym."""
    if R_sym is None:
        return R_gt.unsqueeze(1), t_gt.unsqueeze(1)
    if R_sym.ndim != 4 or R_sym.shape[-2:] != (3, 3) or R_sym.shape[0] != R_gt.shape[0]:
        raise ValueError(f"R_sym must be (B, S, 3, 3), got {tuple(R_sym.shape)}")
    if t_sym is None:
        t_sym = R_sym.new_zeros(R_sym.shape[:-1])
    if t_sym.shape != R_sym.shape[:-1]:
        raise ValueError(f"t_sym_norm must be (B, S, 3), got {tuple(t_sym.shape)}")
    R_c = R_gt.unsqueeze(1) @ R_sym  # (B, S, 3, 3)
    t_c = (R_gt.unsqueeze(1) @ t_sym.unsqueeze(-1)).squeeze(-1) + t_gt.unsqueeze(1)  # (B, S, 3)
    return R_c, t_c


def pose_distance(R, t, R_c, t_c, points, sym_continuous=None):
    """Symmetry-aware pose distance (B,) and the index (B,) of the nearest GT candidate.

    ADD minimised over the candidates (B, S, ...) for ordinary samples, ADD-S for
    ``sym_continuous`` samples (ADD-S is already invariant to every symmetry of the point set).
    """
    B, S = R_c.shape[:2]
    Y = points.unsqueeze(1).expand(B, S, -1, -1).reshape(B * S, -1, 3)
    add = add_distance(
        R.unsqueeze(1).expand(B, S, 3, 3).reshape(B * S, 3, 3),
        t.unsqueeze(1).expand(B, S, 3).reshape(B * S, 3),
        R_c.reshape(B * S, 3, 3),
        t_c.reshape(B * S, 3),
        Y,
    ).view(B, S)
    dist, best = add.min(dim=1)  # (B,), (B,)
    if sym_continuous is not None and bool(sym_continuous.any()):
        adds = adds_distance(R, t, R_c[:, 0], t_c[:, 0], points)
        dist = torch.where(sym_continuous, adds, dist)
        best = torch.where(sym_continuous, torch.zeros_like(best), best)
    return dist, best


def dcl_loss(
    out: dict,
    points_obs: torch.Tensor,
    points_model: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt_norm: torch.Tensor,
    cfg: DCLConfig,
    sym_continuous: torch.Tensor | None = None,
    R_sym: torch.Tensor | None = None,
    t_sym_norm: torch.Tensor | None = None,
    scale_m: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Loss terms (scalars) of one batch; ``loss`` is the weighted total to back-propagate.

    Args:
        out: ``DCLNet`` output.
        points_obs: (B, N_X, 3) network input, normalised camera frame.
        points_model: (B, N_Y, 3) network input, normalised object frame.
        R_gt: (B, 3, 3) object -> camera; t_gt_norm: (B, 3) in the normalised camera frame
            ((t_m - centre_m) / scale_m).
        cfg: loss weights (w_p2p, w_c2c, w_pose, w_conf, conf_w, w_refine).
        sym_continuous: (B,) bool, objects with a continuous symmetry (nearest-point distances).
        R_sym, t_sym_norm: (B, S, 3, 3), (B, S, 3) discrete symmetries (object frame, normalised),
            padded by repeating the identity.
        scale_m: (B,) object diameters in metres; adds ``*_m`` terms reported in metres.
    Returns:
        dict: loss, p2p, c2c, pose, conf, refine (normalised), and with ``scale_m`` pose_m,
        final_pose_m (mean per-sample pose distance in metres of the head and of the final pose).
    """
    R_pred, t_pred = out["R_iters"][:, 0], out["t_iters"][:, 0]  # the head's pose
    B = R_pred.shape[0]
    if R_gt.shape != (B, 3, 3) or t_gt_norm.shape != (B, 3):
        raise ValueError(
            f"R_gt must be (B, 3, 3) and t_gt_norm (B, 3), got {tuple(R_gt.shape)}, {tuple(t_gt_norm.shape)}"
        )
    if sym_continuous is None:
        sym = torch.zeros(B, dtype=torch.bool, device=R_gt.device)
    else:
        sym = sym_continuous.bool().reshape(B)
    R_c, t_c = symmetric_candidates(R_gt, t_gt_norm, R_sym, t_sym_norm)

    dist_head, best = pose_distance(R_pred, t_pred, R_c, t_c, points_model, sym)
    ar = torch.arange(B, device=R_gt.device)
    R_star, t_star = R_c[ar, best], t_c[ar, best]  # (B, 3, 3), (B, 3): candidate for the reconstructions
    R_det, t_det = R_pred.detach(), t_pred.detach()
    zero = R_pred.new_zeros(())
    terms = {"p2p": zero, "c2c": zero, "pose": dist_head.mean(), "conf": zero, "refine": zero}
    sym_f = sym.to(R_pred.dtype).unsqueeze(1)  # (B, 1)

    d_conf, logit_conf = [], []
    p_xo = out.get("points_obs_in_object")
    if p_xo is not None:
        l2 = (p_xo - inverse_transform_points(points_obs, R_star, t_star)).norm(dim=-1)  # (B, N_X)
        l2_pred = (p_xo - inverse_transform_points(points_obs, R_det, t_det)).norm(dim=-1)
        if bool(sym.any()):
            l_sym = 0.5 * (nearest_distance(p_xo, points_model) + l2_pred)
            l2 = (1 - sym_f) * l2 + sym_f * l_sym
        terms["p2p"] = l2.mean()
        if out.get("conf_obs_logit") is not None:
            d_conf.append(l2_pred.detach())
            logit_conf.append(out["conf_obs_logit"])
    p_yc = out.get("points_model_in_camera")
    if p_yc is not None:
        l2 = (p_yc - transform_points(points_model, R_star, t_star)).norm(dim=-1)  # (B, N_Y)
        l2_pred = (p_yc - transform_points(points_model, R_det, t_det)).norm(dim=-1)
        if bool(sym.any()):
            l_sym = 0.5 * (nearest_distance(p_yc, transform_points(points_model, R_star, t_star)) + l2_pred)
            l2 = (1 - sym_f) * l2 + sym_f * l_sym
        terms["c2c"] = l2.mean()
        if out.get("conf_model_logit") is not None:
            d_conf.append(l2_pred.detach())
            logit_conf.append(out["conf_model_logit"])
    if d_conf:
        d, logit = torch.cat(d_conf, dim=1), torch.cat(logit_conf, dim=1)  # (B, N_rows)
        terms["conf"] = (d * torch.sigmoid(logit) - cfg.conf_w * F.logsigmoid(logit)).mean()

    K = out["R_iters"].shape[1] - 1
    dist_final = dist_head
    if K > 0:
        dists = [
            pose_distance(out["R_iters"][:, k], out["t_iters"][:, k], R_c, t_c, points_model, sym)[0]
            for k in range(1, K + 1)
        ]
        terms["refine"] = torch.stack(dists).mean()
        dist_final = dists[-1]

    terms["loss"] = (
        cfg.w_p2p * terms["p2p"]
        + cfg.w_c2c * terms["c2c"]
        + cfg.w_pose * terms["pose"]
        + cfg.w_conf * terms["conf"]
        + cfg.w_refine * terms["refine"]
    )
    if scale_m is not None:
        terms["pose_m"] = (dist_head * scale_m).mean().detach()
        terms["final_pose_m"] = (dist_final * scale_m).mean().detach()
    return terms
