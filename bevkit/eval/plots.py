"""Pictures saved next to the tables: predictions side by side, IoU bars, IoU against latency.

Every BEV panel follows ``docs/conventions.md`` with no flip: row 0 (front) at the top and
column 0 (the car's left) on the left; axes are ego metres (``x`` up, ``y`` to the left).

Predictions reach the pictures through a *preview* file written next to each result
(:func:`save_preview`): a few validation samples' camera thumbnails, targets and predicted
probabilities, so the pictures need no model and no dataset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle

from bevkit.data.protocol import CAMERAS, MAP_TASKS
from bevkit.data.visualize import CAMERA_LAYOUT, TASK_COLORS, bev_overlay
from bevkit.geometry import BEVGrid
from bevkit.io import atomic_write

from .calibration import pool_calibration
from .results import entry_key, threshold_rule_of
from .tables.model import mean_std

__all__ = [
    "PREVIEW_FORMAT",
    "save_preview",
    "load_preview",
    "plot_predictions",
    "plot_class_predictions",
    "plot_iou_bars",
    "iou_bars_figure",
    "plot_iou_vs_latency",
    "plot_reliability",
    "reliability_figure",
    "seed_iou",
    "headline_visibility",
]

PREVIEW_FORMAT = 1
# The visibility settings each task is drawn at, its headline first: the paper's vehicle table
# gives both settings and its pedestrian table vis>=2 (protocol.md); issue 13's targets are at vis>=2.
_CHART_VIS = {"vehicle": (2, 1), "pedestrian": (2,)}
# A chart's rows: ``(label, result)``, or ``(label, [its seeds' results])``.
ChartRows = list[tuple[str, dict | list[dict]]]


def chart_visibilities(task: str) -> tuple[int, ...]:
    """The ``min_visibility`` settings a chart draws ``task`` at, its headline first: vehicles at
    vis>=2 and without the filter, map layers at 1 (they have no visibility), objects at 2."""
    if task in _CHART_VIS:
        return _CHART_VIS[task]
    return (1,) if task in MAP_TASKS else (2,)


def headline_visibility(task: str) -> int:
    """The ``min_visibility`` of a task's headline number: 1 for map layers, else 2 (protocol.md)."""
    return chart_visibilities(task)[0]


def _chart_groups(tasks) -> list[tuple[str, int]]:
    """``(task, min_visibility)`` for each group (bars) or panel (latency) of a chart."""
    return [(task, vis) for task in tasks for vis in chart_visibilities(task)]


def _save_figure(fig: Figure, path: str | Path, dpi: int = 100) -> Path:
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format=(path.suffix.lstrip(".") or "png"), dpi=dpi)
    return path


# ----------------------------------------------------------------------------- previews
def save_preview(
    path: str | Path,
    *,
    sample_tokens: list[str],
    images: np.ndarray,
    targets: dict,
    probs: dict,
    camera_names=CAMERAS,
    grid: BEVGrid | None = None,
) -> Path:
    """Write a preview file (``.npz``) atomically.

    Args:
        sample_tokens: ``[K]`` the samples shown.
        images: ``[K, N, h, w, 3]`` uint8 RGB camera thumbnails (cam).
        targets: ``{task: {"seg": [K, X, Y] bool, "valid": [K, X, Y] bool}}`` (bev).
        probs: ``{task: [K, X, Y] float}`` predicted probabilities in [0, 1] (bev).
        camera_names: the ``N`` camera channels in the order of ``images``.
        grid: the BEV grid of the rasters.
    """
    grid = grid if grid is not None else BEVGrid()
    arrays = {
        "format": np.array(PREVIEW_FORMAT),
        "sample_tokens": np.array(list(sample_tokens)),
        "camera_names": np.array(list(camera_names)),
        "images": np.asarray(images, np.uint8),
        "tasks": np.array(list(probs)),
        "grid": np.array([*grid.x_bounds, *grid.y_bounds, grid.resolution], np.float64),
    }
    for task in probs:
        arrays[f"seg_{task}"] = np.asarray(targets[task]["seg"], bool)
        arrays[f"valid_{task}"] = np.asarray(targets[task]["valid"], bool)
        # 8 bits keep the 0.5 threshold exact (128/255 > 0.5) at a tenth of the size.
        arrays[f"prob_{task}"] = np.round(np.clip(np.asarray(probs[task], np.float32), 0, 1) * 255).astype(
            np.uint8
        )
    with atomic_write(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return Path(path)


def load_preview(path: str | Path) -> dict:
    """A preview as ``{"sample_tokens", "camera_names", "images", "tasks", "grid", "targets", "probs"}``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"preview {path} does not exist; re-run bevkit eval with preview samples")
    with np.load(path, allow_pickle=False) as data:
        if int(data["format"]) != PREVIEW_FORMAT:
            raise ValueError(
                f"preview {path} has format {int(data['format'])}, this bevkit reads {PREVIEW_FORMAT}"
            )
        tasks = [str(t) for t in data["tasks"]]
        x0, x1, y0, y1, res = (float(v) for v in data["grid"])
        return {
            "sample_tokens": [str(t) for t in data["sample_tokens"]],
            "camera_names": [str(c) for c in data["camera_names"]],
            "images": data["images"],
            "tasks": tasks,
            "grid": BEVGrid(x_bounds=(x0, x1), y_bounds=(y0, y1), resolution=res),
            "targets": {t: {"seg": data[f"seg_{t}"], "valid": data[f"valid_{t}"]} for t in tasks},
            "probs": {t: data[f"prob_{t}"].astype(np.float32) / 255.0 for t in tasks},
        }


# ----------------------------------------------------------------------------- predictions
def _camera_mosaic(images: np.ndarray, camera_names: list[str]) -> np.ndarray:
    """``[N, h, w, 3]`` -> ``[2h, 3w, 3]``: FL, F, FR over back-left, back, back-right."""
    _, h, w, _ = images.shape
    mosaic = np.zeros((2 * h, 3 * w, 3), np.uint8)
    for r, row in enumerate(CAMERA_LAYOUT):
        for c, name in enumerate(row):
            if name in camera_names:
                mosaic[r * h : (r + 1) * h, c * w : (c + 1) * w] = images[camera_names.index(name)]
    return mosaic


def _draw_ego(ax) -> None:
    # The ego car around the origin (rear axle), pointing up: horizontal axis is ego y, vertical ego x.
    ax.add_patch(
        Rectangle((-0.9, -1.0), 1.8, 4.1, facecolor="white", edgecolor="black", linewidth=0.6, zorder=5)
    )


def _draw_sample(fig: Figure, gs, i: int, previews: list[tuple[str, dict]], extent) -> None:
    """Row ``i`` of :func:`plot_predictions`: the camera mosaic, the targets, every row's prediction."""
    first = previews[0][1]
    grid, tasks = first["grid"], first["tasks"]
    ax = fig.add_subplot(gs[i, 0])
    ax.imshow(_camera_mosaic(first["images"][i], first["camera_names"]))
    ax.set_axis_off()
    if i == 0:
        ax.set_title("cameras (front row, back row)", fontsize=9)
    gt = {t: {"seg": first["targets"][t]["seg"][i], "valid": first["targets"][t]["valid"][i]} for t in tasks}
    panels = [("ground truth", bev_overlay(gt), None)]
    for label, p in previews:
        pred = {
            t: {"seg": p["probs"][t][i] > 0.5, "valid": np.ones_like(p["probs"][t][i], bool)} for t in tasks
        }
        panels.append((label, bev_overlay(pred), gt))
    for j, (title, image, outline) in enumerate(panels, start=1):
        ax = fig.add_subplot(gs[i, j])
        ax.imshow(image, extent=extent, interpolation="nearest")
        for t in tasks:
            seg = None if outline is None else outline[t]["seg"].astype(np.float32)
            if seg is not None and seg.any():
                # Cell centres in ego metres: rows run front to back, columns left to right.
                rows_x = grid.x_bounds[1] - (np.arange(seg.shape[0]) + 0.5) * grid.resolution
                cols_y = grid.y_bounds[1] - (np.arange(seg.shape[1]) + 0.5) * grid.resolution
                ax.contour(cols_y, rows_x, seg, levels=[0.5], colors="white", linewidths=0.5, alpha=0.9)
        _draw_ego(ax)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xticks([])
        ax.set_yticks([])
        if i == 0:
            ax.set_title(title, fontsize=9)


def _check_same_samples(previews: list[tuple[str, dict]], caller: str) -> dict:
    """The first preview, once every preview shows its samples on its grid (else a one-line error)."""
    if not previews:
        raise ValueError(f"{caller} needs at least one (label, preview) pair")
    label0, first = previews[0]
    for label, p in previews[1:]:
        if p["sample_tokens"] != first["sample_tokens"]:
            raise ValueError(
                f"previews of {label0!r} and {label!r} show different samples; evaluate both on "
                "the same validation split"
            )
        if p["grid"] != first["grid"]:
            raise ValueError(f"previews of {label0!r} and {label!r} are on different BEV grids")
    return first


def plot_predictions(previews: list[tuple[str, dict]], out_path: str | Path, *, max_samples: int = 3) -> Path:
    """The six cameras, the targets and every row's prediction for the same samples, side by side.

    Args:
        previews: ``[(label, load_preview(...)), ...]``, one per transform; all must show the
            same samples on the same grid (the first one's cameras and targets are drawn).
        out_path: the PNG to write.
        max_samples: at most this many samples (rows of the figure).

    A prediction is drawn where ``sigmoid > 0.5`` (what the IoU counts), with the target's
    outline on top.
    """
    first = _check_same_samples(previews, "plot_predictions")
    grid = first["grid"]
    tasks = first["tasks"]
    n = min(max_samples, len(first["sample_tokens"]))
    if n < 1:
        raise ValueError("the previews hold no samples")
    extent = (grid.y_bounds[1], grid.y_bounds[0], grid.x_bounds[0], grid.x_bounds[1])
    images = first["images"]
    cam_aspect = (2 * images.shape[2]) / (3 * images.shape[3])
    panel = 2.6
    ncols = 2 + len(previews)
    fig = Figure(figsize=(panel * (1 / cam_aspect) + panel * (ncols - 1), panel * n + 0.9), dpi=100)
    widths = [1 / cam_aspect] + [1.0] * (ncols - 1)
    gs = fig.add_gridspec(
        n,
        ncols,
        width_ratios=widths,
        wspace=0.06,
        hspace=0.18,
        left=0.02,
        right=0.99,
        top=1 - 0.45 / (panel * n + 0.9),
        bottom=0.55 / (panel * n + 0.9),
    )
    for i in range(n):
        _draw_sample(fig, gs, i, previews, extent)
    handles = [Patch(color=TASK_COLORS[t], label=t) for t in tasks if t in TASK_COLORS]
    fig.legend(
        handles=handles + [Patch(facecolor="none", edgecolor="grey", label="target outline")],
        loc="lower center",
        ncol=len(handles) + 1,
        fontsize=8,
        frameon=False,
    )
    return _save_figure(fig, out_path)


def plot_class_predictions(
    previews: list[tuple[str, dict]], out_path: str | Path, *, max_samples: int = 3
) -> Path:
    """PON's setting: each sample's camera, its 14-class targets and every row's prediction.

    Args:
        previews: ``[(label, load_preview(...)), ...]`` of PON-setting results, whose "tasks" are
            PON's classes; all must show the same camera samples on the same grid.
        out_path: the PNG to write.
        max_samples: at most this many samples (rows of the figure).

    A class is drawn where its ``sigmoid > 0.5`` (what the IoU counts), later classes of PON's
    order on top (objects over map classes); cells outside the image or unseen by the lidar,
    which no IoU counts, are drawn pale in every panel.
    """
    from bevkit.data.pon_visualize import CLASS_COLORS, class_overlay

    first = _check_same_samples(previews, "plot_class_predictions")
    classes, grid = first["tasks"], first["grid"]
    n = min(max_samples, len(first["sample_tokens"]))
    if n < 1:
        raise ValueError("the previews hold no samples")
    extent = (grid.y_bounds[1], grid.y_bounds[0], grid.x_bounds[0], grid.x_bounds[1])
    ncols = 2 + len(previews)
    fig = Figure(figsize=(3.4 + 2.4 * (ncols - 1) + 1.6, 2.6 * n + 0.6), dpi=100)
    axes = fig.subplots(n, ncols, squeeze=False, gridspec_kw={"width_ratios": [1.4] + [1.0] * (ncols - 1)})
    present = set()
    for i in range(n):
        valid = first["targets"][classes[0]]["valid"][i]
        truth = np.stack([first["targets"][c]["seg"][i] for c in classes])
        panels = [("ground truth", truth)]
        panels += [(label, np.stack([p["probs"][c][i] > 0.5 for c in classes])) for label, p in previews]
        axes[i, 0].imshow(first["images"][i][0])
        axes[i, 0].set_title(first["sample_tokens"][i].rsplit("/", 1)[-1], fontsize=8)
        for j, (title, labels) in enumerate(panels, start=1):
            axes[i, j].imshow(class_overlay(labels, valid), extent=extent, interpolation="nearest")
            present.update(c for k, c in enumerate(classes) if (labels[k] & valid).any())
            if i == 0:
                axes[i, j].set_title(title, fontsize=9)
        for ax in axes[i]:
            ax.set_xticks([])
            ax.set_yticks([])
    handles = [Patch(color=CLASS_COLORS[c], label=c.replace("_", " ")) for c in classes if c in present]
    handles.append(Patch(color=(0.85, 0.85, 0.85), label="not counted (out of view, unseen)"))
    fig.legend(handles=handles, loc="center right", fontsize=7, frameon=False)
    fig.subplots_adjust(left=0.01, right=0.84, top=0.93, bottom=0.02, wspace=0.05, hspace=0.15)
    fig.suptitle("PON's setting: forward up, the camera's left on the left; threshold 0.5", fontsize=9)
    return _save_figure(fig, out_path)


# ----------------------------------------------------------------------------- charts
def _headline_iou(result: dict, task: str, vis: int | None = None) -> float | None:
    """The IoU (%) the result's threshold rule reports (IoU at 0.5 for a result without a rule),
    at ``vis`` (default: the task's headline visibility)."""
    vis = headline_visibility(task) if vis is None else vis
    entry = result["iou"].get(task, {}).get(entry_key(task, vis))
    v = None if entry is None else (entry["rule"]["iou"] if "rule" in entry else entry.get("iou@0.5"))
    return None if v is None else 100.0 * v


def _iou_axis_label(rows: ChartRows) -> str:
    rules = sorted({threshold_rule_of(r) for _, results in rows for r in _row_results(results)})
    return "IoU at 0.5 (%)" if rules == ["fixed"] else f"IoU, threshold {' / '.join(rules)} (%)"


def _task_label(task: str, vis: int | None = None) -> str:
    """A chart's name for a task, with the visibility setting its bars show (map layers have none)."""
    if task.startswith("pon/"):
        return task[len("pon/") :].replace("_", " ")
    if task in MAP_TASKS:
        return task
    vis = headline_visibility(task) if vis is None else vis
    return f"{task} (no filter)" if vis == 1 else f"{task} (vis>={vis})"


def _row_results(row_results: dict | list[dict]) -> list[dict]:
    """A row's results: one result dict, or the list of its seeds' results."""
    return list(row_results) if isinstance(row_results, list | tuple) else [row_results]


def seed_iou(
    row_results: dict | list[dict], task: str, vis: int | None = None
) -> tuple[float | None, float | None, int]:
    """``(mean, std, n)`` of a row's IoU (%) at ``vis`` (default: the headline visibility) over
    its seeds' results, as the tables compute it (the sample std, ddof=1; None for a single
    run); ``(None, None, 0)`` without one."""
    values = [v for v in (_headline_iou(r, task, vis) for r in _row_results(row_results)) if v is not None]
    if not values:
        return None, None, 0
    mean, std = mean_std(values)
    return mean, std, len(values)


def _seeds_note(rows: ChartRows) -> str:
    counts = {len(_row_results(results)) for _, results in rows}
    if max(counts) == 1:
        return ""
    return f", mean ± std over {'' if len(counts) == 1 else 'up to '}{max(counts)} seeds"


def plot_iou_bars(rows: ChartRows, tasks, out_path: str | Path, *, title: str = "") -> Path:
    """Grouped bars: IoU (%) per task (groups) and row (bars); see :func:`iou_bars_figure`."""
    return _save_figure(iou_bars_figure(rows, tasks, title=title), out_path)


def iou_bars_figure(rows: ChartRows, tasks, *, title: str = "") -> Figure:
    """Grouped bars of IoU (%) per task and row. ``rows`` = ``[(label, result or [results])]``.

    A row of several seeds' results is drawn at their mean with a ``± std`` error bar, as the
    tables print it. The IoU is the one the results' threshold rule reports (at 0.5 under
    ``fixed``). Vehicles get two groups, at vis>=2 and without the filter, as the paper's table.
    """
    groups = _chart_groups(tasks)
    if not rows or not groups:
        raise ValueError("plot_iou_bars needs at least one row and one task")
    fig = Figure(figsize=(1.6 + 1.3 * len(groups) * max(1, len(rows)) / 2, 3.6), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(rows)
    cmap = _row_colors(len(rows))
    top = 1.0
    for k, (label, results) in enumerate(rows):
        stats = [seed_iou(results, task, vis) for task, vis in groups]
        xs = np.arange(len(groups)) + (k - (len(rows) - 1) / 2) * width
        heights = [0.0 if mean is None else mean for mean, _, _ in stats]
        spreads = [0.0 if std is None else std for _, std, _ in stats]
        bars = ax.bar(xs, heights, width=width * 0.95, label=label, color=cmap[k])
        if any(spreads):
            ax.errorbar(xs, heights, yerr=spreads, fmt="none", ecolor="black", elinewidth=0.8, capsize=2)
        for bar, (mean, std, _), spread in zip(bars, stats, spreads, strict=True):
            text = "n/a" if mean is None else f"{mean:.1f}" if std is None else f"{mean:.1f}±{std:.1f}"
            ax.annotate(
                text,
                (bar.get_x() + bar.get_width() / 2, bar.get_height() + spread),
                ha="center",
                va="bottom",
                fontsize=7,
                xytext=(0, 1),
                textcoords="offset points",
            )
            top = max(top, bar.get_height() + spread)
    ax.set_xticks(np.arange(len(groups)))
    ax.set_xticklabels([_task_label(task, vis) for task, vis in groups], fontsize=9)
    ax.set_ylabel(_iou_axis_label(rows) + _seeds_note(rows), fontsize=8)
    ax.set_ylim(0, top * 1.2)
    ax.legend(fontsize=8, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def plot_iou_vs_latency(rows: ChartRows, tasks, out_path: str | Path, *, title: str = "") -> Path:
    """IoU (%, the results' threshold rule) against batch-1 latency (ms): a panel per task, a dot
    per row; a row of several seeds at the means of both, with ``± std`` error bars. Vehicles
    get two panels, at vis>=2 and without the filter."""
    groups = _chart_groups(tasks)
    if not rows or not groups:
        raise ValueError("plot_iou_vs_latency needs at least one row and one task")
    fig = Figure(figsize=(3.4 * len(groups), 3.4), dpi=100)
    colors = _row_colors(len(rows))
    device = _row_results(rows[0][1])[0].get("device", "?").split(" (")[0]
    for j, (task, vis) in enumerate(groups):
        ax = fig.add_subplot(1, len(groups), j + 1)
        for k, (label, results) in enumerate(rows):
            iou, iou_std, _ = seed_iou(results, task, vis)
            latencies = [r["latency_ms"] for r in _row_results(results) if r.get("latency_ms") is not None]
            if iou is None or not latencies:
                continue
            latency, latency_std = mean_std(latencies)
            ax.errorbar(
                [latency], [iou], xerr=latency_std, yerr=iou_std, fmt="o", color=colors[k],
                markersize=6, elinewidth=0.8, capsize=2, zorder=3,
            )  # fmt: skip
            ax.annotate(label, (latency, iou), fontsize=7, xytext=(4, 3), textcoords="offset points")
        ax.set_xlabel(f"latency (ms, batch 1, {device})")
        ax.set_ylabel(_iou_axis_label(rows) + _seeds_note(rows), fontsize=8)
        ax.set_title(_task_label(task, vis), fontsize=9)
        ax.grid(alpha=0.3)
        ax.margins(x=0.25, y=0.25)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save_figure(fig, out_path)


# Bins with fewer cells are left out of a reliability curve: their positive rate is noise.
_MIN_BIN_CELLS = 50


def _pooled_bins(results: dict | list[dict], task: str) -> tuple[dict | None, int]:
    """A row's reliability bins for ``task`` at its headline visibility, summed over the seeds
    that have them (results evaluated before 2026-12-24 16:00 UTC have none), and their count."""
    key = entry_key(task, headline_visibility(task))
    entries = [(r.get("calibration") or {}).get(task, {}).get(key) for r in _row_results(results)]
    entries = [e for e in entries if e]
    return (pool_calibration(entries) if entries else None), len(entries)


def plot_reliability(rows: ChartRows, tasks, out_path: str | Path, *, title: str = "") -> Path:
    """Reliability curves per task; see :func:`reliability_figure`."""
    return _save_figure(reliability_figure(rows, tasks, title=title), out_path)


def _reliability_panel(ax, rows: ChartRows, task: str, colors: list) -> None:
    """One task's reliability curves: a point per bin of at least ``_MIN_BIN_CELLS`` cells."""
    ax.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=0.8)
    for k, (label, results) in enumerate(rows):
        bins, pooled = _pooled_bins(results, task)
        seeds = len(_row_results(results))
        kept = (
            []
            if bins is None
            else [
                (s / n, p / n)
                for n, p, s in zip(bins["cells"], bins["positives"], bins["prob_sum"], strict=True)
                if n >= _MIN_BIN_CELLS
            ]
        )
        if not kept:
            continue
        xs, ys = zip(*kept, strict=True)
        recall = 100.0 * bins["positives_above"]["0.5"]
        partial = f" ({pooled} of {seeds} seeds)" if pooled < seeds else ""
        text = f"{label}{partial}: ECE {bins['ece']:.3f}, {recall:.0f} % >= 0.5"
        ax.plot(xs, ys, marker="o", markersize=3, color=colors[k], label=text)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(_task_label(task), fontsize=9)
    ax.set_xlabel("mean predicted probability", fontsize=8)
    ax.tick_params(labelsize=7)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6, loc="upper left")


def reliability_figure(rows: ChartRows, tasks, *, title: str = "") -> Figure:
    """One panel per task: each row's positive rate against its mean probability, per probability
    bin (``result["calibration"]``, the seeds' bins summed), over the diagonal of a calibrated head.

    A curve above the diagonal is under-confident (its cells are positive more often than it
    says), one below over-confident. The legend gives the ECE and the share of the
    positive cells predicted at 0.5 or above (the recall at the headline threshold).
    """
    tasks = list(tasks)
    if not rows or not tasks:
        raise ValueError("plot_reliability needs at least one row and one task")
    fig = Figure(figsize=(0.6 + 3.4 * len(tasks), 3.9), dpi=100)
    colors = _row_colors(len(rows))
    for j, task in enumerate(tasks):
        ax = fig.add_subplot(1, len(tasks), j + 1)
        _reliability_panel(ax, rows, task, colors)
        if j == 0:
            ax.set_ylabel("share of cells positive", fontsize=8)
    counts = {_pooled_bins(results, task)[1] for _, results in rows for task in tasks} - {0}
    pooled = ""
    if len(counts) > 1:  # the legend says which rows pooled fewer
        pooled = " (bins summed over each row's seeds)"
    elif counts and max(counts) > 1:
        pooled = f" (bins summed over {max(counts)} seeds)"
    default = f"Reliability on val{pooled}: above the diagonal under-confident, below over-confident"
    fig.suptitle(title or default, fontsize=9)
    fig.tight_layout()
    return fig


def _row_colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(max(1, n))]
