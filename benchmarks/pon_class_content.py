"""What the synthetic world offers to PON's multi-class setting (issue 17): per class, the share of
valid cells that are positive and the share of camera samples with any positive valid cell,
beside PON's priors on nuScenes (its positive shares, ``configs/defaults.yml``).

Run (the default demo world, its val split)::

    .venv/bin/python benchmarks/pon_class_content.py
    .venv/bin/python benchmarks/pon_class_content.py --root /tmp/world --split train --max-items 120
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bevkit.data.pon import PON_CLASSES, PON_PRIORS, TABLE_CLASSES
from bevkit.data.pon_dataset import PONDataset
from bevkit.data.synthetic import SYNTHETIC_VERSION, ensure_default_world


def measure(root: Path, split: str, max_items: int | None) -> dict:
    ds = PONDataset(root, SYNTHETIC_VERSION, split)
    picks = range(len(ds)) if max_items is None else np.linspace(0, len(ds) - 1, max_items).astype(int)
    positive, valid, seen, n = np.zeros(len(PON_CLASSES)), 0, np.zeros(len(PON_CLASSES)), 0
    for i in picks:
        item = ds[int(i)]
        labels, ok = item["labels"].numpy(), item["valid"].numpy()
        counts = (labels & ok).sum(axis=(1, 2))
        positive += counts
        seen += counts > 0
        valid += ok.sum()
        n += 1
    return {"items": n, "valid_share": valid / (n * ok.size), "positive": positive / valid, "seen": seen / n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, help="a generated world (default: the demo world)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--max-items", type=int, help="camera samples, spread evenly over the split")
    args = parser.parse_args()
    root = args.root or ensure_default_world()
    f = measure(root, args.split, args.max_items)
    print(f"{f['items']} camera samples of {root} ({args.split}); valid cells {100 * f['valid_share']:.1f} %")
    print(f"{'class':22s} {'positive % of valid':>20s} {'PON prior %':>12s} {'samples with any %':>19s}")
    for k, name in enumerate(PON_CLASSES):
        mark = "" if name in TABLE_CLASSES else "  (not in the table)"
        share, prior, seen = 100 * f["positive"][k], 100 * PON_PRIORS[k], 100 * f["seen"][k]
        print(f"{name:22s} {share:20.3f} {prior:12.3f} {seen:19.1f}{mark}")


if __name__ == "__main__":
    main()
