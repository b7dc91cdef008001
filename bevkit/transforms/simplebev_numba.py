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
3. the transpose by a counting sort on the columns (a histogram, a prefix sum and one stable
   fill in row order, serial: the same entry order as the stable sort).

The rules and the entry order are :func:`bilinear_lift_matrix`'s. The arithmetic is float64 and
the weights are stored in the operator's dtype, so the weights agree with the torch builder to
float32 rounding; a sample exactly on the validity boundary (``depth == min_depth``, ``u`` or
``v`` exactly on the margin) may fall on either side (``tests/transforms/test_simplebev_numba.py``).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from bevkit.render.numba_runtime import as_numpy, kernel_call

try:
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - Simple-BEV then keeps the torch builder
    numba = None

__all__ = ["lift_operator_numba", "lift_builder_available"]

_BROKEN: str | None = None
_READY: set[torch.dtype] = set()


if numba is not None:

    @njit(cache=True)
    def _sample(ego_to_cam, K, b, n, p0, p1, p2, min_depth, margin, h, w):
        """``(valid, pu, pv)``: the voxel ``p`` in camera ``(b, n)``, pixel-index coordinates
        (centres at integers) of its sample, and whether the camera sees it."""
        T = ego_to_cam
        x = T[b, n, 0, 0] * p0 + T[b, n, 0, 1] * p1 + T[b, n, 0, 2] * p2 + T[b, n, 0, 3]
        y = T[b, n, 1, 0] * p0 + T[b, n, 1, 1] * p1 + T[b, n, 1, 2] * p2 + T[b, n, 1, 3]
        z = T[b, n, 2, 0] * p0 + T[b, n, 2, 1] * p1 + T[b, n, 2, 2] * p2 + T[b, n, 2, 3]
        zc = max(z, 1e-6)
        u = (K[b, n, 0, 0] * x + K[b, n, 0, 1] * y + K[b, n, 0, 2] * z) / zc
        v = (K[b, n, 1, 0] * x + K[b, n, 1, 1] * y + K[b, n, 1, 2] * z) / zc
        valid = z > min_depth and margin <= u <= w - margin and margin <= v <= h - margin
        return valid, u - 0.5, v - 0.5

    @njit(parallel=True, cache=True)
    def count_kernel(ego_to_cam, K, points, min_depth, margin, h, w, counts):
        """``counts [B, V]``: the cameras that see each voxel; ``points`` is ``[B or 1, V, 3]``."""
        B, N = K.shape[0], K.shape[1]
        V = counts.shape[1]
        for row in prange(B * V):
            b, i = row // V, row % V
            pb = b if points.shape[0] > 1 else 0
            c = 0
            for n in range(N):
                valid, _, _ = _sample(
                    ego_to_cam,
                    K,
                    b,
                    n,
                    points[pb, i, 0],
                    points[pb, i, 1],
                    points[pb, i, 2],
                    min_depth,
                    margin,
                    h,
                    w,
                )
                if valid:
                    c += 1
            counts[b, i] = c

    @njit(parallel=True, cache=True)
    def fill_kernel(ego_to_cam, K, points, min_depth, margin, h, w, counts, crow, col, values):
        """Row ``b * V + v``: four corners per camera that sees the voxel, in camera order."""
        B, N = K.shape[0], K.shape[1]
        V = counts.shape[1]
        for row in prange(B * V):
            b, i = row // V, row % V
            pb = b if points.shape[0] > 1 else 0
            if counts[b, i] == 0:
                continue
            share = 1.0 / counts[b, i]
            k = crow[row]
            for n in range(N):
                valid, pu, pv = _sample(
                    ego_to_cam,
                    K,
                    b,
                    n,
                    points[pb, i, 0],
                    points[pb, i, 1],
                    points[pb, i, 2],
                    min_depth,
                    margin,
                    h,
                    w,
                )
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

    @njit(cache=True)
    def transpose_kernel(crow, col, values, n_cols, crow_t, col_t, values_t):
        """The transpose as CSR by a counting sort on the columns, stable (entries keep row order)."""
        for c in range(n_cols + 1):
            crow_t[c] = 0
        for k in range(col.shape[0]):
            crow_t[col[k] + 1] += 1
        for c in range(n_cols):
            crow_t[c + 1] += crow_t[c]
        fill = crow_t[:-1].copy()
        for r in range(crow.shape[0] - 1):
            for k in range(crow[r], crow[r + 1]):
                c = col[k]
                col_t[fill[c]] = r
                values_t[fill[c]] = values[k]
                fill[c] += 1


def lift_operator_numba(intrinsics, cam_to_ego, feature_hw, points, min_depth: float, margin: float = 0.0):
    """The arrays of :func:`~bevkit.transforms.simplebev.bilinear_lift_matrix`'s operator and transpose.

    Args:
        intrinsics: ``[B, N, 3, 3]``; cam_to_ego: ``[B, N, 4, 4]`` (the rig at the feature size).
        feature_hw: ``(h, w)``; points: ``[V, 3]`` or ``[B, V, 3]`` ego points, in the operator's dtype.

    Returns:
        ``(crow, col, values, crow_t, col_t, values_t, camera_count [B, V])`` as tensors (int64
        indices, values in ``points``' dtype).
    """
    from bevkit.geometry import invert_rigid

    h, w = feature_hw
    B, N = intrinsics.shape[:2]
    pts = as_numpy(points.to(torch.float64)).reshape(-1 if points.dim() == 3 else 1, points.shape[-2], 3)
    ego_to_cam = as_numpy(invert_rigid(cam_to_ego.to(torch.float64)))
    K = as_numpy(intrinsics.to(torch.float64))
    V = pts.shape[1]
    counts = np.empty((B, V), np.int64)
    with kernel_call():
        count_kernel(ego_to_cam, K, pts, float(min_depth), float(margin), h, w, counts)
    crow = np.zeros(B * V + 1, np.int64)
    np.cumsum(4 * counts.reshape(-1), out=crow[1:])
    nnz, n_cols = int(crow[-1]), B * N * h * w
    np_dtype = torch.empty(0, dtype=points.dtype).numpy().dtype
    col, values = np.empty(nnz, np.int64), np.empty(nnz, np_dtype)
    col_t, values_t, crow_t = np.empty(nnz, np.int64), np.empty(nnz, np_dtype), np.empty(n_cols + 1, np.int64)
    with kernel_call():
        fill_kernel(ego_to_cam, K, pts, float(min_depth), float(margin), h, w, counts, crow, col, values)
    transpose_kernel(crow, col, values, n_cols, crow_t, col_t, values_t)
    arrays = (crow, col, values, crow_t, col_t, values_t, counts)
    return tuple(torch.from_numpy(a) for a in arrays)


def lift_builder_available(dtype: torch.dtype) -> bool:
    """Whether the compiled builder runs here for ``dtype`` (numba installed and working).

    The first call per dtype compiles (or loads from numba's cache) and builds a one-voxel
    operator; a failure is one warning line, and Simple-BEV keeps its torch builder.
    """
    global _BROKEN
    if numba is None or _BROKEN is not None or dtype not in (torch.float32, torch.float64):
        return False
    if dtype in _READY:
        return True
    try:
        eye = torch.eye(4, dtype=dtype).expand(1, 1, 4, 4)
        K = torch.eye(3, dtype=dtype).expand(1, 1, 3, 3)
        lift_operator_numba(K, eye, (1, 1), torch.tensor([[0.5, 0.5, 1.0]], dtype=dtype), 0.1)
    except Exception as exc:  # noqa: BLE001 - a broken optional kernel means "use torch"
        _BROKEN = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        warnings.warn(
            f"bevkit: Simple-BEV's compiled operator builder failed ({_BROKEN}); using torch's", stacklevel=3
        )
        return False
    _READY.add(dtype)
    return True
