"""DDP through the real entry point: ``torchrun --nproc_per_node=2 -m bevkit train`` on 2 CPU processes."""

import os
import subprocess
import sys

import torch

from bevkit.train.trainer import Trainer
from tests.tiny_run import tiny_overrides

from .test_trainer import make_cfg


def _params(path):
    state = torch.load(path, weights_only=True)["model"]
    # Batch-norm running statistics are per-rank buffers (DDP broadcasts rank 0's); compare parameters.
    return {k: v for k, v in state.items() if "running_" not in k and "num_batches_tracked" not in k}


def test_two_cpu_ranks_match_one_process_with_accumulation(tiny_world, tmp_path):
    ddp_dir = tmp_path / "ddp"
    common = tiny_overrides(tiny_world, ddp_dir, "train.epochs=2", "train.optimizer=sgd")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node=2",
            "-m",
            "bevkit",
            "train",
            *common,
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "vehicle IoU@0.5" in proc.stdout

    # SGD, not Adam: Adam's first steps are ~lr * sign(grad), which turns float noise in tiny
    # gradients into lr-sized differences; SGD keeps weight differences proportional to gradient ones.
    single = make_cfg(
        tiny_world, tmp_path / "single", "train.epochs=2", "train.accumulate=2", "train.optimizer=sgd"
    )
    Trainer(single, log=lambda m: None).fit()

    a = _params(ddp_dir / "checkpoints" / "last.pt")
    b = _params(tmp_path / "single" / "checkpoints" / "last.pt")
    assert a.keys() == b.keys()
    # float32 sums in another order (an all-reduce against accumulation) differ by up to 3.2e-6 on
    # some of these machines (2026-12-21); the tolerance is 1e-5, and a run that steps on every
    # micro-batch instead (the mistake this catches) must land well outside it.
    for k in a:
        torch.testing.assert_close(
            a[k], b[k], rtol=1e-4, atol=1e-5, msg=lambda m, k=k: f"rank-averaged weights differ at {k}: {m}"
        )
    unaccumulated = make_cfg(tiny_world, tmp_path / "unacc", "train.epochs=2", "train.optimizer=sgd")
    Trainer(unaccumulated, log=lambda m: None).fit()
    c = _params(tmp_path / "unacc" / "checkpoints" / "last.pt")
    assert max(float((a[k] - c[k]).abs().max()) for k in a) > 10 * 1e-5
    assert torch.load(ddp_dir / "checkpoints" / "last.pt", weights_only=True)["step"] == 2
