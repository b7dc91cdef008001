"""Compiled CPU alpha blending of projected 2D Gaussians (numba), forward and backward.

The same contract as :func:`bevkit.render.rasterize_torch.rasterize_sorted` and the same
gsplat 1.5.3 rules (pixel centres at ``(j + 0.5, i + 0.5)``, ``alpha = min(0.999, o
exp(-sigma))``, pairs below 1/255 skipped, a pixel stops before the Gaussian that would bring
``T`` to ``1e-4`` or below, no gradient through the 0.999 clamp), structured like gsplat's
CUDA kernels rather than like the torch backend's sparse products:

1. **Tile binning.** Each Gaussian's 2D parameters, padded ``alpha >= 1/255`` level, opacity
   and ``exp(-a)`` are packed into one float64 row; its padded ellipse gives a box of
   ``TILE x TILE`` tiles; a count, a prefix sum and a fill list every tile's Gaussians. The
   input order is front to back, and the fill keeps it, so no per-tile sort is needed (gsplat
   sorts by ``(tile, depth)`` keys because its input is not sorted).
2. **Forward**, parallel over tiles: a tile takes its Gaussians front to back, and cuts each
   one's padded ellipse into one exact column span per tile row; the pixels of the spans that
   have not stopped blend it (float64 transmittance, early stop), with ``exp(-sigma)`` stepped
   along the span (:func:`span_exp_kernel`). So a pixel evaluates only the Gaussians that can
   reach it (in the 40k BEV scene about 56 of a tile's ~500), in the order gsplat's per-pixel
   loop does, while the Gaussian's parameters and feature row stay in registers and L1 over its
   pixels. Rows whose pixels all stopped are skipped; the tile ends when every pixel stopped. A
   pixel keeps its final ``T`` and how far along the tile's list it blended. The depth image
   (``sum w z``) and the alpha image (``1 - T``) are kept apart from the features.
3. **Backward**, parallel over tiles: the same spans, the tile's Gaussians back to front from
   the furthest pixel's stop; each pixel recovers ``T`` in front of a Gaussian by dividing its
   stored final value by ``1 - alpha``, as gsplat does, and keeps one running sum of what lies
   behind. No per-pair tensor is ever built. A Gaussian's gradients over the tile gather in
   scalars and one channel row and go once to its worker's buffers (tiles are dealt
   round-robin to ``workers`` workers, so the sum is deterministic), which are summed in place
   at the end.

Every input is read in place through the front-to-back order (:class:`NumbaBlend`), so the
renderer hands over the projection's outputs and the feature table unsorted, and every gradient
lands in the rows it came from.

The hot loops index 2D arrays (``feats[g, ch]``) rather than taking row views, whose
reference counting is an atomic shared by the threads, and every large buffer is filled
before a parallel loop (:func:`~bevkit.render.numba_runtime.prefaulted`). A tile's Gaussians
are in depth order, so their rows lie at random places in large arrays: the tile kernels
:func:`prefetch` each one's rows a few list entries ahead.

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
    from llvmlite import ir
    from numba import njit, prange
    from numba.core import cgutils
    from numba.extending import intrinsic, overload
except ImportError:  # pragma: no cover - exercised through bevkit.render.api's fallback
    numba = None

__all__ = ["TILE", "numba_blend", "numba_blend_visible", "NumbaBlend"]

# gsplat's tile size. Measured against 8 on the 40k BEV scene (kernels alone, 2 threads, four
# alternating pairs): the backward 60-84 ms against 85-93 ms, the forward about the same; a
# Gaussian then meets about 1.7x fewer tiles, so fewer per-tile span cuts and gradient flushes.
TILE = 16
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


# How many list entries ahead the tile kernels fetch a Gaussian's rows (see ``prefetch``).
_AHEAD_FORWARD = 3
_AHEAD_BACKWARD = 2

if numba is not None:  # without numba the api falls back to torch, or names what to install

    @intrinsic
    def prefetch(typingctx, arr, i, j):
        """Ask the CPU for the cache line of ``arr[i, j]`` (``arr[i]`` if 1D), to read and keep.

        A tile's Gaussians are in depth order, so their rows of the packed table, the features and
        the gradient buffers lie at random places in arrays of megabytes; each Gaussian's first
        touch of them waited on memory. Fetched a few entries ahead, while the current Gaussian's
        pixels run, the 40k BEV scene's kernels took about a quarter less time (forward 45 -> 33 ms,
        backward 74 -> 57 ms, one thread; docs/rasteriser.md). numba has no prefetch, hence LLVM's
        intrinsic.
        """

        def codegen(context, builder, signature, args):
            aryty = signature.args[0]
            ary = context.make_array(aryty)(context, builder, args[0])
            index = [args[1], args[2]][: aryty.ndim]
            ptr = cgutils.get_item_pointer(context, builder, aryty, ary, index, wraparound=False)
            i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
            # The intrinsic's name carries the pointer type: "p0" under opaque pointers (LLVM 15+).
            name = "llvm.prefetch.p0" if str(i8p) == "ptr" else "llvm.prefetch.p0i8"
            fn = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]), name
            )
            # (address, read, keep in every cache level, data cache)
            builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
            return context.get_dummy_value()

        return numba.types.void(arr, numba.types.intp, numba.types.intp), codegen

    @njit(cache=True)
    def prefetch_gaussian_kernel(per_gaussian, per_row, per_row_scalar, g, row):
        """Prefetch row ``g`` of ``per_gaussian [M, K]``, row ``row`` of ``per_row [N, C]`` (every
        64-byte line) and element ``row`` of ``per_row_scalar [N]``."""
        prefetch(per_gaussian, g, 0)
        prefetch(per_row_scalar, row, 0)
        step = max(1, 64 // per_row.itemsize)
        for ch in range(0, per_row.shape[1], step):
            prefetch(per_row, row, ch)

    def in_dtype_of(like, x):
        """``x`` as a scalar of ``like``'s dtype, inside compiled code (see the overload below)."""
        raise NotImplementedError("compiled code only")

    @overload(in_dtype_of)
    def _in_dtype_of(like, x):
        # The channel loops stay SIMD in the features' dtype (float32 lanes for float32 features);
        # a one-element array as the cast cost a store and a load on every pair's path (the
        # six-view scene's kernels 6-7 % slower).
        if like.dtype == numba.types.float32:
            return lambda like, x: np.float32(x)
        return lambda like, x: np.float64(x)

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
    def pack_kernel(means2d, conics, opac, geo_rows):
        """``[M, 8]`` float64 ``(mx, my, a, b, c, level, opacity, exp(-a))`` of the Gaussians
        ``geo_rows``, front to back: what a tile reads of each (``exp(-a)`` steps the exponential
        along a pixel row, see :func:`span_exp_kernel`)."""
        M = geo_rows.shape[0]
        packed = np.empty((M, 8), np.float64)
        for k in range(M):
            g = geo_rows[k]
            packed[k, 0], packed[k, 1] = means2d[g, 0], means2d[g, 1]
            packed[k, 2], packed[k, 3], packed[k, 4] = conics[g, 0], conics[g, 1], conics[g, 2]
            packed[k, 5] = level_kernel(opac[g])
            packed[k, 6] = opac[g]
            packed[k, 7] = math.exp(-packed[k, 2])  # in float64, also for float32 conics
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
    def n_tiles_x(width):
        return (width + TILE - 1) // TILE

    @njit(cache=True)
    def sigma_kernel(mx, my, a, b, c, px, py):
        """``(sigma, dx, dy)`` of a Gaussian at pixel centre ``(px, py)``; the forward and the backward
        share it (compiled without fast-math), so both take the same 1/255 decisions bit for bit."""
        dx = mx - px
        dy = my - py
        return 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy, dx, dy

    @njit(cache=True)
    def span_exp_kernel(mx, my, a, b, c, px, py):
        """``exp(-sigma)`` at the pixel centre ``(px, py)`` and ``exp(-d)``, ``d`` the step of
        ``sigma`` to the next pixel of the row.

        Along a pixel row ``sigma`` is a quadratic in the column: ``d = a (0.5 - dx) - b dy``, and
        ``d`` grows by ``a`` per pixel. So a span needs two exponentials, not one per pixel: the
        next pixel's ``exp(-sigma)`` is this one's times ``exp(-d)``, and ``exp(-d)`` is then
        multiplied by ``exp(-a)``. The forward and the backward both step this way, so they take
        the same 1/255 decisions; in float64 the stepping drifts by under 1e-14 over a tile row.
        """
        sig, dx, dy = sigma_kernel(mx, my, a, b, c, px, py)
        return math.exp(-sig), math.exp(b * dy - a * (0.5 - dx))

    @njit(cache=True)
    def next_pixel_kernel(vis, step, ratio):
        """``exp(-sigma)`` and its step at the next pixel of the row (see :func:`span_exp_kernel`).

        Compiled without fast-math, like the rest of the per-pixel arithmetic of ``sigma``, so the
        compiler cannot regroup the products differently in the forward and the backward."""
        return vis * step, step * ratio

    @njit(cache=True)
    def row_span_kernel(mx, my, a, b, det, level, inv_a, y, x0, cols):
        """The tile columns ``(j0, j1)`` (inclusive; empty if j0 > j1) where the padded ellipse
        ``0.5 a dx^2 + b dx dy + 0.5 c dy^2 <= level`` holds on the pixel row whose centre is ``y``."""
        dy = my - y
        disc = 2.0 * a * level - det * dy * dy
        if disc < 0.0:
            return 0, -1
        centre = mx + b * dy * inv_a - x0 - 0.5
        half = math.sqrt(disc) * inv_a + _SPAN_PAD
        return max(int(math.ceil(centre - half)), 0), min(int(math.floor(centre + half)), cols - 1)

    @njit(cache=True)
    def row_range_kernel(my, a, det, level, y0, rows):
        """The tile rows ``(r0, r1)`` (inclusive) the padded ellipse reaches."""
        ey = math.sqrt(2.0 * level * a / det) + _SPAN_PAD
        return max(int(math.ceil(my - ey - 0.5 - y0)), 0), min(int(math.floor(my + ey - 0.5 - y0)), rows - 1)

    @njit(cache=True)
    def gaussian_in_tile_kernel(packed, g, y0, rows):
        """Packed Gaussian ``g``'s ``(mx, my, a, b, c, level, o, exp(-a))``, ``det``, ``1 / a`` and the
        tile rows ``(r0, r1)`` its padded ellipse reaches (none, ``r0 > r1``, if it never reaches 1/255)."""
        mx, my, a, b, c, level, o, ratio = (
            packed[g, 0],
            packed[g, 1],
            packed[g, 2],
            packed[g, 3],
            packed[g, 4],
            packed[g, 5],
            packed[g, 6],
            packed[g, 7],
        )
        det = max(a * c - b * b, 1e-300)
        inv_a = 1.0 / a
        if level < 0.0:
            return mx, my, a, b, c, level, o, ratio, det, inv_a, 0, -1
        r0, r1 = row_range_kernel(my, a, det, level, y0, rows)
        return mx, my, a, b, c, level, o, ratio, det, inv_a, r0, r1

    @njit(cache=True, fastmath=_VECTOR_MATH)
    def forward_tile_kernel(t, packed, table, offsets, ids, images, t_final, n_walked, scratch):
        """Blend tile ``t``: its Gaussians front to back, each over the tile pixels its ellipse covers.

        ``table`` is ``(feats [N, C], depths [N], rows [M])`` and ``images`` is ``(out [H, W, C],
        out_depth [H, W], out_alpha [H, W])`` (see :func:`forward_kernel`).
        """
        feats, depths, feature_rows = table
        out, out_depth, out_alpha = images
        acc, acc_depth, trans, stop_t, walked, row_live = scratch
        height, width = t_final.shape
        C = feats.shape[1]
        y0, x0 = (t // n_tiles_x(width)) * TILE, (t % n_tiles_x(width)) * TILE
        rows, cols = min(height - y0, TILE), min(width - x0, TILE)
        start, stop = offsets[t], offsets[t + 1]
        acc[:] = 0.0
        acc_depth[:] = 0.0
        trans[:] = 1.0
        walked[:] = 0
        for r in range(TILE):
            row_live[r] = cols if r < rows else 0
        live = rows * cols
        for k in range(start, stop):
            g = ids[k]
            if k + _AHEAD_FORWARD < stop:
                ahead = ids[k + _AHEAD_FORWARD]
                prefetch_gaussian_kernel(packed, feats, depths, ahead, feature_rows[ahead])
                if k + 2 * _AHEAD_FORWARD < stop:
                    prefetch(feature_rows, ids[k + 2 * _AHEAD_FORWARD], 0)
            mx, my, a, b, c, level, o, ratio, det, inv_a, r0, r1 = gaussian_in_tile_kernel(
                packed, g, y0, rows
            )
            row = feature_rows[g]
            z = depths[row]
            for r in range(r0, r1 + 1):
                if row_live[r] == 0:
                    continue
                py = y0 + r + 0.5
                j0, j1 = row_span_kernel(mx, my, a, b, det, level, inv_a, py, x0, cols)
                if j0 > j1:
                    continue
                vis, step = span_exp_kernel(mx, my, a, b, c, x0 + j0 + 0.5, py)
                for jj in range(j0, j1 + 1):
                    pix = r * TILE + jj
                    raw = o * vis
                    vis, step = next_pixel_kernel(vis, step, ratio)
                    T = trans[pix]
                    if T == 0.0:  # stopped (a live T is above _T_MIN); one load, no flag array
                        continue
                    alpha = min(_ALPHA_MAX, raw)
                    if alpha < _ALPHA_MIN:
                        continue
                    next_t = T * (1.0 - alpha)
                    if next_t <= _T_MIN:
                        stop_t[pix] = T
                        trans[pix] = 0.0
                        live -= 1
                        row_live[r] -= 1
                        continue
                    w = in_dtype_of(feats, alpha * T)
                    for ch in range(C):  # 2D indexing: a row view would count references
                        acc[pix, ch] += w * feats[row, ch]
                    acc_depth[pix] += alpha * T * z
                    trans[pix] = next_t
                    walked[pix] = k - start + 1  # within the tile's list
            if live == 0:
                break
        for r in range(rows):
            for jj in range(cols):
                pix = r * TILE + jj
                i, j = y0 + r, x0 + jj
                T = trans[pix] if trans[pix] != 0.0 else stop_t[pix]
                t_final[i, j] = T
                n_walked[i, j] = walked[pix]
                out_depth[i, j] = acc_depth[pix]
                out_alpha[i, j] = 1.0 - T
                for ch in range(C):
                    out[i, j, ch] = acc[pix, ch]

    @njit(parallel=True, cache=True)
    def forward_kernel(packed, table, offsets, ids, images, t_final, n_walked, workers):
        """Tiles dealt round-robin to ``workers``, each with its own scratch (allocated once).

        ``table = (feats [N, C], depths [N], rows [M])``: sorted Gaussian ``g`` blends row
        ``rows[g]`` of the features and of the depths. ``images = (out [H, W, C], out_depth [H, W],
        out_alpha [H, W])``: the blended features, the blended depth (``sum w z``) and ``1 - T``.
        """
        n_tiles = offsets.shape[0] - 1
        feats = table[0]
        C = feats.shape[1]
        for w in prange(workers):
            # the pixels' feature and depth sums, T (0 once stopped), T at the stop and walks, and
            # each row's live pixels
            scratch = (
                np.empty((TILE * TILE, C), feats.dtype),
                np.empty(TILE * TILE, np.float64),
                np.empty(TILE * TILE, np.float64),
                np.empty(TILE * TILE, np.float64),
                np.empty(TILE * TILE, np.int64),
                np.empty(TILE, np.int64),
            )
            for t in range(w, n_tiles, workers):
                forward_tile_kernel(t, packed, table, offsets, ids, images, t_final, n_walked, scratch)

    @njit(cache=True, fastmath=_VECTOR_MATH)
    def span_dots_kernel(feats, row, grad_out, i, j0, j1, dots, offset):
        """``dots[jj - offset] = feats[row] . grad_out[i, jj]`` for the columns ``jj`` in ``[j0, j1]``.

        Four pixels share one pass over the channels, so their four reductions run side by side;
        computed inside the backward's per-pixel loop, each reduction waited on the scalar work
        around it (measured: the backward of the 40k BEV scene 14-16 % faster this way).
        """
        zero = feats[row, 0] - feats[row, 0]  # zero in the features' dtype
        j = j0
        while j + 3 <= j1:
            s0 = s1 = s2 = s3 = zero
            for ch in range(feats.shape[1]):
                f = feats[row, ch]
                s0 += f * grad_out[i, j, ch]
                s1 += f * grad_out[i, j + 1, ch]
                s2 += f * grad_out[i, j + 2, ch]
                s3 += f * grad_out[i, j + 3, ch]
            k = j - offset
            dots[k], dots[k + 1], dots[k + 2], dots[k + 3] = s0, s1, s2, s3
            j += 4
        while j <= j1:
            s0 = zero
            for ch in range(feats.shape[1]):
                s0 += feats[row, ch] * grad_out[i, j, ch]
            dots[j - offset] = s0
            j += 1

    @njit(cache=True, fastmath=_VECTOR_MATH)
    def backward_tile_kernel(t, packed, table, offsets, ids, t_final, n_walked, grad_images, grads, scratch):
        """Tile ``t``'s Gaussians back to front from the furthest pixel's stop (gsplat's backward).

        Each pixel recovers ``T`` in front of a Gaussian by dividing by ``1 - alpha``, starting
        from its stored final value, and keeps one running sum of what lies behind. A Gaussian's
        gradients over the tile's pixels gather in scalars and one channel row, and go to the
        worker's buffers once. The depth is one more channel with value ``z``, the alpha one
        with value 1 (``1 - T = sum w``), and neither has a row in ``feats``.
        """
        feats, depths, feature_rows = table
        grad_out, grad_depth, grad_alpha = grad_images
        trans, behind, limit, row_limit, v_feat, dots = scratch
        g_geo, g_feats, g_depths = grads
        height, width = t_final.shape
        C = feats.shape[1]
        y0, x0 = (t // n_tiles_x(width)) * TILE, (t % n_tiles_x(width)) * TILE
        rows, cols = min(height - y0, TILE), min(width - x0, TILE)
        start = offsets[t]
        furthest = 0
        for r in range(TILE):
            row_limit[r] = 0
        for r in range(rows):
            for jj in range(cols):
                pix = r * TILE + jj
                trans[pix] = t_final[y0 + r, x0 + jj]
                behind[pix] = 0.0
                limit[pix] = n_walked[y0 + r, x0 + jj]  # list entries before the pixel's stop
                row_limit[r] = max(row_limit[r], limit[pix])
                furthest = max(furthest, limit[pix])
        for n in range(furthest - 1, -1, -1):
            g = ids[start + n]
            if n >= _AHEAD_BACKWARD:
                ahead = ids[start + n - _AHEAD_BACKWARD]
                ahead_row = feature_rows[ahead]
                prefetch_gaussian_kernel(packed, feats, depths, ahead, ahead_row)
                prefetch_gaussian_kernel(g_geo, g_feats, g_depths, ahead, ahead_row)
            mx, my, a, b, c, level, o, ratio, det, inv_a, r0, r1 = gaussian_in_tile_kernel(
                packed, g, y0, rows
            )
            row = feature_rows[g]
            z = depths[row]
            touched = False
            v_mx = v_my = v_a = v_b = v_c = v_o = v_z = 0.0
            for r in range(r0, r1 + 1):
                if n >= row_limit[r]:
                    continue
                py = y0 + r + 0.5
                i = y0 + r
                j0, j1 = row_span_kernel(mx, my, a, b, det, level, inv_a, py, x0, cols)
                if j0 > j1:
                    continue
                vis_next, step = span_exp_kernel(mx, my, a, b, c, x0 + j0 + 0.5, py)
                dy = my - py
                span_dots_kernel(feats, row, grad_out, i, x0 + j0, x0 + j1, dots, x0)
                for jj in range(j0, j1 + 1):
                    pix = r * TILE + jj
                    vis = vis_next
                    vis_next, step = next_pixel_kernel(vis_next, step, ratio)
                    if n >= limit[pix]:
                        continue
                    raw = o * vis
                    alpha = min(_ALPHA_MAX, raw)
                    if alpha < _ALPHA_MIN:
                        continue
                    j = x0 + jj
                    ra = 1.0 / (1.0 - alpha)
                    T = trans[pix] * ra  # the transmittance in front of this Gaussian
                    trans[pix] = T
                    w = in_dtype_of(feats, alpha * T)
                    if not touched:
                        touched = True
                        v_feat[:] = 0.0
                    f_dot_g = dots[jj]
                    for ch in range(C):  # 2D indexing: row views would count references
                        v_feat[ch] += w * grad_out[i, j, ch]
                    g_z = grad_depth[i, j]
                    f_dot_g_all = f_dot_g + z * g_z + grad_alpha[i, j]
                    v_z += alpha * T * g_z
                    # dL/dalpha = T (f . G) - (sum behind of w (f . G)) / (1 - alpha); the
                    # one scalar of the Gaussians behind (gsplat keeps their colour sum instead)
                    rest = behind[pix]
                    v_alpha = T * f_dot_g_all - rest * ra
                    behind[pix] = rest + alpha * T * f_dot_g_all
                    if raw <= _ALPHA_MAX:  # gsplat: no gradient through the clamp
                        dx = mx - (j + 0.5)
                        v_sigma = -raw * v_alpha
                        v_mx += v_sigma * (a * dx + b * dy)
                        v_my += v_sigma * (b * dx + c * dy)
                        v_a += 0.5 * dx * dx * v_sigma
                        v_b += dx * dy * v_sigma
                        v_c += 0.5 * dy * dy * v_sigma
                        v_o += vis * v_alpha
            if touched:
                for ch in range(C):
                    g_feats[row, ch] += v_feat[ch]
                g_depths[row] += v_z
                g_geo[g, 0] += v_mx
                g_geo[g, 1] += v_my
                g_geo[g, 2] += v_a
                g_geo[g, 3] += v_b
                g_geo[g, 4] += v_c
                g_geo[g, 5] += v_o

    @njit(parallel=True, cache=True)
    def backward_kernel(
        packed, table, offsets, ids, t_final, n_walked, grad_images, g_geo, g_feats, g_depths
    ):
        """Tiles round-robin over the workers, each adding into its own ``g_geo[w]``, ``g_feats[w]``
        and ``g_depths[w]``; ``grad_images`` are the gradients of :func:`forward_kernel`'s images."""
        n_tiles = offsets.shape[0] - 1
        workers, C = g_feats.shape[0], table[0].shape[1]
        for w in prange(workers):
            # the pixels' T, sums behind and stops, each row's furthest stop, a Gaussian's feature
            # gradient, and the f . G of a span's pixels
            scratch = (
                np.empty(TILE * TILE, np.float64),
                np.empty(TILE * TILE, np.float64),
                np.empty(TILE * TILE, np.int64),
                np.empty(TILE, np.int64),
                np.empty(C, g_feats.dtype),
                np.empty(TILE, g_feats.dtype),
            )
            grads = (g_geo[w], g_feats[w], g_depths[w])
            for t in range(w, n_tiles, workers):  # round-robin: neighbouring tiles cost alike
                backward_tile_kernel(
                    t, packed, table, offsets, ids, t_final, n_walked, grad_images, grads, scratch
                )

    @njit(parallel=True, cache=True)
    def sum_workers_kernel(buffers):
        """``buffers[0] += buffers[1:]`` in place, parallel over rows: no new array to fault in."""
        for i in prange(buffers.shape[1]):
            for w in range(1, buffers.shape[0]):
                for j in range(buffers.shape[2]):
                    buffers[0, i, j] += buffers[w, i, j]

    @njit(parallel=True, cache=True)
    def scatter_geo_kernel(g_geo, geo_rows, v_means2d, v_conics, v_opac):
        """The workers' ``g_geo [workers, M, 6]`` (front-to-back order), summed in worker order, into
        rows ``geo_rows`` (distinct) of the means', conics' and opacities' gradients (the other rows
        stay 0).

        In one compiled pass: the same step in NumPy (a zero table, a fancy-index assignment, three
        column copies) took 9 ms of the 160k BEV step's backward, and in torch its parallel ops
        left a spinning OpenMP thread beside the projection's backward kernel.
        """
        for k in prange(geo_rows.shape[0]):
            g = geo_rows[k]
            for q in range(6):
                total = g_geo[0, k, q]
                for w in range(1, g_geo.shape[0]):
                    total += g_geo[w, k, q]
                if q < 2:
                    v_means2d[g, q] = total
                elif q < 5:
                    v_conics[g, q - 2] = total
                else:
                    v_opac[g] = total


def _compiled():
    """The kernels (compiled, or loaded from numba's cache, on first use)."""
    if numba is None:
        raise ImportError("numba is not installed")
    return (
        pack_kernel,
        bin_tiles_kernel,
        forward_kernel,
        backward_kernel,
        sum_workers_kernel,
        scatter_geo_kernel,
    )


class NumbaBlend(torch.autograd.Function):
    """``(image [H, W, C], depth [H, W], alpha [H, W])``: ``sum alpha T`` of the features and of the
    depths over the front-to-back pairs, and ``1 - T`` (see the module doc).

    The ``k``-th Gaussian front to back is row ``geo_rows[k]`` of ``means2d``, ``conics`` and
    ``opac`` (distinct rows) and row ``feature_rows[k]`` of ``features`` and ``depths``: the
    kernels read every input in place, so no sorted copy is made, and every gradient lands in
    the rows it came from.
    """

    @staticmethod
    def forward(ctx, means2d, conics, opac, features, depths, geo_rows, feature_rows, height, width):
        pack, bin_tiles, forward, *_ = _compiled()
        table = (as_numpy(features), as_numpy(depths), as_numpy(feature_rows))
        geo = (as_numpy(means2d), as_numpy(conics), as_numpy(opac))
        packed = pack(*geo, as_numpy(geo_rows))
        offsets, ids = bin_tiles(packed, height, width)
        dtype = table[0].dtype
        images = (
            prefaulted((height, width, table[0].shape[1]), dtype),
            prefaulted((height, width), dtype),
            prefaulted((height, width), dtype),
        )
        t_final = prefaulted((height, width), np.float64)
        n_walked = prefaulted((height, width), np.int64)
        with kernel_call():
            forward(packed, table, offsets, ids, images, t_final, n_walked, workers())
        ctx.binned = (packed, table, offsets, ids, t_final, n_walked)
        ctx.geo_rows, ctx.n_geo = geo_rows, means2d.shape[0]
        return tuple(torch.from_numpy(image) for image in images)

    @staticmethod
    def backward(ctx, *grad_images):
        *_, backward, sum_workers, scatter_geo = _compiled()
        packed, table, offsets, ids, t_final, n_walked = ctx.binned
        feats = table[0]
        shapes = ((*t_final.shape, feats.shape[1]), t_final.shape, t_final.shape)
        grads = tuple(
            np.zeros(shape, feats.dtype) if g is None else as_numpy(g)
            for g, shape in zip(grad_images, shapes, strict=True)
        )
        n_workers = workers()
        # Per worker: means2d (2), conics (3), opacity in float64; the features' and depths' gradients.
        g_geo = prefaulted((n_workers, packed.shape[0], 6), np.float64)
        g_feats = prefaulted((n_workers, *feats.shape), feats.dtype)
        g_depths = prefaulted((n_workers, feats.shape[0]), np.float64)
        v_geo = (
            prefaulted((ctx.n_geo, 2), feats.dtype),
            prefaulted((ctx.n_geo, 3), feats.dtype),
            prefaulted(ctx.n_geo, feats.dtype),
        )
        with kernel_call():
            backward(packed, table, offsets, ids, t_final, n_walked, grads, g_geo, g_feats, g_depths)
            scatter_geo(g_geo, as_numpy(ctx.geo_rows), *v_geo)
            sum_workers(g_feats)
            sum_workers(g_depths[..., None])
        g_depths = torch.from_numpy(g_depths[0].astype(feats.dtype, copy=False))
        return (
            *(torch.from_numpy(v) for v in v_geo),
            torch.from_numpy(g_feats[0]),
            g_depths,
            None,
            None,
            None,
            None,
        )


def numba_blend_visible(means2d, conics, opacities, features, depths, visible, height, width):
    """The renderer's blend on the compiled kernels (CPU): the ``visible`` Gaussians nearest first.

    Args:
        means2d: ``[N, 2]`` pixel ``(u, v)``.
        conics: ``[N, 3]`` ``(a, b, c)``, inverse 2D covariances (positive definite where visible).
        opacities: ``[N]`` in ``[0, 1]``.
        features: ``[N, C]`` float32 or float64.
        depths: ``[N]`` camera z, the sort key and the depth image's channel.
        visible: ``[N]`` bool, the Gaussians to blend (finite depths above the near plane).

    Returns:
        ``(features [H, W, C], depth [H, W], alpha [H, W])``: ``sum w f``, ``sum w z`` and
        ``1 - T`` with ``w = alpha T``, differentiable in the five float tensors; the order is
        :func:`bevkit.render.order_numba.front_to_back`, the torch backend's.
    """
    from .order_numba import front_to_back

    dtype = features.dtype
    order = front_to_back(depths.detach(), visible)
    geo = (means2d.to(dtype), conics.to(dtype), opacities.to(dtype))
    return NumbaBlend.apply(*geo, features, depths.to(dtype), order, order, int(height), int(width))


def numba_blend(means2d, conics, opacities, features, height, width, splits=None, rows=None):
    """:func:`bevkit.render.rasterize_torch.rasterize_sorted`'s contract, on the compiled kernels (CPU).

    Args:
        means2d: ``[M, 2]`` pixel ``(u, v)``, front to back.
        conics: ``[M, 3]`` ``(a, b, c)``, inverse 2D covariances (positive definite).
        opacities: ``[M]`` in ``[1/255, 1]``.
        features: ``[M, C]`` float32 or float64, or ``[N, C]`` with ``rows``.
        splits: optional channel counts summing to ``C``.
        rows: optional ``[M]`` int64, the row of ``features`` of each Gaussian (read in place).

    Returns:
        ``[H, W, C]`` (or the tuple of splits), differentiable in all four inputs.
    """
    C, M, dtype = features.shape[1], means2d.shape[0], features.dtype
    split_list = (C,) if splits is None else tuple(int(c) for c in splits)
    if sum(split_list) != C:
        raise ValueError(f"splits {split_list} must sum to the {C} feature channels")
    if rows is None:
        if features.shape[0] != M:
            raise ValueError(f"features has {features.shape[0]} rows for {M} Gaussians; pass rows")
        rows = torch.arange(M)
    elif rows.shape != (M,) or (M and not 0 <= int(rows.min()) <= int(rows.max()) < features.shape[0]):
        raise ValueError(f"rows must be [{M}] indices into the {features.shape[0]} feature rows")
    geo = (means2d.to(dtype), conics.to(dtype), opacities.to(dtype))
    no_depths = features.new_zeros(features.shape[0])  # no depth channel here: a constant
    image, _, _ = NumbaBlend.apply(
        *geo, features, no_depths, torch.arange(M), rows.to(torch.int64), int(height), int(width)
    )
    if splits is None:
        return image
    return tuple(p.contiguous() for p in torch.split(image, list(split_list), dim=-1))
