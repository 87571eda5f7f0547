"""Torch rotation and rigid-transform helpers used inside the network and its losses.

Conventions (the same as ``dclpose.core``):

- Poses map object -> camera: ``X_cam = R @ X_obj + t``. Batched point sets are row vectors
  (..., N, 3), so ``transform_points`` computes ``points @ R^T + t``.
- The 6D rotation representation (Zhou et al. 2019) is the first two *columns* of R,
  ``[R[:, 0], R[:, 1]]`` (..., 6); Gram-Schmidt recovers R, the third column is their cross product.
- Angles are radians.
- Everything here is exportable to ONNX (no ``torch.linalg``, no SVD): only elementwise ops,
  reductions and matmuls.
"""

from __future__ import annotations

import torch

_EPS = 1e-12


def _normalize(v: torch.Tensor) -> torch.Tensor:
    """v / ||v|| over the last axis, safe at 0."""
    return v / torch.sqrt(torch.clamp((v * v).sum(-1, keepdim=True), min=_EPS))


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product over the last axis (..., 3) x (..., 3) -> (..., 3), written out for export."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from 6D vectors (..., 6) = [first column, second column].

    Gram-Schmidt: b1 = a1/|a1|, b2 = normalise(a2 - (b1.a2) b1), b3 = b1 x b2; R = [b1 b2 b3]
    as columns, so det R = +1.
    """
    if not torch.jit.is_tracing() and d6.shape[-1] != 6:
        raise ValueError(f"rotation_6d_to_matrix expects (..., 6), got {tuple(d6.shape)}")
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    b1 = _normalize(a1)
    b2 = _normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1)
    b3 = cross(b1, b2)
    return torch.stack([b1, b2, b3], dim=-1)  # columns


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """6D vectors (..., 6) = [R[..., :, 0], R[..., :, 1]] from rotation matrices (..., 3, 3)."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_rotation_6d expects (..., 3, 3), got {tuple(R.shape)}")
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def transform_points(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R p + t for row-vector points (B, N, 3), R (B, 3, 3), t (B, 3) -> (B, N, 3)."""
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)


def inverse_transform_points(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R^T (p - t): camera-frame points (B, N, 3) back into the object frame of pose (R, t)."""
    return (points - t.unsqueeze(-2)) @ R


def compose(R1: torch.Tensor, t1: torch.Tensor, R2: torch.Tensor, t2: torch.Tensor):
    """(R1, t1) o (R2, t2) = (R1 R2, R1 t2 + t1): apply (R2, t2) first."""
    return R1 @ R2, (R1 @ t2.unsqueeze(-1)).squeeze(-1) + t1


def geodesic_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Rotation angle of R1^T R2 in radians (...,), from acos((trace - 1) / 2) clamped to [-1, 1].

    Not for losses: the acos gradient is infinite at 0 and pi.
    """
    trace = (R1 * R2).sum(dim=(-1, -2))  # trace(R1^T R2)
    return torch.acos(torch.clamp((trace - 1.0) / 2.0, -1.0, 1.0))
