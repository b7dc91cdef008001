"""Evaluation: the stateful BEV IoU metric."""

from .metrics import BEVIoU, threshold_key, visibility_valid_mask

__all__ = ["BEVIoU", "threshold_key", "visibility_valid_mask"]
