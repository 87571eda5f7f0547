"""Confidence head, confidence-weighted direct pose regression and the refinement module.

Rows. After dual FDA the pair features have N_X + N_Y rows, the X half [F_p^Xc, F~_p^Xo] and the
Y half [F~_p^Yc, F_p^Yo] (camera-frame features first in both). As in the official code each half
has its own confidence MLP and its own feature MLP; the softmax over the confidences and the
weighted sum run over all rows together:

    s = sigmoid(MLP(F_m)),   f = sum_i softmax(s)_i MLP(F_p)_i,   R = 6D(MLP(f)),  t = MLP(f).

Refinement (paper Sec. 3.5). With the pose (R_{k-1}, t_{k-1}) the observed points go to the object
frame, P = R_{k-1}^T (X - t_{k-1}); f_k = sum softmax(s[:N_X]) MLP([P, F~_p^Xo]) gives
(dR_k, dt_k), a residual *in the object frame of the current estimate*, so

    R_k = R_{k-1} dR_k,   t_k = R_{k-1} dt_k + t_{k-1}.

The paper prints R_k = dR_k R_{k-1}; that residual would live in the camera frame, which the
refiner never sees (its inputs are object-frame points), and it contradicts the t update. The
official refiner composes as above (``R_cur @ dR``), and so does this one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .config import DCLConfig
from .geometry import inverse_transform_points, rotation_6d_to_matrix
from .layers import PointMLP

# 6D of the identity: the refiner's rotation output is a residual around it.
_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def weighted_sum(feats: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """sum_i w_i feats_i (B, C) from feats (B, N, C) and weights (B, N) summing to 1; mean if None."""
    if weights is None:
        return feats.mean(dim=1)
    return (weights.unsqueeze(1) @ feats).squeeze(1)  # (B, 1, N) @ (B, N, C)


class ConfidenceHead(nn.Module):
    """Confidence logits (B, N) of one half from its match pairs (B, N, 2 D_m); s = sigmoid(logit)."""

    def __init__(self, cfg: DCLConfig) -> None:
        super().__init__()
        self.mlp = PointMLP(2 * cfg.match_dim, tuple(cfg.conf_channels) + (1,), norm=False, last_act=False)

    def forward(self, match_pairs: torch.Tensor) -> torch.Tensor:
        return self.mlp(match_pairs).squeeze(-1)  # (B, N)


class PoseRegressor(nn.Module):
    """Rotation (B, 3, 3) and translation (B, 3) from a pooled feature f (B, C)."""

    def __init__(self, in_channels: int, cfg: DCLConfig, residual: bool = False) -> None:
        super().__init__()
        hidden = tuple(cfg.head_channels)
        scale = 0.1 if residual else 1.0  # a residual starts near the identity
        self.rot = PointMLP(in_channels, hidden + (6,), norm=False, last_act=False, last_scale=scale)
        self.trans = PointMLP(in_channels, hidden + (3,), norm=False, last_act=False, last_scale=scale)
        if residual:
            self.register_buffer("rot_offset", torch.tensor(_IDENTITY_6D), persistent=False)
        else:
            self.rot_offset = None

    def forward(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d6 = self.rot(f)  # (B, 6)
        if self.rot_offset is not None:
            d6 = d6 + self.rot_offset
        return rotation_6d_to_matrix(d6), self.trans(f)  # (B, 3, 3), (B, 3)


class DirectPoseHead(nn.Module):
    """Confidence-weighted direct regression: R (B, 3, 3), t (B, 3) from the pose-pair halves."""

    def __init__(self, cfg: DCLConfig, n_halves: int) -> None:
        super().__init__()
        self.fuse = nn.ModuleList(PointMLP(2 * cfg.pose_dim, cfg.fuse_channels) for _ in range(n_halves))
        self.regress = PoseRegressor(cfg.fuse_channels[-1], cfg)

    def forward(self, pose_pairs: Sequence[torch.Tensor], weights: torch.Tensor | None):
        """Args: pose_pairs, one (B, N_h, 2 D_p) per half; weights (B, sum N_h) summing to 1, or
        None for the uniform mean (no confidence)."""
        fused = torch.cat([mlp(p) for mlp, p in zip(self.fuse, pose_pairs)], dim=1)  # (B, N_rows, D_f)
        return self.regress(weighted_sum(fused, weights))


class Refiner(nn.Module):
    """One confidence-based refinement step (shared over iterations); see the module docstring."""

    def __init__(self, cfg: DCLConfig) -> None:
        super().__init__()
        self.mlp = PointMLP(3 + cfg.pose_dim, cfg.refine_channels)
        self.regress = PoseRegressor(cfg.refine_channels[-1], cfg, residual=True)

    def forward(
        self,
        points_obs: torch.Tensor,
        feats: torch.Tensor,
        weights: torch.Tensor | None,
        R: torch.Tensor,
        t: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Refined pose.

        Args:
            points_obs: (B, N_X, 3) observed points, normalised camera frame.
            feats: (B, N_X, D_p) F~_p^Xo.
            weights: (B, N_X) softmax(s[:N_X]) or None (uniform).
            R, t: current pose (B, 3, 3), (B, 3), object -> normalised camera.
        Returns:
            R_k (B, 3, 3), t_k (B, 3).
        """
        p_obj = inverse_transform_points(points_obs, R, t)  # (B, N_X, 3) in the estimated object frame
        f = weighted_sum(self.mlp(torch.cat([p_obj, feats], dim=-1)), weights)  # (B, D_r)
        dR, dt = self.regress(f)
        return R @ dR, (R @ dt.unsqueeze(-1)).squeeze(-1) + t
