"""View-transform benchmarks on CPU (2 threads), nuScenes' real camera rig at 224x480 (and 448x800).

Run: .venv/bin/pytest benchmarks/test_bench_transforms.py --benchmark-enable -q

* LSS lift-splat (geometry + lift + pooling, backbone excluded; 6 cameras, D = 41, C = 64,
  200 x 200): bevkit's ``voxel_pool`` with its compiled interval pooling (``bevkit``) and with its
  torch ``index_add_`` pooling (``bevkit_torch``), against a straightforward re-implementation of
  the original "cumsum trick" (sort by cell rank, cumsum, keep boundaries, custom backward).
* Simple-BEV lifting (200 x 8 x 200 voxels, C = 128 at stride 8, 6 cameras, masked mean, Z into
  channels): bevkit's sparse operator against the straightforward ``grid_sample`` of every voxel
  in every camera.
* The same two on a new rig every call (``test_bench_lifting_on_a_new_rig_each_call``): what
  training with camera augmentation costs them, their per-rig caches never hitting.
* PointBeV's per-batch sampling operator, from the torch builder and the compiled one
  (``test_bench_pointbev_operator_build``).
* Every registered transform (plugins included) behind the same backbone at 224x480, batch 1:
  the transform's forward latency and peak memory, the whole BEVModel's, and the training-step
  time of the whole BEVModel.

Peak memory (``extra_info["peak_mb"]``) is measured in a fresh process per case, see
:func:`fresh_process_peak_mb`: what one run adds to the resident set, inputs and weights excluded.

On a busy machine, ``python benchmarks/test_bench_transforms.py --cpu-time [CASE ...]`` prints
the single-thread process CPU time of the lifting cases (or of the named ``CASES`` keys such as
``forward|lss`` or ``train|simplebev``), which waiting for a core does not inflate.
"""

from __future__ import annotations

import gc
import itertools
import json
import os
import subprocess
import sys
import time
import warnings

import pytest
import torch
from bench_common import nuscenes_rig, reset_peak_rss, rig_batch, status_mb

from bevkit.geometry import BEVGrid, Cameras
from bevkit.losses.bev import bev_loss
from bevkit.transforms import available_transforms, build_bev_model
from bevkit.transforms import lss as lss_module
from bevkit.transforms.lss import depth_bins, voxel_pool
from bevkit.transforms.registry import _module_findable
from bevkit.transforms.simplebev import lift_voxels, voxel_centers

GRID = BEVGrid()  # 200 x 200 cells of 0.5 m, z in [-5, 3] m
LSS_SIZES = {"224x480": ((224, 480), (14, 30)), "448x800": ((448, 800), (28, 50))}  # LSS's stride 16


# ----------------------------------------------------------------------------- helpers
def fresh_process_peak_mb(case: str) -> float:
    """Peak memory in MB (2**20 bytes) that one run of ``case`` adds, measured in a fresh process.

    The child builds the case's inputs, reads its resident set, resets the peak counter
    (``/proc/self/clear_refs``), runs the case once and reports ``VmHWM`` minus that resident
    set: every temporary and output of the run, inputs and weights excluded. glibc is told to
    serve every block over 64 kB by ``mmap``, so freed tensors leave the resident set at once
    and the peak is not hidden by memory the allocator kept from setup.
    """
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(
        [sys.executable, __file__, "--peak", case], capture_output=True, text=True, env=env, timeout=1800
    )
    if proc.returncode != 0:
        raise RuntimeError(f"memory probe of {case!r} failed: {proc.stderr.strip()[-500:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])["peak_mb"]


def _probe(case: str) -> None:
    torch.set_num_threads(2)
    run = CASES[case.split("|")[0]](*case.split("|")[1:])
    gc.collect()
    before = status_mb("VmRSS")
    if not reset_peak_rss():
        raise RuntimeError("cannot reset the peak resident set (/proc/self/clear_refs)")
    run()
    print(json.dumps({"case": case, "peak_mb": round(status_mb("VmHWM") - before, 1)}))


def registered_names() -> list[str]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [i.name for i in available_transforms() if _module_findable(i.target.split(":")[0])]


# --------------------------------------------------------------- the original cumsum trick
class _CumsumPool(torch.autograd.Function):
    """Sum rows of equal (sorted) rank by a cumsum and the differences at rank boundaries."""

    @staticmethod
    def forward(ctx, x, ranks):
        x = x.cumsum(0)
        last = torch.ones(x.shape[0], device=x.device, dtype=torch.bool)
        last[:-1] = ranks[1:] != ranks[:-1]  # the last row of each rank run
        x = x[last]
        x = torch.cat([x[:1], x[1:] - x[:-1]])
        group = torch.cumsum(last, 0) - last.long()  # the run index of every input row
        ctx.save_for_backward(group)
        return x, last

    @staticmethod
    def backward(ctx, grad_x, grad_last):
        (group,) = ctx.saved_tensors
        return grad_x[group], None


def cumsum_trick_lift_splat(depth, context, cameras: Cameras, depths, grid: BEVGrid, z_bounds=(-10.0, 10.0)):
    """The original LSS recipe: geometry per forward, the lifted outer product, sort + cumsum pooling.

    ``depth [B, N, D, h, w]``, ``context [B, N, C, h, w]`` -> ``[B, C, X, Y]`` (one z cell).
    """
    B, N, D, h, w = depth.shape
    C = context.shape[2]
    X, Y = grid.shape
    # geometry: (u d, v d, d) of every frustum point, then R K^-1 and t
    v = (torch.arange(h, dtype=torch.float32) + 0.5).view(1, h, 1).expand(D, h, w)
    u = (torch.arange(w, dtype=torch.float32) + 0.5).view(1, 1, w).expand(D, h, w)
    d = depths.view(D, 1, 1).expand(D, h, w)
    frustum = torch.stack([u * d, v * d, d], dim=-1)  # [D, h, w, 3]
    combine = cameras.cam_to_ego[..., :3, :3] @ torch.linalg.inv(cameras.intrinsics)  # [B, N, 3, 3]
    geom = (
        torch.einsum("bnij,dhwj->bndhwi", combine, frustum) + cameras.cam_to_ego[..., None, None, None, :3, 3]
    )
    # lift: the full [B, N, D, h, w, C] outer product
    x = (depth.unsqueeze(-1) * context.permute(0, 1, 3, 4, 2).unsqueeze(2)).reshape(-1, C)
    # cell indices, filter, rank
    row = ((grid.x_bounds[1] - geom[..., 0]) / grid.resolution).floor().long().reshape(-1)
    col = ((grid.y_bounds[1] - geom[..., 1]) / grid.resolution).floor().long().reshape(-1)
    z = geom[..., 2].reshape(-1)
    batch = torch.arange(B).view(B, 1).expand(B, N * D * h * w).reshape(-1)
    kept = (row >= 0) & (row < X) & (col >= 0) & (col < Y) & (z >= z_bounds[0]) & (z < z_bounds[1])
    x, row, col, batch = x[kept], row[kept], col[kept], batch[kept]
    ranks = (batch * X + row) * Y + col
    order = ranks.argsort()
    x, ranks, row, col, batch = x[order], ranks[order], row[order], col[order], batch[order]
    x, last = _CumsumPool.apply(x, ranks)
    final = torch.zeros(B, C, X, Y, dtype=x.dtype)
    final[batch[last], :, row[last], col[last]] = x
    return final


def grid_sample_lifting(features, cameras: Cameras, grid: BEVGrid, z_levels=8):
    """Straightforward Simple-BEV lifting: grid_sample every voxel in every camera, masks, mean."""
    B, N, C, h, w = features.shape
    X, Y = grid.shape
    points = voxel_centers(grid, z_levels, grid.z_bounds).view(1, 1, -1, 3)
    uv, depth = cameras.project(points)  # [B, N, V, 2], [B, N, V]
    norm = torch.stack([uv[..., 0] / w * 2 - 1, uv[..., 1] / h * 2 - 1], dim=-1)
    sampled = torch.nn.functional.grid_sample(
        features.flatten(0, 1), norm.flatten(0, 1).unsqueeze(1), padding_mode="border", align_corners=False
    )  # [B*N, C, 1, V]
    valid = (
        ((depth > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] <= w) & (uv[..., 1] >= 0) & (uv[..., 1] <= h))
        .unsqueeze(2)
        .float()
    )
    mean = (sampled.view(B, N, C, -1) * valid).sum(1) / valid.sum(1).clamp_min(1)  # [B, C, V]
    return mean.view(B, C, X, Y, z_levels).permute(0, 4, 1, 2, 3).reshape(B, z_levels * C, X, Y)


# ------------------------------------------------------------------------- LSS pooling
def _voxel_pool_by(pooling: str):
    """bevkit's ``voxel_pool`` with its pooling forced: the compiled intervals or the torch path."""

    def run(d, c, cams, depths):
        before, lss_module.POOLING = lss_module.POOLING, pooling
        try:
            return voxel_pool(d, c, cams, depths, GRID)
        finally:
            lss_module.POOLING = before

    return run


LSS_IMPLS = {
    "bevkit": _voxel_pool_by("intervals"),  # the default on CPU with numba
    "bevkit_torch": _voxel_pool_by("torch"),  # the index_add_ path, the default without numba
    "cumsum": lambda d, c, cams, depths: cumsum_trick_lift_splat(d, c, cams, depths, GRID),
}


def _lss_inputs(size: str):
    (H, W), (h, w) = LSS_SIZES[size]
    torch.manual_seed(0)
    depths = depth_bins((4.0, 45.0, 1.0))
    depth = torch.rand(1, 6, depths.numel(), h, w).softmax(dim=2).requires_grad_()
    context = torch.randn(1, 6, 64, h, w, requires_grad=True)
    return depth, context, nuscenes_rig(H, W).scaled(16), depths


def lss_case(impl: str, size: str, mode: str):
    """Geometry + lift + pooling, 6 cameras, D = 41, C = 64, 200 x 200; backbone excluded."""
    depth, context, cams, depths = _lss_inputs(size)
    fn = LSS_IMPLS[impl]
    grad = torch.randn(1, 64, *GRID.shape)

    def run():
        bev = fn(depth, context, cams, depths)
        if mode == "forward_backward":
            bev.backward(grad)
            depth.grad = context.grad = None
        return bev

    run.inputs = (depth, context, cams, depths)
    return run


@pytest.mark.parametrize("mode", ["forward", "forward_backward"])
@pytest.mark.parametrize("size", list(LSS_SIZES))
@pytest.mark.parametrize("impl", list(LSS_IMPLS))
def test_bench_lss_lift_splat(benchmark, impl, size, mode):
    run = lss_case(impl, size, mode)
    bev = benchmark.pedantic(run, rounds=7, warmup_rounds=2)
    benchmark.extra_info["peak_mb"] = fresh_process_peak_mb(f"lss|{impl}|{size}|{mode}")
    reference = LSS_IMPLS["bevkit_torch" if impl == "cumsum" else "cumsum"](*run.inputs)
    assert bev.shape == (1, 64, 200, 200)
    # Both pool the same points; float rounding may put a point lying on a cell border in the neighbour.
    moved = ((bev - reference).abs() > 1e-3).float().mean().item()
    assert moved < 1e-3, f"{moved:.2%} of the BEV features differ between the two poolings"
    torch.testing.assert_close(bev.sum(), reference.sum(), rtol=1e-3, atol=1e-2)


# -------------------------------------------------------------------- Simple-BEV lifting
SIMPLEBEV_IMPLS = {
    "bevkit": lambda f, cams: lift_voxels(f, cams, GRID, 8)[0],
    "grid_sample": lambda f, cams: grid_sample_lifting(f, cams, GRID, 8),
}


def simplebev_case(impl: str, mode: str):
    """200 x 8 x 200 voxels, C = 128 at stride 8 of 224x480, 6 cameras, masked mean, Z into channels."""
    torch.manual_seed(0)
    features = torch.randn(1, 6, 128, 28, 60, requires_grad=True)
    cams = nuscenes_rig(224, 480).scaled(8)
    fn = SIMPLEBEV_IMPLS[impl]
    with torch.no_grad():  # the upstream gradient exists before the call, in the output's own layout
        grad = torch.randn_like(fn(features, cams)) if mode == "forward_backward" else None

    def run():
        bev = fn(features, cams)
        if mode == "forward_backward":
            bev.backward(grad)
            features.grad = None
        return bev

    return run


@pytest.mark.parametrize("mode", ["forward", "forward_backward"])
@pytest.mark.parametrize("impl", list(SIMPLEBEV_IMPLS))
def test_bench_simplebev_lifting(benchmark, impl, mode):
    run = simplebev_case(impl, mode)
    bev = benchmark.pedantic(run, rounds=3 if impl == "bevkit" else 2, warmup_rounds=1)
    benchmark.extra_info["peak_mb"] = fresh_process_peak_mb(f"simplebev|{impl}|{mode}")
    assert bev.shape == (1, 8 * 128, 200, 200)


# ------------------------------------------------- a new rig every call (augmented training)
def _new_rig_each_call(cams: Cameras):
    """A callable giving ``cams`` with the principal point moved by a new fraction of a pixel on
    each call: what per-sample camera augmentation does to the per-rig caches (every step misses)."""
    calls = itertools.count(1)

    def fresh() -> Cameras:
        K = cams.intrinsics.clone()
        K[..., 0, 2] += 0.037 * next(calls)
        return Cameras(K, cams.cam_to_ego, cams.image_hw)

    return fresh


@pytest.mark.parametrize("transform", ["lss", "simplebev"])
def test_bench_lifting_on_a_new_rig_each_call(benchmark, transform):
    """Forward+backward of LSS's interval pooling and Simple-BEV's lifting at 224x480 when the rig
    changes every call, so their per-rig caches never hit (training with camera augmentation)."""
    if transform == "lss":
        depth, context, cams, depths = _lss_inputs("224x480")
        fresh, grad = _new_rig_each_call(cams), torch.randn(1, 64, *GRID.shape)

        def run():
            bev = LSS_IMPLS["bevkit"](depth, context, fresh(), depths)
            bev.backward(grad)
            depth.grad = context.grad = None
    else:
        torch.manual_seed(0)
        features = torch.randn(1, 6, 128, 28, 60, requires_grad=True)
        cams = nuscenes_rig(224, 480).scaled(8)
        fresh = _new_rig_each_call(cams)
        with torch.no_grad():
            grad = torch.randn_like(SIMPLEBEV_IMPLS["bevkit"](features, cams))

        def run():
            SIMPLEBEV_IMPLS["bevkit"](features, fresh()).backward(grad)
            features.grad = None

    benchmark.pedantic(run, rounds=5, warmup_rounds=1)


@pytest.mark.parametrize("pillars", [2500, 40000])
@pytest.mark.parametrize("builder", ["torch", "compiled"])
def test_bench_pointbev_operator_build(benchmark, builder, pillars):
    """PointBeV's per-batch sampling operator and its transpose at 224x480 (28 x 60 features), 8
    points per pillar at random cells: 2500 pillars is a training pass, 40000 the dense inference."""
    from bevkit.transforms.pointbev import pillar_points
    from bevkit.transforms.simplebev import bilinear_lift_matrix, compiled_lift_matrix

    cams = nuscenes_rig(224, 480).scaled(8)
    cells = torch.randperm(GRID.shape[0] * GRID.shape[1], generator=torch.Generator().manual_seed(0))
    points = pillar_points(GRID, cells[:pillars][None], (-3.375, 5.375), 8).view(1, -1, 3)
    if builder == "torch":
        benchmark.pedantic(
            lambda: bilinear_lift_matrix(cams, (28, 60), points, 0.0, 0.5).transposed(), rounds=7
        )
    else:
        benchmark.pedantic(
            lambda: compiled_lift_matrix(cams, (28, 60), points, 0.0, 0.5), rounds=7, warmup_rounds=1
        )


# ---------------------------------------------------------------- whole transforms, 224x480
def _model(name: str):
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_bev_model(name, None, backbone="tiny", tasks=("vehicle",), grid=GRID)


def transform_forward_case(name: str):
    """The view transform alone, inference, on the tiny backbone's features (6 x 64 x 28 x 60)."""
    model = _model(name).eval()
    with torch.no_grad():
        inputs = model.transform_inputs(rig_batch(1))  # the one builder, pyramid included when asked

    def run():
        with torch.no_grad():
            return model.view_transform(inputs)

    run.out_channels = model.view_transform.out_channels
    return run


#: The transforms compared at two input sizes, forward and forward+backward (issues 14 and 15).
SIZED_TRANSFORMS = ("lss", "simplebev", "cvt", "bevformer", "gaussianlss", "pointbev")
SIZES = {"224x480": (224, 480), "448x800": (448, 800)}


RANDOM_INIT = ("model.backbone.init=random",)


def _cpu_preset_model(name: str):
    """The model ``bevkit train transform=NAME`` builds (the CPU preset: the transform's own CPU
    overlay, e.g. bevformer's one 64-wide layer on 50 x 50 queries; BEV encoder width 32)."""
    from bevkit.config import build_config, build_model

    torch.manual_seed(0)
    # Random weights: timings do not depend on them, and "auto" would build the synthetic stand-ins.
    return build_model(build_config([f"transform={name}", *RANDOM_INIT]))


def transform_sized_case(name: str, size: str, mode: str):
    """The view transform alone at ``size``, batch 1, 6 cameras, CPU preset: forward, or forward +
    backward of a random BEV gradient (into the transform's weights and the features)."""
    model = _cpu_preset_model(name).train()
    H, W = SIZES[size]
    with torch.no_grad():
        inputs = model.transform_inputs(rig_batch(1, H, W))
    for level in inputs.pyramid or []:
        level.features.requires_grad_(mode == "forward_backward")
    inputs.features.requires_grad_(mode == "forward_backward")
    grad = torch.randn(1, model.view_transform.out_channels, *GRID.shape)

    def run():
        if mode == "forward":
            with torch.no_grad():
                return model.view_transform(inputs).bev
        bev = model.view_transform(inputs).bev
        bev.backward(grad)
        model.zero_grad(set_to_none=True)
        return bev.detach()

    return run


def train_step_b2_case(name: str, size: str):
    """One training step of the whole BEVModel at ``size``, batch 2, 6 cameras, CPU preset: what
    issue 14's 2 GB target is about."""
    model = _cpu_preset_model(name).train()
    H, W = SIZES[size]
    batch = rig_batch(2, H, W)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss = bev_loss(model(batch).preds, batch.targets)[0]
        loss.backward()
        optimizer.step()
        return loss

    return step


def model_forward_case(name: str):
    """The whole BEVModel (tiny backbone, transform, BEV encoder width 64, one head), inference."""
    model = _model(name).eval()
    batch = rig_batch(1)

    def run():
        with torch.no_grad():
            return model(batch)

    return run


def train_step_case(name: str):
    """One training step of the whole BEVModel (tiny backbone, BEV encoder width 64, 200 x 200): forward,
    L_BEV (+ the transform's own losses, as its last stage's objective says), backward, AdamW."""
    model = _model(name).train()
    batch = rig_batch(1)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    objective = model.view_transform.stages()[-1].objective

    def step():
        optimizer.zero_grad(set_to_none=True)
        out = model(batch)
        loss = bev_loss(out.preds, batch.targets)[0] if "bev" in objective else 0.0
        if "transform" in objective and out.transform.losses:
            loss = loss + sum(out.transform.losses.values())
        loss.backward()
        optimizer.step()
        return loss

    return step


@pytest.mark.parametrize("name", registered_names())
def test_bench_transform_forward(benchmark, name):
    run = transform_forward_case(name)
    out = benchmark.pedantic(run, rounds=3, warmup_rounds=1)
    benchmark.extra_info["peak_mb"] = fresh_process_peak_mb(f"forward|{name}")
    assert out.bev.shape == (1, run.out_channels, 200, 200)


@pytest.mark.parametrize("name", registered_names())
def test_bench_model_forward(benchmark, name):
    run = model_forward_case(name)
    out = benchmark.pedantic(run, rounds=3, warmup_rounds=1)
    benchmark.extra_info["peak_mb"] = fresh_process_peak_mb(f"model|{name}")
    assert out.preds["vehicle"]["seg"].shape == (1, 1, 200, 200)


@pytest.mark.parametrize("name", registered_names())
def test_bench_train_step(benchmark, name):
    step = train_step_case(name)
    loss = benchmark.pedantic(step, rounds=3, warmup_rounds=1)
    benchmark.extra_info["peak_mb"] = fresh_process_peak_mb(f"train|{name}")
    assert torch.isfinite(loss)


@pytest.mark.parametrize("mode", ["forward", "forward_backward"])
@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("name", SIZED_TRANSFORMS)
def test_bench_transform_sized(benchmark, name, size, mode):
    run = transform_sized_case(name, size, mode)
    bev = benchmark.pedantic(run, rounds=3, warmup_rounds=1)
    benchmark.extra_info["peak_mb"] = fresh_process_peak_mb(f"sized|{name}|{size}|{mode}")
    assert bev.shape[-2:] == GRID.shape and torch.isfinite(bev).all()


@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("name", SIZED_TRANSFORMS)
def test_bench_train_step_batch2(benchmark, name, size):
    step = train_step_b2_case(name, size)
    loss = benchmark.pedantic(step, rounds=2, warmup_rounds=1)
    benchmark.extra_info["peak_mb"] = fresh_process_peak_mb(f"train2|{name}|{size}")
    assert torch.isfinite(loss)


#: PointBeV's training-pass shares whose memory is benchmarked: the authors' 2500 of 40000 cells,
#: a quarter, and every cell (what a dense transform computes).
POINTBEV_SHARES = ("0.0625", "0.25", "1.0")


def pointbev_share_case(share: str, size: str):
    """PointBeV's training pass alone (CPU preset, one pass: no fine pass, which needs the heads) at
    ``share`` of the cells, batch 1, 6 cameras: forward + backward of a random BEV gradient."""
    from bevkit.config import build_config, build_model

    torch.manual_seed(0)
    cfg = build_config(["transform=pointbev", f"transform.train_share={share}", *RANDOM_INIT])
    model = build_model(cfg).train()
    H, W = SIZES[size]
    with torch.no_grad():
        inputs = model.transform_inputs(rig_batch(1, H, W))
    inputs.features.requires_grad_(True)
    grad = torch.randn(1, model.view_transform.out_channels, *GRID.shape)

    def run():
        bev = model.view_transform(inputs).bev
        bev.backward(grad)
        model.zero_grad(set_to_none=True)
        return bev.detach()

    return run


@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("share", POINTBEV_SHARES)
def test_bench_pointbev_share(benchmark, share, size):
    run = pointbev_share_case(share, size)
    bev = benchmark.pedantic(run, rounds=3, warmup_rounds=1)
    benchmark.extra_info["peak_mb"] = fresh_process_peak_mb(f"pointbev|{share}|{size}")
    assert bev.shape[-2:] == GRID.shape and torch.isfinite(bev).all()


CASES = {
    "pointbev": pointbev_share_case,
    "sized": transform_sized_case,
    "train2": train_step_b2_case,
    "lss": lss_case,
    "simplebev": simplebev_case,
    "forward": transform_forward_case,
    "model": model_forward_case,
    "train": train_step_case,
}


def cpu_time_table(cases: list[str], runs: int = 5) -> list[tuple[str, float]]:
    """Minimum process CPU time in ms of each case at ONE thread, after a warm-up run.

    A load-robust figure for a busy machine: it leaves out the time spent waiting for a core,
    which wall-clock timings under load are full of, and bounds a quiet machine's
    single-thread wall time from above only by cache and memory-bandwidth interference.
    """
    torch.set_num_threads(1)
    table = []
    for case in cases:
        run = CASES[case.split("|")[0]](*case.split("|")[1:])
        run()
        best = float("inf")
        for _ in range(runs):
            start = time.process_time()
            run()
            best = min(best, time.process_time() - start)
        table.append((case, round(best * 1e3, 1)))
    return table


LIFTING_CASES = [
    *(
        f"lss|{impl}|{size}|{mode}"
        for impl in LSS_IMPLS
        for size in LSS_SIZES
        for mode in ("forward", "forward_backward")
    ),
    *(f"simplebev|{impl}|{mode}" for impl in SIMPLEBEV_IMPLS for mode in ("forward", "forward_backward")),
]

if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--peak":  # the child of fresh_process_peak_mb
        _probe(sys.argv[2])
    elif len(sys.argv) >= 2 and sys.argv[1] == "--cpu-time":
        for case, ms in cpu_time_table(sys.argv[2:] or LIFTING_CASES):
            print(f"{case:45s} {ms:10.1f} ms CPU (1 thread)")
    else:
        raise SystemExit(
            "usage: python benchmarks/test_bench_transforms.py --peak CASE | --cpu-time [CASE ...]"
        )
