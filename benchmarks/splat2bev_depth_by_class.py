"""Where Splat2BEV's learned depth is wrong: its depth error by what each pixel shows.

The synthetic world knows every camera pixel's class (``bevkit.data.synthetic.semantics``). For a
Splat2BEV checkpoint, every validation view is run through the generator, and the error of

* each Gaussian's own depth (what the BEV splat uses) against the reference depth of the image
  pixel under its grid centre (``gaussians.grid_reference_depth``, as the end-of-``pretrain``
  report's ``recon/gaussian_abs_rel``), and
* the rendered depth (what ``pretrain`` fits) against the render-size reference depth

is split by the class of that pixel (``report.depth_error_by_class``). The median height of the
reference points of each class is printed beside it: ground classes at 0 m, vehicles about 1 m,
which checks that labels, depth and Gaussians line up. For the Gaussians whose ray meets the
ego ground plane z = 0, ``ground_median_ratio`` is the median of their depth over the depth at
which their ray meets it, and ``reference_ground_ratio`` that of the reference depth: a
generator that put every pixel on the ground would have 1 in the first column for every class.

Run (the checkpoint's own config and data, its validation split; exact depth is switched on):

    .venv/bin/python benchmarks/splat2bev_depth_by_class.py CHECKPOINT [CHECKPOINT ...] \
        [--max-samples 30] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import pandas as pd
import torch
from torch.utils.data import DataLoader, Subset

from bevkit.config import build_dataset, resolve_data_root
from bevkit.data.augmentation import base_image_transform
from bevkit.data.batch import collate_samples
from bevkit.data.synthetic.semantics import SEMANTIC_CLASSES, input_semantics
from bevkit.eval.evaluate import _load_run
from bevkit.geometry import ground_plane_depth
from bevkit.transforms.splat2bev.gaussians import gaussian_grid_cameras, grid_pixel_values
from bevkit.transforms.splat2bev.report import config_oracle_gaussians, depth_error_by_class
from bevkit.transforms.splat2bev.rerender import reference_depth


def view_labels(dataset, root, token: str) -> torch.Tensor:
    """``[N, 1, H, W]`` class indices of one sample's cameras at the network input."""
    sample = dataset.nusc.get("sample", token)
    maps = []
    for channel in dataset.cameras:
        sd = dataset.nusc.get("sample_data", sample["data"][channel])
        A = base_image_transform((int(sd["height"]), int(sd["width"])), dataset.protocol).matrix()
        maps.append(input_semantics(root, sd["filename"], A, dataset.protocol.input_size))
    return torch.from_numpy(np.stack(maps)).unsqueeze(1)


def load(checkpoint: str, max_samples: int | None):
    """The model of ``checkpoint`` and a loader of its validation split, with exact depth."""
    run = _load_run(checkpoint, ["data.depth_source=exact"])
    if run.ckpt["transform"] != "splat2bev":
        raise SystemExit(f"{checkpoint} is a {run.ckpt['transform']!r} checkpoint; give a Splat2BEV one")
    cfg = run.cfg
    root, version = resolve_data_root(cfg, progress=False)
    val = build_dataset(cfg, cfg.data.val_split, train=False, root=root, version=version)
    n = len(val) if max_samples is None else min(max_samples, len(val))
    loader = DataLoader(Subset(val, range(n)), batch_size=2, collate_fn=collate_samples)
    return run.model, val, root, loader


@torch.no_grad()
def by_class(checkpoint: str, max_samples: int | None) -> pd.DataFrame:
    """The per-class table of ``checkpoint``: the Gaussians' columns, then ``rendered_*`` ones."""
    model, val, root, loader = load(checkpoint, max_samples)
    vt, c = model.view_transform, model.view_transform.config
    keys = ("depth", "ref", "ok", "cls", "height", "ground", "r_depth", "r_ref", "r_ok", "r_cls")
    parts = {k: [] for k in keys}
    for batch in loader:
        inputs = model.transform_inputs(batch)
        gaussians, _ = vt.generate(inputs)
        oracle = config_oracle_gaussians(batch.depth, batch.depth_valid, batch.cameras, c)
        labels = torch.stack([view_labels(val, root, t) for t in batch.sample_tokens])
        grid = gaussian_grid_cameras(batch.cameras, c.image_scale, c.gaussian_stride)
        render = batch.cameras.scaled(c.render_stride)
        r_ref, r_ok = reference_depth(batch.depth, batch.depth_valid, c.render_stride, c.depth_min_valid)
        for key, value in (
            ("depth", gaussians.depth),
            ("ref", oracle.depth),
            ("ok", oracle.opacities > 0),
            ("cls", grid_pixel_values(labels, batch.cameras, grid)),
            ("height", oracle.means[..., 2]),
            ("ground", ground_plane_depth(grid.intrinsics.double(), grid.cam_to_ego.double(), grid.image_hw)),
            ("r_depth", vt.render_views(gaussians, inputs, features=False).depth),
            ("r_ref", r_ref),
            ("r_ok", r_ok),
            ("r_cls", grid_pixel_values(labels, batch.cameras, render)),
        ):
            parts[key].append(value.flatten())
    p = {k: torch.cat(v) for k, v in parts.items()}
    table = depth_error_by_class(p["depth"], p["ref"], p["ok"], p["cls"], SEMANTIC_CLASSES)
    rendered = depth_error_by_class(p["r_depth"], p["r_ref"], p["r_ok"], p["r_cls"], SEMANTIC_CLASSES)
    heights = {
        name: float(p["height"][p["ok"] & (p["cls"] == k)].median())
        for k, name in enumerate(SEMANTIC_CLASSES)
    }
    table["height_m"] = pd.Series(heights)
    meets = p["ok"] & (p["ground"] > 0)
    for column, depth in (("ground_median_ratio", p["depth"]), ("reference_ground_ratio", p["ref"])):
        on_ground = depth_error_by_class(depth, p["ground"], meets, p["cls"], SEMANTIC_CLASSES)
        table[column] = on_ground["median_ratio"].drop("all")
    return table.join(rendered[["abs_rel", "bias", "median_ratio"]].add_prefix("rendered_"))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--max-samples", type=int, default=30, help="validation samples (default 30)")
    parser.add_argument("--csv", default=None, help="also write every table to this CSV")
    args = parser.parse_args()
    pd.set_option("display.width", 250)
    tables = []
    for checkpoint in args.checkpoints:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            table = by_class(checkpoint, args.max_samples)
        print(f"\n{checkpoint} ({args.max_samples} validation samples)")
        print(table.to_string(float_format=lambda v: f"{v:.3f}"))
        tables.append(table.assign(checkpoint=checkpoint))
    if args.csv:
        pd.concat(tables).rename_axis("class").to_csv(args.csv)


if __name__ == "__main__":
    main()
