"""The committed ``docs/results`` tables re-render byte for byte through ``run_compare``.

The result JSON files behind them were measured on another machine and are not committed. Each
is rebuilt here from what the committed files hold: ``compare.json`` names the runs (label,
transform, variant, input size, tasks, seed, budget, result file) and ``tables.csv`` holds every
measured cell (``value`` and ``std`` keep six decimals, enough for every display format; a cell
of n seeds is rebuilt as n values of that mean and sample std), the titles name the dataset and
the notes the transforms' run and table notes. ``run_compare`` then runs for real, with only
its grid step (training and evaluation) replaced by the rebuilt results, and every table format
must equal the committed file.

Tables committed before the threshold rule, the budget and the best-marking rule were printed
(no ``BEST_RULE`` line) are compared with those three left out of the fresh rendering, until
they are regenerated (``bevkit compare --results-dir docs/results/runs --out docs/results``).
"""

import csv
import io
import json
import math
import re
from pathlib import Path

import pytest

from bevkit.compare import runner
from bevkit.compare.grid import RunSpec
from bevkit.data.protocol import Protocol
from bevkit.eval.results import RESULT_SCHEMA, validate_result
from bevkit.eval.tables.model import BEST_RULE

DOCS = Path(__file__).resolve().parents[2] / "docs" / "results"
FOLDERS = [
    DOCS,
    DOCS / "best-val",
    DOCS / "splat2bev-without-reconstruction",
    DOCS / "ablation-splat2bev",
    DOCS / "ablation-splat2bev" / "best-val",
]
FORMATS = ("txt", "md", "csv", "tex")
# What tables printed before the threshold rule, the budget and the best-marking rule were.
_OLD_LEGEND = (
    "* / bold = best measured value per column (highest IoU; fewest parameters, lowest latency and "
    "memory; none where every row shows the same value)"
)
_NEW_CSV_COLUMNS = ("std", "n", "threshold_rule", "budget")


def _as_before_the_rules(text: str, ext: str) -> str:
    """A fresh rendering without what older committed tables lack: the settings in the titles,
    the best-marking rule (the older legend instead) and the CSV's newer columns."""
    if ext == "csv":
        rows = list(csv.DictReader(io.StringIO(text)))
        out = io.StringIO()
        names = [c for c in rows[0] if c not in _NEW_CSV_COLUMNS]
        writer = csv.DictWriter(out, names, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        return out.getvalue()
    text = re.sub(r"; threshold: [^;]*; budget: [^;]*(?=; measured on)", "", text)
    return text.replace(BEST_RULE, _OLD_LEGEND)


def _cells_by_row(folder: Path) -> dict[str, list[dict]]:
    rows: dict[str, list[dict]] = {}
    with open(folder / "tables.csv", newline="") as fh:
        for cell in csv.DictReader(fh):
            if cell["block"] == "measured":
                rows.setdefault(cell["row"], []).append(cell)
    return rows


def _transform_notes(folder: Path, label: str) -> dict[str, str]:
    notes: dict[str, str] = {}
    for line in (folder / "tables.md").read_text().splitlines():
        if line.startswith(f"- {label}: "):
            key, value = line[len(f"- {label}: ") :].split(": ", 1)
            if key != "time budget":  # printed from the result's budget, not a transform note
                notes.setdefault(key, value)
    return notes


def _dataset(folder: Path) -> dict:
    title = (folder / "tables.md").read_text().splitlines()[0]
    version, split, n = re.search(r"measured on (\S+) (\S+) \((\d+) samples\)$", title).groups()
    return {"version": version, "split": split, "num_samples": int(n), "samples_hash": "committed"}


def _seed_value(cell: dict, index: int, n: int) -> float | None:
    """Value ``index`` of ``n`` whose mean and sample std are the cell's (``n`` = 1: the value)."""
    if not cell["value"]:
        return None
    mean, std = float(cell["value"]), float(cell.get("std") or 0.0)
    if n < 2:
        return mean
    centred = [i - (n - 1) / 2 for i in range(n)]
    scale = math.sqrt(sum(c * c for c in centred) / (n - 1))
    if mean - std * centred[-1] / scale >= -1e-6:
        return mean + std * centred[index] / scale
    # Evenly spread seeds would go below 0: an IoU with seeds at 0 and one above (0, 0, x has
    # std = mean * sqrt(3)) is rebuilt as n - 1 equal low values and one high, the same mean and std.
    low = std / math.sqrt(n)
    return mean + (low * (n - 1) if index == n - 1 else -low)


def _result(run: dict, cells: list[dict], folder: Path, seeds: list[int], rule: str) -> dict:
    iou: dict = {task: {} for task in run["tasks"]}
    costs = {}
    size = "x".join(str(v) for v in run["input_size"])
    seed = run.get("seed", 0)
    for cell in (c for c in cells if c["input_size"] == size):
        value = _seed_value(cell, seeds.index(seed), int(cell.get("n") or 1))
        if cell["kind"] == "iou":
            # Six-decimal rounding can put a rebuilt seed of a near-zero cell a hair below 0.
            fraction = None if value is None else min(max(value / 100.0, 0.0), 1.0)
            entry = {"iou@0.5": fraction, "iou@0.4": fraction, "iou_best": fraction, "best_threshold": 0.5}
            entry["rule"] = {"threshold": 0.5, "iou": fraction}
            iou[cell["task"]][f"min_vis={cell['min_visibility']}"] = entry
        else:
            costs[cell["kind"]] = value
    protocol = Protocol(input_size=tuple(run["input_size"]))
    return validate_result(
        {
            "schema": RESULT_SCHEMA,
            "transform": run["transform"],
            "tasks": list(run["tasks"]),
            "iou": iou,
            "input_size": list(run["input_size"]),
            "params": round(costs["params"] * 1e6),
            "latency_ms": costs["latency"],
            "peak_memory_mb": costs["memory"],
            "device": "cpu",
            "protocol": {"settings": protocol.as_dict(), "key": protocol.key()},
            "config": {"settings": {"train": _train_settings(run, seed)}, "fingerprint": "committed"},
            "threshold_rule": {"name": rule},
            "budget": run.get("budget") or {},
            "code_version": "committed",
            "dataset": _dataset(folder),
            "machine": {},
            "created": "committed",
            "transform_notes": _transform_notes(folder, run["label"]),
            "path": str(run["result"]),
        }
    )


def _train_settings(run: dict, seed: int) -> dict:
    """The train settings a table's notes read: the seed, and a time budget's steps per epoch."""
    train = {"seed": seed}
    steps = (run.get("budget") or {}).get("steps_per_epoch")
    if steps is not None:
        train["max_steps_per_epoch"] = steps
    return train


def _grid_runs(folder: Path, manifest: dict) -> list:
    cells = _cells_by_row(folder)
    rule = manifest["command"].get("threshold_rule", "fixed")
    seeds = sorted({run.get("seed", 0) for run in manifest["runs"]})
    out = []
    for run in manifest["runs"]:
        spec = RunSpec(
            transform=run["transform"],
            input_size=tuple(run["input_size"]),
            tasks=tuple(run["tasks"]),
            overrides=(),
            label=run["label"],
            variant=run["variant"],
            seed=run.get("seed", 0),
        )
        result = _result(run, cells[run["label"]], folder, seeds, rule)
        out.append(runner.GridRun(spec, result, Path(run["result"]), run["action"], run["seconds"]))
    return out


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_committed_tables_re_render_byte_identically(folder, tmp_path, monkeypatch):
    manifest = json.loads((folder / "compare.json").read_text())
    grid_runs = _grid_runs(folder, manifest)
    monkeypatch.setattr(runner, "run_grid", lambda specs, **kw: grid_runs)
    command = manifest["command"]
    before_the_rules = BEST_RULE not in (folder / "tables.txt").read_text()
    runner.run_compare(
        tasks=",".join(command["tasks"]),
        transforms=command["transforms"],
        sizes=command["sizes"],
        preset=command["preset"],
        ablation=command["ablation"],
        per_task=command["per_task"],
        reported=command["reported"],
        allow_mixed_protocols=command["allow_mixed_protocols"],
        seeds=command.get("seeds", 1),
        budget=command.get("budget", "steps"),
        threshold_rule=command.get("threshold_rule", "fixed"),
        out_dir=tmp_path,
        pictures=False,
        progress=False,
        log=lambda m: None,
    )
    for ext in FORMATS:
        name = f"tables.{ext}"
        fresh = (tmp_path / name).read_text()
        if before_the_rules:
            fresh = _as_before_the_rules(fresh, ext)
        assert fresh == (folder / name).read_text(), name


def test_compare_would_retrain_the_splat2bev_results_from_before_its_generator_fix():
    """The committed Splat2BEV results of the main tables came from the generator that ignored
    its scale rule, those of ``footprint-fixed`` from the fixed one; ``results_stale_before``
    separates them, so a later compare retrains the first and reuses the second."""
    from bevkit.transforms.splat2bev import Splat2BEVTransform

    before, _ = Splat2BEVTransform.results_stale_before

    def created(folder: Path) -> list[str]:
        manifest = json.loads((folder / "compare.json").read_text())
        runs = [r for r in manifest["runs"] if r["transform"] == "splat2bev"]
        return [json.loads((folder / r["result"]).read_text())["created"] for r in runs]

    old, fixed = created(DOCS), created(DOCS / "footprint-fixed")
    assert len(old) == len(fixed) == 3
    assert all(c < before for c in old) and all(c >= before for c in fixed)
