"""The Splat2BEV paper's table layouts, built from result dicts and the packaged reported numbers.

- vehicle: IoU at each input size, without (``min_vis=1``) and with (``min_vis=2``) visibility
  filtering;
- pedestrian: IoU with ``min_vis=2``; lane: IoU (map layers carry no visibility);
- the Splat2BEV ablations: modules and designs, and the BEV camera height.

Every measured table adds parameters, latency and peak memory. Published numbers go in a
separate block labelled "reported" and are never ranked against measured rows. The title names
the threshold rule and the budget (one of each per table); the notes under a table give the
best-marking rule, what a cell of several seeds shows, why cells are empty, how rows differ and
what each transform says a reader must know about its run and its reach on this data.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field

from bevkit.config.schema import nest_model_section
from bevkit.data.protocol import MAP_TASKS

from ..cost import SPEED_DRIFT
from ..reported import ReportedResult, load_reported, select_reported
from ..results import result_budget, visibility_key
from .model import (
    BEST_RULE,
    Cell,
    Column,
    Notes,
    Row,
    RowSource,
    Table,
    _get,
    fill_rows,
    settings_title,
    size_label,
    table_settings,
)

__all__ = [
    "ABLATION_VARIANTS",
    "AblationRow",
    "build_ablation_tables",
    "build_paper_tables",
    "build_task_table",
]

#: Visibility settings per task in the paper's tables (map layers carry no visibility).
TASK_VISIBILITIES = {"vehicle": (1, 2), "pedestrian": (2,), "lane": (1,)}
TASK_TITLES = {
    "vehicle": "Vehicle",
    "pedestrian": "Pedestrian",
    "lane": "Lane",
    "drivable": "Drivable area",
    "ped_crossing": "Pedestrian crossing",
    "walkway": "Walkway",
    "carpark": "Carpark",
    "stop_line": "Stop line",
}
TASK_SHORT = {"vehicle": "Vehicle", "pedestrian": "Ped.", "lane": "Lane"}
# Reported tables of the Splat2BEV paper per task (sources in reported_results.csv).
_REPORTED_SOURCE = {
    "vehicle": "splat2bev_tab_vehicle",
    "pedestrian": "splat2bev_tab_ped",
    "lane": "splat2bev_tab_lane",
}
# Budget settings that must agree for rows to be "the same setup"; differences become notes.
_SETUP_KEYS = tuple(
    "preset model.backbone.name model.backbone.out_channels model.bev_encoder.width train.epochs train.lr "
    "train.max_steps_per_epoch train.seed data.batch_size data.max_train_samples data.max_val_samples".split()
)
_REPORTED_LABEL = "Reported (published nuScenes numbers from the Splat2BEV paper; not measured by bevkit)"
_VIS_TITLES = {
    (1, 2): "without and with visibility filtering",
    (2,): "visibility filtering (min_visibility 2)",
    (1,): "map layer, no visibility",
}
# (kind, header, short, unit) of the cost columns; ``{s}`` is the input size.
_COST_COLUMNS = (
    ("params", "Params (M)", "Params (M)", "M"),
    ("latency", "Latency (ms)", "Latency {s} (ms)", "ms"),
    ("memory", "Memory (MB)", "Memory {s} (MB)", "MB"),
)


# ----------------------------------------------------------------------------- columns
def _iou_column(task: str, size, vis: int, header: str, short: str, group: str) -> Column:
    key = f"{task}/{size_label(size)}/{visibility_key(vis)}"
    return Column(key, header, short, "iou", task, tuple(size), visibility=vis, group=group)


def _iou_columns(task: str, sizes, visibilities) -> list[Column]:
    cols = []
    for vis in visibilities:
        if task in MAP_TASKS:
            group, short = "", ""
        elif vis == 1:
            group, short = "No visibility filtering", "no filter"
        else:
            group, short = ("Visibility filtering" if vis == 2 else f"min visibility {vis}"), f"vis>={vis}"
        for size in sizes:
            s = size_label(size)
            cols.append(_iou_column(task, size, vis, s, f"{s} {short}".strip(), group))
    return cols


def _cost_columns(task: str, size) -> list[Column]:
    s = size_label(size)
    return [
        Column(
            key=f"params/{task}" if kind == "params" else f"{kind}/{task}/{s}",
            header=header,
            short=short.format(s=s),
            kind=kind,
            task=task,
            size=tuple(size),
            group=f"Cost at {s}, batch 1",
            unit=unit,
        )
        for kind, header, short, unit in _COST_COLUMNS
    ]


# ----------------------------------------------------------------------------- notes
def _setup_notes(sources: list[RowSource]) -> list[str]:
    values: dict[str, dict[str, object]] = {}
    for src in sources:
        for r in src.results:
            settings = _get(r, ("config", "settings")) or {}
            settings = {**settings, "model": nest_model_section(settings.get("model") or {})}
            for key in _SETUP_KEYS:
                values.setdefault(key, {}).setdefault(src.label, _get(settings, tuple(key.split("."))))
    out = []
    for key, by_row in values.items():
        if len({json.dumps(v, default=str) for v in by_row.values()}) > 1:
            listed = ", ".join(f"{label}: {v}" for label, v in by_row.items())
            out.append(f"rows differ in {key} ({listed})")
    # What each transform says a reader must know about its run (e.g. Splat2BEV's distillation),
    # then about itself on this data (e.g. LSS's reach).
    for src in sources:
        items = [item for r in src.results for item in _result_notes(r)]
        for key, value in [*items, *src.table_notes.items()]:
            line = f"{src.label}: {key}: {value}"
            if line not in out:
                out.append(line)
    return out


def _init_notes(sources: list[RowSource]) -> list[str]:
    """What each row's backbone started from (``init_resolved``) and the bytes it loaded
    (``init_sha256``): a stand-in rebuilt on another CPU keeps its key but not always its weights.
    One line when every row agrees; nothing for results that predate the record."""
    by_row: dict[str, list[str]] = {}
    for src in sources:
        for r in src.results:
            texts = by_row.setdefault(src.label, [])
            text = _init_text(nest_model_section(_get(r, ("config", "settings", "model")) or {}))
            if text is not None and text not in texts:
                texts.append(text)
    by_row = {row: texts for row, texts in by_row.items() if texts}
    if not by_row:
        return []
    if len({tuple(texts) for texts in by_row.values()}) == 1:
        return [f"backbone initialisation, every row: {', '.join(next(iter(by_row.values())))}"]
    return [f"{row}: backbone initialisation: {', '.join(texts)}" for row, texts in by_row.items()]


def _init_text(model: dict) -> str | None:
    """``"synthetic:<key> (sha256 <hex>)"``, ``"random"``, or None when the result has no record."""
    backbone = model.get("backbone") or {}
    label, sha = backbone.get("init_resolved"), backbone.get("init_sha256")
    if label is None or label == "random":
        return label
    return f"{label} (sha256 {sha or 'not recorded'})"


def _result_notes(result: dict) -> list[tuple[str, object]]:
    """A result's ``transform_notes``, plus each note of its training run that says otherwise
    (say, trained with gsplat on a GPU and evaluated with numba on a CPU) as ``"<key> in training"``."""
    evaluated = result.get("transform_notes") or {}
    trained = _get(result, ("checkpoint", "training_notes")) or {}
    changed = [(f"{k} in training", v) for k, v in trained.items() if evaluated.get(k) != v]
    return [*evaluated.items(), *changed]


def _time_budget_notes(sources: list[RowSource]) -> list[str]:
    """Per row and seed of a time budget: the steps it chose and the timing they came from."""
    out = []
    for src in sources:
        for r in src.results:
            b = result_budget(r)
            if not str(b.get("setting", "")).startswith("time"):
                continue
            per_step = ", ".join(f"{k} {v:.3g}" for k, v in (b.get("seconds_per_step") or {}).items())
            warm = b.get("warmup") or {}
            line = (
                f"{src.label}: time budget: {b.get('steps')} steps ({b.get('steps_per_epoch')} per epoch), "
                f"s per step: {per_step} (timed over {warm.get('timed_steps')} steps after "
                f"{warm.get('steps')} warm-up steps per stage), about {b.get('estimated_minutes', 0):.1f} min"
            )
            scale = int(b.get("epochs_scale") or 1)
            if scale > 1:
                epochs = ", ".join(f"{k} {v}" for k, v in (b.get("stage_epochs") or {}).items())
                line += f"; epochs x {scale} to fill the minutes within one pass per epoch ({epochs})"
            if line not in out:
                out.append(line)
    return out


def _ms_range(values: list[float]) -> str:
    low, high = min(values), max(values)
    return f"{low:.0f} ms" if round(low) == round(high) else f"{low:.0f}-{high:.0f} ms"


def _reference_notes(sources: list[RowSource]) -> list[str]:
    """The machine's reference benchmark where the results recorded it: per row at evaluation
    (the latency column's), and over the table in training and at the time budget's warm-ups."""
    evaluated: dict[str, list[float]] = {}
    training, warmups, benchmark = [], [], None
    for src in sources:
        for r in src.results:
            ref = _get(r, ("machine", "reference"))
            if ref:
                evaluated.setdefault(src.label, []).append(ref["best_ms"])
                benchmark = ref["benchmark"]
            b = result_budget(r)
            trained = b.get("training") or {}
            for when in ("reference_before", "reference_after"):
                if trained.get(when):
                    training.append(trained[when]["best_ms"])
            if b.get("timing_reference"):
                warmups.append(b["timing_reference"]["best_ms"])
    if not evaluated:
        return []
    rows = ", ".join(f"{label} {_ms_range(ms)}" for label, ms in evaluated.items())
    line = f"machine speed ({benchmark}, best of 5): at evaluation {rows}"
    line += f"; in training {_ms_range(training)}" if training else ""
    line += f"; at the time budget's warm-ups {_ms_range(warmups)}" if warmups else ""
    every = [ms for values in evaluated.values() for ms in values]
    if max(every) > SPEED_DRIFT * min(every):
        line += f"; latencies measured more than {SPEED_DRIFT:g}x apart in speed do not compare"
    return [line]


def _seeds_note(rows: list[Row]) -> tuple[int, list[str]]:
    """The usual number of seeds per cell and, where cells hold several, the line that says so."""
    ns = [c.n for row in rows for c in row.cells.values() if c.value is not None and c.n > 1]
    if not ns:
        return 1, []
    common = Counter(ns).most_common(1)[0][0]
    return common, [
        f"a cell of several seeds (train.seed) is mean ± std: the sample std (ddof=1) over n = {common} "
        "runs, or the n it shows"
    ]


def _dataset_label(results: list[dict]) -> str:
    seen = []
    for r in results:
        d = r.get("dataset", {})
        label = f"{d.get('version', '?')} {d.get('split', '?')} ({d.get('num_samples', '?')} samples)"
        if label not in seen:
            seen.append(label)
    return "; ".join(seen) if seen else "no results"


def _reported_notes(results: list[dict]) -> list[str]:
    out = [
        "reported rows are never ranked: best marks cover the measured rows only; the papers used their "
        "own backbones, budgets and training"
    ]
    versions = {str(r.get("dataset", {}).get("version", "")) for r in results}
    on_nuscenes = bool(versions) and all(v.startswith("v1.0-") and "synth" not in v for v in versions)
    if results and not on_nuscenes:
        out.append(
            f"the measured rows are on {_dataset_label(results)}, the reported ones on nuScenes val: "
            "the two blocks are not comparable"
        )
    return out


def _finish(
    table: Table, sources: list[RowSource], notes: Notes, hint: str | None, reported: list | None
) -> Table:
    """The reported block (``[(label, {column key: IoU})]``, or None for none) and the notes."""
    results = [r for s in sources for r in s.results]
    if reported is not None:
        table.reported_rows = [
            Row(
                label,
                {
                    c.key: Cell(value=values.get(c.key), missing=_not_reported(values, c))
                    for c in table.columns
                },
                block="reported",
            )
            for label, values in reported
        ]
        table.reported_label = _REPORTED_LABEL
    table.common_n, seeds = _seeds_note(table.rows)
    setup = [
        *_setup_notes(sources),
        *_init_notes(sources),
        *_time_budget_notes(sources),
        *_reference_notes(sources),
    ]
    table.notes = [BEST_RULE, *seeds, *notes.lines(hint), *setup]
    if table.reported_rows:
        table.notes += _reported_notes(results)
    return table


def _not_reported(values: dict, col: Column) -> str | None:
    return None if values.get(col.key) is not None else "not reported"


# ----------------------------------------------------------------------------- the task tables
def _reported_for_task(task: str, columns: list[Column], reported: list[ReportedResult]):
    source = _REPORTED_SOURCE.get(task)
    if source is None:
        return []
    by_method: dict[str, dict[str, float]] = {}
    for col in columns:
        if col.kind != "iou":
            continue
        settings = {"input_size": col.size}
        if task != "lane":
            settings["min_vis"] = col.visibility
        for r in select_reported(reported, source=source, task=task, **settings):
            by_method.setdefault(r.method, {})[col.key] = r.iou
    return list(by_method.items())


def build_task_table(
    task: str,
    sources: list[RowSource],
    sizes,
    *,
    reported: bool = False,
    allow_mixed_protocols: bool = False,
    missing_hint: str | None = None,
    reported_rows: list[ReportedResult] | None = None,
    cost_size=None,
) -> Table:
    """The paper's table for one task: IoU columns per visibility setting and size, then cost columns.

    Args:
        task: ``"vehicle"``, ``"pedestrian"``, ``"lane"`` or another task (object tasks get both
            visibility settings, map tasks one).
        sources: one :class:`RowSource` per measured row (e.g. per transform).
        sizes: input sizes ``[(H, W), ...]``; the first is the reference size of the cost columns.
        reported: add the published nuScenes numbers as a separate, labelled block.
        allow_mixed_protocols: footnote instead of refusing results of different protocols in a column.
        missing_hint: a line added under the notes when a cell is empty (e.g. how to fill it).
        reported_rows: the published numbers to draw from (default: the packaged CSV).
        cost_size: the input size of the parameter, latency and memory columns (default: the first size).
    """
    sizes = [tuple(int(v) for v in s) for s in sizes]
    if not sizes:
        raise ValueError("build_task_table needs at least one input size, e.g. [(224, 480)]")
    vis = TASK_VISIBILITIES.get(task, (1,) if task in MAP_TASKS else (1, 2))
    iou_cols = _iou_columns(task, sizes, vis)
    columns = iou_cols + _cost_columns(task, tuple(cost_size) if cost_size is not None else sizes[0])
    notes = Notes()
    rule, budget = table_settings(sources, task)
    rows = fill_rows(columns, sources, notes, allow_mixed_protocols, task)
    results = [r for s in sources for r in s.results]
    title = (
        f"{TASK_TITLES.get(task, task)} IoU (%, higher is better), {_VIS_TITLES.get(tuple(vis), '')}; "
        f"{settings_title(rule, budget)}; measured on {_dataset_label(results)}"
    )
    block = None
    if reported:
        block = _reported_for_task(
            task, iou_cols, load_reported() if reported_rows is None else reported_rows
        )
    table = Table(name=task, title=title, corner="Method", columns=columns, rows=rows)
    table.threshold_rule, table.budget = rule, budget
    return _finish(table, sources, notes, missing_hint, block)


def build_paper_tables(
    results: list[dict],
    tasks=("vehicle", "pedestrian", "lane"),
    sizes=((224, 480),),
    *,
    rows: list[RowSource] | None = None,
    reported: bool = False,
    allow_mixed_protocols: bool = False,
    missing_hint: str | None = None,
    cost_size=None,
) -> list[Table]:
    """One table per task from ``results`` (rows grouped by ``result["transform"]`` unless ``rows``).

    The arguments are those of :func:`build_task_table`.
    """
    if rows is None:
        grouped: dict[str, list[dict]] = {}
        for r in results:
            grouped.setdefault(r["transform"], []).append(r)
        rows = [RowSource(label, rs) for label, rs in grouped.items()]
    reported_src = load_reported() if reported else None
    return [
        build_task_table(
            t,
            rows,
            sizes,
            reported=reported,
            allow_mixed_protocols=allow_mixed_protocols,
            missing_hint=missing_hint,
            reported_rows=reported_src,
            cost_size=cost_size,
        )
        for t in tasks
    ]


# ----------------------------------------------------------------------------- ablations
@dataclass
class AblationRow:
    """One ablation variant: ``variant`` is a key of :data:`ABLATION_VARIANTS`."""

    variant: str
    results: list[dict]
    label: str | None = None
    note: str | None = None  # why there are no results (e.g. the run failed)
    table_notes: dict[str, str] = field(default_factory=dict)


#: The Splat2BEV paper's ablations: variant -> (which table, label, reported-number lookup).
#: A lookup is ``(source, method, extra settings)``; ``None`` = not in the paper.
ABLATION_VARIANTS: dict[str, tuple[str, str, tuple | None]] = {
    "full": ("modules", "Ours (full)", None),  # reported from the main tables
    "wo_3stage": ("modules", "w/o 3-stage", ("splat2bev_tab_ablation", "Splat2BEV w/o 3-stage", {})),
    "wo_dino": ("modules", "w/o DINO", ("splat2bev_tab_ablation", "Splat2BEV w/o DINO", {})),
    "wo_joint": ("modules", "w/o joint", ("splat2bev_tab_frozen", "Splat2BEV w/o joint", {})),
    "height_0": ("height", "0 m", ("splat2bev_tab_height", "Splat2BEV", {"bev_cam_height": 0})),
    "height_3": ("height", "3 m", None),  # the full model's height
    "height_5": ("height", "5 m", ("splat2bev_tab_height", "Splat2BEV", {"bev_cam_height": 5})),
}
# Which visibility setting each task of the ablation tables uses (as the paper's full row shows).
_ABLATION_VIS = {"vehicle": 1, "pedestrian": 2}
_ABLATION_GROUPS = (
    ("modules", "modules and designs", "Method"),
    ("height", "placement of the BEV camera", "Height"),
)


def _ablation_columns(tasks, size) -> list[Column]:
    cols = []
    for task in tasks:
        vis = _ABLATION_VIS.get(task, 1 if task in MAP_TASKS else 2)
        short = TASK_SHORT.get(task, task)
        cols.append(_iou_column(task, size, vis, short, short, "IoU (%)"))
    return cols


def _reported_ablation(variant: str, columns: list[Column], reported: list[ReportedResult]) -> dict:
    lookup = ABLATION_VARIANTS[variant][2]
    out = {}
    for col in columns:
        if lookup is None:  # full = height 3 m: the main tables' Splat2BEV row at the input size
            source, method, extra = _REPORTED_SOURCE.get(col.task), "Splat2BEV", {}
            if col.task != "lane":
                extra = {"min_vis": col.visibility}
        else:
            source, method, extra = lookup
        found = select_reported(reported, source=source, task=col.task, input_size=col.size, **extra)
        found = [r for r in found if r.method == method]
        if found:
            out[col.key] = found[0].iou
    return out


def build_ablation_tables(
    rows: list[AblationRow],
    tasks=("vehicle", "pedestrian", "lane"),
    size=(224, 480),
    *,
    reported: bool = False,
    allow_mixed_protocols: bool = False,
    transform_label: str = "Splat2BEV",
) -> list[Table]:
    """The paper's two ablation tables: modules and designs, and the BEV camera height.

    Vehicle is read without visibility filtering and pedestrian with ``min_vis=2``, the
    settings of the paper's full row (39.6 / 20.1 / 60.2). Cost columns follow the IoU.
    """
    unknown = [r.variant for r in rows if r.variant not in ABLATION_VARIANTS]
    if unknown:
        raise ValueError(f"unknown ablation variant(s) {unknown}; known: {list(ABLATION_VARIANTS)}")
    size = tuple(int(v) for v in size)
    reported_src = load_reported() if reported else []
    iou_cols = _ablation_columns(tasks, size)
    columns = iou_cols + _cost_columns(tasks[0], size)
    vis_note = ", ".join(
        f"{TASK_SHORT.get(c.task, c.task)} min_vis={c.visibility}"
        for c in iou_cols
        if c.task not in MAP_TASKS
    )
    tables = []
    for group, title, corner in _ABLATION_GROUPS:
        members = [r for r in rows if ABLATION_VARIANTS[r.variant][0] == group]
        if not members:
            continue
        sources = [
            RowSource(r.label or ABLATION_VARIANTS[r.variant][1], r.results, r.note, r.table_notes)
            for r in members
        ]
        notes = Notes()
        rule, budget = table_settings(sources, f"ablation {group}")
        filled = fill_rows(columns, sources, notes, allow_mixed_protocols, f"ablation {group}")
        results = [x for s in sources for x in s.results]
        table = Table(
            name=f"ablation_{group}",
            title=f"{transform_label} ablation: {title} (IoU %, {size_label(size)}"
            f"{'; ' + vis_note if vis_note else ''}); {settings_title(rule, budget)}; "
            f"measured on {_dataset_label(results)}",
            corner=corner,
            columns=columns,
            rows=filled,
            threshold_rule=rule,
            budget=budget,
        )
        block = None
        if reported:
            block = [
                (ABLATION_VARIANTS[r.variant][1], _reported_ablation(r.variant, iou_cols, reported_src))
                for r in members
            ]
            block = [entry for entry in block if entry[1]]
        tables.append(_finish(table, sources, notes, None, block))
    return tables
