"""Splat2BEV's three stages through the real trainer on a tiny synthetic world: every stage
checkpoints, pre-training is reported (PSNR, AbsRel) with pictures and reference depth that the
trainer loads by itself, the run records that distillation is off, and a run interrupted in
``head`` resumes there."""

from __future__ import annotations

import json
import logging
import warnings

import pytest
import torch
from s2b_helpers import SMALL_CONFIG

from bevkit.config import build_config
from bevkit.train import trainer as trainer_mod
from bevkit.train.trainer import Trainer
from bevkit.transforms.splat2bev import transform as transform_mod


def _overrides(world, out, *extra) -> list[str]:
    small = [f"transform.{k}={json.dumps(v) if isinstance(v, list) else v}" for k, v in SMALL_CONFIG.items()]
    # fmt: off
    return [
        "transform=splat2bev", f"data.root={world}", "data.version=v1.0-bevkit-synth",
        "data.batch_size=1", "data.num_workers=0", "data.augment=false", "data.max_train_samples=1",
        "data.max_val_samples=1", "data.protocol.input_size=[64,96]", "model.bev_encoder.width=8",
        "model.backbone.out_channels=8", "data.grid.x_bounds=[-20,20]", "data.grid.y_bounds=[-20,20]",
        "train.tensorboard=false", "train.progress=false", f"train.out_dir={out}", *small,
        # One epoch (one step) per stage, whatever the CPU preset's schedule.
        "transform.pretrain_epochs=1", "transform.head_epochs=1", "transform.joint_epochs=1", *extra,
    ]
    # fmt: on


def _cfg(world, out, *extra):
    return build_config(_overrides(world, out, *extra))


def test_three_stages_report_pretraining_and_resume_inside_a_stage(tiny_world, tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(transform_mod, "_logged_notices", set())  # as in a fresh process
    caplog.set_level(logging.WARNING, logger="bevkit")
    cfg = _cfg(tiny_world, tmp_path / "run")
    logged: list[str] = []
    real = trainer_mod.compute_loss
    calls = {"n": 0}

    def interrupt_in_head(model_out, batch, objective, *rest):
        calls["n"] += 1
        # Step 1 is pretrain's only step; step 2 the head stage's, interrupted before its update.
        if calls["n"] == 2:
            raise KeyboardInterrupt
        if objective == "transform":
            # The trainer found the exact reference depth by itself (splat2bev wants it).
            assert "recon/depth_l1" in model_out.transform.losses
            assert float(model_out.transform.losses["recon/depth_l1"]) > 0
            # No L_BEV in pretrain: the trainer asked for no BEV, and Splat2BEV splatted none.
            assert model_out.preds == {} and model_out.transform.bev is None
        else:
            assert "vehicle" in model_out.preds and model_out.transform.bev is not None
        return real(model_out, batch, objective, *rest)

    monkeypatch.setattr(trainer_mod, "compute_loss", interrupt_in_head)
    with warnings.catch_warnings(record=True) as python_warnings:
        warnings.simplefilter("always")
        with pytest.raises(KeyboardInterrupt):
            Trainer(cfg, log=logged.append).fit()
        saved = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)
        assert (saved["stage"], saved["step"], saved["finished_stage"]) == ("head", 1, False)
        assert (tmp_path / "run" / "checkpoints" / "stage-pretrain.pt").is_file()

        monkeypatch.setattr(trainer_mod, "compute_loss", real)
        result = Trainer(cfg, log=logged.append).fit()

    assert result.steps == 3 and sorted(result.checkpoints) == ["head", "joint", "pretrain"]
    assert any("resuming" in m and "stage head" in m for m in logged), logged
    assert set(result.reports) == {"head", "joint"}  # pretrain's report came in the first run
    notes = json.loads((tmp_path / "run" / "notes.json").read_text())
    assert notes["distillation"].startswith("OFF") and result.notes == notes
    assert not any("distillation" in m for m in logged)  # said once, by the transform (below)
    # No teacher weights on this machine: the two runs of this process warn once, through logging only.
    warned = [r.getMessage() for r in caplog.records if "distillation" in r.getMessage()]
    assert len(warned) == 1 and "distillation is OFF" in warned[0], warned
    assert not [w for w in python_warnings if "distillation" in str(w.message)]
    pre = [m for m in logged if "after pretrain:" in m]
    assert len(pre) == 1 and all(f"recon/{k}" in pre[0] for k in ("psnr", "abs_rel", "gaussian_abs_rel"))
    for stage in ("pretrain", "head", "joint"):
        assert (tmp_path / "run" / "pictures" / stage / "bev.png").is_file()
    assert (tmp_path / "run" / "pictures" / "pretrain" / "reconstruction.png").is_file()
    assert set(result.metrics) == {"pretrain", "head", "joint"} and "vehicle" in result.metrics["joint"]


def test_an_oracle_geometry_run_trains_and_evaluates_with_reference_depth(tiny_world, tmp_path):
    """``transform.oracle_geometry=true`` through the trainer and ``bevkit eval``'s function: the
    evaluator loads reference depth for it (the forward pass is an error without), and the result
    names the geometry; the CPU memory probe gets the depth too."""
    from bevkit.eval.evaluate import evaluate_checkpoint

    cfg = _cfg(tiny_world, tmp_path / "run", "transform.oracle_geometry=true")
    result = Trainer(cfg, log=lambda m: None).fit()
    evaluation = evaluate_checkpoint(
        result.checkpoints["joint"], results_dir=tmp_path / "results", warmup=0, runs=1,
        preview_samples=0, progress=False,
    )  # fmt: skip
    assert "ORACLE" in evaluation.result["transform_notes"]["geometry"]
    assert evaluation.result["peak_memory_mb"] is not None


def test_skipping_the_bev_in_pretrain_changes_nothing_the_run_keeps(tiny_world, tmp_path, monkeypatch):
    """``pretrain`` runs with ``decode=False`` (no BEV splat, encoder or heads): the three stages end
    on the very weights and buffers of a run that decodes the BEV at every step, as before 2026-12-25
    (the frozen encoder and heads sit in eval mode, and the BEV side draws no random numbers)."""
    from bevkit.transforms.bev_model import BEVModel

    skipped = Trainer(_cfg(tiny_world, tmp_path / "skipped"), log=lambda m: None).fit()
    real_forward = BEVModel.forward
    asked: list[bool] = []

    def always_decode(self, batch, decode=True):
        asked.append(decode)
        return real_forward(self, batch)

    monkeypatch.setattr(BEVModel, "forward", always_decode)
    decoded = Trainer(_cfg(tiny_world, tmp_path / "decoded"), log=lambda m: None).fit()
    assert False in asked and True in asked  # pretrain asked to skip (and decoded here), head did not

    def state(result):
        return torch.load(result.checkpoints["joint"], weights_only=True)["model"]

    a, b = state(skipped), state(decoded)
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


def test_the_three_stages_train_under_two_ddp_ranks(tiny_world, tmp_path):
    """``torchrun --nproc_per_node=2``: DDP (find_unused_parameters) through a ``pretrain`` that
    decodes no BEV and the frozen-generator ``head`` stage, on 2 CPU processes."""
    import os
    import subprocess
    import sys

    overrides = _overrides(tiny_world, tmp_path / "ddp", "data.max_train_samples=2")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    proc = subprocess.run(
        [*cmd, "-m", "bevkit", "train", *overrides], env=env, capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "after pretrain:" in proc.stdout and "recon/gaussian_abs_rel" in proc.stdout
    assert (tmp_path / "ddp" / "checkpoints" / "stage-joint.pt").is_file()
