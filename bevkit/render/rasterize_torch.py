"""Pure-PyTorch alpha blending of projected 2D Gaussians, with a hand-written backward.

The rules are gsplat 1.5.3's: pixel centres at ``(j + 0.5, i + 0.5)``,
``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy``, ``alpha = min(0.999, o exp(-sigma))``, a pair is
skipped when ``sigma < 0`` or ``alpha < 1/255``, and a pixel stops before the Gaussian that
would bring its transmittance to ``T <= 1e-4``. Gaussians blend front to back in the order
they are given (the caller sorts them by camera depth).

How it runs (see ``docs/rasteriser.md``):

1. Each Gaussian's ``alpha >= 1/255`` ellipse is cut into row segments, and each segment
   into blocks of ``BLOCK`` pixels; a (Gaussian, block) pair carries ``BLOCK`` lanes.
2. One stable sort of the block pairs by block key puts every pixel's Gaussians in depth
   order without sorting the (much more numerous) pixel pairs.
3. The transmittance is an exclusive segmented cumsum of ``log1p(-alpha)`` in float64 over
   the ``[pairs, BLOCK]`` lanes; the early stop is a mask on its inclusive value.
4. Kept pairs are compacted into a pixel-major CSR matrix ``W [H*W, M]`` of blending
   weights, and the image is ``W @ features`` (an MKL sparse matmul on CPU).
5. The backward reuses the saved weights: ``s = G . f`` per pair (a sampled matmul),
   a reverse segmented cumsum for the transmittance terms, and two Gaussian-major sparse
   matmuls for the feature gradient and the moments of the 2D-mean/conic gradients.

Work is split into chunks of consecutive (depth-sorted) Gaussians whose lane count fits
``lane_budget``; the per-pixel log transmittance carries from one chunk to the next, so
memory stays bounded whatever the footprints.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

__all__ = ["rasterize_sorted", "BLOCK", "ALPHA_MAX", "T_MIN", "DEFAULT_LANE_BUDGET"]

BLOCK = 8
ALPHA_MAX = 0.999
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
LOG_T_MIN = math.log(T_MIN)
DEFAULT_LANE_BUDGET = 1 << 23
# Candidate ellipses use a slightly larger threshold so float rounding never drops a
# pixel whose exact alpha reaches 1/255; the exact test then filters.
_THRESHOLD_PAD = 1e-3


@dataclass
class _ChunkPairs:
    """The kept (pixel, Gaussian) pairs of one chunk, pixel-major (CSR), each pixel front to back.

    ``gauss`` is relative to the chunk start. ``gauss_major`` is the position of each
    pair in the Gaussian-major order (filled only when a backward is needed).
    """

    start: int
    stop: int
    crow: torch.Tensor  # [H*W + 1] int32
    pixel: torch.Tensor  # [P] int32
    gauss: torch.Tensor  # [P] int32
    alpha: torch.Tensor  # [P]
    weight: torch.Tensor  # [P]
    gauss_crow: torch.Tensor | None = None  # [M_chunk + 1] int32
    gauss_major: torch.Tensor | None = None  # [P] int64


def _ragged_arange(counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For ``counts [K]`` return ``owner [sum]`` and ``local [sum]`` (0..counts[k]-1 per owner)."""
    total = int(counts.sum())
    owner = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts,
                                    output_size=total)
    starts = torch.cumsum(counts, 0) - counts
    local = torch.arange(total, device=counts.device) - starts[owner]
    return owner, local


def _ellipse_threshold(opac: torch.Tensor) -> torch.Tensor:
    """``sigma`` bound of ``alpha >= 1/255`` per Gaussian (float64), padded for rounding."""
    level = torch.log(opac.double() * 255.0).clamp_min(0.0)
    return level * (1.0 + _THRESHOLD_PAD) + _THRESHOLD_PAD


def _lane_estimate(means2d, conics, opac, height, width) -> torch.Tensor:
    """Upper bound on the lanes ``[M]`` each Gaussian expands to (rows x blocks x BLOCK)."""
    a, b, c = conics.double().unbind(-1)
    det = (a * c - b * b).clamp_min(1e-300)
    level = _ellipse_threshold(opac)
    ex = torch.sqrt(2 * level * c / det)
    ey = torch.sqrt(2 * level * a / det)
    rows = torch.clamp(2 * ey + 2, max=height)
    blocks = torch.clamp((2 * ex + 2) / BLOCK + 2, max=math.ceil(width / BLOCK))
    return (rows * blocks * BLOCK).clamp_min(1.0)


def _chunk_bounds(lanes: torch.Tensor, budget: int) -> list[tuple[int, int]]:
    """Split ``[0, M)`` into consecutive ranges whose summed lane estimate stays near ``budget``."""
    M = lanes.numel()
    if M == 0:
        return []
    total = float(lanes.sum())
    if total <= budget:
        return [(0, M)]
    cum = torch.cumsum(lanes, 0)
    marks = torch.arange(1, int(total // budget) + 1, dtype=cum.dtype, device=cum.device) * budget
    cuts = torch.searchsorted(cum, marks).tolist()
    bounds, start = [], 0
    for cut in cuts + [M]:
        stop = max(min(cut, M), start + 1)
        if stop > start and start < M:
            bounds.append((start, stop))
            start = stop
    return bounds


def _expand_chunk(means2d, conics, opac, start, stop, height, width, carry_log_t, need_backward):
    """Kept pairs of Gaussians ``[start, stop)`` and each pixel's summed ``log1p(-alpha)``.

    ``carry_log_t [H*W]`` float64 is the log transmittance left by earlier chunks.
    Returns ``(_ChunkPairs, chunk_log_t [H*W] or None)``.
    """
    device, dtype = means2d.device, means2d.dtype
    H, W = height, width
    n_blocks_row = (W + BLOCK - 1) // BLOCK
    mx, my = means2d[start:stop, 0], means2d[start:stop, 1]
    a, b, c = conics[start:stop].unbind(-1)
    o = opac[start:stop]
    M = stop - start

    # Row segments of the padded alpha >= 1/255 ellipse, computed in float64.
    a64, b64, c64, mx64, my64 = a.double(), b.double(), c.double(), mx.double(), my.double()
    det = (a64 * c64 - b64 * b64).clamp_min(1e-300)
    level = _ellipse_threshold(o)
    ey = torch.sqrt(2 * level * a64 / det)
    row0 = torch.ceil(my64 - ey - 0.5).clamp(0, H)
    row1 = torch.floor(my64 + ey - 0.5).clamp(-1, H - 1)
    n_rows = (row1 - row0 + 1).clamp_min(0).long()
    seg_g, seg_local = _ragged_arange(n_rows)
    seg_row = row0.long()[seg_g] + seg_local
    dy = seg_row.double() + 0.5 - my64[seg_g]
    disc = (2 * a64[seg_g] * level[seg_g] - det[seg_g] * dy * dy).clamp_min(0)
    half = torch.sqrt(disc) / a64[seg_g]
    centre = mx64[seg_g] - b64[seg_g] * dy / a64[seg_g]
    col0 = torch.ceil(centre - half - 0.5).clamp(0, W).long()
    col1 = torch.floor(centre + half - 0.5).clamp(-1, W - 1).long()
    blk0 = torch.div(col0, BLOCK, rounding_mode="floor")
    n_blk = torch.where(col1 >= col0, torch.div(col1, BLOCK, rounding_mode="floor") - blk0 + 1,
                        torch.zeros_like(col0))

    # Block pairs, Gaussian-major (= depth order); a stable sort by block key keeps depth order.
    q_seg, q_local = _ragged_arange(n_blk)
    q_key_gen = seg_row[q_seg] * n_blocks_row + blk0[q_seg] + q_local
    key, perm = torch.sort(q_key_gen.int() if H * n_blocks_row < 2 ** 31 else q_key_gen, stable=True)
    q_g = seg_g[q_seg[perm]]
    key = key.long()
    Q = key.numel()
    if Q == 0:
        return _empty_pairs(start, stop, H, W, M, dtype, device, need_backward), (
            None if carry_log_t is None else torch.zeros_like(carry_log_t))

    q_row = torch.div(key, n_blocks_row, rounding_mode="floor")
    q_blk = key - q_row * n_blocks_row
    lane = torch.arange(BLOCK, device=device)
    cols = q_blk[:, None] * BLOCK + lane  # [Q, BLOCK]
    dx = mx[q_g][:, None] - (cols.to(dtype) + 0.5)
    dyq = (my[q_g] - (q_row.to(dtype) + 0.5))[:, None]
    sigma = 0.5 * (a[q_g][:, None] * dx * dx + c[q_g][:, None] * dyq * dyq) + b[q_g][:, None] * dx * dyq
    alpha = torch.clamp_max(o[q_g][:, None] * torch.exp(-sigma), ALPHA_MAX)
    valid = (sigma >= 0) & (alpha >= ALPHA_MIN) & (cols < W)
    del dx, dyq, sigma

    log_t = torch.where(valid, torch.log1p(-alpha.double()), torch.zeros((), dtype=torch.float64, device=device))
    pixel = (q_row[:, None] * W + cols).clamp_max(H * W - 1)  # padded lanes are never kept
    incl = torch.cumsum(log_t, 0)
    seg_start = torch.ones(Q, dtype=torch.bool, device=device)
    if Q > 1:
        seg_start[1:] = key[1:] != key[:-1]
    first = torch.cummax(torch.where(seg_start, torch.arange(Q, device=device), torch.zeros_like(key)), 0)[0]
    incl -= (incl - log_t)[first]
    if carry_log_t is not None:
        incl += carry_log_t[pixel]
    keep = valid & (incl > LOG_T_MIN)
    excl = incl - log_t
    del incl

    # Compact the kept lanes into pixel-major CSR order: a pair's slot is its pixel's row
    # start plus the number of kept pairs in front of it in that pixel.
    keep_i = keep.to(torch.int32)
    rank = torch.cumsum(keep_i, 0, dtype=torch.int32) - keep_i
    rank -= rank[first].clone()
    flat = torch.nonzero(keep.reshape(-1)).squeeze(1)
    kq = torch.div(flat, BLOCK, rounding_mode="floor")
    pix_k = pixel.reshape(-1)[flat]
    counts = torch.bincount(pix_k, minlength=H * W)
    crow = torch.zeros(H * W + 1, dtype=torch.int64, device=device)
    crow[1:] = torch.cumsum(counts, 0)
    slot = crow[pix_k] + rank.reshape(-1)[flat]
    alpha_k = alpha.reshape(-1)[flat]
    weight_k = alpha_k * torch.exp(excl.reshape(-1)[flat]).to(dtype)
    P = flat.numel()
    out_pixel = torch.empty(P, dtype=torch.int32, device=device)
    out_gauss = torch.empty(P, dtype=torch.int32, device=device)
    out_alpha = torch.empty(P, dtype=dtype, device=device)
    out_weight = torch.empty(P, dtype=dtype, device=device)
    out_pixel[slot] = pix_k.to(torch.int32)
    out_gauss[slot] = q_g[kq].to(torch.int32)
    out_alpha[slot] = alpha_k
    out_weight[slot] = weight_k
    pairs = _ChunkPairs(start=start, stop=stop, crow=crow.to(torch.int32), pixel=out_pixel, gauss=out_gauss,
                        alpha=out_alpha, weight=out_weight)

    if need_backward:
        # Gaussian-major slots: lanes in generation order run (Gaussian, row, block, lane),
        # so a prefix count over generation indices ranks each pair inside its Gaussian.
        gen_index = perm[kq] * BLOCK + (flat - kq * BLOCK)
        marks = torch.zeros(Q * BLOCK, dtype=torch.int32, device=device)
        marks[gen_index] = 1
        gauss_slot = torch.cumsum(marks, 0, dtype=torch.int32)[gen_index].long() - 1
        gauss_major = torch.empty(P, dtype=torch.int64, device=device)
        gauss_major[slot] = gauss_slot
        gcounts = torch.bincount(out_gauss.long(), minlength=M)
        gcrow = torch.zeros(M + 1, dtype=torch.int64, device=device)
        gcrow[1:] = torch.cumsum(gcounts, 0)
        pairs.gauss_crow = gcrow.to(torch.int32)
        pairs.gauss_major = gauss_major

    chunk_log_t = None
    if carry_log_t is not None:
        # All valid lanes, kept or not: a pixel that stopped here stays stopped in later chunks.
        chunk_log_t = torch.bincount(pixel.reshape(-1), weights=log_t.reshape(-1), minlength=H * W)
    return pairs, chunk_log_t


def _empty_pairs(start, stop, H, W, M, dtype, device, need_backward) -> _ChunkPairs:
    none_i = torch.zeros(0, dtype=torch.int32, device=device)
    none_f = torch.zeros(0, dtype=dtype, device=device)
    pairs = _ChunkPairs(start=start, stop=stop, crow=torch.zeros(H * W + 1, dtype=torch.int32, device=device),
                        pixel=none_i, gauss=none_i, alpha=none_f, weight=none_f)
    if need_backward:
        pairs.gauss_crow = torch.zeros(M + 1, dtype=torch.int32, device=device)
        pairs.gauss_major = torch.zeros(0, dtype=torch.int64, device=device)
    return pairs


def _csr(crow, col, values, shape):
    with warnings.catch_warnings():
        # CSR is a beta feature in torch; the structure is built correctly by construction.
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(crow, col, values, size=shape, check_invariants=False)


class _BlendGaussians(torch.autograd.Function):
    """``image [H*W, C] = sum over front-to-back pairs of alpha T features`` (see module doc)."""

    @staticmethod
    def forward(ctx, means2d, conics, opac, features, height, width, lane_budget):
        H, W = height, width
        M, C = features.shape
        need_backward = any(ctx.needs_input_grad[:4])
        out = torch.zeros(H * W, C, dtype=features.dtype, device=features.device)
        lanes = _lane_estimate(means2d, conics, opac, H, W)
        bounds = _chunk_bounds(lanes, lane_budget)
        carry = torch.zeros(H * W, dtype=torch.float64, device=features.device) if len(bounds) > 1 else None
        chunks = []
        for start, stop in bounds:
            pairs, chunk_log_t = _expand_chunk(means2d, conics, opac, start, stop, H, W, carry, need_backward)
            if pairs.weight.numel():
                Wm = _csr(pairs.crow, pairs.gauss, pairs.weight, (H * W, stop - start))
                out += Wm @ features[start:stop]
            if carry is not None:
                carry += chunk_log_t
            chunks.append(pairs)
        ctx.chunks = chunks
        ctx.shape = (H, W)
        ctx.save_for_backward(means2d, conics, opac, features)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        means2d, conics, opac, features = ctx.saved_tensors
        H, W = ctx.shape
        M, C = features.shape
        device, dtype = features.device, features.dtype
        grad_out = grad_out.contiguous()
        g_means2d = torch.zeros_like(means2d)
        g_conics = torch.zeros_like(conics)
        g_opac = torch.zeros_like(opac)
        g_features = torch.zeros_like(features)
        ys, xs = torch.meshgrid(torch.arange(H, device=device, dtype=torch.float64) + 0.5,
                                torch.arange(W, device=device, dtype=torch.float64) + 0.5, indexing="ij")
        xs, ys = xs.reshape(-1), ys.reshape(-1)
        pixel_moments = torch.stack([torch.ones_like(xs), xs, ys, xs * xs, xs * ys, ys * ys], dim=1)
        # Sum over later chunks of w * (G . f) per pixel, filled back to front.
        later = torch.zeros(H * W, dtype=torch.float64, device=device)
        for pairs in reversed(ctx.chunks):
            P = pairs.weight.numel()
            if P == 0:
                continue
            start, stop = pairs.start, pairs.stop
            Mc = stop - start
            f = features[start:stop]
            pattern = _csr(pairs.crow, pairs.gauss, torch.zeros(P, dtype=dtype, device=device), (H * W, Mc))
            s = torch.sparse.sampled_addmm(pattern, grad_out, f.t(), beta=0.0).values()
            ws = pairs.weight.double() * s.double()
            cum = torch.cumsum(ws, 0)
            crow = pairs.crow.long()
            ends = crow[1:] - 1
            pixel_total = torch.where(crow[1:] > crow[:-1], cum[ends.clamp_min(0)], torch.zeros_like(later))
            seg_base = torch.where(crow[:-1] > 0, cum[(crow[:-1] - 1).clamp_min(0)], torch.zeros_like(later))
            pix = pairs.pixel.long()
            behind = (pixel_total - seg_base + later)[pix] - (cum - seg_base[pix])
            later += pixel_total - seg_base
            alpha = pairs.alpha
            trans = pairs.weight / alpha
            g_alpha = trans * s - (behind / (1.0 - alpha.double())).to(dtype)
            # gsplat passes no gradient through the 0.999 clamp.
            v_sigma = torch.where(alpha < ALPHA_MAX, -alpha * g_alpha, torch.zeros((), dtype=dtype, device=device))

            gmaj = pairs.gauss_major
            gcol = torch.empty(P, dtype=torch.int32, device=device)
            gcol[gmaj] = pairs.pixel
            gw = torch.empty(P, dtype=dtype, device=device)
            gw[gmaj] = pairs.weight
            gv = torch.empty(P, dtype=torch.float64, device=device)
            gv[gmaj] = v_sigma.double()
            g_features[start:stop] = _csr(pairs.gauss_crow, gcol, gw, (Mc, H * W)) @ grad_out
            mom = _csr(pairs.gauss_crow, gcol, gv, (Mc, H * W)) @ pixel_moments  # [Mc, 6] float64
            m0, mxs, mys, mxx, mxy, myy = mom.unbind(-1)
            mx, my = means2d[start:stop, 0].double(), means2d[start:stop, 1].double()
            a, b, c = conics[start:stop].double().unbind(-1)
            # Moments of v_sigma times the offsets dx = mx - px, dy = my - py.
            s_dx = mx * m0 - mxs
            s_dy = my * m0 - mys
            s_dxdx = mx * mx * m0 - 2 * mx * mxs + mxx
            s_dxdy = mx * my * m0 - mx * mys - my * mxs + mxy
            s_dydy = my * my * m0 - 2 * my * mys + myy
            g_means2d[start:stop, 0] = (a * s_dx + b * s_dy).to(dtype)
            g_means2d[start:stop, 1] = (b * s_dx + c * s_dy).to(dtype)
            g_conics[start:stop, 0] = (0.5 * s_dxdx).to(dtype)
            g_conics[start:stop, 1] = s_dxdy.to(dtype)
            g_conics[start:stop, 2] = (0.5 * s_dydy).to(dtype)
            g_opac[start:stop] = (-m0 / opac[start:stop].double()).to(dtype)
        return g_means2d, g_conics, g_opac, g_features, None, None, None


def rasterize_sorted(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, features: torch.Tensor,
                     height: int, width: int, lane_budget: int = DEFAULT_LANE_BUDGET) -> torch.Tensor:
    """Blend visible, depth-sorted Gaussians into an image ``[H, W, C]`` (no background).

    Args:
        means2d: ``[M, 2]`` pixel ``(u, v)``, front to back.
        conics: ``[M, 3]`` ``(a, b, c)`` inverse 2D covariances.
        opacities: ``[M]`` in ``[1/255, 1]``.
        features: ``[M, C]``; a column of ones yields the accumulated alpha ``1 - T``.
        lane_budget: candidate lanes per chunk, which bounds the working memory.

    Returns:
        ``[H, W, C]``, ``sum_k alpha_k T_k features_k`` per pixel; differentiable in all four.
    """
    if means2d.shape[0] == 0:
        return features.new_zeros(height, width, features.shape[1])
    out = _BlendGaussians.apply(means2d.contiguous(), conics.contiguous(), opacities.contiguous(),
                                features.contiguous(), int(height), int(width), int(lane_budget))
    return out.reshape(height, width, features.shape[1])
