"""``run_compare`` through its real interface: two tiny transforms trained for a step on the tiny world."""

import csv
import io
import json
from pathlib import Path

import pytest
import torch

from bevkit.compare import ABLATIONS, CompareError, ablation_grid, build_grid, parse_sizes, run_compare
from bevkit.config import build_config
from bevkit.data.protocol import DataError
from bevkit.eval import plots
from bevkit.eval.evaluate import evaluate_checkpoint
from bevkit.eval.tables import ProtocolMismatchError
from bevkit.transforms.registry import UnknownTransformError

TINY = [
    "data.version=v1.0-bevkit-synth",
    "data.batch_size=2",
    "data.num_workers=0",
    "data.augment=false",
    "model.bev_encoder.width=16",
    "model.backbone.out_channels=16",
    "data.grid.x_bounds=[-25,25]",
    "data.grid.y_bounds=[-25,25]",
    "train.tensorboard=false",
    "data.max_val_samples=2",
]


@pytest.fixture(scope="module")
def setup(tiny_world, tmp_path_factory):
    base = tmp_path_factory.mktemp("compare")
    kwargs = dict(
        tasks="vehicle,ped,lane",
        transforms="lss,simplebev",
        sizes="96x160",
        epochs=1,
        max_steps_per_epoch=1,
        overrides=[f"data.root={tiny_world}", *TINY],
        results_dir=base / "results",
        runs_dir=base / "runs",
        warmup=0,
        runs=1,
        measure_memory=False,
        preview_samples=1,
    )
    messages = []
    first = run_compare(**kwargs, progress=True, log=messages.append)
    return kwargs, first, messages


def read_results(results_dir):
    return {
        json.loads(p.read_text())["transform"]: json.loads(p.read_text()) for p in results_dir.glob("*.json")
    }


def test_compare_trains_evaluates_and_renders_every_format(setup):
    kwargs, res, messages = setup
    assert [(r.spec.transform, r.action) for r in res.runs] == [("lss", "trained"), ("simplebev", "trained")]
    assert any("training in" in m for m in messages) and any("evaluating" in m for m in messages)
    out = kwargs["results_dir"] / "compare"
    for name in (
        "tables.txt",
        "tables.md",
        "tables.csv",
        "tables.tex",
        "compare.json",
        "predictions.png",
        "iou_bars.png",
        "iou_vs_latency.png",
        "reliability.png",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
        assert res.files[name] == out / name
    assert (out / "tables.txt").read_text() == res.terminal + "\n" or (
        out / "tables.txt"
    ).read_text() == res.terminal
    assert [t.name for t in res.tables] == ["vehicle", "pedestrian", "lane"]

    # Every measured cell equals the result file it came from, read back independently with json.
    results = read_results(kwargs["results_dir"])
    rows = list(csv.DictReader(io.StringIO((out / "tables.csv").read_text())))
    iou_rows = [
        r for r in rows if r["kind"] == "iou" and r["block"] == "measured" and r["input_size"] == "96x160"
    ]
    assert {r["row"] for r in iou_rows} == {"lss", "simplebev"} and len(iou_rows) == 2 * (2 + 1 + 1)
    for r in iou_rows:
        v = results[r["row"]]["iou"][r["task"]][f"min_vis={r['min_visibility']}"]["iou@0.5"]
        assert (r["value"] == "") if v is None else float(r["value"]) == pytest.approx(100 * v, abs=1e-4)
    params = {r["row"]: float(r["value"]) for r in rows if r["kind"] == "params" and r["table"] == "vehicle"}
    assert params == {k: pytest.approx(v["params"] / 1e6) for k, v in results.items()}
    # The best mark sits on the extreme of every column with two different values.
    for col in {(r["table"], r["column_group"], r["column"]) for r in rows if r["block"] == "measured"}:
        cells = [
            r for r in rows if (r["table"], r["column_group"], r["column"]) == col and r["display"] != "-"
        ]
        if len(cells) < 2 or len({c["display"] for c in cells}) == 1:
            assert not any(c["best"] == "1" for c in cells)
            continue
        values = [float(c["display"]) for c in cells]
        extreme = min(values) if cells[0]["kind"] != "iou" else max(values)
        assert {c["row"] for c in cells if c["best"] == "1"} == {
            c["row"] for c, v in zip(cells, values, strict=True) if v == extreme
        }
    # The vehicle table keeps the paper's 224x480 and 448x800 columns and says why they are empty.
    text = (out / "tables.txt").read_text()
    assert "empty cell (-): no result at 224x480 (lss, simplebev)" in text
    assert "bevkit compare --sizes 96x160,224x480,448x800" in text
    md, tex = (out / "tables.md").read_text(), (out / "tables.tex").read_text()
    assert md.count("### ") == 3 and tex.count("\\begin{tabular}") == 3 and "**" in md and "\\textbf{" in tex
    manifest = json.loads((out / "compare.json").read_text())
    assert [r["action"] for r in manifest["runs"]] == ["trained", "trained"] and manifest["wall_seconds"] > 0


def test_a_second_compare_reuses_the_results(setup):
    kwargs, first, _ = setup
    again = run_compare(**kwargs, progress=False, log=lambda m: None)
    assert [r.action for r in again.runs] == ["reused", "reused"]
    assert [r.result_path for r in again.runs] == [r.result_path for r in first.runs]
    assert again.terminal == first.terminal


def test_a_result_older_than_a_declared_fix_is_trained_again(setup, tmp_path, monkeypatch):
    """A transform that declares its results before a fix stale (Splat2BEV's generator bug) gets
    them retrained, from scratch; a result made after the fix is reused."""
    import shutil

    from bevkit.transforms.lss import LSSTransform

    kwargs, first, _ = setup
    kwargs = dict(kwargs, results_dir=tmp_path / "results", runs_dir=tmp_path / "runs")
    shutil.copytree(setup[0]["results_dir"], kwargs["results_dir"])
    shutil.copytree(setup[0]["runs_dir"], kwargs["runs_dir"])
    lss_before = next(r for r in first.runs if r.spec.transform == "lss").result["created"]
    monkeypatch.setattr(LSSTransform, "results_stale_before", ("2999-01-01T00:00:00+00:00", "a test's bug"))
    messages = []
    again = run_compare(**kwargs, progress=False, log=messages.append)
    assert [(r.spec.transform, r.action) for r in again.runs] == [("lss", "trained"), ("simplebev", "reused")]
    assert any(
        "not reusing" in m and "lss's results before 2999-01-01" in m and "a test's bug" in m
        for m in messages
    )
    lss = next(r for r in again.runs if r.spec.transform == "lss")
    assert lss.result["created"] >= lss_before and lss.result["checkpoint"]["step"] == 1  # trained anew
    monkeypatch.setattr(LSSTransform, "results_stale_before", ("2000-01-01T00:00:00+00:00", "long fixed"))
    assert [r.action for r in run_compare(**kwargs, progress=False, log=lambda m: None).runs] == [
        "reused",
        "reused",
    ]


def test_compare_refuses_mismatched_protocols_unless_asked_to_footnote(setup, tmp_path):
    kwargs, first, _ = setup
    lss = next(r for r in first.runs if r.spec.transform == "lss")
    # The same checkpoint evaluated under another vehicle class set: a real result of another protocol.
    other = evaluate_checkpoint(
        lss.result["checkpoint"]["path"],
        ["data.protocol.vehicle_classes=cvt"],
        results_dir=tmp_path,
        warmup=0,
        runs=1,
        measure_memory=False,
        preview_samples=0,
        progress=False,
    )
    args = {**kwargs, "transforms": "lss", "out_dir": tmp_path / "out"}
    with pytest.raises(ProtocolMismatchError) as err:
        run_compare(**args, include=[other.path], progress=False, log=lambda m: None)
    assert "vehicle_classes" in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "out" / "tables.md").exists()
    res = run_compare(
        **args,
        include=[other.path],
        allow_mixed_protocols=True,
        pictures=False,
        progress=False,
        log=lambda m: None,
    )
    md = (tmp_path / "out" / "tables.md").read_text()
    assert (
        "<sup>a</sup>" in md and "measured under a different protocol: protocol.vehicle_classes='cvt'" in md
    )
    assert [r.label for r in res.tables[0].rows] == ["lss", f"lss ({other.path.name})"]


def test_reported_block_is_separate_and_labelled(setup, tmp_path):
    kwargs, _, _ = setup
    res = run_compare(
        **{**kwargs, "out_dir": tmp_path}, reported=True, pictures=False, progress=False, log=lambda m: None
    )
    md = (tmp_path / "tables.md").read_text()
    vehicle_md = md.split("### ")[1]
    measured_at, label_at = vehicle_md.index("| lss |"), vehicle_md.index("*Reported (published nuScenes")
    assert measured_at < label_at < vehicle_md.index("| Splat2BEV | - | 39.6 | 42.7 | - | 44.6 | 48.2 |")
    for table in res.tables:
        assert table.reported_rows and {r.block for r in table.reported_rows} == {"reported"}
        assert not any(c.best for r in table.reported_rows for c in r.cells.values())
        assert {r.label for r in table.rows} == {"lss", "simplebev"}
    rows = list(csv.DictReader(io.StringIO((tmp_path / "tables.csv").read_text())))
    reported = [r for r in rows if r["block"] == "reported"]
    assert reported and all(r["best"] == "0" for r in reported)
    assert {r["row"] for r in reported if r["table"] == "lane"} == {
        "BEVFormer",
        "PETRv2",
        "M2BEV",
        "MatrixVT",
        "PointBeV",
        "Splat2BEV",
    }


def test_bad_input_is_a_clear_one_line_error(tmp_path):
    with pytest.raises(UnknownTransformError) as err:
        run_compare(transforms="lss,simplbev", results_dir=tmp_path, progress=False)
    assert "simplbev" in str(err.value) and "simplebev" in str(err.value) and "lss" in str(err.value)
    with pytest.raises(DataError, match="unknown task"):
        build_grid("vehicle,cars", ["lss"])
    with pytest.raises(CompareError, match="compare sets task= itself"):
        build_grid("vehicle", ["lss"], overrides=["task=lane"])
    with pytest.raises(CompareError, match="is not HxW"):
        parse_sizes("224by480")
    with pytest.raises(CompareError, match="no ablations are defined for 'lss'"):
        run_compare(ablation="lss", results_dir=tmp_path, progress=False)
    for exc in (UnknownTransformError, DataError, CompareError):
        assert issubclass(exc, Exception)


def test_grid_shares_one_budget_across_transforms():
    specs = build_grid(
        "vehicle,ped", ["lss", "simplebev"], "224x480,448x800", epochs=3, overrides=["data.root=/d"]
    )
    assert [(s.transform, s.input_size) for s in specs] == [
        ("lss", (224, 480)),
        ("lss", (448, 800)),
        ("simplebev", (224, 480)),
        ("simplebev", (448, 800)),
    ]
    cfgs = [build_config(list(s.overrides)) for s in specs]
    assert {(c.train.epochs, c.data.root, c.task, c.model.backbone.name) for c in cfgs} == {
        (3, "/d", "vehicle,pedestrian", "tiny")
    }
    per_task = build_grid("vehicle,ped", ["lss"], "224x480", per_task=True)
    assert [s.tasks for s in per_task] == [("vehicle",), ("pedestrian",)]


def test_ablation_grid_is_the_papers_and_every_variant_is_a_valid_config():
    specs = ablation_grid("splat2bev", "vehicle,ped,lane", (224, 480), epochs=1)
    assert (
        [s.variant for s in specs]
        == [v.variant for v in ABLATIONS["splat2bev"]]
        == ["full", "wo_dino", "wo_3stage", "wo_joint", "height_0", "height_3", "height_5"]
    )
    cfgs = {s.variant: build_config(list(s.overrides)) for s in specs}
    assert cfgs["wo_dino"].transform.distill is False and cfgs["full"].transform.distill is True
    assert cfgs["wo_3stage"].train.stages == ["pretrain", "joint"] and cfgs["full"].train.stages is None
    assert [cfgs[f"height_{h}"].transform.bev_camera_height for h in (0, 3, 5)] == [0.0, 3.0, 5.0]
    assert cfgs["height_3"] == cfgs["full"]  # the default height: one run serves both rows
    assert next(s for s in specs if s.variant == "wo_joint").checkpoint == "head"


def test_keep_going_shows_a_failed_run_as_empty_cells_with_its_error(tiny_world, tmp_path):
    # Zero training samples: the trainer refuses them; the run fails before any step.
    kwargs = dict(
        tasks="vehicle",
        transforms="lss",
        sizes="96x160",
        epochs=1,
        max_steps_per_epoch=1,
        overrides=[f"data.root={tiny_world}", *TINY, "data.max_train_samples=0"],
        results_dir=tmp_path / "results",
        runs_dir=tmp_path / "runs",
        measure_memory=False,
        progress=False,
        log=lambda m: None,
    )
    with pytest.raises(DataError, match="max_samples"):
        run_compare(**kwargs)
    res = run_compare(**kwargs, keep_going=True)
    assert [r.action for r in res.runs] == ["failed"] and "max_samples" in res.runs[0].error
    cell = res.tables[0].rows[0].cells["vehicle/96x160/min_vis=1"]
    assert cell.value is None and cell.missing.startswith("run failed: DataError")
    assert "empty cell (-): run failed: DataError" in res.terminal
    assert json.loads((tmp_path / "results" / "compare" / "compare.json").read_text())["runs"][0]["error"]


@pytest.mark.slow
def test_splat2bev_ablation_runs_end_to_end_in_the_papers_layout(tiny_world, tmp_path):
    overrides = [
        f"data.root={tiny_world}",
        *TINY,
        "data.max_val_samples=1",
        "transform.pretrain_epochs=1",
        "transform.head_epochs=1",
        "transform.joint_epochs=1",
    ]
    res = run_compare(
        tasks="vehicle,ped,lane",
        ablation="splat2bev",
        sizes="96x160",
        epochs=1,
        max_steps_per_epoch=1,
        overrides=overrides,
        results_dir=tmp_path / "results",
        runs_dir=tmp_path / "runs",
        warmup=0,
        runs=1,
        measure_memory=False,
        preview_samples=1,
        progress=False,
        reported=True,
        log=lambda m: None,
    )
    actions = {r.spec.variant: r.action for r in res.runs}
    assert (
        actions["wo_joint"] == "evaluated" and actions["height_3"] == "reused"
    )  # no extra training for either
    # Without a teacher the full run does not distil: w/o DINO would be the same run, so it is not run.
    full_distils = res.runs[0].result["transform_notes"]["distillation"].startswith("on")
    assert actions["wo_dino"] == ("trained" if full_distils else "skipped")
    assert all(a == "trained" for v, a in actions.items() if v not in ("wo_joint", "height_3", "wo_dino"))
    joint = {r.spec.variant: r.result["checkpoint"] for r in res.runs if r.result is not None}
    assert joint["wo_joint"]["stage"] == "head" and joint["full"]["stage"] == "joint"
    modules, height = res.tables
    assert [r.label for r in modules.rows] == ["Ours (full)", "w/o DINO", "w/o 3-stage", "w/o joint"]
    if not full_distils:  # the row is there, its cells say why it was not run
        assert "it would equal Ours (full), whose distillation is OFF" in res.terminal
    assert [r.label for r in height.rows] == ["0 m", "3 m", "5 m"]
    assert (tmp_path / "results" / "ablation-splat2bev" / "tables.tex").is_file()


def test_a_task_the_dataset_has_no_targets_for_stops_compare_before_training(tiny_world, tmp_path):
    import shutil

    world = tmp_path / "no_maps"
    shutil.copytree(
        tiny_world, world, ignore=shutil.ignore_patterns("expansion")
    )  # a world without map layers
    with pytest.raises(DataError) as err:
        run_compare(
            tasks="vehicle,lane",
            transforms="lss",
            sizes="96x160",
            overrides=[f"data.root={world}", *TINY],
            results_dir=tmp_path / "results",
            runs_dir=tmp_path / "runs",
            progress=False,
            log=lambda m: None,
        )
    assert "map expansion file" in str(err.value) and "drop the map tasks ['lane']" in str(err.value)
    assert "\n" not in str(err.value) and not (tmp_path / "runs").exists()


# ----------------------------------------------------------------------------- seeds, rules, budgets
def test_seeds_are_runs_of_their_own_and_complete_a_grid_in_pieces(setup, tmp_path, monkeypatch):
    kwargs, first, _ = setup
    args = {**kwargs, "transforms": "lss", "out_dir": tmp_path, "pictures": False, "log": lambda m: None}
    res = run_compare(**args, seeds=2, progress=False)
    # Seed 0 is the run of the single-seed compare, reused; seed 1 is a new run with its own key.
    assert [(r.spec.seed, r.action) for r in res.runs] == [(0, "reused"), (1, "trained")]
    lss0 = next(r for r in first.runs if r.spec.transform == "lss")
    assert res.runs[0].result_path == lss0.result_path
    seed0, seed1 = (r.result for r in res.runs)
    assert seed0["config"]["run_key"] != seed1["config"]["run_key"]
    assert res.runs[0].result_path != res.runs[1].result_path
    w0, w1 = (torch.load(r["checkpoint"]["path"], weights_only=True)["model"] for r in (seed0, seed1))
    assert Path(seed0["checkpoint"]["path"]).parent != Path(seed1["checkpoint"]["path"]).parent
    assert any(not torch.equal(w0[k], w1[k]) for k in w0 if w0[k].is_floating_point())
    # The cell is the mean and sample std of the two results, by hand.
    a, b = (100 * r["iou"]["vehicle"]["min_vis=1"]["iou@0.5"] for r in (seed0, seed1))
    cell = res.tables[0].rows[0].cells["vehicle/96x160/min_vis=1"]
    assert cell.n == 2 and cell.value == pytest.approx((a + b) / 2)
    assert cell.std == pytest.approx(abs(a - b) / 2**0.5)
    manifest = json.loads((tmp_path / "compare.json").read_text())
    assert [r["seed"] for r in manifest["runs"]] == [0, 1] and manifest["command"]["seeds"] == 2
    for run in manifest["runs"]:  # names relative to the output folder, never absolute
        assert not Path(run["result"]).is_absolute() and (tmp_path / run["result"]).resolve().is_file()
    again = run_compare(**args, seeds=2, progress=False)
    assert [r.action for r in again.runs] == ["reused", "reused"]
    # The charts get every seed's result of a row, to draw the mean ± std of the cell above.
    drawn = {}
    monkeypatch.setattr(plots, "plot_iou_bars", lambda rows, tasks, path, **kw: drawn.update(rows) or path)
    run_compare(**{**args, "pictures": True}, seeds=2, progress=False)
    assert [r["config"]["run_key"] for r in drawn["lss"]] == [r["config"]["run_key"] for r in (seed0, seed1)]


def test_a_result_records_its_rule_budget_and_lss_reach_is_noted(setup):
    _, first, _ = setup
    result = first.runs[0].result
    budget = result["budget"]
    assert result["threshold_rule"]["name"] == "fixed" and {k: budget[k] for k in ("setting", "steps")} == {
        "setting": "steps",
        "steps": 1,
    }
    # Compare trained the run: its steps, minutes and the machine's speed before and after them.
    training = budget["training"]
    assert training["steps"] == 1 and training["minutes"] >= 0
    for when in ("reference_before", "reference_after"):
        assert training[when]["benchmark"] == "2048^3 fp32 matmul" and training[when]["best_ms"] > 0
    assert result["machine"]["reference"]["benchmark"] == "2048^3 fp32 matmul"
    assert "machine speed (2048^3 fp32 matmul, best of 5): at evaluation lss " in first.terminal
    entry = result["iou"]["vehicle"]["min_vis=1"]
    assert entry["rule"] == {"threshold": 0.5, "iou": entry["iou@0.5"]}
    assert "equal steps (1)" in first.tables[0].title and "threshold: fixed 0.5" in first.tables[0].title
    assert "lss: reach: its frustum (depth bins 4-45 m) reaches" in first.terminal
    assert "simplebev: reach" not in first.terminal


def test_best_val_comes_from_the_fixed_results_counts_and_never_mixes_with_them(setup, tmp_path):
    from bevkit.eval.results import pick_threshold

    kwargs, first, _ = setup
    args = {**kwargs, "out_dir": tmp_path, "pictures": False, "progress": False, "log": lambda m: None}
    res = run_compare(**args, threshold_rule="best-val")
    assert [r.action for r in res.runs] == ["derived", "derived"]  # no new evaluation
    for run, fixed in zip(res.runs, first.runs, strict=True):
        assert run.result_path.name == fixed.result_path.name.replace(".json", "-best_val.json")
        assert run.result_path.is_file() and run.result["threshold_rule"]["name"] == "best-val"
        counts = json.loads(fixed.result_path.read_text())["counts"]["vehicle"]["min_vis=2"]
        ious = {}
        for t in (0.4, 0.45, 0.5):  # by hand: the best IoU over the three candidates
            c = counts[f"iou@{t:g}"]
            union = c["tp"] + c["fp"] + c["fn"]
            ious[t] = c["tp"] / union if union else None
        assert pick_threshold(counts, "best-val")[1] == (
            None if all(v is None for v in ious.values()) else max(v for v in ious.values() if v is not None)
        )
        assert (
            run.result["iou"]["vehicle"]["min_vis=2"]["rule"]["iou"] == pick_threshold(counts, "best-val")[1]
        )
    assert "threshold: best-val" in res.tables[0].title
    with pytest.raises(CompareError, match="different threshold rules"):
        run_compare(
            **{**args, "transforms": "lss"}, threshold_rule="best-val", include=[first.runs[1].result_path]
        )


def test_a_time_budget_times_a_real_warm_up_once(tiny_world, tmp_path, monkeypatch):
    from bevkit.compare import budget as budget_module

    overrides = [f"data.root={tiny_world}", *TINY, "data.batch_size=1"]
    (spec,) = build_grid("vehicle", ["lss"], "96x160", overrides=overrides)
    (timed,) = budget_module.time_budget_specs(
        [spec], budget_module.Budget(10), tmp_path / "results", tmp_path / "runs", log=lambda m: None
    )
    (file,) = (tmp_path / "results" / "budget").glob("*.json")
    timing = json.loads(file.read_text())
    # 6 batches in the epoch: the first 4 warm up, the 2 after them are timed.
    assert timing["warmup"] == {"steps": 4, "timed_steps": 2, "per": "stage"}
    assert timing["stage_epochs"] == {"train": 4} and timing["natural_steps_per_epoch"] == 6  # 6 samples
    assert timing["reference"]["benchmark"] == "2048^3 fp32 matmul" and timing["reference"]["best_ms"] > 0
    per_step = timing["seconds_per_step"]["train"]
    assert per_step > 0 and list((tmp_path / "runs").iterdir()) == []  # the scratch run is gone
    # 10 min over 4 epochs of one stage, at most an epoch's 6 batches, more epochs if they hold
    # more, by hand.
    scale = -(-int(600 // (4 * per_step)) // 6)
    steps = min(int(600 // (4 * scale * per_step)), 6)
    cfg = build_config(list(timed.overrides))
    assert (cfg.train.max_steps_per_epoch, cfg.train.epochs_scale) == (steps, scale)
    assert timed.budget["seconds_per_step"] == {"train": per_step} and timed.budget["timing"] == (
        f"budget/{file.name}"
    )
    assert timed.budget["timing_reference"] == timing["reference"]
    # A later compare on this machine reads the timing: same steps, same run keys.
    monkeypatch.setattr(budget_module, "_time_warmup", lambda *a: pytest.fail("timed again"))
    (again,) = budget_module.time_budget_specs(
        [spec], budget_module.Budget(10), tmp_path / "results", tmp_path / "runs", log=lambda m: None
    )
    assert again.overrides == timed.overrides
    # --retime measures again, once per config (two seeds share one timing), and replaces the kept one.
    calls = []

    def warm_up_again(overrides, runs_dir, log):
        calls.append(overrides)
        kept = {k: timing[k] for k in ("stage_epochs", "natural_steps_per_epoch", "warmup")}
        return {**kept, "seconds_per_step": {"train": 2 * per_step}}

    monkeypatch.setattr(budget_module, "_time_warmup", warm_up_again)
    two_seeds = build_grid("vehicle", ["lss"], "96x160", overrides=overrides, seeds=2)
    retimed = budget_module.time_budget_specs(
        two_seeds,
        budget_module.Budget(10),
        tmp_path / "results",
        tmp_path / "runs",
        log=lambda m: None,
        retime=True,
    )
    assert len(calls) == 1 and [f.name for f in (tmp_path / "results" / "budget").iterdir()] == [file.name]
    assert json.loads(file.read_text())["seconds_per_step"] == {"train": 2 * per_step}
    assert [r.budget["seconds_per_step"] for r in retimed] == [{"train": 2 * per_step}] * 2


@pytest.mark.slow
def test_a_time_budget_compare_records_the_budget_and_names_it_in_the_header(tiny_world, tmp_path):
    res = run_compare(
        tasks="vehicle",
        transforms="lss,simplebev",
        sizes="96x160",
        budget="time=1",
        overrides=[f"data.root={tiny_world}", *TINY, "data.batch_size=1", "train.epochs=1"],
        results_dir=tmp_path / "results",
        runs_dir=tmp_path / "runs",
        warmup=0,
        runs=1,
        measure_memory=False,
        pictures=False,
        progress=False,
        log=lambda m: None,
    )
    for run in res.runs:
        budget = run.result["budget"]
        assert budget["setting"] == "time=1min" and budget["steps"] == budget["planned_steps"]
        assert run.result["config"]["settings"]["train"]["max_steps_per_epoch"] == budget["steps_per_epoch"]
    assert "budget: equal time (1 min on cpu" in res.tables[0].title
    assert "lss: time budget:" in res.terminal and "simplebev: time budget:" in res.terminal


def test_a_row_names_its_transform_overrides_and_the_label_replaces_them():
    overrides = ["data.root=/d", "transform.loss_gaussian_depth=1", "transform.teacher_weights=/w/dino.pth"]
    (spec,) = build_grid("vehicle", ["splat2bev"], "224x480", overrides=overrides)
    assert spec.label == "splat2bev [loss_gaussian_depth=1, teacher_weights=dino.pth]"
    (plain,) = build_grid("vehicle", ["splat2bev"], "224x480", overrides=["data.root=/d"])
    assert plain.label == "splat2bev"  # trunk and data overrides are every row's: not in the name
    (named,) = build_grid("vehicle", ["splat2bev"], "224x480", overrides=overrides, label=" depth term ")
    assert named.label == "splat2bev (depth term)"
    assert named.overrides == spec.overrides  # a name changes the table, never the run
    with pytest.raises(CompareError, match="--label is empty"):
        build_grid("vehicle", ["lss"], label=" ")


def test_a_labelled_compare_reuses_the_runs_and_names_its_rows(setup, tmp_path):
    kwargs, first, _ = setup
    again = run_compare(**kwargs, label="same runs", out_dir=tmp_path, progress=False, log=lambda m: None)
    assert [r.action for r in again.runs] == ["reused", "reused"]
    rows = {row.label for table in again.tables for row in table.rows}
    assert rows == {"lss (same runs)", "simplebev (same runs)"}
    manifest = json.loads((tmp_path / "compare.json").read_text())
    assert manifest["command"]["label"] == "same runs"
    assert {r["label"] for r in manifest["runs"]} == rows
    with pytest.raises(CompareError, match="an ablation's rows are its variants"):
        run_compare(ablation="splat2bev", label="x", results_dir=tmp_path, progress=False)
