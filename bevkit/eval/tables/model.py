"""The table model: columns, cells and rows filled from result dicts, the protocol guard and the best marks.

A :class:`Table` knows nothing of any output format. :func:`fill_rows` reads the values of each
(row, column) from the results (one per seed: the cell is their mean and sample std), refuses (or
footnotes) results measured under different protocols in one column, and marks the best of each
column by :data:`BEST_RULE` (:func:`best_marks`). :func:`table_settings` refuses results of
different threshold rules or budgets in one table and names the ones it holds.
"""

from __future__ import annotations

import json
import statistics
from collections import Counter
from dataclasses import dataclass, field

from bevkit.errors import UserInputError

from ..results import THRESHOLD_RULE_TEXT, entry_key, result_budget, threshold_rule_of

__all__ = [
    "BEST_RULE",
    "HEADLINE",
    "Cell",
    "Column",
    "MixedSettingsError",
    "Notes",
    "ProtocolMismatchError",
    "Row",
    "RowSource",
    "Table",
    "best_marks",
    "budget_text",
    "cell_text",
    "fill_rows",
    "format_value",
    "mean_std",
    "result_seed",
    "settings_title",
    "size_label",
    "table_settings",
]

#: The IoU headline: fraction of cells above this probability, accumulated over the split.
HEADLINE = "iou@0.5"
_DATASET_KEYS = ("version", "split", "num_samples", "samples_hash")
#: The best-marking rule of :func:`best_marks`, printed under every table.
BEST_RULE = (
    "* / bold = best in its column (highest IoU; fewest parameters, lowest latency and memory), marked "
    "only where its mean beats the runner-up's by more than the larger of their two std, as printed "
    "(a single run has std 0: the plain comparison); ties are all marked; none where every row shows "
    "the same value"
)


class ProtocolMismatchError(UserInputError):
    """Results measured under different protocols were asked to share a table column."""


class MixedSettingsError(ProtocolMismatchError):
    """Results of different threshold rules or budgets were asked to share a table."""


def size_label(size) -> str:
    h, w = (int(v) for v in size)
    return f"{h}x{w}"


@dataclass
class Column:
    """One value column.

    Attributes:
        key: unique machine name, e.g. ``"vehicle/224x480/min_vis=1"``.
        header: the column's own header (``"224x480"``); ``group`` spans several columns.
        short: a one-line header for flat formats (markdown, CSV).
        kind: ``"iou"``, ``"params"``, ``"latency"`` or ``"memory"``.
        task, size, visibility: what an IoU column reads (``visibility`` None for cost columns).
        unit: printed unit (``"%"``, ``"M"``, ``"ms"``, ``"MB"``).
        members: for a mean IoU column (PON's "mean"), the tasks averaged; empty for one task.
    """

    key: str
    header: str
    short: str
    kind: str
    task: str
    size: tuple[int, int]
    visibility: int | None = None
    group: str = ""
    unit: str = "%"
    members: tuple[str, ...] = ()

    @property
    def lower_is_better(self) -> bool:
        return self.kind != "iou"

    @property
    def shows_spread(self) -> bool:
        """Whether a cell of several seeds prints ``mean ± std`` (a model's parameters never vary)."""
        return self.kind != "params"


@dataclass
class Cell:
    """One value: the mean over ``n`` runs (seeds) and their sample std (None for one run)."""

    value: float | None = None  # in display units: IoU in %, params in M, ms, MB
    best: bool = False
    marks: list[str] = field(default_factory=list)  # footnote markers
    missing: str | None = None  # why the cell is empty
    std: float | None = None
    n: int = 1


@dataclass
class Row:
    label: str
    cells: dict[str, Cell]
    block: str = "measured"  # or "reported"


@dataclass
class Table:
    """A rendered-format-independent table: measured rows, a separate reported block, and notes."""

    name: str
    title: str
    corner: str
    columns: list[Column]
    rows: list[Row]
    reported_rows: list[Row] = field(default_factory=list)
    reported_label: str = ""
    notes: list[str] = field(default_factory=list)
    threshold_rule: str = "fixed"
    budget: str = ""  # e.g. "equal steps (600)"
    common_n: int = 1  # the usual number of seeds per cell; a cell of another n shows it


@dataclass
class RowSource:
    """A measured row: its label and the results that fill it (one per input size, task set and seed).

    ``note`` says why a row has no results (e.g. its run failed); its empty cells cite it.
    ``table_notes`` are facts about the row's transform on this data (e.g. LSS's reach), listed
    under the table after its run notes.
    """

    label: str
    results: list[dict]
    note: str | None = None
    table_notes: dict[str, str] = field(default_factory=dict)


def format_value(value: float | None, kind: str) -> str:
    """A cell as the reader sees it: IoU to 0.1 %, the cost columns to about three digits."""
    if value is None:
        return "-"
    if kind == "iou":
        return f"{value:.1f}"
    if kind == "params":
        digits = 0 if value >= 100 else 1 if value >= 10 else 2 if value >= 1 else 3
        return f"{value:.{digits}f}"
    if kind == "latency":
        return f"{value:.0f}" if value >= 100 else f"{value:.1f}"
    return f"{value:.0f}" if value >= 10 else f"{value:.1f}"


def mean_std(values: list[float]) -> tuple[float, float | None]:
    """The mean and the sample standard deviation (ddof=1; None for a single value)."""
    mean = statistics.fmean(values)
    return mean, (statistics.stdev(values) if len(values) > 1 else None)


def _decimals(text: str) -> int:
    return len(text.split(".")[1]) if "." in text else 0


def _shown(cell: Cell, col: Column) -> tuple[float, float]:
    """The cell's mean and std as printed (std 0 where none is printed)."""
    mean = format_value(cell.value, col.kind)
    if cell.std is None or cell.n < 2 or not col.shows_spread:
        return float(mean), 0.0
    return float(mean), float(f"{cell.std:.{_decimals(mean)}f}")


def cell_text(cell: Cell, col: Column, common_n: int = 1) -> str:
    """``24.1``, ``24.1 ± 1.3`` (several seeds), ``24.1 ± 1.3 (n=2)`` where n is not the table's usual."""
    text = format_value(cell.value, col.kind)
    if cell.value is None or cell.n < 2 or not col.shows_spread:
        return text
    text = f"{text} ± {cell.std:.{_decimals(text)}f}"
    return text if cell.n == common_n else f"{text} (n={cell.n})"


def best_marks(cells: list[Cell], col: Column) -> list[bool]:
    """Which of a column's cells :data:`BEST_RULE` marks, judged on the values as printed.

    The best mean (ties at the printed precision all count) is marked only if it beats the
    runner-up's mean by more than ``max(std best, std runner-up)``; with one run per cell the
    stds are 0 and this is the plain comparison. Nothing is marked in a column of fewer than two
    cells or where every cell shows the same mean.
    """
    sign = -1.0 if col.lower_is_better else 1.0
    shown = [_shown(c, col) for c in cells]
    scores = [sign * mean for mean, _ in shown]
    if len(cells) < 2 or len(set(scores)) == 1:
        return [False] * len(cells)
    top = max(scores)
    runner_up = max(s for s in scores if s != top)
    spread = max(std for (_, std), s in zip(shown, scores, strict=True) if s in (top, runner_up))
    if top - runner_up <= spread + 1e-9:  # the gap is within the spread: no best
        return [False] * len(cells)
    return [s == top for s in scores]


class Notes:
    """Footnotes: markers for protocol differences, one legend line per reason for empty cells."""

    def __init__(self):
        self.marked: dict[str, str] = {}  # text -> marker
        self.missing: dict[str, list[str]] = {}  # reason -> where

    def mark(self, text: str) -> str:
        if text not in self.marked:
            n = len(self.marked)
            self.marked[text] = chr(ord("a") + n) if n < 26 else str(n)
        return self.marked[text]

    def empty(self, reason: str, where: str) -> None:
        places = self.missing.setdefault(reason, [])
        if where not in places:
            places.append(where)

    def lines(self, hint: str | None) -> list[str]:
        out = [f"[{m}] {text}" for text, m in self.marked.items()]
        for reason, places in self.missing.items():
            out.append(f"empty cell (-): {reason} ({', '.join(places)})")
        if self.missing and hint:
            out.append(hint)
        return out


# ----------------------------------------------------------------------------- reading results
def _get(d: dict, path: tuple[str, ...]):
    for k in path:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def _comparability(result: dict) -> dict:
    """The settings that must agree for two results to share a column, flattened to ``name -> value``."""
    out = {}
    for k, v in sorted(result["protocol"]["settings"].items()):
        if k not in ("input_size", "min_visibility"):  # the column picks the size; IoU names its min_vis
            out[f"protocol.{k}"] = v
    training = _get(result, ("checkpoint", "training_protocol")) or {}
    if "min_visibility" in training:
        out["training protocol.min_visibility"] = training["min_visibility"]
    grid = _get(result, ("config", "settings", "data", "grid"))
    if grid is not None:
        out["grid"] = grid
    for k in _DATASET_KEYS:
        if k in result.get("dataset", {}):
            out[f"dataset.{k}"] = result["dataset"][k]
    return out


def result_seed(result: dict) -> int:
    """The run's ``train.seed`` (0 for a result that does not record its config)."""
    return int((_get(result, ("config", "settings", "train")) or {}).get("seed", 0))


def _pick(results: list[dict], label: str, task: str, size) -> tuple[list[dict], str | None]:
    """The results of a row with ``task`` at ``size``, one per seed; or ``([], reason)``."""
    at_size = [r for r in results if tuple(int(v) for v in r["input_size"]) == tuple(size)]
    if not at_size:
        return [], f"no result at {size_label(size)}"
    with_task = [r for r in at_size if task in r["iou"]]
    if not with_task:
        return [], f"not trained or evaluated on {task}"
    seeds = Counter(result_seed(r) for r in with_task)
    if max(seeds.values()) > 1:
        paths = ", ".join(str(r.get("path", "?")) for r in with_task)
        raise ValueError(
            f"row {label!r} has {len(with_task)} results for {task} at {size_label(size)} but only "
            f"{len(seeds)} seed(s) ({paths}); give one result per row, task, input size and seed"
        )
    return sorted(with_task, key=result_seed), None


def _iou_of(entry: dict):
    """The IoU the result's threshold rule reports (IoU at 0.5 for a result without a rule)."""
    return entry["rule"]["iou"] if "rule" in entry else entry.get(HEADLINE)


def _task_iou(result: dict, task: str, visibility: int | None) -> tuple[float | None, str | None]:
    """A task's IoU (%) under the result's threshold rule, or ``(None, why not)``."""
    entries = result["iou"].get(task)
    if entries is None:
        return None, f"not trained or evaluated on {task}"
    entry = entries.get(entry_key(task, visibility or 1))
    if entry is None:
        return None, f"not evaluated with min_visibility={visibility}"
    v = _iou_of(entry)
    if v is None:
        return None, f"{task} has no positive and no predicted cells in the split (IoU undefined)"
    return 100.0 * v, None


def _cell_value(result: dict, col: Column) -> tuple[float | None, str | None]:
    if col.kind == "iou" and col.members:  # a mean over classes: undefined if any member is
        values = [_task_iou(result, t, col.visibility) for t in col.members]
        missing = next((why for v, why in values if v is None), None)
        return (None, missing) if missing else (statistics.fmean(v for v, _ in values), None)
    if col.kind == "iou":
        return _task_iou(result, col.task, col.visibility)
    if col.kind == "params":
        return result["params"] / 1e6, None
    field_name, what = {"latency": ("latency_ms", "latency"), "memory": ("peak_memory_mb", "peak memory")}[
        col.kind
    ]
    v = result.get(field_name)
    return (None, f"{what} not measured") if v is None else (float(v), None)


# ----------------------------------------------------------------------------- filling a table
def fill_rows(
    columns: list[Column], sources: list[RowSource], notes: Notes, allow_mixed: bool, table_name: str
) -> list[Row]:
    """One :class:`Row` per source, guarded (one protocol per column) and best-marked."""
    rows = [Row(label=s.label, cells={}) for s in sources]
    picked: dict[tuple[int, str], list[dict]] = {}
    for col in columns:
        for i, src in enumerate(sources):
            results, reason = _pick(src.results, src.label, col.task, col.size)
            if not results and src.note and not src.results:
                reason = src.note
            rows[i].cells[col.key] = cell = Cell(missing=reason)
            if results:
                picked[(i, col.key)] = results
                cell.value, cell.std, cell.n, cell.missing = _aggregate(results, col)
            if cell.missing:
                notes.empty(cell.missing, src.label)
    _guard_protocols(columns, sources, rows, picked, notes, allow_mixed, table_name)
    _mark_best(columns, rows)
    return rows


def _aggregate(results: list[dict], col: Column) -> tuple[float | None, float | None, int, str | None]:
    """``(mean, std, n, reason)`` of a cell over its seeds' results; seeds without a value are left out."""
    values, reasons = [], []
    for r in results:
        value, reason = _cell_value(r, col)
        if value is None:
            reasons.append(reason)
        else:
            values.append(value)
    if not values:
        return None, None, 0, reasons[0]
    mean, std = mean_std(values)
    return mean, std, len(values), None


def _guard_protocols(columns, sources, rows, picked, notes: Notes, allow_mixed: bool, table_name: str):
    for col in columns:
        members = [(i, r) for i in range(len(sources)) for r in picked.get((i, col.key), [])]
        if len(members) < 2:
            continue
        sigs = [_comparability(r) for _, r in members]
        blobs = [json.dumps(s, sort_keys=True, default=str) for s in sigs]
        counts = Counter(blobs)
        # The reference is the most common setting; ties go to the first row.
        reference = max(blobs, key=lambda b: (counts[b], -blobs.index(b)))
        ref_sig = sigs[blobs.index(reference)]
        for (i, _), sig, blob in zip(members, sigs, blobs, strict=True):
            if blob == reference:
                continue
            diffs = "; ".join(
                f"{k}={sig.get(k)!r} (column: {ref_sig.get(k)!r})"
                for k in sorted(set(sig) | set(ref_sig))
                if sig.get(k) != ref_sig.get(k)
            )
            if not allow_mixed:
                ref_label = sources[members[blobs.index(reference)][0]].label
                raise ProtocolMismatchError(
                    f"table {table_name!r} column {col.short or col.header!r}: {sources[i].label} and "
                    f"{ref_label} were measured under different protocols ({diffs}); re-run them under "
                    "one protocol, or allow mixed protocols to footnote the difference"
                )
            text = f"{sources[i].label}: measured under a different protocol: {diffs}"
            marks = rows[i].cells[col.key].marks
            marker = notes.mark(text)
            if marker not in marks:  # one mark per cell, however many of its seeds differ
                marks.append(marker)


def _mark_best(columns: list[Column], rows: list[Row]) -> None:
    for col in columns:
        # Footnoted cells were measured differently: they are shown but never ranked.
        cands = [
            r.cells[col.key]
            for r in rows
            if r.cells[col.key].value is not None and not r.cells[col.key].marks
        ]
        for cell, best in zip(cands, best_marks(cands, col), strict=True):
            cell.best = best


# ----------------------------------------------------------------------------- one rule, one budget
def budget_text(budget: dict) -> str:
    """``equal steps`` or ``equal time (M min on <machine>)``: a budget as a table header names it."""
    setting = str(budget.get("setting", "steps"))
    if setting == "steps":
        return "equal steps"
    return f"equal time ({setting.split('=', 1)[1].replace('min', ' min')} on {budget.get('machine', '?')})"


def _steps_text(steps: list) -> str:
    """`` (600)`` or `` (450-600 steps by row)`` (ablations stop some rows early); empty if unknown."""
    known = sorted({int(s) for s in steps if s is not None})
    if not known:
        return ""
    return f" ({known[0]})" if len(known) == 1 else f" ({known[0]}-{known[-1]} steps by row)"


def _one(sources: list[RowSource], what: str, key, table_name: str) -> str:
    """The value of ``key(result)`` that every result of the table shares; refuses a mix, naming rows."""
    seen: dict[str, str] = {}
    for src in sources:
        for r in src.results:
            seen.setdefault(key(r), src.label)
    if len(seen) > 1:
        listed = "; ".join(f"{label}: {value}" for value, label in seen.items())
        raise MixedSettingsError(
            f"table {table_name!r} mixes results of different {what} ({listed}); compare results of one "
            f"{what.rstrip('s')} per table (re-run the others under it)"
        )
    return next(iter(seen), "")


def table_settings(sources: list[RowSource], table_name: str) -> tuple[str, str]:
    """``(threshold rule, budget text)`` shared by every result of a table.

    Raises :class:`MixedSettingsError` (one line) where results of different threshold rules, or
    of different budgets (equal steps, or equal time of another length or machine), would share it.
    """
    rule = _one(sources, "threshold rules", threshold_rule_of, table_name) or "fixed"
    budgets = [result_budget(r) for s in sources for r in s.results]
    text = _one(sources, "budgets", lambda r: budget_text(result_budget(r)), table_name) or "equal steps"
    if text == "equal steps":
        text += _steps_text([b.get("steps") for b in budgets])
    return rule, text


def settings_title(rule: str, budget: str) -> str:
    """The part of a table's title that names its threshold rule and budget."""
    return f"threshold: {THRESHOLD_RULE_TEXT[rule]}; budget: {budget}"
