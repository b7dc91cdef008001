"""Per-class IoU over valid cells (PON's confusion counts) against a brute-force count."""

import math

import numpy as np
import pytest
import torch

from bevkit.eval.metrics import MultiClassIoU

CLASSES = ("drivable_area", "car", "bus")


def test_iou_per_class_equals_counting_cell_by_cell_over_batches():
    g = torch.Generator().manual_seed(0)
    metric = MultiClassIoU(CLASSES)
    tp = fp = fn = np.zeros(3)
    for _ in range(3):
        logits = torch.randn(2, 3, 6, 7, generator=g)
        labels = torch.rand(2, 3, 6, 7, generator=g) > 0.6
        valid = torch.rand(2, 6, 7, generator=g) > 0.25
        metric.update(logits, labels, valid)
        p, y, v = (torch.sigmoid(logits) > 0.5).numpy(), labels.numpy(), valid.numpy()
        counts = np.zeros((3, 3))
        for b in range(2):
            for k in range(3):
                for i in range(6):
                    for j in range(7):
                        if v[b, i, j]:
                            counts[k] += [
                                p[b, k, i, j] and y[b, k, i, j],
                                p[b, k, i, j] and not y[b, k, i, j],
                                (not p[b, k, i, j]) and y[b, k, i, j],
                            ]
        tp, fp, fn = tp + counts[:, 0], fp + counts[:, 1], fn + counts[:, 2]
    got = metric.compute()
    for k, name in enumerate(CLASSES):
        assert got[name] == pytest.approx(tp[k] / (tp[k] + fp[k] + fn[k]), abs=1e-12)
    assert metric.mean() == pytest.approx(float(np.mean(tp / (tp + fp + fn))), abs=1e-12)
    assert metric.mean(["car"]) == pytest.approx(got["car"])


def test_a_class_never_seen_nor_predicted_is_undefined_and_left_out_of_the_mean():
    metric = MultiClassIoU(CLASSES)
    logits = torch.full((1, 3, 2, 2), -5.0)
    logits[0, 0] = 5.0
    labels = torch.zeros(1, 3, 2, 2, dtype=torch.bool)
    labels[0, 0, 0, 0] = True
    metric.update(logits, labels, torch.ones(1, 2, 2, dtype=torch.bool))
    got = metric.compute()
    assert got["drivable_area"] == pytest.approx(0.25) and math.isnan(got["car"]) and math.isnan(got["bus"])
    assert metric.mean() == pytest.approx(0.25)
