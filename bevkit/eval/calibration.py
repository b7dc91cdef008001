"""How well a BEV head's probabilities match how often its cells are positive: reliability bins.

IoU at the fixed 0.5 threshold counts a cell only where its probability reaches 0.5: a head
whose vehicle cells all get 0.4 scores 0 however well it places them. Whether that is a
miscalibrated head or one that does not yet separate the cells, these bins say: over every
valid cell of a split, per task, the cells whose ``sigmoid(logit)`` falls in each of ``bins``
equal probability bins, how many of them are positive, and the sum of their probabilities.
From those follow a reliability curve (the positive rate against the mean probability per bin,
the diagonal being calibrated), the expected calibration error

    ECE = sum over bins of (cells in the bin / all cells) * |positive rate - mean probability|,

and the share of the positive cells predicted above each bin edge (above 0.5: the recall at the
headline threshold).

The bins also bound what a threshold can do. :func:`edge_iou` is the IoU of thresholding at
each bin edge (at 0.3, 0.35, ..., 0.6 the IoU the result's counts give). :func:`recalibrated_best_iou`
is the best IoU of a head that ranks cells as this one does but says, for each bin, its positive
rate: a calibrated head. For calibrated probabilities the IoU-optimal threshold is half the best
F1 (Lipton, Elkan and Naryanaswamy, 2014, for F1; IoU = F1 / (2 - F1) rises with F1 on the same
predictions, so the same threshold is best for both): well below 0.5 for any head whose best
IoU is under 1/3, so a best threshold under 0.5 alone says nothing of miscalibration.

torchmetrics' ``BinaryCalibrationError`` keeps every prediction (40 000 cells a sample here) and
returns the ECE alone; these float64 bin sums are a few hundred numbers, summed across processes
like :class:`~bevkit.eval.metrics.BEVIoU`'s counts, and keep the curve.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torchmetrics import Metric

from bevkit.data.batch import TaskTargets

from .metrics import seg_inputs

__all__ = ["BEVCalibration", "calibration_summary", "edge_iou", "pool_calibration", "recalibrated_best_iou"]


class BEVCalibration(Metric):
    """Reliability bins per task over a split, as a :class:`torchmetrics.Metric`.

    States are float64 ``[T, bins]`` (tasks x probability bins): ``cells``, ``positives`` and
    ``prob_sum``, summed across processes. Bin ``b`` holds probabilities in ``[b/bins,
    (b+1)/bins)``, the last also 1.0. Validity follows :meth:`~bevkit.eval.metrics.BEVIoU.update`.

    Args:
        tasks: task names.
        bins: equal-width probability bins (20: edges every 0.05, so 0.5 is one).
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, tasks: Sequence[str], bins: int = 20, **kwargs):
        super().__init__(**kwargs)
        if isinstance(tasks, str) or not tasks:
            raise ValueError(f"BEVCalibration needs a non-empty list of task names, got {tasks!r}")
        if int(bins) < 2:
            raise ValueError(f"BEVCalibration needs at least 2 bins, got {bins}")
        self.tasks, self.bins = tuple(tasks), int(bins)
        for name in ("cells", "positives", "prob_sum"):
            zeros = torch.zeros((len(self.tasks), self.bins), dtype=torch.float64)
            self.add_state(name, zeros, dist_reduce_fx="sum", persistent=True)

    def update(
        self,
        preds: Mapping[str, Mapping[str, torch.Tensor]],
        targets: Mapping[str, TaskTargets],
        min_visibility: int | None = None,
    ) -> None:
        """Accumulate one batch: ``preds[task]["seg"]`` ``[B, 1, X, Y]`` logits (bev), as in BEVIoU."""
        for index, task in enumerate(self.tasks):
            logits, target, valid = seg_inputs(task, preds, targets, min_visibility, "BEVCalibration.update")
            probs = torch.sigmoid(logits.float())[valid].double()
            positive = (target.seg > 0.5)[valid].double()
            which = (probs * self.bins).long().clamp_(0, self.bins - 1)
            self.cells[index] += torch.bincount(which, minlength=self.bins).to(self.cells)
            self.positives[index] += torch.bincount(which, positive, minlength=self.bins).to(self.cells)
            self.prob_sum[index] += torch.bincount(which, probs, minlength=self.bins).to(self.cells)

    def compute(self) -> dict[str, dict]:
        """``{task: calibration_summary(...)}`` over every rank."""
        cells, positives, prob_sum = (s.cpu() for s in (self.cells, self.positives, self.prob_sum))
        return {
            task: calibration_summary(cells[i].tolist(), positives[i].tolist(), prob_sum[i].tolist())
            for i, task in enumerate(self.tasks)
        }


def calibration_summary(cells: list[float], positives: list[float], prob_sum: list[float]) -> dict:
    """The bins and what follows from them, JSON-ready.

    Returns ``{"bins", "cells", "positives", "prob_sum"}`` (the sums, as integers where counts),
    ``"ece"``, ``"mean_prob"`` and ``"positive_rate"`` over all cells, and
    ``"positives_above"``: for each inner bin edge ``e`` (0.05, ..., 0.95), the share of the
    positive cells predicted at or above ``e``; NaN where there are no cells or no positives.
    """
    bins = len(cells)
    total, total_pos = sum(cells), sum(positives)
    ece = (
        sum(abs(p - s) for n, p, s in zip(cells, positives, prob_sum, strict=True) if n) / total
        if total
        else math.nan
    )
    above, running = {}, total_pos
    for b in range(1, bins):
        running -= positives[b - 1]
        above[f"{b / bins:g}"] = running / total_pos if total_pos else math.nan
    return {
        "bins": bins,
        "cells": [int(n) for n in cells],
        "positives": [int(p) for p in positives],
        "prob_sum": [float(s) for s in prob_sum],
        "ece": ece,
        "mean_prob": sum(prob_sum) / total if total else math.nan,
        "positive_rate": total_pos / total if total else math.nan,
        "positives_above": above,
    }


def pool_calibration(entries: list[dict]) -> dict:
    """One summary from several (say, one per seed): their bin sums added."""
    if not entries or len({e["bins"] for e in entries}) != 1:
        raise ValueError(
            f"pool_calibration needs entries of one bin count, got {[e.get('bins') for e in entries]}"
        )
    sums = [
        [sum(e[key][b] for e in entries) for b in range(entries[0]["bins"])]
        for key in ("cells", "positives", "prob_sum")
    ]
    return calibration_summary(*sums)


def edge_iou(summary: dict) -> dict[str, float]:
    """``{edge: IoU}`` of predicting positive every cell at or above each inner bin edge."""
    bins, total_pos = summary["bins"], sum(summary["positives"])
    out = {}
    for b in range(1, bins):
        tp, predicted = sum(summary["positives"][b:]), sum(summary["cells"][b:])
        union = predicted + total_pos - tp
        out[f"{b / bins:g}"] = tp / union if union else math.nan
    return out


def recalibrated_best_iou(summary: dict) -> dict:
    """The best IoU of the bins taken in order of their positive rate, as a calibrated head would
    threshold them: ``{"iou", "f1", "rate"}``, ``rate`` the lowest positive rate it keeps (the
    calibrated threshold; about ``f1 / 2``). NaN values where there are no positives."""
    total_pos = sum(summary["positives"])
    filled = [(p / n, n, p) for n, p in zip(summary["cells"], summary["positives"], strict=True) if n]
    best = {"iou": math.nan, "f1": math.nan, "rate": math.nan}
    tp = predicted = 0.0
    for rate, n, p in sorted(filled, reverse=True):
        tp, predicted = tp + p, predicted + n
        iou = tp / (predicted + total_pos - tp) if total_pos else math.nan
        if not math.isnan(iou) and (math.isnan(best["iou"]) or iou > best["iou"]):
            best = {"iou": iou, "f1": 2 * tp / (predicted + total_pos), "rate": rate}
    return best
