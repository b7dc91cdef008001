"""Generation speed of the synthetic world, 2 threads.

Target (issue 2): a sample (6 cameras at 800 x 450 with exact depth, plus its lidar sweep)
in 1 s or less on the 2-core machine.

Run: .venv/bin/pytest benchmarks/test_bench_synthetic.py --benchmark-enable -q
"""

from __future__ import annotations

import itertools

import pytest

from bevkit.data.synthetic.depth import encode_depth_png
from bevkit.data.synthetic.render import encode_jpeg
from bevkit.data.synthetic.rig import CAMERA_CHANNELS
from bevkit.data.synthetic.world import WorldConfig, build_scene, generate_world


@pytest.fixture(scope="module")
def scene():
    """Scene 0 of the default demo world (800 x 450, 32-beam lidar)."""
    return build_scene(WorldConfig(), 0)


def test_bench_sample_six_cameras_800x450(benchmark, scene):
    """One keyframe: place the objects, render six cameras, encode JPEG + depth PNG, cast the lidar."""
    times = itertools.cycle([0.0, 1.5, 3.0, 4.5])

    def one_sample():
        frame = scene.frame(next(times))
        for ch in CAMERA_CHANNELS:
            img = scene.renderer.render_camera(ch, frame)
            encode_jpeg(img.rgb)
            encode_depth_png(img.depth)
        return scene.renderer.render_lidar(frame)

    sweep = benchmark.pedantic(one_sample, rounds=6, iterations=1, warmup_rounds=1)
    assert sweep.points.shape[1] == 5


def test_bench_lidar_sweep_32_beams(benchmark, scene):
    frame = scene.frame(0.0)
    sweep = benchmark.pedantic(
        scene.renderer.render_lidar, args=(frame,), rounds=10, iterations=1, warmup_rounds=1
    )
    assert len(sweep.points) > 20_000


def test_bench_generate_world_one_scene(benchmark, tmp_path):
    """End to end, files written: 1 scene x 4 samples at 800 x 450 with one lidar sweep between keyframes."""
    runs = itertools.count()

    def generate():
        return generate_world(
            tmp_path / f"w{next(runs)}", num_scenes=1, samples_per_scene=4, progress=False, workers=1
        )

    root = benchmark.pedantic(generate, rounds=2, iterations=1)
    assert (root / "bevkit_world.json").is_file()


def test_bench_generate_demo_world_two_workers(benchmark, tmp_path):
    """Issue 16's world target: the demo world (24 scenes x 10 samples at 800 x 450, one sweep
    between keyframes), end to end with 2 worker processes, files written; at most 0.5 s per sample."""
    runs = itertools.count()
    samples = 24 * 10

    def generate():
        return generate_world(tmp_path / f"demo{next(runs)}", progress=False, workers=2)

    root = benchmark.pedantic(generate, rounds=1, iterations=1)
    benchmark.extra_info["samples"] = samples
    benchmark.extra_info["seconds_per_sample"] = round(benchmark.stats.stats.min / samples, 4)
    assert (root / "bevkit_world.json").is_file()
