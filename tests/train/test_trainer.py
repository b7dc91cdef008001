"""The trainer through its public interface, on a tiny synthetic world."""

import csv

import pytest
import torch

from bevkit.config import ConfigError, build_config
from bevkit.train import trainer as trainer_mod
from bevkit.train.checkpoint import CheckpointError, load_checkpoint
from bevkit.train.trainer import Trainer, TrainingDiverged
from tests.interrupt import interrupted_at_call
from tests.tiny_run import tiny_overrides


def make_cfg(world, out, *extra):
    return build_config(tiny_overrides(world, out, *extra))


def read_losses(run_dir):
    with open(run_dir / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["split"] == "train" and r["name"] == "loss"]
    return [float(r["value"]) for r in rows]


def test_short_run_lowers_loss_and_writes_checkpoint(tiny_world, tmp_path):
    cfg = make_cfg(tiny_world, tmp_path / "run", "train.epochs=5")
    result = Trainer(cfg, log=lambda m: None).fit()
    losses = read_losses(tmp_path / "run")
    assert len(losses) == 10
    # Two samples, ten steps: the loss falls steadily (measured: 0.64 -> 0.47 over the first/last three).
    assert sum(losses[-3:]) / 3 < 0.85 * sum(losses[:3]) / 3, losses
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["step"] == 10 and ckpt["finished_stage"] and ckpt["transform"] == "lss"
    assert ckpt["protocol"]["min_visibility"] == 2
    assert "vehicle" in result.metrics["train"]
    assert (tmp_path / "run" / "checkpoints" / "stage-train.pt").is_file()


def test_resume_after_interrupt_matches_uninterrupted_run(tiny_world, tmp_path, monkeypatch):
    straight = make_cfg(tiny_world, tmp_path / "a", "train.epochs=2")
    Trainer(straight, log=lambda m: None).fit()

    cfg = make_cfg(tiny_world, tmp_path / "b", "train.epochs=2")
    with interrupted_at_call(monkeypatch, trainer_mod, "compute_loss"):
        Trainer(cfg, log=lambda m: None).fit()
    saved = torch.load(tmp_path / "b" / "checkpoints" / "last.pt", weights_only=True)
    assert saved["step"] == 2 and saved["epoch"] == 1 and saved["batch_in_epoch"] == 0
    result = Trainer(cfg, log=lambda m: None).fit()
    assert result.steps == 4
    a = torch.load(tmp_path / "a" / "checkpoints" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "checkpoints" / "last.pt", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], msg=f"weights differ at {k}")


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tiny_world, tmp_path, monkeypatch):
    cfg = make_cfg(tiny_world, tmp_path / "run", "train.epochs=3")
    real = trainer_mod.compute_loss
    calls = {"n": 0}

    def nan_in_second_epoch(*args, **kwargs):
        calls["n"] += 1
        loss, parts = real(*args, **kwargs)
        if calls["n"] == 3:
            loss = loss * float("nan")
            parts["loss"] = float("nan")
        return loss, parts

    monkeypatch.setattr(trainer_mod, "compute_loss", nan_in_second_epoch)
    with pytest.raises(TrainingDiverged, match="loss became nan.*Last good checkpoint"):
        Trainer(cfg, log=lambda m: None).fit()
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["epoch"] == 1
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())


def test_checkpoint_of_another_config_is_a_clear_error(tiny_world, tmp_path):
    cfg = make_cfg(tiny_world, tmp_path / "run", "train.epochs=1")
    Trainer(cfg, log=lambda m: None).fit()
    other = make_cfg(tiny_world, tmp_path / "run", "train.epochs=2", "model.bev_width=8")
    with pytest.raises(CheckpointError, match="another model configuration"):
        Trainer(other, log=lambda m: None).fit()
    with pytest.raises(CheckpointError, match="of transform 'lss', not 'simplebev'"):
        load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt", expect_transform="simplebev")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_validating_only_at_stage_ends_trains_the_same_weights_and_keeps_the_run_key(tiny_world, tmp_path):
    """``train.val_every=0`` (what compare uses) validates once, at the end, and ends at the very
    weights that validating every epoch gives; its result shares the run key of ``val_every=1``."""
    from bevkit.config import config_to_dict
    from bevkit.eval.results import run_key

    weights, validated = {}, {}
    for every in (1, 0, 2):
        out = tmp_path / f"every{every}"
        cfg = make_cfg(tiny_world, out, "train.epochs=3", f"train.val_every={every}")
        Trainer(cfg, log=lambda m: None).fit()
        weights[every] = torch.load(out / "checkpoints" / "last.pt", weights_only=True)["model"]
        with open(out / "metrics.csv") as f:
            validated[every] = sorted({int(r["epoch"]) for r in csv.DictReader(f) if r["split"] == "val"})
    assert validated == {1: [0, 1, 2], 0: [2], 2: [1, 2]}  # epochs 1-3, as logged from 0
    for name, value in weights[1].items():
        assert torch.equal(weights[0][name], value), name
    keys = {
        e: run_key(config_to_dict(make_cfg(tiny_world, tmp_path, f"train.val_every={e}"))) for e in (0, 1, 2)
    }
    assert keys[0] == keys[1] != keys[2]
    with pytest.raises(ConfigError, match="train.val_every=-1: give epochs, or 0 for stage ends only"):
        make_cfg(tiny_world, tmp_path, "train.val_every=-1")


def test_transform_hooks_notes_reports_and_reference_depth(tiny_world, tmp_path, monkeypatch):
    """The trainer calls run_notes once and after_stage at the end of each stage, on the whole
    validation split, and loads reference depth for a transform that wants it."""
    import json

    from bevkit.transforms.lss import LSSTransform

    calls = []

    def after_stage(self, stage_name, model, batches, out_dir=None):
        batches = list(batches)
        calls.append((stage_name, sum(b.batch_size for b in batches), [b.depth is not None for b in batches]))
        return {"report/value": 1.5}

    monkeypatch.setattr(LSSTransform, "wants_reference_depth", True, raising=False)
    monkeypatch.setattr(LSSTransform, "run_notes", lambda self: {"teacher": "OFF: no weights"})
    monkeypatch.setattr(LSSTransform, "after_stage", after_stage)
    monkeypatch.setattr(trainer_mod.Trainer, "validate", lambda self, *a: {})
    cfg = make_cfg(tiny_world, tmp_path / "run", "train.epochs=2")
    logged = []
    result = Trainer(cfg, log=logged.append).fit()

    assert calls == [("train", 2, [True, True])]  # once, after the last epoch, both val samples, with depth
    assert result.reports == {"train": {"report/value": 1.5}}
    assert result.notes == {"teacher": "OFF: no weights"}
    assert json.loads((tmp_path / "run" / "notes.json").read_text()) == {"teacher": "OFF: no weights"}
    # and in every checkpoint, so an eval result records the notes of the training run
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["notes"] == {"teacher": "OFF: no weights"}
    assert not any("teacher" in m for m in logged)  # in notes.json; a transform warns itself, once
    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["name"] == "report/value"]
    assert [(r["split"], float(r["value"])) for r in rows] == [("val", 1.5)]


def test_reference_depth_follows_the_transform_and_the_data(tiny_world, tmp_path, monkeypatch):
    from bevkit.config import resolve_depth_source
    from bevkit.transforms.lss import LSSTransform

    synth = "v1.0-bevkit-synth"
    assert resolve_depth_source(make_cfg(tiny_world, tmp_path), synth) is None
    assert resolve_depth_source(make_cfg(tiny_world, tmp_path, "data.depth_source=lidar"), synth) == "lidar"
    monkeypatch.setattr(LSSTransform, "wants_reference_depth", True, raising=False)
    assert resolve_depth_source(make_cfg(tiny_world, tmp_path), synth) == "exact"
    assert resolve_depth_source(make_cfg(tiny_world, tmp_path), "v1.0-trainval") == "lidar"
    assert resolve_depth_source(make_cfg(tiny_world, tmp_path, "data.depth_source=none"), synth) is None


def test_each_training_process_appends_its_steps_and_machine_speed_to_sessions_json(
    tiny_world, tmp_path, monkeypatch
):
    import json

    run = tmp_path / "run"
    cfg = make_cfg(tiny_world, run, "train.epochs=2")
    with interrupted_at_call(monkeypatch, trainer_mod, "compute_loss"):
        Trainer(cfg, log=lambda m: None).fit()
    assert not (run / "sessions.json").exists()  # an interrupted process records nothing
    earlier = {"from_step": 0, "to_step": 2, "note": "an earlier process's entry, kept"}
    (run / "sessions.json").write_text(json.dumps([earlier]))
    resumed = Trainer(cfg, log=lambda m: None).fit()
    noop = Trainer(cfg, log=lambda m: None).fit()
    sessions = json.loads((run / "sessions.json").read_text())
    # The resumed process trained steps 2-4 and is appended; a no-op resume adds no entry.
    assert sessions == [earlier, resumed.session]
    assert (resumed.session["from_step"], resumed.session["to_step"]) == (2, 4)
    assert (noop.session["from_step"], noop.session["to_step"]) == (4, 4)
    s = resumed.session
    assert s["machine"]["torch"] == torch.__version__
    for ref in (s["reference_before"], s["reference_after"]):
        assert ref["benchmark"] == "2048^3 fp32 matmul" and ref["best_ms"] > 0
    assert 0 < s["seconds"] and s["started_utc"].endswith("Z")


def test_a_runs_seconds_leave_out_its_set_up(tiny_world, tmp_path, monkeypatch):
    """Building the world or the stand-ins on first use is set-up, not the run's training time."""
    import time

    real = trainer_mod.resolve_init

    def slow_init(*args, **kwargs):
        time.sleep(2.0)  # a stand-in built on first use
        return real(*args, **kwargs)

    monkeypatch.setattr(trainer_mod, "resolve_init", slow_init)
    t0 = time.time()
    result = Trainer(make_cfg(tiny_world, tmp_path / "run"), log=lambda m: None).fit()
    wall = time.time() - t0
    assert 0 < result.seconds <= wall - 2.0
    assert result.session["seconds"] == pytest.approx(result.seconds, abs=0.1)


def test_an_unreadable_sessions_json_is_set_aside_not_lost(tmp_path):
    from bevkit.train.trainer import _earlier_sessions

    path = tmp_path / "sessions.json"
    assert _earlier_sessions(path) == []
    path.write_text('[{"from_step": 0, "to_step": 3}]')
    assert _earlier_sessions(path) == [{"from_step": 0, "to_step": 3}]
    path.write_text("{not json")
    assert _earlier_sessions(path) == []
    assert (tmp_path / "sessions.json.unreadable").read_text() == "{not json"
