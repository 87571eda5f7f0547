"""Confidence-weighted least-squares pose from correspondences (weighted Kabsch / Umeyama, no scale).

The paper's ablation (Table 5) solves the pose from the FDA correspondences (P~^Xo <-> P^Xc and
P^Yo <-> P~^Yc) by Arun et al.'s SVD method instead of regressing it. It is an ablation only:
it uses ``torch.linalg.svd``, which has **no ONNX operator**, so a ``pose_head="lsq"`` network
cannot be exported. Gradients flow through the SVD (they are unstable when singular values
coincide, e.g. for degenerate or symmetric correspondence sets).
"""

from __future__ import annotations

import torch


def weighted_kabsch(
    src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None, eps: float = 1e-12
) -> tuple[torch.Tensor, torch.Tensor]:
    """R (B, 3, 3), t (B, 3) minimising sum_i w_i ||R src_i + t - dst_i||^2, det R = +1.

    Args:
        src: (B, N, 3) points in the source frame (object frame).
        dst: (B, N, 3) corresponding points in the target frame (camera frame).
        weights: (B, N) non-negative weights (normalised here); None for uniform.
    """
    if src.shape != dst.shape or src.ndim != 3 or src.shape[-1] != 3:
        raise ValueError(f"weighted_kabsch expects src, dst (B, N, 3), got {tuple(src.shape)}, {tuple(dst.shape)}")
    B, N, _ = src.shape
    if weights is None:
        weights = src.new_ones(B, N)
    w = weights / torch.clamp(weights.sum(dim=1, keepdim=True), min=eps)  # (B, N)
    w3 = w.unsqueeze(-1)  # (B, N, 1)
    mu_src = (w3 * src).sum(dim=1)  # (B, 3)
    mu_dst = (w3 * dst).sum(dim=1)  # (B, 3)
    src_c = src - mu_src.unsqueeze(1)
    dst_c = dst - mu_dst.unsqueeze(1)
    H = (w3 * src_c).transpose(1, 2) @ dst_c  # (B, 3, 3) = sum w src_c dst_c^T
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(1, 2)
    d = torch.det(V @ U.transpose(1, 2))  # (B,) +-1: reflection guard
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    R = V @ D @ U.transpose(1, 2)  # (B, 3, 3)
    t = mu_dst - (R @ mu_src.unsqueeze(-1)).squeeze(-1)
    return R, t
