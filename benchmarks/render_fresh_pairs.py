"""The numba backend's speed-up over the torch backend, each case in a fresh process, repeated.

Issue 16's protocol for the rasteriser's speed-up: pytest-benchmark, each heavy case in its own
process, the median of repeated runs. One fresh pair says little on a noisy machine (the torch
backend's 40k median ranged 152-258 ms over five processes in ten minutes), so this runs ``--pairs`` of them
per case, the two backends' processes one after the other with their order swapped on every
other pair, and prints each pair's ratio of the medians and the median over the pairs:

    .venv/bin/python benchmarks/render_fresh_pairs.py --pairs 5 --out docs/results/benchmarks/X.json

The machine's reference (``test_bench_machine_matmul``) runs before and after, in processes of
its own. The combined JSON holds every process's pytest-benchmark output.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bevkit.io import write_json_atomic

HERE = Path(__file__).parent
CASES = ("bev_40k", "bev_160k", "six_views_32k_each")
BACKENDS = ("torch", "numba")


def run_case(test_id: str, scratch: Path) -> dict:
    """One fresh pytest process for ``test_id``; its pytest-benchmark JSON."""
    out = scratch / f"{len(list(scratch.iterdir()))}.json"
    subprocess.run(
        [sys.executable, "-m", "pytest", f"{HERE / 'test_bench_render.py'}::{test_id}", "-q",
         "--benchmark-enable", f"--benchmark-json={out}", "-p", "no:cacheprovider"],
        check=True, capture_output=True,
    )  # fmt: skip
    return json.loads(out.read_text())


def median_ms(report: dict) -> float:
    (bench,) = report["benchmarks"]
    return 1e3 * bench["stats"]["median"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}")
    parser.add_argument("--out", type=Path, help="where to write every process's JSON, combined")
    args = parser.parse_args()
    cases = [c for c in args.cases.split(",") if c]
    if unknown := set(cases) - set(CASES):
        parser.error(f"unknown cases {sorted(unknown)}; choose from {', '.join(CASES)}")
    reports = {"matmul": [], "cases": {c: [] for c in cases}}
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        reports["matmul"].append(run_case("test_bench_machine_matmul", scratch))
        for pair in range(args.pairs):
            for case in cases:
                order = BACKENDS if pair % 2 == 0 else BACKENDS[::-1]
                runs = {b: run_case(f"test_bench_{case}[{b}]", scratch) for b in order}
                reports["cases"][case].append(runs)
                ms = {b: median_ms(r) for b, r in runs.items()}
                print(f"pair {pair + 1}, {case}: torch {ms['torch']:.1f} ms, numba {ms['numba']:.1f} ms, "
                      f"{ms['torch'] / ms['numba']:.2f}x", flush=True)  # fmt: skip
        reports["matmul"].append(run_case("test_bench_machine_matmul", scratch))
    print("matmul 2048^3 medians: " + ", ".join(f"{median_ms(r):.1f} ms" for r in reports["matmul"]))
    for case, pairs in reports["cases"].items():
        ratios = [median_ms(p["torch"]) / median_ms(p["numba"]) for p in pairs]
        print(f"{case}: per-pair ratios {', '.join(f'{r:.2f}' for r in ratios)}; "
              f"median {statistics.median(ratios):.2f}x")  # fmt: skip
    if args.out:
        write_json_atomic(args.out, reports, indent=1)  # a run killed halfway leaves the old file


if __name__ == "__main__":
    main()
