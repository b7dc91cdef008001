"""The numba backend's speed-up over the torch backend, alternating their steps in one process.

On a noisy machine two fresh processes can differ by 1.5x for the same step, so the ratio of two
pytest-benchmark cases run one after the other spreads widely. Here the torch and the numba
steps of one case (the scenes and losses of ``test_bench_render.py``) alternate in one process,
and the median of the per-round ratios is printed beside both medians:

    .venv/bin/python benchmarks/render_speedup.py --case bev_40k --rounds 15

Threads: ``BEVKIT_BENCH_THREADS`` (2 by default), as in the benchmarks.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import test_bench_render as cases  # noqa: E402
from bench_common import BENCH_THREADS  # noqa: E402

SCENES = {"bev_40k": 40_000, "bev_160k": 160_000}


def make_step(case: str, backend: str):
    if case == "six_views_32k_each":
        return cases.six_views_step(backend)
    return cases._bev_step(cases.bev_scene(SCENES[case]), backend)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=[*SCENES, "six_views_32k_each"], default="bev_40k")
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(BENCH_THREADS)
    steps = {backend: make_step(args.case, backend) for backend in ("torch", "numba")}
    for step in steps.values():  # warm-up: numba's kernels load, buffers are allocated once
        step()
        step()
    seconds = {backend: [] for backend in steps}
    for _ in range(args.rounds):
        for backend, step in steps.items():
            start = time.perf_counter()
            step()
            seconds[backend].append(time.perf_counter() - start)
    median = {backend: 1e3 * statistics.median(s) for backend, s in seconds.items()}
    ratios = [t / n for t, n in zip(seconds["torch"], seconds["numba"], strict=True)]
    of_medians, median_ratio = median["torch"] / median["numba"], statistics.median(ratios)
    print(
        f"{args.case}, {BENCH_THREADS} threads, {args.rounds} rounds: torch median {median['torch']:.1f} ms, "
        f"numba median {median['numba']:.1f} ms; speed-up: ratio of the medians {of_medians:.2f}x, "
        f"median of the per-round ratios {median_ratio:.2f}x"
    )


if __name__ == "__main__":
    main()
