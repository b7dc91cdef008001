"""What every numba kernel call in bevkit shares: one lock, torch's thread count, a worker cap.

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
"""

from __future__ import annotations

import contextlib
import os
import threading

import numpy as np
import torch

__all__ = ["MAX_WORKERS", "as_numpy", "kernel_call", "prefaulted", "workers"]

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
