"""Reading and writing torch checkpoint files: atomic writes, ``weights_only=True`` reads, one-line errors."""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path

import torch

from bevkit.errors import UserInputError

from .atomic import atomic_write

__all__ = ["CheckpointError", "file_sha256", "read_torch_file", "save_torch_atomic"]


class CheckpointError(UserInputError):
    """A checkpoint that is missing, unreadable or belongs to another model."""


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """The sha256 hex digest of a file's bytes (read in ``chunk``-byte blocks): which weights a run used."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def save_torch_atomic(path: str | Path, payload: dict) -> Path:
    """``torch.save(payload)`` to ``path`` atomically: an interrupted write keeps the previous file."""
    with atomic_write(path, "wb") as fh:
        torch.save(payload, fh)
    return Path(path)


def read_torch_file(path: str | Path, *, map_location="cpu", what: str = "checkpoint") -> object:
    """``torch.load(path, weights_only=True)``, or a :class:`CheckpointError` that says what to do.

    bevkit writes only plain tensors and JSON-like values, so a file that needs full unpickling is
    not one of bevkit's: the error says so and never suggests ``weights_only=False``.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(
            f"{what} {path} does not exist; give the path of a .pt written by "
            "bevkit train (runs/<name>/checkpoints/last.pt)"
        )
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - whatever the unpickler trips on, the file is not usable
        # torch's own message advises weights_only=False, which would run arbitrary code: not passed on.
        reason = (
            "it holds objects other than tensors"
            if isinstance(e, pickle.UnpicklingError)
            else "it is truncated or not a torch file"
        )
        raise CheckpointError(
            f"{what} {path} could not be read ({reason}, {type(e).__name__}); it is not a complete "
            "bevkit checkpoint: re-run the training that wrote it, or point at another file"
        ) from None
