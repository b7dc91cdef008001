"""Choosing the compiled CPU backend (numba): is it installed, does it work here, and the fallback.

numba is imported only when a render first considers it (``import numba`` costs about half a
second). "auto" runs a one-pixel render and the fused projection of one Gaussian, forward and
backward, once per dtype; any failure (a broken numba or LLVM) or a missing install is one
warning line, and the process renders with torch from then on. Asking for ``backend="numba"``
where it cannot run is a one-line ``ValueError``.
"""

from __future__ import annotations

import importlib.util

import torch

from .numba_runtime import KernelProbe

__all__ = [
    "numba_available",
    "numba_blend",
    "numba_blend_visible",
    "numba_project",
    "numba_usable",
    "require_numba",
]


def _probe_kernels(dtype: torch.dtype) -> None:
    """A one-pixel blend (the renderer's, with its depth order) and the fused projection of one
    Gaussian, forward and backward."""
    from .rasterize_numba import numba_blend_visible

    means2d = torch.full((1, 2), 0.5, dtype=dtype, requires_grad=True)
    conics = torch.tensor([[1.0, 0.0, 1.0]], dtype=dtype)
    opac, depths = torch.full((1,), 0.5, dtype=dtype), torch.ones(1, dtype=dtype)
    visible = torch.ones(1, dtype=torch.bool)
    images = numba_blend_visible(means2d, conics, opac, torch.ones(1, 1, dtype=dtype), depths, visible, 1, 1)
    sum(image.sum() for image in images).backward()
    means = torch.zeros(1, 3, dtype=dtype, requires_grad=True)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=dtype)
    _warm_up_projection(means, quats, torch.ones(1, 3, dtype=dtype)).backward()


PROBE = KernelProbe("bevkit.render: the compiled numba backend", "the torch backend", _probe_kernels)


def numba_available() -> bool:
    """Whether the compiled CPU backend can run: numba installed and not found broken in this process."""
    return PROBE.broken is None and importlib.util.find_spec("numba") is not None


def _warm_up_projection(means, quats, scales) -> torch.Tensor:
    """The summed outputs of the fused projection of one Gaussian 2 m in front of a pinhole camera."""
    from .cameras import PinholeCamera
    from .project_numba import numba_project

    cam = PinholeCamera(torch.eye(3, dtype=means.dtype), torch.eye(4, dtype=means.dtype))
    means2d, conics, depths, _, _ = numba_project(
        means + torch.tensor([0.0, 0.0, 2.0], dtype=means.dtype), torch.ones(1, dtype=means.dtype), cam, 1, 1,
        quats=quats, scales=scales, eps2d=0.3, near=0.01, far=1e10,
    )  # fmt: skip
    return means2d.sum() + conics.sum() + depths.sum()


def numba_usable(dtype: torch.dtype) -> bool:
    """For "auto" on CPU: numba installed and working; a missing install is one warning line per process."""
    if PROBE.broken is None and importlib.util.find_spec("numba") is None:
        PROBE.mark_broken(
            "numba is not installed",
            "bevkit.render: numba is not installed, so CPU renders use the slower torch backend; "
            "pip install numba to get the compiled one",
            stacklevel=4,  # the caller of rasterize_gaussians_batched, as the failure line below
        )
    return numba_available() and PROBE.ready(dtype, stacklevel=4)


def require_numba(device: torch.device, dtype: torch.dtype, cpu_float: bool) -> str:
    if not cpu_float:
        raise ValueError(
            f"backend='numba' runs on CPU float32 or float64 tensors, got {device} {dtype}; "
            "use backend='auto'"
        )
    if importlib.util.find_spec("numba") is None:
        raise ValueError("backend='numba' needs the numba package: pip install numba, or use backend='torch'")
    if not PROBE.ready(dtype, stacklevel=4):
        raise ValueError(f"backend='numba' failed in this process ({PROBE.broken}); use backend='torch'")
    return "numba"


def numba_blend(*args, **kwargs):
    """:func:`bevkit.render.rasterize_numba.numba_blend`, imported on first use (numba loads slowly)."""
    from .rasterize_numba import numba_blend as blend

    return blend(*args, **kwargs)


def numba_blend_visible(*args, **kwargs):
    """:func:`bevkit.render.rasterize_numba.numba_blend_visible`, imported on first use."""
    from .rasterize_numba import numba_blend_visible as blend

    return blend(*args, **kwargs)


def numba_project(*args, **kwargs):
    """:func:`bevkit.render.project_numba.numba_project`, imported on first use."""
    from .project_numba import numba_project as project

    return project(*args, **kwargs)
