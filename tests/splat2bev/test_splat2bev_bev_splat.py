"""The orthographic BEV splat: cells under the grid convention, the camera-height cull, channel order."""

from __future__ import annotations

import pytest
import torch

from bevkit.geometry import BEVGrid
from bevkit.transforms.splat2bev.bev_splat import bev_channel_names, ortho_bev_splat
from bevkit.transforms.splat2bev.gaussians import Gaussians


def _gaussians(means, features, opacities=None, sigma=0.1, colours=None) -> Gaussians:
    means = torch.as_tensor(means, dtype=torch.float32).view(1, -1, 3)
    G = means.shape[1]
    features = torch.as_tensor(features, dtype=torch.float32).view(1, G, -1)
    opacities = (
        torch.full((1, G), 0.99) if opacities is None else torch.as_tensor(opacities).view(1, G).float()
    )
    cov = (torch.eye(3) * sigma**2).expand(1, G, 3, 3).clone()
    colours = (
        torch.zeros(1, G, 3)
        if colours is None
        else torch.as_tensor(colours, dtype=torch.float32).view(1, G, 3)
    )
    return Gaussians(means, cov, opacities, colours, features, torch.ones(1, 1, 1, 1, G), (1, G))


def test_one_gaussian_lands_on_the_expected_cell():
    grid = BEVGrid()
    # Ego (10.25, -5.25): row (50 - 10.25) / 0.5 = 79.5 -> 79; col (50 + 5.25) / 0.5 = 110.5 -> 110.
    g = _gaussians([10.25, -5.25, 0.5], [[1.0]])
    bev = ortho_bev_splat(g, grid, 3.0, opacity=True)
    assert bev.shape == (1, 2, 200, 200)
    flat = int(bev[0, 0].argmax())
    assert divmod(flat, 200) == (79, 110)
    # Symmetric footprint around the cell centre: the four neighbours get equal weight.
    f = bev[0, 0]
    assert f[78, 110] == pytest.approx(f[80, 110].item(), rel=1e-5)
    assert f[79, 109] == pytest.approx(f[79, 111].item(), rel=1e-5)
    # The alpha channel is the blended opacity: a feature of 1 equals its alpha.
    torch.testing.assert_close(bev[0, 0], bev[0, 1])
    # Forward is up and left is left: a point ahead-left lands up-left of the ego corner (99.5, 99.5).
    g2 = _gaussians([20.25, 10.25, 0.0], [[1.0]])
    r, c = divmod(int(ortho_bev_splat(g2, grid, 3.0)[0, 0].argmax()), 200)
    assert r < 99 and c < 99 and (r, c) == (59, 79)


def test_gaussians_above_the_camera_vanish():
    grid = BEVGrid()
    for height, z, seen in (
        (3.0, 2.5, True),
        (3.0, 3.5, False),
        (0.0, -0.2, True),
        (0.0, 0.4, False),
        (5.0, 4.0, True),
        (5.0, 5.2, False),
    ):
        g = _gaussians([5.0, 5.0, z], [[1.0]])
        bev = ortho_bev_splat(g, grid, height)
        assert (bev.abs().sum() > 0) == seen, (height, z)


def test_blending_runs_from_the_highest_gaussian_down_and_height_channel():
    grid = BEVGrid()
    # Two opaque Gaussians at the same (x, y): the one at z = 2 is nearer the 3 m camera and wins.
    g = _gaussians([[0.25, 0.25, 0.0], [0.25, 0.25, 2.0]], [[1.0, 0.0], [0.0, 1.0]], opacities=[0.99, 0.99])
    bev = ortho_bev_splat(g, grid, 3.0, opacity=True, height=True)
    names = bev_channel_names(2, opacity=True, height=True, colour=False)
    assert names == ["feature0", "feature1", "alpha", "height"]
    cell = bev[0, :, 99, 99]
    assert cell[1] > 0.95 and cell[0] < 0.05
    # Height channel: alpha-blended ego z, about 2 m on that cell (2 * 0.99 + 0 * 0.01 * 0.99).
    assert cell[3].item() == pytest.approx(2.0 * cell[1].item() + 0.0, abs=0.03)


def test_colour_channels_follow_the_features_and_alpha():
    grid = BEVGrid()
    g = _gaussians([-30.25, 20.25, 0.0], [[0.5, -1.0]], colours=[[0.2, 0.4, 0.8]])
    bev = ortho_bev_splat(g, grid, 3.0, opacity=True, height=False, colour=True)
    assert bev.shape[1] == 2 + 1 + 3
    r, c = 160, 59  # row = (50 + 30.25) / 0.5 = 160.5, col = (50 - 20.25) / 0.5 = 59.5
    a = bev[0, 2, r, c]
    torch.testing.assert_close(bev[0, 3:, r, c], torch.tensor([0.2, 0.4, 0.8]) * a)
    torch.testing.assert_close(bev[0, :2, r, c], torch.tensor([0.5, -1.0]) * a)


def test_bev_splat_is_differentiable_in_every_gaussian_attribute():
    grid = BEVGrid()
    g = _gaussians([[3.0, 4.0, 0.0], [-7.0, 1.0, 1.0]], [[1.0], [2.0]], opacities=[0.6, 0.7])
    for t in (g.means, g.covariances, g.opacities, g.features):
        t.requires_grad_(True)
    bev = ortho_bev_splat(g, grid, 3.0)
    (bev * torch.randn_like(bev)).sum().backward()
    for t in (g.means, g.covariances, g.opacities, g.features):
        assert t.grad is not None and t.grad.abs().sum() > 0
