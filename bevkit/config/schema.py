"""Typed run configuration: dataclasses merged with OmegaConf dotlist overrides.

``bevkit train transform=lss data.root=/data/nuscenes task=vehicle train.epochs=2`` becomes a
:class:`RunConfig`. ``transform=NAME`` selects a registered transform; ``transform.KEY=VALUE``
sets a field of that transform's own config dataclass. A key that does not exist is an
error naming the valid keys, never a silent default.

Presets (``preset=cpu`` by default, or ``preset=paper``) are plain override lists applied
before the user's overrides, so every value a run used is visible in its saved config.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, ValidationError

from bevkit.data.protocol import Protocol
from bevkit.errors import UserInputError
from bevkit.geometry import BEVGrid

__all__ = [
    "ConfigError",
    "DataConfig",
    "ModelConfig",
    "BackboneConfig",
    "BACKBONE_INITS",
    "BEVEncoderConfig",
    "HeadsConfig",
    "LEGACY_MODEL_KEYS",
    "nest_model_section",
    "flat_model_section",
    "ADDED_TRANSFORM_FIELDS",
    "without_added_transform_defaults",
    "LossConfig",
    "TrainConfig",
    "RunConfig",
    "PRESETS",
    "SETTINGS",
    "PON_TASK",
    "setting_items",
    "TASK_ALIASES",
    "parse_tasks",
    "build_config",
    "config_to_dict",
    "config_fingerprint",
    "config_to_yaml",
    "parse_every",
]

TASK_ALIASES = {"ped": "pedestrian", "veh": "vehicle", "car": "vehicle"}


class ConfigError(UserInputError):
    """A bad override: unknown key, wrong type or bad value. The message says what to do."""


@dataclass
class DataConfig:
    root: str | None = None  # None: the synthetic demo world, generated on first use
    version: str | None = None  # None: the one version folder under root (an error lists several)
    train_split: str = "train"
    val_split: str = "val"
    augment: bool = True  # training split only; evaluation never augments
    # None: what the transform asks for (exact on the synthetic world, lidar on nuScenes) or nothing;
    # "none", "exact", "lidar" or "dir:<path>" to choose.
    depth_source: str | None = None
    cache_dir: str | None = None
    num_workers: int = 2
    batch_size: int = 2
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    protocol: Protocol = field(default_factory=Protocol)
    grid: BEVGrid = field(default_factory=BEVGrid)


#: ``model.backbone.init`` values: ``auto`` = ``synthetic`` on the default demo world, else ``random``;
#: ``synthetic`` = the stand-in pre-trained on the run's pretraining world (docs/pretraining.md).
BACKBONE_INITS = ("auto", "random", "synthetic")


@dataclass
class BackboneConfig:
    """The shared image backbone and neck (``bevkit.models.build_backbone``)."""

    name: str = "tiny"  # a preset: tiny, efficientnet_b4, resnet101 (timm)
    weights: str | None = None  # a local weights file (takes precedence over init); nothing is downloaded
    out_channels: int = 64  # channels of the fused feature map the view transform reads
    stride: int = 8  # its stride in image pixels (LSS's paper: 16)
    init: str = "auto"  # without weights: auto, random or synthetic (BACKBONE_INITS)
    # What the backbone started from, written by the trainer into config.json and checkpoints (and so
    # into every eval result): "random", "synthetic:<key>" or "file:<path>". Not an input (the trainer
    # overwrites it) and not hashed: a run's keys are those of what was asked for.
    init_resolved: str | None = None
    # The sha256 of the weights file it loaded (None: random), written beside init_resolved and not
    # hashed either: a stand-in rebuilt on another machine keeps its key but not always its bytes.
    init_sha256: str | None = None


@dataclass
class BEVEncoderConfig:
    """The shared BEV encoder (``bevkit.models.BEVEncoder``)."""

    width: int = 64


@dataclass
class HeadsConfig:
    """The per-task heads (``bevkit.models.BEVHeads``)."""

    hidden_channels: int | None = None  # None: the BEV encoder's output width


@dataclass
class ModelConfig:
    """Everything around the view transform, one sub-group per part of ``bevkit/models``."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    bev_encoder: BEVEncoderConfig = field(default_factory=BEVEncoderConfig)
    heads: HeadsConfig = field(default_factory=HeadsConfig)


#: The flat ``model.*`` keys before the sub-groups, and where they live now. Old keys keep
#: working on the command line, and saved configs in the old form (checkpoints, results) are read.
LEGACY_MODEL_KEYS = {
    "backbone": ("backbone", "name"),
    "backbone_weights": ("backbone", "weights"),
    "feature_channels": ("backbone", "out_channels"),
    "feature_stride": ("backbone", "stride"),
    "bev_width": ("bev_encoder", "width"),
}


def nest_model_section(model: dict) -> dict:
    """A saved ``model`` section in either form -> the sub-group form (a new dict)."""
    if isinstance(model.get("backbone"), dict):
        return copy.deepcopy(model)
    nested: dict = {"backbone": {}, "bev_encoder": {}, "heads": {"hidden_channels": None}}
    for old, (group, name) in LEGACY_MODEL_KEYS.items():
        if old in model:
            nested[group][name] = model[old]
    return nested


def flat_model_section(model: dict) -> dict:
    """A saved ``model`` section in either form -> the flat form of bevkit before the sub-groups.

    Config fingerprints and run keys hash this form, so the checkpoints and results written
    before the sub-groups existed keep their identity. A setting the flat form did not have
    (``heads.hidden_channels``, ``backbone.init``) is hashed only when it is not at its default;
    ``backbone.init_resolved`` and ``backbone.init_sha256`` record what a run did, never hashed.
    """
    nested = nest_model_section(model)
    flat = {old: nested.get(group, {}).get(name) for old, (group, name) in LEGACY_MODEL_KEYS.items()}
    hidden = nested.get("heads", {}).get("hidden_channels")
    if hidden is not None:
        flat["heads.hidden_channels"] = hidden
    init = nested.get("backbone", {}).get("init", "auto")
    if init != "auto":
        flat["backbone.init"] = init
    return flat


@dataclass
class TrainConfig:
    epochs: int = 6
    optimizer: str = "adamw"  # "adamw" or "sgd" (momentum 0.9)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    schedule: str = "onecycle"  # "onecycle", "cosine" or "constant"
    warmup_pct: float = 0.1
    grad_clip: float = 5.0
    accumulate: int = 1  # micro-batches per optimiser step
    amp: str = "auto"  # "auto" (bf16/fp16 on CUDA only), "off"
    seed: int = 0
    deterministic: bool = False
    device: str = "auto"  # "auto", "cpu", "cuda", "cuda:1", ...
    out_dir: str | None = None  # None: runs/<transform>-<task>
    resume: str = "auto"  # "auto" (latest checkpoint in out_dir), "never", or a checkpoint path
    # A fresh run's model starts from another run's checkpoint (every tensor whose name and shape
    # match; bevkit.train.init_from). None: the usual initialisation. A resume takes precedence.
    init_from: str | None = None
    stages: list[str] | None = None  # a subset of the transform's stages, e.g. [head,joint]
    val_every: int = 1  # epochs; 0 = at the end of each stage only (what bevkit compare uses)
    log_every: int = 10  # steps between metrics.csv / TensorBoard rows of the training loss
    # A mid-epoch checkpoint every N steps ("500") or minutes of wall time ("10min"); "off" for none.
    # Epoch ends and Ctrl-C always save. Resume restarts from the exact step.
    checkpoint_every: str = "10min"
    # The transform's pictures (Splat2BEV: re-rendered views, BEV splat) every N steps; 0 = stage ends only.
    pictures_every: int = 0
    max_steps_per_epoch: int | None = None
    # Every stage's epochs times this (the stage ratios kept). A time budget raises it when its
    # minutes hold more than one pass over the training set per epoch (bevkit compare --budget).
    epochs_scale: int = 1
    # What the run's length was set by, recorded only (the trainer follows epochs and max_steps_per_epoch):
    # "steps" (equal optimisation steps) or "time=<M>min" (bevkit compare --budget time=M chose the steps).
    budget: str = "steps"
    tensorboard: bool = True
    progress: bool = True


@dataclass
class LossConfig:
    """Weights of the shared BEV loss (``bevkit.losses.bev_loss``); the defaults are the paper's."""

    focal: float = 1.0
    center: float = 2.0
    offset: float = 0.1
    focal_gamma: float = 2.0
    focal_alpha: float = -1.0  # negative: no alpha weighting
    # PON's setting (setting=pon): "pon_bce" (PON's class-balanced BCE, its default) or "focal"
    # (a sigmoid focal loss per class, with focal_gamma and focal_alpha); bevkit.losses.multiclass.
    multiclass: str = "pon_bce"


@dataclass
class RunConfig:
    transform_name: str = "lss"
    preset: str = "cpu"
    # "surround" (six cameras, the ego-frame grid, per-task heads: the Splat2BEV paper's first
    # table) or "pon" (PON's monocular multi-class setting, its second table; docs/protocol.md).
    setting: str = "surround"
    task: str = "vehicle"  # comma-separated; aliases: ped -> pedestrian; "pon" in setting=pon
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    transform: Any = MISSING  # the selected transform's own config dataclass

    @property
    def tasks(self) -> list[str]:
        return parse_tasks(self.task)


# Presets are data: override lists applied under the user's overrides.
PRESETS: dict[str, list[str]] = {
    # Sized for a 2-core laptop or CI: a baseline learns a clearly non-zero vehicle IoU in minutes.
    # A 32-wide BEV encoder costs a third of a 64-wide one at 200 x 200 (docs/models.md).
    "cpu": ["model.bev_encoder.width=32", "train.epochs=4"],
    # The paper's setting: 224x480, EfficientNet-b4 class backbone, 128-wide BEV features.
    "paper": [
        "model.backbone.name=efficientnet_b4",
        "model.backbone.out_channels=128",
        "model.bev_encoder.width=128",
        "train.lr=3e-4",
        "train.epochs=20",
        "data.batch_size=4",
        "data.num_workers=8",
    ],
}


#: ``setting`` values (docs/protocol.md).
SETTINGS = ("surround", "pon")
#: The one task of ``setting=pon``: PON's 14 classes through one multi-label head.
PON_TASK = "pon"


def setting_items(setting: str, preset: str) -> list[str]:
    """The overrides a setting applies under the user's (after the preset): PON's grid, input, splits.

    PON's setting: the camera-plane grid of :class:`bevkit.data.pon.PONGrid`, PON's splits (on a
    synthetic world, its own train and val stand in for them), no augmentation (PON trains
    without), and the input size: PON's 600 x 800 under ``preset=paper``, 240 x 320 (the same
    aspect at 0.4x) under ``preset=cpu``.
    """
    if setting not in SETTINGS:
        raise ConfigError(f"unknown setting {setting!r}; choose one of {', '.join(SETTINGS)}")
    if setting == "surround":
        return []
    from bevkit.data.pon import PONGrid

    g = PONGrid().as_bev_grid()
    size = "[600,800]" if preset == "paper" else "[240,320]"
    return [
        f"task={PON_TASK}",
        f"data.grid.x_bounds=[{g.x_bounds[0]},{g.x_bounds[1]}]",
        f"data.grid.y_bounds=[{g.y_bounds[0]},{g.y_bounds[1]}]",
        f"data.grid.resolution={g.resolution}",
        f"data.grid.z_bounds=[{g.z_bounds[0]},{g.z_bounds[1]}]",
        f"data.protocol.input_size={size}",
        "data.train_split=pon_train",
        "data.val_split=pon_val",
        "data.augment=false",
    ]


def parse_tasks(spec: str | list[str]) -> list[str]:
    """``"vehicle,ped"`` -> ``["vehicle", "pedestrian"]``; order kept, duplicates dropped."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for item in items:
        name = TASK_ALIASES.get(item.strip(), item.strip())
        if name and name not in out:
            out.append(name)
    if not out:
        raise ConfigError("task is empty: give e.g. task=vehicle or task=vehicle,pedestrian,lane")
    return out


def _split_overrides(overrides: list[str]) -> tuple[str | None, str | None, str | None, list[str]]:
    transform = preset = setting = None
    rest = []
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not KEY=VALUE (e.g. train.epochs=2)")
        key, value = item.split("=", 1)
        key = key.strip().lstrip("+")
        if key.startswith("model.") and key[len("model.") :] in LEGACY_MODEL_KEYS:
            key = "model." + ".".join(LEGACY_MODEL_KEYS[key[len("model.") :]])
        if key in ("transform", "transform_name"):
            transform = value.strip()
        elif key == "preset":
            preset = value.strip()
        elif key == "setting":
            setting = value.strip()
        else:
            rest.append(f"{key}={value}")
    return transform, preset, setting, rest


def _valid_keys(node, prefix: str = "") -> list[str]:
    keys = []
    for k in node.keys() if hasattr(node, "keys") else []:
        v = node._get_node(k)
        full = f"{prefix}{k}"
        if OmegaConf.is_dict(v):
            keys.extend(_valid_keys(v, full + "."))
        else:
            keys.append(full)
    return keys


def build_config(overrides: list[str] | None = None, transform_config_cls: type | None = None) -> RunConfig:
    """Merge ``overrides`` (dotlist) over the defaults and the preset; return a typed :class:`RunConfig`.

    ``transform_config_cls`` is the selected transform's config dataclass; by default it is
    looked up in the registry from ``transform=NAME``.
    """
    overrides = list(overrides or [])
    transform, preset, setting, rest = _split_overrides(overrides)
    preset = preset or "cpu"
    setting = setting or "surround"
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    preset_items = [o for o in PRESETS[preset] if not o.startswith("transform=")]
    transform = transform or "lss"
    if transform_config_cls is None:
        from bevkit.transforms.registry import get_transform_class

        transform_config_cls = get_transform_class(transform).Config

    base = OmegaConf.structured(RunConfig(transform_name=transform, preset=preset, setting=setting))
    base.transform = OmegaConf.structured(transform_config_cls)
    OmegaConf.set_struct(base, True)
    preset_items += _transform_preset_items(transform, preset, transform_config_cls)
    merged = base
    setting_list = setting_items(setting, preset) + _transform_setting_items(setting, transform_config_cls)
    sources = (("preset " + preset, preset_items), ("setting " + setting, setting_list))
    for source, items in (*sources, ("override", rest)):
        for item in items:
            merged = _merge_one(merged, item, source)
    cfg = OmegaConf.to_object(merged)
    _validate(cfg)
    return cfg


def _validate(cfg: RunConfig) -> None:
    """Every check that needs no data or model, so that a bad run fails before it writes anything."""
    from bevkit.data.protocol import check_tasks

    tasks = parse_tasks(cfg.task)
    if cfg.setting == "pon" or PON_TASK in tasks:
        if cfg.setting != "pon" or tasks != [PON_TASK]:
            raise ConfigError(
                f"task={cfg.task} with setting={cfg.setting}: PON's multi-class task is setting=pon's "
                "only task; give setting=pon alone, or a surround task (vehicle, pedestrian, lane)"
            )
    else:
        check_tasks(tasks)
    if cfg.train.stages is not None:
        cfg.train.stages = list(cfg.train.stages)
    cfg.data.protocol.validate()
    parse_every(cfg.train.checkpoint_every)
    for key in ("epochs", "epochs_scale", "log_every", "accumulate"):
        if getattr(cfg.train, key) < 1:
            raise ConfigError(f"train.{key}={getattr(cfg.train, key)} must be at least 1")
    if cfg.train.val_every < 0:
        raise ConfigError(f"train.val_every={cfg.train.val_every}: give epochs, or 0 for stage ends only")
    if cfg.train.pictures_every < 0:
        raise ConfigError(f"train.pictures_every={cfg.train.pictures_every}: give a step count, or 0 for off")
    if cfg.loss.multiclass not in ("pon_bce", "focal"):
        raise ConfigError(f"loss.multiclass={cfg.loss.multiclass!r}; choose one of pon_bce, focal")
    for key, choices in (
        ("optimizer", ("adamw", "sgd")),
        ("schedule", ("onecycle", "cosine", "constant")),
        ("amp", ("auto", "off")),
    ):
        if getattr(cfg.train, key) not in choices:
            raise ConfigError(f"train.{key}={getattr(cfg.train, key)!r}; choose one of {', '.join(choices)}")
    if cfg.data.batch_size < 1:
        raise ConfigError(f"data.batch_size={cfg.data.batch_size} must be at least 1")
    if cfg.model.backbone.init not in BACKBONE_INITS:
        raise ConfigError(
            f"model.backbone.init={cfg.model.backbone.init!r}; choose one of {', '.join(BACKBONE_INITS)} "
            "(or give model.backbone.weights=<a local file>)"
        )


def parse_every(spec: str) -> tuple[str, float]:
    """A ``train.checkpoint_every`` value as ``(kind, amount)``.

    ``"500"`` -> ``("steps", 500)``, ``"10min"`` -> ``("minutes", 10.0)``, ``"off"`` or ``"0"`` -> off.
    """
    text = str(spec).strip().lower()
    if text in ("off", "false", "0", "none", "never", ""):  # OmegaConf reads a bare off as False
        return "off", 0
    try:
        if text.endswith("min"):
            minutes = float(text[:-3])
            if minutes > 0:
                return "minutes", minutes
        elif int(text) > 0:
            return "steps", int(text)
    except ValueError:
        pass
    raise ConfigError(
        f"train.checkpoint_every={spec!r}: give a step count (500), minutes of wall time (10min) or off"
    )


def config_to_yaml(cfg: RunConfig) -> str:
    """The fully resolved config as YAML: every key with its value (what ``bevkit train --cfg`` prints)."""
    return OmegaConf.to_yaml(OmegaConf.create(config_to_dict(cfg)))


def _transform_preset_items(transform: str, preset: str, config_cls: type) -> list[str]:
    # A transform may ship per-preset defaults as a ClassVar ``PRESETS = {"cpu": [...], ...}`` on its Config.
    table = getattr(config_cls, "PRESETS", None) or {}
    return [f"transform.{item}" for item in table.get(preset, [])]


def _transform_setting_items(setting: str, config_cls: type) -> list[str]:
    # A transform may need other defaults in a setting: ClassVar ``SETTINGS = {"pon": [...]}`` on its
    # Config (BEVFormer: one camera embedding, as PON's samples have one camera).
    table = getattr(config_cls, "SETTINGS", None) or {}
    return [f"transform.{item}" for item in table.get(setting, [])]


def _merge_one(cfg, item: str, source: str):
    key = item.split("=", 1)[0]
    try:
        return OmegaConf.merge(cfg, OmegaConf.from_dotlist([item]))
    except (ConfigKeyError, ConfigAttributeError):
        keys = _valid_keys(cfg)
        close = difflib.get_close_matches(key, keys, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        section = key.rsplit(".", 1)[0] if "." in key else ""
        siblings = [k for k in keys if section and k.startswith(section + ".")] or [
            k for k in keys if "." not in k
        ] + sorted({k.split(".")[0] + ".*" for k in keys if "." in k})
        raise ConfigError(
            f"unknown config key {key!r} ({source}){hint} Valid keys here: {', '.join(siblings)}"
        ) from None
    except ValidationError as e:
        # OmegaConf appends full_key / reference_type / object_type lines; the key is in our message already.
        message = str(e.msg if hasattr(e, "msg") else e).split("\n")[0].strip()
        raise ConfigError(f"bad value in {item!r} ({source}): {message}") from None


def config_to_dict(cfg: RunConfig) -> dict:
    """Plain JSON-able dict of a run config (what checkpoints and results record)."""

    def convert(obj):
        if dataclasses.is_dataclass(obj):
            return {f.name: convert(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        if isinstance(obj, (list, tuple)):
            return [convert(v) for v in obj]
        if isinstance(obj, dict):
            return {k: convert(v) for k, v in obj.items()}
        return obj

    return convert(cfg)


# Fields that change what a checkpoint's weights mean; other fields (epochs, workers) may differ on resume.
_MODEL_DEFINING = ("transform_name", "task", "model", "transform")

#: Transform settings added after checkpoints and results existed, with the value every earlier
#: run had: hashed only off it, so adding a setting does not orphan what was measured before it.
ADDED_TRANSFORM_FIELDS = {
    "oracle_geometry": False,
    "loss_gaussian_depth": 0.0,
    "oracle_depth_scale": 1.0,
    "oracle_depth_noise": 0.0,
}


def without_added_transform_defaults(transform: dict | None) -> dict | None:
    """A saved ``transform`` section less the :data:`ADDED_TRANSFORM_FIELDS` at their old value (new dict)."""
    if not isinstance(transform, dict):
        return transform
    return {k: v for k, v in transform.items() if ADDED_TRANSFORM_FIELDS.get(k, object()) != v}


def config_fingerprint(cfg: RunConfig | dict) -> str:
    """A short hash of the fields that define the model's architecture and outputs."""
    d = cfg if isinstance(cfg, dict) else config_to_dict(cfg)
    core = {k: d.get(k) for k in _MODEL_DEFINING}
    core["model"] = flat_model_section(d.get("model") or {})
    core["transform"] = without_added_transform_defaults(core["transform"])
    core["grid"] = d.get("data", {}).get("grid")
    if d.get("setting", "surround") != "surround":  # hashed only off its default: old keys stay
        core["setting"] = d["setting"]
    blob = json.dumps(core, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]
