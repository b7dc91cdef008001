"""Turning a transform's stage list into frozen modules and optimiser parameter groups."""

from __future__ import annotations

from dataclasses import replace

import torch

from bevkit.config import ConfigError

__all__ = ["resolve_stages", "configure_stage", "apply_frozen_modes"]


def resolve_stages(stages, train_cfg) -> list:
    """Fill the trainer defaults (``lr``/``epochs`` of ``None``) and keep the stages ``train.stages`` names.

    Every stage's epochs are multiplied by ``train_cfg.epochs_scale`` (1 unless a time budget set it).

    The order of the transform's schedule is kept whatever order the user lists them in.
    """
    filled = []
    for s in stages:
        lr = {k: (train_cfg.lr if v is None else v) for k, v in s.lr.items()}
        lr.setdefault("default", train_cfg.lr)
        epochs = train_cfg.epochs if s.epochs is None else s.epochs
        filled.append(replace(s, lr=lr, epochs=epochs * train_cfg.epochs_scale))
    if train_cfg.stages is None:
        return filled
    names = [s.name for s in filled]
    unknown = [n for n in train_cfg.stages if n not in names]
    if unknown:
        raise ConfigError(
            f"train.stages names unknown stage(s) {unknown}; this transform's stages are {names}"
        )
    chosen = [s for s in filled if s.name in train_cfg.stages]
    if not chosen:
        raise ConfigError(f"train.stages is empty; choose from {names}")
    return chosen


def configure_stage(model: torch.nn.Module, stage) -> list[dict]:
    """Freeze everything outside ``stage.trainable`` and group the rest by learning rate.

    ``stage`` must be resolved (:func:`resolve_stages`): every learning rate is a number.

    Returns AdamW parameter groups, one per learning rate. Call :func:`apply_frozen_modes`
    after every ``model.train()`` so frozen modules also keep their batch-norm statistics.
    """
    groups: dict[float, list] = {}
    n_train = 0
    for name, p in model.named_parameters():
        trainable = stage.is_trainable(name)
        p.requires_grad_(trainable)
        if trainable:
            groups.setdefault(stage.lr_for(name), []).append(p)
            n_train += 1
    if n_train == 0:
        raise ValueError(f"stage {stage.name!r} trains nothing: no parameter matches {stage.trainable}")
    return [{"params": ps, "lr": lr, "initial_lr": lr} for lr, ps in sorted(groups.items())]


def apply_frozen_modes(model: torch.nn.Module) -> None:
    """Put every module whose parameters are all frozen in eval mode.

    A frozen generator must not drift through batch-norm running statistics or dropout.
    """
    for module in model.modules():
        params = list(module.parameters())
        if params and not any(p.requires_grad for p in params):
            module.eval()
