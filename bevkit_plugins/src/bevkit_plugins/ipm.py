"""Inverse perspective mapping (IPM): the classical flat-ground view transform, as a bevkit plugin.

Every BEV cell centre is taken to lie on a flat ground plane at ego height ``z = ground_height``.
A point ``(x, y)`` of that plane maps to camera pixels through the ground homography

    ``[u d, v d, d]^T = K [r1  r2  r3 z0 + t] [x, y, 1]^T``

where ``[R | t]`` is the ego-to-camera transform, ``r1, r2, r3`` the columns of ``R`` and ``d``
the camera z-depth. The feature map is sampled bilinearly at ``(u, v)`` in every camera that
sees the cell (``d > min_depth`` and inside the image), averaged over those cameras, and a
small conv turns the result into BEV features. Anything above the ground is smeared along
the camera ray: that is IPM's known failure, and why it is a baseline.

Only bevkit's public API is used: this file is what a third-party transform looks like.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevkit.geometry import BEVGrid, Cameras, invert_rigid
from bevkit.transforms import TransformInputs, TransformOutput, ViewTransform

__all__ = ["IPMConfig", "IPMTransform", "ground_homography", "ipm_sample"]


@dataclass
class IPMConfig:
    """Hyper-parameters of IPM.

    Attributes:
        ground_height: ego z of the assumed flat ground, metres (nuScenes' ego origin is on the ground).
        out_channels: channels of the BEV features after the conv.
        min_depth: a cell counts for a camera only at camera z-depth above this, metres.
    """

    ground_height: float = 0.0
    out_channels: int = 64
    min_depth: float = 0.5

    def __post_init__(self) -> None:
        if self.out_channels < 1:
            raise ValueError(f"IPMConfig.out_channels must be >= 1, got {self.out_channels}")
        if self.min_depth <= 0:
            raise ValueError(f"IPMConfig.min_depth must be positive, got {self.min_depth}")


def ground_homography(cameras: Cameras, ground_height: float = 0.0) -> Tensor:
    """``[B, N, 3, 3]`` homographies from ground-plane ego ``(x, y, 1)`` to ``(u d, v d, d)`` pixels."""
    ego_to_cam = invert_rigid(cameras.cam_to_ego)
    R, t = ego_to_cam[..., :3, :3], ego_to_cam[..., :3, 3]
    plane = torch.stack([R[..., 0], R[..., 1], R[..., 2] * ground_height + t], dim=-1)  # columns
    return cameras.intrinsics @ plane


def ipm_sample(
    features: Tensor, cameras: Cameras, grid: BEVGrid, ground_height: float = 0.0, min_depth: float = 0.5
) -> tuple[Tensor, Tensor]:
    """Sample features at every BEV cell's ground point and average over the cameras that see it.

    Args:
        features: ``[B, N, C, h, w]`` (cam).
        cameras: rig at the feature resolution.
        grid: the BEV grid (rows = front to back, cols = left to right).

    Returns:
        ``bev [B, C, X, Y]`` (bev; zero where no camera sees the ground) and
        ``camera_count [B, X, Y]``.
    """
    B, N, C, h, w = features.shape
    X, Y = grid.shape
    dtype = torch.promote_types(features.dtype, torch.float32)
    xy = grid.cell_centers(device=features.device, dtype=dtype).view(-1, 2)  # [X * Y, 2] ego
    ground = torch.cat([xy, torch.ones_like(xy[:, :1])], dim=-1)  # [X * Y, 3]
    H = ground_homography(cameras.to(device=features.device, dtype=dtype), ground_height)  # [B, N, 3, 3]
    pix = ground @ H.transpose(-1, -2)  # [B, N, X * Y, 3]
    depth = pix[..., 2]
    uv = pix[..., :2] / depth.unsqueeze(-1).clamp_min(1e-6)
    valid = (
        (depth > min_depth) & (uv[..., 0] >= 0) & (uv[..., 0] <= w) & (uv[..., 1] >= 0) & (uv[..., 1] <= h)
    )
    # grid_sample's align_corners=False coordinates: -1 and 1 are the outer edges of the image.
    norm = torch.stack([uv[..., 0] * (2.0 / w) - 1.0, uv[..., 1] * (2.0 / h) - 1.0], dim=-1)
    norm = torch.where(valid.unsqueeze(-1), norm, torch.full_like(norm, -2.0))  # unseen: sample nothing
    sampled = F.grid_sample(
        features.to(dtype).reshape(B * N, C, h, w),
        norm.view(B * N, X, Y, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )  # [B*N, C, X, Y]
    mask = valid.view(B, N, 1, X, Y).to(dtype)
    count = mask.sum(dim=1)  # [B, 1, X, Y]
    bev = (sampled.view(B, N, C, X, Y) * mask).sum(dim=1) / count.clamp_min(1.0)
    return bev, count[:, 0].long()


class IPMTransform(ViewTransform):
    """Flat-ground inverse perspective mapping with a masked mean over cameras and a 3 x 3 conv.

    Input ``[B, N, C_in, h, w]`` (cam); output ``bev [B, out_channels, X, Y]``;
    ``aux["camera_count"]`` is ``[B, X, Y]``.
    """

    name = "ipm"
    description = "IPM: flat-ground homography per camera, bilinear sampling, masked mean, 3x3 conv"
    paper_url = "https://doi.org/10.1007/BF00201978"  # Mallot et al. 1991, inverse perspective mapping
    Config = IPMConfig

    def __init__(self, config: IPMConfig | dict | None = None, *, in_channels: int, grid: BEVGrid) -> None:
        super().__init__(config, in_channels=in_channels, grid=grid)
        self.encode = nn.Sequential(
            nn.Conv2d(in_channels, self.config.out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(self.config.out_channels),
            nn.ReLU(inplace=True),
        )
        self.out_channels = self.config.out_channels

    def forward(self, inputs: TransformInputs) -> TransformOutput:
        self.check_inputs(inputs)
        cfg = self.config
        bev, count = ipm_sample(inputs.features, inputs.cameras, self.grid, cfg.ground_height, cfg.min_depth)
        return TransformOutput(bev=self.encode(bev.to(inputs.features.dtype)), aux={"camera_count": count})
