"""Reconstruction quality: PSNR of re-rendered views, depth AbsRel and delta < 1.25; BEV coverage.

Every reconstruction metric is computed per view (one camera image) and averaged over views, the
usual practice of novel-view synthesis (PSNR) and monocular depth (AbsRel, delta) evaluation. The
BEV coverage (:func:`bev_coverage_counts`) is pooled over the cells of a split instead: the share of
all target cells that the top-down splat covers.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "psnr",
    "depth_abs_rel",
    "depth_rel_bias",
    "depth_delta_accuracy",
    "bev_coverage_counts",
    "ReconstructionMeter",
]


def psnr(rendered: Tensor, target: Tensor, max_value: float = 1.0) -> Tensor:
    """``[V]`` PSNR in dB of each view: ``10 log10(max^2 / MSE)``; ``rendered``, ``target``: ``[V, C, h, w]``.

    The rendered colour is clamped to ``[0, max_value]`` first, as an image would be.
    """
    if rendered.shape != target.shape or rendered.dim() != 4:
        raise ValueError(
            f"psnr: need two [V, C, h, w] tensors of one shape, got {tuple(rendered.shape)} and "
            f"{tuple(target.shape)}"
        )
    mse = (rendered.clamp(0.0, max_value) - target).square().flatten(1).mean(1)
    return 10.0 * torch.log10(max_value**2 / mse.clamp_min(1e-12))


def _valid_pairs(pred: Tensor, ref: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    if not (pred.shape == ref.shape == valid.shape) or pred.dim() != 4:
        raise ValueError(
            f"depth metrics: pred, ref and valid must be [V, 1, h, w] of one shape, got "
            f"{tuple(pred.shape)}, {tuple(ref.shape)}, {tuple(valid.shape)}"
        )
    w = (valid.bool() & (ref > 0)).to(pred.dtype)
    return w, w.flatten(1).sum(1)


def _view_means(values: Tensor, w: Tensor, count: Tensor) -> Tensor:
    """``[V]`` the mean of ``values [V, 1, h, w]`` over each view's weighted pixels; NaN where none."""
    out = (values * w).flatten(1).sum(1) / count.clamp_min(1.0)
    return torch.where(count > 0, out, torch.full_like(out, float("nan")))


def depth_abs_rel(pred: Tensor, ref: Tensor, valid: Tensor) -> Tensor:
    """``[V]`` mean ``|D_hat - D_ref| / D_ref`` over each view's valid pixels (NaN for a view without any)."""
    w, count = _valid_pairs(pred, ref, valid)
    return _view_means((pred - ref).abs() / ref.clamp_min(1e-6), w, count)


def depth_rel_bias(pred: Tensor, ref: Tensor, valid: Tensor) -> Tensor:
    """``[V]`` mean signed ``(D_hat - D_ref) / D_ref`` over each view's valid pixels: above 0 = too far
    (NaN for a view without any)."""
    w, count = _valid_pairs(pred, ref, valid)
    return _view_means((pred - ref) / ref.clamp_min(1e-6), w, count)


def depth_delta_accuracy(pred: Tensor, ref: Tensor, valid: Tensor, threshold: float = 1.25) -> Tensor:
    """``[V]`` share of valid pixels with ``max(D_hat / D_ref, D_ref / D_hat) < threshold`` (NaN if none)."""
    w, count = _valid_pairs(pred, ref, valid)
    p = pred.clamp_min(1e-6)
    r = ref.clamp_min(1e-6)
    return _view_means((torch.maximum(p / r, r / p) < threshold).to(pred.dtype), w, count)


def bev_coverage_counts(
    alpha: Tensor, target: Tensor, valid: Tensor | None = None, threshold: float = 0.5
) -> tuple[Tensor, Tensor]:
    """How many target cells of each sample the top-down splat covers, and how many there are.

    A cell is covered when its accumulated alpha ``1 - T`` exceeds ``threshold``; a target cell is
    one with ``target > 0.5`` where ``valid`` (all cells without it).

    Args:
        alpha: ``[B, X, Y]`` (bev) accumulated alpha of the BEV splat.
        target: ``[B, X, Y]`` (bev) a task's segmentation target (``TaskTargets.seg[:, 0]``).
        valid: ``[B, X, Y]`` bool, the cells that count (``TaskTargets.valid[:, 0]``), or None.

    Returns:
        ``covered [B]``, ``total [B]`` (float counts); the coverage of a split is
        ``sum(covered) / sum(total)``.
    """
    if alpha.shape != target.shape or alpha.dim() != 3 or (valid is not None and valid.shape != alpha.shape):
        got = None if valid is None else tuple(valid.shape)
        raise ValueError(
            f"bev_coverage_counts: alpha, target (and valid) must be [B, X, Y] of one shape, got "
            f"{tuple(alpha.shape)}, {tuple(target.shape)}, {got}"
        )
    cells = target > 0.5
    if valid is not None:
        cells = cells & valid.bool()
    covered = (cells & (alpha > threshold)).flatten(1).sum(1)
    return covered.to(alpha.dtype), cells.flatten(1).sum(1).to(alpha.dtype)


class ReconstructionMeter:
    """Accumulates per-view PSNR, AbsRel and delta < 1.25 over a split; :meth:`compute` averages them.

    The rendered depth is what pre-training fits; the Gaussians' own depths (:meth:`update_gaussian_depth`)
    are what the BEV splat uses, and can be worse: a Gaussian hidden behind another in every view gets
    little gradient from the rendered depth, yet the top-down splat sees it.
    """

    KEYS = ("psnr", "abs_rel", "delta1", "gaussian_abs_rel", "gaussian_bias")

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._sums = dict.fromkeys(self.KEYS, 0.0)
        self._counts = dict.fromkeys(self.KEYS, 0)

    @torch.no_grad()
    def update(
        self,
        rendered: Tensor,
        target: Tensor,
        depth: Tensor | None = None,
        ref: Tensor | None = None,
        valid: Tensor | None = None,
    ) -> None:
        """``rendered``, ``target``: ``[V, 3, h, w]``; ``depth``, ``ref``, ``valid``: ``[V, 1, h, w]``."""
        self._add("psnr", psnr(rendered.float(), target.float()))
        if ref is not None:
            self._add("abs_rel", depth_abs_rel(depth.float(), ref.float(), valid))
            self._add("delta1", depth_delta_accuracy(depth.float(), ref.float(), valid))

    @torch.no_grad()
    def update_gaussian_depth(self, depth: Tensor, ref: Tensor, valid: Tensor) -> None:
        """``[V, 1, h, w]`` the Gaussians' z-depths on their grid, the reference depth of the image
        pixel under each grid centre, and where there is one."""
        self._add("gaussian_abs_rel", depth_abs_rel(depth.float(), ref.float(), valid))
        self._add("gaussian_bias", depth_rel_bias(depth.float(), ref.float(), valid))

    def _add(self, key: str, values: Tensor) -> None:
        values = values[~torch.isnan(values)]
        self._sums[key] += float(values.sum())
        self._counts[key] += int(values.numel())

    def compute(self) -> dict[str, float]:
        """``{"psnr", "abs_rel", "delta1", "gaussian_abs_rel", "gaussian_bias", "views"}``; a metric
        without any view is NaN."""
        out = {k: (self._sums[k] / self._counts[k] if self._counts[k] else math.nan) for k in self._sums}
        out["views"] = float(self._counts["psnr"])
        return out
