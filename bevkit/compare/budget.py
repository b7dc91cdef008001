"""The budget every run of a comparison shares: equal optimisation steps, or equal training time.

``steps`` (the default) leaves the length of every run to the preset, ``--epochs`` and
``--max-steps-per-epoch``: every transform takes the same optimisation steps, and nothing is
added to the runs' configs (their run keys stay those of before budgets existed).

``time=<M>`` gives every run M minutes of optimisation on this machine. For each run, compare
times a warm-up of the real trainer: every stage runs ``WARMUP_STEPS + TIMED_STEPS`` steps per
epoch, and the seconds per step of a stage are the median of its steps after the first
``WARMUP_STEPS`` (consecutive steps of one epoch only, so validation and checkpoints between
epochs are not counted). The first steps of a run are slow and erratic (Simple-BEV's measured
9.0, 57.8, 10.9, 5.1, 5.9 s, then 4.6-5.4 s; its run's mean was 4.5 s): four warm-up steps and
a median keep them out, where two and a mean had put Simple-BEV at 8.6 s a step and given it
half its minutes. The steps per epoch that fill M minutes over the run's stages follow:

    steps_per_epoch = floor(M * 60 / sum over stages of (stage epochs * seconds per step))

so a staged transform (Splat2BEV: pretrain, head, joint, each with its own epochs and cost per
step) is scaled as a whole. An epoch never holds more than one pass over the training set: where
M minutes fill more, every stage's epochs are multiplied by the smallest whole ``k`` that brings
the steps per epoch back within one pass (``train.epochs_scale=k``, the stage ratios kept), and the
steps per epoch are recomputed for the scaled epochs, so the run still fills M minutes, to within
one step per epoch, on a fast machine as on a slow one. The run gets
``train.max_steps_per_epoch=<steps_per_epoch>`` and
``train.budget=time=<M>min`` (so its run key differs from an equal-steps run of the same
length); the timing is kept in ``<results_dir>/budget/`` and reused by later compares on the
same machine (a grid completed in pieces keeps its steps and run keys), and recorded in every
result under ``budget``. A machine's speed drifts between sessions (the AMD dev machine's 2048^3 fp32
matmul took 170 ms one hour and 73 ms two hours later), so rows timed on different days
get unequal minutes: ``--retime`` times every row of one compare again, in that sitting, and
replaces the kept timings (their runs then get new steps and run keys; the results already
written keep theirs). Validation, checkpoint writing and data-loader start-up per epoch are
outside the budget.

Since a kept timing is keyed by the machine's name, not its speed, it keeps the machine's
reference benchmark beside it (:func:`bevkit.eval.cost.reference_matmul`). Where the benchmark
now differs from the kept one by more than :data:`~bevkit.eval.cost.SPEED_DRIFT` either way,
compare says so once per warm-up and names ``--retime``. Every result's ``budget`` records the
warm-up's reference (``timing_reference``) and, for a run compare trained, ``training``: its
steps, this process's minutes and the reference before and after them.
"""

from __future__ import annotations

import csv
import json
import logging
import re
import statistics
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

from bevkit.config import build_config, config_to_dict, select_device
from bevkit.eval.cost import SPEED_DRIFT, reference_matmul
from bevkit.io import write_json_atomic

from .grid import CompareError, RunSpec

__all__ = [
    "TIMED_STEPS",
    "WARMUP_STEPS",
    "Budget",
    "check_budget_options",
    "fill_minutes",
    "parse_budget",
    "speed_drift_warning",
    "steps_per_epoch_for",
    "time_budget_specs",
]

logger = logging.getLogger(__name__)

#: Steps of every stage that run before the timed ones (allocations, caches, the first batches).
WARMUP_STEPS = 4
#: Steps of every stage whose median duration is the stage's seconds per step.
TIMED_STEPS = 5


@dataclass(frozen=True)
class Budget:
    """``minutes=None``: equal optimisation steps; else equal training time of ``minutes``."""

    minutes: float | None = None

    @property
    def is_time(self) -> bool:
        return self.minutes is not None

    @property
    def setting(self) -> str:
        """The ``train.budget`` value: ``"steps"`` or ``"time=<M>min"``."""
        return "steps" if self.minutes is None else f"time={self.minutes:g}min"


def parse_budget(spec) -> Budget:
    """``"steps"``, ``"time=30"`` or ``"time=30min"`` (or a :class:`Budget`) -> :class:`Budget`."""
    if isinstance(spec, Budget):
        return spec
    text = str(spec).strip().lower()
    if text == "steps":
        return Budget()
    match = re.fullmatch(r"time=(\d+(?:\.\d+)?)\s*(?:min)?", text)
    if not match or float(match[1]) <= 0:
        raise CompareError(f"budget {spec!r} is neither 'steps' nor 'time=<minutes>', e.g. --budget time=30")
    return Budget(float(match[1]))


def check_budget_options(
    budget: Budget, max_steps_per_epoch: int | None, overrides, retime: bool = False
) -> None:
    """A time budget sets the steps per epoch and the epochs' scale itself: refuse a user's next to it."""
    if retime and not budget.is_time:
        raise CompareError("--retime times the warm-ups of a time budget; use it with --budget time=MIN")
    if not budget.is_time:
        return
    keys = {str(o).split("=", 1)[0].strip().lstrip("+") for o in overrides or ()}
    if max_steps_per_epoch is not None or "train.max_steps_per_epoch" in keys:
        raise CompareError(
            "--budget time=... sets train.max_steps_per_epoch itself; drop --max-steps-per-epoch "
            "(or use --budget steps)"
        )
    if "train.epochs_scale" in keys:
        raise CompareError(
            "--budget time=... sets train.epochs_scale itself; drop train.epochs_scale "
            "(or use --budget steps)"
        )


def steps_per_epoch_for(minutes: float, seconds_per_step: dict, stage_epochs: dict) -> int:
    """The steps per epoch that fill ``minutes``: ``floor(60 M / sum_s epochs_s * seconds_s)``."""
    seconds_per_epoch_step = sum(stage_epochs[s] * seconds_per_step[s] for s in stage_epochs)
    return int(minutes * 60.0 // seconds_per_epoch_step)


def fill_minutes(minutes: float, seconds_per_step: dict, stage_epochs: dict, natural: int) -> tuple[int, int]:
    """``(steps_per_epoch, epochs_scale)`` that fill ``minutes`` with at most ``natural`` steps an epoch.

    ``natural`` is one pass over the training set. Where the minutes hold more, every stage's
    epochs are scaled by the smallest whole ``k`` with ``ceil(per_epoch / k) <= natural``, the ratios
    between stages kept, and the steps per epoch recomputed for the scaled epochs.
    """
    per_epoch = steps_per_epoch_for(minutes, seconds_per_step, stage_epochs)
    scale = max(1, -(-per_epoch // natural))
    if scale == 1:
        return per_epoch, 1
    scaled = {s: e * scale for s, e in stage_epochs.items()}
    return min(natural, steps_per_epoch_for(minutes, seconds_per_step, scaled)), scale


# ----------------------------------------------------------------------------- the warm-up
def _seconds_per_step(metrics_csv: Path) -> tuple[dict[str, float], int]:
    """Per stage, the median duration of its timed steps, from the trainer's ``metrics.csv``.

    A step's duration is the time between its row and the previous step's row of the same epoch.
    Returns ``({stage: seconds}, timed steps of the stage with the fewest)``.
    """
    rows: dict[str, list[tuple[int, int, float]]] = {}
    with open(metrics_csv, newline="") as fh:
        for r in csv.DictReader(fh):
            if r["split"] == "train" and r["name"] == "loss":
                rows.setdefault(r["stage"], []).append((int(r["step"]), int(r["epoch"]), float(r["time"])))
    out, fewest = {}, TIMED_STEPS
    for stage, steps in rows.items():
        steps.sort()
        pairs = zip(steps[WARMUP_STEPS - 1 : -1], steps[WARMUP_STEPS:], strict=True)
        timed = [t - t_prev for (_, e_prev, t_prev), (_, e, t) in pairs if e == e_prev][:TIMED_STEPS]
        if not timed:
            raise CompareError(
                f"stage {stage!r} ran too few steps per epoch to time ({len(steps)} in all); the time "
                f"budget needs at least {WARMUP_STEPS + 1} batches per epoch (more training samples)"
            )
        out[stage] = statistics.median(timed)
        fewest = min(fewest, len(timed))
    return out, fewest


def _time_warmup(overrides: list[str], runs_dir: Path, log) -> dict:
    """Run the real trainer for a few steps of every stage in a scratch folder and time them."""
    from bevkit.train.stages import resolve_stages
    from bevkit.train.trainer import Trainer

    runs_dir.mkdir(parents=True, exist_ok=True)
    cfg = build_config(overrides)
    with tempfile.TemporaryDirectory(prefix="budget-", dir=runs_dir) as scratch:
        warmup = [
            *overrides,
            f"train.max_steps_per_epoch={WARMUP_STEPS + TIMED_STEPS}",
            "train.epochs=1",  # stages of the trainer's epochs run one; others keep theirs
            "train.log_every=1",
            "train.checkpoint_every=off",
            "train.pictures_every=0",
            "train.resume=never",
            "train.progress=false",
            "train.tensorboard=false",
            "data.max_val_samples=1",  # validation between epochs is not timed; keep it short
            f"train.out_dir={scratch}",
        ]
        trainer = Trainer(build_config(warmup), log=logger.debug)
        trainer.fit()
        per_step, timed = _seconds_per_step(Path(scratch) / "metrics.csv")
        # The real run's stages and epochs (the warm-up ran one epoch of the trainer's stages).
        stages = resolve_stages(trainer.model.view_transform.stages(), cfg.train)
        natural = max(1, len(trainer.train_set) // (cfg.data.batch_size * cfg.train.accumulate))
    timed_text = ", ".join(f"{k} {v:.3g} s" for k, v in per_step.items())
    log(f"bevkit compare: {cfg.transform_name}: seconds per step: {timed_text}")
    return {
        "seconds_per_step": per_step,
        "stage_epochs": {s.name: int(s.epochs) for s in stages},
        "natural_steps_per_epoch": natural,
        "warmup": {"steps": WARMUP_STEPS, "timed_steps": timed, "per": "stage"},
    }


def _timing(
    spec: RunSpec, results_dir: Path, runs_dir: Path, log, retimed: set | None = None
) -> tuple[dict, str]:
    """The warm-up timing of ``spec``'s run on this machine: read from ``results_dir/budget`` or measured.

    The timing is the seed-0 config's (the seed does not change the cost of a step). With
    ``retimed`` (a set, for ``--retime``) a kept timing is measured again, once per config: the
    names measured so far are added to the set.
    """
    from bevkit.eval.cost import device_name, reference_text
    from bevkit.eval.results import run_key, utc_now

    overrides = [o for o in spec.overrides if not o.startswith("train.seed=")]
    cfg = build_config(overrides)
    machine = device_name(select_device(cfg.train.device))
    h, w = spec.input_size
    name = f"budget/{spec.transform}-{h}x{w}-{run_key(config_to_dict(cfg), f'timing on {machine}')}.json"
    path = results_dir / name
    if path.is_file() and (retimed is None or name in retimed):
        return json.loads(path.read_text()), name
    if retimed is not None:
        retimed.add(name)
    reference = reference_matmul(select_device(cfg.train.device))
    log(
        f"bevkit compare: {spec.label} {h}x{w}: timing a warm-up for the time budget "
        f"(machine speed: {reference_text(reference)})"
    )
    record = {
        "machine": machine,
        **_time_warmup(overrides, runs_dir, log),
        "reference": reference,
        "created": utc_now(),
    }
    write_json_atomic(path, record)
    return record, name


def speed_drift_warning(label: str, minutes: float, timed: dict | None, now: dict) -> str | None:
    """One line when the machine's reference benchmark differs from the kept warm-up's by more
    than :data:`~bevkit.eval.cost.SPEED_DRIFT` either way (the runs keep the warm-up's steps, so
    their minutes scale with the drift); None within it, or for a warm-up timed before references
    were recorded."""
    if not timed or timed.get("benchmark") != now.get("benchmark"):
        return None
    ratio = now["best_ms"] / timed["best_ms"]
    if 1.0 / SPEED_DRIFT <= ratio <= SPEED_DRIFT:
        return None
    pace = f"{ratio:.1f}x slower" if ratio > 1 else f"{1 / ratio:.1f}x faster"
    return (
        f"bevkit compare: {label}: the {now['benchmark']} takes {now['best_ms']:.0f} ms now against "
        f"{timed['best_ms']:.0f} ms when its warm-up was timed ({pace}): its runs keep the warm-up's "
        f"steps and will take about {minutes * ratio:.0f} min instead of {minutes:g}; "
        "--retime times them again on the machine as it is"
    )


def time_budget_specs(
    specs: list[RunSpec], budget: Budget, results_dir, runs_dir, log=None, retime: bool = False
) -> list[RunSpec]:
    """The specs with the steps per epoch that fill ``budget.minutes``, and what was measured for them.

    ``retime``: time every distinct config again now instead of reading a kept timing.
    """
    log = log or logger.info
    out, said = [], set()
    retimed = set() if retime else None
    checked = set()
    for spec in specs:
        timing, name = _timing(spec, Path(results_dir), Path(runs_dir), log, retimed)
        if timing.get("reference") and name not in checked:  # once per kept warm-up
            checked.add(name)
            now = reference_matmul()  # measured once a minute at most (bevkit.eval.cost)
            warning = speed_drift_warning(spec.label, budget.minutes, timing["reference"], now)
            if warning:
                log(warning)
        per_step = timing["seconds_per_step"]
        steps, scale = fill_minutes(
            budget.minutes, per_step, timing["stage_epochs"], timing["natural_steps_per_epoch"]
        )
        if steps < 1:
            raise CompareError(
                f"{budget.minutes:g} min do not fit one step per epoch of {spec.label} "
                f"(seconds per step {per_step}, epochs {timing['stage_epochs']}); "
                "give more minutes or fewer --epochs"
            )
        epochs = {s: e * scale for s, e in timing["stage_epochs"].items()}
        if scale > 1 and (spec.label, scale) not in said:  # once per row, not per seed
            said.add((spec.label, scale))
            log(
                f"bevkit compare: {spec.label}: {budget.minutes:g} min hold more than one pass over the "
                f"training set per epoch; every stage's epochs x {scale} ({epochs}), {steps} steps each"
            )
        record = {
            "minutes": budget.minutes,
            "machine": timing["machine"],
            "steps_per_epoch": steps,
            "planned_steps": steps * sum(epochs.values()),
            "seconds_per_step": per_step,
            "stage_epochs": epochs,
            "epochs_scale": scale,
            "warmup": timing["warmup"],
            "estimated_minutes": round(steps * sum(epochs[s] * per_step[s] for s in epochs) / 60.0, 3),
            "timing": name,
            "timing_reference": timing.get("reference"),
        }
        extra = [f"train.budget={budget.setting}", f"train.max_steps_per_epoch={steps}"]
        if scale > 1:  # left out at 1, so runs that fit keep the run keys they had before scaling existed
            extra.append(f"train.epochs_scale={scale}")
        out.append(replace(spec, overrides=(*spec.overrides, *extra), budget=record))
    return out
