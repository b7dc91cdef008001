"""GaussianLSS (Lu, Tsai and Chen, CVPR 2025): LSS's per-pixel depth distribution summarised as
one 3D Gaussian per pixel, whose spread along the ray is the distribution's variance, splatted
top-down into the BEV by a Gaussian rasteriser.

Everything GaussianLSS does is in this file; the rasteriser is :mod:`bevkit.render`, the one
Splat2BEV uses (any channel count, CPU and CUDA). Following the authors' code
(HCIS-Lab/GaussianLSS, ``model/GaussianLSS.py`` and ``model/backbones/agp.py``):

* **heads**: three branches on the image features, each ``conv3x3 -> BN -> ReLU -> 3 ResNet
  bottlenecks -> conv1x1``, predict ``embed_dims`` features, ``D = 64`` depth logits and an
  opacity (sigmoid) per feature pixel;
* **depth bins**: ``D`` equal bins over ``[1, 61]`` m of camera z-depth, at their centres;
* **mean and covariance**: the pixel's ray points ``x_d = o + d v`` (``o`` the camera centre,
  ``v = R K^-1 [u, v, 1]``) weighted by ``p = softmax(depth logits)``: the mean is
  ``sum_d p_d x_d = o + E[d] v`` and the covariance ``sum_d p_d (x_d - mean)(x_d - mean)^T``,
  i.e. ``Var[d] v v^T``, times ``error_tolerance^2 / 9`` (so the Gaussian's 3 sigma is
  ``error_tolerance`` standard deviations of the depth distribution). The covariance has rank 1:
  a needle along the ray, widened only by the rasteriser's 2D blur (0.3 px^2, graphdeco's and
  gsplat's);
* **opacity filter**: Gaussians of opacity at most ``opacity_filter`` (0.01) are dropped before
  rasterising, which is what makes the splat cheap;
* **splat**: every remaining Gaussian is rasterised orthographically onto the BEV grid with its
  features as colours (no background). bevkit's BEV camera sits ``bev_camera_height`` above the
  ego origin, above every Gaussian, so nothing is culled by height and blending runs from the
  highest Gaussian down; the authors' modified graphdeco kernel gives every Gaussian view depth 0
  (its BEV view matrix has a zero z row), so its blending order is the kernel's sort of equal
  keys, not a documented rule.

Where bevkit differs from the authors' code (also in ``docs/transforms.md``): the pixel rays are
at bevkit's feature-pixel centres (``u = (i + 0.5) * stride``; the authors space them as
``linspace(0, 1, h) * H``, which stretches them by ``h / (h - 1)``, 3.6 % at 28 rows); the
image features are bevkit's shared backbone's stride-8 map (the authors concatenate
EfficientNet-B4's strides 8 and 16), and the BEV encoder and heads are bevkit's shared ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from einops import rearrange
from torch import Tensor, nn
from torchvision.models.resnet import Bottleneck

from bevkit.geometry import BEVGrid, Cameras, frustum_points
from bevkit.render import OrthoCamera, backend_note, rasterize_gaussians

from .base import TransformConfigError, TransformInputs, TransformOutput, ViewTransform

__all__ = [
    "GaussianLSSConfig",
    "GaussianLSSTransform",
    "depth_moments",
    "gaussian_bin_centres",
    "pixel_gaussians",
    "splat_bev",
]

_NAME = "GaussianLSSTransform"


@dataclass
class GaussianLSSConfig:
    """Hyper-parameters of GaussianLSS; defaults are the authors' (``config/model/GaussianLSSModel.yaml``).

    ``preset=cpu`` (bevkit's default preset) applies :attr:`PRESETS` ``["cpu"]``.

    Attributes:
        depth_start: near edge of the first depth bin, metres of camera z-depth (1).
        depth_max: far edge of the last depth bin (61).
        depth_num: ``D``, equal depth bins between them (64).
        embed_dims: channels of each Gaussian's features and of the BEV output (128).
        neck_channels: width of the three head branches (``interm_c``, 256).
        neck_blocks: ResNet bottlenecks per branch (3).
        error_tolerance: ``k``: the covariance is ``Var[d] v v^T * k^2 / 9`` (0.5); must be > 0.
        opacity_filter: Gaussians with opacity at most this are not rasterised (0.01), in [0, 1).
        bev_camera_height: ego z of the top-down camera in metres; above every Gaussian the depth
            bins can place (100), so that no Gaussian is culled by height.
    """

    depth_start: float = 1.0
    depth_max: float = 61.0
    depth_num: int = 64
    embed_dims: int = 128
    neck_channels: int = 256
    neck_blocks: int = 3
    error_tolerance: float = 0.5
    opacity_filter: float = 0.01
    bev_camera_height: float = 100.0

    # Overlays of what differs from the defaults above (the paper's); ``transform.`` is prefixed by
    # bevkit.config. CPU: LSS's 64 feature channels and a 64-wide head.
    PRESETS: ClassVar[dict[str, list[str]]] = {
        "cpu": ["embed_dims=64", "neck_channels=64"],
        "paper": [],
    }

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise TransformConfigError(f"{_NAME}: {msg}")

        need(
            0 < self.depth_start < self.depth_max,
            f"depth_start and depth_max must satisfy 0 < depth_start < depth_max, got "
            f"{self.depth_start}, {self.depth_max}",
        )
        for key in ("depth_num", "embed_dims", "neck_channels"):
            need(getattr(self, key) >= 1, f"{key} must be >= 1, got {getattr(self, key)}")
        need(self.neck_blocks >= 0, f"neck_blocks must be >= 0, got {self.neck_blocks}")
        need(
            self.neck_channels % 4 == 0,
            f"neck_channels must be a multiple of 4 (bottleneck width), got {self.neck_channels}",
        )
        need(
            self.error_tolerance > 0,
            f"error_tolerance scales the depth variance and must be > 0, got {self.error_tolerance}",
        )
        need(
            0 <= self.opacity_filter < 1,
            f"opacity_filter must be in [0, 1) (1 would drop every Gaussian), got {self.opacity_filter}",
        )
        need(
            self.bev_camera_height > 0,
            f"bev_camera_height must be above the ground (> 0 m), got {self.bev_camera_height}",
        )


def gaussian_bin_centres(depth_start: float, depth_max: float, depth_num: int, device=None) -> Tensor:
    """``[D]`` centres of ``D`` equal z-depth bins over ``[depth_start, depth_max]`` (1.47 .. 60.53 m)."""
    step = (depth_max - depth_start) / depth_num
    return depth_start + step * (torch.arange(depth_num, device=device, dtype=torch.float32) + 0.5)


def depth_moments(depth_probs: Tensor, bin_centres: Tensor) -> tuple[Tensor, Tensor]:
    """``E[d]`` and ``Var[d]`` ``[..., h, w]`` of ``depth_probs [..., D, h, w]`` over ``bin_centres [D]``."""
    d = bin_centres.to(depth_probs).view(-1, 1, 1)
    mean = (depth_probs * d).sum(dim=-3)
    variance = (depth_probs * (d - mean.unsqueeze(-3)) ** 2).sum(dim=-3)
    return mean, variance


def pixel_gaussians(
    depth_probs: Tensor, cameras: Cameras, bin_centres: Tensor, error_tolerance: float
) -> tuple[Tensor, Tensor]:
    """Each feature pixel's Gaussian: the mean and covariance of its ray points under ``depth_probs``.

    Args:
        depth_probs: ``[B, N, D, h, w]`` depth distribution per feature pixel (sums to 1 over D).
        cameras: the rig at the feature resolution (``intrinsics [B, N, 3, 3]``, ``cam_to_ego``).
        bin_centres: ``[D]`` z-depths in metres.
        error_tolerance: ``k`` of the covariance scale ``k^2 / 9``.

    Returns:
        ``means [B, N, h, w, 3]`` and ``covariances [B, N, h, w, 3, 3]``, ego frame, metres.
    """
    h, w = depth_probs.shape[-2:]
    K = cameras.intrinsics.to(depth_probs)
    T = cameras.cam_to_ego.to(depth_probs)
    # o + 1 * v at every pixel centre: v is the ego-frame ray of unit z-depth.
    unit = frustum_points(K, T, torch.ones(1, dtype=depth_probs.dtype), (h, w))[..., 0, :, :, :]
    origin = T[..., None, None, :3, 3]
    ray = unit - origin  # [B, N, h, w, 3]
    mean_depth, variance = depth_moments(depth_probs, bin_centres)  # [B, N, h, w]
    means = origin + mean_depth[..., None] * ray
    covariances = (variance * (error_tolerance**2 / 9.0))[..., None, None] * (
        ray[..., :, None] * ray[..., None, :]
    )
    return means, covariances


def splat_bev(
    means: Tensor,
    covariances: Tensor,
    opacities: Tensor,
    features: Tensor,
    grid: BEVGrid,
    camera_height: float,
    opacity_filter: float,
    backend: str = "auto",
) -> tuple[Tensor, Tensor]:
    """Rasterise each sample's Gaussians above ``opacity_filter`` top-down onto the grid.

    Args:
        means: ``[B, G, 3]`` ego frame; covariances ``[B, G, 3, 3]``; opacities ``[B, G]``;
            features ``[B, G, C]``.
        grid: the BEV grid (image ``grid.n_x`` rows by ``grid.n_y`` columns, no flip).
        camera_height: ego z of the top-down camera.
        opacity_filter: Gaussians with opacity at most this are dropped.

    Returns:
        ``bev [B, C, X, Y]`` (bev) and ``kept [B]``, the Gaussians rasterised per sample.
    """
    camera = OrthoCamera.bev(grid, camera_height, dtype=means.dtype, device=means.device)
    maps, kept = [], []
    for b in range(means.shape[0]):
        keep = opacities[b] > opacity_filter
        out = rasterize_gaussians(
            means[b][keep],
            opacities[b][keep],
            features[b][keep],
            camera,
            grid.n_y,
            grid.n_x,
            covariances=covariances[b][keep],
            backend=backend,
        )
        maps.append(out.features.permute(2, 0, 1))
        kept.append(keep.sum())
    return torch.stack(maps), torch.stack(kept)


def _branch(in_channels: int, width: int, blocks: int, out_channels: int, *, bias: bool) -> nn.Sequential:
    """``conv3x3 -> BN -> ReLU -> blocks x Bottleneck(width, width / 4) -> conv1x1`` (the authors' neck)."""
    return nn.Sequential(
        nn.Conv2d(in_channels, width, kernel_size=3, padding=1, bias=bias),
        nn.BatchNorm2d(width),
        nn.ReLU(inplace=True),
        *(Bottleneck(width, width // 4) for _ in range(blocks)),
        nn.Conv2d(width, out_channels, kernel_size=1),
    )


class GaussianLSSTransform(ViewTransform):
    """GaussianLSS: one Gaussian per feature pixel from its depth distribution, splatted top-down.

    Input features ``[B, N, C_in, h, w]`` (cam); output ``bev [B, embed_dims, X, Y]``.
    ``aux``: ``depth [B, N, D, h, w]`` (the distribution), ``opacity [B, N, h, w]``, ``mean_depth``
    and ``depth_std [B, N, h, w]`` (metres) and ``gaussians_kept [B]``.
    """

    name = "gaussianlss"
    description = (
        "GaussianLSS: depth distribution -> one Gaussian per pixel (mean, ray variance), splatted into BEV"
    )
    paper_url = "https://arxiv.org/abs/2504.01957"
    Config = GaussianLSSConfig

    def __init__(
        self, config: GaussianLSSConfig | dict | None = None, *, in_channels: int, grid: BEVGrid
    ) -> None:
        super().__init__(config, in_channels=in_channels, grid=grid)
        cfg = self.config
        bins = gaussian_bin_centres(cfg.depth_start, cfg.depth_max, cfg.depth_num)
        self.register_buffer("bin_centres", bins, persistent=False)
        width, blocks = cfg.neck_channels, cfg.neck_blocks
        # The authors' feature branch has no bias before its BN, the depth and opacity branches do.
        self.feature_head = _branch(in_channels, width, blocks, cfg.embed_dims, bias=False)
        self.depth_head = _branch(in_channels, width, blocks, cfg.depth_num, bias=True)
        self.opacity_head = _branch(in_channels, width, blocks, 1, bias=True)
        self.out_channels = cfg.embed_dims

    def run_notes(self) -> dict[str, str]:
        cfg = self.config
        return {
            "gaussians": (
                f"one per feature pixel, {cfg.depth_num} depth bins over "
                f"{cfg.depth_start:g}-{cfg.depth_max:g} m, covariance Var[d] v v^T x "
                f"{cfg.error_tolerance:g}^2/9, opacity filter > {cfg.opacity_filter:g}"
            ),
            "rasteriser": backend_note("auto", next(self.parameters()).device),
        }

    def forward(self, inputs: TransformInputs) -> TransformOutput:
        self.check_inputs(inputs)
        cfg = self.config
        B = inputs.features.shape[0]
        x = rearrange(inputs.features, "b n c h w -> (b n) c h w")
        features = rearrange(self.feature_head(x), "(b n) c h w -> b n h w c", b=B)
        depth = rearrange(self.depth_head(x).float().softmax(dim=1), "(b n) d h w -> b n d h w", b=B)
        opacity = rearrange(self.opacity_head(x).float().sigmoid(), "(b n) 1 h w -> b n h w", b=B)

        means, covariances = pixel_gaussians(depth, inputs.cameras, self.bin_centres, cfg.error_tolerance)
        flat = "b n h w ... -> b (n h w) ..."
        bev, kept = splat_bev(
            rearrange(means, flat),
            rearrange(covariances, flat),
            rearrange(opacity, "b n h w -> b (n h w)"),
            rearrange(features.float(), flat),
            self.grid,
            cfg.bev_camera_height,
            cfg.opacity_filter,
        )
        mean_depth, variance = depth_moments(depth.detach(), self.bin_centres)
        aux = {
            "depth": depth,
            "opacity": opacity,
            "mean_depth": mean_depth,
            "depth_std": variance.sqrt(),
            "gaussians_kept": kept.detach(),
        }
        return TransformOutput(bev=bev.to(inputs.features.dtype), aux=aux)
