"""The interface every view transform implements, built-in or plugin.

A view transform turns per-camera image features ``[B, N, C, h, w]`` (cam) into BEV
features ``[B, C', X, Y]`` on a :class:`~bevkit.geometry.BEVGrid` (bev: rows front to back,
columns left to right). It knows no trainer and no CLI: the trainer reads its
:meth:`ViewTransform.stages` and its :attr:`TransformOutput.losses`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch
from einops import rearrange
from torch import Tensor, nn

from bevkit.errors import UserInputError
from bevkit.geometry import BEVGrid, Cameras

__all__ = [
    "OBJECTIVES",
    "STANDARD_PREFIXES",
    "FeatureLevel",
    "Stage",
    "TransformInputs",
    "TransformOutput",
    "ViewTransform",
    "TransformConfigError",
    "cells_to_bev",
    "contiguous_bev",
]

# What a stage optimises: the BEV loss, the transform's own losses, or both summed.
OBJECTIVES = ("bev", "transform", "bev+transform")
# The four children of BEVModel; stage prefixes start with one of them.
STANDARD_PREFIXES = ("backbone", "view_transform", "bev_encoder", "heads")


class TransformConfigError(UserInputError):
    """A transform config has an unknown key or a value of the wrong kind."""


@dataclass
class Stage:
    """One training stage of a transform's schedule.

    Attributes:
        name: ``"train"`` for the baselines; Splat2BEV uses ``"pretrain"``, ``"head"``, ``"joint"``.
        trainable: module-name prefixes inside :class:`~bevkit.transforms.bev_model.BEVModel`
            that train in this stage (``"backbone"``, ``"view_transform"``,
            ``"view_transform.<sub>"``, ``"bev_encoder"``, ``"heads"``); all others are frozen.
        lr: prefix -> learning rate; the longest matching prefix wins and ``"default"`` covers
            the rest. ``None`` means "the trainer's learning rate".
        epochs: epochs of this stage; ``None`` means "the trainer's epoch count".
        objective: ``"bev"`` (L_BEV), ``"transform"`` (the transform's own losses only) or
            ``"bev+transform"``.
    """

    name: str
    trainable: tuple[str, ...]
    lr: dict[str, float | None] = field(default_factory=lambda: {"default": None})
    epochs: int | None = None
    objective: str = "bev"

    def __post_init__(self) -> None:
        self.trainable = tuple(self.trainable)
        if not self.trainable:
            raise ValueError(
                f"Stage {self.name!r} trains nothing: give at least one module prefix in trainable"
            )
        for prefix in (*self.trainable, *(k for k in self.lr if k != "default")):
            if prefix.split(".")[0] not in STANDARD_PREFIXES:
                raise ValueError(
                    f"Stage {self.name!r}: prefix {prefix!r} does not start with one of "
                    f"{', '.join(STANDARD_PREFIXES)}"
                )
        if self.objective not in OBJECTIVES:
            raise ValueError(
                f"Stage {self.name!r}: objective must be one of {OBJECTIVES}, got {self.objective!r}"
            )
        if self.epochs is not None and self.epochs < 1:
            raise ValueError(
                f"Stage {self.name!r}: epochs must be >= 1 (or None for the trainer's), got {self.epochs}"
            )

    def lr_for(self, parameter_name: str) -> float | None:
        """The learning rate of a parameter named ``parameter_name`` in BEVModel (longest prefix wins)."""
        best, best_len = self.lr.get("default"), -1
        for prefix, lr in self.lr.items():
            if prefix == "default":
                continue
            matches = parameter_name == prefix or parameter_name.startswith(prefix + ".")
            if matches and len(prefix) > best_len:
                best, best_len = lr, len(prefix)
        return best

    def is_trainable(self, parameter_name: str) -> bool:
        """Whether the parameter ``parameter_name`` of BEVModel trains in this stage."""
        return any(parameter_name == p or parameter_name.startswith(p + ".") for p in self.trainable)

    @property
    def trains_bev(self) -> bool:
        """Whether the objective includes L_BEV; without it the model decodes no BEV (``decode=False``)."""
        return "bev" in self.objective.split("+")


@dataclass
class FeatureLevel:
    """One level of the backbone's feature pyramid, for transforms that attend to several scales.

    Attributes:
        features: ``[B, N, C, h, w]`` (cam), ``C`` = the transform's ``in_channels`` at every level.
        cameras: the rig scaled to this level (``Cameras.scaled(stride)``).
        stride: the level's stride in image pixels.
    """

    features: Tensor
    cameras: Cameras
    stride: int


@dataclass
class TransformInputs:
    """What a view transform receives.

    Attributes:
        features: ``[B, N, C, h, w]`` image features of the shared backbone (cam).
        cameras: the rig scaled to the feature resolution (``Cameras.scaled(stride)``):
            ``intrinsics [B, N, 3, 3]`` map cam points to feature-map pixels.
        image_cameras: the rig at the image resolution.
        grid: the BEV grid of the output.
        images: ``[B, N, 3, H, W]`` in [0, 1]; filled only when the transform sets ``needs_images``.
        depth: ``[B, N, 1, H, W]`` reference z-depth in metres, when the data provides it.
        depth_valid: ``[B, N, 1, H, W]`` bool, where ``depth`` is measured.
        pyramid: the backbone's levels, finest first; ``pyramid[0]`` is ``features`` at ``cameras``.
            Filled only when the transform sets ``needs_feature_pyramid``.
        bev_wanted: False in a stage whose objective is only the transform's own losses (Splat2BEV's
            ``pretrain``): the model decodes no BEV then, so the transform may skip computing it and
            return ``bev=None``. Ignoring it is always correct, only slower.
    """

    features: Tensor
    cameras: Cameras
    image_cameras: Cameras
    grid: BEVGrid
    images: Tensor | None = None
    depth: Tensor | None = None
    depth_valid: Tensor | None = None
    pyramid: list[FeatureLevel] | None = None
    bev_wanted: bool = True

    def __post_init__(self) -> None:
        if self.features.dim() != 5:
            raise ValueError(
                f"TransformInputs.features must be [B, N, C, h, w], got {tuple(self.features.shape)}"
            )
        B, N = self.features.shape[:2]
        if tuple(self.cameras.intrinsics.shape[:2]) != (B, N):
            raise ValueError(
                f"TransformInputs: features have B, N = {B}, {N} but cameras have "
                f"{tuple(self.cameras.intrinsics.shape[:2])}"
            )


@dataclass
class TransformOutput:
    """What a view transform returns.

    Attributes:
        bev: ``[B, C_out, X, Y]`` BEV features on the grid (rows front to back, cols left to right);
            None only where the inputs said ``bev_wanted=False``.
        aux: tensors for pictures and diagnostics (never optimised directly).
        losses: the transform's own loss terms, already weighted; the trainer sums them when
            the stage objective includes ``"transform"``.
        bev_mask: ``[B, X, Y]`` bool, the cells whose features the transform computed, for a
            transform that computes only some (PointBeV); ``None`` = every cell. The BEV loss
            counts only these cells, and the model predicts the others empty.
    """

    bev: Tensor | None
    aux: dict[str, Tensor] = field(default_factory=dict)
    losses: dict[str, Tensor] = field(default_factory=dict)
    bev_mask: Tensor | None = None


class ViewTransform(nn.Module):
    """Base class of every view transform.

    A subclass sets the class metadata, a ``Config`` dataclass of hyper-parameters with
    defaults (OmegaConf-friendly field types), ``out_channels`` in ``__init__`` and
    implements :meth:`forward`. It is built as ``cls(config, in_channels=C, grid=grid)``.

    Class attributes:
        name: the registry name, e.g. ``"lss"``.
        description: one line for ``bevkit transforms list``.
        paper_url: where the method is described.
        Config: the hyper-parameter dataclass.
        needs_images: ``True`` if :attr:`TransformInputs.images` must be filled.
        needs_feature_pyramid: ``True`` if :attr:`TransformInputs.pyramid` must be filled (the
            backbone's levels at strides 8/16/32 for the default presets, each ``in_channels`` wide).
        wants_reference_depth: ``True`` if training uses :attr:`TransformInputs.depth`; with
            ``data.depth_source`` unset the trainer then loads the data's reference depth
            (exact on the synthetic world, lidar on nuScenes).

    Optional hooks, called by the trainer and the evaluator (the defaults do nothing):
    :meth:`run_notes` (what a result must record about the run), :meth:`after_stage`
    (metrics and pictures when a training stage ends) and :meth:`pictures` (pictures of one
    batch at any step, ``train.pictures_every``); ``bevkit compare`` calls the classmethod
    :meth:`table_notes` (facts about the transform on the compared data, e.g. LSS's reach).
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    paper_url: ClassVar[str] = ""
    Config: ClassVar[type] = None  # type: ignore[assignment]
    needs_images: ClassVar[bool] = False
    needs_feature_pyramid: ClassVar[bool] = False
    wants_reference_depth: ClassVar[bool] = False
    #: ``(UTC time, why)``: results created before it came from code with a bug that changed
    #: them under an unchanged config (so an unchanged run key); ``bevkit compare`` retrains them
    #: instead of reusing them. None: every result of the transform stands.
    results_stale_before: ClassVar[tuple[str, str] | None] = None

    def __init__(self, config: Any = None, *, in_channels: int, grid: BEVGrid) -> None:
        super().__init__()
        self.config = self.make_config(config)
        if in_channels < 1:
            raise ValueError(f"{type(self).__name__}: in_channels must be >= 1, got {in_channels}")
        self.in_channels = int(in_channels)
        self.grid = grid
        self.out_channels: int = 0

    # ----------------------------------------------------------------- config
    @classmethod
    def make_config(cls, config: Any = None) -> Any:
        """Turn ``None`` (defaults), a dict of overrides or a ``Config`` instance into a ``Config``.

        Unknown keys are an error that names the valid ones, never a silent default.
        """
        if cls.Config is None or not dataclasses.is_dataclass(cls.Config):
            raise TypeError(f"{cls.__name__}.Config must be a dataclass of hyper-parameters")
        if config is None:
            return cls.Config()
        if isinstance(config, cls.Config):
            return config
        if dataclasses.is_dataclass(config):
            config = dataclasses.asdict(config)
        if not isinstance(config, dict):
            try:  # an OmegaConf DictConfig or any mapping
                config = dict(config)
            except (TypeError, ValueError):
                raise TransformConfigError(
                    f"{cls.__name__}: config must be None, a dict or a {cls.__name__}.Config, "
                    f"got {type(config).__name__}"
                ) from None
        valid = [f.name for f in dataclasses.fields(cls.Config)]
        unknown = sorted(set(config) - set(valid))
        if unknown:
            raise TransformConfigError(
                f"{cls.__name__}: unknown config key(s) {unknown}; valid keys: {valid}"
            )
        return cls.Config(**config)

    # ----------------------------------------------------------------- schedule
    def stages(self) -> list[Stage]:
        """The training schedule: one stage training everything at the trainer's lr and epochs."""
        return [Stage("train", trainable=STANDARD_PREFIXES, lr={"default": None}, epochs=None)]

    # ----------------------------------------------------------------- forward
    def forward(self, inputs: TransformInputs) -> TransformOutput:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must implement forward(inputs) -> TransformOutput")

    def check_inputs(self, inputs: TransformInputs) -> None:
        """Raise a clear error when the features or images do not fit this transform."""
        C = inputs.features.shape[2]
        if C != self.in_channels:
            raise ValueError(
                f"{type(self).__name__} was built for {self.in_channels} feature channels "
                f"but got features {tuple(inputs.features.shape)}"
            )
        if self.needs_images and inputs.images is None:
            raise ValueError(f"{type(self).__name__} needs the images: fill TransformInputs.images")
        if self.needs_feature_pyramid and not inputs.pyramid:
            raise ValueError(f"{type(self).__name__} needs the feature pyramid: fill TransformInputs.pyramid")

    # ----------------------------------------------------------------- reporting hooks
    def refine(self, inputs: TransformInputs, first: TransformOutput, preds: dict) -> TransformOutput | None:
        """A second pass guided by the first pass's predictions, or ``None`` (the default: one pass).

        :class:`~bevkit.transforms.bev_model.BEVModel` calls it after decoding ``first`` into
        ``preds`` (``{task: {"seg", "center", "offset"}}``, logits); a returned output is decoded
        too, and the two passes are merged cell by cell over their ``bev_mask`` (PointBeV's
        coarse-to-fine: a fine pass in windows around the coarse pass's most confident cells).
        """
        return None

    def run_notes(self) -> dict[str, str]:
        """Facts a result must carry about this run (e.g. "distillation: OFF"); ``{}`` by default.

        The trainer prints them at the start of a run and writes them to ``notes.json`` in the
        run folder; ``bevkit eval`` stores them in the result JSON under ``"transform_notes"``.
        """
        return {}

    @classmethod
    def reads_depth_at_inference(cls, config: Any) -> bool:
        """Whether this config's forward pass reads :attr:`TransformInputs.depth` in evaluation too.

        ``False`` by default: evaluation gives a model no reference depth. A diagnostic that does
        (Splat2BEV's ``oracle_geometry``) says so here, and the evaluator then loads it.
        """
        return False

    @classmethod
    def table_notes(cls, config: Any, cameras: Cameras, grid: BEVGrid) -> dict[str, str]:
        """Facts a reader of a comparison must know about this transform on these cameras and grid.

        ``bevkit compare`` calls it before training with the run's transform config (a ``Config``
        or a dict), one validation sample's rig (``intrinsics [N, 3, 3]``, ``cam_to_ego [N, 4, 4]``
        at the input size) and the BEV grid, and lists every item under the tables as
        ``<row>: <key>: <value>``. ``{}`` by default.
        """
        return {}

    def after_stage(self, stage_name: str, model: nn.Module, batches, out_dir=None) -> dict[str, float]:
        """Metrics (and optional pictures under ``out_dir``) when a training stage ends.

        Args:
            stage_name: the stage that just finished.
            model: the whole ``BEVModel`` holding this transform.
            batches: an iterable of validation :class:`~bevkit.data.batch.Batch` es, read once.
            out_dir: a folder for pictures, or None.

        Returns:
            ``{name: value}`` scalars, logged by the trainer under the stage; ``{}`` by default.
        """
        return {}

    def pictures(self, model: nn.Module, batch, out_dir: Path) -> list[Path]:
        """Pictures of one batch, written under ``out_dir``; returns the paths written (none by default).

        The trainer calls it every ``train.pictures_every`` steps with the first validation batch,
        on the model's device, and ``out_dir = <run_dir>/pictures/<stage>/step-<NNNNNN>``; it calls
        it with the model in eval mode and grad off and restores the training modes afterwards.
        A transform that draws pictures at the end of a stage should draw these the same way.

        Args:
            model: the whole ``BEVModel`` holding this transform.
            batch: a :class:`~bevkit.data.batch.Batch`; the pictures show its first sample.
            out_dir: the folder to write into (created when needed).
        """
        return []

    # ----------------------------------------------------------------- display
    @classmethod
    def metadata(cls) -> dict[str, str]:
        return {"name": cls.name, "description": cls.description, "paper_url": cls.paper_url}

    def extra_repr(self) -> str:
        return (
            f"name={self.name!r}, description={self.description!r}, paper_url={self.paper_url!r}, "
            f"in_channels={self.in_channels}, out_channels={self.out_channels}"
        )


# ---------------------------------------------------------------------------- BEV layouts
def cells_to_bev(cells: Tensor, rows: int, cols: int) -> Tensor:
    """Cell-major features ``[B * X * Y, C]`` (row-major cells) as a contiguous ``[B, C, X, Y]`` (bev).

    Done as one 2-D transpose per batch item: ATen copies 2-D transposes in cache blocks, about
    ten times faster on CPU than the generic copy of the equivalent 4-D permute.
    """
    C = cells.shape[1]
    B = cells.shape[0] // (rows * cols)
    if B * rows * cols != cells.shape[0]:
        raise ValueError(f"cells_to_bev: {cells.shape[0]} cells is not B x {rows} x {cols}")
    items = [cells[b * rows * cols : (b + 1) * rows * cols].t().contiguous() for b in range(B)]
    return (items[0].unsqueeze(0) if B == 1 else torch.stack(items)).view(B, C, rows, cols)


def contiguous_bev(bev: Tensor) -> Tensor:
    """``bev [B, C, X, Y]`` in the default contiguous layout; a channels-last one takes the fast path."""
    if bev.is_contiguous():
        return bev
    if bev.dim() == 4 and bev.is_contiguous(memory_format=torch.channels_last):
        X, Y = bev.shape[-2:]
        return cells_to_bev(rearrange(bev, "b c x y -> (b x y) c"), X, Y)  # a view of channels-last memory
    return bev.contiguous()
