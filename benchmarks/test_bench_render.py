"""Benchmarks of the CPU rasterisers (torch, compiled numba): forward plus backward, 2 threads.

Every case runs once per CPU backend, with the backend's name in the test id, so one run gives
the speed-up. Run with ``.venv/bin/pytest benchmarks/test_bench_render.py --benchmark-enable -q``
(or one case per process with ``-k``); the figures and the machine are in ``docs/rasteriser.md``.
``BEVKIT_BENCH_THREADS=1`` with ``--benchmark-timer=time.process_time`` measures single-thread
CPU time instead, which a busy shared machine distorts far less than wall time. Each case
records its pair count in ``extra_info``; ``test_bench_bev_40k_peak_memory`` measures the peak
resident memory of one step in a fresh process.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
import torch
from bench_common import BENCH_THREADS as THREADS

from bevkit.geometry import BEVGrid, invert_rigid, make_transform
from bevkit.render import OrthoCamera, PinholeCamera, rasterize_gaussians, rasterize_gaussians_batched


def bev_scene(n: int, *, sigma=(0.25, 1.0), channels=64, seed=0):
    """``n`` Gaussians over the 100 m x 100 m BEV grid, heights in [-1.5, 2.5] m (camera at 3 m).

    Scales are uniform in ``sigma`` metres per axis, rotations random, opacities
    ``sigmoid(N(0, 1))`` (a generator's typical spread), features ``N(0, 1)``.
    """
    g = torch.Generator().manual_seed(seed)
    xy = (torch.rand(n, 2, generator=g) - 0.5) * 100.0
    z = torch.rand(n, 1, generator=g) * 4.0 - 1.5
    scales = sigma[0] + (sigma[1] - sigma[0]) * torch.rand(n, 3, generator=g)
    quats = torch.randn(n, 4, generator=g)
    opac = torch.sigmoid(torch.randn(n, generator=g))
    feats = torch.randn(n, channels, generator=g)
    return torch.cat([xy, z], 1), quats, scales, opac, feats


def surround_rig(width=240, height=112):
    """Six nuScenes-like cameras 60 degrees apart, 1.5 m up, as ``PinholeCamera`` objects (ego frame)."""
    f = 190.0  # nuScenes' ~1266 px focal length at 240 px width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    cams = []
    for k in range(6):
        yaw = math.radians(60.0 * k)
        # OpenCV camera looking along ego (cos yaw, sin yaw, 0): x right, y down, z forward.
        fwd = [math.cos(yaw), math.sin(yaw), 0.0]
        right = [math.sin(yaw), -math.cos(yaw), 0.0]
        R = [[right[i], 0.0 if i < 2 else -1.0, fwd[i]] for i in range(3)]
        cam_to_ego = torch.tensor(make_transform(R, [0.0, 0.0, 1.5]), dtype=torch.float32)
        cams.append(PinholeCamera(K, invert_rigid(cam_to_ego)))
    return cams, K


def view_scene(n_per_view: int, *, channels=3, seed=0, width=240, height=112):
    """Per-view Gaussians ``[6, n, ...]`` unprojected from random pixels at 2-50 m, 0.5-2 px footprints."""
    cams, K = surround_rig(width, height)
    g = torch.Generator().manual_seed(seed)
    V = len(cams)
    uv = torch.rand(V, n_per_view, 2, generator=g) * torch.tensor([width, height])
    depth = torch.exp(
        math.log(2.0) + (math.log(50.0) - math.log(2.0)) * torch.rand(V, n_per_view, generator=g)
    )
    rays = torch.cat([uv, torch.ones(V, n_per_view, 1)], -1) @ torch.linalg.inv(K).T
    p_cam = rays * depth[..., None]
    means = torch.stack(
        [
            p_cam[v] @ invert_rigid(c.world_to_cam)[:3, :3].T + invert_rigid(c.world_to_cam)[:3, 3]
            for v, c in enumerate(cams)
        ]
    )
    scales = depth[..., None] * (0.5 + 1.5 * torch.rand(V, n_per_view, 3, generator=g)) / K[0, 0]
    quats = torch.randn(V, n_per_view, 4, generator=g)
    opac = torch.sigmoid(torch.randn(V, n_per_view, generator=g))
    feats = torch.rand(V, n_per_view, channels, generator=g)
    return cams, means, quats, scales, opac, feats


BACKENDS = ("torch", "numba")
per_backend = pytest.mark.parametrize("backend", BACKENDS)


def _bev_step(scene, backend):
    means, quats, scales, opac, feats = (t.clone().requires_grad_() for t in scene)
    cam = OrthoCamera.bev(BEVGrid(), height=3.0)

    def step():
        out = rasterize_gaussians(
            means, opac, feats, cam, 200, 200, quats=quats, scales=scales, backend=backend
        )
        (out.features.square().mean() + out.depth.mean() + out.alpha.mean()).backward()

    return step


def _pair_counts(scene) -> dict:
    """Pairs of one BEV render, counted by the rasteriser itself: inside the alpha >= 1/255
    ellipses (``candidate_pairs``, what the expansion handles) and blended before the early
    stop (``kept_pairs``)."""
    import bevkit.render.rasterize_torch as rt

    counted = []
    expand = rt._expand_chunk

    def counting(*args, **kwargs):
        pairs, log_t = expand(*args, **kwargs)
        counted.append((pairs.n_candidates, int((pairs.alpha > 0).sum())))
        return pairs, log_t

    rt._expand_chunk = counting
    try:
        with torch.no_grad():
            means, quats, scales, opac, feats = scene
            rasterize_gaussians(
                means,
                opac,
                feats[:, :1],
                OrthoCamera.bev(),
                200,
                200,
                quats=quats,
                scales=scales,
                backend="torch",
            )
    finally:
        rt._expand_chunk = expand
    return {"candidate_pairs": sum(c for c, _ in counted), "kept_pairs": sum(k for _, k in counted)}


def _run(benchmark, step, rounds=5):
    """Median of ``rounds`` after one warm-up round (which also compiles or loads numba's kernels)."""
    benchmark.pedantic(step, rounds=rounds, iterations=1, warmup_rounds=1)


@per_backend
def test_bench_bev_40k(benchmark, backend):
    scene = bev_scene(40_000)
    benchmark.extra_info.update(_pair_counts(scene))
    _run(benchmark, _bev_step(scene, backend))


@per_backend
def test_bench_bev_160k(benchmark, backend):
    scene = bev_scene(160_000)
    benchmark.extra_info.update(_pair_counts(scene))
    _run(benchmark, _bev_step(scene, backend), rounds=3)


def six_views_step(backend):
    """One forward plus backward of the six-view case (its scene: :func:`view_scene` with 32k each)."""
    cams, means, quats, scales, opac, feats = view_scene(32_768)
    inputs = [t.clone().requires_grad_() for t in (means, quats, scales, opac, feats)]

    def step():
        m, q, s, o, f = inputs
        out = rasterize_gaussians_batched(m, o, f, cams, 240, 112, quats=q, scales=s, backend=backend)
        (out.features.square().mean() + out.depth.mean() + out.alpha.mean()).backward()

    return step


@per_backend
def test_bench_six_views_32k_each(benchmark, backend):
    step = six_views_step(backend)
    cams, means, quats, scales, opac, feats = view_scene(32_768)
    with torch.no_grad():
        out = rasterize_gaussians_batched(
            means, opac, feats, cams, 240, 112, quats=quats, scales=scales, backend="torch"
        )
    benchmark.extra_info["mean_alpha"] = float(out.alpha.mean())
    _run(benchmark, step, rounds=3)


@per_backend
@pytest.mark.parametrize("n", [10_000, 20_000, 40_000, 80_000])
def test_bench_scaling_with_n(benchmark, n, backend):
    scene = bev_scene(n)
    benchmark.extra_info.update(_pair_counts(scene))
    _run(benchmark, _bev_step(scene, backend), rounds=3)


@per_backend
@pytest.mark.parametrize("sigma", [(0.125, 0.5), (0.5, 2.0), (1.0, 4.0)])
def test_bench_scaling_with_footprint(benchmark, sigma, backend):
    scene = bev_scene(40_000, sigma=sigma)
    benchmark.extra_info.update(_pair_counts(scene))
    _run(benchmark, _bev_step(scene, backend), rounds=3)


_PEAK_SCRIPT = """
import json, os, sys, threading, time, torch
sys.path.insert(0, {here!r})
torch.set_num_threads({threads})
from test_bench_render import bev_scene, _bev_step

page = os.sysconf("SC_PAGE_SIZE")


def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * page


step = _bev_step(bev_scene(40_000), {backend!r})
step()  # numba compiles (or loads) its kernels on the first call: not part of a step's memory
peak, done = [0], [False]


def sample():
    while not done[0]:
        peak[0] = max(peak[0], rss())
        time.sleep(0.0005)


before = rss()
sampler = threading.Thread(target=sample)
sampler.start()
step()
done[0] = True
sampler.join()
print(json.dumps({{"before_mib": before / 2**20, "peak_mib": max(peak[0], rss()) / 2**20}}))
"""


@per_backend
def test_bench_bev_40k_peak_memory(benchmark, backend):
    """Peak resident memory added by one forward + backward (40k Gaussians, C = 64), sampled every 0.5 ms
    in a fresh process (``ru_maxrss`` is useless here: importing torch peaks higher than a step)."""
    here = os.path.dirname(os.path.abspath(__file__))
    code = _PEAK_SCRIPT.format(here=here, threads=THREADS, backend=backend)
    result = {}

    def measure():
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        result.update(json.loads(out.stdout.strip().splitlines()[-1]))

    benchmark.pedantic(measure, rounds=1, iterations=1)
    benchmark.extra_info.update(result)
    benchmark.extra_info["step_peak_mib"] = result["peak_mib"] - result["before_mib"]
    assert result["peak_mib"] - result["before_mib"] < 1024, "one step must stay under 1 GB"


def test_bench_machine_matmul(benchmark):
    """Reference: a dense float32 matmul, 2048^3 (17.2 GFLOP), for the machine's compute speed."""
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    benchmark.extra_info["gflop"] = 2 * 2048**3 / 1e9
    benchmark.pedantic(lambda: a @ b, rounds=5, iterations=1, warmup_rounds=1)


def test_bench_machine_copy(benchmark):
    """Reference: copying 256 MB (float32), for the machine's memory speed (512 MB moved)."""
    x = torch.randn(64_000_000)
    y = torch.empty_like(x)
    benchmark.extra_info["gb_moved"] = 2 * x.numel() * 4 / 1e9
    benchmark.pedantic(lambda: y.copy_(x), rounds=5, iterations=1, warmup_rounds=1)
