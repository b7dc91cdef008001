"""BEVFormer's spatial cross-attention, without the temporal part (Li et al., ECCV 2022).

This is **not** full BEVFormer: there is no temporal self-attention, no history of BEV
features, no ego-motion (CAN bus) input and no detection decoder. What is kept is the encoder's
spatial cross-attention (SCA), everything of it in this file:

* a grid of learned BEV queries, one per cell of a query grid (the output grid itself, or a
  coarser one with ``query_stride`` > 1, upsampled at the end), plus learned row / column
  positional embeddings;
* each query owns a pillar of ``num_points_in_pillar`` ego reference points at the query cell's
  centre, at heights spread over the grid's z range (:func:`pillar_heights`);
* the pillar is projected into every camera (:func:`project_pillars`); a camera is "hit" by a
  query when at least one of the pillar's points lies in front of it and inside its image;
* multi-scale deformable attention (:func:`multi_scale_deformable_attention`, mmcv's
  ``multi_scale_deformable_attn_pytorch`` in form): per head, level and point a sampling offset
  and an attention weight predicted from the query, a softmax over levels x points, bilinear
  ``grid_sample`` of the projected value maps of each pyramid level;
* only the hit cameras are sampled, and their results are averaged over the hit cameras (the
  paper's ``count`` normalisation); queries no camera sees keep their residual;
* ``num_layers`` encoder layers of SCA -> LayerNorm -> FFN -> LayerNorm (post-norm, as the
  original's ``('self_attn', 'norm', 'cross_attn', 'norm', 'ffn', 'norm')`` with the temporal
  self-attention and its norm dropped: nothing replaces them).

Pixel convention: a sampling location is ``(u / w, v / h)`` of a level's ``w x h`` map, with
``(u, v)`` bevkit's continuous pixel coordinates (pixel centres at ``+0.5``). ``grid_sample``
with ``align_corners=False`` reads exactly there: normalised ``-1`` is the left edge of pixel 0,
so ``2 u / w - 1`` lands on pixel-index coordinate ``u - 0.5``. Outside the map it reads zeros.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevkit.geometry import BEVGrid, Cameras

from .base import (
    FeatureLevel,
    TransformConfigError,
    TransformInputs,
    TransformOutput,
    ViewTransform,
    cells_to_bev,
)

__all__ = [
    "BEVFormerSCAConfig",
    "BEVFormerSCATransform",
    "SpatialCrossAttention",
    "SCAEncoderLayer",
    "CameraRebatch",
    "pillar_heights",
    "pillar_reference_points",
    "project_pillars",
    "rebatch_hits",
    "multi_scale_deformable_attention",
]

_NAME = "BEVFormerSCATransform"


@dataclass
class BEVFormerSCAConfig:
    """Hyper-parameters of BEVFormer's spatial cross-attention (no temporal self-attention).

    The defaults are BEVFormer-base's encoder (``projects/configs/bevformer/bevformer_base.py``
    and the module defaults of ``spatial_cross_attention.py``) except ``num_levels``;
    ``preset=cpu`` (bevkit's default preset) applies :attr:`PRESETS` ``["cpu"]``.

    Attributes:
        embed_dims: width of the BEV queries and of the output (256).
        num_heads: attention heads (8); must divide ``embed_dims``.
        num_levels: pyramid levels attended to, finest first (BEVFormer-base: 4 FPN levels at strides
            8 to 64; bevkit's backbones give 3 at 8/16/32, so 3).
        num_points: sampling points per head and level (8), spread evenly over the pillar's
            reference points (2 per point for 4 of them); must be a multiple of ``num_points_in_pillar``.
        num_points_in_pillar: reference points per BEV query along z (4).
        pillar_heights: explicit ego heights of the pillar points in metres; empty = BEVFormer's rule
            (:func:`pillar_heights`) over the grid's ``z_bounds``. Every height must lie in that range.
        num_layers: encoder layers (6).
        feedforward_channels: hidden width of each layer's FFN (512 = 2 x 256).
        dropout: on the attention output and in the FFN (0.1).
        query_stride: BEV query cells per output cell along each axis: 1 = one query per grid cell
            (BEVFormer-base's 200 x 200); 4 = a 50 x 50 query grid on bevkit's 200 x 200 grid (the
            query grid of BEVFormer-tiny), upsampled bilinearly to the output grid.
        num_cams: cameras of the rig, one learned camera embedding each (6).
        min_depth: a pillar point hits a camera only at camera z-depth above this, metres (1e-5).
    """

    embed_dims: int = 256
    num_heads: int = 8
    num_levels: int = 3
    num_points: int = 8
    num_points_in_pillar: int = 4
    pillar_heights: list[float] = field(default_factory=list)
    num_layers: int = 6
    feedforward_channels: int = 512
    dropout: float = 0.1
    query_stride: int = 1
    num_cams: int = 6
    min_depth: float = 1e-5

    # Overlays of what differs from the defaults above (the paper's); ``transform.`` is prefixed by
    # bevkit.config. CPU: one 64-wide layer on a 4x coarser query grid.
    PRESETS: ClassVar[dict[str, list[str]]] = {
        "cpu": ["embed_dims=64", "feedforward_channels=128", "num_layers=1", "query_stride=4"],
        "paper": [],
    }
    # PON's samples are one-camera rigs (bevkit.config.setting_items): one camera embedding.
    SETTINGS: ClassVar[dict[str, list[str]]] = {"pon": ["num_cams=1"]}

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise TransformConfigError(f"{_NAME}: {msg}")

        for key in ("embed_dims", "num_heads", "num_levels", "num_points", "num_points_in_pillar"):
            need(getattr(self, key) >= 1, f"{key} must be >= 1, got {getattr(self, key)}")
        for key in ("num_layers", "feedforward_channels", "query_stride", "num_cams"):
            need(getattr(self, key) >= 1, f"{key} must be >= 1, got {getattr(self, key)}")
        need(
            self.embed_dims % self.num_heads == 0,
            f"num_heads={self.num_heads} does not divide embed_dims={self.embed_dims}",
        )
        need(
            self.embed_dims % 2 == 0,
            f"embed_dims must be even (row + column embeddings), got {self.embed_dims}",
        )
        if self.pillar_heights:
            self.pillar_heights = [float(z) for z in self.pillar_heights]
            need(
                len(self.pillar_heights) == self.num_points_in_pillar,
                f"pillar_heights has {len(self.pillar_heights)} heights but num_points_in_pillar="
                f"{self.num_points_in_pillar}",
            )
        need(
            self.num_points % self.num_points_in_pillar == 0,
            f"num_points={self.num_points} is not a multiple of "
            f"num_points_in_pillar={self.num_points_in_pillar}",
        )
        need(0.0 <= self.dropout < 1.0, f"dropout must be in [0, 1), got {self.dropout}")
        need(self.min_depth > 0, f"min_depth must be positive, got {self.min_depth}")


# ---------------------------------------------------------------------------- geometry
def pillar_heights(z_bounds: tuple[float, float], num_points: int) -> list[float]:
    """BEVFormer's pillar heights: ``num_points`` evenly from ``z_min + 0.5`` to ``z_max - 0.5`` metres.

    The original spaces ``linspace(0.5, Z - 0.5, P) / Z`` over the normalised z range with ``Z`` the
    range's height in metres, so the inset is half a metre whatever ``P``: ``[-4.5, -2.17, 0.17, 2.5]``
    for ``[-5, 3]`` and 4 points. One point sits at the middle of the range.
    """
    z_min, z_max = float(z_bounds[0]), float(z_bounds[1])
    if num_points == 1:
        return [0.5 * (z_min + z_max)]
    lo, hi = z_min + 0.5, z_max - 0.5
    return [lo + (hi - lo) * k / (num_points - 1) for k in range(num_points)]


def pillar_reference_points(grid: BEVGrid, heights, device=None, dtype=torch.float32) -> Tensor:
    """Ego reference points of every BEV query, ``[X * Y, Z, 3]`` (ego, rows of ``grid`` row-major).

    Query ``row * Y + col`` is cell ``(row, col)`` of ``grid`` (row 0 = front, col 0 = left); its
    ``Z`` points share the cell centre ``grid.cell_centers()`` and sit at ``heights`` (metres).
    """
    xy = grid.cell_centers(device=device, dtype=dtype).reshape(-1, 1, 2)  # [Q, 1, 2]
    z = torch.as_tensor(list(heights), device=device, dtype=dtype).view(1, -1, 1)
    Q, Z = xy.shape[0], z.shape[1]
    return torch.cat([xy.expand(Q, Z, 2), z.expand(Q, Z, 1)], dim=-1)


def project_pillars(
    points: Tensor, image_cameras: Cameras, levels: list[FeatureLevel], min_depth: float = 1e-5
) -> tuple[Tensor, Tensor]:
    """Where each pillar point lands in every camera and level, and which cameras each query hits.

    Args:
        points: ``[Q, Z, 3]`` ego reference points (:func:`pillar_reference_points`).
        image_cameras: the rig at the image resolution (``image_hw = (H, W)``), ``[B, N]`` cameras.
        levels: the pyramid levels, each with its own scaled cameras and ``[B, N, C, h, w]`` features.
        min_depth: minimum camera z-depth of a hit, metres.

    Returns:
        ``locations [B, N, Q, L, Z, 2]``: ``(u / w, v / h)`` of each point in each level's map (cam,
        bevkit pixel coordinates: 0 = left / top edge, 1 = right / bottom edge), clamped to
        ``[-1, 2]`` so that points behind a camera stay finite (they read zeros there as anywhere
        outside); ``hits [B, N, Q]`` bool: some point of the pillar has ``depth > min_depth`` and
        ``0 < u < W``, ``0 < v < H`` in the image (strict, as the original).
    """
    Q, Z, _ = points.shape
    flat = points.reshape(1, 1, Q * Z, 3)
    uv, depth = image_cameras.project(flat)  # [B, N, Q * Z, 2], [B, N, Q * Z]
    H, W = image_cameras.image_hw
    u, v = uv[..., 0], uv[..., 1]
    point_hits = (depth > min_depth) & (u > 0) & (u < W) & (v > 0) & (v < H)
    B, N = point_hits.shape[:2]
    hits = point_hits.view(B, N, Q, Z).any(dim=-1)
    per_level = []
    for level in levels:
        h, w = level.features.shape[-2:]
        uv_level, _ = level.cameras.project(flat)
        scale = uv_level.new_tensor([w, h])
        per_level.append((uv_level / scale).clamp(-1.0, 2.0).view(B, N, Q, Z, 2))
    return torch.stack(per_level, dim=3), hits


@dataclass
class CameraRebatch:
    """The (camera, query) pairs that spatial cross-attention samples, padded per camera.

    Attributes:
        query_index: ``[B, N, K]`` int64: the hit queries of camera ``n`` of item ``b``, ascending,
            then padding (index 0); ``K`` is the largest hit count of any camera.
        valid: ``[B, N, K]`` bool, False on the padding.
        locations: ``[B, N, K, L, Z, 2]`` the pillar locations of those queries in that camera.
        count: ``[B, Q]`` how many cameras each query hits (the averaging denominator, before clamping).
    """

    query_index: Tensor
    valid: Tensor
    locations: Tensor
    count: Tensor


def rebatch_hits(hits: Tensor, locations: Tensor) -> CameraRebatch:
    """Gather every camera's hit queries (``hits [B, N, Q]``) and their ``locations [B, N, Q, L, Z, 2]``.

    Each camera sees a small share of the BEV queries, so sampling only its hit queries (padded to
    the largest count) costs a fraction of sampling every query in every camera; the original
    rebatches the same way (but from batch item 0's mask for every item, which bevkit does not copy).
    """
    B, N, Q = hits.shape
    counts = hits.sum(dim=-1)
    K = max(int(counts.max()), 1)
    # A stable sort of "not hit" puts the hit queries first, in ascending order.
    order = torch.sort((~hits).to(torch.uint8), dim=-1, stable=True).indices[..., :K]
    valid = torch.arange(K, device=hits.device) < counts[..., None]
    query_index = torch.where(valid, order, torch.zeros_like(order))
    L, Z = locations.shape[3:5]
    gather_index = query_index.view(B, N, K, 1, 1, 1).expand(B, N, K, L, Z, 2)
    return CameraRebatch(
        query_index=query_index,
        valid=valid,
        locations=torch.gather(locations, 2, gather_index),
        count=hits.sum(dim=1),
    )


# ---------------------------------------------------------------------------- deformable attention
def multi_scale_deformable_attention(
    values: list[Tensor], sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """Multi-scale deformable attention in pure PyTorch, in the form of mmcv's pytorch version.

    Args:
        values: one ``[M, heads, head_dims, h_l, w_l]`` map per level (cam; ``M`` images).
        sampling_locations: ``[M, Q, heads, L, P, 2]`` as ``(u / w_l, v / h_l)`` in bevkit's pixel
            convention (0 = the left / top edge of the map, pixel centres at ``(j + 0.5) / w_l``).
        attention_weights: ``[M, Q, heads, L, P]``, already normalised.

    Returns:
        ``[M, Q, heads * head_dims]``: per head the weighted sum over levels and points of the
        bilinear samples (zero outside the map), heads concatenated.
    """
    M, Q, heads, L, P, _ = sampling_locations.shape
    grids = 2.0 * sampling_locations - 1.0  # align_corners=False: -1 / +1 are the maps' outer edges
    out = None
    for level, value in enumerate(values):
        _, _, head_dims, h, w = value.shape
        grid = grids[:, :, :, level].transpose(1, 2).reshape(M * heads, Q, P, 2)
        sampled = F.grid_sample(
            value.reshape(M * heads, head_dims, h, w),
            grid,
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )  # [M * heads, head_dims, Q, P]
        weight = attention_weights[:, :, :, level].transpose(1, 2).reshape(M * heads, 1, Q, P)
        term = (sampled * weight).sum(dim=-1)  # summed per level: never stacks every level's samples
        out = term if out is None else out + term
    return out.view(M, heads * head_dims, Q).transpose(1, 2)


class SpatialCrossAttention(nn.Module):
    """BEVFormer's SCA: deformable attention of each query in the cameras its pillar hits, averaged.

    ``query [B, Q, D]`` and ``query_pos [B, Q, D]`` (bev, query cells row-major), ``values`` one
    ``[B * N, C_in, h_l, w_l]`` map per level (cam); returns ``[B, Q, D]``, the residual added.
    """

    def __init__(
        self,
        embed_dims: int,
        in_channels: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        num_anchors: int,
        dropout: float,
    ) -> None:
        super().__init__()
        self.embed_dims, self.num_heads = embed_dims, num_heads
        self.num_levels, self.num_points, self.num_anchors = num_levels, num_points, num_anchors
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(in_channels, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        self._init_weights()

    def _init_weights(self) -> None:
        """The original's init: offsets = head direction times ``i + 1`` pixels, uniform attention."""
        nn.init.zeros_(self.sampling_offsets.weight)
        thetas = torch.arange(self.num_heads, dtype=torch.float32) * (2.0 * math.pi / self.num_heads)
        directions = torch.stack([thetas.cos(), thetas.sin()], dim=-1)
        directions = directions / directions.abs().max(dim=-1, keepdim=True).values  # on the unit square
        steps = torch.arange(1, self.num_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        bias = directions.view(self.num_heads, 1, 1, 2) * steps
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.expand(-1, self.num_levels, -1, -1).reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for linear in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(linear.weight)
            nn.init.zeros_(linear.bias)

    def _sampling(self, queries: Tensor, locations: Tensor, level_hw: list[tuple[int, int]]):
        """Sampling locations ``[M, K, heads, L, P, 2]`` and weights ``[M, K, heads, L, P]``.

        ``queries [M, K, D]`` are each camera's hit queries, ``locations [M, K, L, Z, 2]`` their pillars.
        """
        M, K, _ = queries.shape
        heads, L, P, Z = self.num_heads, self.num_levels, self.num_points, self.num_anchors
        offsets = self.sampling_offsets(queries).view(M, K, heads, L, P, 2)
        # Offsets are in each level's pixels; locations are fractions of the level's width and height.
        normaliser = queries.new_tensor([[w, h] for h, w in level_hw]).view(1, 1, 1, L, 1, 2)
        offsets = (offsets / normaliser).view(M, K, heads, L, P // Z, Z, 2)
        # Point i = p * Z + z of a head and level starts from pillar point z (the original's layout).
        anchors = locations.view(M, K, 1, L, 1, Z, 2).to(offsets.dtype)
        sampling_locations = (anchors + offsets).view(M, K, heads, L, P, 2)
        weights = self.attention_weights(queries).view(M, K, heads, L * P).softmax(dim=-1)
        return sampling_locations, weights.view(M, K, heads, L, P)

    def forward(
        self, query: Tensor, query_pos: Tensor, values: list[Tensor], rebatch: CameraRebatch
    ) -> Tensor:
        B, Q, D = query.shape
        _, N, K = rebatch.query_index.shape
        queries = query + query_pos
        index = rebatch.query_index.view(B, N * K, 1).expand(B, N * K, D)
        picked = torch.gather(queries, 1, index).view(B * N, K, D)  # each camera's hit queries
        locations, weights = self._sampling(
            picked, rebatch.locations.flatten(0, 1), [tuple(v.shape[-2:]) for v in values]
        )
        head_dims = D // self.num_heads
        projected = [
            self.value_proj(v.permute(0, 2, 3, 1))
            .permute(0, 3, 1, 2)
            .reshape(B * N, self.num_heads, head_dims, *v.shape[-2:])
            for v in values
        ]
        sampled = multi_scale_deformable_attention(projected, locations, weights)  # [B * N, K, D]
        sampled = sampled * rebatch.valid.view(B * N, K, 1).to(sampled.dtype)
        # Sum each query's cameras into its slot: flat index b * Q + q.
        item_offset = Q * torch.arange(B, device=query.device).view(B, 1, 1)
        flat_index = (rebatch.query_index + item_offset).reshape(-1)
        slots = sampled.new_zeros(B * Q, D).index_add(0, flat_index, sampled.reshape(-1, D))
        slots = slots.view(B, Q, D) / rebatch.count.clamp(min=1).unsqueeze(-1).to(slots.dtype)
        return query + self.dropout(self.output_proj(slots))


class SCAEncoderLayer(nn.Module):
    """One encoder layer without temporal self-attention: SCA -> LayerNorm -> FFN -> LayerNorm.

    ``[B, Q, D]`` in and out (bev, query cells row-major). The FFN is Linear(D, F), ReLU,
    dropout, Linear(F, D), dropout, with the residual added, as mmcv's ``FFN``.
    """

    def __init__(self, cfg: BEVFormerSCAConfig, in_channels: int) -> None:
        super().__init__()
        self.cross_attention = SpatialCrossAttention(
            cfg.embed_dims,
            in_channels,
            cfg.num_heads,
            cfg.num_levels,
            cfg.num_points,
            num_anchors=cfg.num_points_in_pillar,
            dropout=cfg.dropout,
        )
        self.norm1 = nn.LayerNorm(cfg.embed_dims)
        self.ffn = nn.Sequential(
            nn.Linear(cfg.embed_dims, cfg.feedforward_channels),
            nn.ReLU(inplace=True),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.feedforward_channels, cfg.embed_dims),
            nn.Dropout(cfg.dropout),
        )
        self.norm2 = nn.LayerNorm(cfg.embed_dims)

    def forward(
        self, query: Tensor, query_pos: Tensor, values: list[Tensor], rebatch: CameraRebatch
    ) -> Tensor:
        query = self.norm1(self.cross_attention(query, query_pos, values, rebatch))
        return self.norm2(query + self.ffn(query))


# ---------------------------------------------------------------------------- the transform
class BEVFormerSCATransform(ViewTransform):
    """BEVFormer's spatial cross-attention only, no temporal self-attention (not full BEVFormer).

    Input: the backbone's pyramid (``inputs.pyramid``, ``[B, N, C_in, h_l, w_l]`` per level, each
    level with its scaled cameras). Output ``bev [B, embed_dims, X, Y]`` on the grid (row 0 = front,
    col 0 = left); ``aux["camera_count"]`` is ``[B, X / s, Y / s]``, the cameras each query hits
    (``s = query_stride``).
    """

    name = "bevformer"
    description = (
        "BEVFormer spatial cross-attention (no temporal part): learned BEV queries attend to pillar "
        "points projected into the cameras that see them, multi-scale deformable attention"
    )
    paper_url = "https://arxiv.org/abs/2203.17270"
    Config = BEVFormerSCAConfig
    needs_feature_pyramid = True

    def __init__(
        self, config: BEVFormerSCAConfig | dict | None = None, *, in_channels: int, grid: BEVGrid
    ) -> None:
        super().__init__(config, in_channels=in_channels, grid=grid)
        cfg = self.config
        self.query_grid = _query_grid(grid, cfg.query_stride)
        heights = cfg.pillar_heights or pillar_heights(grid.z_bounds, cfg.num_points_in_pillar)
        z_min, z_max = grid.z_bounds
        outside = [z for z in heights if not z_min <= z <= z_max]
        if outside:
            raise TransformConfigError(
                f"{_NAME}: pillar heights {[round(z, 3) for z in heights]} m are not all inside the grid's "
                f"z range [{z_min}, {z_max}] m; widen grid.z_bounds or set transform.pillar_heights"
            )
        self.heights = [float(z) for z in heights]
        # Geometry only: fixed by the grid, not saved in checkpoints.
        self.register_buffer(
            "reference_points", pillar_reference_points(self.query_grid, heights), persistent=False
        )
        rows, cols = self.query_grid.shape
        D = cfg.embed_dims
        self.query_embedding = nn.Embedding(rows * cols, D)
        self.row_embedding = nn.Embedding(rows, D // 2)  # mmdet's LearnedPositionalEncoding: [col, row]
        self.col_embedding = nn.Embedding(cols, D // 2)
        nn.init.uniform_(self.row_embedding.weight)
        nn.init.uniform_(self.col_embedding.weight)
        self.camera_embedding = nn.Parameter(torch.randn(cfg.num_cams, in_channels))
        self.level_embedding = nn.Parameter(torch.randn(cfg.num_levels, in_channels))
        self.layers = nn.ModuleList(SCAEncoderLayer(cfg, in_channels) for _ in range(cfg.num_layers))
        self.out_channels = D

    def run_notes(self) -> dict[str, str]:
        """What a result must say: this is BEVFormer's spatial cross-attention only, on which query grid."""
        rows, cols = self.query_grid.shape
        return {
            "temporal self-attention": "OFF (BEVFormer's spatial cross-attention only, no BEV history)",
            "bev queries": f"{rows} x {cols} (query_stride {self.config.query_stride})",
        }

    def positional_embedding(self) -> Tensor:
        """``[Q, D]`` learned positions of the query cells: column embedding, then row embedding."""
        rows, cols = self.query_grid.shape
        col = self.col_embedding.weight.view(1, cols, -1).expand(rows, cols, -1)
        row = self.row_embedding.weight.view(rows, 1, -1).expand(rows, cols, -1)
        return torch.cat([col, row], dim=-1).reshape(rows * cols, -1)

    def _levels(self, inputs: TransformInputs) -> list[FeatureLevel]:
        cfg = self.config
        levels = inputs.pyramid[: cfg.num_levels]
        if len(levels) < cfg.num_levels:
            raise ValueError(
                f"{_NAME} was built for num_levels={cfg.num_levels} but the backbone gives "
                f"{len(inputs.pyramid)} pyramid level(s); set transform.num_levels={len(inputs.pyramid)}"
            )
        N = inputs.features.shape[1]
        if N != cfg.num_cams:
            raise ValueError(f"{_NAME} was built for num_cams={cfg.num_cams} cameras but got {N}")
        return levels

    def _geometry(self, inputs: TransformInputs, levels: list[FeatureLevel], dtype) -> CameraRebatch:
        """Projection, hit mask and rebatching, shared by every layer; depends on the cameras only."""
        with torch.no_grad():
            device = inputs.features.device
            points = self.reference_points.to(device=device, dtype=dtype)
            scaled = [FeatureLevel(lv.features, lv.cameras.to(device, dtype), lv.stride) for lv in levels]
            locations, hits = project_pillars(
                points, inputs.image_cameras.to(device, dtype), scaled, self.config.min_depth
            )
            blind = (~hits.flatten(1).any(dim=1)).nonzero().flatten().tolist()
            if blind:
                raise ValueError(
                    f"{_NAME}: no BEV query's pillar projects into any camera for batch item(s) {blind}; "
                    "check cam_to_ego and the intrinsics (OpenCV axes, ego x forward) against the grid"
                )
            return rebatch_hits(hits, locations)

    def forward(self, inputs: TransformInputs) -> TransformOutput:
        self.check_inputs(inputs)
        levels = self._levels(inputs)
        B, N = inputs.features.shape[:2]
        dtype = torch.promote_types(inputs.features.dtype, torch.float32)  # projections need >= fp32
        rebatch = self._geometry(inputs, levels, dtype)
        values = [
            (
                lv.features
                + self.camera_embedding.view(1, N, -1, 1, 1)
                + self.level_embedding[i].view(1, 1, -1, 1, 1)
            ).flatten(0, 1)
            for i, lv in enumerate(levels)
        ]  # [B * N, C_in, h_l, w_l]
        query = self.query_embedding.weight.unsqueeze(0).expand(B, -1, -1)
        query_pos = self.positional_embedding().unsqueeze(0).expand(B, -1, -1)
        for layer in self.layers:
            query = layer(query, query_pos, values, rebatch)
        rows, cols = self.query_grid.shape
        bev = cells_to_bev(query.reshape(B * rows * cols, -1), rows, cols)
        if self.config.query_stride > 1:
            # align_corners=False keeps cell centres on cell centres (the half-pixel rule of the grid).
            bev = F.interpolate(bev, size=self.grid.shape, mode="bilinear", align_corners=False)
        return TransformOutput(bev=bev, aux={"camera_count": rebatch.count.view(B, rows, cols)})


def _query_grid(grid: BEVGrid, stride: int) -> BEVGrid:
    """The BEV query grid: ``grid``'s extent in cells ``stride`` times larger."""
    X, Y = grid.shape
    if X % stride or Y % stride:
        raise TransformConfigError(
            f"{_NAME}: query_stride={stride} does not divide the grid's {X} x {Y} cells; choose a divisor"
        )
    return BEVGrid(grid.x_bounds, grid.y_bounds, grid.resolution * stride, grid.z_bounds)
