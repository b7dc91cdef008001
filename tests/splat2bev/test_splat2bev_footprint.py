"""The Gaussian scale rules against hand-worked pixel footprints, oracle Gaussians, and the BEV coverage."""

from __future__ import annotations

import math

import pytest
import torch
from s2b_helpers import ground_depth, ring_cameras

from bevkit.geometry import BEVGrid, Cameras, project_points
from bevkit.render import quaternion_to_rotation
from bevkit.transforms.splat2bev.bev_splat import bev_alpha
from bevkit.transforms.splat2bev.gaussians import (
    GaussianHeads,
    footprint_frames,
    oracle_gaussians,
)
from bevkit.transforms.splat2bev.metrics import bev_coverage_counts
from bevkit.transforms.splat2bev.multiview import inverse_depth_candidates


def _forward_camera() -> Cameras:
    """One level camera at ego (1, 0, 1.5) looking along ego +x: f = 100, c = (50.5, 40), 80 x 101."""
    K = torch.tensor([[[[100.0, 0, 50.5], [0, 100.0, 40], [0, 0, 1]]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64)  # right, down, fwd
    T[:3, 3] = torch.tensor([1.0, 0.0, 1.5])
    return Cameras(K, T[None, None], (80, 101))


def _ground_point(u: float, v: float) -> torch.Tensor:
    """Where the ray of ``(u, v)`` of :func:`_forward_camera` meets the ground z = 0, by hand.

    The camera ray is ``((u - 50.5) / 100, (v - 40) / 100, 1)``; it drops ``(v - 40) / 100`` m per
    metre of z-depth from 1.5 m, so the z-depth is ``d = 150 / (v - 40)``, the point is ``d`` ahead of
    the camera and ``d (u - 50.5) / 100`` to its right (ego -y).
    """
    d = 150.0 / (v - 40.0)
    return torch.tensor([1.0 + d, -d * (u - 50.5) / 100.0, 0.0], dtype=torch.float64)


def test_ground_footprint_of_a_hand_worked_pixel():
    cams = _forward_camera()
    depth = torch.full((1, 1, 80, 101), 7.0, dtype=torch.float64)
    # Pixel (row 50, col 50), centre (50.5, 50.5), straight ahead: on the ground at d = 150 / 10.5 m.
    d = 150.0 / 10.5
    depth[0, 0, 50, 50] = d
    frames, size = footprint_frames(depth, cams, "ground", max_stretch=16.0)
    F, S = frames[0, 0, 50, 50], size[0, 0, 50, 50]
    # Its frame: across = right (ego -y), down (ego -z), along = the ray's ground direction (ego +x).
    torch.testing.assert_close(F, torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64))
    # The pixel's top and bottom edges (v = 50, 51) meet the ground 15 m and 13.636 m ahead: its
    # footprint is 1.364 m long along the ray; its left and right edges (u = 50, 51) 0.1429 m apart.
    length = (_ground_point(50.5, 50.0) - _ground_point(50.5, 51.0)).norm()
    width = (_ground_point(50.0, 50.5) - _ground_point(51.0, 50.5)).norm()
    assert float(length) == pytest.approx(1.3636, abs=1e-4) and float(width) == pytest.approx(
        0.14286, abs=1e-5
    )
    # The rule takes the derivative at the centre along the ray (depth / (f sin(elevation)) = 1.368 m):
    # within 1 % of the edge-to-edge length.
    assert float(S[2]) == pytest.approx(float(length), rel=0.01)
    assert float(S[0]) == pytest.approx(float(width), rel=1e-9) and float(S[1]) == pytest.approx(
        d / 100, rel=1e-9
    )
    # The pixel-footprint rule (MVSplat's) is depth / f on every camera axis.
    frames_p, size_p = footprint_frames(depth, cams, "pixel")
    torch.testing.assert_close(size_p[0, 0, 50, 50], torch.full((3,), d / 100, dtype=torch.float64))
    torch.testing.assert_close(frames_p[0, 0, 50, 50], cams.cam_to_ego[0, 0, :3, :3])


def test_ground_footprint_off_axis_follows_the_ray_and_is_bounded():
    cams = _forward_camera()
    depth = torch.full((1, 1, 80, 101), 7.0, dtype=torch.float64)
    depth[0, 0, 50, 80] = 150.0 / 10.5  # centre (80.5, 50.5): 30 px right of the axis, on the ground
    depth[0, 0, 40, 50] = 300.0  # centre (50.5, 40.5): half a pixel under the horizon, on the ground
    frames, size = footprint_frames(depth, cams, "ground", max_stretch=16.0)
    # Rows v = 50 and 51 of column u = 80.5 meet the ground along the ray's ground direction (a fixed
    # image column is a vertical plane through the camera), 1.424 m apart.
    step = _ground_point(80.5, 50.0) - _ground_point(80.5, 51.0)
    centre = _ground_point(80.5, 50.5) - torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(step / step.norm(), centre / centre.norm())
    torch.testing.assert_close(frames[0, 0, 50, 80][:, 2], centre / centre.norm())
    assert float(size[0, 0, 50, 80, 2]) == pytest.approx(float(step.norm()), rel=0.01)
    # The frame is a rotation (right-handed, orthonormal) everywhere.
    R = frames[0, 0].reshape(-1, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[0], dtype=torch.float64))
    # Half a pixel under the horizon the ground is 200 pixel sides away along the ray: capped at 16.
    torch.testing.assert_close(size[0, 0, 40, 50], torch.tensor([3.0, 3.0, 48.0], dtype=torch.float64))


def test_pixel_footprint_heads_are_mvsplats():
    """The paper preset's rule: scales ``(0.5 + 14.5 sigmoid) * 0.1 * depth / f`` on the axes of
    ``R_cam_to_ego R(q)``, written out here as MVSplat computes it."""
    torch.manual_seed(3)
    cams = ring_cameras(batch=1, image_hw=(16, 24), cameras=(0, 2), dtype=torch.float64)
    heads = GaussianHeads(6, 8, 5, scale_min=0.5, scale_max=15.0).double()
    hidden = torch.randn(2, 6, 16, 24, dtype=torch.float64)
    g = heads(
        hidden, torch.rand(2, 3, 16, 24, dtype=torch.float64), cams, inverse_depth_candidates(1.0, 60.0, 8), 1
    )
    depth = g.depth.view(2, 16, 24)
    f = 0.5 * (cams.intrinsics[0, :, 0, 0] + cams.intrinsics[0, :, 1, 1])
    scales = (0.5 + 14.5 * torch.sigmoid(heads.scale(hidden))) * 0.1 * (depth / f[:, None, None])[:, None]
    rot = quaternion_to_rotation(heads.rotation(hidden).permute(0, 2, 3, 1))  # [2, h, w, 3, 3]
    R = cams.cam_to_ego[0, :, None, None, :3, :3] @ rot
    want = R @ torch.diag_embed(scales.permute(0, 2, 3, 1).square()) @ R.transpose(-1, -2)
    torch.testing.assert_close(g.covariances[0], want.reshape(-1, 3, 3))


@pytest.mark.parametrize("footprint", ["ground", "pixel"])
def test_the_generator_scales_its_gaussians_by_the_configured_rule(footprint):
    """``transform.scale_footprint`` reaches the generator's heads: the Gaussians a Splat2BEV
    transform generates have the covariances of that rule at their own depth (until 2026-12-24 the
    heads always took the pixel footprint, whatever the config and its run note said)."""
    from s2b_helpers import SMALL_CONFIG, image_only_inputs, small_batch

    from bevkit.transforms.splat2bev import Splat2BEVTransform
    from bevkit.transforms.splat2bev.gaussians import gaussian_covariances

    torch.manual_seed(4)
    config = dict(SMALL_CONFIG, use_backbone_features=False, scale_footprint=footprint, scale_max_stretch=8.0)
    vt = Splat2BEVTransform(config, in_channels=1, grid=BEVGrid()).eval()
    batch = small_batch(image_hw=(64, 96), cameras=(0, 5))
    seen = {}
    vt.generator.heads.register_forward_hook(lambda m, args, out: seen.update(hidden=args[0], cams=args[2]))
    with torch.no_grad():
        g, _ = vt.generate(image_only_inputs(batch))
        heads, hidden, (h, w) = vt.generator.heads, seen["hidden"], g.grid_hw
        frames, size = footprint_frames(g.depth.view(1, 2, h, w), seen["cams"], footprint, max_stretch=8.0)
        span = 0.5 + 14.5 * torch.sigmoid(heads.scale(hidden)).permute(0, 2, 3, 1)  # [2, h, w, 3]
        rot = quaternion_to_rotation(heads.rotation(hidden).permute(0, 2, 3, 1))
        want = gaussian_covariances(frames[0], rot, 0.1 * span * size[0])
    torch.testing.assert_close(g.covariances[0], want.reshape(-1, 3, 3), rtol=1e-4, atol=1e-7)
    stretch = size[..., 2] / size[..., 0]
    assert (stretch.max() > 2.0) if footprint == "ground" else bool((stretch == 1.0).all())


def test_oracle_means_lie_on_the_image_pixel_under_each_grid_centre():
    cams = ring_cameras(batch=1, image_hw=(64, 96), cameras=(0, 4), dtype=torch.float64)
    depth, valid = ground_depth(cams.to(dtype=torch.float32))
    depth = depth.double()
    g = oracle_gaussians(depth, valid, cams, cams.scaled(4), span=7.75, footprint="ground", max_stretch=16.0)
    assert g.grid_hw == (16, 24) and g.means.shape == (1, 2 * 16 * 24, 3)
    # Grid pixel (i, j) covers image pixels 4i..4i+3; its centre 4j + 2 lies on image pixel 4j + 2,
    # whose centre (4j + 2.5, 4i + 2.5) the oracle's mean projects to, on the ground.
    uv, z = project_points(g.means.view(1, 2, -1, 3), cams.intrinsics, cams.cam_to_ego)
    ii, jj = torch.meshgrid(torch.arange(16), torch.arange(24), indexing="ij")
    want = torch.stack([4 * jj + 2.5, 4 * ii + 2.5], -1).reshape(-1, 2).double()
    ok = g.opacities.view(2, -1) > 0
    assert ok.any(1).all() and (~ok).any(1).all()  # ground below the horizon, none above it
    torch.testing.assert_close(uv[0][ok], want.expand(2, -1, -1)[ok])
    assert g.means[0][ok.flatten()][:, 2].abs().max() < 1e-5  # the float32 ground depth
    # Opacity 1 exactly where the image pixel has depth.
    src = valid[0, :, 0, 2::4, 2::4].reshape(2, -1)
    assert torch.equal(ok, src)


def test_ground_footprint_oracle_fills_the_ground_the_pixel_footprint_leaves_in_rings():
    """A flat ground seen by the front camera (224 x 480, the 56 x 120 Gaussian grid): at 20-30 m the
    pixel footprint leaves gaps between Gaussian rows (measured 0.30 of the cells covered), the
    ground footprint at the CPU preset's bound of 8 covers them all (measured 1.00); behind the
    camera nothing is covered."""
    cams = ring_cameras(batch=1, image_hw=(224, 480), cameras=(0,))
    depth, valid = ground_depth(cams)
    grid = BEVGrid()
    xy = grid.cell_centers()
    ahead = ((xy[..., 0] > 20) & (xy[..., 0] < 30) & (xy[..., 1].abs() < 5)).float()[None]
    behind = (xy[..., 0] < -5).float()[None]
    share = {}
    for footprint in ("pixel", "ground"):
        g = oracle_gaussians(
            depth, valid, cams, cams.scaled(4), span=7.75, footprint=footprint, max_stretch=8.0
        )
        alpha = bev_alpha(g, grid, 3.0, backend="torch")
        covered, total = bev_coverage_counts(alpha, ahead)
        share[footprint] = float(covered / total)
        assert float(bev_coverage_counts(alpha, behind)[0]) == 0
    assert share["pixel"] < 0.5 and share["ground"] > 0.99, share


def test_bev_coverage_counts_a_hand_made_alpha_map():
    alpha = torch.tensor(
        [
            [[0.9, 0.5, 0.51, 0.0], [0.2, 0.7, 0.6, 1.0]],
            [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]],
        ]
    )
    target = torch.tensor(
        [
            [[1.0, 1.0, 1.0, 0.0], [1.0, 0.0, 1.0, 0.0]],
            [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]],
        ]
    )
    # Sample 0: target cells 0.9 (covered), 0.5 (not: the threshold is strict), 0.51 (covered),
    # 0.2 (not), 0.6 (covered); the 0.7 and 1.0 cells are not target. Sample 1 has no target.
    covered, total = bev_coverage_counts(alpha, target)
    torch.testing.assert_close(covered, torch.tensor([3.0, 0.0]))
    torch.testing.assert_close(total, torch.tensor([5.0, 0.0]))
    # Cells outside ``valid`` do not count: drop the covered 0.9 and the uncovered 0.2.
    valid = torch.ones(2, 2, 4, dtype=torch.bool)
    valid[0, 0, 0] = valid[0, 1, 0] = False
    covered, total = bev_coverage_counts(alpha, target, valid)
    torch.testing.assert_close(covered, torch.tensor([2.0, 0.0]))
    torch.testing.assert_close(total, torch.tensor([3.0, 0.0]))
    with pytest.raises(ValueError, match="one shape"):
        bev_coverage_counts(alpha, target[:, :1])


def test_the_ground_footprint_seen_from_its_own_camera_stays_about_a_pixel():
    """Seen from its own camera, the ground-footprint Gaussian of a ground pixel is as wide as the
    pixel-footprint one and sqrt(2) times as tall, not 9.6 times: the stretch runs nearly along the
    line of sight, so re-rendering the input views is barely blurred by it."""
    cams = _forward_camera()
    d, y = 150.0 / 10.5, 1.5  # pixel (row 50, col 50) on the ground: z-depth d, camera y = 1.5 m
    depth = torch.full((1, 1, 80, 101), d, dtype=torch.float64)
    # The image Jacobian at the camera point (0, y, d): u = 100 x / z + 50.5, v = 100 y / z + 40.
    J = torch.tensor([[100.0 / d, 0, 0], [0, 100.0 / d, -100.0 * y / d**2]], dtype=torch.float64)
    R = cams.cam_to_ego[0, 0, :3, :3]
    spread = {}
    for footprint in ("pixel", "ground"):
        frames, size = footprint_frames(depth, cams, footprint, max_stretch=16.0)
        F, S = frames[0, 0, 50, 50], size[0, 0, 50, 50]
        cov_cam = R.T @ F @ torch.diag(S.square()) @ F.T @ R
        spread[footprint] = torch.linalg.eigvalsh(J @ cov_cam @ J.T).sqrt()  # px, ascending
    # Pixel rule: 1 px wide; 1 px tall plus its depth axis seen at y / d = 0.105 px per pixel side.
    torch.testing.assert_close(
        spread["pixel"], torch.tensor([1.0, math.sqrt(1 + 0.105**2)], dtype=torch.float64)
    )
    # Ground rule: the depth axis is stretched 1 / sin(elevation) = range / y = 9.6 pixel sides and is
    # seen at y / d px per side, so it adds range / d = sqrt(1 + 0.105^2) px in quadrature.
    torch.testing.assert_close(
        spread["ground"], torch.tensor([1.0, math.sqrt(2 + 0.105**2)], dtype=torch.float64)
    )


def test_an_unknown_footprint_is_refused():
    with pytest.raises(ValueError, match="footprint"):
        GaussianHeads(4, 8, 2, scale_min=0.5, scale_max=15.0, footprint="metres")
    with pytest.raises(ValueError, match="footprint"):
        footprint_frames(torch.ones(1, 1, 2, 2, dtype=torch.float64), _forward_camera(), "metres")
