"""Render 3D Gaussians with any number of feature channels through pinhole or ortho cameras.

``rasterize_gaussians`` renders one view, ``rasterize_gaussians_batched`` several (the six
surround views of pre-training). Both return a :class:`RenderOutput` with the features,
the accumulated depth (alpha-blended camera z, not divided by alpha: gsplat's "D") and the
alpha ``1 - T``. The rules are gsplat 1.5.3's; see ``docs/rasteriser.md``.
"""

from __future__ import annotations

import functools
import importlib.util
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .cameras import OrthoCamera, PinholeCamera
from .numba_backend import numba_blend_visible, numba_project, numba_usable, require_numba
from .projection import EPS2D, project_gaussians, quat_scale_to_covariance
from .rasterize_torch import DEFAULT_PAIR_BUDGET, rasterize_sorted

__all__ = [
    "RenderOutput",
    "rasterize_gaussians",
    "rasterize_gaussians_batched",
    "select_backend",
    "backend_note",
    "BACKENDS",
]

BACKENDS = ("auto", "torch", "numba", "gsplat")
# A 2D standard deviation this many times the image size covers the whole image almost
# uniformly; it is nearly always a unit mistake in the scales.
_ABSURD_FOOTPRINT = 16.0


@dataclass
class RenderOutput:
    """A render: ``features [(V,) H, W, C]``, ``depth [(V,) H, W]``, ``alpha [(V,) H, W]``."""

    features: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor


def gsplat_available() -> bool:
    """Whether gsplat is installed (looked up without importing it)."""
    return importlib.util.find_spec("gsplat") is not None


def select_backend(backend: str, device: torch.device, dtype: torch.dtype) -> str:
    """Resolve ``"auto"`` from the device, the dtype and the installed packages.

    ``"auto"`` is gsplat for CUDA float32 tensors when gsplat is installed, the compiled
    numba backend for CPU float32 and float64 tensors when numba is installed and works,
    torch otherwise. Asking for a backend where it cannot run is an error, decided before
    any call.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return "torch"
    cpu_float = device.type == "cpu" and dtype in (torch.float32, torch.float64)
    if backend == "numba":
        return require_numba(device, dtype, cpu_float)
    usable = device.type == "cuda" and dtype == torch.float32
    if backend == "auto":
        if usable and gsplat_available():
            return "gsplat"
        return "numba" if cpu_float and numba_usable(dtype) else "torch"
    if device.type != "cuda":
        raise ValueError(
            f"backend='gsplat' needs CUDA tensors (gsplat has no CPU rasteriser), got device "
            f"{device}; use backend='torch' or 'auto' on CPU"
        )
    if dtype != torch.float32:
        raise ValueError(f"backend='gsplat' needs float32 tensors, got {dtype}; use backend='torch'")
    if not gsplat_available():
        raise ValueError(
            "backend='gsplat' needs the gsplat package: pip install 'bevkit[gsplat]' "
            "(gsplat==1.5.3), or use backend='torch'"
        )
    return "gsplat"


def backend_note(backend: str, device: torch.device, dtype: torch.dtype = torch.float32) -> str:
    """The run note of a rasteriser setting: what ``backend`` resolves to on ``device`` and ``dtype``.

    The backends compute the same values to float rounding, so run keys do not hash the choice;
    results record it here, so a reader can still tell which one a run used.
    """
    chosen = select_backend(backend, torch.device(device), dtype)
    dtype_name = str(dtype).removeprefix("torch.")
    return f"{chosen} ({backend!r} on {torch.device(device).type} {dtype_name})"


def _check_finite(name: str, t: torch.Tensor | None) -> None:
    if t is None or not t.is_floating_point():
        return
    # A sum is one fast pass and is non-finite whenever an entry is; only then count exactly
    # (a finite tensor whose sum overflows passes the count).
    if torch.isfinite(t.detach().sum()):
        return
    bad = int((~torch.isfinite(t.detach())).sum())
    if bad:
        raise ValueError(f"{name} has {bad} NaN or inf entries; clean the Gaussians before rendering")


def _check_inputs(
    means, opacities, features, covariances, quats, scales, background, width, height, per_view
):
    lead = means.shape[:1] if per_view else ()
    if means.dim() != len(lead) + 2 or means.shape[-1] != 3:
        raise ValueError(f"means must be {'[V, N, 3]' if per_view else '[N, 3]'}, got {tuple(means.shape)}")
    N = means.shape[-2]
    if (covariances is None) == (quats is None and scales is None):
        raise ValueError(
            "pass either covariances [N, 3, 3] or quats [N, 4] plus scales [N, 3], not both or neither"
        )
    if covariances is None and (quats is None or scales is None):
        raise ValueError("quats and scales go together: pass both [N, 4] and [N, 3]")
    expected = {
        "opacities": (opacities, (N,)),
        "features": (features, (N, None)),
        "covariances": (covariances, (N, 3, 3)),
        "quats": (quats, (N, 4)),
        "scales": (scales, (N, 3)),
    }
    for name, (t, shape) in expected.items():
        if t is None:
            continue
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        full = tuple(lead) + shape
        if t.dim() != len(full) or any(s is not None and s != d for s, d in zip(full, t.shape, strict=True)):
            want = "[" + ", ".join("C" if s is None else str(s) for s in full) + "]"
            raise ValueError(
                f"{name} must be {want} to match means {tuple(means.shape)}, got {tuple(t.shape)}"
            )
        if t.device != means.device:
            raise ValueError(
                f"{name} is on {t.device} but means is on {means.device}; move them to one device"
            )
    for name, t in (
        ("means", means),
        ("opacities", opacities),
        ("features", features),
        ("covariances", covariances),
        ("quats", quats),
        ("scales", scales),
        ("background", background),
    ):
        _check_finite(name, t)
    if opacities.numel():
        lo, hi = torch.aminmax(opacities.detach())
        if lo < 0 or hi > 1:
            raise ValueError(
                f"opacities must lie in [0, 1] (apply a sigmoid first), got range "
                f"[{float(lo):.4g}, {float(hi):.4g}]"
            )
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"width and height must be positive, got {width} x {height}")


def _project_torch(means, opacities, camera, width, height, *, covariances, quats, scales, eps2d, near, far):
    """What the renderer reads of :func:`project_gaussians`: means2d, conics, depths, visible, sigma_max."""
    if covariances is None:
        covariances = quat_scale_to_covariance(quats, scales)
    proj = project_gaussians(
        means, covariances, camera, width, height, opacities=opacities, eps2d=eps2d, near=near, far=far
    )
    with torch.no_grad():
        sigma_max = torch.amax(proj.cov2d.diagonal(dim1=-2, dim2=-1), dim=-1).clamp_min(0).sqrt()
    return proj.means2d, proj.conics, proj.depths, proj.visible, sigma_max


def _render_one(
    means, opacities, features, camera, width, height, shape, background, project, blend
) -> RenderOutput:
    """One view: ``project`` (torch, or numba's fused kernel), then ``blend``, which sorts the visible
    Gaussians front to back and blends them.

    ``shape`` holds ``covariances`` or ``quats`` and ``scales``; ``project`` is called with it and
    the projection settings already bound.
    """
    means2d, conics, depths, visible, sigma_max = project(means, opacities, camera, width, height, **shape)
    # NumPy, not torch: a parallel torch op here leaves a spinning OpenMP thread beside the
    # compiled kernels that follow (docs/rasteriser.md, "What bounds it").
    too_wide = sigma_max.detach().cpu().numpy() > _ABSURD_FOOTPRINT * max(width, height)
    absurd = int(np.count_nonzero(visible.cpu().numpy() & too_wide))
    if absurd:
        warnings.warn(
            f"{absurd} Gaussians have a 2D standard deviation over {_ABSURD_FOOTPRINT:g}x the "
            f"{width}x{height} image; check the scales' units. Each costs up to H*W pairs.",
            stacklevel=4,  # the caller of rasterize_gaussians_batched (via _render_views_cpu)
        )
    # The blend orders the visible Gaussians front to back itself (each backend its own way).
    feats, depth, alpha = blend(means2d, conics, opacities, features, depths, visible, height, width)
    if background is not None:
        feats = feats + (1.0 - alpha)[..., None] * background
    return RenderOutput(features=feats, depth=depth, alpha=alpha)


def rasterize_gaussians(
    means: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    camera: PinholeCamera | OrthoCamera,
    width: int,
    height: int,
    *,
    covariances: torch.Tensor | None = None,
    quats: torch.Tensor | None = None,
    scales: torch.Tensor | None = None,
    background: torch.Tensor | None = None,
    backend: str = "auto",
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = EPS2D,
    pair_budget: int = DEFAULT_PAIR_BUDGET,
) -> RenderOutput:
    """Render Gaussians through one camera.

    Args:
        means: ``[N, 3]`` in the camera's world frame (ego for bevkit).
        opacities: ``[N]`` in ``[0, 1]``.
        features: ``[N, C]``, any number of channels (colour, DINO features, ...).
        camera: a :class:`PinholeCamera` or an :class:`OrthoCamera` (``OrthoCamera.bev``).
        width, height: image size in pixels; for the BEV camera ``grid.n_y`` x ``grid.n_x``.
        covariances: ``[N, 3, 3]`` world-frame covariances, or
        quats: ``[N, 4]`` ``(w, x, y, z)`` and scales ``[N, 3]`` (standard deviations, metres).
        background: ``[C]``, added as ``T * background``.
        backend: ``"auto"``, ``"torch"``, ``"numba"`` or ``"gsplat"`` (see :func:`select_backend`).
        near, far: depth cull planes; eps2d: the 2D blur gsplat adds (0.3 px^2).
        pair_budget: torch backend only; candidate pairs per chunk, which bounds memory.

    Returns:
        :class:`RenderOutput` with ``features [H, W, C]``, ``depth [H, W]``, ``alpha [H, W]``,
        differentiable in means, covariances (or quats and scales), opacities and features.
    """
    out = rasterize_gaussians_batched(
        means,
        opacities,
        features,
        [camera],
        width,
        height,
        covariances=covariances,
        quats=quats,
        scales=scales,
        background=None if background is None else background[None],
        backend=backend,
        near=near,
        far=far,
        eps2d=eps2d,
        pair_budget=pair_budget,
    )
    return RenderOutput(features=out.features[0], depth=out.depth[0], alpha=out.alpha[0])


def rasterize_gaussians_batched(
    means: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    cameras: Sequence[PinholeCamera | OrthoCamera],
    width: int,
    height: int,
    *,
    covariances: torch.Tensor | None = None,
    quats: torch.Tensor | None = None,
    scales: torch.Tensor | None = None,
    background: torch.Tensor | None = None,
    backend: str = "auto",
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = EPS2D,
    pair_budget: int = DEFAULT_PAIR_BUDGET,
) -> RenderOutput:
    """Render Gaussians through ``V`` cameras of one image size.

    The Gaussians are shared by all views (``means [N, 3]`` and the rest without a view
    dim) or given per view (``means [V, N, 3]``, ``opacities [V, N]``, ``features [V, N, C]``,
    ...); when any input has the view dim, the inputs without it are shared by all views.
    ``background`` is ``[C]`` or ``[V, C]``. Returns :class:`RenderOutput` with
    ``features [V, H, W, C]``, ``depth [V, H, W]`` and ``alpha [V, H, W]``.
    """
    cameras = _check_cameras(cameras)
    if not isinstance(means, torch.Tensor):
        raise TypeError(f"means must be a torch.Tensor, got {type(means).__name__}")
    V = len(cameras)
    per_view, (means, opacities, features, covariances, quats, scales) = _share_across_views(
        V,
        means=means,
        opacities=opacities,
        features=features,
        covariances=covariances,
        quats=quats,
        scales=scales,
    )
    width, height = int(width), int(height)
    _check_inputs(means, opacities, features, covariances, quats, scales, background, width, height, per_view)
    background = _background_per_view(background, V, features.shape[-1], means)
    # The same shape and projection settings go to either backend.
    shape = dict(covariances=covariances, quats=quats, scales=scales)
    projection = dict(near=near, far=far, eps2d=eps2d)
    chosen = select_backend(backend, means.device, means.dtype)
    if chosen == "gsplat":
        from .gsplat_backend import rasterize_gsplat

        feats, depth, alpha = rasterize_gsplat(
            means, opacities, features, cameras, width, height, background=background, **shape, **projection
        )
        return RenderOutput(features=feats, depth=depth, alpha=alpha)
    if chosen == "numba":
        project, blend = numba_project, numba_blend_visible
    else:
        project, blend = _project_torch, functools.partial(_torch_blend, pair_budget=pair_budget)
    return _render_views_cpu(
        means,
        opacities,
        features,
        cameras,
        width,
        height,
        per_view=per_view,
        background=background,
        project=project,
        blend=blend,
        **shape,
        **projection,
    )


def _torch_blend(means2d, conics, opacities, features, depths, visible, height, width, *, pair_budget):
    """``(features, depth, alpha)`` images of the ``visible`` Gaussians through :func:`rasterize_sorted`.

    They are sorted front to back by a stable sort of their depths, and depth and alpha are two
    more channels (camera z, and ones). The numba blend reads every input in place through the
    same order and keeps depth and alpha apart
    (:func:`~bevkit.render.rasterize_numba.numba_blend_visible`).
    """
    # Visible Gaussians front to back; index_select is the fast gather on CPU.
    visible = torch.nonzero(visible).squeeze(1)
    idx = torch.index_select(
        visible, 0, torch.sort(torch.index_select(depths.detach(), 0, visible), stable=True)[1]
    )
    stacked = torch.cat([features, depths[:, None], torch.ones_like(depths)[:, None]], dim=1)
    feats, depth, alpha = rasterize_sorted(
        torch.index_select(means2d, 0, idx),
        torch.index_select(conics, 0, idx),
        torch.index_select(opacities, 0, idx),
        torch.index_select(stacked, 0, idx),
        height,
        width,
        splits=(features.shape[1], 1, 1),
        pair_budget=pair_budget,
    )
    return feats, depth[..., 0], alpha[..., 0]


def _background_per_view(background, V: int, C: int, means: torch.Tensor) -> torch.Tensor | None:
    """``background [C]`` or ``[V, C]`` as ``[V, C]`` on the device and in the dtype of ``means``."""
    if background is None:
        return None
    if background.dim() == 1:
        background = background.expand(V, C)
    if background.shape != (V, C):
        raise ValueError(f"background must be [C] or [V, C] = [{V}, {C}], got {tuple(background.shape)}")
    return background.to(device=means.device, dtype=means.dtype)


def _render_views_cpu(
    means,
    opacities,
    features,
    cameras,
    width: int,
    height: int,
    *,
    per_view: bool,
    covariances,
    quats,
    scales,
    background,
    near: float,
    far: float,
    eps2d: float,
    project,
    blend,
) -> RenderOutput:
    """Each view projected by ``project`` and blended by ``blend`` (torch's, or numba's compiled
    kernels, which project from quaternions directly), stacked to ``[V, H, W, ...]``.

    The inputs are checked and, when ``per_view``, all carry the view dim ``[V, N, ...]``.
    """
    if covariances is None and project is _project_torch:  # one covariance for every view
        covariances, quats, scales = quat_scale_to_covariance(quats, scales), None, None
    project = functools.partial(project, eps2d=eps2d, near=near, far=far)
    V = len(cameras)

    def per_camera(t):
        # unbind, not t[v] per view: each t[v]'s gradient is a zero [V, N, ...] tensor with one
        # slice filled (six views of five inputs: 30 of them, 15 ms of a one-thread six-view step).
        if t is None:
            return [None] * V
        return t.unbind(0) if per_view else [t] * V

    views = [per_camera(t) for t in (means, opacities, features, covariances, quats, scales)]
    renders = []
    for v, cam in enumerate(cameras):
        means_v, opacities_v, features_v, covariances_v, quats_v, scales_v = (each[v] for each in views)
        shape = {"covariances": covariances_v, "quats": quats_v, "scales": scales_v}
        renders.append(
            _render_one(
                means_v,
                opacities_v,
                features_v,
                cam.to(device=means.device, dtype=means.dtype),
                width,
                height,
                shape,
                None if background is None else background[v],
                project,
                blend,
            )
        )
    # One view is a view of its render (a stack would copy the [H, W, C] image, and its gradient).
    join = (lambda ts: ts[0].unsqueeze(0)) if len(renders) == 1 else torch.stack
    return RenderOutput(
        features=join([r.features for r in renders]),
        depth=join([r.depth for r in renders]),
        alpha=join([r.alpha for r in renders]),
    )


def _check_cameras(cameras: Sequence[PinholeCamera | OrthoCamera]) -> list[PinholeCamera | OrthoCamera]:
    cameras = list(cameras)
    if not cameras:
        raise ValueError("cameras is empty; pass at least one PinholeCamera or OrthoCamera")
    for i, cam in enumerate(cameras):
        if not isinstance(cam, PinholeCamera | OrthoCamera):
            raise TypeError(
                f"cameras[{i}] must be a PinholeCamera or an OrthoCamera, got {type(cam).__name__}"
            )
    return cameras


# The number of dims of each Gaussian input without a view dim.
_BASE_DIMS = {"means": 2, "opacities": 1, "features": 2, "covariances": 3, "quats": 2, "scales": 2}


def _share_across_views(V: int, **inputs: torch.Tensor | None) -> tuple[bool, list[torch.Tensor | None]]:
    """Whether any input has the view dim and, if so, all of them with it (shared ones expanded), in order."""
    tensors = {name: t for name, t in inputs.items() if isinstance(t, torch.Tensor)}
    per_view = any(t.dim() == _BASE_DIMS[name] + 1 for name, t in tensors.items())
    for name, t in tensors.items():
        if per_view and t.dim() == _BASE_DIMS[name] + 1 and t.shape[0] != V:
            raise ValueError(f"{name} is per view with V={t.shape[0]} but {V} cameras were given")

    def lift(name: str, t: torch.Tensor | None) -> torch.Tensor | None:
        # A tensor without the view dim is shared by every view.
        if t is None or not per_view or t.dim() != _BASE_DIMS[name]:
            return t
        return t.expand(V, *t.shape)

    return per_view, [lift(name, t) for name, t in inputs.items()]
