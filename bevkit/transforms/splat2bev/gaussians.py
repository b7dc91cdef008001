"""From per-pixel parameter maps to 3D Gaussians in the ego frame.

One Gaussian per pixel of the Gaussian grid of every camera (MVSplat / DepthSplat practice):

* depth: a softmax over the inverse-depth candidates gives an expected disparity, refined by a
  bounded residual of at most ``REFINE_BINS`` candidate spacings;
* mean: the pixel centre plus an offset of at most half a pixel, unprojected at the predicted
  z-depth along ``K^-1 [u, v, 1]`` with the camera's ``cam_to_ego``;
* scale: ``(scale_min + (scale_max - scale_min) sigmoid) * 0.1 * footprint`` per axis of a base
  frame (:func:`footprint_frames`). ``"pixel"``: MVSplat's form, the footprint is ``depth / f`` on
  every axis of the camera frame (``f`` the focal length at the Gaussian grid). ``"ground"``: the
  pixel's footprint on a level surface at that depth: ``depth / f`` across the ray and vertically,
  ``depth / (f sin(elevation))`` (at most ``max_stretch`` times that) along the ray's ground direction;
* rotation: a normalised quaternion ``(w, x, y, z)`` in the base frame, turned into an ego-frame
  covariance ``R_ego S^2 R_ego^T`` with ``R_ego = R_base R(q)`` (``R_base = R_cam_to_ego`` for
  ``"pixel"``);
* opacity: a sigmoid; colour: the input colour plus a residual whose head starts at zero, so the
  colours start at the input colour; feature: ``C`` free channels.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from einops import rearrange
from torch import Tensor, nn

from bevkit.geometry import Cameras, pixel_centers, unproject_depth
from bevkit.render import quaternion_to_rotation

from .config import SCALE_FOOTPRINTS  # "pixel": MVSplat's pixel footprint; "ground": on a level surface

__all__ = [
    "Gaussians",
    "GaussianHeads",
    "SCALE_FOOTPRINTS",
    "footprint_frames",
    "footprint_note",
    "gaussian_covariances",
    "gaussian_grid_cameras",
    "grid_reference_depth",
    "grid_pixel_values",
    "oracle_gaussians",
    "unproject_gaussian_means",
    "expected_depth",
    "REFINE_BINS",
    "depth_prior_logits",
]

#: The depth refinement moves the disparity by at most this many candidate spacings.
REFINE_BINS = 2.0


@dataclass
class Gaussians:
    """A batch of 3D Gaussians, ``G = N * h * w`` per sample, ordered (camera, row, col).

    Attributes:
        means: ``[B, G, 3]`` ego.
        covariances: ``[B, G, 3, 3]`` ego.
        opacities: ``[B, G]`` in (0, 1).
        colours: ``[B, G, 3]`` RGB.
        features: ``[B, G, C]``.
        depth: ``[B, N, 1, h, w]`` the predicted z-depth maps the means were unprojected from.
        grid_hw: ``(h, w)`` of the Gaussian grid per camera.
    """

    means: Tensor
    covariances: Tensor
    opacities: Tensor
    colours: Tensor
    features: Tensor
    depth: Tensor
    grid_hw: tuple[int, int]

    @property
    def num_cameras(self) -> int:
        return self.depth.shape[1]

    def __getitem__(self, b: int) -> Gaussians:
        """The Gaussians of sample ``b`` (a batch of one)."""
        sl = slice(b, b + 1)
        return Gaussians(
            self.means[sl],
            self.covariances[sl],
            self.opacities[sl],
            self.colours[sl],
            self.features[sl],
            self.depth[sl],
            self.grid_hw,
        )


def unproject_gaussian_means(depth: Tensor, offsets: Tensor, cameras: Cameras) -> Tensor:
    """Gaussian means in the ego frame from z-depth maps and sub-pixel offsets.

    Args:
        depth: ``[B, N, h, w]`` camera z-depth in metres.
        offsets: ``[B, N, h, w, 2]`` ``(du, dv)`` in grid pixels added to the pixel centres.
        cameras: the rig at the grid resolution (``Cameras.scaled(stride)``).

    Returns:
        ``[B, N, h, w, 3]`` ego points ``cam_to_ego (z K^-1 [u + du, v + dv, 1])``.
    """
    h, w = depth.shape[-2:]
    uv = pixel_centers(h, w, device=depth.device, dtype=depth.dtype) + offsets
    return unproject_depth(
        depth, cameras.intrinsics.to(depth.dtype), cameras.cam_to_ego.to(depth.dtype), uv=uv
    )


def gaussian_grid_cameras(image_cameras: Cameras, image_scale: float, gaussian_stride: int) -> Cameras:
    """The rig at the Gaussian grid: the images resized by ``image_scale``, then at ``gaussian_stride``.

    The same rig :class:`~.generator.GaussianGenerator` gives its heads.
    """
    if image_scale != 1.0:
        H, W = image_cameras.image_hw
        image_cameras = image_cameras.resized(round(H * image_scale), round(W * image_scale))
    return image_cameras.scaled(gaussian_stride)


def footprint_frames(
    depth: Tensor, cameras: Cameras, footprint: str = "pixel", max_stretch: float = 1.0
) -> tuple[Tensor, Tensor]:
    """The base frame of every Gaussian and the footprint (metres) its scales are relative to.

    ``"pixel"`` (MVSplat): the camera frame, and ``depth / f`` on all three axes: the side of the
    pixel at that depth. ``"ground"``: the pixel's footprint on a level surface at that depth. The
    frame is the camera frame turned to the pixel's ray and levelled: x across the ray
    (horizontal, to its right), y down (ego -z), z along the ray's ground direction. A pixel row
    meets a level surface ``1 / sin(elevation)`` times farther along the ray than its side, so the
    footprint is ``depth / f * (1, 1, min(1 / |sin(elevation)|, max_stretch))``. The elevation is that
    of the ray through the pixel centre; a level surface is what the ground is, and the surface a
    top-down view needs covered.

    Args:
        depth: ``[B, N, h, w]`` camera z-depth in metres.
        cameras: the rig at the grid resolution, ``[B, N]``.
        footprint: one of :data:`SCALE_FOOTPRINTS`.
        max_stretch: ``"ground"`` only: the most the along-ray footprint exceeds ``depth / f``
            (rays near the horizon meet a level surface arbitrarily far away).

    Returns:
        ``frames [B, N, h, w, 3, 3]`` (ego; the columns are the axes) and
        ``size [B, N, h, w, 3]`` metres along those axes.
    """
    if footprint not in SCALE_FOOTPRINTS:
        raise ValueError(f"footprint must be one of {SCALE_FOOTPRINTS}, got {footprint!r}")
    B, N, h, w = depth.shape
    intr = cameras.intrinsics.to(depth.dtype)
    rot = cameras.cam_to_ego[..., :3, :3].to(depth.dtype)  # [B, N, 3, 3]
    focal = 0.5 * (intr[..., 0, 0] + intr[..., 1, 1])  # [B, N]
    side = (depth / focal[..., None, None]).unsqueeze(-1)  # [B, N, h, w, 1] the pixel's side at its depth
    if footprint == "pixel":
        return rot[:, :, None, None].expand(B, N, h, w, 3, 3), side.expand(B, N, h, w, 3)
    uv = pixel_centers(h, w, device=depth.device, dtype=depth.dtype)
    uv1 = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)
    ray = torch.einsum("bnij,bnjk,hwk->bnhwi", rot, torch.linalg.inv(intr), uv1)
    ray = ray / ray.norm(dim=-1, keepdim=True)  # [B, N, h, w, 3] unit, ego
    level = ray * ray.new_tensor([1.0, 1.0, 0.0])
    norm = level.norm(dim=-1, keepdim=True)
    # A ray straight down meets the ground in its own footprint: any level frame will do there.
    along = torch.where(norm > 1e-6, level / norm.clamp_min(1e-6), ray.new_tensor([1.0, 0.0, 0.0]))
    up = ray.new_tensor([0.0, 0.0, 1.0]).expand_as(along)
    frames = torch.stack([torch.cross(along, up, dim=-1), -up, along], dim=-1)  # right-handed
    stretch = (1.0 / ray[..., 2:].abs().clamp_min(1e-6)).clamp(max=max_stretch)
    return frames, side * torch.cat([torch.ones_like(stretch), torch.ones_like(stretch), stretch], -1)


def footprint_note(footprint: str, max_stretch: float) -> str:
    """The run note of a scale rule: what the scales are relative to, and whether that is MVSplat's."""
    if footprint == "pixel":
        return "pixel footprint depth / f (MVSplat's, as the paper preset)"
    return (
        f"ground footprint: depth / f, along the ray's ground direction / sin(elevation), at most "
        f"{max_stretch:g}x (departs from MVSplat's pixel footprint, which the paper preset keeps)"
    )


def gaussian_covariances(frames: Tensor, rotations: Tensor, scales: Tensor) -> Tensor:
    """``R S^2 R^T`` with ``R = frames @ rotations``.

    Args: ``frames``, ``rotations`` ``[..., 3, 3]``; ``scales`` ``[..., 3]`` standard deviations (metres).
    """
    R = frames @ rotations
    return (R * scales.square().unsqueeze(-2)) @ R.transpose(-1, -2)


def _grid_sources(
    image_cameras: Cameras, grid_cameras: Cameras, image_hw: tuple[int, int], dtype: torch.dtype
) -> tuple[Tensor, Tensor, Tensor]:
    """The image pixel under each grid pixel's centre: ``src [B, N, h, w, 2]`` (integer ``u, v``),
    the grid-to-image scale ``s [B, N, 2]`` and the grid pixel centres ``uv [h, w, 2]``."""
    H, W = image_hw
    h, w = grid_cameras.image_hw
    ki, kg = image_cameras.intrinsics.to(dtype), grid_cameras.intrinsics.to(dtype)
    s = torch.stack([kg[..., 0, 0] / ki[..., 0, 0], kg[..., 1, 1] / ki[..., 1, 1]], -1)
    uv = pixel_centers(h, w, device=ki.device, dtype=dtype)
    src = (uv / s[:, :, None, None]).floor()
    src = torch.minimum(src, src.new_tensor([W - 1, H - 1])).clamp_min(0)
    return src, s, uv


def _pick(values: Tensor, src: Tensor) -> Tensor:
    """``values [B, N, C, H, W]`` at the pixels ``src [B, N, h, w, 2]`` (integer ``u, v``) ->
    ``[B, N, C, h, w]``."""
    B, N, C, H, W = values.shape
    h, w = src.shape[2:4]
    index = (src[..., 1] * W + src[..., 0]).long().flatten(2)  # [B, N, h * w]
    return values.flatten(3).gather(3, index[:, :, None].expand(B, N, C, h * w)).view(B, N, C, h, w)


def _gather_at(depth: Tensor, valid: Tensor, src: Tensor) -> tuple[Tensor, Tensor]:
    """``depth, valid [B, N, 1, H, W]`` at the pixels ``src [B, N, h, w, 2]`` -> ``[B, N, h, w]`` each
    (valid: also positive and finite)."""
    d = _pick(depth, src)[:, :, 0]
    ok = _pick(valid, src)[:, :, 0].bool() & (d > 0) & torch.isfinite(d)
    return d, ok


def grid_reference_depth(
    depth: Tensor, valid: Tensor, image_cameras: Cameras, grid_cameras: Cameras
) -> tuple[Tensor, Tensor]:
    """The reference z-depth each Gaussian of a perfect generator would have, and where there is one.

    Each grid pixel takes the depth of the image pixel under its centre (nearest: no blending
    across depth edges), as :func:`oracle_gaussians` places its Gaussians.

    Args:
        depth, valid: ``[B, N, 1, H, W]`` reference z-depth (metres) and validity on ``image_cameras``.
        grid_cameras: the rig at the Gaussian grid ``(h, w)``, a pure rescaling of ``image_cameras``.

    Returns:
        ``depth [B, N, 1, h, w]`` (0 where invalid) and bool ``valid [B, N, 1, h, w]``.
    """
    src, _, _ = _grid_sources(image_cameras, grid_cameras, tuple(depth.shape[-2:]), depth.dtype)
    d, ok = _gather_at(depth, valid, src)
    return torch.where(ok, d, torch.zeros_like(d)).unsqueeze(2), ok.unsqueeze(2)


def grid_pixel_values(values: Tensor, image_cameras: Cameras, grid_cameras: Cameras) -> Tensor:
    """``values [B, N, C, H, W]`` on ``image_cameras`` at the image pixel under each grid centre:
    ``[B, N, C, h, w]``, the pixel :func:`grid_reference_depth` takes (labels, masks: no blending)."""
    src, _, _ = _grid_sources(image_cameras, grid_cameras, tuple(values.shape[-2:]), torch.float64)
    return _pick(values, src)


def oracle_gaussians(
    depth: Tensor,
    valid: Tensor,
    image_cameras: Cameras,
    grid_cameras: Cameras,
    *,
    span: float,
    footprint: str = "pixel",
    max_stretch: float = 1.0,
    opacity: float = 1.0,
) -> Gaussians:
    """Gaussians a perfect generator would place: one per grid pixel, at the reference depth.

    Each grid pixel takes the depth of the image pixel under its centre (nearest, no blending
    across depth edges) and its mean is put on that image pixel's ray, so it lies exactly on the
    surface. The rotation is the identity in the base frame and every scale is ``0.1 * span``
    footprints (:func:`footprint_frames`): what the scale head gives where its logit is
    ``logit((span - scale_min) / (scale_max - scale_min))``. Pixels without reference depth get
    opacity 0.

    Args:
        depth, valid: ``[B, N, 1, H, W]`` reference z-depth (metres) and its validity, at the size
            of ``image_cameras``.
        image_cameras: the rig of ``depth``; ``grid_cameras``: the rig at the Gaussian grid (a
            pure rescaling of ``image_cameras``, as ``Cameras.resized`` and ``scaled`` give).
        span: the scale in units of ``0.1 * footprint``.
        footprint, max_stretch: see :func:`footprint_frames`.
        opacity: of every Gaussian with a depth.

    Returns:
        :class:`Gaussians` (ego) with zero colours, no feature channels and ``depth`` at the grid.
    """
    B, N, _, H, W = depth.shape
    h, w = grid_cameras.image_hw
    dtype = depth.dtype
    src, s, uv = _grid_sources(image_cameras, grid_cameras, (H, W), dtype)
    d, ok = _gather_at(depth, valid, src)
    d = torch.where(ok, d, torch.ones_like(d))  # a harmless depth where there is none (opacity 0)
    offsets = (src + 0.5) * s[:, :, None, None] - uv  # onto that image pixel's ray
    means = unproject_gaussian_means(d, offsets, grid_cameras)
    frames, size = footprint_frames(d, grid_cameras, footprint, max_stretch)
    eye = torch.eye(3, dtype=dtype, device=depth.device).expand_as(frames)
    cov = gaussian_covariances(frames, eye, 0.1 * span * size)
    G = N * h * w
    return Gaussians(
        means=means.reshape(B, G, 3),
        covariances=cov.reshape(B, G, 3, 3),
        opacities=(ok.to(dtype) * opacity).reshape(B, G),
        colours=depth.new_zeros(B, G, 3),
        features=depth.new_zeros(B, G, 0),
        depth=d.view(B, N, 1, h, w),
        grid_hw=(h, w),
    )


def expected_depth(logits: Tensor, residual: Tensor, candidates: Tensor) -> Tensor:
    """Depth from candidate logits and a refinement residual, in inverse-depth space.

    Args:
        logits: ``[M, D, h, w]`` scores of the candidates.
        residual: ``[M, 1, h, w]`` raw refinement (``tanh`` bounds it to ``REFINE_BINS`` spacings).
        candidates: ``[D]`` z-depths with evenly spaced inverses.

    Returns:
        ``[M, 1, h, w]`` z-depth, within ``[min(candidates), max(candidates)]``.
    """
    disparity = 1.0 / candidates.to(logits.dtype)
    probs = torch.softmax(logits, dim=1)
    disp = (probs * disparity.view(1, -1, 1, 1)).sum(1, keepdim=True)
    spacing = (disparity.max() - disparity.min()) / max(1, disparity.numel() - 1)
    disp = disp + REFINE_BINS * spacing * torch.tanh(residual)
    return 1.0 / disp.clamp(disparity.min(), disparity.max())


def depth_prior_logits(candidates: Tensor, depth: float) -> Tensor:
    """``[D]`` logits ``-disparity / tau`` whose softmax has expected depth ``1 / E[disparity] = depth``.

    ``tau`` is found by bisection (the expected disparity grows monotonically with ``tau``).
    """
    disp = 1.0 / candidates.double()
    target = 1.0 / float(depth)
    if not disp.min() < target < disp.max():
        raise ValueError(
            f"initial_depth {depth} m must lie strictly inside the candidate range "
            f"[{1 / float(disp.max()):.3g}, {1 / float(disp.min()):.3g}] m"
        )
    lo, hi = 1e-6, 1e3
    for _ in range(200):
        tau = (lo * hi) ** 0.5
        mean = float((torch.softmax(-disp / tau, 0) * disp).sum())
        lo, hi = (tau, hi) if mean < target else (lo, tau)
    return (-disp / ((lo * hi) ** 0.5)).to(
        candidates.dtype if candidates.is_floating_point() else torch.float32
    )


class GaussianHeads(nn.Module):
    """Separate 1 x 1 heads from the U-Net output to depth and every Gaussian attribute.

    Args:
        in_channels: channels of the U-Net output.
        num_candidates: ``D``.
        feature_dim: ``C`` of the Gaussian features.
        scale_min, scale_max: bounds of the scale in units of ``0.1 * footprint``.
        footprint, max_stretch: what the scales are relative to (:func:`footprint_frames`);
            ``"pixel"`` is MVSplat's ``depth / f``.
        candidates, initial_depth: with both, the depth head's bias starts at
            :func:`depth_prior_logits` so that the untrained generator places Gaussians at about
            ``initial_depth`` metres instead of the ~2 m that uniform candidate weights give.
    """

    def __init__(
        self,
        in_channels: int,
        num_candidates: int,
        feature_dim: int,
        *,
        scale_min: float,
        scale_max: float,
        footprint: str = "pixel",
        max_stretch: float = 1.0,
        candidates: Tensor | None = None,
        initial_depth: float | None = None,
    ):
        super().__init__()
        self.depth = nn.Conv2d(in_channels, num_candidates, 1)
        self.refine = nn.Conv2d(in_channels, 1, 1)
        self.offset = nn.Conv2d(in_channels, 2, 1)
        self.scale = nn.Conv2d(in_channels, 3, 1)
        self.rotation = nn.Conv2d(in_channels, 4, 1)
        self.opacity = nn.Conv2d(in_channels, 1, 1)
        self.colour = nn.Conv2d(in_channels, 3, 1)
        self.feature = nn.Conv2d(in_channels, feature_dim, 1)
        self.scale_min, self.scale_max = float(scale_min), float(scale_max)
        if footprint not in SCALE_FOOTPRINTS:
            raise ValueError(f"footprint must be one of {SCALE_FOOTPRINTS}, got {footprint!r}")
        self.footprint, self.max_stretch = footprint, float(max_stretch)
        for head in (self.colour, self.refine):  # colours start at the input colour, depth unrefined
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        with torch.no_grad():  # start near the identity rotation
            self.rotation.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))
            if candidates is not None and initial_depth is not None:
                self.depth.bias.copy_(depth_prior_logits(candidates, initial_depth))

    def forward(
        self, hidden: Tensor, colour_in: Tensor, cameras: Cameras, candidates: Tensor, batch: int
    ) -> Gaussians:
        """
        Args:
            hidden: ``[B * N, F, h, w]`` U-Net output at the Gaussian grid.
            colour_in: ``[B * N, 3, h, w]`` the input images at the grid resolution.
            cameras: the rig at the grid resolution, ``[B, N]``.
            candidates: ``[D]`` candidate z-depths.
            batch: ``B``.
        """
        M, _, h, w = hidden.shape
        B, N = batch, M // batch
        depth = expected_depth(self.depth(hidden), self.refine(hidden), candidates)  # [M, 1, h, w]
        offsets = torch.sigmoid(self.offset(hidden)) - 0.5  # at most half a grid pixel
        means = unproject_gaussian_means(
            depth.view(B, N, h, w), rearrange(offsets, "(b n) k h w -> b n h w k", b=B), cameras
        )
        frames, size = footprint_frames(depth.view(B, N, h, w), cameras, self.footprint, self.max_stretch)
        span = self.scale_min + (self.scale_max - self.scale_min) * torch.sigmoid(self.scale(hidden))
        scales = rearrange(span, "(b n) k h w -> b n h w k", b=B) * 0.1 * size  # MVSplat's 0.1
        rotations = quaternion_to_rotation(rearrange(self.rotation(hidden), "(b n) q h w -> b n h w q", b=B))
        cov = gaussian_covariances(frames, rotations, scales)  # [B, N, h, w, 3, 3] ego
        opacity = torch.sigmoid(self.opacity(hidden))
        colours = colour_in + self.colour(hidden)
        feats = self.feature(hidden)

        def flat(t: Tensor) -> Tensor:  # one Gaussian per pixel of every camera: G = N * h * w
            return rearrange(t, "(b n) k h w -> b (n h w) k", b=B)

        return Gaussians(
            means=rearrange(means, "b n h w k -> b (n h w) k"),
            covariances=rearrange(cov, "b n h w i j -> b (n h w) i j"),
            opacities=flat(opacity).squeeze(-1),
            colours=flat(colours),
            features=flat(feats),
            depth=depth.view(B, N, 1, h, w),
            grid_hw=(h, w),
        )
