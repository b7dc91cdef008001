"""The IPM plugin: the ground homography and the flat-ground sampling, against bevkit's projection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevkit.geometry import BEVGrid
from bevkit.transforms import TransformInputs, get_transform_class

ipm = pytest.importorskip("bevkit_plugins.ipm", reason="install the plugin: pip install -e bevkit_plugins")

GRID = BEVGrid(x_bounds=(-20.0, 20.0), y_bounds=(-16.0, 24.0), resolution=1.0)


def test_ground_homography_equals_projecting_ground_points(rig_factory):
    cams = rig_factory(batch=2, image_hw=(90, 160), jitter=0.4, seed=2).to(dtype=torch.float64)
    xy = torch.randn(50, 2, dtype=torch.float64) * 10
    for height in (0.0, -0.3):
        H = ipm.ground_homography(cams, height)  # [2, 6, 3, 3]
        pix = torch.cat([xy, torch.ones(50, 1, dtype=torch.float64)], -1) @ H.transpose(-1, -2)
        points = torch.cat([xy, torch.full((50, 1), height, dtype=torch.float64)], -1).view(1, 1, 50, 3)
        uv, depth = cams.project(points)
        torch.testing.assert_close(pix[..., 2], depth)
        front = depth > 0.1
        torch.testing.assert_close((pix[..., :2] / pix[..., 2:])[front], uv[front])


def test_sampling_pixel_coordinates_returns_each_cell_ground_projection(rig_factory):
    cams = rig_factory(batch=1, image_hw=(96, 160), num_cameras=1).scaled(8).to(dtype=torch.float64)
    h, w = 12, 20
    vv, uu = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    features = torch.stack([uu, vv]).view(1, 1, 2, h, w).double()
    bev, count = ipm.ipm_sample(features, cams, GRID)
    # The ground point of every cell, projected with bevkit's camera model in float64.
    centers = GRID.cell_centers(dtype=torch.float64).view(-1, 2)
    points = torch.cat([centers, torch.zeros(len(centers), 1, dtype=torch.float64)], -1).view(1, 1, -1, 3)
    uv, depth = cams.project(points)
    uv, depth = uv[0, 0].numpy(), depth[0, 0].numpy()
    inside = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
    interior = inside & (uv[:, 0] > 0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > 0.5) & (uv[:, 1] < h - 0.5)
    got = bev[0].permute(1, 2, 0).reshape(-1, 2).numpy()
    assert interior.sum() > 20 and (~inside).sum() > 20
    np.testing.assert_allclose(got[interior], uv[interior], atol=1e-6)
    np.testing.assert_array_equal(got[~inside], 0.0)
    np.testing.assert_array_equal(count[0].reshape(-1).numpy(), inside.astype(np.int64))


def test_ipm_transform_is_a_registered_view_transform(rig_factory):
    cls = get_transform_class("ipm")
    assert cls is ipm.IPMTransform
    cams = rig_factory(batch=1, image_hw=(96, 160)).scaled(8)
    model = cls({"out_channels": 12}, in_channels=5, grid=GRID)
    out = model(
        TransformInputs(features=torch.randn(1, 6, 5, 12, 20), cameras=cams, image_cameras=cams, grid=GRID)
    )
    assert out.bev.shape == (1, 12, 40, 40) and model.out_channels == 12
    assert out.aux["camera_count"].max() >= 1
