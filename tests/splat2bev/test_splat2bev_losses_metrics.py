"""Reconstruction losses and metrics against per-pixel loops and hand-worked values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevkit.losses.reconstruction import (
    ReconstructionLossWeights,
    depth_l1_loss,
    feature_cosine_loss,
    reconstruction_losses,
    render_loss,
    silog_loss,
)
from bevkit.transforms.splat2bev.metrics import (
    ReconstructionMeter,
    depth_abs_rel,
    depth_delta_accuracy,
    depth_rel_bias,
    psnr,
)


def _depth_case(seed=0):
    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(3, 1, 5, 7, generator=g, dtype=torch.float64) * 20 + 0.5
    ref = torch.rand(3, 1, 5, 7, generator=g, dtype=torch.float64) * 20 + 0.5
    valid = torch.rand(3, 1, 5, 7, generator=g) > 0.4
    valid[2] = False  # a view without any reference pixel
    return pred, ref, valid


def _loop_per_view(pred, ref, valid, fn):
    values = []
    for v in range(pred.shape[0]):
        pairs = [
            (pred[v, 0, i, j].item(), ref[v, 0, i, j].item())
            for i in range(pred.shape[2])
            for j in range(pred.shape[3])
            if valid[v, 0, i, j]
        ]
        if pairs:
            values.append(fn(pairs))
    return values


def test_depth_l1_and_silog_equal_per_pixel_loops():
    pred, ref, valid = _depth_case()
    l1 = _loop_per_view(pred, ref, valid, lambda ps: sum(abs(p - r) for p, r in ps) / len(ps))
    assert depth_l1_loss(pred, ref, valid).item() == pytest.approx(np.mean(l1), rel=1e-12)

    def silog(ps):
        d = [math.log(p) - math.log(r) for p, r in ps]
        return sum(x * x for x in d) / len(d) - (sum(d) / len(d)) ** 2

    want = np.mean(_loop_per_view(pred, ref, valid, silog))
    assert silog_loss(pred, ref, valid).item() == pytest.approx(want, rel=1e-10)


def test_silog_is_scale_invariant_and_l1_is_not():
    pred, ref, valid = _depth_case(1)
    assert silog_loss(pred * 3.7, ref, valid).item() == pytest.approx(
        silog_loss(pred, ref, valid).item(), rel=1e-9
    )
    assert silog_loss(ref * 2.0, ref, valid).item() == pytest.approx(0.0, abs=1e-12)
    assert depth_l1_loss(ref * 2.0, ref, valid).item() > 1.0


def test_depth_losses_without_any_valid_pixel_are_zero_with_a_gradient_path():
    pred = torch.rand(2, 1, 3, 3, requires_grad=True)
    none = torch.zeros(2, 1, 3, 3, dtype=torch.bool)
    for fn in (depth_l1_loss, silog_loss):
        out = fn(pred, torch.ones(2, 1, 3, 3), none)
        assert out.item() == 0.0
        out.backward()


def test_render_and_feature_losses_hand_worked():
    rendered = torch.zeros(1, 3, 2, 2)
    target = torch.zeros(1, 3, 2, 2)
    target[0, 0, 0, 0] = 1.0  # one of 12 entries off by one
    assert render_loss(rendered, target).item() == pytest.approx(1 / 12)
    # [V, C, h, w] from per-pixel vectors: pixel 0 of a is (1, 1), pixel 1 is (1, 0); b is (1, 0) at both.
    a = torch.tensor([[1.0, 1.0], [1.0, 0.0]]).T.reshape(1, 2, 1, 2)
    b = torch.tensor([[1.0, 0.0], [1.0, 0.0]]).T.reshape(1, 2, 1, 2)
    assert a[0, :, 0, 0].tolist() == [1.0, 1.0] and a[0, :, 0, 1].tolist() == [1.0, 0.0]
    assert b[0, :, 0, 0].tolist() == [1.0, 0.0] and b[0, :, 0, 1].tolist() == [1.0, 0.0]
    # cos = 1/sqrt(2) at pixel 0 and 1 at pixel 1
    assert feature_cosine_loss(a, b).item() == pytest.approx((1 - 1 / math.sqrt(2)) / 2)
    mask = torch.tensor([True, False]).reshape(1, 1, 1, 2)
    assert feature_cosine_loss(a, b, mask).item() == pytest.approx(1 - 1 / math.sqrt(2))


def test_reconstruction_losses_apply_the_paper_weights():
    torch.manual_seed(0)
    col, tgt = torch.rand(2, 3, 4, 4), torch.rand(2, 3, 4, 4)
    d, r = torch.rand(2, 1, 4, 4) + 1, torch.rand(2, 1, 4, 4) + 1
    v = torch.ones(2, 1, 4, 4, dtype=torch.bool)
    fs, ft = torch.randn(2, 6, 4, 4), torch.randn(2, 6, 4, 4)
    w = ReconstructionLossWeights()
    assert (w.render, w.depth_l1, w.depth_silog, w.feat) == (1.0, 0.2, 0.8, 0.1)
    out = reconstruction_losses(col, tgt, d, r, v, fs, ft, w)
    assert set(out) == {"render", "depth_l1", "depth_silog", "feat"}
    assert out["depth_l1"].item() == pytest.approx(0.2 * depth_l1_loss(d, r, v).item())
    assert out["depth_silog"].item() == pytest.approx(0.8 * silog_loss(d, r, v).item())
    assert out["feat"].item() == pytest.approx(0.1 * feature_cosine_loss(fs, ft).item())
    only_render = reconstruction_losses(col, tgt)
    assert set(only_render) == {"render"}
    no_feat = reconstruction_losses(col, tgt, d, r, v, fs, ft, ReconstructionLossWeights(feat=0.0))
    assert "feat" not in no_feat
    with pytest.raises(ValueError, match="depth_valid"):
        reconstruction_losses(col, tgt, d, r, None)


def test_psnr_absrel_delta_against_numpy():
    g = torch.Generator().manual_seed(5)
    a = torch.rand(2, 3, 6, 6, generator=g)
    b = (a + 0.1 * torch.randn(2, 3, 6, 6, generator=g)).clamp(0, 1)
    for v in range(2):
        mse = np.mean((a[v].clamp(0, 1).numpy() - b[v].numpy()) ** 2)
        assert psnr(a, b)[v].item() == pytest.approx(10 * np.log10(1 / mse), rel=1e-5)
    pred, ref, valid = _depth_case(2)
    ab = _loop_per_view(pred, ref, valid, lambda ps: np.mean([abs(p - r) / r for p, r in ps]))
    dl = _loop_per_view(pred, ref, valid, lambda ps: np.mean([max(p / r, r / p) < 1.25 for p, r in ps]))
    bias = _loop_per_view(pred, ref, valid, lambda ps: np.mean([(p - r) / r for p, r in ps]))
    got_ab = depth_abs_rel(pred, ref, valid)
    got_dl = depth_delta_accuracy(pred, ref, valid)
    got_bias = depth_rel_bias(pred, ref, valid)
    assert torch.isnan(got_ab[2]) and torch.isnan(got_dl[2]) and torch.isnan(got_bias[2])
    np.testing.assert_allclose(got_bias[:2].numpy(), bias, rtol=1e-10)
    # Hand-worked bias: 1.2 and 0.9 against 1.0 -> (+0.2 - 0.1) / 2 = +0.05 (too far, on average).
    p, r = torch.tensor([1.2, 0.9]).view(1, 1, 1, 2), torch.ones(1, 1, 1, 2)
    assert depth_rel_bias(p, r, torch.ones_like(p, dtype=torch.bool)).item() == pytest.approx(0.05)
    np.testing.assert_allclose(got_ab[:2].numpy(), ab, rtol=1e-10)
    np.testing.assert_allclose(got_dl[:2].numpy(), dl, rtol=1e-10)
    # Hand-worked delta: ratios 1.2 (good), 1.3 (bad), 1/1.1 (good) -> 2/3.
    p = torch.tensor([1.2, 1.3, 1.0]).view(1, 1, 1, 3)
    r = torch.tensor([1.0, 1.0, 1.1]).view(1, 1, 1, 3)
    assert depth_delta_accuracy(p, r, torch.ones_like(p, dtype=torch.bool)).item() == pytest.approx(2 / 3)


def test_meter_averages_views_and_skips_views_without_depth():
    pred, ref, valid = _depth_case(3)
    col = torch.rand(3, 3, 5, 7)
    meter = ReconstructionMeter()
    meter.update(col, col * 0.9, pred, ref, valid)
    meter.update(col, col * 0.8)  # no depth: PSNR only
    out = meter.compute()
    assert out["views"] == 6
    assert out["psnr"] == pytest.approx(
        torch.cat([psnr(col, col * 0.9), psnr(col, col * 0.8)]).mean().item(), rel=1e-6
    )
    assert out["abs_rel"] == pytest.approx(depth_abs_rel(pred, ref, valid)[:2].mean().item(), rel=1e-6)
    assert math.isnan(out["gaussian_abs_rel"])  # no Gaussian depths given
    meter.update_gaussian_depth(pred, ref, valid)
    out = meter.compute()
    assert out["gaussian_abs_rel"] == pytest.approx(out["abs_rel"], rel=1e-6)  # the same pairs
    assert out["gaussian_bias"] == pytest.approx(depth_rel_bias(pred, ref, valid)[:2].mean().item(), rel=1e-6)
    empty = ReconstructionMeter().compute()
    assert math.isnan(empty["psnr"]) and empty["views"] == 0
