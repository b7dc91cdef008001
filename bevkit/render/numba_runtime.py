"""What every numba kernel in bevkit shares: one lock, torch's thread count, a worker cap, and
the one-time check that decides between a compiled kernel and its torch fallback.

numba's "workqueue" threading layer (the one bevkit picks, below) aborts the process when two
Python threads run parallel kernels at once, so every parallel kernel of bevkit (the
rasteriser's, LSS's interval pooling) runs under the one lock here, with numba's thread count
set to torch's (the benchmarks pin 2). Importing this module does not import numba.

The threading layer is numba's own "workqueue" unless the user names one
(``NUMBA_THREADING_LAYER``) or numba already started one: its "omp" layer is a second OpenMP
pool beside torch's, and on the 2-core dev machine a kernel called between torch ops ran about
1.4x slower under it (the rasteriser's backward 191 ms against 134 ms in back-to-back runs of
the same step; docs/rasteriser.md). The lock already makes workqueue's one limit, no
concurrent launches, harmless.

Every compiled path (the rasteriser, LSS's interval pooling, Simple-BEV's operator builder) is
optional: a :class:`KernelProbe` runs it once per dtype on a tiny input, and a failure (a broken
numba or LLVM) is one warning line, after which the caller takes its torch path for the rest of
the process. A slow kernel is never worth a failed training run.
"""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
from collections.abc import Callable

import numpy as np
import torch

#: Every :class:`KernelProbe` created in this process (one per optional kernel module imported).
PROBES: list[KernelProbe] = []

__all__ = [
    "MAX_WORKERS",
    "PROBES",
    "KernelProbe",
    "as_numpy",
    "kernel_call",
    "prefaulted",
    "ready_all",
    "workers",
]

# Kernels keep one gradient buffer per worker: cap the count so many-core machines stay bounded.
MAX_WORKERS = 8
_LOCK = threading.Lock()


def _choose_threading_layer(numba) -> None:
    """Prefer numba's "workqueue" layer, before any parallel kernel starts one (see the module doc)."""
    from numba.np.ufunc import parallel

    if "NUMBA_THREADING_LAYER" not in os.environ and not parallel._is_initialized:
        numba.config.THREADING_LAYER = "workqueue"


@contextlib.contextmanager
def kernel_call():
    """Hold the kernel lock, with numba's thread count set to torch's, for one parallel kernel call."""
    import numba

    with _LOCK:
        _choose_threading_layer(numba)
        numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
        yield


def workers() -> int:
    """Workers of the kernels' parallel loops: torch's thread count, at most ``MAX_WORKERS``."""
    return max(1, min(MAX_WORKERS, torch.get_num_threads()))


def as_numpy(t: torch.Tensor) -> np.ndarray:
    """A contiguous NumPy view (or copy) of a CPU tensor, detached from autograd."""
    return t.detach().contiguous().numpy()


def prefaulted(shape, dtype, fill=0) -> np.ndarray:
    """A new array filled with ``fill`` here, single-threaded, so its pages exist before a kernel runs.

    A kernel's threads first touching fresh pages (``np.zeros`` maps them lazily) fault them in
    concurrently, and on the dev machine's VM that cost the rasteriser's backward about 80 ms for
    its 25 MB of gradient buffers, against about 5 ms to fill them here first.
    """
    out = np.empty(shape, dtype)
    out.fill(fill)
    return out


def ready_all(dtype: torch.dtype = torch.float32) -> None:
    """Compile or load every optional kernel imported so far (e.g. before a memory baseline)."""
    for probe in PROBES:
        probe.ready(dtype)


class KernelProbe:
    """Whether one optional compiled kernel works in this process, checked once per dtype.

    ``probe(dtype)`` runs the kernel on a tiny input, forward and backward (outside inference
    mode and under ``enable_grad``: the first call may come during an evaluation's
    ``torch.inference_mode()``, where a backward is impossible); it compiles the kernels or loads
    them from numba's disk cache. The first failure is one warning line, ``"<what> failed
    (<exception's first line>); using <fallback>"``, and :meth:`ready` is False from then on.
    """

    def __init__(self, what: str, fallback: str, probe: Callable[[torch.dtype], object]):
        self.what, self.fallback, self._probe = what, fallback, probe
        self.broken: str | None = None  # why the kernel is not used in this process, or None
        self.ready_dtypes: set[torch.dtype] = set()
        PROBES.append(self)

    def ready(self, dtype: torch.dtype, stacklevel: int = 2) -> bool:
        """True when the kernel ran for ``dtype``; False (one warning, the first time) if it failed.

        ``stacklevel`` counts from the caller of :meth:`ready`, as :func:`warnings.warn`'s does.
        """
        if self.broken is not None:
            return False
        if dtype in self.ready_dtypes:
            return True
        try:
            with torch.inference_mode(False), torch.enable_grad():
                self._probe(dtype)
        except Exception as exc:  # noqa: BLE001 - any failure of an optional kernel means "use torch"
            first_line = str(exc).splitlines()[0] if str(exc) else ""
            self.mark_broken(f"{type(exc).__name__}: {first_line}", stacklevel=stacklevel + 1)
            return False
        self.ready_dtypes.add(dtype)
        return True

    def mark_broken(self, reason: str, message: str | None = None, stacklevel: int = 2) -> None:
        """Record ``reason`` and warn once: ``message``, or the standard failure line."""
        self.broken = reason
        warnings.warn(
            message or f"{self.what} failed ({reason}); using {self.fallback}", stacklevel=stacklevel + 1
        )
