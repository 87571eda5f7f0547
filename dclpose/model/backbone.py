"""Dense point-voxel backbone (PVCNN style): per-point features from a G^3 voxel pyramid.

Per point the official 7 channels [1, (rgb - mean) / std, xyz] are scatter-averaged into a dense
G^3 grid over [-h, h]^3 (normalised units; points outside are clamped into the border voxels).
Because channel 0 is the constant 1, its voxel sum is the point count, so the mean divides by it
and channel 0 of the voxel grid becomes an occupancy indicator. A few Conv3d stages follow (stage 0
at stride 1, later stages at stride 2). Every stage's volume is trilinearly interpolated back to
the points with an explicit 8-corner gather (no grid_sample: exportable at any opset and cheap),
and the interpolations are concatenated with a per-point MLP on [rgb, xyz].

Voxel centres. Stage 0 voxel i has its centre at -h + (i + 0.5) c0, c0 = 2h / G. A 3x3x3 conv with
stride 2 and padding 1 centres output voxel k on input voxel 2k, so stage-s voxel k sits at
-h + 0.5 c0 + k c_s with c_s = 2^s c0; the interpolation uses exactly these centres.

Export: the scatter is ``scatter_add`` (ONNX ScatterElements with reduction="add", opset >= 16);
the gather is ``index_select`` (Gather).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import DCLConfig
from .layers import PointMLP, conv3d_bn_relu

# The 8 corners of a voxel cell as (dx, dy, dz) in {0, 1}^3.
_CORNERS = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]


def voxel_index(points: torch.Tensor, grid: int, half_extent: float) -> torch.Tensor:
    """Linear index (B, N) int64 of the G^3 voxel holding each point; points clamped to the grid.

    The index is (ix * G + iy) * G + iz, matching a (B, C, G, G, G) volume flattened over its last
    three axes (x, y, z).
    """
    cell = 2.0 * half_extent / grid
    ijk = torch.clamp(torch.floor((points + half_extent) / cell), 0, grid - 1).long()  # (B, N, 3)
    return (ijk[..., 0] * grid + ijk[..., 1]) * grid + ijk[..., 2]


def voxelize_mean(points: torch.Tensor, feats: torch.Tensor, grid: int, half_extent: float) -> torch.Tensor:
    """Dense mean-voxelised features (B, C, G, G, G) from points (B, N, 3) and feats (B, N, C).

    ``feats[..., 0]`` must be the constant 1: its voxel sum is used as the point count.
    """
    B, N, C = feats.shape
    lin = voxel_index(points, grid, half_extent)  # (B, N)
    idx = lin.unsqueeze(1).expand(B, C, N)  # (B, C, N)
    sums = feats.new_zeros(B, C, grid**3).scatter_add(2, idx, feats.transpose(1, 2))  # (B, C, G^3)
    count = torch.clamp(sums[:, :1], min=1.0)  # (B, 1, G^3)
    return (sums / count).reshape(B, C, grid, grid, grid)


def devoxelize_trilinear(
    volume: torch.Tensor, points: torch.Tensor, half_extent: float, base_grid: int, stride: int
) -> torch.Tensor:
    """Trilinear interpolation (B, N, C) of a volume (B, C, g, g, g) at points (B, N, 3).

    ``base_grid`` is the stage-0 grid size G and ``stride`` = G / g; the voxel centres are
    -h + 0.5 c0 + k c (module docstring). Points beyond the outer voxel centres take the border
    values (coordinates clamped). Sizes are Python ints so the exported graph holds constants.
    """
    B, C = volume.shape[0], volume.shape[1]
    N = points.shape[1]
    g = base_grid // stride
    c0 = 2.0 * half_extent / base_grid
    u = torch.clamp((points + half_extent - 0.5 * c0) / (c0 * stride), 0.0, g - 1.0)  # (B, N, 3) voxel coords
    i0 = torch.clamp(torch.floor(u), max=g - 2.0)  # (B, N, 3); i0 + 1 stays inside
    frac = u - i0  # (B, N, 3) in [0, 1]
    i0 = i0.long()
    base = (i0[..., 0] * g + i0[..., 1]) * g + i0[..., 2]  # (B, N)
    base = base + (torch.arange(B, device=points.device) * (g**3)).unsqueeze(1)  # rows of the flat volume
    w = [(1.0 - frac[..., a], frac[..., a]) for a in range(3)]  # per axis: weights of corner 0 / 1
    idx = torch.stack([base + ((dx * g + dy) * g + dz) for dx, dy, dz in _CORNERS], dim=-1)  # (B, N, 8)
    weights = torch.stack([w[0][dx] * w[1][dy] * w[2][dz] for dx, dy, dz in _CORNERS], dim=-1)  # (B, N, 8)

    flat = volume.reshape(B, C, g**3).transpose(1, 2).reshape(-1, C)  # (B g^3, C)
    corners = torch.index_select(flat, 0, idx.reshape(-1)).reshape(B, N, 8, C)  # (B, N, 8, C)
    return (corners * weights.unsqueeze(-1)).sum(dim=2)  # (B, N, C)


class VoxelBackbone(nn.Module):
    """Point-wise features (B, N, C_out) of one coordinate system; C_out = cfg.backbone_out_channels."""

    color_mean: torch.Tensor  # buffers, registered in __init__
    color_std: torch.Tensor

    def __init__(self, cfg: DCLConfig) -> None:
        super().__init__()
        self.grid = cfg.grid
        self.half_extent = cfg.voxel_half_extent
        self.register_buffer("color_mean", torch.tensor(cfg.color_mean).view(1, 1, 3), persistent=False)
        self.register_buffer("color_std", torch.tensor(cfg.color_std).view(1, 1, 3), persistent=False)
        # The constant channel is dropped for the point MLP: after BatchNorm it carries nothing.
        self.point_mlp = PointMLP(6, cfg.point_channels)
        stages = []
        c_in = 7
        for s, c in enumerate(cfg.voxel_channels):
            layers = [conv3d_bn_relu(c_in, c, stride=1 if s == 0 else 2)]
            layers += [conv3d_bn_relu(c, c, stride=1) for _ in range(cfg.convs_per_stage - 1)]
            stages.append(nn.Sequential(*layers))
            c_in = c
        self.stages = nn.ModuleList(stages)
        self.out_channels = cfg.backbone_out_channels

    def forward(self, points: torch.Tensor, colors: torch.Tensor) -> torch.Tensor:
        """Per-point features.

        Args:
            points: (B, N, 3) normalised coordinates (metres / diameter).
            colors: (B, N, 3) RGB in [0, 1].
        Returns:
            (B, N, C_out) = [point MLP, stage 0, ..., stage S-1 interpolations].
        """
        B, N, _ = points.shape
        rgb = (colors - self.color_mean) / self.color_std  # (B, N, 3)
        ones = torch.ones_like(points[..., :1])  # (B, N, 1)
        feats7 = torch.cat([ones, rgb, points], dim=-1)  # (B, N, 7)
        x = voxelize_mean(points, feats7, self.grid, self.half_extent)  # (B, 7, G, G, G)
        out = [self.point_mlp(feats7[..., 1:])]  # (B, N, C_pt)
        for s, stage in enumerate(self.stages):
            x = stage(x)  # (B, C_s, G / 2^s, G / 2^s, G / 2^s)
            out.append(devoxelize_trilinear(x, points, self.half_extent, self.grid, 2**s))  # (B, N, C_s)
        return torch.cat(out, dim=-1)  # (B, N, C_out)
