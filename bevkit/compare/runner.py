"""``bevkit compare``: run the grid, reusing results of the same protocol and config, then render.

For each :class:`~bevkit.compare.grid.RunSpec` the runner looks up the result file its
config and threshold rule name (:func:`bevkit.eval.results.result_path`). If it exists, the
result is reused; a result of the same run under the ``fixed`` rule gives the ``best-val`` one
from its counts; otherwise the run is trained (resuming a partial run in its run folder) and its
checkpoint evaluated. The tables and pictures are then built from the result files alone, and
``compare.json`` names every result file relative to the output folder.

Data and configs are built through :mod:`bevkit.config`; the trainer is imported only to train
a run that has no result yet.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from bevkit.config import (
    PON_TASK,
    SETTINGS,
    build_config,
    build_dataset,
    config_to_dict,
    resolve_data_root,
)
from bevkit.data.pon import TABLE_CLASSES
from bevkit.eval.checkpoint import read_checkpoint
from bevkit.eval.reported import load_reported
from bevkit.eval.results import (
    ResultError,
    apply_threshold_rule,
    check_threshold_rule,
    class_task,
    load_result,
    result_budget,
    result_path,
    run_key,
    write_result,
)
from bevkit.eval.tables import (
    AblationRow,
    RowSource,
    build_ablation_tables,
    build_pon_table,
    build_task_table,
    render_all,
    render_terminal,
)
from bevkit.eval.tables.model import MixedSettingsError
from bevkit.io import write_json_atomic, write_text_atomic

from .budget import check_budget_options, parse_budget, time_budget_specs
from .grid import (
    PAPER_SIZES,
    CompareError,
    RunSpec,
    ablation_grid,
    build_grid,
    check_distinct_rows,
    check_grid_tasks,
    parse_names,
    parse_sizes,
)

__all__ = ["CompareResult", "GridRun", "build_compare_tables", "render_outputs", "run_compare", "run_grid"]

logger = logging.getLogger(__name__)


@dataclass
class GridRun:
    """One grid cell after the run: its spec, its result and what was done to get it."""

    spec: RunSpec
    result: dict | None
    result_path: Path | None
    action: str  # "reused", "derived" (another rule's result), "evaluated", "trained", "failed", "skipped"
    seconds: float = 0.0
    error: str | None = None
    table_notes: dict[str, str] = field(default_factory=dict)  # the transform's notes on this data


@dataclass
class CompareResult:
    """What :func:`run_compare` returns. ``terminal`` is the text for the CLI to print."""

    runs: list[GridRun]
    tables: list
    terminal: str
    files: dict[str, Path] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def results(self) -> list[dict]:
        return [r.result for r in self.runs if r.result is not None]


@dataclass
class _Grid:
    """What every spec of one :func:`run_grid` call shares."""

    results_dir: Path
    retrain: bool
    say: object  # callable(str)
    eval_kwargs: dict
    threshold_rule: str = "fixed"
    done: dict[Path, GridRun] = field(default_factory=dict)


# ----------------------------------------------------------------------------- one run
def _spec_config(spec: RunSpec, runs_dir: Path):
    d = config_to_dict(build_config(list(spec.overrides)))
    h, w = spec.input_size
    run_dir = runs_dir / f"{spec.transform}-{h}x{w}-{run_key(d, 'train')}"
    return build_config([*spec.overrides, f"train.out_dir={run_dir}", "train.progress=false"]), run_dir


def _checkpoint_file(run_dir: Path, which: str) -> Path:
    ckpts = run_dir / "checkpoints"
    return ckpts / "last.pt" if which == "final" else ckpts / f"stage-{which}.pt"


def _read(path: Path) -> dict | None:
    try:
        return read_checkpoint(path) if path.is_file() else None
    except ValueError:
        return None


def _step(run_dir: Path) -> int | None:
    ckpt = _read(run_dir / "checkpoints" / "last.pt")
    return None if ckpt is None else int(ckpt["step"])


def _finished(path: Path, which: str) -> bool:
    ckpt = _read(path)
    return ckpt is not None and bool(ckpt["finished_stage"]) and (which == "final" or ckpt["stage"] == which)


def _first_val_sample(cfg, spec: RunSpec) -> dict:
    """The first validation sample of ``cfg``'s data; checks it has targets for every task of ``spec``."""
    root, version = resolve_data_root(cfg, progress=True)
    dataset = build_dataset(cfg, cfg.data.val_split, train=False, root=root, version=version)
    if len(dataset) == 0:
        raise CompareError(f"validation split {cfg.data.val_split!r} of {root} has no samples")
    sample = dataset[0]
    if cfg.setting == "pon":  # PON's targets are its 14 classes, always present
        return sample
    have = set(sample["targets"])
    lacking = [t for t in spec.tasks if t not in have]
    if lacking:
        raise CompareError(
            f"the dataset at {root} has no targets for task(s) {lacking}; choose --tasks among {sorted(have)}"
        )
    return sample


def _table_notes(spec: RunSpec, cfg, sample: dict) -> dict[str, str]:
    """The transform's notes for the tables on this data (:meth:`ViewTransform.table_notes`)."""
    from bevkit.geometry import Cameras
    from bevkit.transforms.registry import get_transform_class

    # The image as the transform sees it (PON's samples are padded below the input size).
    cameras = Cameras(sample["intrinsics"], sample["cam_to_ego"], image_hw=tuple(sample["images"].shape[-2:]))
    notes = get_transform_class(spec.transform).table_notes(cfg.transform, cameras, cfg.data.grid)
    return {str(k): str(v) for k, v in notes.items()}


def _preflight(specs: list[RunSpec], runs_dir: Path) -> tuple[list, list[dict[str, str]]]:
    """Build every config and check the data has targets for every task, before training anything.

    Returns the ``(config, run folder)`` of every spec and its transform's table notes.
    """
    configs = [_spec_config(s, runs_dir) for s in specs]
    samples: dict[tuple, dict] = {}
    notes = []
    for (cfg, _), spec in zip(configs, specs, strict=True):
        key = (cfg.data.root, cfg.data.version, cfg.data.val_split, spec.tasks, spec.input_size)
        if key not in samples:
            samples[key] = _first_val_sample(cfg, spec)
        notes.append(_table_notes(spec, cfg, samples[key]))
    return configs, notes


def _load(path: Path) -> dict:
    try:
        return load_result(path)
    except ResultError as e:
        raise CompareError(f"{e}; delete it or pass --retrain") from None


def _stale_reason(path: Path, config: dict, spec: RunSpec, grid: _Grid) -> str | None:
    """Why the run's stored result (under the grid's rule, or the fixed rule it would be derived
    from) must not be reused: it predates a fix the transform declares
    (``ViewTransform.results_stale_before``). None when there is none, or nothing stale."""
    from bevkit.transforms.registry import get_transform_class

    stale = get_transform_class(spec.transform).results_stale_before
    if stale is None or grid.retrain:
        return None
    before, why = stale
    for candidate in {path, result_path(grid.results_dir, config, spec.checkpoint, "fixed")}:
        if candidate.is_file() and str(_load(candidate).get("created", "")) < before:
            return f"{spec.transform}'s results before {before} are stale ({why})"
    return None


def _derive(path: Path, config: dict, spec: RunSpec, grid: _Grid) -> dict | None:
    """The result under the grid's threshold rule from the same run's ``fixed`` result, if there is one.

    Every result keeps the counts of every threshold, so another rule needs no new evaluation.
    """
    fixed = result_path(grid.results_dir, config, spec.checkpoint, "fixed")
    if grid.threshold_rule == "fixed" or not fixed.is_file():
        return None
    result = apply_threshold_rule(_load(fixed), grid.threshold_rule)
    result.pop("path", None)
    write_result(result, path)
    result["path"] = str(path)
    return result


def _skip_reason(spec: RunSpec, done: list[GridRun]) -> str | None:
    """Why an ablation row would equal the full run (its switch has nothing to switch off), or None."""
    if spec.requires is None:
        return None
    note_key, prefix, hint = spec.requires
    full = next((r for r in done if r.spec.variant == "full" and r.spec.seed == spec.seed and r.result), None)
    if full is None:  # no full run to look at: run the row
        return None
    note = str((full.result.get("transform_notes") or {}).get(note_key, ""))
    if note.startswith(prefix):
        return None
    state = note.split(":", 1)[0] or "not recorded"
    return f"not run: it would equal {full.spec.label}, whose {note_key} is {state}; {hint}"


def _train(spec: RunSpec, run_dir: Path, retrain: bool, name: str, say) -> dict:
    """Train (or resume) ``spec``'s run; its steps, this process's minutes and the machine's
    reference benchmark before and after them (a run's minutes mean little without its speed)."""
    from bevkit.eval.cost import reference_text
    from bevkit.train.trainer import Trainer  # compare trains only a run that has no result

    # A finished run resumes to a no-op, a partial one resumes where it stopped.
    overrides = [*spec.overrides, f"train.out_dir={run_dir}", "train.progress=false"]
    cfg = build_config(overrides + (["train.resume=never"] if retrain else []))
    say(f"bevkit compare: {name}: training in {run_dir}")
    trained = Trainer(cfg, log=say).fit()
    before, after = trained.session["reference_before"], trained.session["reference_after"]
    minutes = trained.seconds / 60.0
    say(
        f"bevkit compare: {name}: {trained.steps} steps, {minutes:.1f} min in this process; machine "
        f"speed before and after: {reference_text(before)}, {reference_text(after)}"
    )
    return {
        "steps": int(trained.steps),
        "minutes": round(minutes, 2),
        "reference_before": before,
        "reference_after": after,
    }


def _run_one(spec: RunSpec, cfg, run_dir: Path, name: str, grid: _Grid) -> GridRun:
    from bevkit.eval.evaluate import evaluate_checkpoint

    say = grid.say
    config = config_to_dict(cfg)
    path = result_path(grid.results_dir, config, spec.checkpoint, grid.threshold_rule)
    earlier = grid.done.get(path)
    if earlier is not None and earlier.result is not None:  # the same run and checkpoint twice (3 m = full)
        return GridRun(spec, earlier.result, path, "reused")
    stale = _stale_reason(path, config, spec, grid)
    if stale:
        say(f"bevkit compare: {name}: not reusing {path}: {stale}; training again")
    retrain = grid.retrain or stale is not None
    if path.is_file() and not retrain:
        say(f"bevkit compare: {name}: reusing {path}")
        return GridRun(spec, _load(path), path, "reused")
    derived = None if retrain else _derive(path, config, spec, grid)
    if derived is not None:
        say(f"bevkit compare: {name}: {grid.threshold_rule} from the fixed-rule result of the run, {path}")
        return GridRun(spec, derived, path, "derived")
    ckpt = _checkpoint_file(run_dir, spec.checkpoint)
    action, budget = "evaluated", spec.budget
    if retrain or spec.checkpoint == "final" or not _finished(ckpt, spec.checkpoint):
        before = _step(run_dir)
        training = _train(spec, run_dir, retrain, name, say)
        if retrain or training["steps"] != before:
            action, budget = "trained", {**(spec.budget or {}), "training": training}
    if not _finished(ckpt, spec.checkpoint):
        raise CompareError(
            f"run {run_dir} ended without a finished {spec.checkpoint!r} checkpoint at {ckpt}; "
            f"does {spec.transform} have that stage?"
        )
    say(f"bevkit compare: {name}: evaluating {ckpt}")
    ev = evaluate_checkpoint(
        ckpt,
        results_dir=grid.results_dir,
        threshold_rule=grid.threshold_rule,
        budget=budget,
        progress=False,
        log=say,
        **grid.eval_kwargs,
    )
    if ev.path != path:  # the checkpoint is not what the spec expected (e.g. another stage list)
        say(f"bevkit compare: {name}: result written to {ev.path} (expected {path})")
    return GridRun(spec, ev.result, ev.path, action)


def run_grid(
    specs: list[RunSpec],
    *,
    results_dir="results",
    runs_dir="runs/compare",
    retrain: bool = False,
    warmup: int = 3,
    runs: int = 10,
    measure_memory: bool = True,
    preview_samples: int = 3,
    budget="steps",
    threshold_rule: str = "fixed",
    retime: bool = False,
    progress: bool = True,
    keep_going: bool = False,
    log=None,
) -> list[GridRun]:
    """Reuse, evaluate or train every spec, with one progress bar over the grid.

    ``budget`` (``"steps"`` or ``"time=<minutes>"``, see :mod:`bevkit.compare.budget`) sets the
    runs' lengths after the data is checked; ``threshold_rule`` (``"fixed"`` or ``"best-val"``) is
    the rule the results are evaluated (or derived) under; ``retime`` times a time budget's
    warm-ups again instead of reusing the kept ones. With ``keep_going`` a spec whose
    training or evaluation raises is recorded as ``"failed"`` (its table cells say why) and the
    grid goes on; otherwise the error propagates. An ablation row whose switch would change
    nothing (w/o DINO of a full run without a teacher) is ``"skipped"``, its cells say why.
    ``log`` receives one-line notices (default: this module's logger).
    """
    from tqdm.auto import tqdm

    eval_kwargs = dict(
        warmup=warmup, runs=runs, measure_memory=measure_memory, preview_samples=preview_samples
    )
    grid = _Grid(
        Path(results_dir), retrain, log or logger.info, eval_kwargs, check_threshold_rule(threshold_rule)
    )
    configs, notes = _preflight(specs, Path(runs_dir))
    budget = parse_budget(budget)
    if budget.is_time:  # the steps that fill the minutes, timed on this machine
        specs = time_budget_specs(specs, budget, results_dir, runs_dir, grid.say, retime=retime)
        configs = [_spec_config(s, Path(runs_dir)) for s in specs]
    out: list[GridRun] = []
    bar = tqdm(
        total=len(specs),
        desc="compare",
        unit="run",
        file=sys.stderr,
        dynamic_ncols=True,
        disable=not progress,
    )
    with bar:
        for spec, (cfg, run_dir), table_notes in zip(specs, configs, notes, strict=True):
            t0 = time.time()
            h, w = spec.input_size
            name = f"{spec.label} {h}x{w}" + (f" [{','.join(spec.tasks)}]" if len(spec.tasks) == 1 else "")
            name += f" seed {spec.seed}" if spec.seed else ""
            bar.set_postfix_str(name)
            skip = _skip_reason(spec, out)
            try:
                if skip:
                    grid.say(f"bevkit compare: {name}: {skip}")
                    run = GridRun(spec, None, None, "skipped", error=skip)
                else:
                    run = _run_one(spec, cfg, run_dir, name, grid)
            except Exception as e:  # noqa: BLE001 - with keep_going one broken transform spares the rest
                if not keep_going:
                    raise
                error = f"{type(e).__name__}: {e}".splitlines()[0][:300]
                grid.say(f"bevkit compare: {name}: FAILED ({error}); continuing (keep_going)")
                run = GridRun(spec, None, None, "failed", error=error)
            run.seconds = time.time() - t0
            run.table_notes = table_notes
            if run.result is not None:
                grid.done.setdefault(run.result_path, run)
            out.append(run)
            bar.update(1)
    return out


# ----------------------------------------------------------------------------- tables and files
def _preview_rows(runs: list[GridRun], size) -> list[tuple[str, dict]]:
    from bevkit.eval.plots import load_preview

    rows, seen = [], set()
    for r in runs:
        if r.result is None or tuple(r.spec.input_size) != tuple(size) or not r.result.get("preview"):
            continue
        p = r.result_path.parent / r.result["preview"]
        if r.spec.label not in seen and p.is_file():
            rows.append((r.spec.label, load_preview(p)))
            seen.add(r.spec.label)
    return rows


def _write_pictures(
    files: dict, out_dir: Path, runs: list[GridRun], tasks, size, max_samples: int, log
) -> None:
    from bevkit.eval.plots import (
        plot_class_predictions,
        plot_iou_bars,
        plot_iou_vs_latency,
        plot_predictions,
        plot_reliability,
    )

    # Every seed's result per row label, in the grid's order: the charts draw mean ± std as the tables do.
    by_label: dict[str, list[dict]] = {}
    for r in runs:
        if r.result is not None and tuple(r.spec.input_size) == tuple(size):
            by_label.setdefault(r.spec.label, []).append(r.result)
    rows = list(by_label.items())
    if rows and list(tasks) == [PON_TASK]:
        title = f"IoU per class in PON's setting at {size[0]}x{size[1]}"
        classes = [class_task(c) for c in TABLE_CLASSES]
        files["iou_bars.png"] = plot_iou_bars(rows, classes, out_dir / "iou_bars.png", title=title)
    elif rows and len({len(r.spec.tasks) for r in runs}) == 1 and len(runs[0].spec.tasks) == len(tasks):
        title = f"IoU per task at {size[0]}x{size[1]}"
        files["iou_bars.png"] = plot_iou_bars(rows, tasks, out_dir / "iou_bars.png", title=title)
        files["iou_vs_latency.png"] = plot_iou_vs_latency(rows, tasks, out_dir / "iou_vs_latency.png")
        if any(r.get("calibration") for _, results in rows for r in results):  # none before 2026-12-24
            files["reliability.png"] = plot_reliability(rows, tasks, out_dir / "reliability.png")
    previews = _preview_rows(runs, size)
    plot = plot_class_predictions if list(tasks) == [PON_TASK] else plot_predictions
    if previews:
        try:
            files["predictions.png"] = plot(previews, out_dir / "predictions.png", max_samples=max_samples)
        except ValueError as e:  # e.g. rows evaluated on different samples
            (log or logger.warning)(f"bevkit compare: no prediction picture: {e}")


def render_outputs(
    tables: list,
    out_dir: str | Path,
    *,
    runs: list[GridRun] | None = None,
    tasks=(),
    size=(224, 480),
    pictures: bool = True,
    max_samples: int = 3,
    manifest: dict | None = None,
    log=None,
) -> dict[str, Path]:
    """Write ``tables.{txt,md,csv,tex}`` and the pictures to ``out_dir``; returns ``{name: path}``."""
    out_dir = Path(out_dir)
    files = {
        f"tables.{ext}": write_text_atomic(out_dir / f"tables.{ext}", text)
        for ext, text in render_all(tables).items()
    }
    if pictures and runs:
        _write_pictures(files, out_dir, runs, tasks, size, max_samples, log)
    if manifest is not None:
        files["compare.json"] = write_json_atomic(out_dir / "compare.json", manifest)
    return files


def _label_notes(runs: list[GridRun]) -> dict[str, str]:
    """The table notes of one row's runs; a note that differs between input sizes names its size."""
    by_key: dict[str, dict[tuple, str]] = {}
    for r in runs:
        for key, value in r.table_notes.items():
            by_key.setdefault(key, {}).setdefault(tuple(r.spec.input_size), value)
    out = {}
    for key, by_size in by_key.items():
        if len(set(by_size.values())) == 1:
            out[key] = next(iter(by_size.values()))
        else:
            out.update({f"{key} at {h}x{w}": v for (h, w), v in by_size.items()})
    return out


def _failed_notes(grid_runs: list[GridRun]) -> dict[str, str]:
    """Why a row has no result: its run failed, or it was skipped (and why)."""
    return {
        r.spec.label: r.error if r.action == "skipped" else f"run failed: {r.error}"
        for r in grid_runs
        if r.result is None
    }


def _row_sources(grid_runs: list[GridRun], extra: list[dict], failed: dict) -> list[RowSource]:
    """One row per grid label (all its sizes and seeds), then one per included result (labelled by
    its transform, or its file)."""
    by_label: dict[str, list[GridRun]] = {}
    for r in grid_runs:
        by_label.setdefault(r.spec.label, []).append(r)
    sources = {
        label: RowSource(
            label, [r.result for r in runs if r.result is not None], failed.get(label), _label_notes(runs)
        )
        for label, runs in by_label.items()
    }
    for r in extra:
        label = (
            r["transform"] if r["transform"] not in sources else f"{r['transform']} ({Path(r['path']).name})"
        )
        sources.setdefault(label, RowSource(label, [])).results.append(r)
    return list(sources.values())


def build_compare_tables(
    grid_runs: list[GridRun],
    extra: list[dict],
    tasks: list[str],
    sizes: list[tuple[int, int]],
    *,
    ablation: str | None = None,
    reported: bool = False,
    allow_mixed_protocols: bool = False,
) -> list:
    """The tables of a compare: the ablation tables, or one paper table per task.

    A task table keeps the paper's input sizes (vehicle at 224x480 and 448x800, the others at
    224x480) next to the ones run, and says how to fill the columns left empty.
    """
    try:
        return _compare_tables(grid_runs, extra, tasks, sizes, ablation, reported, allow_mixed_protocols)
    except MixedSettingsError as e:  # results of different budgets or threshold rules in one table
        raise CompareError(str(e)) from None


def _compare_tables(grid_runs, extra, tasks, sizes, ablation, reported, allow_mixed_protocols) -> list:
    failed = _failed_notes(grid_runs)
    guard = dict(reported=reported, allow_mixed_protocols=allow_mixed_protocols)
    if ablation:
        by_variant: dict[str, list[GridRun]] = {}
        for r in grid_runs:
            by_variant.setdefault(r.spec.variant, []).append(r)
        rows = [
            AblationRow(
                variant,
                [r.result for r in runs if r.result is not None],
                note=failed.get(runs[0].spec.label),
                table_notes=_label_notes(runs),
            )
            for variant, runs in by_variant.items()
        ]
        return build_ablation_tables(rows, tasks=tasks, size=sizes[0], **guard)
    row_sources = _row_sources(grid_runs, extra, failed)
    reported_rows = load_reported() if reported else None
    if tasks == [PON_TASK]:
        return [build_pon_table(row_sources, sizes[0], **guard, reported_rows=reported_rows)]
    tables = []
    for task in tasks:
        paper = PAPER_SIZES if task == "vehicle" else PAPER_SIZES[:1]
        task_sizes = list(sizes) + [s for s in paper if s not in sizes]
        hint = None
        if len(task_sizes) > len(sizes):
            wanted = ",".join(f"{h}x{w}" for h, w in task_sizes)
            hint = (
                f"to fill the empty columns, add the input size(s): bevkit compare --sizes {wanted} "
                "(one more run per transform and size)"
            )
        kw = dict(missing_hint=hint, cost_size=sizes[0], reported_rows=reported_rows)
        tables.append(build_task_table(task, row_sources, task_sizes, **guard, **kw))
    return tables


def _relative(path, out_dir: Path) -> str | None:
    """``path`` relative to the output folder (``runs/x.json`` for ``--results-dir docs/results/runs
    --out docs/results``), so that a committed ``compare.json`` names files of the repository."""
    return None if path is None else Path(os.path.relpath(Path(path).resolve(), out_dir.resolve())).as_posix()


def _manifest(
    command: dict, grid_runs: list[GridRun], extra: list[dict], seconds: float, out_dir: Path
) -> dict:
    runs = [
        {
            "label": r.spec.label,
            "transform": r.spec.transform,
            "variant": r.spec.variant,
            "input_size": list(r.spec.input_size),
            "tasks": list(r.spec.tasks),
            "seed": r.spec.seed,
            "action": r.action,
            "seconds": round(r.seconds, 1),
            "result": _relative(r.result_path, out_dir),
            "run_key": (r.result or {}).get("config", {}).get("run_key"),
            "budget": result_budget(r.result) if r.result else None,
            "error": r.error,
        }
        for r in grid_runs
    ]
    included = [_relative(r.get("path"), out_dir) for r in extra]
    return {
        "command": command,
        "paths": "relative to this file's folder",
        "runs": runs,
        "included": included,
        "wall_seconds": round(seconds, 1),
    }


# ----------------------------------------------------------------------------- compare
def _compare_specs(
    tasks, transforms, sizes, ablation: str | None, per_task: bool, shared: dict
) -> list[RunSpec]:
    """The runs of a compare: the ablations of ``ablation``, else the grid of transforms x sizes x seeds.

    No transforms (and no ablation) means no runs: only the included results are compared.
    """
    label = shared.pop("label", None)
    if ablation:
        if label is not None:
            raise CompareError("--label names the rows of a comparison; an ablation's rows are its variants")
        specs = ablation_grid(ablation, tasks, sizes[0], **shared)
        check_distinct_rows(specs)
        return specs
    if not parse_names(transforms):
        return []
    return build_grid(tasks, transforms, sizes, per_task=per_task, label=label, **shared)


def _setting_defaults(setting: str, tasks, sizes, preset: str, ablation, overrides) -> tuple:
    """``(tasks, sizes, overrides)`` of a compare in ``setting``: PON's task, input size and override."""
    if setting not in SETTINGS:
        raise CompareError(f"unknown setting {setting!r}; choose one of {', '.join(SETTINGS)}")
    if any(str(o).split("=", 1)[0].strip().lstrip("+") == "setting" for o in overrides):
        raise CompareError("compare sets setting= itself for every run; give --setting instead")
    if setting == "surround":
        return tasks or "vehicle,pedestrian,lane", sizes or ((224, 480),), tuple(overrides)
    if ablation:
        raise CompareError("--ablation runs in the surround setting; drop --setting pon or --ablation")
    if tasks not in (None, PON_TASK, [PON_TASK]):
        raise CompareError(f"--setting pon trains PON's 14 classes as one task; drop --tasks {tasks}")
    size = (600, 800) if preset == "paper" else (240, 320)
    return PON_TASK, sizes or (size,), ("setting=pon", *overrides)


def run_compare(
    tasks=None,
    transforms=("lss", "simplebev", "splat2bev"),
    *,
    sizes=None,
    setting: str = "surround",
    preset: str = "cpu",
    epochs: int | None = None,
    max_steps_per_epoch: int | None = None,
    overrides=(),
    seeds: int = 1,
    budget="steps",
    threshold_rule: str = "fixed",
    label: str | None = None,
    ablation: str | None = None,
    per_task: bool = False,
    include=(),
    results_dir="results",
    runs_dir="runs/compare",
    out_dir=None,
    reported: bool = False,
    allow_mixed_protocols: bool = False,
    retrain: bool = False,
    retime: bool = False,
    warmup: int = 3,
    runs: int = 10,
    measure_memory: bool = True,
    preview_samples: int = 3,
    pictures: bool = True,
    progress: bool = True,
    keep_going: bool = False,
    log=None,
) -> CompareResult:
    """Train-or-reuse every transform on one budget, evaluate, and render the paper's tables.

    Args:
        tasks, transforms, sizes: the grid (``"vehicle,ped,lane"``, registry names with plugins,
            input sizes); the vehicle table always shows the paper's 224x480 and 448x800 columns,
            "-" (with the reason) where a size was not run. ``transforms`` is ignored with ``ablation``.
            None: the setting's tasks (vehicle, pedestrian, lane; PON's classes) and size (224x480;
            240x320 in PON's setting at the CPU preset, its 600x800 at the paper's).
        setting: ``"surround"`` (the paper's first tables) or ``"pon"`` (its multi-class table in
            PON's monocular setting: ``setting=pon`` on every run, one table of class columns).
        preset, epochs, max_steps_per_epoch, overrides: the shared setup and ``KEY=VALUE`` items.
        seeds: runs per row (``train.seed=0 .. seeds-1``); cells show ``mean ± std`` (sample std).
        budget: ``"steps"`` (equal optimisation steps) or ``"time=<minutes>"`` (equal training time
            on this machine, see :mod:`bevkit.compare.budget`); results of two budgets never share a table.
        threshold_rule: ``"fixed"`` (IoU at 0.5) or ``"best-val"`` (the best of 0.4, 0.45, 0.5 on val);
            results of two rules never share a table.
        label: names the rows ``"<transform> (<label>)"`` (a comparison only); by default a row is
            its transform and the ``transform.*`` overrides (:func:`bevkit.compare.grid.row_label`).
        ablation: a transform name (``"splat2bev"``) to run its ablations instead.
        per_task: one model per task instead of one multi-head model per transform.
        include: extra result JSON files shown as rows (labelled by their transform), under the
            same protocol guard.
        results_dir, runs_dir: where results are looked up and written, and where runs train.
        out_dir: tables and pictures (default ``<results_dir>/compare`` or ``.../ablation-<name>``).
        reported: add the published nuScenes numbers as a separate, labelled block.
        allow_mixed_protocols: footnote, instead of refusing, results of different protocols in a column.
        pictures: write the pictures next to the tables.
        preview_samples: validation samples kept next to each new result for the prediction
            pictures; 0 writes none (the pictures then show only reused results' previews, 3 samples).
        retrain, retime, warmup, runs, measure_memory, progress, keep_going, log: as
            in :func:`run_grid` (``retime`` needs a time budget).
    """
    t0 = time.time()
    tasks, sizes, overrides = _setting_defaults(setting, tasks, sizes, preset, ablation, overrides)
    sizes = parse_sizes(sizes)
    budget, threshold_rule = parse_budget(budget), check_threshold_rule(threshold_rule)
    check_budget_options(budget, max_steps_per_epoch, overrides, retime)
    shared = dict(preset=preset, epochs=epochs, max_steps_per_epoch=max_steps_per_epoch, overrides=overrides)
    specs = _compare_specs(
        tasks, transforms, sizes, ablation, per_task, {**shared, "seeds": seeds, "label": label}
    )
    task_list = list(check_grid_tasks(tasks))
    extra = [load_result(p) for p in include or ()]
    if not specs and not extra:
        raise CompareError("nothing to compare: give --transforms, --ablation or result files to include")
    evaluation = dict(
        warmup=warmup, runs=runs, measure_memory=measure_memory, preview_samples=preview_samples
    )
    grid_options = dict(retrain=retrain, progress=progress, keep_going=keep_going, log=log, **evaluation)
    grid_options.update(budget=budget, threshold_rule=threshold_rule, retime=retime)
    grid_runs = run_grid(specs, results_dir=results_dir, runs_dir=runs_dir, **grid_options) if specs else []
    guard = dict(reported=reported, allow_mixed_protocols=allow_mixed_protocols)
    tables = build_compare_tables(grid_runs, extra, task_list, sizes, ablation=ablation, **guard)
    names = [ablation] if ablation else parse_names(transforms)
    command = dict(
        tasks=task_list, transforms=names, ablation=ablation, sizes=[list(s) for s in sizes], **shared
    )
    command["setting"] = setting
    command.update(overrides=list(overrides), per_task=per_task, **guard)
    command.update(seeds=seeds, budget=budget.setting, threshold_rule=threshold_rule, label=label)
    if out_dir is None:
        out_dir = Path(results_dir) / (f"ablation-{ablation}" if ablation else "compare")
    manifest = _manifest(command, grid_runs, extra, time.time() - t0, Path(out_dir))
    pictures_of = dict(runs=grid_runs, tasks=task_list, size=sizes[0], max_samples=preview_samples or 3)
    files = render_outputs(tables, out_dir, pictures=pictures, manifest=manifest, log=log, **pictures_of)
    terminal = "\n".join(render_terminal(t) for t in tables)
    return CompareResult(
        runs=grid_runs, tables=tables, terminal=terminal, files=files, seconds=time.time() - t0
    )
