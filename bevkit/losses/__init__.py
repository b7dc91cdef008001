"""Losses on the BEV grid: ``L_BEV`` (focal + centerness L2 + offset L1)."""

from .bev import BEVLossWeights, bev_loss, task_bev_loss

__all__ = ["BEVLossWeights", "bev_loss", "task_bev_loss"]
