"""LSS pooling with precomputed intervals (BEVFusion's ``bev_pool``, BEVPoolv2), compiled with numba.

The cell of every frustum point depends only on the camera rig. :func:`pooling_intervals`
sorts the in-grid points by cell once per rig (cached, keyed by the cameras, the depth bins,
the feature size and the grid) into *intervals*: runs of points that share a cell. Then:

* **forward**, parallel over BEV rows: each interval sums ``weight * context`` over its points
  in registers and writes its cell's channels once, straight into the ``[B, Z * C, X, Y]``
  BEV layout (one row of the output is 51 kB at C = 64, so the strided writes stay in cache;
  no ``[cells, C]`` buffer and no transpose afterwards);
* **backward**, parallel over BEV rows too: each interval reads its cell's gradient once;
  ``dL/dweight`` of a point is that gradient dotted with the point's context, and
  ``dL/dcontext`` of a pixel gathers ``weight * gradient`` over its points, in one small
  ``[P, C]`` buffer per worker (pixels see several rows), summed at the end.

The depth x feature outer product is never built. :func:`interval_pool` equals
:func:`bevkit.transforms.lss.lift_splat_pool` followed by the cells-to-BEV transpose (values
and gradients, ``tests/transforms/test_lss_intervals.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from bevkit.render.numba_runtime import KernelProbe, as_numpy, kernel_call, prefaulted, workers

from .rig_cache import RigCache

try:
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - voxel_pool then keeps the torch path
    numba = None

__all__ = ["PoolingIntervals", "interval_pool", "pooling_intervals", "intervals_available"]

CACHE = RigCache(size=8)
_VECTOR_MATH = {"reassoc", "contract"}


def _probe_pooling(dtype: torch.dtype) -> None:
    """A one-point pool (one point in the one cell of a 1 x 1 x 1 grid), forward and backward."""
    one = np.zeros(1, np.int64)
    iv = PoolingIntervals(one, np.array([0, 1]), one, np.array([0, 1]), (1, 1, 1, 1))
    weights = torch.ones(1, 1, dtype=dtype, requires_grad=True)
    interval_pool(weights, torch.ones(1, 1, dtype=dtype), iv).sum().backward()


PROBE = KernelProbe("bevkit: LSS's compiled interval pooling", "torch's", _probe_pooling)


def intervals_available(dtype: torch.dtype = torch.float32) -> bool:
    """Whether the compiled interval pooling runs here for ``dtype``: numba installed and working
    (:class:`~bevkit.render.numba_runtime.KernelProbe`: a failure is one warning line, and LSS
    keeps its torch pooling)."""
    return numba is not None and PROBE.ready(dtype, stacklevel=3)


@dataclass(frozen=True)
class PoolingIntervals:
    """The frustum points of one rig, sorted by BEV cell.

    ``order [K]``: flat ``d * P + p`` index of each in-grid point, grouped by cell;
    ``starts [I + 1]``: where each interval begins in ``order``; ``cells [I]``: its flat cell
    ``((b * X + row) * Y + col) * Z + z``; ``row_starts [B * X + 1]``: the first interval of
    each BEV row ``b * X + row``. All int64 NumPy arrays.
    """

    order: np.ndarray
    starts: np.ndarray
    cells: np.ndarray
    row_starts: np.ndarray
    shape: tuple[int, int, int, int]  # (B, X, Y, Z)


def _intervals_from_cells(cell_index: Tensor, shape: tuple[int, int, int, int]) -> PoolingIntervals:
    B, X, Y, Z = shape
    flat = cell_index.reshape(-1)
    inside = torch.nonzero(flat < B * X * Y * Z).squeeze(1)
    cells_sorted, perm = torch.sort(flat[inside], stable=True)
    order = inside[perm]
    cells, counts = torch.unique_consecutive(cells_sorted, return_counts=True)
    starts = torch.zeros(cells.numel() + 1, dtype=torch.int64)
    torch.cumsum(counts, 0, out=starts[1:])
    rows = cells // (Y * Z)
    row_starts = torch.searchsorted(rows, torch.arange(B * X + 1))
    return PoolingIntervals(order.numpy(), starts.numpy(), cells.numpy(), row_starts.numpy(), shape)


def pooling_intervals(key_tensors: tuple[Tensor, ...], key_extra: tuple, compute_cells) -> PoolingIntervals:
    """The intervals of a rig, from the cache or from ``compute_cells() -> ([D, P] cell index, shape)``.

    The key hashes the bytes of ``key_tensors`` (the cameras and the depth bins) with
    ``key_extra`` (feature size, grid, z cells, batch), so a different rig never reuses them.
    """

    def compute():
        cell_index, shape = compute_cells()
        return _intervals_from_cells(cell_index.cpu(), shape)

    return CACHE.get(key_tensors, key_extra, compute)


if numba is not None:

    @njit(cache=True, fastmath=_VECTOR_MATH)
    def _forward_row(r, weights, context, order, starts, cells, row_starts, P, Y, Z, out):
        C = context.shape[1]
        acc = np.empty(C, context.dtype)
        b, row = r // out.shape[2], r % out.shape[2]
        for i in range(row_starts[r], row_starts[r + 1]):
            acc[:] = 0.0
            for k in range(starts[i], starts[i + 1]):
                q = order[k]
                w = weights[q]
                ctx = context[q % P]
                for c in range(C):
                    acc[c] += w * ctx[c]
            col_z = cells[i] % (Y * Z)
            col, z = col_z // Z, col_z % Z
            for c in range(C):
                out[b, z * C + c, row, col] = acc[c]

    @njit(parallel=True, cache=True)
    def _forward_kernel(weights, context, order, starts, cells, row_starts, P, Y, Z, out):
        for r in prange(row_starts.shape[0] - 1):
            _forward_row(r, weights, context, order, starts, cells, row_starts, P, Y, Z, out)

    @njit(cache=True, fastmath=_VECTOR_MATH)
    def _backward_row(
        r, weights, context, order, starts, cells, row_starts, P, Y, Z, grad, g_weights, g_context
    ):
        C = context.shape[1]
        g = np.empty(C, context.dtype)
        b, row = r // grad.shape[2], r % grad.shape[2]
        for i in range(row_starts[r], row_starts[r + 1]):
            col_z = cells[i] % (Y * Z)
            col, z = col_z // Z, col_z % Z
            for c in range(C):
                g[c] = grad[b, z * C + c, row, col]
            for k in range(starts[i], starts[i + 1]):
                q = order[k]
                p = q % P
                w = weights[q]
                ctx, g_ctx = context[p], g_context[p]
                dot = g[0] - g[0]  # zero in the dtype
                for c in range(C):
                    dot += g[c] * ctx[c]
                    g_ctx[c] += w * g[c]
                g_weights[q] = dot

    @njit(parallel=True, cache=True)
    def _backward_kernel(
        weights, context, order, starts, cells, row_starts, P, Y, Z, grad, g_weights, g_context
    ):
        n_rows = row_starts.shape[0] - 1
        workers = g_context.shape[0]
        for w in prange(workers):
            for r in range(w, n_rows, workers):  # round-robin: rows near the ego hold most points
                _backward_row(
                    r,
                    weights,
                    context,
                    order,
                    starts,
                    cells,
                    row_starts,
                    P,
                    Y,
                    Z,
                    grad,
                    g_weights,
                    g_context[w],
                )


def _kernel_args(weights: Tensor, context: Tensor, iv: PoolingIntervals) -> tuple:
    """The arguments both kernels start with: the points' weights and context, the intervals, P, Y, Z."""
    _, _, Y, Z = iv.shape
    P = weights.shape[1]
    return (
        as_numpy(weights).reshape(-1),
        as_numpy(context),
        iv.order,
        iv.starts,
        iv.cells,
        iv.row_starts,
        P,
        Y,
        Z,
    )


class _IntervalPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, weights, context, intervals: PoolingIntervals):
        B, X, Y, Z = intervals.shape
        C = context.shape[1]
        out = prefaulted((B, Z * C, X, Y), as_numpy(context).dtype)  # cells without points stay zero
        with kernel_call():
            _forward_kernel(*_kernel_args(weights, context, intervals), out)
        ctx.save_for_backward(weights, context)
        ctx.intervals = intervals
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad_bev):
        weights, context = ctx.saved_tensors
        D, P = weights.shape
        g_weights = prefaulted(D * P, as_numpy(weights).dtype)  # points outside the grid get no gradient
        # One [P, C] context gradient per worker: a pixel's points fall in several rows.
        g_context = prefaulted((workers(), P, context.shape[1]), as_numpy(context).dtype)
        grad = as_numpy(grad_bev.to(context.dtype))
        with kernel_call():
            _backward_kernel(*_kernel_args(weights, context, ctx.intervals), grad, g_weights, g_context)
        return torch.from_numpy(g_weights).view(D, P), torch.from_numpy(g_context.sum(0)), None


def interval_pool(weights: Tensor, context: Tensor, intervals: PoolingIntervals) -> Tensor:
    """Sum ``weights[d, p] * context[p]`` into BEV cells along precomputed intervals (CPU).

    Args:
        weights: ``[D, P]`` depth weight of every frustum point (``P`` pixels of all cameras).
        context: ``[P, C]`` context features of every pixel, the same dtype as ``weights``.
        intervals: :func:`pooling_intervals` of the rig.

    Returns:
        ``[B, Z * C, X, Y]`` (bev): channel ``z * C + c`` of cell ``(row, col)`` sums the points
        of that cell's z-th slab. Differentiable in ``weights`` and ``context``.
    """
    if weights.dtype != context.dtype or weights.dtype not in (torch.float32, torch.float64):
        raise ValueError(
            f"interval_pool: weights {weights.dtype} and context {context.dtype} must be one float dtype"
        )
    return _IntervalPool.apply(weights.contiguous(), context.contiguous(), intervals)
