"""The BEV camera: a Gaussian at a known ego position lands at the BEV cell the grid convention names."""

import math

import pytest
import torch

from bevkit.geometry import BEVGrid
from bevkit.render import OrthoCamera, rasterize_gaussians

GRID = BEVGrid()


def _one(x, y, z, *, opacity=0.8, sigma=0.1, height=3.0, grid=GRID):
    means = torch.tensor([[x, y, z]], dtype=torch.float64)
    cam = OrthoCamera.bev(grid, height=height, dtype=torch.float64)
    return rasterize_gaussians(
        means,
        torch.tensor([opacity], dtype=torch.float64),
        torch.ones(1, 1, dtype=torch.float64),
        cam,
        grid.n_y,
        grid.n_x,
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64),
        scales=torch.full((1, 3), sigma, dtype=torch.float64),
        backend="torch",
    )


@pytest.mark.parametrize("row,col", [(79, 140), (0, 0), (199, 37), (100, 99), (3, 196)])
def test_gaussian_at_a_cell_centre_lights_that_cell(row, col):
    # The cell centre from the geometry's own convention, not from the camera.
    x, y = GRID.cell_to_metric(torch.tensor([row + 0.5, col + 0.5], dtype=torch.float64)).tolist()
    out = _one(x, y, 0.5, opacity=0.8)
    peak = torch.nonzero(out.alpha == out.alpha.max()).tolist()
    assert peak == [[row, col]]
    # At the pixel centre sigma = 0, so alpha is the opacity and the depth is alpha * (h - z).
    assert out.alpha[row, col].item() == pytest.approx(0.8, abs=1e-12)
    assert out.depth[row, col].item() == pytest.approx(0.8 * (3.0 - 0.5), abs=1e-12)


def test_forward_is_up_and_left_is_left():
    # The documented formulas u = col = 100 - 2 y, v = row = 100 - 2 x, worked by hand.
    out = _one(30.25, 20.25, 0.0)
    assert torch.nonzero(out.alpha == out.alpha.max()).tolist() == [[39, 59]]
    out = _one(-10.25, -30.25, 0.0)
    assert torch.nonzero(out.alpha == out.alpha.max()).tolist() == [[120, 160]]


def test_footprint_matches_the_metric_sigma():
    """sigma = 1 m at 2 px/m is 2 px; alpha one pixel off the centre is o exp(-0.5 / (4 + 0.3))."""
    x, y = GRID.cell_to_metric(torch.tensor([50.5, 120.5], dtype=torch.float64)).tolist()
    out = _one(x, y, 0.0, opacity=0.5, sigma=1.0)
    expected = 0.5 * math.exp(-0.5 * 1.0 / (4.0 + 0.3))
    assert out.alpha[50, 121].item() == pytest.approx(expected, rel=1e-9)
    assert out.alpha[51, 120].item() == pytest.approx(expected, rel=1e-9)


def test_gaussian_above_the_camera_is_culled():
    x, y = GRID.cell_to_metric(torch.tensor([60.5, 70.5], dtype=torch.float64)).tolist()
    below = _one(x, y, 2.9, height=3.0)
    above = _one(x, y, 3.1, height=3.0)
    assert below.alpha.max() > 0.5
    assert above.alpha.abs().max() == 0 and above.features.abs().max() == 0 and above.depth.abs().max() == 0
    # A higher camera sees it again, which is how the camera height filters poles and trees.
    assert _one(x, y, 3.1, height=5.0).alpha.max() > 0.5


def test_the_highest_gaussian_blends_first():
    means = torch.tensor([[0.25, 0.25, 0.0], [0.25, 0.25, 2.0]], dtype=torch.float64)
    feats = torch.tensor([[1.0], [-1.0]], dtype=torch.float64)
    cam = OrthoCamera.bev(GRID, height=3.0, dtype=torch.float64)
    out = rasterize_gaussians(
        means,
        torch.tensor([0.6, 0.6], dtype=torch.float64),
        feats,
        cam,
        200,
        200,
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2, dtype=torch.float64),
        scales=torch.full((2, 3), 0.1, dtype=torch.float64),
        backend="torch",
    )
    # The one at z = 2 (depth 1 m) covers the one at z = 0: -0.6 + 0.4 * 0.6 * 1.
    assert out.features[99, 99, 0].item() == pytest.approx(-0.6 + 0.4 * 0.6, abs=1e-12)
    assert out.depth[99, 99].item() == pytest.approx(0.6 * 1.0 + 0.4 * 0.6 * 3.0, abs=1e-12)
