"""Read a checkpoint written by ``bevkit train`` and the run config it carries, with eval overrides on top.

Evaluation knows no trainer: a checkpoint is a plain dict (``transform``, ``config``, ``model``,
``stage``, ``step``, ``finished_stage``), and its ``config`` is the run's ``config_to_dict``.
"""

from __future__ import annotations

import json
from pathlib import Path

from bevkit.config import ConfigError, RunConfig, build_config
from bevkit.errors import UserInputError
from bevkit.io.checkpoint import CheckpointError, read_torch_file

__all__ = [
    "CHECKPOINT_KEYS",
    "EVAL_OVERRIDE_PREFIXES",
    "EvalError",
    "config_from_checkpoint",
    "read_checkpoint",
    "split_checkpoint_override",
]

#: Overrides ``bevkit eval`` accepts: the data and protocol, the task subset, the device.
EVAL_OVERRIDE_PREFIXES = ("data.", "task", "train.device")
CHECKPOINT_KEYS = ("transform", "config", "model", "stage", "step", "finished_stage")


class EvalError(UserInputError):
    """Bad input to evaluation (checkpoint, override, task); the message is one line and says what to do."""


def split_checkpoint_override(overrides) -> tuple[str | None, list[str]]:
    """``["checkpoint=a.pt", "data.root=x"]`` -> ``("a.pt", ["data.root=x"])``."""
    checkpoint, rest = None, []
    for item in overrides or ():
        if item.split("=", 1)[0].strip() in ("checkpoint", "ckpt"):
            checkpoint = item.split("=", 1)[1] if "=" in item else ""
        else:
            rest.append(item)
    return checkpoint, rest


def read_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Load a bevkit checkpoint with ``torch.load(weights_only=True)``; :class:`EvalError` if it is not."""
    path = Path(path)
    if not path.is_file():
        raise EvalError(
            f"checkpoint {path} does not exist; give checkpoint=<a .pt written by bevkit train, "
            "e.g. runs/<name>/checkpoints/last.pt>"
        )
    try:
        ckpt = read_torch_file(path, map_location=map_location)
    except CheckpointError as e:  # one message for train and eval, without torch's weights_only advice
        raise EvalError(str(e)) from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise EvalError(
            f"{path} is not a bevkit checkpoint (missing {missing}); evaluate a file written by bevkit train"
        )
    return ckpt


def _yaml_value(v) -> str:
    # Values as OmegaConf's dotlist parser reads them back unchanged.
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v:
            return ".nan"
        if v in (float("inf"), float("-inf")):
            return ".inf" if v > 0 else "-.inf"
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def _dotlist(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _dotlist(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}={_yaml_value(v)}"


def _check_eval_overrides(overrides: list[str]) -> None:
    for item in overrides:
        key = item.split("=", 1)[0].strip().lstrip("+")
        if not any(key == p or key.startswith(p) for p in EVAL_OVERRIDE_PREFIXES):
            raise EvalError(
                f"bevkit eval cannot override {key!r}: it defines the checkpoint's model or training; "
                "eval accepts data.* (data, input size, data.protocol.min_visibility), task=<subset> "
                "and train.device"
            )


def config_from_checkpoint(saved: dict, overrides=()) -> RunConfig:
    """The run config of a checkpoint (its saved ``config_to_dict``) with evaluation ``overrides`` on top.

    Only :data:`EVAL_OVERRIDE_PREFIXES` may be overridden; ``task`` must be a subset of the
    checkpoint's tasks. Anything else raises :class:`EvalError` naming what is allowed.
    """
    overrides = list(overrides or ())
    _check_eval_overrides(overrides)
    d = dict(saved)
    head = [f"transform={d.pop('transform_name')}", f"preset={d.pop('preset', 'cpu')}"]
    items = [*head, f"setting={d.pop('setting', 'surround')}", *_dotlist(d)]
    try:
        cfg = build_config(items + overrides)
    except ConfigError as e:
        raise EvalError(str(e)) from None
    saved_tasks = build_config(items).tasks
    extra = [t for t in cfg.tasks if t not in saved_tasks]
    if extra:
        raise EvalError(
            f"task(s) {extra} are not predicted by this checkpoint, which was trained on {saved_tasks}; "
            f"evaluate a subset, e.g. task={','.join(saved_tasks)}"
        )
    return cfg
