"""How much of the ground-truth vehicle (or pedestrian) cells the top-down splat covers, by scale rule.

Oracle Gaussians (one per pixel of the Gaussian grid, at the exact reference depth, opacity 1,
identity rotation, every scale at the middle of ``[scale_min, scale_max]``; see
``splat2bev.report.oracle_batch_gaussians``) are splatted top-down for each candidate rule, and the
share of ground-truth vehicle cells with accumulated alpha > 0.5 is printed. With ``--checkpoint``
the learned generator's coverage is printed too (the same figure ``after_stage`` reports after
``pretrain`` as ``recon/vehicle_coverage``), and again with its means, its covariances or its
opacities alone in place of the oracle's: which of them bounds the coverage.

Run (the synthetic demo world, generated on first use; the validation split):

    .venv/bin/python benchmarks/splat2bev_coverage.py [--max-samples 60] [--checkpoint last.pt] \
        [--task pedestrian] [override ...]

Overrides are ``bevkit train`` ones (``transform.gaussian_stride=4``, ``preset=paper``, ...).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings

import torch
from torch.utils.data import DataLoader

from bevkit.config import build_config, build_dataset, resolve_data_root
from bevkit.data.batch import collate_samples
from bevkit.transforms.splat2bev.report import coverage_counts, oracle_batch_gaussians, oracle_coverage

#: ``(name, transform overrides)``: the old rule (MVSplat's pixel footprint), its largest scale, and
#: the ground footprint at several stretch bounds.
CANDIDATES = [
    ("pixel (MVSplat)", dict(scale_footprint="pixel")),
    ("pixel, every scale at scale_max", dict(scale_footprint="pixel", scale_min=14.9, scale_max=15.1)),
    ("ground, max stretch 4", dict(scale_footprint="ground", scale_max_stretch=4.0)),
    ("ground, max stretch 8", dict(scale_footprint="ground", scale_max_stretch=8.0)),
    ("ground, max stretch 16", dict(scale_footprint="ground", scale_max_stretch=16.0)),
    ("ground, max stretch 32", dict(scale_footprint="ground", scale_max_stretch=32.0)),
]
#: Isotropic scales in metres, whatever the depth (DepthSplat-style bounds in metres), for reference.
METRE_CANDIDATES = (0.5, 1.0)


def isotropic_coverage(batches, config, grid, sigma: float, task: str = "vehicle") -> float:
    """The oracle's coverage with every Gaussian an isotropic ``sigma`` (metres) ball."""
    covered = total = 0.0
    for batch in batches:
        g = oracle_batch_gaussians(batch, config)
        eye = torch.eye(3, dtype=g.covariances.dtype).expand_as(g.covariances)
        g = dataclasses.replace(g, covariances=eye * sigma**2)
        c, t = coverage_counts(g, batch, grid, config.bev_camera_height, task=task)
        covered, total = covered + c, total + t
    return covered / total


@torch.no_grad()
def learned_coverage(checkpoint: str, batches, task: str = "vehicle") -> dict[str, float]:
    """The learned generator's coverage, and with one part of its Gaussians swapped for the
    oracle's (same grid, same order; opacity 1 wherever the reference has depth): which of the
    means (its depth), the covariances (scale rule, scales, rotations) or the opacities bounds it."""
    from bevkit.config import build_model_from_dict
    from bevkit.eval.checkpoint import read_checkpoint

    state = read_checkpoint(checkpoint)
    model = build_model_from_dict(state["config"]).eval()
    model.load_state_dict(state["model"])
    vt = model.view_transform
    counts: dict[str, list[float]] = {}
    for batch in batches:
        learned, _ = vt.generate(model.transform_inputs(batch))
        oracle = oracle_batch_gaussians(batch, vt.config)
        variants = {
            "learned": learned,
            "learned means, oracle covariances and opacities": dataclasses.replace(
                oracle, means=learned.means
            ),
            "learned covariances, oracle means and opacities": dataclasses.replace(
                oracle, covariances=learned.covariances
            ),
            "learned opacities, oracle means and covariances": dataclasses.replace(
                oracle, opacities=learned.opacities * (oracle.opacities > 0)
            ),
        }
        for name, g in variants.items():
            c, t = coverage_counts(g, batch, vt.grid, vt.config.bev_camera_height, task=task)
            total = counts.setdefault(name, [0.0, 0.0])
            total[0], total[1] = total[0] + c, total[1] + t
    return {name: c / t for name, (c, t) in counts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--max-samples", type=int, default=None, help="validation samples (default: all)")
    parser.add_argument("--checkpoint", default=None, help="also the learned coverage of this checkpoint")
    parser.add_argument("--only", default="", help="measure only the candidates whose name contains this")
    parser.add_argument(
        "--task", default="vehicle", choices=["vehicle", "pedestrian"], help="whose cells to cover"
    )
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    cfg = build_config(
        ["transform=splat2bev", "data.depth_source=exact", f"task={args.task}", *args.overrides]
    )
    root, version = resolve_data_root(cfg)
    val = build_dataset(cfg, cfg.data.val_split, train=False, root=root, version=version)
    n = len(val) if args.max_samples is None else min(args.max_samples, len(val))
    loader = DataLoader(torch.utils.data.Subset(val, range(n)), batch_size=2, collate_fn=collate_samples)
    start = time.perf_counter()
    batches = list(loader)
    cells = sum(float(((t.seg > 0.5) & t.valid).sum()) for t in (b.targets[args.task] for b in batches))
    print(
        f"{n} validation samples of {root} ({version}), {cells:.0f} {args.task} cells; loaded in "
        f"{time.perf_counter() - start:.0f} s"
    )
    grid = cfg.data.grid
    for name, overrides in CANDIDATES:
        if args.only not in name:
            continue
        config = dataclasses.replace(cfg.transform, **overrides)
        start = time.perf_counter()
        value = oracle_coverage(batches, config, grid, task=args.task)
        print(f"oracle, {name:34s} {value:6.3f}   ({time.perf_counter() - start:.0f} s)")
    for sigma in METRE_CANDIDATES if args.only in "isotropic" else ():
        value = isotropic_coverage(batches, cfg.transform, grid, sigma, args.task)
        print(f"oracle, {f'isotropic {sigma:.2f} m':34s} {value:6.3f}")
    if args.checkpoint:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for name, value in learned_coverage(args.checkpoint, batches, args.task).items():
                print(f"{name:50s} {value:6.3f}   ({args.checkpoint})")


if __name__ == "__main__":
    main()
