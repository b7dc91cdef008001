"""Simple-BEV's sampling operator built by compiled kernels (numba): the CSR matrix and its transpose.

:func:`bevkit.transforms.simplebev.bilinear_lift_matrix` builds the operator with torch ops:
the projection of every voxel-camera pair as broadcast ``[B, N, V, 3] @ [3, 3]`` products
(about two thirds of its time at 224x480: a batched matmul with an inner dimension of 3 is
MKL's slowest case), a ``nonzero``, gathers, and the transpose as a stable sort of 1.4 M
entries. On a fixed rig it is built once (``LIFT_CACHE``); with camera augmentation every step
builds a new one, and that build was more than half of the lifting's forward plus backward.

Here the same operator comes from three passes, each O(pairs):

1. per voxel (parallel): project it into each camera, count the cameras that see it;
2. per voxel (parallel), after a prefix sum of the counts: write its row, four bilinear corners
   per camera that sees it, in camera order, weights divided by the count;
3. the transpose by a counting sort on the columns (per block of rows, in parallel: a histogram,
   a prefix sum, and a fill in row order; the same entry order as the stable sort).

The rules and the entry order are :func:`bilinear_lift_matrix`'s. The arithmetic is float64 and
the weights are stored in the operator's dtype, so the weights agree with the torch builder to
float32 rounding; a sample exactly on the validity boundary (``depth == min_depth``, ``u`` or
``v`` exactly on the margin) may fall on either side (``tests/transforms/test_simplebev_numba.py``).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bevkit.geometry import invert_rigid
from bevkit.render.numba_runtime import KernelProbe, as_numpy, kernel_call, prefaulted, workers

try:
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - Simple-BEV then keeps the torch builder
    numba = None

__all__ = ["lift_operator_numba", "lift_builder_available"]


if numba is not None:

    @njit(cache=True)
    def _sample(cams, points, b, i, n, N, min_depth, margin, h, w):
        """``(valid, pu, pv)``: voxel ``i`` of item ``b`` (``points [B or 1, V, 3]``) in camera ``n``,
        pixel-index coordinates (centres at integers) of its sample, and whether the camera sees it.

        ``cams[b * N + n]`` is ``K [R | t]`` row-major (12) then the depth row ``[R | t][2]`` (4).
        """
        pb = b if points.shape[0] > 1 else 0
        p0, p1, p2 = points[pb, i, 0], points[pb, i, 1], points[pb, i, 2]
        bn = b * N + n
        c = cams
        z = c[bn, 12] * p0 + c[bn, 13] * p1 + c[bn, 14] * p2 + c[bn, 15]
        zc = max(z, 1e-6)
        u = (c[bn, 0] * p0 + c[bn, 1] * p1 + c[bn, 2] * p2 + c[bn, 3]) / zc
        v = (c[bn, 4] * p0 + c[bn, 5] * p1 + c[bn, 6] * p2 + c[bn, 7]) / zc
        valid = z > min_depth and margin <= u <= w - margin and margin <= v <= h - margin
        return valid, u - 0.5, v - 0.5

    @njit(parallel=True, cache=True)
    def count_kernel(cams, points, min_depth, margin, h, w, counts):
        """``counts [B, V]``: the cameras that see each voxel; ``points`` is ``[B or 1, V, 3]``."""
        B, V = counts.shape
        N = cams.shape[0] // B
        for row in prange(B * V):
            b, i = row // V, row % V
            c = 0
            for n in range(N):
                valid, _, _ = _sample(cams, points, b, i, n, N, min_depth, margin, h, w)
                if valid:
                    c += 1
            counts[b, i] = c

    @njit(parallel=True, cache=True)
    def fill_kernel(cams, points, min_depth, margin, h, w, counts, crow, col, values):
        """Row ``b * V + v``: four corners per camera that sees the voxel, in camera order."""
        B, V = counts.shape
        N = cams.shape[0] // B
        for row in prange(B * V):
            b, i = row // V, row % V
            if counts[b, i] == 0:
                continue
            share = 1.0 / counts[b, i]
            k = crow[row]
            for n in range(N):
                valid, pu, pv = _sample(cams, points, b, i, n, N, min_depth, margin, h, w)
                if not valid:
                    continue
                u0, v0 = math.floor(pu), math.floor(pv)
                fu, fv = pu - u0, pv - v0
                base = (b * N + n) * (h * w)
                for corner in range(4):
                    du, dv = corner % 2, corner // 2  # (0, 0), (1, 0), (0, 1), (1, 1)
                    # a clamped corner is border padding: the edge value holds outside the centres
                    cu = min(max(int(u0) + du, 0), w - 1)
                    cv = min(max(int(v0) + dv, 0), h - 1)
                    weight = (fu if du else 1.0 - fu) * (fv if dv else 1.0 - fv)
                    col[k] = base + cv * w + cu
                    values[k] = weight * share
                    k += 1

    @njit(parallel=True, cache=True)
    def transpose_kernel(crow, col, values, n_cols, crow_t, col_t, values_t, blocks):
        """The transpose as CSR by a counting sort on the columns, stable (entries keep row order).

        The rows are cut into ``blocks`` consecutive ranges, one per worker: each counts its
        columns, the counts give every (block, column) its start, and each fills its entries in
        row order, so block ``k``'s entries of a column follow block ``k - 1``'s.
        """
        n_rows = crow.shape[0] - 1
        hist = np.zeros((blocks, n_cols), np.int64)
        for k in prange(blocks):
            for r in range(k * n_rows // blocks, (k + 1) * n_rows // blocks):
                for e in range(crow[r], crow[r + 1]):
                    hist[k, col[e]] += 1
        crow_t[0] = 0
        for c in range(n_cols):
            total = crow_t[c]
            for k in range(blocks):  # hist becomes each (block, column)'s first slot
                count = hist[k, c]
                hist[k, c] = total
                total += count
            crow_t[c + 1] = total
        for k in prange(blocks):
            for r in range(k * n_rows // blocks, (k + 1) * n_rows // blocks):
                for e in range(crow[r], crow[r + 1]):
                    c = col[e]
                    col_t[hist[k, c]] = r
                    values_t[hist[k, c]] = values[e]
                    hist[k, c] += 1


def lift_operator_numba(intrinsics, cam_to_ego, feature_hw, points, min_depth: float, margin: float = 0.0):
    """The arrays of :func:`~bevkit.transforms.simplebev.bilinear_lift_matrix`'s operator and transpose.

    Args:
        intrinsics: ``[B, N, 3, 3]``; cam_to_ego: ``[B, N, 4, 4]`` (the rig at the feature size).
        feature_hw: ``(h, w)``; points: ``[V, 3]`` or ``[B, V, 3]`` ego points, in the operator's dtype.

    Returns:
        ``(crow, col, values, crow_t, col_t, values_t, camera_count [B, V])`` as tensors (int32
        indices where they fit, else int64; values in ``points``' dtype).
    """
    h, w = feature_hw
    B, N = intrinsics.shape[:2]
    pts = as_numpy(points.to(torch.float64)).reshape(-1 if points.dim() == 3 else 1, points.shape[-2], 3)
    ego_to_cam = invert_rigid(cam_to_ego.to(torch.float64))[..., :3, :]  # [B, N, 3, 4]
    # Per camera: K [R | t] (12 numbers) and the depth row (4), one contiguous row each.
    cams = as_numpy(
        torch.cat([intrinsics.to(torch.float64) @ ego_to_cam, ego_to_cam[..., 2:, :]], dim=-2).reshape(
            B * N, 16
        )
    )
    V = pts.shape[1]
    counts = np.empty((B, V), np.int64)
    with kernel_call():
        count_kernel(cams, pts, float(min_depth), float(margin), h, w, counts)
    nnz, n_cols = 4 * int(counts.sum()), B * N * h * w
    # int32 indices where they fit (MKL takes them): half the index bytes to write and to read.
    index = np.int32 if max(nnz, n_cols, B * V) < 2**31 - 1 else np.int64
    crow = np.zeros(B * V + 1, index)
    np.cumsum(4 * counts.reshape(-1), out=crow[1:])
    np_dtype = torch.empty(0, dtype=points.dtype).numpy().dtype
    # Filled here, single-threaded: two kernel threads faulting fresh pages in at once are slow.
    col, values = prefaulted(nnz, index), prefaulted(nnz, np_dtype)
    col_t, values_t, crow_t = prefaulted(nnz, index), prefaulted(nnz, np_dtype), np.empty(n_cols + 1, index)
    with kernel_call():
        fill_kernel(cams, pts, float(min_depth), float(margin), h, w, counts, crow, col, values)
    with kernel_call():
        transpose_kernel(crow, col, values, n_cols, crow_t, col_t, values_t, workers())
    arrays = (crow, col, values, crow_t, col_t, values_t, counts)
    return tuple(torch.from_numpy(a) for a in arrays)


def _probe_builder(dtype: torch.dtype) -> None:
    """A one-voxel operator from one identity camera."""
    eye = torch.eye(4, dtype=dtype).expand(1, 1, 4, 4)
    K = torch.eye(3, dtype=dtype).expand(1, 1, 3, 3)
    lift_operator_numba(K, eye, (1, 1), torch.tensor([[0.5, 0.5, 1.0]], dtype=dtype), 0.1)


PROBE = KernelProbe("bevkit: Simple-BEV's compiled operator builder", "torch's", _probe_builder)


def lift_builder_available(dtype: torch.dtype) -> bool:
    """Whether the compiled builder runs here for ``dtype`` (numba installed and working;
    :class:`~bevkit.render.numba_runtime.KernelProbe`: a failure is one warning line, and
    Simple-BEV keeps its torch builder)."""
    return numba is not None and dtype in (torch.float32, torch.float64) and PROBE.ready(dtype, stacklevel=3)
