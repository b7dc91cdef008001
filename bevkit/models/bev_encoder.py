"""The BEV encoder: a ResNet-18-like U-shaped network on the BEV grid (in the spirit of LSS's BevEncode)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BasicBlock", "BEVEncoder"]


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with a residual; ``[B, C_in, X, Y] -> [B, C_out, X/s, Y/s]``."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.shortcut(x), inplace=True)


def _stage(in_channels: int, out_channels: int, blocks: int, stride: int) -> nn.Sequential:
    layers = [BasicBlock(in_channels, out_channels, stride)]
    layers += [BasicBlock(out_channels, out_channels) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class _UpFuse(nn.Module):
    """Upsample the coarse map to the skip's size, concatenate, two 3x3 convs."""

    def __init__(self, coarse_channels: int, skip_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(coarse_channels + skip_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        coarse = F.interpolate(coarse, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([coarse, skip], dim=1))


class BEVEncoder(nn.Module):
    """ResNet-18-like encoder-decoder on the BEV grid that keeps the input resolution.

    ``[B, in_channels, X, Y]`` (bev) -> ``[B, width, X, Y]`` (bev, same orientation).
    A full-resolution stem (``width``), two stride-2 stages of ResNet basic blocks
    (``2 width`` at X/2, ``4 width`` at X/4), then two upsample-concat-conv steps with skips
    back to X x Y. The full-resolution skip keeps 1-2 cell objects (pedestrians, lane lines)
    that a stride-2 stem, as in LSS's BevEncode, would blur.

    Args:
        in_channels: channels of the view transform's BEV features.
        width: base width; the output has ``width`` channels.
        blocks_per_stage: basic blocks per stage (2 as in ResNet-18).

    Attributes:
        out_channels: ``width``.
    """

    def __init__(self, in_channels: int, width: int = 64, blocks_per_stage: int = 2):
        super().__init__()
        if in_channels < 1 or width < 1 or blocks_per_stage < 1:
            raise ValueError(
                f"BEVEncoder needs in_channels, width, blocks_per_stage >= 1, "
                f"got {in_channels}, {width}, {blocks_per_stage}"
            )
        self.in_channels = in_channels
        self.out_channels = width
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, 3, padding=1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
        )
        self.down1 = _stage(width, 2 * width, blocks_per_stage, stride=2)
        self.down2 = _stage(2 * width, 4 * width, blocks_per_stage, stride=2)
        self.up1 = _UpFuse(4 * width, 2 * width, 2 * width)
        self.up2 = _UpFuse(2 * width, width, width)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        """``[B, in_channels, X, Y]`` -> ``[B, width, X, Y]``."""
        if bev.dim() != 4 or bev.shape[1] != self.in_channels:
            raise ValueError(
                f"BEVEncoder expects [B, {self.in_channels}, X, Y] BEV features, got {tuple(bev.shape)}"
            )
        full = self.stem(bev)
        half = self.down1(full)
        quarter = self.down2(half)
        return self.up2(self.up1(quarter, half), full)
