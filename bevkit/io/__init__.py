"""Atomic file writes and inter-process locks, used by every layer of bevkit.

Every checkpoint, cache entry, result, table, picture and config that bevkit writes goes
through :func:`atomic_write`: the bytes go to a temporary file in the destination's folder,
are flushed and fsync'ed, get the permissions a plain ``open`` would give them, and are
renamed over the destination with ``os.replace``. A reader therefore sees either the old
file or the complete new one, never a half-written one, whatever kills the writer.
"""

from .atomic import atomic_write, json_safe, write_bytes_atomic, write_json_atomic, write_text_atomic
from .checkpoint import CheckpointError, file_sha256, read_torch_file, save_torch_atomic
from .lock import exclusive_lock

__all__ = [
    "CheckpointError",
    "file_sha256",
    "read_torch_file",
    "save_torch_atomic",
    "atomic_write",
    "exclusive_lock",
    "json_safe",
    "write_bytes_atomic",
    "write_json_atomic",
    "write_text_atomic",
]
