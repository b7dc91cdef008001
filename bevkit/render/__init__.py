"""Differentiable Gaussian rasteriser: pinhole and orthographic (BEV) cameras, any channel count.

Imports only :mod:`bevkit.geometry`. The rules are gsplat 1.5.3's; the pure-PyTorch backend
runs on CPU and CUDA, and gsplat is used on CUDA when installed. See ``docs/rasteriser.md``.
"""

from .api import (
    BACKENDS,
    RenderOutput,
    backend_note,
    rasterize_gaussians,
    rasterize_gaussians_batched,
    select_backend,
)
from .cameras import OrthoCamera, PinholeCamera
from .projection import Projection, project_gaussians, quat_scale_to_covariance, quaternion_to_rotation
from .rasterize_torch import rasterize_sorted

__all__ = [
    "BACKENDS",
    "OrthoCamera",
    "PinholeCamera",
    "Projection",
    "RenderOutput",
    "backend_note",
    "project_gaussians",
    "quat_scale_to_covariance",
    "quaternion_to_rotation",
    "rasterize_gaussians",
    "rasterize_gaussians_batched",
    "rasterize_sorted",
    "select_backend",
]
