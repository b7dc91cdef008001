"""Simple-BEV (Harley et al., ICRA 2023): sample image features at projected voxel centres.

Everything Simple-BEV does is in this file:

* voxel centres over the BEV grid with ``Z`` levels (default 8 over the grid's [-5, 3] m);
* each centre projected into every camera (:meth:`bevkit.geometry.Cameras.project`);
* bilinear sampling of the feature map there, as ``grid_sample(align_corners=False,
  padding_mode="border")`` does, valid only in front of the camera and inside the image;
* a mean over the cameras that see the voxel (the masked mean), the Z levels moved into
  channels, and a conv compression (3 x 3 conv, instance norm, GELU) to the BEV features.

Why it is fast: bilinear sampling at fixed points followed by a masked mean is linear in the
features, with weights that depend only on the cameras. :func:`bilinear_lift_matrix` writes
those weights once per batch as one sparse CSR matrix ``S [B * V, B * N * h * w]`` (4 entries
per valid (voxel, camera) pair, already divided by the voxel's camera count), so the lifting is
the sparse product ``S @ features`` and its backward ``S^T @ grad``. Only the voxels' output
``[B, V, C]`` is ever held in memory, never the ``[B, N, C, Z, X, Y]`` samples of every camera.
On CPU with numba, :func:`compiled_lift_matrix` builds the same operator and its transpose in a
few compiled passes (``simplebev_numba.py``): with camera augmentation every step has a new rig.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from einops import rearrange
from torch import Tensor, nn

from bevkit.geometry import BEVGrid, Cameras
from bevkit.render.sparse import csr_matrix, csr_transpose

from .base import TransformInputs, TransformOutput, ViewTransform, contiguous_bev
from .rig_cache import RigCache
from .simplebev_numba import lift_builder_available, lift_operator_numba

__all__ = [
    "SimpleBEVConfig",
    "SimpleBEVTransform",
    "BilinearLift",
    "voxel_centers",
    "bilinear_lift_matrix",
    "compiled_lift_matrix",
    "lift_matrix",
    "lift_voxels",
]


@dataclass
class SimpleBEVConfig:
    """Hyper-parameters of Simple-BEV.

    Attributes:
        z_levels: voxel levels along ego z (8 in Simple-BEV).
        z_bounds: ``(z_min, z_max)`` of the voxels in metres; ``None`` = the grid's ``z_bounds``
            ([-5, 3] m by default).
        feature_channels: channels sampled per voxel; a 1 x 1 conv maps the backbone's channels
            to this (128 in Simple-BEV).
        out_channels: channels of the compressed BEV features.
        compress_kernel: kernel size of the compression conv (3 in Simple-BEV).
        min_depth: a voxel counts for a camera only at camera z-depth above this, in metres.
    """

    z_levels: int = 8
    z_bounds: tuple[float, float] | None = None
    feature_channels: int = 128
    out_channels: int = 128
    compress_kernel: int = 3
    min_depth: float = 0.1

    def __post_init__(self) -> None:
        if self.z_levels < 1 or self.feature_channels < 1 or self.out_channels < 1:
            raise ValueError(
                "SimpleBEVConfig.z_levels, feature_channels and out_channels must be >= 1, got "
                f"{self.z_levels}, {self.feature_channels}, {self.out_channels}"
            )
        if self.compress_kernel < 1 or self.compress_kernel % 2 == 0:
            raise ValueError(
                f"SimpleBEVConfig.compress_kernel must be odd and >= 1, got {self.compress_kernel}"
            )
        if self.z_bounds is not None and not self.z_bounds[1] > self.z_bounds[0]:
            raise ValueError(
                "SimpleBEVConfig.z_bounds must be (min, max) with max > min (or None for the "
                f"grid's), got {tuple(self.z_bounds)}"
            )
        if self.min_depth <= 0:
            raise ValueError(f"SimpleBEVConfig.min_depth must be positive, got {self.min_depth}")


def voxel_centers(
    grid: BEVGrid, z_levels: int, z_bounds: tuple[float, float], device=None, dtype=torch.float32
) -> Tensor:
    """Ego centres of every voxel, ``[X, Y, Z, 3]``: cell centres of the grid at ``Z`` heights.

    ``[..., :2]`` is ``grid.cell_centers()`` (row 0 = front, col 0 = left); level ``k`` sits at
    ``z_min + (k + 0.5) * (z_max - z_min) / Z``.
    """
    X, Y = grid.shape
    xy = grid.cell_centers(device=device, dtype=dtype)  # [X, Y, 2]
    dz = (z_bounds[1] - z_bounds[0]) / z_levels
    z = z_bounds[0] + dz * (torch.arange(z_levels, device=device, dtype=dtype) + 0.5)
    return torch.cat(
        [xy[:, :, None, :].expand(X, Y, z_levels, 2), z.view(1, 1, z_levels, 1).expand(X, Y, z_levels, 1)],
        dim=-1,
    )


@dataclass
class BilinearLift:
    """The sparse sampling-and-mean operator of one batch.

    Attributes:
        matrix: CSR ``[B * V, B * N * h * w]``; row ``b * V + v`` holds the bilinear weights of
            voxel ``v`` in every camera that sees it, divided by that camera count.
        matrix_t: its transpose as CSR, built on first use by the backward pass.
        camera_count: ``[B, V]`` int64, how many cameras see each voxel.
    """

    matrix: Tensor
    camera_count: Tensor
    matrix_t: Tensor | None = None

    def transposed(self) -> Tensor:
        if self.matrix_t is None:
            self.matrix_t = csr_transpose(self.matrix)
        return self.matrix_t


def bilinear_lift_matrix(
    cameras: Cameras, feature_hw: tuple[int, int], points: Tensor, min_depth: float = 0.1, margin: float = 0.0
) -> BilinearLift:
    """The sparse operator that samples a feature map at ``points`` in every camera and averages.

    Args:
        cameras: rig at the feature resolution, ``[B, N]`` cameras.
        feature_hw: ``(h, w)`` of the feature map.
        points: ``[V, 3]`` ego points (the same for every batch item) or ``[B, V, 3]`` (per item:
            PointBeV's sampled pillars).
        min_depth: minimum camera z-depth of a valid sample, metres.
        margin: pixels a valid sample keeps from the image border (0: Simple-BEV's whole image;
            0.5: PointBeV's, between the outermost pixel centres).

    Returns:
        The :class:`BilinearLift`. ``matrix @ features.reshape(B * N * h * w, C)`` is ``[B * V, C]``:
        per point the mean over the cameras that see it (camera z > ``min_depth`` and
        ``margin <= u <= w - margin``, ``margin <= v <= h - margin``) of the bilinear sample, computed
        as ``grid_sample(align_corners=False, padding_mode="border")`` would; zero if none sees it.
    """
    h, w = feature_hw
    B, N = cameras.intrinsics.shape[:2]
    V = points.shape[-2]
    device = points.device
    per_item = points.view(-1, 1, V, 3) if points.dim() == 3 else points.view(1, 1, V, 3)
    uv, depth = cameras.project(per_item)  # [B, N, V, 2] pixels, [B, N, V] cam z
    u, v = uv[..., 0], uv[..., 1]
    inside_u = (u >= margin) & (u <= w - margin)
    valid = (depth > min_depth) & inside_u & (v >= margin) & (v <= h - margin)  # [B, N, V]
    camera_count = valid.sum(dim=1)  # [B, V]
    # Pairs sorted by (b, v, n), so the CSR rows (b * V + v) come out in order without a sort.
    b_index, v_index, n_index = valid.permute(0, 2, 1).nonzero(as_tuple=True)
    pu = u[b_index, n_index, v_index] - 0.5  # pixel-index coordinates: centres at integers
    pv = v[b_index, n_index, v_index] - 0.5
    u0, v0 = pu.floor(), pv.floor()
    fu, fv = pu - u0, pv - v0
    u0, v0 = u0.long(), v0.long()
    camera_base = (b_index * N + n_index) * (h * w)
    share = 1.0 / camera_count[b_index, v_index].to(uv.dtype)
    cols, weights = [], []
    for du, dv, weight in (
        (0, 0, (1 - fu) * (1 - fv)),
        (1, 0, fu * (1 - fv)),
        (0, 1, (1 - fu) * fv),
        (1, 1, fu * fv),
    ):
        # Clamping the corner is border padding: outside the pixel centres the edge value holds.
        cols.append(camera_base + (v0 + dv).clamp(0, h - 1) * w + (u0 + du).clamp(0, w - 1))
        weights.append(weight * share)
    col = torch.stack(cols, dim=1).reshape(-1)
    values = torch.stack(weights, dim=1).reshape(-1)
    entries_per_row = 4 * camera_count.reshape(-1)
    crow = torch.zeros(B * V + 1, dtype=torch.int64, device=device)
    crow[1:] = entries_per_row.cumsum(0)
    matrix = csr_matrix(crow, col, values, (B * V, B * N * h * w))
    return BilinearLift(matrix=matrix, camera_count=camera_count)


def compiled_lift_matrix(
    cameras: Cameras, feature_hw: tuple[int, int], points: Tensor, min_depth: float = 0.1, margin: float = 0.0
) -> BilinearLift:
    """:func:`bilinear_lift_matrix`'s operator and its transpose from the compiled builder (CPU, numba).

    The same rules, entries and entry order, in a few O(pairs) passes instead of torch's
    projection products and a sort (``simplebev_numba.py``).
    """
    h, w = feature_hw
    B, N = cameras.intrinsics.shape[:2]
    V = points.shape[-2]
    crow, col, values, crow_t, col_t, values_t, counts = lift_operator_numba(
        cameras.intrinsics, cameras.cam_to_ego, feature_hw, points, min_depth, margin
    )
    matrix = csr_matrix(crow, col, values, (B * V, B * N * h * w))
    matrix_t = csr_matrix(crow_t, col_t, values_t, (B * N * h * w, B * V))
    return BilinearLift(matrix=matrix, camera_count=counts, matrix_t=matrix_t)


def lift_matrix(
    cameras: Cameras, feature_hw: tuple[int, int], points: Tensor, min_depth: float = 0.1, margin: float = 0.0
) -> BilinearLift:
    """:func:`bilinear_lift_matrix`'s operator, from the compiled builder on CPU where numba works
    (:func:`compiled_lift_matrix`, transpose included), else from torch's."""
    if points.device.type == "cpu" and lift_builder_available(points.dtype):
        return compiled_lift_matrix(cameras, feature_hw, points, min_depth, margin)
    return bilinear_lift_matrix(cameras, feature_hw, points, min_depth, margin)


def _spmm(matrix: Tensor, dense: Tensor) -> Tensor:
    """``matrix @ dense`` for a CSR ``matrix``, written straight into a fresh output.

    ``torch.addmm(out, S, D, beta=0, out=out)`` skips the zero fill and the extra copy of the
    plain ``S @ D`` path, which on CPU cost more than the product itself.
    """
    dense = dense.to(matrix.dtype).contiguous()
    out = dense.new_empty(matrix.shape[0], dense.shape[1])
    with torch.autocast(dense.device.type, enabled=False):  # sparse products stay in fp32
        return torch.addmm(out, matrix, dense, beta=0, out=out)


class _SparseLift(torch.autograd.Function):
    """``S @ features`` with ``S`` fixed (geometry only), backward ``S^T @ grad``."""

    @staticmethod
    def forward(ctx, features: Tensor, lift: BilinearLift) -> Tensor:
        ctx.lift = lift
        return _spmm(lift.matrix, features)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        return _spmm(ctx.lift.transposed(), grad_out), None


# Simple-BEV's sampling operator of a rig (about 40 MB with its transpose at 224x480): a fixed rig
# builds it once (projection of every voxel-camera pair, the CSR and its transpose' sort).
LIFT_CACHE = RigCache(size=2)


def lift_voxels(
    features: Tensor,
    cameras: Cameras,
    grid: BEVGrid,
    z_levels: int = 8,
    z_bounds: tuple[float, float] | None = None,
    min_depth: float = 0.1,
) -> tuple[Tensor, Tensor]:
    """Simple-BEV's lifting: sample every voxel centre in every camera, masked mean, Z into channels.

    Args:
        features: ``[B, N, C, h, w]`` image features (cam).
        cameras: rig at the feature resolution.
        grid: the BEV grid; ``z_bounds=None`` takes ``grid.z_bounds``.
        z_levels: voxel levels along z.
        min_depth: minimum camera z-depth of a valid sample, metres.

    Returns:
        ``bev [B, Z * C, X, Y]`` (channel ``z * C + c`` is feature ``c`` at level ``z``) and
        ``camera_count [B, Z, X, Y]``, the number of cameras that see each voxel.
    """
    B, N, C, h, w = features.shape
    X, Y = grid.shape
    z_bounds = tuple(grid.z_bounds if z_bounds is None else z_bounds)
    dtype = torch.promote_types(features.dtype, torch.float32)  # means of many samples need >= fp32

    def build() -> BilinearLift:
        with torch.no_grad():  # the sampling weights depend on the cameras only
            points = voxel_centers(grid, z_levels, z_bounds, device=features.device, dtype=dtype).view(-1, 3)
            lift = lift_matrix(cameras.to(device=features.device, dtype=dtype), (h, w), points, min_depth)
            lift.transposed()  # built once per rig here, not in every backward
        return lift

    settings = (B, N, h, w, repr(grid), z_levels, z_bounds, min_depth, str(dtype), str(features.device))
    lift = LIFT_CACHE.get((cameras.intrinsics, cameras.cam_to_ego), settings, build)
    flat = rearrange(features.to(dtype), "b n c h w -> (b n h w) c")  # the columns of the lift matrix
    pooled = _SparseLift.apply(flat, lift)  # [B * X * Y * Z, C], rows (b, x, y, z)
    # Z into channels (z-major): a channels-last view, the compression conv reads it as is.
    bev = rearrange(pooled, "(b x y z) c -> b (z c) x y", b=B, x=X, y=Y)
    camera_count = rearrange(lift.camera_count, "b (x y z) -> b z x y", x=X, y=Y)
    return bev, camera_count


class SimpleBEVTransform(ViewTransform):
    """Simple-BEV: bilinear sampling at projected voxel centres, masked mean, Z into channels, conv.

    Input features ``[B, N, C_in, h, w]`` (cam); output ``bev [B, out_channels, X, Y]``;
    ``aux["camera_count"]`` is ``[B, Z, X, Y]``, the cameras that see each voxel.
    """

    name = "simplebev"
    description = (
        "Simple-BEV: voxel centres projected into every camera, bilinear sampling, "
        "masked mean, Z into channels"
    )
    paper_url = "https://arxiv.org/abs/2206.07959"
    Config = SimpleBEVConfig

    def __init__(
        self, config: SimpleBEVConfig | dict | None = None, *, in_channels: int, grid: BEVGrid
    ) -> None:
        super().__init__(config, in_channels=in_channels, grid=grid)
        cfg = self.config
        C = cfg.feature_channels
        self.reduce = nn.Conv2d(in_channels, C, kernel_size=1) if in_channels != C else nn.Identity()
        self.compress = nn.Sequential(
            nn.Conv2d(
                cfg.z_levels * C,
                cfg.out_channels,
                cfg.compress_kernel,
                padding=cfg.compress_kernel // 2,
                bias=False,
            ),
            nn.InstanceNorm2d(cfg.out_channels),
            nn.GELU(),
        )
        self.out_channels = cfg.out_channels

    def forward(self, inputs: TransformInputs) -> TransformOutput:
        self.check_inputs(inputs)
        cfg = self.config
        B, N, C_in, h, w = inputs.features.shape
        features = self.reduce(rearrange(inputs.features, "b n c h w -> (b n) c h w"))
        features = rearrange(features, "(b n) c h w -> b n c h w", b=B)
        lifted, camera_count = lift_voxels(
            features, inputs.cameras, self.grid, cfg.z_levels, cfg.z_bounds, cfg.min_depth
        )
        # The conv keeps the channels-last layout of its input; hand back the default layout.
        bev = contiguous_bev(self.compress(lifted.to(features.dtype)))
        return TransformOutput(bev=bev, aux={"camera_count": camera_count})
