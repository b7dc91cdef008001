"""The front-to-back order of the visible Gaussians, compiled (numba): a stable radix sort.

The torch backend takes ``nonzero(visible)`` and a stable ``torch.sort`` of their depths. That
sort is one thread and, for the 40k BEV scene, about 2.5 ms of a 70 ms step on the dev machine,
beside three gathers of the sorted Gaussians and their gradients' scatters. The numba blend reads
every Gaussian through this order instead (``rasterize_numba``), so it needs only the order, and a
least-significant-digit radix sort of the depths' bits gives it in a few linear passes.

The order is exactly torch's: ascending depth, ties in index order (an LSD radix sort with stable
passes keeps the input order of equal keys). Visible depths are finite and above the near plane
(``project``), so positive; the key below orders every finite float, and is the IEEE order of
the bits (``-0.0`` before ``0.0``, where ``torch.sort`` would keep them in index order).
"""

from __future__ import annotations

import numpy as np
import torch

from .numba_runtime import as_numpy

try:
    from numba import njit
except ImportError:  # pragma: no cover - the api falls back to torch, or names what to install
    njit = None

__all__ = ["front_to_back"]

_DIGIT_BITS = 8


if njit is not None:

    @njit(cache=True)
    def sortable_keys_kernel(depths, visible):
        """``(keys uint64 [M], index int64 [M])`` of the visible entries: keys ordered as the depths."""
        bits = depths.astype(np.float64).view(np.uint64)
        sign = np.uint64(1) << np.uint64(63)
        n = 0
        for i in range(visible.shape[0]):
            if visible[i]:
                n += 1
        keys = np.empty(n, np.uint64)
        index = np.empty(n, np.int64)
        k = 0
        for i in range(visible.shape[0]):
            if visible[i]:
                b = bits[i]
                keys[k] = ~b if b & sign else b | sign  # negatives reversed, below the positives
                index[k] = i
                k += 1
        return keys, index

    @njit(cache=True)
    def radix_sort_kernel(keys, index):
        """``index`` stably sorted by ``keys``, one 8-bit digit per pass from the lowest; a pass
        whose digit is the same for every key is skipped (the high bytes of nearby depths)."""
        n = keys.shape[0]
        keys_out, index_out = np.empty_like(keys), np.empty_like(index)
        mask = np.uint64((1 << _DIGIT_BITS) - 1)
        for p in range(64 // _DIGIT_BITS):
            shift = np.uint64(p * _DIGIT_BITS)
            start = np.zeros((1 << _DIGIT_BITS) + 1, np.int64)
            for i in range(n):
                start[np.int64((keys[i] >> shift) & mask) + 1] += 1
            if start.max() == n:
                continue
            for d in range(1 << _DIGIT_BITS):
                start[d + 1] += start[d]
            for i in range(n):
                d = np.int64((keys[i] >> shift) & mask)
                keys_out[start[d]] = keys[i]
                index_out[start[d]] = index[i]
                start[d] += 1
            keys, keys_out = keys_out, keys
            index, index_out = index_out, index
        return index


def front_to_back(depths: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """``[M]`` int64: the indices of the ``visible`` entries of ``depths [N]``, nearest first.

    Equal to ``nonzero(visible)`` sorted by ``torch.sort(depths[visible], stable=True)``.
    """
    keys, index = sortable_keys_kernel(as_numpy(depths), as_numpy(visible.to(torch.bool)))
    return torch.from_numpy(radix_sort_kernel(keys, index))
