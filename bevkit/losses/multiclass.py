"""Multi-class (multi-label) BEV losses for PON's setting: one sigmoid per class, masked by the
valid cells of the sample (in the image and seen by the lidar).

Two rules, recorded with each run:

- ``pon_bce``: PON's ``balanced_binary_cross_entropy`` (mono-semantic-maps
  ``src/nn/losses.py``): binary cross entropy where a positive cell of class ``c`` weighs
  ``class_weights[c]``, a negative one 1, an invalid one 0, averaged over every element of
  ``[B, K, H, W]`` (invalid ones included in the count, as ``F.binary_cross_entropy_with_logits``
  with ``weight`` does).
- ``focal``: bevkit's BEV loss rule per class: the sigmoid focal loss averaged over the valid
  cells, then over the classes.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torchvision.ops import sigmoid_focal_loss

__all__ = ["MULTICLASS_LOSSES", "multiclass_loss", "pon_balanced_bce", "multilabel_focal_loss"]

MULTICLASS_LOSSES = ("pon_bce", "focal")


def _check(logits: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor) -> None:
    if logits.dim() != 4 or labels.shape != logits.shape:
        raise ValueError(
            f"multi-class loss: logits {tuple(logits.shape)} and labels {tuple(labels.shape)} "
            "must both be [B, K, H, W]"
        )
    if valid.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(
            f"multi-class loss: valid must be [B, H, W] = {(logits.shape[0], *logits.shape[2:])}, "
            f"got {tuple(valid.shape)}"
        )


def pon_balanced_bce(
    logits: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor, class_weights: Sequence[float]
) -> torch.Tensor:
    """PON's balanced BCE: ``logits, labels [B, K, H, W]``, ``valid [B, H, W]``, ``K`` weights."""
    _check(logits, labels, valid)
    w = torch.as_tensor(class_weights, dtype=logits.dtype, device=logits.device)
    if w.shape != (logits.shape[1],):
        raise ValueError(f"pon_balanced_bce: {logits.shape[1]} classes but {w.numel()} class weights")
    weights = (w.view(-1, 1, 1) - 1.0) * labels.to(logits.dtype) + 1.0
    weights = weights * valid.unsqueeze(1).to(logits.dtype)
    return F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype), weights)


def multilabel_focal_loss(
    logits: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor, gamma: float = 2.0, alpha: float = -1.0
) -> torch.Tensor:
    """The sigmoid focal loss of each class averaged over the valid cells, then over the classes."""
    _check(logits, labels, valid)
    per_cell = sigmoid_focal_loss(logits.float(), labels.float(), alpha=alpha, gamma=gamma, reduction="none")
    weight = valid.unsqueeze(1).float()
    per_class = (per_cell * weight).sum(dim=(0, 2, 3)) / weight.sum(dim=(0, 2, 3)).clamp_min(1.0)
    return per_class.mean()


def multiclass_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    valid: torch.Tensor,
    rule: str = "pon_bce",
    class_weights: Sequence[float] | None = None,
    gamma: float = 2.0,
    alpha: float = -1.0,
) -> torch.Tensor:
    """The loss under ``rule`` (:data:`MULTICLASS_LOSSES`); ``pon_bce`` takes ``class_weights``,
    ``focal`` its ``gamma`` and ``alpha``."""
    if rule == "pon_bce":
        if class_weights is None:
            raise ValueError(
                "multiclass_loss: rule 'pon_bce' needs class_weights "
                "(PON's are bevkit.data.pon.PON_CLASS_WEIGHTS)"
            )
        return pon_balanced_bce(logits, labels, valid, class_weights)
    if rule == "focal":
        return multilabel_focal_loss(logits, labels, valid, gamma=gamma, alpha=alpha)
    raise ValueError(f"multiclass_loss: rule must be one of {MULTICLASS_LOSSES}, got {rule!r}")
