"""PointBeV (Chambon et al., CVPR 2024): a sparse BEV, computed only at chosen BEV points.

Everything PointBeV does is in this file, after the authors' code (valeoai/PointBeV:
``models/sampled.py``, ``models/view_transform/gridsample.py``, ``models/projector/common.py``
and ``configs/model/PointBeV.yaml``):

* **pillars**: every chosen BEV cell is a pillar of ``Z = 8`` points at the cell's centre, at
  heights ``linspace(z_min, z_max, Z)`` over [-3.375, 5.375] m (ends included);
* **sparse feature pulling**: each pillar point is projected into every camera and the feature
  map is sampled bilinearly where the camera sees it (camera z > 0 and the point between the
  outermost pixel centres), then averaged over those cameras. The authors' CUDA op samples only
  the valid (point, camera) pairs; here the same pairs are the rows of one sparse matrix, Simple-
  BEV's :func:`~bevkit.transforms.simplebev.bilinear_lift_matrix` (built by the compiled builder
  on CPU, :func:`~bevkit.transforms.simplebev.lift_matrix`), so memory grows with the points
  sampled, not with the grid;
* **coordinate embedding**: a Fourier embedding of each point's normalised ego coordinates
  (8 frequencies, :func:`fourier_frequencies`, then an MLP) is added to its pulled features;
* **height compression**: the ``Z`` points' features of a pillar are concatenated (channel
  ``c * Z + z``) and a 4-layer MLP (1 x 1 convs, ReLU) maps them to ``embed_dims``;
* **which points**: training samples ``train_share`` of the cells at random (one subset for the
  batch, as the authors' ``rnd_pillars``), then, with ``fine``, a second pass on
  ``fine_share`` of the cells: 9 x 9 windows around the ``anchors`` most confident cells of the
  first pass's predictions (:meth:`PointBeVTransform.refine`, :func:`fine_cells`). Inference is
  dense by default (the authors' ``val_mode: dense``); ``eval_mode=coarse_to_fine`` runs a coarse
  pass on every ``eval_coarse_stride``-th row and column, then the fine pass.

The BEV encoder and heads are bevkit's shared, dense ones: the pulled features are scattered into
a zero map, the loss counts only the computed cells (``TransformOutput.bev_mask``), and the cells
no pass computed are predicted empty, as the authors do. PointBeV's own encoder is a sparse
(spconv) U-Net that never sees the empty cells; see ``docs/transforms.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from bevkit.geometry import BEVGrid

from .base import TransformConfigError, TransformInputs, TransformOutput, ViewTransform
from .simplebev import _SparseLift, lift_matrix

__all__ = [
    "EVAL_MODES",
    "PointBeVConfig",
    "PointBeVTransform",
    "FourierEmbedding",
    "PointMLP",
    "coarse_cells",
    "fine_cells",
    "fourier_frequencies",
    "pillar_points",
    "pull_features",
    "strided_cells",
]

_NAME = "PointBeVTransform"
#: ``dense``: every cell at inference (the authors' default); ``coarse_to_fine``: a strided coarse
#: pass, then windows around its top cells.
EVAL_MODES = ("dense", "coarse_to_fine")
#: The authors' counts on their 200 x 200 grid: N_coarse = N_fine = 2500 of 40000 cells.
_AUTHORS_SHARE = 2500 / 40000


@dataclass
class PointBeVConfig:
    """Hyper-parameters of PointBeV; defaults are the authors' (``configs/model/PointBeV.yaml``).

    ``preset=cpu`` (bevkit's default preset) applies :attr:`PRESETS` ``["cpu"]``.

    Attributes:
        z_bounds: ``(z_min, z_max)`` of the pillar points in metres ([-3.375, 5.375]).
        z_points: points per pillar, ends included (8).
        embed_dims: channels of the BEV output (128).
        height_layers: layers of the height-compression MLP (4).
        coord_frequencies: Fourier frequencies (8; :func:`fourier_frequencies`).
        coord_hidden: hidden width of the embedding MLP (256 = 2 x 128).
        coord_layers: hidden layers of the embedding MLP (2).
        train_share: share of the grid's cells of the training pass (2500 / 40000); in (0, 1].
        fine: run the fine pass in training (True, the authors' ``with_fine``).
        fine_share: share of the cells of the fine pass (2500 / 40000); in (0, 1].
        anchors: top cells of the first pass around which the fine pass looks (100).
        fine_window: side of the window around each anchor, odd (9).
        eval_mode: one of :data:`EVAL_MODES` (``dense``, the authors' ``val_mode``).
        eval_coarse_stride: ``coarse_to_fine`` only: the coarse pass takes every k-th row and column.
    """

    z_bounds: tuple[float, float] = (-3.375, 5.375)
    z_points: int = 8
    embed_dims: int = 128
    height_layers: int = 4
    coord_frequencies: int = 8
    coord_hidden: int = 256
    coord_layers: int = 2
    train_share: float = _AUTHORS_SHARE
    fine: bool = True
    fine_share: float = _AUTHORS_SHARE
    anchors: int = 100
    fine_window: int = 9
    eval_mode: str = "dense"
    eval_coarse_stride: int = 4

    # Overlays of what differs from the defaults above (the paper's); ``transform.`` is prefixed by
    # bevkit.config. CPU: 64 channels, as the other transforms' CPU presets.
    PRESETS: ClassVar[dict[str, list[str]]] = {
        "cpu": ["embed_dims=64", "coord_hidden=128"],
        "paper": [],
    }

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise TransformConfigError(f"{_NAME}: {msg}")

        self.z_bounds = (float(self.z_bounds[0]), float(self.z_bounds[1]))
        need(self.z_bounds[1] > self.z_bounds[0], f"z_bounds must be (min, max), got {self.z_bounds}")
        for key in (
            "z_points",
            "embed_dims",
            "height_layers",
            "coord_hidden",
            "anchors",
            "eval_coarse_stride",
        ):
            need(getattr(self, key) >= 1, f"{key} must be >= 1, got {getattr(self, key)}")
        for key in ("coord_frequencies", "coord_layers"):
            need(getattr(self, key) >= 0, f"{key} must be >= 0, got {getattr(self, key)}")
        for key in ("train_share", "fine_share"):
            share = getattr(self, key)
            need(0 < share <= 1, f"{key} is a share of the grid's cells and must be in (0, 1], got {share}")
        need(
            self.fine_window >= 1 and self.fine_window % 2 == 1,
            f"fine_window must be odd, got {self.fine_window}",
        )
        need(self.eval_mode in EVAL_MODES, f"eval_mode must be one of {EVAL_MODES}, got {self.eval_mode!r}")

    def check_grid(self, grid: BEVGrid) -> None:
        """The settings that depend on the grid: ``anchors`` at most its cells."""
        cells = grid.shape[0] * grid.shape[1]
        if self.anchors > cells:
            raise TransformConfigError(
                f"{_NAME}: anchors={self.anchors} is more than the grid's {cells} cells; give at most {cells}"
            )


# ----------------------------------------------------------------------------- which cells
def coarse_cells(
    num_cells: int, share: float, generator: torch.Generator | None = None, device=None
) -> Tensor:
    """``[P]`` random flat cells, ``P = round(share * num_cells)`` (at least 1), one subset for the batch."""
    count = max(1, round(share * num_cells))
    return torch.randperm(num_cells, generator=generator)[:count].to(device)


def strided_cells(grid_shape: tuple[int, int], stride: int, device=None) -> Tensor:
    """``[P]`` flat cells of every ``stride``-th row and column, starting at the ``stride // 2``-th."""
    X, Y = grid_shape
    rows = torch.arange(stride // 2, X, stride, device=device)
    cols = torch.arange(stride // 2, Y, stride, device=device)
    return (rows[:, None] * Y + cols[None, :]).reshape(-1)


def fine_cells(
    scores: Tensor, anchors: int, window: int, count: int, generator: torch.Generator | None = None
) -> Tensor:
    """The fine pass's cells: windows around the top ``anchors`` cells of ``scores [B, X, Y]``.

    The windows' cells in row-major order, the first ``count`` of them if they are more; if fewer,
    filled up with random cells outside the windows (the authors' ``_select_idx_to_keep``).

    Returns:
        ``[B, count]`` int64 flat cells.
    """
    B, X, Y = scores.shape
    top = scores.reshape(B, -1).topk(anchors, dim=1).indices  # [B, anchors]
    seeds = torch.zeros(B, X * Y, dtype=torch.float64, device=scores.device)
    seeds.scatter_(1, top, 1.0)
    kernel = torch.ones(1, 1, window, window, dtype=torch.float64, device=scores.device)
    windows = F.conv2d(seeds.view(B, 1, X, Y), kernel, padding=window // 2).view(B, -1) > 0
    out = []
    for b in range(B):
        inside = windows[b].nonzero().squeeze(1)
        if inside.numel() >= count:
            out.append(inside[:count])
            continue
        outside = (~windows[b]).nonzero().squeeze(1)
        fill = outside[
            torch.randperm(outside.numel(), generator=generator)[: count - inside.numel()].to(outside.device)
        ]
        out.append(torch.cat([inside, fill]))
    return torch.stack(out)


# ----------------------------------------------------------------------------- the pulling
def pillar_points(grid: BEVGrid, cells: Tensor, z_bounds: tuple[float, float], z_points: int) -> Tensor:
    """Ego points ``[B, P, Z, 3]`` of the pillars of flat ``cells [B, P]``; heights: linspace(z0, z1, Z)."""
    centres = grid.cell_centers(device=cells.device).reshape(-1, 2)[cells]  # [B, P, 2]
    z = torch.linspace(z_bounds[0], z_bounds[1], z_points, device=cells.device)
    B, P = cells.shape
    return torch.cat(
        [centres[:, :, None, :].expand(B, P, z_points, 2), z.view(1, 1, -1, 1).expand(B, P, -1, 1)], -1
    )


def pull_features(features: Tensor, cameras, points: Tensor) -> Tensor:
    """The mean over the cameras that see each point of its bilinear feature sample.

    Args:
        features: ``[B, N, C, h, w]`` (cam); cameras: the rig at the feature resolution.
        points: ``[B, V, 3]`` ego points.

    Returns:
        ``[B, V, C]``; zero where no camera sees the point (camera z > 0, inside the outermost pixel
        centres: the authors' rule).
    """
    B, N, C, h, w = features.shape
    V = points.shape[1]
    dtype = torch.promote_types(features.dtype, torch.float32)
    with torch.no_grad():  # the sampling weights depend on the cameras and points only
        rig = cameras.to(device=features.device, dtype=dtype)
        lift = lift_matrix(rig, (h, w), points.to(dtype), 0.0, 0.5)
    flat = rearrange(features.to(dtype), "b n c h w -> (b n h w) c")
    return _SparseLift.apply(flat, lift).view(B, V, C)


def fourier_frequencies(count: int) -> Tensor:
    """The authors' ``2 ** (arange(m) - 1)`` in integer arithmetic: ``0, 1, 2, 4, ..., 2^(m-2)``.

    Their docstring intends ``2^-1`` first; their integer tensor makes it 0 (a constant code: cos 1,
    sin 0). bevkit keeps the values their models trained with.
    """
    return torch.tensor([0.0] + [2.0**k for k in range(count - 1)])[:count]


class FourierEmbedding(nn.Module):
    """``MLP([cos(2 pi f v), sin(2 pi f v)] for f in fourier_frequencies(m))`` of ``[..., 3]`` coordinates."""

    def __init__(self, frequencies: int, hidden: int, layers: int, out_channels: int) -> None:
        super().__init__()
        self.register_buffer("freqs", fourier_frequencies(frequencies), persistent=False)
        self.mlp = PointMLP(6 * frequencies, hidden, out_channels, layers + 1, nn.GELU())

    def forward(self, coords: Tensor) -> Tensor:
        phase = 2 * math.pi * coords.unsqueeze(-1) * self.freqs  # [..., 3, m]
        code = torch.cat([phase.cos(), phase.sin()], dim=-1).flatten(-2)  # [..., 3 * 2m]
        return self.mlp(code)


class PointMLP(nn.Module):
    """The authors' MLP: ``layers`` linear maps, ``act`` between them, a residual where widths allow."""

    def __init__(self, in_channels: int, hidden: int, out_channels: int, layers: int, act: nn.Module) -> None:
        super().__init__()
        widths = [in_channels] + [hidden] * (layers - 1) + [out_channels]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.act = act
        self.skip = in_channels == hidden

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.layers[:-1]:
            y = self.act(layer(x))
            x = y + x if self.skip else y
        return self.layers[-1](x)


class PointBeVTransform(ViewTransform):
    """PointBeV: features pulled at the pillars of chosen BEV cells, compressed over height.

    Input features ``[B, N, C_in, h, w]`` (cam); output ``bev [B, embed_dims, X, Y]`` with zeros at
    the cells not computed and ``bev_mask [B, X, Y]`` (the computed ones; ``None`` when dense).
    ``aux["cells"] [B, P]`` are the flat cells of the pass.
    """

    name = "pointbev"
    description = (
        "PointBeV: features pulled at sparse BEV pillars (random in training, coarse-to-fine), height MLP"
    )
    paper_url = "https://arxiv.org/abs/2312.00703"
    Config = PointBeVConfig

    def __init__(
        self, config: PointBeVConfig | dict | None = None, *, in_channels: int, grid: BEVGrid
    ) -> None:
        super().__init__(config, in_channels=in_channels, grid=grid)
        cfg = self.config
        cfg.check_grid(grid)
        self.coord_embedding = FourierEmbedding(
            cfg.coord_frequencies, cfg.coord_hidden, cfg.coord_layers, in_channels
        )
        self.height_mlp = PointMLP(
            in_channels * cfg.z_points, cfg.embed_dims, cfg.embed_dims, cfg.height_layers, nn.ReLU()
        )
        centres = grid.cell_centers().reshape(-1, 2).abs().amax(dim=0)
        # The authors divide ego coordinates by 1.2 x the largest |bound| of each axis.
        scale = torch.tensor([*centres.tolist(), max(abs(b) for b in cfg.z_bounds)]) * 1.2
        self.register_buffer("coord_scale", scale, persistent=False)
        self.out_channels = cfg.embed_dims

    @property
    def num_cells(self) -> int:
        return self.grid.shape[0] * self.grid.shape[1]

    def run_notes(self) -> dict[str, str]:
        cfg = self.config
        window = f"{cfg.fine_window}x{cfg.fine_window}"
        fine = f", then a fine pass on {cfg.fine_share:.2%} ({cfg.anchors} anchors, {window} windows)"
        inference = (
            "dense (every cell)"
            if cfg.eval_mode == "dense"
            else f"coarse pass on every {cfg.eval_coarse_stride}th row and column{fine}"
        )
        training = f"{cfg.train_share:.2%} of the cells at random{fine if cfg.fine else ''}"
        return {
            "points": f"training: {training}; inference: {inference}",
            "encoder": "bevkit's dense BEV encoder on the scattered points (zeros elsewhere), "
            "not PointBeV's sparse U-Net",
        }

    def pass_on(self, inputs: TransformInputs, cells: Tensor) -> TransformOutput:
        """One pass on flat ``cells [B, P]``: pull, embed, compress, scatter into the BEV."""
        cfg = self.config
        B, P = cells.shape
        points = pillar_points(self.grid, cells, cfg.z_bounds, cfg.z_points)  # [B, P, Z, 3]
        pulled = pull_features(inputs.features, inputs.cameras, points.view(B, -1, 3)).view(
            B, P, cfg.z_points, -1
        )
        pulled = pulled + self.coord_embedding(points / self.coord_scale)
        bev_points = self.height_mlp(rearrange(pulled, "b p z c -> b p (c z)"))  # [B, P, embed]
        bev = bev_points.new_zeros(B, self.num_cells, cfg.embed_dims)
        bev = bev.scatter(1, cells.unsqueeze(-1).expand(B, P, cfg.embed_dims), bev_points)
        mask = torch.zeros(B, self.num_cells, dtype=torch.bool, device=cells.device).scatter_(1, cells, True)
        X, Y = self.grid.shape
        return TransformOutput(
            bev=rearrange(bev, "b (x y) c -> b c x y", x=X),
            aux={"cells": cells},
            bev_mask=mask.view(B, X, Y),
        )

    def forward(self, inputs: TransformInputs) -> TransformOutput:
        self.check_inputs(inputs)
        cfg = self.config
        B = inputs.features.shape[0]
        device = inputs.features.device
        if self.training:
            cells = coarse_cells(self.num_cells, cfg.train_share, device=device)
        elif cfg.eval_mode == "dense":
            out = self.pass_on(inputs, torch.arange(self.num_cells, device=device).expand(B, -1))
            out.bev_mask = None  # every cell: nothing to mask
            return out
        else:
            cells = strided_cells(self.grid.shape, cfg.eval_coarse_stride, device=device)
        return self.pass_on(inputs, cells.expand(B, -1))

    def refine(self, inputs: TransformInputs, first: TransformOutput, preds: dict) -> TransformOutput | None:
        """The fine pass: windows around the first pass's top ``anchors`` cells (max over tasks)."""
        cfg = self.config
        wanted = (self.training and cfg.fine) or (not self.training and cfg.eval_mode == "coarse_to_fine")
        if not wanted or first.bev_mask is None:
            return None
        with torch.no_grad():
            probs = torch.stack([p["seg"][:, 0].float().sigmoid() for p in preds.values()]).amax(dim=0)
            scores = probs * first.bev_mask  # [B, X, Y]: only cells the first pass computed
            count = max(1, round(cfg.fine_share * self.num_cells))
            cells = fine_cells(scores, cfg.anchors, cfg.fine_window, count)
        return self.pass_on(inputs, cells)
