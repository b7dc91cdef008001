"""Splat2BEV geometry: unprojection, ring neighbours, inverse-depth candidates, the plane sweep,
windowed attention and the patch-grid alignment, each against an independent computation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from s2b_helpers import ring_cameras

from bevkit.geometry import Cameras, project_points
from bevkit.render import quaternion_to_rotation
from bevkit.transforms.splat2bev.gaussians import (
    GaussianHeads,
    expected_depth,
    unproject_gaussian_means,
)
from bevkit.transforms.splat2bev.monocular import patch_features_at_pixels
from bevkit.transforms.splat2bev.multiview import (
    inverse_depth_candidates,
    plane_sweep_cost_volume,
    ring_neighbours,
    window_self_attention,
)


def test_unproject_then_project_returns_pixel_centres_with_zero_offsets():
    torch.manual_seed(0)
    cams64 = ring_cameras(batch=2, image_hw=(224, 480), dtype=torch.float64).scaled(4)  # the 56 x 120 grid
    h, w = cams64.image_hw
    depth = torch.rand(2, 6, h, w, dtype=torch.float64) * 50 + 1
    means = unproject_gaussian_means(depth, torch.zeros(2, 6, h, w, 2, dtype=torch.float64), cams64)
    uv, z = project_points(means.flatten(2, 3), cams64.intrinsics, cams64.cam_to_ego)
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    centres = torch.tensor(np.stack([jj + 0.5, ii + 0.5], -1).reshape(-1, 2), dtype=torch.float64)
    torch.testing.assert_close(uv, centres.expand_as(uv), atol=1e-9, rtol=0)
    torch.testing.assert_close(z, depth.flatten(2), atol=1e-9, rtol=0)


def test_unproject_hand_worked_point_and_offsets():
    # One camera looking along ego +x from (1, 0, 1.5): f = 100, c = (50, 40).
    K = torch.tensor([[[[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor(
        [[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64
    )  # cols: right, down, fwd
    T[:3, 3] = torch.tensor([1.0, 0.0, 1.5])
    cams = Cameras(K, T[None, None], (80, 100))
    depth = torch.full((1, 1, 80, 100), 10.0, dtype=torch.float64)
    offsets = torch.zeros(1, 1, 80, 100, 2, dtype=torch.float64)
    offsets[0, 0, 39, 49] = torch.tensor([0.5, -0.25])
    means = unproject_gaussian_means(depth, offsets, cams)
    # Pixel (row 39, col 49) + offset has (u, v) = (50.0, 39.25): 0 m right, 0.075 m up, at 10 m ahead.
    torch.testing.assert_close(
        means[0, 0, 39, 49], torch.tensor([11.0, 0.0, 1.5 + 0.075], dtype=torch.float64)
    )
    # Pixel (row 0, col 0) at (0.5, 0.5): right -4.95 m (to the left), up 3.95 m.
    torch.testing.assert_close(means[0, 0, 0, 0], torch.tensor([11.0, 4.95, 1.5 + 3.95], dtype=torch.float64))


def test_ring_neighbours_follow_yaw_not_order():
    cams = ring_cameras()
    nb = ring_neighbours(cams.cam_to_ego)[0]
    # nuScenes order: FRONT, FRONT_RIGHT, BACK_RIGHT, BACK, BACK_LEFT, FRONT_LEFT
    expected = {0: {1, 5}, 1: {0, 2}, 2: {1, 3}, 3: {2, 4}, 4: {3, 5}, 5: {4, 0}}
    for i in range(6):
        assert set(nb[i].tolist()) == expected[i]
    # The clockwise (seen from above) neighbour of FRONT is FRONT_RIGHT.
    assert nb[0, 0].item() == 1 and nb[0, 1].item() == 5
    perm = [3, 0, 5, 1, 4, 2]
    nb_perm = ring_neighbours(cams.cam_to_ego[:, perm])[0]
    for i, cam in enumerate(perm):
        assert {perm[j] for j in nb_perm[i].tolist()} == expected[cam]


def test_inverse_depth_candidates_are_evenly_spaced_in_disparity():
    d = inverse_depth_candidates(1.0, 60.0, 32, dtype=torch.float64)
    assert d[0].item() == pytest.approx(60.0) and d[-1].item() == pytest.approx(1.0)
    steps = torch.diff(1.0 / d)
    torch.testing.assert_close(steps, torch.full_like(steps, (1.0 - 1 / 60) / 31))


def _stereo_rig(baseline: float = 0.5, f: float = 40.0, hw=(16, 24)) -> Cameras:
    """Two cameras looking along ego +x, the second ``baseline`` m to the right of the first."""
    K = torch.tensor([[f, 0, hw[1] / 2], [0, f, hw[0] / 2], [0, 0, 1.0]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64)
    T2 = T.clone()
    T2[1, 3] = -baseline
    return Cameras(K.expand(1, 2, 3, 3).clone(), torch.stack([T, T2])[None], hw)


def test_plane_sweep_matches_a_hand_computed_cost():
    torch.manual_seed(1)
    cams = _stereo_rig()
    h, w = cams.image_hw
    C = 5
    feats = torch.randn(1, 2, C, h, w, dtype=torch.float64)
    depths = torch.tensor([2.0, 4.0, 8.0], dtype=torch.float64)
    neighbours = torch.tensor([[[1], [0]]])
    cost, seen = plane_sweep_cost_volume(feats, cams, depths, neighbours)
    K = cams.intrinsics[0, 0].numpy()
    T_ji = (torch.linalg.inv(cams.cam_to_ego[0, 1]) @ cams.cam_to_ego[0, 0]).numpy()
    f_j = feats[0, 1].numpy()

    def bilinear(u, v):  # zero padding, pixel centres at +0.5
        x, y = u - 0.5, v - 0.5
        x0, y0 = math.floor(x), math.floor(y)
        out = np.zeros(C)
        for dy in (0, 1):
            for dx in (0, 1):
                xi, yi = x0 + dx, y0 + dy
                wgt = (1 - abs(x - xi)) * (1 - abs(y - yi))
                if 0 <= xi < w and 0 <= yi < h:
                    out += wgt * f_j[:, yi, xi]
        return out

    for i, j, d in [(5, 7, 0), (8, 12, 1), (3, 20, 2), (10, 3, 1)]:
        p = depths[d].item() * np.linalg.inv(K) @ np.array([j + 0.5, i + 0.5, 1.0])
        q = T_ji[:3, :3] @ p + T_ji[:3, 3]
        uv = K @ q
        u, v = uv[0] / uv[2], uv[1] / uv[2]
        if 0 <= u <= w and 0 <= v <= h:
            want = float(feats[0, 0, :, i, j].numpy() @ bilinear(u, v)) / math.sqrt(C)
        else:
            want = 0.0
        assert cost[0, 0, d, i, j].item() == pytest.approx(want, abs=1e-9)
    assert seen.shape == (1, 2, 1, h, w) and 0 < seen.mean() < 1


def test_plane_sweep_peaks_at_the_true_depth_of_a_plane():
    torch.manual_seed(2)
    cams = _stereo_rig(hw=(24, 40))
    h, w = cams.image_hw
    depths = torch.tensor([2.0, 3.0, 5.0, 8.0, 13.0], dtype=torch.float64)
    true = 2  # a fronto-parallel textured plane at 5 m
    C = 16
    texture = torch.randn(1, C, h, 3 * w, dtype=torch.float64)
    # Camera i sees texture column u; camera j (0.5 m right) sees it shifted by f * b / z pixels.
    shift = 40.0 * 0.5 / depths[true].item()
    xs = (torch.arange(w, dtype=torch.float64) + 0.5 + w) / (3 * w) * 2 - 1
    grid_i = torch.stack(
        torch.meshgrid(torch.linspace(-1, 1, h, dtype=torch.float64), xs, indexing="ij")[::-1], -1
    )
    grid_j = grid_i.clone()
    grid_j[..., 0] += 2 * shift / (3 * w)
    f_i = torch.nn.functional.grid_sample(texture, grid_i[None], align_corners=False)
    f_j = torch.nn.functional.grid_sample(texture, grid_j[None], align_corners=False)
    feats = torch.stack([f_i[0], f_j[0]])[None]
    cost, _ = plane_sweep_cost_volume(feats, cams, depths, torch.tensor([[[1], [0]]]))
    best = cost[0, 0].argmax(0)[4:-4, 12:-4]  # away from borders where camera j loses the view
    assert (best == true).float().mean() > 0.95


def test_window_attention_equals_a_per_window_loop():
    torch.manual_seed(3)
    attn = torch.nn.MultiheadAttention(8, 2, batch_first=True).double()
    x = torch.randn(2, 8, 7, 10, dtype=torch.float64)
    for window, shift in ((4, 0), (4, 2), (3, 1)):
        out = window_self_attention(x, attn, window, shift)
        ref = torch.zeros_like(x)
        rows = list(range(-shift, 7, window))
        cols = list(range(-shift, 10, window))
        for r0 in rows:
            for c0 in cols:
                r = [i for i in range(r0, r0 + window) if 0 <= i < 7]
                c = [j for j in range(c0, c0 + window) if 0 <= j < 10]
                if not r or not c:
                    continue
                tok = x[:, :, r][:, :, :, c].flatten(2).transpose(1, 2)  # [M, n, C]
                o, _ = attn(tok, tok, tok, need_weights=False)
                ref[:, :, r[0] : r[-1] + 1, c[0] : c[-1] + 1] = o.transpose(1, 2).reshape(
                    2, 8, len(r), len(c)
                )
        torch.testing.assert_close(out, ref, atol=1e-10, rtol=0)


def test_patch_features_are_sampled_at_the_right_image_position():
    # A patch map whose value is the patch column (channel 0) and row (channel 1): sampling at an output
    # pixel centre must give (u_img / 14 - 0.5, v_img / 14 - 0.5), the patch-centre coordinates.
    hp, wp = 4, 6
    feats = torch.stack(
        torch.meshgrid(
            torch.arange(hp, dtype=torch.float64), torch.arange(wp, dtype=torch.float64), indexing="ij"
        )[::-1]
    )[None]
    H, W = 56, 80  # padded to 56 x 84 by the ViT
    out = patch_features_at_pixels(feats, 14.0, (H, W), (14, 20))
    u_img = (torch.arange(20, dtype=torch.float64) + 0.5) * 4
    v_img = (torch.arange(14, dtype=torch.float64) + 0.5) * 4
    want_col = (u_img / 14 - 0.5).clamp(0, wp - 1)
    want_row = (v_img / 14 - 0.5).clamp(0, hp - 1)
    torch.testing.assert_close(out[0, 0], want_col.expand(14, 20))
    torch.testing.assert_close(out[0, 1], want_row[:, None].expand(14, 20))


def test_expected_depth_of_a_confident_candidate_and_its_refinement_bound():
    cands = inverse_depth_candidates(1.0, 60.0, 8)
    logits = torch.full((1, 8, 2, 2), -50.0)
    logits[:, 3] = 50.0
    d = expected_depth(logits, torch.zeros(1, 1, 2, 2), cands)
    torch.testing.assert_close(d, torch.full_like(d, cands[3].item()))
    d_up = expected_depth(logits, torch.full((1, 1, 2, 2), 100.0), cands)  # tanh -> 1: two spacings nearer
    disp = 1 / cands
    torch.testing.assert_close(1 / d_up, torch.full_like(d, (disp[3] + 2 * (disp[-1] - disp[0]) / 7).item()))


def test_quaternion_rotation_matches_the_geometry_module():
    from bevkit.geometry import quaternion_to_matrix

    q = torch.tensor([0.3, -0.5, 0.7, 0.2], dtype=torch.float64)
    torch.testing.assert_close(quaternion_to_rotation(q), torch.tensor(quaternion_to_matrix(q.tolist())))


def test_gaussian_heads_start_at_input_colour_and_bound_offsets_and_scales():
    torch.manual_seed(4)
    cams = ring_cameras(batch=1, image_hw=(32, 48), cameras=(0, 1))
    heads = GaussianHeads(6, 8, 5, scale_min=0.5, scale_max=15.0)
    hidden = torch.randn(2, 6, 32, 48) * 3
    colour = torch.rand(2, 3, 32, 48)
    cands = inverse_depth_candidates(1.0, 60.0, 8)
    g = heads(hidden, colour, cams, cands, batch=1)
    assert g.means.shape == (1, 2 * 32 * 48, 3) and g.features.shape == (1, 2 * 32 * 48, 5)
    torch.testing.assert_close(g.colours[0], colour.permute(0, 2, 3, 1).reshape(-1, 3))
    assert 0 < g.opacities.min() and g.opacities.max() < 1
    # Back in the camera, every mean is within half a pixel of its pixel centre, at its predicted depth.
    uv, z = project_points(g.means.view(1, 2, -1, 3), cams.intrinsics, cams.cam_to_ego)
    centres = torch.stack(
        torch.meshgrid(torch.arange(32) + 0.5, torch.arange(48) + 0.5, indexing="ij")[::-1], -1
    )
    assert (uv - centres.reshape(-1, 2)).abs().max() <= 0.5 + 1e-4
    torch.testing.assert_close(z, g.depth.view(1, 2, -1), rtol=1e-5, atol=1e-5)
    # Covariance eigenvalues are the squared scales: within [0.5, 15] * 0.1 * depth / f.
    eig = torch.linalg.eigvalsh(g.covariances[0].double()).clamp_min(0).sqrt()  # [G, 3]
    f = cams.intrinsics[0, :, 0, 0].repeat_interleave(32 * 48).double()
    footprint = 0.1 * g.depth.view(-1).double() / f
    assert (eig / footprint[:, None]).min() >= 0.5 - 1e-4
    assert (eig / footprint[:, None]).max() <= 15.0 + 1e-3


def test_plane_sweep_depth_chunks_and_checkpointing_change_nothing(monkeypatch):
    import bevkit.transforms.splat2bev.multiview as mv

    torch.manual_seed(5)
    cams = _stereo_rig()
    depths = torch.tensor([2.0, 3.0, 4.0, 6.0, 9.0], dtype=torch.float64)
    nb = torch.tensor([[[1], [0]]])
    feats = torch.randn(1, 2, 4, 16, 24, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(1, 2, 5, 16, 24, dtype=torch.float64)
    cost, _ = plane_sweep_cost_volume(feats, cams, depths, nb)
    (grad,) = torch.autograd.grad((cost * weight).sum(), feats)
    monkeypatch.setattr(mv, "_COST_CHUNK_ELEMENTS", 2 * 4 * 16 * 24 * 2)  # two depths per chunk
    cost_c, _ = plane_sweep_cost_volume(feats, cams, depths, nb)
    (grad_c,) = torch.autograd.grad((cost_c * weight).sum(), feats)
    torch.testing.assert_close(cost_c, cost, rtol=0, atol=1e-12)
    torch.testing.assert_close(grad_c, grad, rtol=0, atol=1e-12)


@pytest.mark.parametrize("gaussian_stride", [4, 2])
def test_generator_on_resized_images_keeps_means_on_the_original_cameras(gaussian_stride):
    import warnings

    from s2b_helpers import SMALL_CONFIG, image_only_inputs, small_batch

    from bevkit.geometry import BEVGrid
    from bevkit.transforms.splat2bev import Splat2BEVTransform

    torch.manual_seed(6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        vt = Splat2BEVTransform(
            dict(SMALL_CONFIG, image_scale=0.5, use_backbone_features=False, gaussian_stride=gaussian_stride),
            in_channels=1,
            grid=BEVGrid(),
        )
    batch = small_batch(image_hw=(64, 128), cameras=(0, 1, 5))
    with torch.no_grad():
        g, _ = vt.generate(image_only_inputs(batch))
    # 64 x 128 resized to 32 x 64, Gaussians on its 1/4 grid: 8 x 16 per camera, i.e. stride 8 of the
    # input; at gaussian_stride 2 on its 1/2 grid: 16 x 32, stride 4 of the input.
    h, w = 32 // gaussian_stride, 64 // gaussian_stride
    assert g.grid_hw == (h, w) and g.means.shape == (1, 3 * h * w, 3)
    uv, z = batch.cameras.scaled(2 * gaussian_stride).project(g.means.view(1, 3, -1, 3))
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    centres = torch.tensor(np.stack([jj, ii], -1).reshape(-1, 2), dtype=torch.float32)
    assert (uv - centres).abs().max() <= 0.5 + 1e-3
    torch.testing.assert_close(z, g.depth.view(1, 3, -1), rtol=1e-4, atol=1e-4)
