"""Reconstruction losses of Gaussian-generator pre-training (Splat2BEV, eq. 1-7).

``L_total = L_render + 0.2 L_depth_L1 + 0.8 L_depth_SILog + 0.1 L_feat``, every term a mean over
the ``k`` rendered views:

* ``L_render``: mean squared error of rendered against input colour;
* ``L_depth_L1``: mean absolute error of the rendered depth (alpha-blended z, not divided by
  alpha) against the reference depth, over the valid pixels of each view;
* ``L_depth_SILog``: ``mean(d^2) - mean(d)^2`` over the valid pixels of each view, with
  ``d = log D_hat - log D_ref``: the paper's form (Eigen's with lambda = 1), no square root;
* ``L_feat``: ``1 - cos`` of the rendered feature against the teacher feature, per pixel.

Not the paper's, off by default: ``gaussian_depth_loss`` applies the two depth terms to the
predicted depth map itself (each Gaussian's own z, on the Gaussian grid) besides the rendered one.

A view without valid reference pixels contributes nothing to the depth terms (and the depth
terms are 0 when no view has any).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "ReconstructionLossWeights",
    "render_loss",
    "depth_l1_loss",
    "silog_loss",
    "feature_cosine_loss",
    "reconstruction_losses",
    "gaussian_depth_loss",
]


@dataclass(frozen=True)
class ReconstructionLossWeights:
    """The weights of the four terms (the paper's 1, 0.2, 0.8, 0.1), and of the per-Gaussian depth
    term (not the paper's: 0)."""

    render: float = 1.0
    depth_l1: float = 0.2
    depth_silog: float = 0.8
    feat: float = 0.1
    gaussian_depth: float = 0.0


def _check(name: str, pred: Tensor, ref: Tensor) -> None:
    if pred.dim() != 4 or pred.shape != ref.shape:
        raise ValueError(
            f"{name}: prediction and reference must both be [V, C, h, w] of one shape, got "
            f"{tuple(pred.shape)} and {tuple(ref.shape)}"
        )


def render_loss(rendered: Tensor, target: Tensor) -> Tensor:
    """MSE over views, pixels and channels. ``rendered``, ``target``: ``[V, 3, h, w]``."""
    _check("render_loss", rendered, target)
    return F.mse_loss(rendered, target)


def _per_view_valid(valid: Tensor, like: Tensor) -> Tensor:
    if valid.shape != like.shape:
        raise ValueError(
            f"depth losses: valid mask {tuple(valid.shape)} does not match depth {tuple(like.shape)}"
        )
    return valid.to(like.dtype)


def depth_l1_loss(rendered: Tensor, reference: Tensor, valid: Tensor) -> Tensor:
    """Mean over views (with valid pixels) of the mean |D_hat - D_ref| over valid pixels. ``[V, 1, h, w]``."""
    _check("depth_l1_loss", rendered, reference)
    w = _per_view_valid(valid, rendered)
    count = w.sum(dim=(1, 2, 3))
    err = ((rendered - reference).abs() * w).sum(dim=(1, 2, 3)) / count.clamp_min(1.0)
    has = count > 0
    return err[has].mean() if has.any() else rendered.sum() * 0.0


def silog_loss(rendered: Tensor, reference: Tensor, valid: Tensor, eps: float = 1e-3) -> Tensor:
    """Mean over views of ``mean(d^2) - mean(d)^2`` on valid pixels, ``d = log max(D_hat, eps) - log D_ref``.

    ``rendered``, ``reference``, ``valid``: ``[V, 1, h, w]``; the reference must be positive where valid.
    """
    _check("silog_loss", rendered, reference)
    w = _per_view_valid(valid, rendered)
    d = (torch.log(rendered.clamp_min(eps)) - torch.log(reference.clamp_min(eps))) * w
    count = w.sum(dim=(1, 2, 3))
    n = count.clamp_min(1.0)
    per_view = (d.square().sum(dim=(1, 2, 3)) / n) - (d.sum(dim=(1, 2, 3)) / n).square()
    has = count > 0
    return per_view[has].mean() if has.any() else rendered.sum() * 0.0


def feature_cosine_loss(rendered: Tensor, teacher: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean over views of the mean ``1 - cos(F_hat, F_teacher)`` over pixels (those in ``mask``, if given).

    ``rendered``, ``teacher``: ``[V, C, h, w]``; ``mask``: ``[V, 1, h, w]``.
    """
    _check("feature_cosine_loss", rendered, teacher)
    one_minus_cos = 1.0 - F.cosine_similarity(rendered, teacher, dim=1, eps=1e-6).unsqueeze(1)
    if mask is None:
        return one_minus_cos.mean()
    w = _per_view_valid(mask, one_minus_cos)
    count = w.sum(dim=(1, 2, 3))
    per_view = (one_minus_cos * w).sum(dim=(1, 2, 3)) / count.clamp_min(1.0)
    has = count > 0
    return per_view[has].mean() if has.any() else rendered.sum() * 0.0


def reconstruction_losses(
    rendered_colour: Tensor,
    target_colour: Tensor,
    rendered_depth: Tensor | None = None,
    reference_depth: Tensor | None = None,
    depth_valid: Tensor | None = None,
    rendered_features: Tensor | None = None,
    teacher_features: Tensor | None = None,
    weights: ReconstructionLossWeights = ReconstructionLossWeights(),
) -> dict[str, Tensor]:
    """The weighted terms of ``L_total`` that the inputs allow.

    Returns:
        ``{"render": w * L_render, "depth_l1": ..., "depth_silog": ..., "feat": ...}``: the depth
        terms only when a reference depth is given, ``feat`` only when teacher features are.
        Terms of weight 0 are left out.
    """
    out = {}
    if weights.render:
        out["render"] = weights.render * render_loss(rendered_colour, target_colour)
    if reference_depth is not None:
        if rendered_depth is None or depth_valid is None:
            raise ValueError(
                "reconstruction_losses: a reference depth needs rendered_depth and depth_valid too"
            )
        if weights.depth_l1:
            out["depth_l1"] = weights.depth_l1 * depth_l1_loss(rendered_depth, reference_depth, depth_valid)
        if weights.depth_silog:
            out["depth_silog"] = weights.depth_silog * silog_loss(
                rendered_depth, reference_depth, depth_valid
            )
    if teacher_features is not None and weights.feat:
        if rendered_features is None:
            raise ValueError("reconstruction_losses: teacher features need rendered_features too")
        out["feat"] = weights.feat * feature_cosine_loss(rendered_features, teacher_features)
    return out


def gaussian_depth_loss(
    depth: Tensor, reference: Tensor, valid: Tensor, weights: ReconstructionLossWeights
) -> Tensor:
    """``gaussian_depth * (depth_l1 * L1 + depth_silog * SILog)`` of the Gaussians' own depth map.

    The rendered depth blends every Gaussian along a ray, so a Gaussian hidden behind a nearer one
    costs the paper's depth terms nothing; this term holds each one to the reference depth of its
    own pixel (``docs/splat2bev.md``, "The Gaussians' own depth").

    Args:
        depth: ``[V, 1, h, w]`` each Gaussian's z-depth on the Gaussian grid.
        reference, valid: ``[V, 1, h, w]`` the reference depth at each grid pixel and its validity.
    """
    l1 = depth_l1_loss(depth, reference, valid)
    silog = silog_loss(depth, reference, valid)
    return weights.gaussian_depth * (weights.depth_l1 * l1 + weights.depth_silog * silog)
