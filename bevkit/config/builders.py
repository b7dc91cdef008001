"""Build the data, the model and the device that a :class:`~.schema.RunConfig` describes.

The one place these are built: the trainer, the evaluator, ``bevkit compare`` and the CLI
(``bevkit data show``) all call these functions, so a run is read the same way everywhere.

Pre-trained initialisation is resolved here too (:func:`resolve_init`): ``model.backbone.init``
and the weight fields a transform's config declares in ``PRETRAINED_WEIGHTS`` (Splat2BEV's
teacher and monocular ViT) become a local file or nothing, building the synthetic stand-in on
first use (:mod:`bevkit.pretrain`, ``docs/pretraining.md``).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from bevkit.errors import UserInputError
from bevkit.geometry import BEVGrid

from .schema import ConfigError, RunConfig, nest_model_section, parse_tasks

__all__ = [
    "ModelInit",
    "build_dataset",
    "build_model",
    "build_model_from_dict",
    "build_standin",
    "pon_split_name",
    "resolve_data_root",
    "resolve_depth_source",
    "resolve_init",
    "select_device",
    "standin_protocol",
]

logger = logging.getLogger(__name__)
# Notices already logged in this process (a run builds its model more than once: train, eval, memory).
_logged_notices: set[str] = set()


def resolve_data_root(cfg: RunConfig, *, progress: bool = True) -> tuple[str, str]:
    """The ``(root, version)`` a run reads; the synthetic demo world when no root is given.

    With ``data.version`` unset, a root holding exactly one version folder uses that one.
    """
    from bevkit.data import detect_version

    if cfg.data.root is not None:
        return cfg.data.root, detect_version(cfg.data.root, cfg.data.version)
    root = _default_world(cfg.setting, progress)
    return str(root), detect_version(root, cfg.data.version)


def _default_world(setting: str, progress: bool) -> Path:
    """The synthetic world a run without ``data.root`` reads: the demo world, or PON's setting's."""
    from bevkit.data.synthetic import ensure_default_world, ensure_pon_world

    return Path(ensure_pon_world(progress) if setting == "pon" else ensure_default_world(progress=progress))


def resolve_depth_source(cfg: RunConfig, version: str) -> str | None:
    """The reference depth a run loads: ``data.depth_source``, or the data's best when it is unset.

    Unset (``None``) means: none, unless the transform sets ``wants_reference_depth``; then
    ``"exact"`` on bevkit's synthetic world (rendered depth) and ``"lidar"`` elsewhere (nuScenes).
    ``"none"`` turns reference depth off even for such a transform.
    """
    source = cfg.data.depth_source
    if source is not None:
        return None if source == "none" else source
    from bevkit.data.synthetic import SYNTHETIC_VERSION
    from bevkit.transforms.registry import get_transform_class

    if not getattr(get_transform_class(cfg.transform_name), "wants_reference_depth", False):
        return None
    if version == SYNTHETIC_VERSION:
        return "exact"
    # PON's samples have no lidar depth maps yet (docs/protocol.md): none unless asked for.
    return None if cfg.setting == "pon" else "lidar"


def build_dataset(cfg: RunConfig, split: str, *, train: bool, root: str, version: str):
    """The :class:`~bevkit.data.NuScenesBEVDataset` of ``split``; augmented only when ``train``.

    In ``setting=pon``: the :class:`~bevkit.data.pon_dataset.PONDataset` of ``split`` (see
    :func:`pon_split_name` for PON's split names on a synthetic world).
    """
    from bevkit.data import NuScenesBEVDataset

    if cfg.setting == "pon":
        return _pon_dataset(cfg, split, train=train, root=root, version=version)
    return NuScenesBEVDataset(
        root=root,
        version=version,
        split=split,
        protocol=cfg.data.protocol,
        grid=cfg.data.grid,
        tasks=cfg.tasks,
        augment=train and cfg.data.augment,
        depth_source=resolve_depth_source(cfg, version),
        cache_dir=cfg.data.cache_dir,
        max_samples=cfg.data.max_train_samples if train else cfg.data.max_val_samples,
    )


def pon_split_name(split: str, version: str) -> str:
    """PON's ``pon_train`` / ``pon_val`` on nuScenes; on a synthetic world its own ``train`` / ``val``.

    A synthetic world's scenes are not nuScenes scenes, so PON's scene lists cannot select them;
    its own disjoint train and val splits stand in for PON's (docs/protocol.md).
    """
    from bevkit.data.synthetic import SYNTHETIC_VERSION

    if version == SYNTHETIC_VERSION and split in ("pon_train", "pon_val"):
        return split[len("pon_") :]
    return split


def _pon_dataset(cfg: RunConfig, split: str, *, train: bool, root: str, version: str):
    from bevkit.data.pon_dataset import PONDataset

    depth = resolve_depth_source(cfg, version)
    if depth == "lidar":
        raise ConfigError(
            "data.depth_source=lidar is not available in setting=pon yet; give data.depth_source=none "
            "(or dir:<path> of depth maps)"
        )
    return PONDataset(
        root,
        version,
        pon_split_name(split, version),
        input_size=cfg.data.protocol.input_size,
        depth_source=depth,
        cache_dir=cfg.data.cache_dir,
        max_samples=cfg.data.max_train_samples if train else cfg.data.max_val_samples,
        cache_targets=True,  # as the surround setting's targets: a pure function of the data and grid
    )


# ----------------------------------------------------------------------------- pre-trained init
@dataclass(frozen=True)
class ModelInit:
    """What a model's pre-trained parts start from, as :func:`resolve_init` resolved it.

    Attributes:
        backbone_weights: the file the backbone loads, or None (random).
        transform_config: the transform's config with its ``PRETRAINED_WEIGHTS`` fields resolved
            to a file or None; None = the run's config unchanged.
        record: what the run records, ``{"model.backbone": ..., "transform.<field>": ...}``; each value
            ``"random"`` (the backbone) / ``"none"`` (a transform field), ``"synthetic:<key>"`` or
            ``"file:<path>"``.
    """

    backbone_weights: str | None = None
    transform_config: Any = None
    record: dict[str, str] = field(default_factory=dict)

    @property
    def backbone_sha256(self) -> str | None:
        """The sha256 of the backbone's weights file, None when it starts random."""
        from bevkit.io import file_sha256

        return file_sha256(self.backbone_weights) if self.backbone_weights else None

    @property
    def backbone(self) -> str:
        """The backbone's record: ``"random"``, ``"synthetic:<key>"`` or ``"file:<path>"``."""
        return self.record.get("model.backbone", "random")


class _RunWorld:
    """The data a run reads, looked at only as far as a resolution needs (the root on demand)."""

    def __init__(
        self,
        data_root: str | None,
        root: str | Path | None = None,
        progress: bool = True,
        setting: str = "surround",
    ):
        self.data_root = data_root
        self._root = Path(root) if root is not None else (Path(data_root) if data_root else None)
        self.progress = progress
        self.setting = setting

    @functools.cached_property
    def root(self) -> Path:
        if self._root is not None:
            return self._root
        return _default_world(self.setting, self.progress)

    @functools.cached_property
    def config(self):
        """The root's :class:`~bevkit.data.synthetic.WorldConfig`, None if it is not a synthetic world."""
        from bevkit.data.synthetic.pretraining import world_config_of

        return world_config_of(self.root)

    @property
    def is_demo(self) -> bool:
        """Whether the run reads its setting's default world (no ``data.root``, and that world is there)."""
        from bevkit.data.synthetic import PON_WORLD, world_is_current

        world = PON_WORLD if self.setting == "pon" else None  # None: the demo world's config
        return self.data_root is None and world_is_current(self.root, world)


def _wants_standin(key: str, value: str | None, world: _RunWorld) -> bool:
    """Whether ``key=value`` (``auto``, ``synthetic``, ``random`` or None) asks for the stand-in."""
    if value == "synthetic":
        if world.config is None:
            raise ConfigError(
                f"{key}=synthetic pre-trains on a bevkit synthetic world, but {world.root} is not one; "
                f"use {key}=random, or give a local weights file"
            )
        return True
    if value != "auto":
        return False
    if world.is_demo:
        return True
    if world.config is not None:  # another synthetic world: say how to get a stand-in for it
        notice = (
            f"{key}=auto loads no stand-in on {world.root}, which is not the default demo world; "
            f"{key}=synthetic pre-trains one for this synthetic world (once, cached)"
        )
        if notice not in _logged_notices:
            _logged_notices.add(notice)
            logger.info(notice)
    return False


def _standin_spec(kind: str, preset: str):
    from bevkit.pretrain import TeacherSpec

    if kind != "teacher":
        raise ValueError(f"PRETRAINED_WEIGHTS names stand-in kind {kind!r}; transforms may use 'teacher'")
    return TeacherSpec(preset)


def _resolve_transform_weights(
    transform_name: str, transform_config, world: _RunWorld, protocol, progress: bool, device=None
) -> tuple[Any, dict[str, str]]:
    """The transform's config with its ``PRETRAINED_WEIGHTS`` fields resolved, and their records.

    A transform's ``Config`` declares ``PRETRAINED_WEIGHTS = {field: (kind, preset field)}``; each
    such field holds a local file, None, ``"auto"`` or ``"synthetic"``.
    """
    from bevkit.transforms.registry import get_transform_class

    cls = get_transform_class(transform_name)
    config = cls.make_config(transform_config)
    declared = getattr(cls.Config, "PRETRAINED_WEIGHTS", None) or {}
    changes: dict[str, str | None] = {}
    record: dict[str, str] = {}
    for name, (kind, preset_field) in declared.items():
        value = getattr(config, name)
        if value not in (None, "auto", "synthetic"):
            record[f"transform.{name}"] = f"file:{value}"
            continue
        changes[name], record[f"transform.{name}"] = None, "none"
        if _wants_standin(f"transform.{name}", value, world):
            from bevkit.pretrain import ensure_pretrained

            spec = _standin_spec(kind, getattr(config, preset_field))
            built = ensure_pretrained(spec, world.config, protocol, progress=progress, device=device)
            changes[name], record[f"transform.{name}"] = str(built.path), built.label
    return (dataclasses.replace(config, **changes) if changes else config), record


def standin_protocol(cfg: RunConfig):
    """The image pipeline the run's stand-ins are pre-trained under (part of their cache key).

    The run's protocol in the surround setting. In ``setting=pon``, the surround default
    (224 x 480 crops at 0.6x): PON resizes whole images, which a crop-based pre-training cannot
    follow, and a convolutional backbone takes any size (docs/pretraining.md).
    """
    from bevkit.data.protocol import Protocol

    return Protocol() if cfg.setting == "pon" else cfg.data.protocol


def resolve_init(
    cfg: RunConfig, *, root: str | Path | None = None, backbone: bool = True, progress: bool = True
) -> ModelInit:
    """Resolve ``model.backbone.init`` / ``weights`` and the transform's pre-trained weight fields.

    - A file (``model.backbone.weights``, or a path in a transform's weight field) always wins.
    - ``synthetic``: the stand-in pre-trained on the run's pretraining world, built on first use
      (logged, with a progress bar; minutes, once). A root that is not a synthetic world is a
      :class:`~.schema.ConfigError`.
    - ``auto``: ``synthetic`` on the default demo world (``data.root`` unset), else random / none.
    - ``random`` (backbone), None (transform fields): nothing is loaded.

    Args:
        cfg: the run config.
        root: the run's data root when already resolved (else resolved here only if needed).
        backbone: False skips the backbone (a checkpoint about to be loaded holds its weights).
        progress: tqdm bars while a stand-in is built.
    """
    world = _RunWorld(cfg.data.root, root, progress, cfg.setting)
    b = cfg.model.backbone
    record: dict[str, str] = {}
    weights = None
    if backbone:
        if b.weights:
            weights, record["model.backbone"] = b.weights, f"file:{b.weights}"
        elif _wants_standin("model.backbone.init", b.init, world):
            from bevkit.pretrain import BackboneSpec, ensure_pretrained

            spec = BackboneSpec(b.name, b.out_channels, b.stride)
            device = select_device(cfg.train.device)
            protocol = standin_protocol(cfg)
            built = ensure_pretrained(spec, world.config, protocol, progress=progress, device=device)
            weights, record["model.backbone"] = str(built.path), built.label
        else:
            record["model.backbone"] = "random"
    transform_config, transform_record = _resolve_transform_weights(
        cfg.transform_name,
        cfg.transform,
        world,
        standin_protocol(cfg),
        progress,
        select_device(cfg.train.device),
    )
    return ModelInit(weights, transform_config, {**record, **transform_record})


def build_standin(cfg: RunConfig, kind: str, *, progress: bool = True):
    """The synthetic stand-in of ``kind`` that ``cfg`` uses with ``synthetic``, pre-trained if missing.

    ``"backbone"``: ``cfg.model.backbone``'s; ``"teacher"``: the ViT of the transform's
    ``PRETRAINED_WEIGHTS`` teacher field (Splat2BEV: ``transform.teacher_preset``). Returns a
    :class:`bevkit.pretrain.PretrainedFile`. A root that is not a synthetic world, or a
    transform without a teacher, is a :class:`~.schema.ConfigError`.
    """
    from bevkit.pretrain import BackboneSpec, ensure_pretrained
    from bevkit.transforms.registry import get_transform_class

    world = _RunWorld(cfg.data.root, progress=progress, setting=cfg.setting)
    if world.config is None:
        raise ConfigError(
            f"stand-ins are pre-trained on a bevkit synthetic world, but {world.root} is not one; "
            "leave data.root unset (the demo world) or give data.root=<a synthetic world>"
        )
    if kind == "backbone":
        b = cfg.model.backbone
        spec = BackboneSpec(b.name, b.out_channels, b.stride)
    elif kind == "teacher":
        declared = getattr(get_transform_class(cfg.transform_name).Config, "PRETRAINED_WEIGHTS", None) or {}
        presets = [getattr(cfg.transform, p) for k, p in declared.values() if k == "teacher"]
        if not presets:
            raise ConfigError(
                f"transform={cfg.transform_name} has no pre-trained teacher; use transform=splat2bev"
            )
        spec = _standin_spec("teacher", presets[0])
    else:
        raise ConfigError(f"unknown stand-in kind {kind!r}; choose backbone or teacher")
    device = select_device(cfg.train.device)
    return ensure_pretrained(spec, world.config, standin_protocol(cfg), progress=progress, device=device)


# ----------------------------------------------------------------------------- models
def build_model(
    cfg: RunConfig,
    *,
    tasks: list[str] | None = None,
    load_backbone_weights: bool = True,
    init: ModelInit | None = None,
):
    """The :class:`~bevkit.transforms.bev_model.BEVModel` of ``cfg`` (heads for ``tasks``, default cfg's).

    ``init`` is :func:`resolve_init`'s answer for ``cfg``; None resolves it here (which may build a
    synthetic stand-in on first use). ``load_backbone_weights=False`` skips the backbone's
    weights and init: a checkpoint about to be loaded holds every weight, and its run's weight
    file need not exist on this machine.
    """
    from bevkit.transforms.bev_model import build_bev_model

    if init is None:
        init = resolve_init(cfg, backbone=load_backbone_weights)
    return build_bev_model(
        cfg.transform_name,
        init.transform_config if init.transform_config is not None else cfg.transform,
        backbone=cfg.model.backbone.name,
        backbone_weights=init.backbone_weights if load_backbone_weights else None,
        feature_channels=cfg.model.backbone.out_channels,
        feature_stride=cfg.model.backbone.stride,
        bev_width=cfg.model.bev_encoder.width,
        head_channels=cfg.model.heads.hidden_channels,
        **_head_kwargs(cfg.setting, tasks or cfg.tasks),
        grid=cfg.data.grid,
    )


def _head_kwargs(setting: str, tasks: list[str]) -> dict:
    """Per-task heads in the surround setting; PON's one multi-label head over its 14 classes."""
    if setting != "pon":
        return {"tasks": tasks}
    from bevkit.data.pon import PON_CLASSES, PON_PRIORS

    return {"classes": PON_CLASSES, "class_priors": PON_PRIORS}


def build_model_from_dict(config: dict, tasks=None) -> torch.nn.Module:
    """The model that a ``config_to_dict`` dict (a checkpoint's or a result's ``config``) describes.

    The backbone weight file is never read: the checkpoint that goes with ``config`` holds every weight.
    The transform's pre-trained weight fields are resolved as :func:`resolve_init` does (a
    teacher shapes the model: Splat2BEV's feature decoder), from the cache after the training run.
    """
    from bevkit.data.protocol import Protocol
    from bevkit.transforms.bev_model import build_bev_model

    model = nest_model_section(config["model"])
    grid = config["data"]["grid"]
    data = config["data"]
    setting = config.get("setting", "surround")
    protocol = Protocol.from_dict(dict(data["protocol"])) if data.get("protocol") else Protocol()
    transform_config, _ = _resolve_transform_weights(
        config["transform_name"],
        config.get("transform") or None,
        _RunWorld(data.get("root"), setting=setting),
        Protocol() if setting == "pon" else protocol,
        progress=True,
    )
    return build_bev_model(
        config["transform_name"],
        transform_config,
        backbone=model["backbone"]["name"],
        backbone_weights=None,
        feature_channels=model["backbone"]["out_channels"],
        feature_stride=model["backbone"]["stride"],
        bev_width=model["bev_encoder"]["width"],
        head_channels=model["heads"].get("hidden_channels"),
        **_head_kwargs(setting, parse_tasks(tasks or config["task"])),
        grid=BEVGrid(
            x_bounds=tuple(grid["x_bounds"]),
            y_bounds=tuple(grid["y_bounds"]),
            resolution=grid["resolution"],
            z_bounds=tuple(grid["z_bounds"]),
        ),
    )


def select_device(spec: str = "auto", local_rank: int = 0) -> torch.device:
    """``"auto"``: this local rank's GPU when CUDA is available, else the CPU; else ``torch.device(spec)``.

    A device that is not there is a :class:`~bevkit.errors.UserInputError` naming the fix.
    """
    if spec == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    try:
        device = torch.device(spec)
    except RuntimeError:
        raise UserInputError(
            f"train.device={spec!r} is not a device; use auto, cpu, cuda or cuda:N"
        ) from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserInputError(
            f"train.device={spec} but CUDA is not available here; use train.device=cpu or train.device=auto"
        )
    if device.type not in ("cpu", "cuda"):
        raise UserInputError(f"train.device={spec!r}: bevkit runs on cpu or cuda; use auto, cpu or cuda:N")
    return device
