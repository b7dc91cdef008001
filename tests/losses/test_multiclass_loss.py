"""The multi-class losses of PON's setting against element-by-element formulas."""

import math

import pytest
import torch

from bevkit.data.pon import PON_CLASS_WEIGHTS
from bevkit.losses import multiclass_loss, multilabel_focal_loss, pon_balanced_bce


def _batch(seed=0, K=3):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, K, 4, 5, generator=g, dtype=torch.float64)
    labels = torch.rand(2, K, 4, 5, generator=g) > 0.7
    valid = torch.rand(2, 4, 5, generator=g) > 0.3
    return logits, labels, valid


def test_pon_balanced_bce_equals_its_formula_cell_by_cell():
    logits, labels, valid = _batch()
    weights = [2.0, 5.0, 0.5]
    total = 0.0
    for b, k, i, j in torch.cartesian_prod(*(torch.arange(n) for n in logits.shape)).tolist():
        x, y = float(logits[b, k, i, j]), float(labels[b, k, i, j])
        w = (weights[k] if y else 1.0) * float(valid[b, i, j])
        p = 1.0 / (1.0 + math.exp(-x))
        total += -w * (y * math.log(p) + (1 - y) * math.log(1 - p))
    want = total / logits.numel()  # PON's mean runs over every element, the invalid ones included
    got = pon_balanced_bce(logits, labels, valid, weights)
    assert abs(float(got) - want) < 1e-12


def test_focal_is_each_class_averaged_over_valid_cells_then_over_classes():
    logits, labels, valid = _batch(1)
    per_class = []
    for k in range(3):
        terms = []
        for b, i, j in torch.nonzero(valid).tolist():
            x, y = float(logits[b, k, i, j]), float(labels[b, k, i, j])
            p = 1.0 / (1.0 + math.exp(-x))
            pt = p if y else 1 - p
            terms.append(-((1 - pt) ** 2) * math.log(pt))
        per_class.append(sum(terms) / len(terms))
    got = multilabel_focal_loss(logits, labels, valid)
    assert abs(float(got) - sum(per_class) / 3) < 1e-6


def test_invalid_cells_carry_no_gradient_and_bad_input_is_one_line():
    logits, labels, valid = _batch(2, K=14)
    logits.requires_grad_()
    multiclass_loss(logits, labels, valid, "pon_bce", PON_CLASS_WEIGHTS).backward()
    assert logits.grad[~valid.unsqueeze(1).expand_as(logits)].abs().max() == 0
    with pytest.raises(ValueError, match="needs class_weights"):
        multiclass_loss(logits, labels, valid, "pon_bce")
    with pytest.raises(ValueError, match="rule must be one of"):
        multiclass_loss(logits, labels, valid, "dice")
    with pytest.raises(ValueError, match=r"valid must be \[B, H, W\]"):
        multilabel_focal_loss(logits, labels, valid[:, :2])
    with pytest.raises(ValueError, match="14 classes but 3 class weights"):
        pon_balanced_bce(logits, labels, valid, [1.0, 2.0, 3.0])
