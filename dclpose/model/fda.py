"""Feature Disengagement and Alignment (FDA, paper Sec. 3.2).

One FDA module takes the point-wise features of a *query* set Q and a *key* set K from the other
coordinate system:

    F_p^Q, F_m^Q = MLP(F^Q), MLP(F^Q)          disengage into pose / match features
    F_p^K, F_m^K = MLP(F^K), MLP(F^K)
    A            = softmax(F_m^Q F_m^K^T / T)  (N_Q, N_K), softmax over the key axis (the last)
    F~_p, F~_m   = A F_p^K, A F_m^K            key features aligned to the query points
    P~           = MLP(F~_p)                   query points decoded in the key's frame

P2P-FDA: query = observation X (camera frame), key = model Y (object frame); P~ = P~^Xo, the
observed points in the object frame. C2C-FDA is the same module the other way round: query = Y,
key = X, P~ = P~^Yc, the complete model in the camera frame. Each module has its own weights, so
the C2C attention is its own matmul with a last-axis softmax (no softmax over a non-last axis).

``split_query`` / ``split_key`` and ``align`` are separate so the model-side half can be cached per
object (``DCLNet.encode_model``).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import DCLConfig
from .layers import PointMLP


class Disengage(nn.Module):
    """Pose and match features of one point set: (B, N, C) -> (B, N, D_p), (B, N, D_m).

    Either half can be switched off (``None`` out) when nothing downstream uses it, so that every
    built parameter is trained.
    """

    def __init__(self, in_channels: int, cfg: DCLConfig, pose: bool = True, match: bool = True) -> None:
        super().__init__()
        h = cfg.disengage_hidden
        self.pose = PointMLP(in_channels, (h, cfg.pose_dim)) if pose else None
        self.match = PointMLP(in_channels, (h, cfg.match_dim)) if match else None

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        pose = self.pose(feats) if self.pose is not None else None  # (B, N, D_p)
        match = self.match(feats) if self.match is not None else None  # (B, N, D_m)
        return pose, match


class FDA(nn.Module):
    """One FDA module (P2P or C2C); see the module docstring.

    Args:
        in_query, in_key: backbone channels of the query / key sets.
        cfg: sizes (disengage_hidden, pose_dim, match_dim, decoder_channels, attention_temperature).
        with_query_pose: build the query's pose MLP (only the direct-regression head uses F_p^Q).
    """

    def __init__(self, in_query: int, in_key: int, cfg: DCLConfig, with_query_pose: bool = True) -> None:
        super().__init__()
        self.query = Disengage(in_query, cfg, pose=with_query_pose, match=True)
        self.key = Disengage(in_key, cfg, pose=True, match=True)
        self.decoder = PointMLP(cfg.pose_dim, tuple(cfg.decoder_channels) + (3,), norm=False, last_act=False)
        self.inv_temperature = 1.0 / cfg.attention_temperature

    def split_query(self, feats: torch.Tensor):
        """(F_p^Q or None, F_m^Q) from query features (B, N_Q, C)."""
        return self.query(feats)

    def split_key(self, feats: torch.Tensor):
        """(F_p^K, F_m^K) from key features (B, N_K, C)."""
        return self.key(feats)

    def align(self, query_match: torch.Tensor, key_pose: torch.Tensor, key_match: torch.Tensor):
        """Aligned features and decoded points.

        Args:
            query_match: F_m^Q (B, N_Q, D_m).
            key_pose: F_p^K (B, N_K, D_p).
            key_match: F_m^K (B, N_K, D_m).
        Returns:
            F~_p (B, N_Q, D_p), F~_m (B, N_Q, D_m), P~ (B, N_Q, 3) in the key's normalised frame,
            A (B, N_Q, N_K).
        """
        logits = query_match @ key_match.transpose(1, 2)  # (B, N_Q, N_K)
        if self.inv_temperature != 1.0:
            logits = logits * self.inv_temperature
        attn = torch.softmax(logits, dim=-1)  # (B, N_Q, N_K), rows sum to 1
        aligned_pose = attn @ key_pose  # (B, N_Q, D_p)
        aligned_match = attn @ key_match  # (B, N_Q, D_m)
        points = self.decoder(aligned_pose)  # (B, N_Q, 3)
        return aligned_pose, aligned_match, points, attn

    def forward(self, query_feats: torch.Tensor, key_feats: torch.Tensor) -> dict[str, torch.Tensor]:
        """The paper's FDA(F^Q, F^K) -> F_p^Q, F_m^Q, F~_p, F~_m, P~ as a dict."""
        q_pose, q_match = self.split_query(query_feats)
        k_pose, k_match = self.split_key(key_feats)
        aligned_pose, aligned_match, points, attn = self.align(q_match, k_pose, k_match)
        return {
            "pose": q_pose,
            "match": q_match,
            "aligned_pose": aligned_pose,
            "aligned_match": aligned_match,
            "points": points,
            "attention": attn,
        }
