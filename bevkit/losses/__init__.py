"""Losses on the BEV grid: ``L_BEV`` (focal + centerness L2 + offset L1) and the multi-class losses."""

from .bev import BEVLossWeights, bev_loss, task_bev_loss
from .multiclass import MULTICLASS_LOSSES, multiclass_loss, multilabel_focal_loss, pon_balanced_bce

__all__ = [
    "BEVLossWeights",
    "bev_loss",
    "task_bev_loss",
    "MULTICLASS_LOSSES",
    "multiclass_loss",
    "multilabel_focal_loss",
    "pon_balanced_bce",
]
