"""Small building blocks shared by the DCL-Net modules: per-point MLPs on (B, N, C) tensors."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


class PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over the last axis of a (B, N, C) tensor (statistics over B * N points)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return super().forward(x.reshape(-1, shape[-1])).reshape(shape)


class PointMLP(nn.Sequential):
    """Shared MLP applied to every point: (B, N, C_in) -> (B, N, channels[-1]).

    Hidden layers are Linear -> BatchNorm -> ReLU (``norm=True``) or Linear -> ReLU. With
    ``last_act=False`` the last layer is a plain Linear with bias (a regression output).
    Also works on (B, C) inputs when ``norm=False``.
    """

    def __init__(
        self,
        in_channels: int,
        channels: Sequence[int],
        norm: bool = True,
        last_act: bool = True,
        last_scale: float = 1.0,
    ) -> None:
        layers: list[nn.Module] = []
        c_in = in_channels
        for i, c in enumerate(channels):
            last = i == len(channels) - 1
            if last and not last_act:
                lin = nn.Linear(c_in, c)
                if last_scale != 1.0:  # start a residual output near zero
                    with torch.no_grad():
                        lin.weight.mul_(last_scale)
                        lin.bias.zero_()
                layers.append(lin)
            else:
                layers.append(nn.Linear(c_in, c, bias=not norm))
                if norm:
                    layers.append(PointBatchNorm(c))
                layers.append(nn.ReLU(inplace=True))
            c_in = c
        super().__init__(*layers)
        self.out_channels = c_in


def conv3d_bn_relu(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    """3x3x3 Conv3d (padding 1) -> BatchNorm3d -> ReLU."""
    return nn.Sequential(
        nn.Conv3d(c_in, c_out, kernel_size=3, stride=stride, padding=1, bias=False),
        nn.BatchNorm3d(c_out),
        nn.ReLU(inplace=True),
    )
