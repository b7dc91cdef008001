"""``train.init_from``: start a fresh run from another run's weights (fine-tuning, a shared stage).

A resume (``train.resume``) continues *the same* run: its optimiser, schedule and position. An
initialisation starts a *new* run whose model begins at another checkpoint's weights, for example
a pedestrian-only model from a three-head one, or Splat2BEV's ``[head, joint]`` stages from a run's
``stage-pretrain.pt`` (so ablations that differ only after ``pretrain`` share it). The checkpoint
may be of another transform or head set: every tensor whose name and shape match is loaded, the
rest keep their fresh initialisation, and the run logs and records which were kept fresh.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from bevkit.config import ConfigError
from bevkit.io import file_sha256

from .checkpoint import load_checkpoint

__all__ = ["initialise_from"]

logger = logging.getLogger(__name__)


def _fresh_modules(fresh, loaded) -> list[str]:
    """The smallest modules holding only fresh tensors: ``heads.heads.lane`` when the other heads loaded."""
    modules: dict[str, None] = {}
    for name in fresh:
        parts = name.split(".")
        for depth in range(1, len(parts) + 1):
            prefix = ".".join(parts[:depth])
            if depth == len(parts) or not any(k.startswith(prefix + ".") for k in loaded):
                modules[prefix] = None
                break
    return list(modules)


def initialise_from(model: torch.nn.Module, path: str | Path) -> dict:
    """Load every tensor of the checkpoint at ``path`` whose name and shape match ``model``'s.

    Args:
        model: the freshly built model (its state is changed in place).
        path: a bevkit training checkpoint (``checkpoints/*.pt`` of any run).

    Returns:
        The record kept in every checkpoint's ``init`` (``path``, ``sha256``, ``transform``,
        ``stage``, ``step`` of the source; ``loaded``: tensors loaded; ``fresh``: the modules
        left at their initialisation, or ``[]``).

    Raises:
        CheckpointError: the file is missing or not a bevkit checkpoint.
        ConfigError: no tensor of the checkpoint fits the model.
    """
    ckpt = load_checkpoint(path)
    source = ckpt.get("model") if isinstance(ckpt.get("model"), dict) else {}
    own = model.state_dict()
    fits = {k: v for k, v in source.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    if not fits:
        raise ConfigError(
            f"train.init_from={path}: none of its {len(source)} tensors fits this model "
            f"(it is a {ckpt.get('transform')!r} checkpoint); give a checkpoint of a run with the same "
            "backbone or transform"
        )
    model.load_state_dict(fits, strict=False)
    fresh = _fresh_modules([k for k in own if k not in fits], fits)
    if fresh:
        logger.warning(
            "train.init_from: loaded %d of %d tensors from %s; kept fresh: %s",
            len(fits),
            len(own),
            path,
            ", ".join(fresh),
        )
    else:
        logger.info("train.init_from: loaded all %d tensors from %s", len(fits), path)
    return {
        "path": str(path),
        "sha256": file_sha256(path),
        "transform": str(ckpt.get("transform")),
        "stage": str(ckpt.get("stage")),
        "step": int(ckpt.get("step", 0)),
        "loaded": len(fits),
        "fresh": fresh,
    }
