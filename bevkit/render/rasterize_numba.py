"""Compiled CPU alpha blending of projected 2D Gaussians (numba), forward and backward.

The same contract as :func:`bevkit.render.rasterize_torch.rasterize_sorted` and the same
gsplat 1.5.3 rules (pixel centres at ``(j + 0.5, i + 0.5)``, ``alpha = min(0.999, o
exp(-sigma))``, pairs below 1/255 skipped, a pixel stops before the Gaussian that would bring
``T`` to ``1e-4`` or below, no gradient through the 0.999 clamp), structured like gsplat's
CUDA kernels rather than like the torch backend's sparse products:

1. **Tile binning.** Each Gaussian's 2D parameters, padded ``alpha >= 1/255`` level and
   opacity are packed into one float64 row; its padded ellipse gives a box of ``TILE x TILE``
   tiles; a count, a prefix sum and a fill list every tile's Gaussians. The input is already
   front to back, and the fill keeps that order, so no per-tile sort is needed (gsplat sorts
   by ``(tile, depth)`` keys because its input is not sorted).
2. **Chunks and candidates.** A tile reads its list in chunks (gsplat's shared-memory batch;
   the forward's first is ``FIRST_CHUNK`` long, doubling up to ``CHUNK``). Each entry of a
   chunk is cut into one exact column span per tile row, which lists it for the pixels it can
   reach: a pixel never evaluates a Gaussian that cannot reach it.
3. **Forward**, parallel over tiles: each pixel walks its candidates front to back with a
   float64 transmittance and stops early; the tile stops reading once every pixel stopped.
   A pixel keeps its final ``T`` and how far along the tile's list it walked.
4. **Backward**, parallel over tiles: each pixel walks back to front from where it stopped,
   recovering ``T`` by division from the stored final value, as gsplat does, with a running
   sum of what lies behind. No per-pair tensor is ever built. A chunk accumulates its
   Gaussians' gradients in a contiguous block and adds the touched ones once to its worker's
   buffers (tiles are dealt round-robin to ``workers`` workers, so the sum is deterministic),
   which are summed in place at the end.

The hot loops index 2D arrays (``feats[g, ch]``) rather than taking row views, whose
reference counting is an atomic shared by the threads, and every large buffer is filled
before a parallel loop (:func:`~bevkit.render.numba_runtime.prefaulted`).

Why numba: no pip-installable, differentiable CPU Gaussian rasteriser exists, and numba
compiles the loops with the LLVM it ships (no system compiler, nothing to build at install
time). The measurements behind the choice are in ``docs/rasteriser.md``.

Everything here works on NumPy arrays; :class:`NumbaBlend` is the autograd wrapper.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .numba_runtime import as_numpy, kernel_call, prefaulted, workers

try:
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - exercised through bevkit.render.api's fallback
    numba = None

__all__ = ["TILE", "numba_blend", "NumbaBlend"]

TILE = 8
# Entries of a tile's list handled at a time (gsplat's shared-memory batch): a tile stops
# reading its list once every pixel stopped, and the per-pixel candidate lists stay small.
CHUNK = 256
# The forward's first chunk, doubling up to CHUNK: in opaque views most pixels stop within a
# few Gaussians, and a full first chunk would cut spans no pixel reaches.
FIRST_CHUNK = 32
_ALPHA_MIN = 1.0 / 255.0
_ALPHA_MAX = 0.999
_T_MIN = 1e-4
# As in the torch backend: the candidate ellipse is slightly padded so float rounding never
# drops a pixel whose exact alpha reaches 1/255; the exact test rejects the extra pixels.
_THRESHOLD_PAD = 1e-3
# Pixels added on either side of an exact span, so float rounding in the cut never drops one.
_SPAN_PAD = 1e-6
# Let LLVM reorder the channel sums and fuse multiply-adds, so the per-channel loops become
# SIMD; no finite-math assumptions (a NaN or inf input still propagates).
_VECTOR_MATH = {"reassoc", "contract"}


if numba is not None:  # without numba the api falls back to torch, or names what to install

    @njit(cache=True)
    def level_kernel(o):
        """The padded ``sigma`` up to which ``alpha = o exp(-sigma) >= 1/255`` may hold; < 0 if never."""
        if o < _ALPHA_MIN:
            return -1.0
        return math.log(o * 255.0) * (1.0 + _THRESHOLD_PAD) + _THRESHOLD_PAD

    @njit(cache=True)
    def pixel_box_kernel(mx, my, a, b, c, level, height, width):
        """The clipped pixel box ``(i0, i1, j0, j1)`` (inclusive) of the padded ellipse; empty if i0 > i1."""
        if level < 0.0:
            return 0, -1, 0, -1
        det = max(a * c - b * b, 1e-300)
        ex = math.sqrt(2.0 * level * c / det)
        ey = math.sqrt(2.0 * level * a / det)
        # Pixel centres j + 0.5 within ex of mx.
        j0 = max(int(math.ceil(mx - ex - 0.5)), 0)
        j1 = min(int(math.floor(mx + ex - 0.5)), width - 1)
        i0 = max(int(math.ceil(my - ey - 0.5)), 0)
        i1 = min(int(math.floor(my + ey - 0.5)), height - 1)
        if j0 > j1 or i0 > i1:
            return 0, -1, 0, -1
        return i0, i1, j0, j1

    @njit(cache=True)
    def pack_kernel(means2d, conics, opac):
        """``[M, 7]`` float64 ``(mx, my, a, b, c, level, opacity)``: what a tile reads of each Gaussian."""
        M = means2d.shape[0]
        packed = np.empty((M, 7), np.float64)
        for g in range(M):
            packed[g, 0], packed[g, 1] = means2d[g, 0], means2d[g, 1]
            packed[g, 2], packed[g, 3], packed[g, 4] = conics[g, 0], conics[g, 1], conics[g, 2]
            packed[g, 5] = level_kernel(opac[g])
            packed[g, 6] = opac[g]
        return packed

    @njit(cache=True)
    def bin_tiles_kernel(packed, height, width):
        """``(offsets [n_tiles + 1], ids [pairs])``: each tile's Gaussians, front to back."""
        n_tx = (width + TILE - 1) // TILE
        n_ty = (height + TILE - 1) // TILE
        M = packed.shape[0]
        boxes = np.empty((M, 4), np.int64)
        counts = np.zeros(n_tx * n_ty + 1, np.int64)
        for g in range(M):
            mx, my, a, b, c, level = (
                packed[g, 0],
                packed[g, 1],
                packed[g, 2],
                packed[g, 3],
                packed[g, 4],
                packed[g, 5],
            )
            i0, i1, j0, j1 = pixel_box_kernel(mx, my, a, b, c, level, height, width)
            boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = (
                i0 // TILE,
                i1 // TILE,
                j0 // TILE,
                j1 // TILE,
            )
            if i0 > i1:
                boxes[g, 1] = boxes[g, 0] - 1  # no tile
            for ty in range(boxes[g, 0], boxes[g, 1] + 1):
                for tx in range(boxes[g, 2], boxes[g, 3] + 1):
                    counts[ty * n_tx + tx + 1] += 1
        offsets = np.cumsum(counts)
        fill = offsets[:-1].copy()
        ids = np.empty(offsets[-1], np.int64)
        for g in range(M):
            for ty in range(boxes[g, 0], boxes[g, 1] + 1):
                for tx in range(boxes[g, 2], boxes[g, 3] + 1):
                    t = ty * n_tx + tx
                    ids[fill[t]] = g
                    fill[t] += 1
        return offsets, ids

    @njit(cache=True)
    def chunk_candidates_kernel(packed, ids, k0, k1, y0, x0, rows, cols, row_limit, geo, cand, n_cand):
        """Copy entries ``k0:k1`` of a tile's list into ``geo [7, CHUNK]``; list per pixel those it may blend.

        ``cand[pix, :n_cand[pix]]`` are the chunk-local entries whose padded ellipse holds the
        pixel centre, front to back; the row of pixel ``(y0 + r, x0 + jj)`` is ``pix = r * TILE
        + jj``. Each entry's ellipse is cut into one exact column span per tile row, so a pixel
        never looks at a Gaussian that cannot reach it (most of a tile's list, in BEV scenes).
        Row ``r`` lists only entries ``n < row_limit[r]``: rows whose pixels all stopped list none.
        """
        n_cand[:] = 0
        for n in range(k1 - k0):
            g = ids[k0 + n]
            for q in range(7):
                geo[q, n] = packed[g, q]
            mx, my, a, b, c, level = geo[0, n], geo[1, n], geo[2, n], geo[3, n], geo[4, n], geo[5, n]
            if level < 0.0:
                continue
            det = max(a * c - b * b, 1e-300)
            ey = math.sqrt(2.0 * level * a / det) + _SPAN_PAD
            r0 = max(int(math.ceil(my - ey - 0.5 - y0)), 0)
            r1 = min(int(math.floor(my + ey - 0.5 - y0)), rows - 1)
            inv_a = 1.0 / a
            for r in range(r0, r1 + 1):
                if n >= row_limit[r]:
                    continue
                dy = my - (y0 + r + 0.5)
                # 0.5 a dx^2 + b dy dx + 0.5 c dy^2 <= level, solved for dx = mx - px.
                disc = 2.0 * a * level - det * dy * dy
                if disc < 0.0:
                    continue
                centre = mx + b * dy * inv_a - x0 - 0.5
                half = math.sqrt(disc) * inv_a + _SPAN_PAD
                j0 = max(int(math.ceil(centre - half)), 0)
                j1 = min(int(math.floor(centre + half)), cols - 1)
                for jj in range(j0, j1 + 1):
                    pix = r * TILE + jj
                    cand[pix, n_cand[pix]] = n
                    n_cand[pix] += 1

    @njit(cache=True)
    def chunk_scratch_kernel():
        """A worker's ``(geo [7, CHUNK], cand [64, CHUNK], n_cand [64], row_limit [TILE])`` for
        :func:`chunk_candidates_kernel`, shared by the forward and the backward."""
        return (
            np.empty((7, CHUNK), np.float64),
            np.empty((TILE * TILE, CHUNK), np.int32),
            np.empty(TILE * TILE, np.int64),
            np.empty(TILE, np.int64),
        )

    @njit(cache=True)
    def n_tiles_x(width):
        return (width + TILE - 1) // TILE

    @njit(cache=True)
    def sigma_kernel(geo, n, px, py):
        """``(sigma, dx, dy)`` of chunk entry ``n`` at pixel centre ``(px, py)``; the forward and
        the backward share it, so both take the same 1/255 decisions bit for bit."""
        dx = geo[0, n] - px
        dy = geo[1, n] - py
        return 0.5 * (geo[2, n] * dx * dx + geo[4, n] * dy * dy) + geo[3, n] * dx * dy, dx, dy

    @njit(cache=True, fastmath=_VECTOR_MATH)
    def forward_tile_kernel(t, packed, feats, feature_rows, offsets, ids, out, t_final, n_walked, scratch):
        """Blend tile ``t`` front to back, chunk by chunk, until every pixel stopped (gsplat's forward)."""
        geo, cand, n_cand, row_limit, acc, trans, done = scratch
        height, width = t_final.shape
        C = feats.shape[1]
        cast = np.empty(1, feats.dtype)  # a scalar in the features' dtype: the channel loops stay SIMD
        y0, x0 = (t // n_tiles_x(width)) * TILE, (t % n_tiles_x(width)) * TILE
        rows, cols = min(height - y0, TILE), min(width - x0, TILE)
        start, stop = offsets[t], offsets[t + 1]
        acc[:] = 0.0
        trans[:] = 1.0
        done[:] = False
        live = rows * cols
        for r in range(rows):
            for jj in range(cols):
                n_walked[y0 + r, x0 + jj] = 0
        k0, size = start, FIRST_CHUNK
        while k0 < stop:
            k1 = min(k0 + size, stop)
            for r in range(rows):
                row_limit[r] = 0
                for jj in range(cols):
                    if not done[r * TILE + jj]:
                        row_limit[r] = CHUNK
            chunk_candidates_kernel(packed, ids, k0, k1, y0, x0, rows, cols, row_limit, geo, cand, n_cand)
            for r in range(rows):
                for jj in range(cols):
                    pix = r * TILE + jj
                    if done[pix]:
                        continue
                    px, py = x0 + jj + 0.5, y0 + r + 0.5
                    T = trans[pix]
                    for m in range(n_cand[pix]):
                        n = cand[pix, m]
                        sig, _, _ = sigma_kernel(geo, n, px, py)
                        alpha = min(_ALPHA_MAX, geo[6, n] * math.exp(-sig))
                        if alpha < _ALPHA_MIN:
                            continue
                        next_t = T * (1.0 - alpha)
                        if next_t <= _T_MIN:
                            done[pix] = True
                            live -= 1
                            break
                        cast[0] = alpha * T
                        w = cast[0]
                        g = feature_rows[ids[k0 + n]]
                        for ch in range(C):  # 2D indexing: a row view would count references
                            acc[pix, ch] += w * feats[g, ch]
                        T = next_t
                        n_walked[y0 + r, x0 + jj] = k0 + n - start + 1  # within the tile's list
                    trans[pix] = T
            if live == 0:
                break
            k0, size = k1, min(2 * size, CHUNK)
        for r in range(rows):
            for jj in range(cols):
                pix = r * TILE + jj
                t_final[y0 + r, x0 + jj] = trans[pix]
                for ch in range(C):
                    out[y0 + r, x0 + jj, ch] = acc[pix, ch]

    @njit(parallel=True, cache=True)
    def forward_kernel(packed, feats, feature_rows, offsets, ids, out, t_final, n_walked, workers):
        """Tiles dealt round-robin to ``workers``, each with its own scratch (allocated once)."""
        n_tiles = offsets.shape[0] - 1
        C = feats.shape[1]
        for w in prange(workers):
            # the chunk's geometry and candidates, then the pixels' sums, T and stop flags
            scratch = chunk_scratch_kernel() + (
                np.empty((TILE * TILE, C), feats.dtype),
                np.empty(TILE * TILE, np.float64),
                np.empty(TILE * TILE, np.bool_),
            )
            for t in range(w, n_tiles, workers):
                forward_tile_kernel(
                    t, packed, feats, feature_rows, offsets, ids, out, t_final, n_walked, scratch
                )

    @njit(cache=True, fastmath=_VECTOR_MATH)
    def backward_tile_kernel(
        t, packed, feats, feature_rows, offsets, ids, t_final, n_walked, grad_out, grads, scratch
    ):
        """Tile ``t`` back to front, chunk by chunk, from the furthest pixel's stop (gsplat's backward).

        Each pixel recovers ``T`` in front of a Gaussian by dividing by ``1 - alpha``, starting
        from its stored final value, and keeps one running sum of what lies behind. A chunk's
        gradients gather in a contiguous block and go to the worker's buffers once.
        """
        geo, cand, n_cand, row_limit, trans, behind, local_feats, local_geo, touched = scratch
        g_geo, g_feats = grads
        height, width = t_final.shape
        C = feats.shape[1]
        cast = np.empty(1, feats.dtype)  # a scalar in the features' dtype (see the forward)
        y0, x0 = (t // n_tiles_x(width)) * TILE, (t % n_tiles_x(width)) * TILE
        rows, cols = min(height - y0, TILE), min(width - x0, TILE)
        start = offsets[t]
        furthest = 0
        for r in range(rows):
            for jj in range(cols):
                trans[r * TILE + jj] = t_final[y0 + r, x0 + jj]
                behind[r * TILE + jj] = 0.0
                furthest = max(furthest, n_walked[y0 + r, x0 + jj])
        # Back to front from the furthest walk, in chunks of CHUNK (none if nothing blended).
        for k1 in range(start + furthest, start, -CHUNK):
            k0 = max(k1 - CHUNK, start)
            for r in range(rows):
                row_limit[r] = 0
                for jj in range(cols):  # chunk entries before the row's furthest stop
                    row_limit[r] = max(row_limit[r], n_walked[y0 + r, x0 + jj] - (k0 - start))
            chunk_candidates_kernel(packed, ids, k0, k1, y0, x0, rows, cols, row_limit, geo, cand, n_cand)
            touched[:] = False
            for r in range(rows):
                for jj in range(cols):
                    pix = r * TILE + jj
                    limit = n_walked[y0 + r, x0 + jj] - (k0 - start)  # chunk entries before the stop
                    if limit <= 0:
                        continue
                    px, py = x0 + jj + 0.5, y0 + r + 0.5
                    i, j = y0 + r, x0 + jj
                    T, rest = trans[pix], behind[pix]
                    for m in range(n_cand[pix] - 1, -1, -1):
                        n = cand[pix, m]
                        if n >= limit:
                            continue
                        sig, dx, dy = sigma_kernel(geo, n, px, py)
                        vis = math.exp(-sig)
                        raw = geo[6, n] * vis
                        alpha = min(_ALPHA_MAX, raw)
                        if alpha < _ALPHA_MIN:
                            continue
                        ra = 1.0 / (1.0 - alpha)
                        T *= ra  # the transmittance in front of this Gaussian
                        cast[0] = alpha * T
                        w = cast[0]
                        g = feature_rows[ids[k0 + n]]
                        if not touched[n]:
                            touched[n] = True
                            local_feats[n, :] = 0.0
                            local_geo[n, :] = 0.0
                        f_dot_g = w - w  # zero in the features' dtype
                        for ch in range(C):  # 2D indexing: row views would count references
                            f_dot_g += feats[g, ch] * grad_out[i, j, ch]
                            local_feats[n, ch] += w * grad_out[i, j, ch]
                        # dL/dalpha = T (f . G) - (sum behind of w (f . G)) / (1 - alpha); the
                        # one scalar of the Gaussians behind (gsplat keeps their colour sum instead)
                        v_alpha = T * f_dot_g - rest * ra
                        rest += alpha * T * f_dot_g
                        if raw <= _ALPHA_MAX:  # gsplat: no gradient through the clamp
                            v_sigma = -raw * v_alpha
                            a, b, c = geo[2, n], geo[3, n], geo[4, n]
                            local_geo[n, 0] += v_sigma * (a * dx + b * dy)
                            local_geo[n, 1] += v_sigma * (b * dx + c * dy)
                            local_geo[n, 2] += 0.5 * dx * dx * v_sigma
                            local_geo[n, 3] += dx * dy * v_sigma
                            local_geo[n, 4] += 0.5 * dy * dy * v_sigma
                            local_geo[n, 5] += vis * v_alpha
                    trans[pix], behind[pix] = T, rest
            for n in range(k1 - k0):
                if touched[n]:
                    g = ids[k0 + n]
                    for ch in range(C):
                        g_feats[feature_rows[g], ch] += local_feats[n, ch]
                    for q in range(6):
                        g_geo[g, q] += local_geo[n, q]

    @njit(parallel=True, cache=True)
    def backward_kernel(
        packed, feats, feature_rows, offsets, ids, t_final, n_walked, grad_out, g_geo, g_feats
    ):
        """Tiles round-robin over the workers, each adding into its own ``g_geo[w]``, ``g_feats[w]``."""
        n_tiles = offsets.shape[0] - 1
        workers, C = g_feats.shape[0], feats.shape[1]
        for w in prange(workers):
            # the chunk's geometry and candidates, the pixels' T and sums behind, the chunk's gradients
            scratch = chunk_scratch_kernel() + (
                np.empty(TILE * TILE, np.float64),
                np.empty(TILE * TILE, np.float64),
                np.empty((CHUNK, C), g_feats.dtype),
                np.empty((CHUNK, 6), np.float64),
                np.empty(CHUNK, np.bool_),
            )
            grads = (g_geo[w], g_feats[w])
            for t in range(w, n_tiles, workers):  # round-robin: neighbouring tiles cost alike
                backward_tile_kernel(
                    t, packed, feats, feature_rows, offsets, ids, t_final, n_walked, grad_out, grads, scratch
                )

    @njit(parallel=True, cache=True)
    def sum_workers_kernel(buffers):
        """``buffers[0] += buffers[1:]`` in place, parallel over rows: no new array to fault in."""
        for i in prange(buffers.shape[1]):
            for w in range(1, buffers.shape[0]):
                for j in range(buffers.shape[2]):
                    buffers[0, i, j] += buffers[w, i, j]


def _compiled():
    """The kernels (compiled, or loaded from numba's cache, on first use)."""
    if numba is None:
        raise ImportError("numba is not installed")
    return pack_kernel, bin_tiles_kernel, forward_kernel, backward_kernel, sum_workers_kernel


class NumbaBlend(torch.autograd.Function):
    """``image [H, W, C] = sum over front-to-back pairs of alpha T features`` (see the module doc)."""

    @staticmethod
    def forward(ctx, means2d, conics, opac, features, rows, height, width, splits):
        pack, bin_tiles, forward, *_ = _compiled()
        f, rows = as_numpy(features), as_numpy(rows)
        packed = pack(as_numpy(means2d), as_numpy(conics), as_numpy(opac))
        offsets, ids = bin_tiles(packed, height, width)
        out = prefaulted((height, width, f.shape[1]), f.dtype)
        t_final = prefaulted((height, width), np.float64)
        n_walked = prefaulted((height, width), np.int64)
        with kernel_call():
            forward(packed, f, rows, offsets, ids, out, t_final, n_walked, workers())
        ctx.save_for_backward(features)
        ctx.binned = (packed, rows, offsets, ids, t_final, n_walked)
        ctx.splits = splits
        image = torch.from_numpy(out)
        return tuple(p.contiguous() for p in torch.split(image, list(splits), dim=-1))

    @staticmethod
    def backward(ctx, *grad_images):
        *_, backward, sum_workers = _compiled()
        (features,) = ctx.saved_tensors
        packed, rows, offsets, ids, t_final, n_walked = ctx.binned
        height, width = t_final.shape
        grads = [
            torch.zeros(height, width, c, dtype=features.dtype) if g is None else g
            for g, c in zip(grad_images, ctx.splits, strict=True)
        ]
        grad_out = as_numpy(torch.cat(grads, dim=-1))
        f = as_numpy(features)
        n_workers = workers()
        # Per worker: means2d (2), conics (3), opacity in float64, and the features' gradient.
        g_geo = prefaulted((n_workers, packed.shape[0], 6), np.float64)
        g_feats = prefaulted((n_workers, *f.shape), f.dtype)
        with kernel_call():
            backward(packed, f, rows, offsets, ids, t_final, n_walked, grad_out, g_geo, g_feats)
            sum_workers(g_geo)
            sum_workers(g_feats)
        g_geo = torch.from_numpy(g_geo[0]).to(features.dtype)
        g_feats = torch.from_numpy(g_feats[0])
        return g_geo[:, 0:2], g_geo[:, 2:5], g_geo[:, 5], g_feats, None, None, None, None


def numba_blend(means2d, conics, opacities, features, height, width, splits=None, rows=None):
    """:func:`bevkit.render.rasterize_torch.rasterize_sorted`'s contract, on the compiled kernels (CPU).

    Args:
        means2d: ``[M, 2]`` pixel ``(u, v)``, front to back.
        conics: ``[M, 3]`` ``(a, b, c)``, inverse 2D covariances (positive definite).
        opacities: ``[M]`` in ``[1/255, 1]``.
        features: ``[M, C]`` float32 or float64, or ``[N, C]`` with ``rows``.
        splits: optional channel counts summing to ``C``.
        rows: optional ``[M]`` int64, the row of ``features`` of each Gaussian: the kernels
            read the features in place instead of a sorted copy (and its gradient's scatter,
            about 11 ms of a 40k BEV step).

    Returns:
        ``[H, W, C]`` (or the tuple of splits), differentiable in all four inputs.
    """
    C = features.shape[1]
    split_list = (C,) if splits is None else tuple(int(c) for c in splits)
    if sum(split_list) != C:
        raise ValueError(f"splits {split_list} must sum to the {C} feature channels")
    dtype = features.dtype
    M = means2d.shape[0]
    if rows is None:
        if features.shape[0] != M:
            raise ValueError(f"features has {features.shape[0]} rows for {M} Gaussians; pass rows")
        rows = torch.arange(M)
    elif rows.shape != (M,) or (M and not 0 <= int(rows.min()) <= int(rows.max()) < features.shape[0]):
        raise ValueError(f"rows must be [{M}] indices into the {features.shape[0]} feature rows")
    parts = NumbaBlend.apply(
        means2d.to(dtype),
        conics.to(dtype),
        opacities.to(dtype),
        features,
        rows.to(torch.int64),
        int(height),
        int(width),
        split_list,
    )
    return parts[0] if splits is None else parts
