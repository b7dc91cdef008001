"""The end-of-stage report of Splat2BEV: reconstruction quality and BEV coverage on a split.

:func:`reconstruction_report` re-renders every validation sample into its input views and
returns PSNR, depth AbsRel and delta < 1.25 against the reference depth (see :mod:`.metrics`), the
AbsRel and signed bias of the Gaussians' own depths (what the BEV splat uses),
and the share of ground-truth vehicle (and pedestrian) cells that the top-down splat covers
(accumulated alpha > 0.5), for the generator's Gaussians and for oracle Gaussians at the
reference depth under the same scale rule (:func:`oracle_batch_gaussians`). It needs a
:class:`~bevkit.transforms.bev_model.BEVModel` (the generator reads the shared backbone's
features) and batches of :class:`~bevkit.data.batch.Batch`. :func:`depth_error_by_class` splits
a depth error by what each pixel shows (``benchmarks/splat2bev_depth_by_class.py`` feeds it the
synthetic world's labels).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import pandas as pd
import torch

from bevkit.data.batch import Batch
from bevkit.geometry import BEVGrid

from .bev_splat import bev_alpha
from .config import Splat2BEVConfig
from .gaussians import Gaussians, gaussian_grid_cameras, oracle_gaussians
from .metrics import ReconstructionMeter, bev_coverage_counts
from .rerender import reference_depth, reference_views

__all__ = [
    "reconstruction_report",
    "oracle_batch_gaussians",
    "config_oracle_gaussians",
    "gaussian_depth_pairs",
    "depth_error_by_class",
    "coverage_counts",
    "oracle_coverage",
]

#: The tasks whose cells the coverage counts, where a batch has their targets: vehicles (issue
#: 13's figure) and pedestrians, whose 1-2 cells are the hardest to cover from above.
COVERAGE_TASKS = ("vehicle", "pedestrian")


def oracle_batch_gaussians(batch: Batch, config: Splat2BEVConfig, *, opacity: float = 1.0) -> Gaussians:
    """:func:`~.gaussians.oracle_gaussians` of a batch, on the generator's Gaussian grid and scale rule.

    The scale is the middle of ``[scale_min, scale_max]`` (a scale logit of 0). Meaningful with
    dense reference depth (``data.depth_source=exact`` on the synthetic world); with lidar depth
    most pixels have none, and the oracle is as sparse as the lidar.
    """
    if batch.depth is None:
        raise ValueError(
            "oracle Gaussians need reference depth: set data.depth_source (exact on the synthetic world)"
        )
    return config_oracle_gaussians(batch.depth, batch.depth_valid, batch.cameras, config, opacity=opacity)


def config_oracle_gaussians(
    depth: torch.Tensor, valid: torch.Tensor, image_cameras, config: Splat2BEVConfig, *, opacity: float = 1.0
) -> Gaussians:
    """:func:`~.gaussians.oracle_gaussians` of ``depth, valid [B, N, 1, H, W]`` on the rig
    ``image_cameras`` at ``(H, W)``, with the generator's Gaussian grid, scale rule and middle scale."""
    c = config
    return oracle_gaussians(
        depth,
        valid,
        image_cameras,
        gaussian_grid_cameras(image_cameras, c.image_scale, c.gaussian_stride),
        span=0.5 * (c.scale_min + c.scale_max),
        footprint=c.scale_footprint,
        max_stretch=c.scale_max_stretch,
        opacity=opacity,
    )


def _task_counts(alpha: torch.Tensor, batch: Batch, task: str) -> tuple[float, float]:
    """Covered and total ground-truth ``task`` cells of a batch under the splat's ``alpha [B, X, Y]``."""
    target = batch.targets[task]
    covered, total = bev_coverage_counts(alpha, target.seg[:, 0], target.valid[:, 0])
    return float(covered.sum()), float(total.sum())


def coverage_counts(
    gaussians: Gaussians,
    batch: Batch,
    grid: BEVGrid,
    camera_height: float,
    *,
    task: str = "vehicle",
    backend: str = "auto",
) -> tuple[float, float]:
    """Covered and total ground-truth ``task`` cells of a batch (``bev_coverage_counts``)."""
    alpha = bev_alpha(gaussians, grid, camera_height, backend=backend)
    return _task_counts(alpha, batch, task)


@torch.no_grad()
def oracle_coverage(
    batches: Iterable[Batch], config: Splat2BEVConfig, grid: BEVGrid, *, task: str = "vehicle", device=None
) -> float:
    """The oracle's pooled ``task`` coverage over ``batches`` (NaN when they hold no such cell)."""
    covered = total = 0.0
    for batch in batches:
        batch = batch.to(device) if device is not None else batch
        g = oracle_batch_gaussians(batch, config)
        c, t = coverage_counts(
            g, batch, grid, config.bev_camera_height, task=task, backend=config.render_backend
        )
        covered, total = covered + c, total + t
    return covered / total if total else float("nan")


@torch.no_grad()
def reconstruction_report(
    model, batches: Iterable[Batch], *, device=None, max_batches: int | None = None
) -> dict[str, float]:
    """PSNR of the re-rendered views, depth AbsRel / delta < 1.25 and the BEV coverage over ``batches``.

    Returns:
        ``{"psnr", "abs_rel", "delta1", "views"}`` (of the rendered views), ``"gaussian_abs_rel"`` and
        ``"gaussian_bias"`` (of the Gaussians' own depths, which the BEV splat uses), plus
        ``"<task>_coverage"`` (the generator's Gaussians) and ``"<task>_coverage_oracle"`` (oracle
        Gaussians at the reference depth) for each of :data:`COVERAGE_TASKS` whose targets the
        batches have, with at least one cell.
        The depth metrics and the oracle are NaN or absent when the batches carry no reference
        depth (``data.depth_source`` unset).
    """
    was_training = model.training
    model.eval()
    vt = model.view_transform
    c: Splat2BEVConfig = vt.config
    stride = c.render_stride
    meter = ReconstructionMeter()
    counts: dict[str, list[float]] = {}
    try:
        for i, batch in enumerate(batches):
            if max_batches is not None and i >= max_batches:
                break
            if device is not None:
                batch = batch.to(device)
            inputs = model.transform_inputs(batch)
            gaussians, _ = vt.generate(inputs)
            renders = vt.render_views(gaussians, inputs, features=False)
            target = reference_views(batch.images, stride)
            ref = valid = oracle = None
            if batch.depth is not None:
                ref, valid = reference_depth(batch.depth, batch.depth_valid, stride, c.depth_min_valid)
                oracle = oracle_batch_gaussians(batch, c)
                meter.update_gaussian_depth(*gaussian_depth_pairs(gaussians, oracle))
            meter.update(renders.colour, target, renders.depth, ref, valid)
            _add_coverage(counts, gaussians, oracle, batch, vt.grid, c)
    finally:
        model.train(was_training)
    out = meter.compute()
    out.update({k: covered / total for k, (covered, total) in counts.items() if total > 0})
    return out


def gaussian_depth_pairs(gaussians: Gaussians, oracle: Gaussians) -> tuple[torch.Tensor, ...]:
    """``[V, 1, h, w]`` each: the Gaussians' z-depths, the oracle's (the reference depth of the image
    pixel under each grid centre) and where the oracle has one (opacity > 0); ``V = B * N``."""
    B, N, _, h, w = gaussians.depth.shape
    valid = oracle.opacities.view(B * N, 1, h, w) > 0
    return gaussians.depth.reshape(B * N, 1, h, w), oracle.depth.reshape(B * N, 1, h, w), valid


def depth_error_by_class(
    depth: torch.Tensor,
    reference: torch.Tensor,
    valid: torch.Tensor,
    labels: torch.Tensor,
    names: Sequence[str],
) -> pd.DataFrame:
    """Depth error by what each pixel (or Gaussian) shows: one row per class present, then ``all``.

    Args:
        depth, reference: z-depths (metres), any one shape; valid: bool, where ``reference`` counts.
        labels: integer class index of each element (same shape); names: the classes' names.

    Returns:
        Columns ``count``, ``share`` (of the valid elements), ``abs_rel`` (mean ``|d / r - 1|``),
        ``bias`` (mean ``d / r - 1``), ``median_ratio`` (median ``d / r``) and ``within_1_25`` (share
        with ``max(d / r, r / d) < 1.25``), indexed by class name.
    """
    ok = valid.flatten().bool() & (reference.flatten() > 0)
    ratio = (depth.flatten()[ok] / reference.flatten()[ok]).double()
    cls = labels.flatten()[ok].long()
    groups = [(name, ratio[cls == k]) for k, name in enumerate(names)] + [("all", ratio)]
    rows = {
        name: dict(
            count=r.numel(),
            share=r.numel() / max(ratio.numel(), 1),
            abs_rel=float((r - 1).abs().mean()),
            bias=float((r - 1).mean()),
            median_ratio=float(r.median()),
            within_1_25=float((torch.maximum(r, 1 / r) < 1.25).double().mean()),
        )
        for name, r in groups
        if r.numel()
    }
    return pd.DataFrame.from_dict(rows, orient="index")


def _add_coverage(
    counts: dict,
    gaussians: Gaussians,
    oracle: Gaussians | None,
    batch: Batch,
    grid: BEVGrid,
    c: Splat2BEVConfig,
) -> None:
    """Add a batch's covered and total cells to ``counts["<task>_coverage[_oracle]"]``, for the
    generator's Gaussians and (with reference depth) the oracle's; one splat serves every task."""
    tasks = [task for task in COVERAGE_TASKS if task in batch.targets]
    if not tasks:
        return
    splats = {"": gaussians}
    if oracle is not None:
        splats["_oracle"] = oracle
    for suffix, g in splats.items():
        alpha = bev_alpha(g, grid, c.bev_camera_height, backend=c.render_backend)
        for task in tasks:
            covered, total = _task_counts(alpha, batch, task)
            entry = counts.setdefault(f"{task}_coverage{suffix}", [0.0, 0.0])
            entry[0] += covered
            entry[1] += total
