"""The stateful BEV IoU: TP, FP and FN per task and threshold, accumulated over a whole split.

IoU is ``TP / (TP + FP + FN)`` over every valid cell of the split (not a mean over samples),
with a cell predicted positive where ``sigmoid(logit) > threshold``. IoU at 0.5 is the
headline; 0.4 and the best over the thresholds are extra, labelled columns (the best is
chosen on the data it is reported on, so it is optimistic).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from contextlib import contextmanager

import torch
from torchmetrics import Metric

from bevkit.data.batch import TaskTargets

__all__ = ["BEVIoU", "MultiClassIoU", "seg_inputs", "visibility_valid_mask", "threshold_key"]


def threshold_key(threshold: float) -> str:
    """The column name of a threshold: ``0.5 -> "iou@0.5"``."""
    return f"iou@{threshold:g}"


def visibility_valid_mask(visibility: torch.Tensor, min_visibility: int) -> torch.Tensor:
    """Cells that count under ``min_visibility``: ``[B, X, Y]`` uint8 tokens -> ``[B, 1, X, Y]`` bool.

    Cells of an object whose nuScenes visibility token is in ``1 .. min_visibility - 1`` are
    ignored (neither positive nor negative); empty cells (token 0) and visible objects count.
    """
    if not 1 <= int(min_visibility) <= 4:
        raise ValueError(f"min_visibility must be 1..4 (nuScenes visibility tokens), got {min_visibility}")
    tokens = visibility.long()
    ignored = (tokens >= 1) & (tokens < int(min_visibility))
    return (~ignored).unsqueeze(1)


def seg_inputs(task: str, preds, targets, min_visibility, caller: str = "BEVIoU.update"):
    """``(logits, target, valid)`` of one task for a metric's ``update``: the ``[B, 1, X, Y]`` seg
    logits, its :class:`TaskTargets`, and the cells that count (``TaskTargets.valid``, or the
    validity under ``min_visibility``). One-line errors name ``caller``."""
    if task not in preds or "seg" not in preds[task]:
        raise KeyError(f"{caller}: preds has no {task!r} 'seg' logits (tasks given: {sorted(preds)})")
    if task not in targets:
        raise KeyError(f"{caller}: targets has no {task!r} (tasks given: {sorted(targets)})")
    logits, target = preds[task]["seg"], targets[task]
    if logits.shape != target.seg.shape:
        raise ValueError(
            f"{caller}: {task!r} seg logits {tuple(logits.shape)} vs target "
            f"{tuple(target.seg.shape)}; both must be [B, 1, X, Y] on the same grid"
        )
    if min_visibility is None:
        valid = target.valid.bool()
    else:
        valid = visibility_valid_mask(target.visibility, min_visibility)
    if valid.shape != logits.shape:
        raise ValueError(
            f"{caller}: {task!r} validity mask {tuple(valid.shape)} does not match "
            f"the logits {tuple(logits.shape)}"
        )
    return logits, target, valid


class BEVIoU(Metric):
    """BEV IoU as a :class:`torchmetrics.Metric`: ``update`` / ``compute`` / ``reset``, synced under DDP.

    States are float64 ``tp``, ``fp``, ``fn`` tensors of shape ``[T, K]`` (tasks x thresholds),
    summed across processes (``dist_reduce_fx="sum"``); they move with ``.to(device)`` and
    round-trip through ``state_dict``. Counts in float64 are exact up to 2**53 cells, far beyond
    any split.

    Under ``torch.distributed``, :meth:`compute`, :meth:`counts` and :meth:`iou` sum the states of
    every rank of ``process_group`` (default: the world) and leave the local states as they were,
    so every rank must call them. ``sync()`` / ``unsync()`` are torchmetrics' own.

    Args:
        tasks: task names, e.g. ``("vehicle",)``.
        thresholds: probability thresholds in (0, 1), kept sorted ascending; 0.5 is the headline.
        **kwargs: :class:`torchmetrics.Metric` options, e.g. ``process_group``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, tasks: Sequence[str], thresholds: Sequence[float] = (0.4, 0.5), **kwargs):
        super().__init__(**kwargs)
        if isinstance(tasks, str) or not tasks:
            raise ValueError(f"BEVIoU needs a non-empty list of task names, got {tasks!r}")
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"BEVIoU got duplicate task names: {list(tasks)}")
        thresholds = tuple(sorted(float(t) for t in thresholds))
        if not thresholds or any(not 0.0 < t < 1.0 for t in thresholds):
            raise ValueError(f"BEVIoU thresholds must be probabilities in (0, 1), got {thresholds}")
        if len(set(thresholds)) != len(thresholds):
            raise ValueError(f"BEVIoU got duplicate thresholds: {thresholds}")
        self.tasks = tuple(tasks)
        self.thresholds = thresholds
        shape = (len(self.tasks), len(self.thresholds))
        for name in ("tp", "fp", "fn"):
            self.add_state(
                name, torch.zeros(shape, dtype=torch.float64), dist_reduce_fx="sum", persistent=True
            )

    def update(
        self,
        preds: Mapping[str, Mapping[str, torch.Tensor]],
        targets: Mapping[str, TaskTargets],
        min_visibility: int | None = None,
    ) -> None:
        """Accumulate one batch.

        Args:
            preds: ``{task: {"seg": [B, 1, X, Y] logits}}`` (bev); other keys are ignored.
            targets: ``{task: TaskTargets}`` on the same grid.
            min_visibility: None = use ``TaskTargets.valid``; else recompute the validity from
                ``TaskTargets.visibility`` (object cells with token ``< min_visibility`` ignored).
        """
        for index, task in enumerate(self.tasks):
            logits, target, valid = seg_inputs(task, preds, targets, min_visibility)
            probs = torch.sigmoid(logits.float())
            positive = (target.seg > 0.5) & valid
            negative = (target.seg <= 0.5) & valid
            for k, threshold in enumerate(self.thresholds):
                predicted = probs > threshold
                self.tp[index, k] += (predicted & positive).sum().to(self.tp)
                self.fp[index, k] += (predicted & negative).sum().to(self.fp)
                self.fn[index, k] += (~predicted & positive).sum().to(self.fn)

    @contextmanager
    def _summed(self):
        """The states summed over the ranks while the block runs (as they are if already synced)."""
        local = not self._is_synced
        with self.sync_context(should_sync=local, should_unsync=local):
            yield self.tp, self.fp, self.fn

    def _iou(self) -> torch.Tensor:
        tp, fp, fn = self.tp, self.fp, self.fn
        union = tp + fp + fn
        return torch.where(union > 0, tp / union.clamp_min(1.0), torch.full_like(union, math.nan))

    def iou(self) -> torch.Tensor:
        """``[T, K]`` float64 IoU over every rank; NaN where a task has no positives and no predictions."""
        with self._summed():
            return self._iou()

    def compute(self) -> dict[str, dict[str, float]]:
        """``{task: {"iou@0.4": .., "iou@0.5": .., "iou_best": .., "best_threshold": ..}}``.

        ``iou_best`` is the highest IoU over the thresholds and ``best_threshold`` the
        (lowest) threshold reaching it; both NaN for an empty class.
        """
        ious = self._iou().cpu()  # torchmetrics has summed the ranks' states around compute()
        result: dict[str, dict[str, float]] = {}
        for index, task in enumerate(self.tasks):
            row = ious[index]
            values = {threshold_key(t): float(row[k]) for k, t in enumerate(self.thresholds)}
            if torch.isnan(row).all():
                values["iou_best"] = math.nan
                values["best_threshold"] = math.nan
            else:
                best = int(torch.nan_to_num(row, nan=-1.0).argmax())
                values["iou_best"] = float(row[best])
                values["best_threshold"] = self.thresholds[best]
            result[task] = values
        return result

    def counts(self) -> dict[str, dict[str, dict[str, int]]]:
        """``{task: {"iou@0.5": {"tp", "fp", "fn"}}}`` integer counts over every rank, for result files."""
        with self._summed() as states:
            tp, fp, fn = (s.cpu() for s in states)
        return {
            task: {
                threshold_key(t): {"tp": int(tp[i, k]), "fp": int(fp[i, k]), "fn": int(fn[i, k])}
                for k, t in enumerate(self.thresholds)
            }
            for i, task in enumerate(self.tasks)
        }

    def get_extra_state(self) -> dict:
        return {"tasks": list(self.tasks), "thresholds": list(self.thresholds)}

    def set_extra_state(self, state: dict) -> None:
        if tuple(state["tasks"]) != self.tasks or tuple(state["thresholds"]) != self.thresholds:
            raise ValueError(
                f"BEVIoU state is for tasks {state['tasks']} / thresholds {state['thresholds']}, this "
                f"metric has {list(self.tasks)} / {list(self.thresholds)}; build it with the same ones"
            )

    def extra_repr(self) -> str:
        return f"tasks={list(self.tasks)}, thresholds={list(self.thresholds)}"


class MultiClassIoU(Metric):
    """Per-class IoU over the valid cells of a split (PON's ``BinaryConfusionMatrix``), as a
    :class:`torchmetrics.Metric`.

    A cell counts for every class when the sample's ``valid [B, H, W]`` says so (in the image,
    seen by the lidar); it is predicted positive where ``sigmoid(logit) > threshold``. States are
    float64 ``tp``, ``fp``, ``fn`` of shape ``[K]``, summed across processes.

    Args:
        classes: class names, in the logits' channel order.
        threshold: probability threshold (PON's ``score_thresh``: 0.5).
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, classes, threshold: float = 0.5, **kwargs):
        super().__init__(**kwargs)
        self.classes = tuple(classes)
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}")
        self.threshold = float(threshold)
        for name in ("tp", "fp", "fn"):
            self.add_state(name, torch.zeros(len(self.classes), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, logits: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor) -> None:
        """``logits, labels [B, K, H, W]``, ``valid [B, H, W]`` bool."""
        if logits.shape != labels.shape or logits.shape[1] != len(self.classes):
            raise ValueError(
                f"MultiClassIoU: logits {tuple(logits.shape)} and labels {tuple(labels.shape)} must be "
                f"[B, {len(self.classes)}, H, W]"
            )
        pred = torch.sigmoid(logits.detach().float()) > self.threshold
        truth = labels.bool()
        keep = valid.bool().unsqueeze(1)
        dims = (0, 2, 3)
        self.tp += (pred & truth & keep).sum(dims).double()
        self.fp += (pred & ~truth & keep).sum(dims).double()
        self.fn += (~pred & truth & keep).sum(dims).double()

    def compute(self) -> dict[str, float]:
        """``{class: IoU}`` (NaN for a class with neither ground truth nor predictions)."""
        union = self.tp + self.fp + self.fn
        iou = torch.where(union > 0, self.tp / union.clamp_min(1.0), torch.full_like(union, math.nan))
        return {name: float(v) for name, v in zip(self.classes, iou, strict=True)}

    def mean(self, classes=None) -> float:
        """The mean IoU over ``classes`` (default: all), the tables' "mean" column; NaN-free classes only."""
        ious = self.compute()
        picked = [ious[c] for c in (classes or self.classes)]
        defined = [v for v in picked if not math.isnan(v)]
        return sum(defined) / len(defined) if defined else math.nan
