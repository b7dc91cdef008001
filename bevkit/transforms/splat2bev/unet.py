"""The U-Net of the Gaussian generator: both branches in, per-pixel depth and Gaussian parameters out."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["GaussianUNet"]


def _conv(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(min(8, out_channels), out_channels),
        nn.GELU(),
    )


class GaussianUNet(nn.Module):
    """A U-Net over the Gaussian grid.

    GroupNorm, not BatchNorm: a batch holds few samples and the generator is frozen in the
    ``head`` stage, where batch statistics would otherwise be the only thing still moving.

    Args:
        in_channels: channels of the concatenated inputs (multi-view features, cost volume,
            monocular features, ...).
        channels: channels of each level, finest first; level ``k`` is at ``1 / 2^k`` of the input.
        out_channels: channels of the output map (the parameter heads read it).
    """

    def __init__(self, in_channels: int, channels: list[int], out_channels: int):
        super().__init__()
        self.inp = _conv(in_channels, channels[0])
        self.down = nn.ModuleList()
        for i in range(1, len(channels)):
            self.down.append(
                nn.Sequential(_conv(channels[i - 1], channels[i], stride=2), _conv(channels[i], channels[i]))
            )
        self.up = nn.ModuleList()
        for i in range(len(channels) - 1, 0, -1):
            self.up.append(
                nn.Sequential(
                    _conv(channels[i] + channels[i - 1], channels[i - 1]),
                    _conv(channels[i - 1], channels[i - 1]),
                )
            )
        self.out = nn.Conv2d(channels[0], out_channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        """``[M, in_channels, h, w]`` -> ``[M, out_channels, h, w]`` (any ``h``, ``w``)."""
        skips = [self.inp(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = skips.pop()
        for up in self.up:
            skip = skips.pop()
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = up(torch.cat([y, skip], dim=1))
        return self.out(y)
