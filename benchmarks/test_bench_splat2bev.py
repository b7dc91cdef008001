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

import numpy as np
import pytest
import torch

from bevkit.config import build_config
from bevkit.data.batch import Batch, TaskTargets
from bevkit.data.synthetic.rig import CAMERA_CHANNELS, camera_intrinsics, camera_to_ego
from bevkit.geometry import Cameras, crop_affine, pixel_centers, resize_affine
from bevkit.train.stages import configure_stage
from bevkit.train.trainer import build_model, compute_loss
from bevkit.transforms.splat2bev.report import transform_inputs


@pytest.fixture(autouse=True)
def two_threads():
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(previous)


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    return float("nan")


def rig_batch(batch: int, height: int = 224, width: int = 480, tasks=("vehicle",)) -> Batch:
    """Random images on nuScenes' rig, the exact depth of a flat ground plane, a few target cells."""
    scale = width / 1600
    A = crop_affine(0.0, 900 * scale - height) @ resize_affine(scale)
    K = np.stack([A @ camera_intrinsics(ch, 1600, 900) for ch in CAMERA_CHANNELS])
    T = np.stack([camera_to_ego(ch) for ch in CAMERA_CHANNELS])
    cams = Cameras(
        torch.tensor(K, dtype=torch.float32)[None].repeat(batch, 1, 1, 1),
        torch.tensor(T, dtype=torch.float32)[None].repeat(batch, 1, 1, 1),
        (height, width),
    )
    uv = pixel_centers(height, width)
    rays = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    rays_ego = torch.einsum(
        "bnij,bnjk,hwk->bnhwi", cams.cam_to_ego[..., :3, :3], torch.linalg.inv(cams.intrinsics), rays
    )
    depth = -cams.cam_to_ego[..., 2, 3][..., None, None] / rays_ego[..., 2].clamp_max(-1e-6)
    valid = (rays_ego[..., 2] < -1e-3) & (depth < 60)
    gen = torch.Generator().manual_seed(0)
    seg = torch.zeros(batch, 1, 200, 200)
    seg[:, :, 80:90, 95:100] = 1
    targets = {
        t: TaskTargets(
            seg=seg,
            visibility=(seg[:, 0] * 4).to(torch.uint8),
            center=seg.clone(),
            offset=torch.zeros(batch, 2, 200, 200),
            valid=torch.ones_like(seg, dtype=torch.bool),
        )
        for t in tasks
    }
    return Batch(
        images=torch.rand(batch, 6, 3, height, width, generator=gen),
        cameras=cams,
        ego_pose=torch.eye(4).expand(batch, 4, 4).clone(),
        targets=targets,
        depth=torch.where(valid, depth, torch.zeros_like(depth)).unsqueeze(2),
        depth_valid=valid.unsqueeze(2),
        sample_tokens=[f"bench{i}" for i in range(batch)],
    )


def _model(preset: str, transform: str = "splat2bev", extra=()):
    cfg = build_config([f"transform={transform}", f"preset={preset}", *extra])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "distillation is OFF": no teacher weights on this machine
        return build_model(cfg), cfg


STEP_CASES = [
    ("cpu", "pretrain"),
    ("cpu", "head"),
    ("cpu", "joint"),
    ("paper", "pretrain"),
    ("paper", "head"),
    ("paper", "joint"),
]


@pytest.mark.parametrize(("preset", "stage_name"), STEP_CASES, ids=[f"{p}-{s}" for p, s in STEP_CASES])
def test_bench_splat2bev_train_step(benchmark, preset, stage_name):
    torch.manual_seed(0)
    model, cfg = _model(preset)
    batch = rig_batch(2 if preset == "cpu" else 1)
    stage = {s.name: s for s in model.view_transform.stages()}[stage_name]
    optimizer = torch.optim.AdamW(configure_stage(model, stage))
    model.train()

    def step():
        out = model(batch)
        loss, _ = compute_loss(out, batch, stage.objective)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return out

    out = step()  # warm-up, also creates the optimiser state
    assert bool(out.transform.losses) == (stage_name == "pretrain")
    reset = _reset_peak()
    rounds = 3 if preset == "cpu" else 1
    benchmark.pedantic(step, rounds=rounds, iterations=1, warmup_rounds=0)
    benchmark.extra_info.update(
        preset=preset,
        stage=stage_name,
        batch=batch.batch_size,
        gaussians_per_sample=int(out.transform.aux["gaussian_depth"][0].numel()),
        peak_rss_mb=round(_peak_rss_mb(), 1) if reset else None,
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
    reset = _reset_peak()
    benchmark.pedantic(forward, rounds=3, iterations=1, warmup_rounds=0)
    benchmark.extra_info.update(
        transform=transform,
        backbone="tiny",
        input="6 x 224 x 480",
        batch=1,
        peak_rss_mb=round(_peak_rss_mb(), 1) if reset else None,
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
        inputs = transform_inputs(model, batch)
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
