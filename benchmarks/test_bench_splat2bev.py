"""Splat2BEV benchmarks on CPU (2 threads), nuScenes' calibrated six-camera rig at 224 x 480.

Run: .venv/bin/pytest benchmarks/test_bench_splat2bev.py --benchmark-enable -q

* The training step of each stage (``pretrain``, ``head``, ``joint``) of the whole BEVModel at the
  CPU preset (batch 2, as ``bevkit train`` runs it) and at the paper preset (batch 1: one sample of
  the paper's batch of 4; ViT-S/14, 128 candidates, 1/4-resolution cost volume). A step is
  forward, the stage's objective, backward and an AdamW step over the stage's parameter groups.
* Inference latency of Splat2BEV beside LSS and Simple-BEV behind the same backbone (the CPU
  preset's ``tiny``) and the same input, batch 1, under ``torch.no_grad``.
* The parts of a CPU-preset forward: generator, BEV splat, re-rendering the six views.

Peak memory (``extra_info["peak_rss_mb"]``) is the process's peak resident set over the timed
rounds, measured by resetting the kernel's high-water mark (``/proc/self/clear_refs``) before
them: model, optimiser state and batch included.
"""

from __future__ import annotations

import os
import warnings

import pytest
import torch
from bench_common import reset_peak_rss, rig_batch, status_mb

from bevkit.config import build_config, build_model
from bevkit.train.stages import configure_stage
from bevkit.train.trainer import compute_loss


def _model(preset: str, transform: str = "splat2bev", extra=()):
    # Random weights: timings do not depend on them, and "auto" would build the synthetic stand-ins.
    random_init = [
        "model.backbone.init=random",
        "transform.teacher_weights=null",
        "transform.monocular_weights=null",
    ]
    cfg = build_config([f"transform={transform}", f"preset={preset}", *random_init, *extra])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "distillation is OFF": no teacher weights on this machine
        return build_model(cfg), cfg


# The CPU preset's stages once per CPU rasteriser backend (the before and after of the compiled one).
STEP_CASES = [
    *[("cpu", stage, backend) for backend in ("torch", "numba") for stage in ("pretrain", "head", "joint")],
    ("paper", "pretrain", "auto"),
    ("paper", "head", "auto"),
    ("paper", "joint", "auto"),
]


@pytest.mark.parametrize(
    ("preset", "stage_name", "backend"), STEP_CASES, ids=[f"{p}-{s}-{b}" for p, s, b in STEP_CASES]
)
def test_bench_splat2bev_train_step(benchmark, preset, stage_name, backend):
    torch.manual_seed(0)
    model, cfg = _model(preset, extra=[f"transform.render_backend={backend}"])
    batch = rig_batch(2 if preset == "cpu" else 1)
    stage = {s.name: s for s in model.view_transform.stages()}[stage_name]
    optimizer = torch.optim.AdamW(configure_stage(model, stage))
    model.train()

    def step():
        out = model(batch, decode=stage.trains_bev)  # as the trainer runs it
        loss, _ = compute_loss(out, batch, stage.objective)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return out

    out = step()  # warm-up, also creates the optimiser state
    assert bool(out.transform.losses) == (stage_name == "pretrain")
    reset = reset_peak_rss()
    rounds = 3 if preset == "cpu" else 1
    benchmark.pedantic(step, rounds=rounds, iterations=1, warmup_rounds=0)
    benchmark.extra_info.update(
        preset=preset,
        stage=stage_name,
        render_backend=backend,
        batch=batch.batch_size,
        gaussians_per_sample=int(out.transform.aux["gaussian_depth"][0].numel()),
        peak_rss_mb=round(status_mb("VmHWM"), 1) if reset else None,
        trainable_params=sum(p.numel() for p in model.parameters() if p.requires_grad),
    )


@pytest.mark.parametrize("transform", ["lss", "simplebev", "splat2bev"])
def test_bench_inference_latency_beside_baselines(benchmark, transform):
    torch.manual_seed(0)
    model, _ = _model("cpu", transform)
    model.eval()
    batch = rig_batch(1)

    def forward():
        with torch.no_grad():
            return model(batch)

    forward()
    reset = reset_peak_rss()
    benchmark.pedantic(forward, rounds=3, iterations=1, warmup_rounds=0)
    benchmark.extra_info.update(
        transform=transform,
        backbone="tiny",
        input="6 x 224 x 480",
        batch=1,
        peak_rss_mb=round(status_mb("VmHWM"), 1) if reset else None,
        params=sum(p.numel() for p in model.parameters()),
    )


PART_CASES = ["generator", "bev_splat", "rerender"]


@pytest.mark.parametrize("part", PART_CASES)
def test_bench_splat2bev_forward_parts(benchmark, part):
    """Forward + backward of one part of a CPU-preset pre-training step (batch 2)."""
    torch.manual_seed(0)
    model, _ = _model("cpu")
    vt = model.view_transform
    batch = rig_batch(2)
    with torch.no_grad():
        inputs = model.transform_inputs(batch)
        frozen, _ = vt.generate(inputs)

    def leaf(t):
        return t.detach().clone().requires_grad_(True)

    def run():
        if part == "generator":
            gaussians, _ = vt.generate(inputs)
            loss = gaussians.means.sum() + gaussians.features.sum() + gaussians.opacities.sum()
        else:
            g = type(frozen)(
                leaf(frozen.means),
                leaf(frozen.covariances),
                leaf(frozen.opacities),
                leaf(frozen.colours),
                leaf(frozen.features),
                frozen.depth,
                frozen.grid_hw,
            )
            if part == "bev_splat":
                loss = vt.splat_bev(g).sum()
            else:
                r = vt.render_views(g, inputs, features=True)
                loss = r.colour.sum() + r.depth.sum()
        loss.backward()

    run()
    benchmark.pedantic(run, rounds=3, iterations=1, warmup_rounds=0)
    benchmark.extra_info.update(part=part, gaussians=int(frozen.means.shape[1]) * 2, cpu_count=os.cpu_count())
