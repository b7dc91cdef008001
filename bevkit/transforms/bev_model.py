"""The full BEV model: shared image backbone -> view transform -> BEV encoder -> task heads.

It lives one layer above ``models`` because it composes a view transform with the models'
parts. Its four children are exactly ``backbone``, ``view_transform``, ``bev_encoder`` and
``heads``: the training stages find their parameter groups by these module-name prefixes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from einops import rearrange
from torch import Tensor, nn

from bevkit.data.batch import Batch
from bevkit.geometry import BEVGrid
from bevkit.models import BEVEncoder, BEVHeads, build_backbone
from bevkit.models.heads import MultiClassHead

from .base import FeatureLevel, TransformInputs, TransformOutput, ViewTransform, contiguous_bev
from .registry import get_transform_class

__all__ = [
    "EMPTY_LOGIT",
    "BEVModel",
    "BEVModelOutput",
    "build_bev_model",
    "merge_passes",
    "predict_unsampled_empty",
]


@dataclass
class BEVModelOutput:
    """What :class:`BEVModel` returns.

    Attributes:
        preds: ``{task: {"seg": [B, 1, X, Y], "center": [B, 1, X, Y], "offset": [B, 2, X, Y]}}``
            (bev, logits); empty when the model was called with ``decode=False``.
        transform: the view transform's output (its BEV features, aux tensors and own losses).
    """

    preds: dict[str, dict[str, Tensor]]
    transform: TransformOutput


class BEVModel(nn.Module):
    """Images and cameras of a :class:`~bevkit.data.batch.Batch` to per-task BEV predictions.

    Args:
        backbone: ``[B*N, 3, H, W]`` in [0, 1] -> ``[B*N, C, H/stride, W/stride]``, with attributes
            ``out_channels`` and ``stride``.
        view_transform: a :class:`ViewTransform` built for ``backbone.out_channels``.
        bev_encoder: ``[B, view_transform.out_channels, X, Y]`` -> ``[B, W, X, Y]``.
        heads: ``[B, W, X, Y]`` -> ``{task: {"seg", "center", "offset"}}``.
    """

    def __init__(
        self, backbone: nn.Module, view_transform: ViewTransform, bev_encoder: nn.Module, heads: nn.Module
    ) -> None:
        super().__init__()
        if not isinstance(view_transform, ViewTransform):
            raise TypeError(f"BEVModel needs a ViewTransform, got {type(view_transform).__name__}")
        for attr in ("out_channels", "stride"):
            if not hasattr(backbone, attr):
                raise TypeError(
                    f"BEVModel's backbone must have an {attr!r} attribute (see bevkit.models.build_backbone)"
                )
        if view_transform.in_channels != backbone.out_channels:
            raise ValueError(
                f"view transform {view_transform.name!r} was built for "
                f"{view_transform.in_channels} channels but the backbone gives "
                f"{backbone.out_channels}"
            )
        self.backbone = backbone
        self.view_transform = view_transform
        self.bev_encoder = bev_encoder
        self.heads = heads

    @property
    def grid(self) -> BEVGrid:
        return self.view_transform.grid

    def transform_inputs(self, batch: Batch) -> TransformInputs:
        """What the view transform gets for ``batch``: the backbone's features ``[B, N, C, h, w]`` (cam),
        the rig at the feature and the image resolution, and the images and depth it asks for."""
        images = batch.images  # [B, N, 3, H, W] in [0, 1]
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"Batch.images must be [B, N, 3, H, W], got {tuple(images.shape)}")
        B, N, _, H, W = images.shape
        if tuple(batch.cameras.image_hw) != (H, W):
            raise ValueError(
                f"the cameras describe {batch.cameras.image_hw} images but Batch.images is "
                f"{H}x{W}; update the intrinsics with the resize/crop affine"
            )
        flat = rearrange(images, "b n c h w -> (b n) c h w")
        if self.view_transform.needs_feature_pyramid:
            maps = self.backbone.forward_pyramid(flat)
        else:
            maps = [self.backbone(flat)]
        levels = [
            FeatureLevel(_check_level(m, stride, H, W, B, N), batch.cameras.scaled(stride), stride)
            for m, stride in zip(maps, self.backbone.pyramid_strides, strict=False)
        ]
        return TransformInputs(
            features=levels[0].features,
            cameras=levels[0].cameras,
            image_cameras=batch.cameras,
            grid=self.view_transform.grid,
            images=images if self.view_transform.needs_images else None,
            depth=batch.depth,
            depth_valid=batch.depth_valid,
            pyramid=levels if self.view_transform.needs_feature_pyramid else None,
        )

    def forward(self, batch: Batch, *, decode: bool = True) -> BEVModelOutput:
        """The predictions of ``batch``; ``decode=False`` (a stage trained only on the transform's own
        losses) skips the BEV encoder and heads, and lets the transform skip its BEV output."""
        inputs = self.transform_inputs(batch)
        if not decode:
            inputs = dataclasses.replace(inputs, bev_wanted=False)
            return BEVModelOutput(preds={}, transform=self.view_transform(inputs))
        out = self.view_transform(inputs)
        if out.bev is None:
            raise RuntimeError(
                f"view transform {self.view_transform.name!r} returned bev=None though the model "
                "decodes it (inputs.bev_wanted was True)"
            )
        expected = (
            inputs.features.shape[0],
            self.view_transform.out_channels,
            *self.view_transform.grid.shape,
        )
        if tuple(out.bev.shape) != expected:
            raise RuntimeError(
                f"view transform {self.view_transform.name!r} returned bev "
                f"{tuple(out.bev.shape)}, expected {expected} ([B, out_channels, X, Y])"
            )
        preds = self._decode(out)
        second = self.view_transform.refine(inputs, out, preds)
        if second is not None:
            out, preds = merge_passes(out, preds, second, self._decode(second))
        if out.bev_mask is not None:
            preds = predict_unsampled_empty(preds, out.bev_mask)
        return BEVModelOutput(preds=preds, transform=out)

    def _decode(self, out: TransformOutput) -> dict[str, dict[str, Tensor]]:
        # A transform may hand back a channels-last view; torch 2.14.1's CPU backward of a 1x1 stride-2
        # conv (the encoder's shortcut) corrupts memory on such inputs, so the encoder gets a plain layout.
        return self.heads(self.bev_encoder(contiguous_bev(out.bev)))


#: The segmentation logit of a cell no pass computed: sigmoid(-1e4) = 0, as PointBeV sets it.
EMPTY_LOGIT = -1e4


def merge_passes(first: TransformOutput, first_preds: dict, second: TransformOutput, second_preds: dict):
    """Two passes of a transform merged cell by cell over their masks (PointBeV's rule).

    Where both computed a cell, its predictions (and BEV features) are the mean of the two; where
    one did, that pass's; the merged mask is the union. Returns ``(output, preds)``; the output's
    ``aux`` is the first pass's plus the second's under ``"fine/<key>"``, its losses their sum.
    """
    masks = [_mask_of(first), _mask_of(second)]
    weights = [m.unsqueeze(1).to(first.bev.dtype) for m in masks]  # [B, 1, X, Y]
    count = (weights[0] + weights[1]).clamp_min(1.0)

    def mean(a: Tensor, b: Tensor) -> Tensor:
        return (a * weights[0].to(a.dtype) + b * weights[1].to(b.dtype)) / count.to(a.dtype)

    preds = {
        task: {key: mean(first_preds[task][key], second_preds[task][key]) for key in first_preds[task]}
        for task in first_preds
    }
    losses = dict(first.losses)
    for name, value in second.losses.items():
        losses[name] = losses[name] + value if name in losses else value
    merged = TransformOutput(
        bev=mean(first.bev, second.bev),
        aux={**first.aux, **{f"fine/{k}": v for k, v in second.aux.items()}},
        losses=losses,
        bev_mask=masks[0] | masks[1],
    )
    return merged, preds


def _mask_of(out: TransformOutput) -> Tensor:
    if out.bev_mask is not None:
        return out.bev_mask.bool()
    B, _, X, Y = out.bev.shape
    return out.bev.new_ones(B, X, Y, dtype=torch.bool)


def predict_unsampled_empty(preds: dict, mask: Tensor) -> dict:
    """``preds`` with every task's ``seg`` logit set to :data:`EMPTY_LOGIT` outside ``mask [B, X, Y]``."""
    keep = mask.unsqueeze(1)
    return {
        task: {**p, "seg": torch.where(keep, p["seg"], p["seg"].new_tensor(EMPTY_LOGIT))}
        for task, p in preds.items()
    }


def _check_level(features: Tensor, stride: int, H: int, W: int, B: int, N: int) -> Tensor:
    """``[B*N, C, h, w]`` backbone map -> ``[B, N, C, h, w]``, after checking it is ``H x W / stride``."""
    h, w = features.shape[-2:]
    if abs(h * stride - H) >= stride or abs(w * stride - W) >= stride:
        raise ValueError(f"backbone features {h}x{w} do not match images {H}x{W} at stride {stride}")
    return rearrange(features, "(b n) c h w -> b n c h w", b=B, n=N)


def build_bev_model(
    transform_name: str,
    transform_config: Any = None,
    *,
    backbone: str = "tiny",
    backbone_weights: str | None = None,
    feature_channels: int | None = None,
    feature_stride: int | None = None,
    bev_width: int = 64,
    head_channels: int | None = None,
    tasks: tuple[str, ...] | list[str] = ("vehicle",),
    grid: BEVGrid | None = None,
    classes: tuple[str, ...] | None = None,
    class_priors: tuple[float, ...] | None = None,
) -> BEVModel:
    """Build a :class:`BEVModel` around the registered transform ``transform_name``.

    Args:
        transform_name: a registry name (``"lss"``, ``"simplebev"``, a plugin) or ``"module:Class"``.
        transform_config: ``None`` (defaults), a dict of overrides or the transform's ``Config``.
        backbone: a preset of :data:`bevkit.models.BACKBONE_PRESETS`.
        backbone_weights: a local timm-format state dict for the trunk; nothing is downloaded.
        feature_channels, feature_stride: of the backbone's fused map; ``None`` = the preset's.
        bev_width: channels of the BEV encoder.
        head_channels: hidden width of each task head; ``None`` = the BEV encoder's output width.
        tasks: one head per task.
        grid: the BEV grid (default: 200 x 200 cells of 0.5 m).
        classes: instead of per-task heads, one multi-label head with a logit per class (PON's
            setting: ``bevkit.data.pon.PON_CLASSES`` on ``PONGrid().as_bev_grid()``), its
            biases at ``class_priors``; its predictions are ``preds["classes"]["seg"]``.
    """
    grid = BEVGrid() if grid is None else grid
    cls = get_transform_class(transform_name)
    config = cls.make_config(transform_config)
    image_backbone = build_backbone(
        backbone, out_channels=feature_channels, stride=feature_stride, pretrained_path=backbone_weights
    )
    view_transform = cls(config, in_channels=image_backbone.out_channels, grid=grid)
    if view_transform.out_channels < 1:
        raise RuntimeError(f"transform {transform_name!r} did not set out_channels in __init__")
    bev_encoder = BEVEncoder(view_transform.out_channels, width=bev_width)
    if classes is not None:
        heads = MultiClassHead(bev_encoder.out_channels, classes, class_priors, hidden_channels=head_channels)
    else:
        heads = BEVHeads(bev_encoder.out_channels, list(tasks), hidden_channels=head_channels)
    return BEVModel(image_backbone, view_transform, bev_encoder, heads)
