"""The gsplat backend: ``gsplat.rasterization`` on CUDA tensors (optional extra ``bevkit[gsplat]``).

gsplat is imported inside the function, never at module load: its CUDA entry points
build their kernels on first call and cannot run on CPU. ``api.select_backend`` decides
from the device and the installed packages whether this path is taken.
"""

from __future__ import annotations

import torch

from .cameras import OrthoCamera, PinholeCamera

__all__ = ["rasterize_gsplat"]


def rasterize_gsplat(
    means: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    cameras: list[PinholeCamera | OrthoCamera],
    width: int,
    height: int,
    *,
    covariances: torch.Tensor | None,
    quats: torch.Tensor | None,
    scales: torch.Tensor | None,
    background: torch.Tensor | None,
    near: float,
    far: float,
    eps2d: float,
):
    """Render through gsplat; Gaussians shared by all views or given per view.

    Every per-Gaussian tensor is either shared by all views or per view, all alike
    (``rasterize_gaussians_batched`` expands a mix to per view before calling).

    Args:
        means: ``[N, 3]`` (shared) or ``[V, N, 3]`` (per view), CUDA float32.
        opacities: ``[(V,) N]``; features ``[(V,) N, C]``.
        cameras: ``V`` cameras of one model.
        covariances ``[(V,) N, 3, 3]``, or quats ``[(V,) N, 4]`` and scales ``[(V,) N, 3]``.
        background: ``[V, C]`` or None.

    Returns:
        ``features [V, H, W, C]``, ``depth [V, H, W]`` (gsplat's accumulated "D") and
        ``alpha [V, H, W]``.
    """
    from gsplat import rasterization

    models = {cam.model for cam in cameras}
    if len(models) != 1:
        raise ValueError(f"the gsplat backend renders one camera model per call, got {sorted(models)}")
    device = means.device
    viewmats = torch.stack([cam.world_to_cam.to(device=device, dtype=torch.float32) for cam in cameras])
    Ks = torch.stack([cam.intrinsics.to(device=device, dtype=torch.float32) for cam in cameras])
    per_view = means.dim() == 3
    C = features.shape[-1]
    if per_view:
        # gsplat's leading batch dims pair each view's Gaussians with its own camera.
        viewmats, Ks = viewmats[:, None], Ks[:, None]
    bg = None
    if background is not None:
        bg = background[:, None] if per_view else background
    colors, alphas, _ = rasterization(
        means,
        quats,
        scales,
        opacities,
        features,
        viewmats,
        Ks,
        width,
        height,
        near_plane=near,
        far_plane=far,
        eps2d=eps2d,
        backgrounds=bg,
        render_mode="RGB+D",
        camera_model=next(iter(models)),
        covars=covariances,
    )
    if per_view:
        colors, alphas = colors[:, 0], alphas[:, 0]
    return colors[..., :C], colors[..., C], alphas[..., 0]
