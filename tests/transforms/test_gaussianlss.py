"""GaussianLSS: the depth bins against the authors' rule, the Gaussians against the weighted ray
points written out, the splat against the brute-force rasteriser and LSS's pooling, config
errors, the opacity filter, and an overfit on a tiny synthetic world."""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from overfit_world import OVERFIT_GRID, four_sample_batch, vehicle_iou

from bevkit.geometry import BEVGrid, Cameras
from bevkit.render import OrthoCamera
from bevkit.transforms.base import TransformConfigError, TransformInputs
from bevkit.transforms.gaussianlss import (
    GaussianLSSConfig,
    GaussianLSSTransform,
    gaussian_bin_centres,
    pixel_gaussians,
    splat_bev,
)
from bevkit.transforms.lss import voxel_pool

sys.path.insert(0, str(Path(__file__).parents[1] / "render"))
from render_reference import render_reference  # noqa: E402

GRID = BEVGrid(x_bounds=(-16.0, 16.0), y_bounds=(-16.0, 16.0), resolution=1.0)


def forward_camera(K, position=(1.0, 0.0, 1.5), hw=(3, 5)) -> Cameras:
    """One camera at ego ``position`` looking along ego +x: camera x = ego -y, y = ego -z, z = ego +x."""
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = torch.tensor(position)
    return Cameras(intrinsics=torch.as_tensor(K).view(1, 1, 3, 3), cam_to_ego=T.view(1, 1, 4, 4), image_hw=hw)


# ---------------------------------------------------------------------------- depth bins
def test_bin_centres_are_the_authors_cumulative_edges():
    """The authors' rule: edges = cumsum([start, step, ..., step]), centres between edges."""
    start, stop, count = 1.0, 61.0, 64
    edges = np.cumsum([start] + [(stop - start) / count] * count)
    expected = 0.5 * (edges[:-1] + edges[1:])
    got = gaussian_bin_centres(start, stop, count).numpy()
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)
    assert (got[0], got[-1]) == pytest.approx((1.46875, 60.53125))


# ---------------------------------------------------------------------------- Gaussians
def test_hand_worked_gaussian_on_the_optical_axis():
    """Principal-point pixel of a forward camera at (1, 0, 1.5), half the mass at bins 9 and 19.

    Bin centres 9.90625 and 19.28125 m: E[d] = 14.59375, Var[d] = 4.6875^2 = 21.97265625; the ray
    is ego +x, so the mean is (15.59375, 0, 1.5) and the covariance has only its xx entry,
    21.97265625 * 0.5^2 / 9 = 0.6103515625.
    """
    K = [[10.0, 0.0, 2.5], [0.0, 10.0, 1.5], [0.0, 0.0, 1.0]]  # pixel (1, 2)'s centre is (2.5, 1.5)
    cams = forward_camera(K)
    bins = gaussian_bin_centres(1.0, 61.0, 64)
    probs = torch.zeros(1, 1, 64, 3, 5)
    probs[..., 9, 1, 2] = probs[..., 19, 1, 2] = 0.5
    probs[..., 0, :, :] += probs.sum(2) == 0  # the other pixels: all mass on bin 0
    means, covs = pixel_gaussians(probs, cams, bins, 0.5)
    assert means[0, 0, 1, 2].tolist() == pytest.approx([15.59375, 0.0, 1.5], abs=1e-5)
    expected = torch.zeros(3, 3)
    expected[0, 0] = 0.6103515625
    torch.testing.assert_close(covs[0, 0, 1, 2], expected, atol=1e-6, rtol=1e-6)


def test_means_and_covariances_equal_the_weighted_ray_points(rig_factory):
    """Random distributions on the six-camera rig against the authors' form, in float64: every bin's
    ego point unprojected by hand, the mean and the covariance of those points under the weights."""
    cams = rig_factory(batch=1, image_hw=(224, 480), jitter=0.3, seed=3).scaled(32)  # 7 x 15 pixels
    h, w = 7, 15
    bins = gaussian_bin_centres(1.0, 61.0, 64)
    gen = torch.Generator().manual_seed(0)
    probs = (3.0 * torch.randn(1, 6, 64, h, w, generator=gen, dtype=torch.float64)).softmax(dim=2)
    means, covs = pixel_gaussians(probs, cams.to(dtype=torch.float64), bins.double(), 0.5)

    K = cams.intrinsics.double().numpy()[0]
    T = cams.cam_to_ego.double().numpy()[0]
    p = probs.numpy()[0]
    d = bins.double().numpy()
    for n in range(6):
        for i, j in [(0, 0), (3, 7), (6, 14), (2, 11)]:
            ray_cam = np.linalg.solve(K[n], [j + 0.5, i + 0.5, 1.0])
            points = np.stack([T[n, :3, :3] @ (dk * ray_cam) + T[n, :3, 3] for dk in d])  # [D, 3]
            weights = p[n, :, i, j]
            mean = weights @ points
            delta = points - mean
            cov = np.einsum("d,di,dj->ij", weights, delta, delta) * 0.5**2 / 9
            np.testing.assert_allclose(means[0, n, i, j].numpy(), mean, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(covs[0, n, i, j].numpy(), cov, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------------- the splat
def _concentrated_scene():
    """Six isolated pixels of a forward camera, each with all its depth in one bin (Var[d] = 0)."""
    K = [[8.0, 0.0, 4.0], [0.0, 8.0, 3.0], [0.0, 0.0, 1.0]]
    cams = forward_camera(K, position=(0.0, 0.0, 1.5), hw=(6, 8))
    bins = gaussian_bin_centres(1.0, 61.0, 64)
    pixels = [(1, 0, 3), (1, 7, 8), (2, 2, 12), (4, 5, 5), (3, 3, 14), (5, 1, 10)]  # (row, col, bin)
    probs = torch.zeros(1, 1, 64, 6, 8)
    probs[:, :, 0] = 1.0  # the other pixels sit at bin 0 and get opacity 0 below
    opacity = torch.zeros(1, 1, 6, 8)
    features = torch.zeros(1, 1, 6, 8, len(pixels))
    for g, (i, j, k) in enumerate(pixels):
        probs[0, 0, :, i, j] = 0.0
        probs[0, 0, k, i, j] = 1.0
        opacity[0, 0, i, j] = 0.2 + 0.1 * g
        features[0, 0, i, j, g] = 1.0  # one channel per pixel
    return cams, bins, probs, opacity, features, pixels


def test_concentrated_depth_splat_equals_the_brute_force_rasteriser():
    cams, bins, probs, opacity, features, _ = _concentrated_scene()
    means, covs = pixel_gaussians(probs, cams, bins, 0.5)
    flat = dict(
        means=means.view(1, -1, 3),
        covs=covs.view(1, -1, 3, 3),
        opac=opacity.view(1, -1),
        feats=features.view(1, 48, -1),
    )
    bev, kept = splat_bev(
        flat["means"], flat["covs"], flat["opac"], flat["feats"], GRID, 100.0, 0.01, backend="torch"
    )
    assert kept.tolist() == [6]
    keep = flat["opac"][0] > 0.01
    camera = OrthoCamera.bev(GRID, 100.0)
    ref, _, _, _ = render_reference(
        flat["means"][0][keep].numpy(),
        flat["covs"][0][keep].numpy(),
        flat["opac"][0][keep].numpy(),
        flat["feats"][0][keep].numpy(),
        "ortho",
        camera.intrinsics.numpy(),
        camera.world_to_cam.numpy(),
        GRID.n_y,
        GRID.n_x,
    )
    np.testing.assert_allclose(bev[0].permute(1, 2, 0).double().numpy(), ref, atol=2e-6)


def test_concentrated_depth_splat_is_lss_pooling_blurred_by_the_rasteriser_footprint():
    """LSS's pooling puts pixel g's feature in one cell; the splat peaks in that cell with value
    opacity * exp(-|offset|^2 / (2 * 0.3)) (offset: mean to cell centre, in pixels) and nowhere else."""
    cams, bins, probs, opacity, features, pixels = _concentrated_scene()
    context = features.permute(0, 1, 4, 2, 3)  # [B, N, C, h, w]
    pooled = voxel_pool(probs, context, cams, bins, GRID)[0]  # [C, X, Y]
    means, covs = pixel_gaussians(probs, cams, bins, 0.5)
    bev, _ = splat_bev(
        means.view(1, -1, 3),
        covs.view(1, -1, 3, 3),
        opacity.view(1, -1),
        features.view(1, 48, -1),
        GRID,
        100.0,
        0.01,
    )
    for g, (i, j, _) in enumerate(pixels):
        cell = divmod(int(pooled[g].flatten().argmax()), GRID.n_y)
        assert pooled[g].sum() == pytest.approx(1.0)
        assert divmod(int(bev[0, g].flatten().argmax()), GRID.n_y) == cell
        centre = GRID.cell_centers()[cell]  # ego (x, y) of that cell's centre
        offset_px = (means[0, 0, i, j, :2] - centre).norm() / GRID.resolution
        expected = float(opacity[0, 0, i, j]) * math.exp(-(offset_px**2) / (2 * 0.3))
        assert float(bev[0, g][cell]) == pytest.approx(expected, rel=1e-4)


def test_the_opacity_filter_drops_gaussians_and_their_gradients():
    cams, bins, probs, opacity, features, pixels = _concentrated_scene()
    means, covs = pixel_gaussians(probs, cams, bins, 0.5)
    opac = opacity.view(1, -1).clone()
    opac[opac > 0] = torch.tensor([0.005, 0.01, 0.3, 0.4, 0.011, 0.6])  # pixels in row-major order
    opac.requires_grad_(True)
    feats = features.view(1, 48, -1).clone().requires_grad_(True)
    bev, kept = splat_bev(means.view(1, -1, 3), covs.view(1, -1, 3, 3), opac, feats, GRID, 100.0, 0.01)
    assert kept.tolist() == [4]  # 0.005 and 0.01 are at most the filter
    bev.sum().backward()
    lit = opac.detach() > 0
    assert ((opac.grad != 0) == (lit & (opac.detach() > 0.01))).all()
    assert (feats.grad.abs().sum(-1)[0] > 0).sum() == 4


# ---------------------------------------------------------------------------- the module
def test_forward_shapes_and_a_wide_early_splat(rig_factory):
    """The untrained transform spreads each pixel over its whole ray (uniform-ish depth)."""
    grid = BEVGrid(x_bounds=(-20.0, 20.0), y_bounds=(-20.0, 20.0), resolution=1.0)
    t = GaussianLSSTransform(
        {"embed_dims": 8, "neck_channels": 16, "neck_blocks": 1}, in_channels=12, grid=grid
    )
    cams = rig_factory(batch=2, image_hw=(64, 128), jitter=0.3).scaled(8)
    feats = torch.randn(2, 6, 12, 8, 16)
    out = t(TransformInputs(features=feats, cameras=cams, image_cameras=cams, grid=grid))
    assert out.bev.shape == (2, 8, 40, 40) and torch.isfinite(out.bev).all()
    assert out.aux["depth"].shape == (2, 6, 64, 8, 16)
    assert out.aux["gaussians_kept"].tolist() == [6 * 8 * 16] * 2  # sigmoid(~0) = 0.5 > 0.01
    assert out.aux["depth_std"].mean() > 5.0  # metres: the spread of a near-uniform distribution
    assert t.out_channels == 8 and "gaussians" in t.run_notes()
    # The rasteriser "auto" picked on this device: numba on CPU (test_render_numba.py installs it).
    assert t.run_notes()["rasteriser"] == "numba ('auto' on cpu float32)"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"error_tolerance": -1.0}, "error_tolerance"),
        ({"error_tolerance": 0.0}, "error_tolerance"),
        ({"opacity_filter": 1.0}, "opacity_filter"),
        ({"opacity_filter": -0.1}, "opacity_filter"),
        ({"depth_start": 61.0}, "depth_start"),
        ({"depth_num": 0}, "depth_num"),
        ({"neck_channels": 30}, "neck_channels"),
        ({"bev_camera_height": 0.0}, "bev_camera_height"),
    ],
)
def test_config_errors_are_one_line(overrides, message):
    with pytest.raises(TransformConfigError, match=message) as err:
        GaussianLSSTransform(overrides, in_channels=16, grid=BEVGrid())
    assert "\n" not in str(err.value)


def test_defaults_are_the_authors_and_the_cpu_preset_differs_only_in_width():
    from bevkit.config import build_config

    cfg = GaussianLSSConfig()
    authors = (1.0, 61.0, 64, 128, 256, 3, 0.5, 0.01)
    assert (
        cfg.depth_start,
        cfg.depth_max,
        cfg.depth_num,
        cfg.embed_dims,
        cfg.neck_channels,
        cfg.neck_blocks,
        cfg.error_tolerance,
        cfg.opacity_filter,
    ) == authors
    cpu = build_config(["transform=gaussianlss"]).transform
    paper = build_config(["transform=gaussianlss", "preset=paper"]).transform
    assert (cpu.embed_dims, cpu.neck_channels) == (64, 64)
    assert (paper.embed_dims, paper.neck_channels, paper.error_tolerance) == (128, 256, 0.5)


# ---------------------------------------------------------------------------- overfit
OVERFIT_CONFIG = {"embed_dims": 16, "neck_channels": 32, "neck_blocks": 1}
OVERFIT_STEPS, OVERFIT_IOU, OVERFIT_DROP = 400, 0.70, 0.2


@pytest.mark.slow
def test_overfits_four_synthetic_samples(tmp_path):
    """4 samples of a tiny synthetic world, full-batch AdamW; vehicle IoU (eval mode) above 0.70,
    and at least 0.2 lower when each sample is given another sample's images and cameras.

    Measured: IoU 0.56 after 50 steps, 0.75 after 100 (where it stops), 0.46 with another sample's
    images; 84 s on one core of the 2-core dev machine while a training run used both.
    """
    from bevkit.losses.bev import bev_loss
    from bevkit.transforms import build_bev_model

    start = time.monotonic()
    batch = four_sample_batch(tmp_path)
    torch.manual_seed(0)
    model = build_bev_model(
        "gaussianlss",
        OVERFIT_CONFIG,
        backbone="tiny",
        feature_channels=16,
        bev_width=16,
        tasks=("vehicle",),
        grid=OVERFIT_GRID,
    )
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    iou = 0.0
    for step in range(1, OVERFIT_STEPS + 1):
        model.train()
        loss, _ = bev_loss(model(batch).preds, batch.targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 0:
            iou = vehicle_iou(model, batch)
            print(f"step {step}: loss {loss.item():.3f}, IoU {iou:.3f}, {time.monotonic() - start:.0f} s")
            if iou > OVERFIT_IOU:
                break
    assert iou > OVERFIT_IOU, f"vehicle IoU {iou:.3f} after {step} steps"
    rolled = Cameras(
        batch.cameras.intrinsics.roll(1, 0), batch.cameras.cam_to_ego.roll(1, 0), batch.cameras.image_hw
    )
    shuffled = dataclasses.replace(batch, images=batch.images.roll(1, 0), cameras=rolled)
    other = vehicle_iou(model, shuffled, targets=batch.targets)
    print(f"IoU with the images of another sample: {other:.3f}")
    assert other < iou - OVERFIT_DROP, (iou, other)
