"""The Gaussian generator G_theta: surround images -> one set of 3D Gaussians in the ego frame.

Multi-view branch (1/4-resolution CNN, attention, plane-sweep cost volume) and monocular branch
(DINOv2-family ViT) are concatenated, with the shared image backbone's features and the image
itself, and fed to a U-Net whose heads predict depth and every Gaussian attribute per pixel of
the Gaussian grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from bevkit.geometry import Cameras

from .config import Splat2BEVConfig
from .gaussians import GaussianHeads, Gaussians
from .monocular import MonocularEncoder
from .multiview import MultiViewEncoder, inverse_depth_candidates
from .unet import GaussianUNet

__all__ = ["GaussianGenerator", "downsample_images"]


def downsample_images(images: Tensor, stride: int) -> Tensor:
    """``[M, C, H, W]`` -> ``[M, C, ceil(H / stride), ceil(W / stride)]`` by area averaging."""
    if stride == 1:
        return images
    H, W = images.shape[-2:]
    if H % stride == 0 and W % stride == 0:
        return F.avg_pool2d(images, stride)
    return F.interpolate(images, size=(-(-H // stride), -(-W // stride)), mode="area")


class GaussianGenerator(nn.Module):
    """Images and cameras of a rig -> :class:`Gaussians`.

    Children (the stage learning rates address them by name): ``multiview``, ``monocular``,
    ``unet``, ``heads``.

    Args:
        config: the transform config.
        backbone_channels: channels of the shared backbone features fed to the U-Net (0 = none).
    """

    def __init__(self, config: Splat2BEVConfig, backbone_channels: int = 0):
        super().__init__()
        c = config
        self.config = c
        self.multiview = MultiViewEncoder(
            c.multiview_channels,
            blocks=c.attention_blocks,
            heads=c.attention_heads,
            window=c.attention_window,
            pool=c.cross_view_pool,
            matching_channels=c.matching_channels,
            cost_volume_stride=c.cost_volume_stride,
        )
        self.monocular = MonocularEncoder(
            c.monocular_preset,
            c.monocular_channels,
            layers=c.monocular_layers,
            input_scale=c.monocular_input_scale,
            weights=c.monocular_weights,
        )
        self.backbone_channels = int(backbone_channels)
        in_channels = (
            c.multiview_channels
            + c.num_depth_candidates
            + 1
            + c.monocular_channels
            + self.backbone_channels
            + 3
        )
        self.unet = GaussianUNet(in_channels, c.unet_channels, c.unet_channels[0])
        candidates = inverse_depth_candidates(c.near, c.far, c.num_depth_candidates)
        self.heads = GaussianHeads(
            c.unet_channels[0],
            c.num_depth_candidates,
            c.feature_dim,
            scale_min=c.scale_min,
            scale_max=c.scale_max,
            footprint=c.scale_footprint,
            max_stretch=c.scale_max_stretch,
            candidates=candidates,
            initial_depth=c.initial_depth,
        )
        self.register_buffer("candidates", candidates, persistent=False)

    def forward(
        self, images: Tensor, image_cameras: Cameras, backbone_features: Tensor | None = None
    ) -> tuple[Gaussians, dict[str, Tensor]]:
        """
        Args:
            images: ``[B, N, 3, H, W]`` in [0, 1] (cam); resized by ``config.image_scale`` first.
            image_cameras: the rig at ``(H, W)``.
            backbone_features: ``[B, N, C_b, h_b, w_b]`` shared backbone features, if used.

        Returns:
            The Gaussians and diagnostics ``{"seen": [B, N, 1, h, w]}`` (how much of each
            pixel's ray the ring neighbours see, on the 1/4 grid of the generator's input).
        """
        scale = self.config.image_scale
        if scale != 1.0:
            # The generator works on resized images: every map and the Gaussian grid shrink with them.
            H0, W0 = images.shape[-2:]
            size = (round(H0 * scale), round(W0 * scale))
            resized = F.interpolate(
                rearrange(images, "b n c h w -> (b n) c h w"),
                size=size,
                mode="bilinear",
                align_corners=False,
                antialias=True,
            )
            images = rearrange(resized, "(b n) c h w -> b n c h w", b=images.shape[0])
            image_cameras = image_cameras.resized(*size)
        B, N, _, H, W = images.shape
        mv = self.multiview(images, image_cameras, self.candidates)
        feats = mv["features"]  # [B, N, C, h, w] at 1/4
        h, w = feats.shape[-2:]
        flat_images = rearrange(images, "b n c h w -> (b n) c h w")
        mono = self.monocular(flat_images, (h, w))
        parts = [
            rearrange(feats, "b n c h w -> (b n) c h w"),
            rearrange(mv["cost"], "b n d h w -> (b n) d h w"),
            rearrange(mv["seen"], "b n 1 h w -> (b n) 1 h w"),
            mono,
            downsample_images(flat_images, 4),
        ]
        if self.backbone_channels:
            if backbone_features is None or backbone_features.shape[2] != self.backbone_channels:
                got = None if backbone_features is None else tuple(backbone_features.shape)
                raise ValueError(
                    f"Splat2BEV's generator was built for {self.backbone_channels} backbone "
                    f"channels, got backbone features {got}"
                )
            parts.append(
                F.interpolate(
                    rearrange(backbone_features, "b n c h w -> (b n) c h w"),
                    size=(h, w),
                    mode="bilinear",
                    align_corners=False,
                )
            )
        hidden = self.unet(torch.cat(parts, dim=1))
        stride = self.config.gaussian_stride
        if stride != 4:
            hidden = F.interpolate(
                hidden, size=(-(-H // stride), -(-W // stride)), mode="bilinear", align_corners=False
            )
        colour_in = downsample_images(flat_images, stride)
        gaussians = self.heads(hidden, colour_in, image_cameras.scaled(stride), self.candidates, B)
        return gaussians, {"seen": mv["seen"]}
