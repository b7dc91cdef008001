"""Checkpoints: written atomically, loaded with ``weights_only=True``, checked against the run.

A checkpoint is a plain dict of tensors and JSON-like values (no pickled classes), so
``torch.load(path, weights_only=True)`` reads it:

``{"format": 1, "bevkit_version", "transform", "config" (dict), "fingerprint", "protocol" (dict),
"stage", "stage_index", "epoch" (completed epochs in the stage), "step" (global optimiser steps),
"init" (what the pre-trained parts started from), "notes" (the transform's run notes), "model",
"optimizer", "scheduler", "scaler", "rng", "metrics", "finished_stage" (bool)}``
"""

from __future__ import annotations

import random
from pathlib import Path

import torch

import bevkit
from bevkit.io.checkpoint import CheckpointError, read_torch_file, save_torch_atomic

__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "latest_checkpoint",
    "rng_state",
    "restore_rng_state",
    "CHECKPOINT_FORMAT",
]

CHECKPOINT_FORMAT = 1


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "python": list(_flatten_py_state(random.getstate()))}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _flatten_py_state(s):
    version, internal, gauss = s
    return [version, list(internal), gauss]


def restore_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` to ``path`` atomically: a temporary file in the same folder, then a rename.

    An interrupted write leaves the previous checkpoint intact.
    """
    payload = {"format": CHECKPOINT_FORMAT, "bevkit_version": bevkit.__version__, **payload}
    return save_torch_atomic(path, payload)


def load_checkpoint(
    path: str | Path,
    *,
    expect_transform: str | None = None,
    expect_fingerprint: str | None = None,
    map_location="cpu",
) -> dict:
    """Load a bevkit checkpoint with ``weights_only=True`` and check it matches the run.

    Raises :class:`CheckpointError` with a one-line message when the file is missing, not a
    bevkit checkpoint, of another transform, or of another model configuration.
    """
    path = Path(path)
    ckpt = read_torch_file(path, map_location=map_location)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path} is not a bevkit checkpoint of format {CHECKPOINT_FORMAT} "
            f"(found format {ckpt.get('format') if isinstance(ckpt, dict) else None})"
        )
    if expect_transform is not None and ckpt["transform"] != expect_transform:
        raise CheckpointError(
            f"checkpoint {path} is of transform {ckpt['transform']!r}, not {expect_transform!r}; "
            f"use transform={ckpt['transform']} or another out_dir / train.resume=never"
        )
    if expect_fingerprint is not None and ckpt["fingerprint"] != expect_fingerprint:
        raise CheckpointError(
            f"checkpoint {path} was written for another model configuration (fingerprint "
            f"{ckpt['fingerprint']} vs {expect_fingerprint}: task, model.* or transform.* differ); "
            "use the same settings, another train.out_dir, or train.resume=never"
        )
    return ckpt


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The ``last.pt`` checkpoint of a run directory, if there is one."""
    p = Path(run_dir) / "checkpoints" / "last.pt"
    return p if p.is_file() else None
