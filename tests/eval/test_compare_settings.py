"""Comparisons that mean something, on hand-made results: seeds (mean ± sample std), the best-marking
rule, the threshold rule, the budget, LSS's reach and ablation rows that must differ."""

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from bevkit.compare import CompareError, GridRun, RunSpec, ablation_grid, build_grid
from bevkit.compare.budget import (
    TIMED_STEPS,
    WARMUP_STEPS,
    Budget,
    _seconds_per_step,
    check_budget_options,
    fill_minutes,
    parse_budget,
    speed_drift_warning,
    steps_per_epoch_for,
    time_budget_specs,
)
from bevkit.compare.grid import check_distinct_rows
from bevkit.compare.runner import _skip_reason, build_compare_tables
from bevkit.config import build_config, config_to_dict
from bevkit.data.protocol import Protocol
from bevkit.eval.results import (
    RESULT_SCHEMA,
    ResultError,
    apply_threshold_rule,
    pick_threshold,
    result_path,
    run_key,
    validate_result,
)
from bevkit.eval.tables import RowSource, build_paper_tables, build_task_table, render_all, render_terminal
from bevkit.eval.tables.model import BEST_RULE, Cell, Column, MixedSettingsError, best_marks
from bevkit.geometry import BEVGrid, Cameras

DATASET = {"version": "v1.0-bevkit-synth", "split": "val", "num_samples": 6, "samples_hash": "abc123"}
VEHICLE = "vehicle/224x480/min_vis=1"


def counts_for(iou: float) -> dict:
    """TP / FP / FN of 1000 cells whose IoU is ``iou`` at every threshold."""
    tp = round(1000 * iou)
    return {"tp": tp, "fp": (1000 - tp) // 2, "fn": 1000 - tp - (1000 - tp) // 2}


def make_result(transform="lss", vehicle=0.3, *, seed=0, budget=None, latency=10.0, params=1_000_000):
    """A schema-valid result of one seed; ``vehicle`` is its vehicle IoU (a fraction) at every threshold."""
    protocol = Protocol(input_size=(224, 480))
    iou, counts = {}, {}
    for task in ("vehicle", "pedestrian", "lane"):
        v = vehicle if task == "vehicle" else 0.1
        entry = {"iou@0.5": v, "iou@0.4": v, "iou_best": v, "best_threshold": 0.5}
        iou[task] = {"min_vis=1": dict(entry), "min_vis=2": dict(entry)}
        by_t = {f"iou@{t:g}": counts_for(v) for t in (0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6)}
        counts[task] = {"min_vis=1": by_t, "min_vis=2": by_t}
    result = {
        "schema": RESULT_SCHEMA,
        "transform": transform,
        "tasks": ["vehicle", "pedestrian", "lane"],
        "iou": iou,
        "counts": counts,
        "input_size": [224, 480],
        "params": params,
        "latency_ms": latency,
        "peak_memory_mb": 100.0,
        "device": "cpu",
        "protocol": {"settings": protocol.as_dict(), "key": protocol.key()},
        "config": {"settings": {"preset": "cpu", "train": {"seed": seed}}, "fingerprint": "f" * 12},
        "checkpoint": {"step": 600},
        "code_version": "test",
        "dataset": dict(DATASET),
        "machine": {},
        "created": "now",
        "path": f"{transform}-{seed}.json",
    }
    if budget is not None:
        result["budget"] = budget
    return validate_result(result)


def vehicle_table(rows: dict[str, list[dict]]):
    sources = [RowSource(label, results) for label, results in rows.items()]
    return build_task_table("vehicle", sources, [(224, 480)])


# ----------------------------------------------------------------------------- seeds
def test_a_cell_of_several_seeds_is_the_mean_and_the_sample_std():
    seeds = [
        make_result(vehicle=v, seed=k, latency=lat)
        for k, (v, lat) in enumerate([(0.20, 9), (0.22, 10), (0.27, 14)])
    ]
    table = vehicle_table({"lss": seeds, "simplebev": [make_result("simplebev", 0.10)]})
    cell = table.rows[0].cells[VEHICLE]
    # By hand: mean (20 + 22 + 27) / 3 = 23; deviations -3, -1, 4: sample variance 26 / (3 - 1) = 13.
    assert cell.n == 3 and cell.value == pytest.approx(23.0) and cell.std == pytest.approx(math.sqrt(13.0))
    single = table.rows[1].cells[VEHICLE]
    assert single.n == 1 and single.std is None and single.value == pytest.approx(10.0)
    text = render_terminal(table)
    lss_line = next(line for line in text.splitlines() if line.startswith("lss"))
    assert "23.0 ± 3.6" in lss_line and "11.0 ± 2.6" in lss_line  # latency 9, 10, 14: std sqrt(7)
    assert "1.00" in lss_line and "1.00 ±" not in lss_line  # the parameters never vary: no spread
    assert "sample std (ddof=1) over n = 3 runs" in text
    simplebev_line = next(line for line in text.splitlines() if line.startswith("simplebev"))
    assert "±" not in simplebev_line.split()[1]  # one seed: the plain value


def test_a_cell_with_another_number_of_seeds_shows_its_n():
    three = [make_result(vehicle=v, seed=k) for k, v in enumerate([0.2, 0.3, 0.4])]
    two = [make_result("simplebev", v, seed=k) for k, v in enumerate([0.1, 0.2])]
    text = render_terminal(vehicle_table({"lss": three, "simplebev": two}))
    assert "30.0 ± 10.0" in text and "15.0 ± 7.1 (n=2)" in text and "30.0 ± 10.0 (n=" not in text


def test_two_results_of_one_seed_in_one_row_are_refused():
    with pytest.raises(ValueError, match="one result per row, task, input size and seed"):
        vehicle_table({"lss": [make_result(seed=1), make_result(seed=1)]})


def test_seed_zero_keeps_the_run_key_of_a_single_seed_grid():
    one = build_grid("vehicle", ["lss"], "224x480")
    three = build_grid("vehicle", ["lss"], "224x480", seeds=3)
    assert [s.seed for s in three] == [0, 1, 2] and {s.label for s in three} == {"lss"}
    keys = [run_key(config_to_dict(build_config(list(s.overrides)))) for s in three]
    assert keys[0] == run_key(config_to_dict(build_config(list(one[0].overrides))))
    assert len(set(keys)) == 3
    assert [build_config(list(s.overrides)).train.seed for s in three] == [0, 1, 2]
    with pytest.raises(CompareError, match="use --seeds"):
        build_grid("vehicle", ["lss"], "224x480", seeds=2, overrides=["train.seed=5"])
    with pytest.raises(CompareError, match="at least 1"):
        build_grid("vehicle", ["lss"], "224x480", seeds=0)
    assert [(s.variant, s.seed) for s in ablation_grid("splat2bev", "vehicle", seeds=2)][:2] == [
        ("full", 0),
        ("full", 1),
    ]


# ----------------------------------------------------------------------------- the best-marking rule
def iou_column():
    return Column(VEHICLE, "224x480", "224x480", "iou", "vehicle", (224, 480), 1)


def marks(*cells, kind="iou"):
    col = iou_column() if kind == "iou" else replace(iou_column(), kind=kind)
    return best_marks(list(cells), col)


def test_best_is_marked_only_beyond_the_spread():
    # Marked: 30.0 - 27.0 = 3.0 > max(1.0, 1.5).
    assert marks(Cell(30.0, std=1.0, n=3), Cell(27.0, std=1.5, n=3)) == [True, False]
    # Not marked: the gap 1.5 is within the best's spread 2.0 ...
    assert marks(Cell(30.0, std=2.0, n=3), Cell(28.5, std=1.0, n=3)) == [False, False]
    # ... nor within the runner-up's, nor equal to it ("more than" the spread).
    assert marks(Cell(30.0, std=0.2, n=3), Cell(28.5, std=1.6, n=3), Cell(10.0)) == [False, False, False]
    assert marks(Cell(30.0, std=1.5, n=3), Cell(28.5, std=0.4, n=3)) == [False, False]
    # One run per cell (std 0): the plain comparison of the printed values.
    assert marks(Cell(30.0), Cell(29.9)) == [True, False]
    assert marks(Cell(30.04), Cell(29.96)) == [False, False]  # both print 30.0
    # Ties at the top are all marked, when the runner-up is beyond the spread.
    assert marks(Cell(30.0), Cell(30.0), Cell(25.0)) == [True, True, False]
    assert marks(Cell(30.0, std=1.0, n=2), Cell(30.0, std=1.0, n=2), Cell(27.0, std=0.5, n=2)) == [
        True,
        True,
        False,
    ]
    assert marks(Cell(5.0), Cell(5.0)) == [False, False]  # every row the same: nothing is best
    assert marks(Cell(30.0)) == [False]  # a best of one is no comparison
    # Lower is better for the cost columns.
    assert marks(Cell(10.0), Cell(12.0), kind="latency") == [True, False]
    assert marks(Cell(10.0, std=3.0, n=3), Cell(12.0, std=0.5, n=3), kind="latency") == [False, False]


def test_the_rule_is_printed_under_every_table_and_tables_follow_it():
    spread = [make_result(vehicle=v, seed=k) for k, v in enumerate([0.26, 0.30, 0.34])]
    tight = [make_result("simplebev", v, seed=k) for k, v in enumerate([0.27, 0.28, 0.29])]
    tables = build_paper_tables([*spread, *tight])
    vehicle = tables[0]
    # 30.0 ± 4.0 against 28.0 ± 1.0: the gap 2.0 is within the spread 4.0, so nothing is marked.
    assert not any(r.cells[VEHICLE].best for r in vehicle.rows)
    for table in tables:
        assert table.notes[0] == BEST_RULE
    rendered = render_all(tables)
    assert rendered["txt"].count(BEST_RULE) == 3 and rendered["md"].count(BEST_RULE) == 3
    assert rendered["tex"].count(BEST_RULE) == 3


# ----------------------------------------------------------------------------- the threshold rule
def tallies(**by_threshold):
    return {
        f"iou@{float(k[1:].replace('_', '.')):g}": {"tp": tp, "fp": fp, "fn": fn}
        for k, (tp, fp, fn) in by_threshold.items()
    }


def test_best_val_picks_the_best_of_0_4_0_45_and_0_5_by_hand():
    # IoU by hand: 0.4: 50 / 100 = 0.5; 0.45: 48 / 90 = 0.533; 0.5: 40 / 80 = 0.5; 0.3 is no candidate.
    counts = tallies(t0_3=(90, 0, 0), t0_4=(50, 30, 20), t0_45=(48, 20, 22), t0_5=(40, 8, 32))
    assert pick_threshold(counts, "best-val") == (0.45, pytest.approx(48 / 90))
    assert pick_threshold(counts, "fixed") == (0.5, pytest.approx(0.5))
    # A tie goes to the candidate nearest 0.5: best-val departs from fixed only for a strict gain.
    tie = tallies(t0_4=(40, 40, 0), t0_45=(10, 70, 0), t0_5=(40, 0, 40))
    assert pick_threshold(tie, "best-val") == (0.5, pytest.approx(0.5))
    empty = tallies(t0_4=(0, 0, 0), t0_45=(0, 0, 0), t0_5=(0, 0, 0))
    assert pick_threshold(empty, "best-val") == (0.5, None)
    with pytest.raises(ResultError, match="iou@0.45"):
        pick_threshold(tallies(t0_4=(1, 1, 1), t0_5=(1, 1, 1)), "best-val")
    with pytest.raises(ResultError, match="unknown threshold rule"):
        pick_threshold(counts, "best")


def test_the_rule_is_recorded_in_the_result_its_file_name_and_the_table_title(tmp_path):
    result = make_result(vehicle=0.3)
    result["counts"]["vehicle"]["min_vis=1"]["iou@0.45"] = {"tp": 45, "fp": 35, "fn": 40}  # 45 / 120
    ruled = apply_threshold_rule(result, "best-val")
    assert ruled["threshold_rule"]["name"] == "best-val" and ruled["threshold_rule"]["candidates"] == [
        0.4,
        0.45,
        0.5,
    ]
    assert ruled["iou"]["vehicle"]["min_vis=1"]["rule"] == {"threshold": 0.45, "iou": pytest.approx(45 / 120)}
    assert "rule" not in result["iou"]["vehicle"]["min_vis=1"]  # a copy
    table = vehicle_table({"lss": [ruled]})
    assert table.rows[0].cells[VEHICLE].value == pytest.approx(37.5)
    assert "threshold: best-val" in table.title and table.threshold_rule == "best-val"
    assert "threshold: fixed 0.5" in vehicle_table({"lss": [result]}).title
    config = config_to_dict(build_config(["transform=lss"]))
    fixed, best = result_path(tmp_path, config), result_path(tmp_path, config, threshold_rule="best-val")
    assert best.name == fixed.name.replace(".json", "-best_val.json")


def test_results_of_two_threshold_rules_never_share_a_table():
    fixed = make_result(vehicle=0.3)
    best = apply_threshold_rule(make_result("simplebev", 0.2), "best-val")
    with pytest.raises(MixedSettingsError) as err:
        vehicle_table({"lss": [fixed], "simplebev": [best]})
    assert (
        "threshold rules" in str(err.value) and "lss: fixed" in str(err.value) and "\n" not in str(err.value)
    )


# ----------------------------------------------------------------------------- the budget
TIME = {"setting": "time=30min", "machine": "cpu (Test CPU, 2 threads)", "steps": 480}


def test_the_table_header_names_the_budget():
    assert "budget: equal steps (600);" in vehicle_table({"lss": [make_result()]}).title
    timed = vehicle_table(
        {"lss": [make_result(budget=TIME)], "cvt": [make_result("cvt", budget={**TIME, "steps": 90})]}
    )
    assert "budget: equal time (30 min on cpu (Test CPU, 2 threads))" in timed.title


def test_results_of_two_budgets_never_share_a_table_and_compare_says_so_in_one_line():
    rows = {"lss": [make_result()], "simplebev": [make_result("simplebev", budget=TIME)]}
    with pytest.raises(MixedSettingsError, match="different budgets"):
        vehicle_table(rows)
    other_machine = {**TIME, "machine": "cuda:0 (H100)"}
    with pytest.raises(MixedSettingsError):
        vehicle_table({"lss": [make_result(budget=TIME)], "cvt": [make_result("cvt", budget=other_machine)]})
    runs = [
        GridRun(RunSpec(name, (224, 480), ("vehicle",), (), name), rs[0], Path(f"{name}.json"), "reused")
        for name, rs in rows.items()
    ]
    with pytest.raises(CompareError) as err:
        build_compare_tables(runs, [], ["vehicle"], [(224, 480)])
    assert "lss: equal steps" in str(err.value) and "\n" not in str(err.value)


def test_budget_options_and_the_steps_that_fill_the_minutes():
    assert parse_budget("steps") == Budget() and parse_budget("time=30").setting == "time=30min"
    assert parse_budget("time=2.5min").minutes == 2.5
    for bad in ("time", "time=0", "minutes=3", "time=-1"):
        with pytest.raises(CompareError, match="--budget time=30"):
            parse_budget(bad)
    with pytest.raises(CompareError, match="drop --max-steps-per-epoch"):
        check_budget_options(Budget(5), 10, [])
    with pytest.raises(CompareError, match="drop --max-steps-per-epoch"):
        check_budget_options(Budget(5), None, ["train.max_steps_per_epoch=3"])
    check_budget_options(Budget(), 10, [])  # equal steps: the user's steps are the budget
    with pytest.raises(CompareError, match="--retime times the warm-ups of a time budget"):
        check_budget_options(Budget(), None, [], retime=True)
    # Staged: one step of every epoch costs 1 * 0.5 + 2 * 0.2 + 1 * 0.4 = 1.3 s; 60 s fit 46 of them.
    per_step = {"pretrain": 0.5, "head": 0.2, "joint": 0.4}
    assert steps_per_epoch_for(1.0, per_step, {"pretrain": 1, "head": 2, "joint": 1}) == 46
    assert steps_per_epoch_for(1.0, {"train": 0.25}, {"train": 4}) == 60


def test_a_time_budget_adds_whole_epochs_where_its_minutes_hold_more_than_one_pass():
    # LSS on the AMD machine: 1 s a step, 4 epochs of at most 90 batches. 10 min fill 150 steps an
    # epoch; twice the epochs (8) at 75 steps fill them: 600 steps, where the cap at 90 gave 360.
    assert fill_minutes(10.0, {"train": 1.0}, {"train": 4}, 90) == (75, 2)
    # Within one pass: nothing scaled (the run keys of such runs stay those of before).
    assert fill_minutes(10.0, {"train": 2.0}, {"train": 4}, 90) == (75, 1)
    # Three times the pass: 3 x the epochs. Splat2BEV's stages keep their 1 : 2 : 1.
    per_step = {"pretrain": 1.36, "head": 0.785, "joint": 1.46}
    steps, scale = fill_minutes(10.0, per_step, {"pretrain": 1, "head": 2, "joint": 1}, 40)
    one_step_each = 1.36 + 2 * 0.785 + 1.46  # 4.39 s; 600 s fill 136 of them, 3.4 passes of 40
    assert scale == 4 and steps == int(600 // (4 * one_step_each)) == 34
    # The minutes are filled to within one step per epoch, and never a second pass per epoch.
    for sec in (0.037, 0.3, 0.999, 1.7, 4.1, 9.0):  # off the exact quotients (float floors)
        steps, scale = fill_minutes(7.0, {"train": sec}, {"train": 3}, 50)
        assert 1 <= steps <= 50 and 3 * scale * steps * sec <= 420 < 3 * scale * (steps + 1) * sec
    with pytest.raises(CompareError, match="sets train.epochs_scale itself"):
        check_budget_options(Budget(5), None, ["train.epochs_scale=2"])


def test_seconds_per_step_come_from_consecutive_steps_after_the_warm_up(tmp_path):
    assert (WARMUP_STEPS, TIMED_STEPS) == (4, 5)
    rows = ["time,stage,epoch,step,split,name,value"]
    # Stage a, one epoch: steps end at t = 0, 10, 12, 13 (warm-up), then 14, 14.5, 20, 21, 21.5:
    # timed 1, 0.5, 6, 1, 0.5, whose median is 1 (the mean, 1.8, would follow the 6 s spike).
    ends = (0, 10, 12, 13, 14, 14.5, 20, 21, 21.5)
    rows += [f"{t},a,0,{s},train,loss,1" for s, t in zip(range(1, 10), ends, strict=True)]
    # Stage b, epochs of 6 steps: the gap across the epoch end (validation) is not a step.
    times = {10: 100, 11: 101, 12: 103, 13: 104, 14: 106, 15: 108, 16: 200, 17: 202}
    rows += [f"{t},b,{(s - 10) // 6},{s},train,loss,1" for s, t in times.items()]
    rows += ["300,b,0,15,val,vehicle/iou@0.5,0.1"]
    (tmp_path / "metrics.csv").write_text("\n".join(rows) + "\n")
    per_step, timed = _seconds_per_step(tmp_path / "metrics.csv")
    # b: warm-up ends at step 13; steps 14 and 15 took 2 s; 16 starts an epoch (not timed); 17 took 2 s.
    assert per_step == {"a": pytest.approx(1.0), "b": pytest.approx(2.0)} and timed == 3


def test_a_time_budget_sets_and_records_the_steps_per_epoch(monkeypatch, tmp_path):
    from bevkit.compare import budget as budget_module

    timing = {
        "machine": "cpu (Test CPU)",
        "seconds_per_step": {"pretrain": 0.5, "head": 0.2, "joint": 0.4},
        "stage_epochs": {"pretrain": 1, "head": 2, "joint": 1},
        "natural_steps_per_epoch": 40,
        "warmup": {"steps": 2, "timed_steps": 3, "per": "stage"},
    }
    monkeypatch.setattr(budget_module, "_timing", lambda spec, *a: (timing, "budget/x.json"))
    (spec,) = build_grid("vehicle", ["splat2bev"], "224x480")
    (timed,) = time_budget_specs([spec], Budget(1.0), tmp_path, tmp_path, log=lambda m: None)
    cfg = build_config(list(timed.overrides))
    # 46 steps per epoch fill the minute, but an epoch has only 40 batches: the epochs double (2, 4,
    # 2 of the three stages), whose one step each costs 2.6 s, and 60 s fit 23 of those.
    assert cfg.train.max_steps_per_epoch == 23 and cfg.train.budget == "time=1min"
    assert cfg.train.epochs_scale == 2 and timed.budget["epochs_scale"] == 2
    assert timed.budget["stage_epochs"] == {"pretrain": 2, "head": 4, "joint": 2}
    assert timed.budget["planned_steps"] == 23 * 8
    assert timed.budget["estimated_minutes"] == pytest.approx(23 * 2.6 / 60, abs=1e-3)
    assert run_key(config_to_dict(cfg)) != run_key(config_to_dict(build_config(list(spec.overrides))))
    with pytest.raises(CompareError, match="do not fit one step"):
        time_budget_specs([spec], Budget(0.01), tmp_path, tmp_path, log=lambda m: None)


# ----------------------------------------------------------------------------- LSS's reach
def ref(ms: float) -> dict:
    """A reference benchmark record of ``ms`` milliseconds."""
    return {"benchmark": "2048^3 fp32 matmul", "best_ms": ms, "gflops": round(2 * 2048**3 / ms / 1e6, 1)}


def test_a_kept_warm_up_on_a_machine_of_another_speed_is_said_to_be_stale():
    slower = speed_drift_warning("lss", 10, ref(74.0), ref(160.0))
    assert "160 ms now against 74 ms" in slower and "(2.2x slower)" in slower
    assert "about 22 min instead of 10" in slower and "--retime" in slower
    assert "(1.9x faster)" in speed_drift_warning("lss", 10, ref(74.0), ref(39.0))
    assert speed_drift_warning("lss", 10, ref(74.0), ref(110.0)) is None  # 1.49x: within the drift
    assert speed_drift_warning("lss", 10, ref(74.0), ref(50.0)) is None
    assert speed_drift_warning("lss", 10, None, ref(160.0)) is None  # timed before references existed


def test_compare_warns_once_per_kept_warm_up_and_records_its_reference(monkeypatch, tmp_path):
    from bevkit.compare import budget as budget_module

    timing = {
        "machine": "cpu (Test CPU)",
        "seconds_per_step": {"train": 1.0},
        "stage_epochs": {"train": 4},
        "natural_steps_per_epoch": 90,
        "warmup": {"steps": 4, "timed_steps": 5, "per": "stage"},
        "reference": ref(74.0),
    }
    monkeypatch.setattr(budget_module, "_timing", lambda spec, *a: (timing, "budget/x.json"))
    monkeypatch.setattr(budget_module, "reference_matmul", lambda *a, **k: ref(160.0))
    said = []
    specs = build_grid("vehicle", ["lss"], "224x480", seeds=2)  # two seeds share one warm-up
    timed = time_budget_specs(specs, Budget(1.0), tmp_path, tmp_path, log=said.append)
    assert [m for m in said if "slower" in m] == [speed_drift_warning("lss", 1.0, ref(74.0), ref(160.0))]
    assert [t.budget["timing_reference"] for t in timed] == [ref(74.0)] * 2


def result_with_speeds(transform: str, evaluated_ms: float, trained_ms=(), warmup_ms=None, seed=0) -> dict:
    budget = {"setting": "steps", "steps": 600}
    if trained_ms:
        budget["training"] = {"reference_before": ref(trained_ms[0]), "reference_after": ref(trained_ms[1])}
    if warmup_ms:
        budget["timing_reference"] = ref(warmup_ms)
    result = make_result(transform, budget=budget, seed=seed)
    result["machine"] = {"reference": ref(evaluated_ms)}
    return result


def test_the_table_names_the_machine_speed_of_every_row_and_when_latencies_do_not_compare():
    table = vehicle_table(
        {
            "lss": [
                result_with_speeds("lss", 72.4, (73.0, 90.0), 74.0),
                result_with_speeds("lss", 80.6, seed=1),
            ],
            "simplebev": [result_with_speeds("simplebev", 75.2, (160.0, 75.0))],
        }
    )
    (line,) = [n for n in table.notes if n.startswith("machine speed")]
    assert line == (
        "machine speed (2048^3 fp32 matmul, best of 5): at evaluation lss 72-81 ms, simplebev 75 ms; "
        "in training 73-160 ms; at the time budget's warm-ups 74 ms"
    )
    slow = vehicle_table(
        {"lss": [result_with_speeds("lss", 72.0)], "cvt": [result_with_speeds("cvt", 110.0)]}
    )
    assert slow.notes[-1].endswith("; latencies measured more than 1.5x apart in speed do not compare")
    assert not [n for n in vehicle_table({"lss": [make_result()]}).notes if n.startswith("machine speed")]


def test_lss_reach_equals_a_brute_force_count_on_one_known_camera():
    from bevkit.transforms.lss import LSSConfig, LSSTransform, frustum_reach

    # One camera 1.5 m above the ground at ego x = 1, looking forward: camera z = ego x, camera
    # x = -ego y, camera y = -ego z. f = 100 px, a 200 x 100 image, principal point at its centre.
    # x0 = 1.2 keeps every cell centre off the image and depth boundaries (no float ties).
    f, W, H, cx, cy, height, x0 = 100.0, 200, 100, 100.0, 50.0, 1.5, 1.2
    K = torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    T[:3, 3] = torch.tensor([x0, 0.0, height])
    cameras = Cameras(K[None], T[None], image_hw=(H, W))
    grid = BEVGrid(x_bounds=(-50.0, 50.0), y_bounds=(-50.0, 50.0), resolution=1.0)
    notes = LSSTransform.table_notes(LSSConfig(), cameras, grid)

    reached = 0
    for row in range(100):
        for col in range(100):
            x, y = 50.0 - (row + 0.5), 50.0 - (col + 0.5)  # the cell centre, on the ground
            depth = x - x0
            if not 4.0 <= depth <= 45.0:
                continue
            u, v = f * (-y) / depth + cx, f * height / depth + cy
            reached += 0 <= u < W and 0 <= v < H
    share = 100.0 * reached / (100 * 100)
    assert reached > 0 and int(frustum_reach(cameras, grid, (4.0, 45.0)).sum()) == reached
    assert f"reaches {share:.1f} % of the BEV grid cells" in notes["reach"]
    assert "depth bins 4-45 m" in notes["reach"]


# ----------------------------------------------------------------------------- ablation rows
def test_ablation_rows_that_resolve_to_one_config_are_refused():
    specs = ablation_grid("splat2bev", "vehicle", overrides=["transform.distill=false"])
    with pytest.raises(CompareError) as err:
        check_distinct_rows(specs)
    assert "'Ours (full)' and 'w/o DINO'" in str(err.value) and "\n" not in str(err.value)
    check_distinct_rows(ablation_grid("splat2bev", "vehicle", seeds=2))  # 3 m = full: other tables


def test_without_a_teacher_w_o_dino_is_not_run_and_its_cells_say_why():
    specs = ablation_grid("splat2bev", "vehicle")
    full_spec, wo_dino = specs[0], specs[1]
    full = make_result("splat2bev", 0.3)
    full["transform_notes"] = {"distillation": "OFF: transform.distill=true but no transform.teacher_weights"}
    done = [GridRun(full_spec, full, Path("full.json"), "reused")]
    reason = _skip_reason(wo_dino, done)
    assert (
        "it would equal Ours (full), whose distillation is OFF" in reason and "teacher_weights=PATH" in reason
    )
    distils = {**full, "transform_notes": {"distillation": "on: DINOv2 vits14 teacher from t.pth"}}
    assert _skip_reason(wo_dino, [GridRun(full_spec, distils, Path("full.json"), "reused")]) is None
    assert _skip_reason(specs[2], done) is None  # w/o 3-stage needs nothing
    runs = [*done, GridRun(wo_dino, None, None, "skipped", error=reason)]
    modules = build_compare_tables(runs, [], ["vehicle"], [(224, 480)], ablation="splat2bev")[0]
    cell = next(r for r in modules.rows if r.label == "w/o DINO").cells[VEHICLE]
    assert cell.value is None and cell.missing == reason
    assert any(n.startswith(f"empty cell (-): {reason}") for n in modules.notes)


def test_compare_spells_out_the_synthetic_backbone_on_the_default_world(monkeypatch):
    """On the demo world "auto" means the synthetic stand-in: compare writes it out, so the run key
    differs from that of a random-backbone result measured before the stand-in existed."""
    monkeypatch.delenv("BEVKIT_DATA_ROOT", raising=False)
    default = build_grid(tasks="vehicle", transforms="lss")[0]
    assert "model.backbone.init=synthetic" in default.overrides
    before = [o for o in default.overrides if o != "model.backbone.init=synthetic"]
    assert run_key(config_to_dict(build_config(list(default.overrides)))) != run_key(
        config_to_dict(build_config(before))
    )
    for user in (
        ["data.root=/data/nuscenes"],
        ["model.backbone.init=random"],
        ["model.backbone.weights=/w.pt"],
    ):
        spec = build_grid(tasks="vehicle", transforms="lss", overrides=user)[0]
        assert not any(o.startswith("model.backbone.init=synthetic") for o in spec.overrides), user
    monkeypatch.setenv("BEVKIT_DATA_ROOT", "/data/nuscenes")
    assert "model.backbone.init=synthetic" not in build_grid(tasks="vehicle", transforms="lss")[0].overrides
