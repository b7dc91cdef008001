"""Per-task BEV heads: segmentation logits, centerness logits and offsets."""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["BEVHeads", "MultiClassHead", "TaskHead", "SEG_PRIOR"]

# Prior probability of "object" that the seg logits start at (RetinaNet's focal-loss init).
SEG_PRIOR = 0.1


class TaskHead(nn.Module):
    """One task's head: a shared 3x3 conv, then 1x1 convs to seg (1), center (1) and offset (2).

    ``[B, C, X, Y]`` (bev) -> ``{"seg": [B, 1, X, Y] logits, "center": [B, 1, X, Y] logits,
    "offset": [B, 2, X, Y] cells (row, col)}``.
    """

    def __init__(self, in_channels: int, hidden_channels: int | None = None):
        super().__init__()
        hidden = hidden_channels or in_channels
        self.shared = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden),
            nn.ReLU(inplace=True),
        )
        self.seg = nn.Conv2d(hidden, 1, 1)
        self.center = nn.Conv2d(hidden, 1, 1)
        self.offset = nn.Conv2d(hidden, 2, 1)
        # Start near p = SEG_PRIOR rather than 0.5: nearly all cells are background, so a 0.5
        # start makes the summed background focal loss swamp the first updates (Lin et al. 2017).
        prior_logit = -math.log((1.0 - SEG_PRIOR) / SEG_PRIOR)
        nn.init.constant_(self.seg.bias, prior_logit)
        # Centerness targets are ~0 almost everywhere too; the same low start avoids a 0.25 L2 burst.
        nn.init.constant_(self.center.bias, prior_logit)
        nn.init.zeros_(self.offset.bias)

    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        hidden = self.shared(bev)
        return {"seg": self.seg(hidden), "center": self.center(hidden), "offset": self.offset(hidden)}


class BEVHeads(nn.Module):
    """One :class:`TaskHead` per task, e.g. ``("vehicle", "pedestrian", "lane")``.

    ``[B, in_channels, X, Y]`` (bev) -> ``{task: {"seg": [B,1,X,Y], "center": [B,1,X,Y],
    "offset": [B,2,X,Y]}}``. Tasks share the BEV features and have separate heads, so a
    model can be trained on one task or several together.

    Args:
        in_channels: channels of the BEV encoder's output.
        tasks: task names, unique, in output order.
        hidden_channels: hidden width of each head; None = ``in_channels``.
    """

    def __init__(
        self, in_channels: int, tasks: list[str] | tuple[str, ...], hidden_channels: int | None = None
    ):
        super().__init__()
        if isinstance(tasks, str) or not tasks:
            raise ValueError(f"BEVHeads needs a non-empty list of task names, got {tasks!r}")
        tasks = list(tasks)
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"BEVHeads got duplicate task names: {tasks}")
        bad = [t for t in tasks if not isinstance(t, str) or not t or "." in t]
        if bad:
            raise ValueError(f"task names must be non-empty strings without '.', got {bad}")
        self.tasks = tuple(tasks)
        self.in_channels = in_channels
        self.heads = nn.ModuleDict({task: TaskHead(in_channels, hidden_channels) for task in tasks})

    def forward(self, bev: torch.Tensor) -> dict[str, dict[str, torch.Tensor]]:
        """``[B, in_channels, X, Y]`` -> ``{task: {"seg", "center", "offset"}}``."""
        if bev.dim() != 4 or bev.shape[1] != self.in_channels:
            raise ValueError(f"BEVHeads expects [B, {self.in_channels}, X, Y], got {tuple(bev.shape)}")
        return {task: self.heads[task](bev) for task in self.tasks}


class MultiClassHead(nn.Module):
    """One multi-label head for many classes (PON's setting): a shared 3x3 conv, then a 1x1 conv
    to one logit per class, each bias starting at its class prior (PON's ``LinearClassifier``
    starts at its per-class priors, ``bevkit.data.pon.PON_PRIORS``).

    ``[B, C, X, Y]`` (bev) -> ``{task: {"seg": [B, K, X, Y] logits}}``: one task whose
    segmentation has a channel per class, so :class:`~bevkit.transforms.bev_model.BEVModel`'s
    per-task handling (two-pass merges, unsampled cells) applies unchanged.

    Args:
        in_channels: channels of the BEV encoder's output.
        classes: class names, in output order.
        priors: per-class prior probabilities in (0, 1); None = :data:`SEG_PRIOR` for all.
        hidden_channels: hidden width; None = ``in_channels``.
        task: the name of the one task.
    """

    def __init__(
        self,
        in_channels: int,
        classes,
        priors=None,
        hidden_channels: int | None = None,
        task: str = "classes",
    ):
        super().__init__()
        self.task = task
        self.tasks = (task,)
        self.classes = tuple(classes)
        if not self.classes or len(set(self.classes)) != len(self.classes):
            raise ValueError(f"MultiClassHead needs unique class names, got {classes!r}")
        priors = [SEG_PRIOR] * len(self.classes) if priors is None else [float(p) for p in priors]
        if len(priors) != len(self.classes) or not all(0.0 < p < 1.0 for p in priors):
            raise ValueError(f"MultiClassHead: {len(self.classes)} priors in (0, 1) needed, got {priors}")
        hidden = hidden_channels or in_channels
        self.in_channels = in_channels
        self.shared = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden),
            nn.ReLU(inplace=True),
        )
        self.seg = nn.Conv2d(hidden, len(self.classes), 1)
        with torch.no_grad():
            self.seg.bias.copy_(torch.tensor([math.log(p / (1.0 - p)) for p in priors]))

    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        if bev.dim() != 4 or bev.shape[1] != self.in_channels:
            raise ValueError(f"MultiClassHead expects [B, {self.in_channels}, X, Y], got {tuple(bev.shape)}")
        return {self.task: {"seg": self.seg(self.shared(bev))}}
