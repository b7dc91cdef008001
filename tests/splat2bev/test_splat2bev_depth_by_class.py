"""The depth error by class (``benchmarks/splat2bev_depth_by_class.py``'s parts)."""

from __future__ import annotations

import pytest
import torch
from s2b_helpers import ring_cameras

from bevkit.transforms.splat2bev.gaussians import grid_pixel_values, grid_reference_depth
from bevkit.transforms.splat2bev.report import depth_error_by_class


def test_grid_pixel_values_take_the_image_pixel_under_each_grid_centre():
    """At stride 4 grid pixel (i, j) takes image pixel (4i + 2, 4j + 2), by hand, in every channel;
    on an all-valid positive map it is the pixel the reference depth takes."""
    cams = ring_cameras(batch=2, image_hw=(32, 48), cameras=(0, 3), dtype=torch.float64)
    labels = torch.randint(0, 10, (2, 2, 3, 32, 48), generator=torch.Generator().manual_seed(0))
    got = grid_pixel_values(labels, cams, cams.scaled(4))
    assert got.shape == (2, 2, 3, 8, 12) and got.dtype == labels.dtype
    for b, n, ch, i, j in torch.cartesian_prod(*map(torch.arange, (2, 2, 3, 8, 12))).tolist():
        assert got[b, n, ch, i, j] == labels[b, n, ch, 4 * i + 2, 4 * j + 2]
    depth = labels[:, :, :1].double() + 1
    ref, _ = grid_reference_depth(depth, torch.ones_like(depth, dtype=torch.bool), cams, cams.scaled(4))
    assert torch.equal(grid_pixel_values(depth, cams, cams.scaled(4)), ref)


def test_depth_error_by_class_equals_a_loop_over_the_elements():
    g = torch.Generator().manual_seed(2)
    ref = torch.rand(500, generator=g, dtype=torch.float64) * 40 + 1
    depth = ref * torch.exp(0.4 * torch.randn(500, generator=g, dtype=torch.float64))
    valid = torch.rand(500, generator=g) > 0.2
    labels = torch.randint(0, 3, (500,), generator=g)  # class 3 ("absent") never occurs
    table = depth_error_by_class(depth, ref, valid, labels, ["a", "b", "c", "absent"])
    assert list(table.index) == ["a", "b", "c", "all"]
    for name, k in (("a", 0), ("b", 1), ("c", 2), ("all", None)):
        ratios = [
            float(depth[i] / ref[i]) for i in range(500) if valid[i] and (k is None or int(labels[i]) == k)
        ]
        row = table.loc[name]
        assert row["count"] == len(ratios)
        assert row["share"] == pytest.approx(len(ratios) / int(valid.sum()))
        assert row["abs_rel"] == pytest.approx(sum(abs(r - 1) for r in ratios) / len(ratios))
        assert row["bias"] == pytest.approx(sum(r - 1 for r in ratios) / len(ratios))
        assert row["median_ratio"] == pytest.approx(float(torch.tensor(ratios).median()))
        assert row["within_1_25"] == pytest.approx(sum(max(r, 1 / r) < 1.25 for r in ratios) / len(ratios))
