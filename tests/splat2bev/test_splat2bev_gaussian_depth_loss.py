"""``transform.loss_gaussian_depth``: the depth terms on each Gaussian's own depth (not the paper's)."""

from __future__ import annotations

import pytest
import torch
from s2b_helpers import SMALL_CONFIG, image_only_inputs, inputs_with_depth, ring_cameras, small_batch

from bevkit.config import config_fingerprint
from bevkit.eval.results import run_key
from bevkit.geometry import BEVGrid
from bevkit.losses.reconstruction import (
    ReconstructionLossWeights,
    depth_l1_loss,
    gaussian_depth_loss,
    silog_loss,
)
from bevkit.transforms.splat2bev import Splat2BEVTransform
from bevkit.transforms.splat2bev.gaussians import grid_reference_depth, oracle_gaussians


def test_grid_reference_depth_takes_the_image_pixel_under_each_grid_centre():
    """At stride 4, grid pixel (i, j) covers image pixels 4i..4i+3 and its centre (4j + 2, 4i + 2)
    lies on image pixel (4i + 2, 4j + 2), by hand; invalid pixels give depth 0 and no validity."""
    cams = ring_cameras(batch=2, image_hw=(32, 48), cameras=(0, 3), dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(2, 2, 1, 32, 48, generator=g, dtype=torch.float64) * 50 + 1
    valid = torch.rand(2, 2, 1, 32, 48, generator=g) > 0.3
    ref, ok = grid_reference_depth(depth, valid, cams, cams.scaled(4))
    assert ref.shape == ok.shape == (2, 2, 1, 8, 12) and ok.dtype == torch.bool
    for b in range(2):
        for n in range(2):
            for i in range(8):
                for j in range(12):
                    want_ok = bool(valid[b, n, 0, 4 * i + 2, 4 * j + 2])
                    want = float(depth[b, n, 0, 4 * i + 2, 4 * j + 2]) if want_ok else 0.0
                    assert bool(ok[b, n, 0, i, j]) == want_ok
                    assert float(ref[b, n, 0, i, j]) == want


def test_grid_reference_depth_is_the_oracle_gaussians_depth():
    """The term holds each Gaussian to what the oracle (and the report's Gaussian AbsRel) uses."""
    cams = ring_cameras(batch=1, image_hw=(64, 96), cameras=(0, 4), dtype=torch.float64)
    depth = torch.rand(1, 2, 1, 64, 96, dtype=torch.float64) * 30 + 2
    valid = torch.rand(1, 2, 1, 64, 96) > 0.2
    ref, ok = grid_reference_depth(depth, valid, cams, cams.scaled(4))
    oracle = oracle_gaussians(depth, valid, cams, cams.scaled(4), span=7.75)
    assert torch.equal(ok.flatten(), oracle.opacities.flatten() > 0)
    torch.testing.assert_close(ref[ok], oracle.depth[ok])


def test_gaussian_depth_loss_is_the_weighted_depth_terms():
    g = torch.Generator().manual_seed(1)
    depth = torch.rand(3, 1, 4, 6, generator=g, dtype=torch.float64) * 20 + 1
    ref = torch.rand(3, 1, 4, 6, generator=g, dtype=torch.float64) * 20 + 1
    valid = torch.rand(3, 1, 4, 6, generator=g) > 0.3
    w = ReconstructionLossWeights(gaussian_depth=0.5)
    want = 0.5 * (0.2 * depth_l1_loss(depth, ref, valid) + 0.8 * silog_loss(depth, ref, valid))
    torch.testing.assert_close(gaussian_depth_loss(depth, ref, valid, w), want)
    assert float(gaussian_depth_loss(ref, ref, valid, w)) == pytest.approx(0.0, abs=1e-12)


def _transform(weight: float, oracle: bool = False) -> Splat2BEVTransform:
    torch.manual_seed(3)
    config = dict(
        SMALL_CONFIG, use_backbone_features=False, loss_gaussian_depth=weight, oracle_geometry=oracle
    )
    return Splat2BEVTransform(config, in_channels=1, grid=BEVGrid()).train()


def test_the_term_is_added_only_when_weighted_and_reaches_the_depth_head():
    """Weight 0 (both presets) adds no term and changes no other; a weight adds
    ``recon/gaussian_depth``, equal to the loss of the Gaussians' depth against the grid reference,
    and its gradient reaches the generator. With oracle geometry the Gaussians are at the
    reference: the term is 0."""
    batch = small_batch(image_hw=(64, 96), cameras=(0, 5))
    inputs = inputs_with_depth(batch)
    off, on = _transform(0.0), _transform(2.0)
    on.load_state_dict(off.state_dict())
    out_off, out_on = off(inputs), on(inputs)
    assert "recon/gaussian_depth" not in out_off.losses
    assert set(out_on.losses) == set(out_off.losses) | {"recon/gaussian_depth"}
    for name, value in out_off.losses.items():
        torch.testing.assert_close(out_on.losses[name], value)
    gaussians, _ = on.generate(inputs)
    ref, valid = grid_reference_depth(batch.depth, batch.depth_valid, batch.cameras, batch.cameras.scaled(4))
    valid = valid & (ref > on.config.depth_min_valid)
    flat = [t.flatten(0, 1) for t in (gaussians.depth, ref, valid)]
    want = gaussian_depth_loss(*flat, ReconstructionLossWeights(gaussian_depth=2.0))
    torch.testing.assert_close(out_on.losses["recon/gaussian_depth"], want)
    assert float(want.detach()) > 0
    out_on.losses["recon/gaussian_depth"].backward()
    grads = [p.grad for p in on.generator.parameters() if p.grad is not None]
    assert grads and any(bool(g.abs().sum() > 0) for g in grads)
    oracle = _transform(2.0, oracle=True)
    assert float(oracle(inputs).losses["recon/gaussian_depth"]) == pytest.approx(0.0, abs=1e-6)


def test_without_reference_depth_the_term_is_left_out():
    batch = small_batch(image_hw=(64, 96), cameras=(0, 5))
    assert "recon/gaussian_depth" not in _transform(1.0)(image_only_inputs(batch)).losses


def test_the_departure_is_noted_and_hashed_only_when_on():
    assert "NOT THE PAPER'S" in _transform(1.0).run_notes()["gaussian_depth_loss"]
    assert "gaussian_depth_loss" not in _transform(0.0).run_notes()
    saved = {"transform_name": "splat2bev", "task": "vehicle", "model": {}, "transform": {"feature_dim": 8}}
    off = {**saved, "transform": {"feature_dim": 8, "loss_gaussian_depth": 0.0}}
    on = {**saved, "transform": {"feature_dim": 8, "loss_gaussian_depth": 1.0}}
    assert config_fingerprint(off) == config_fingerprint(saved) != config_fingerprint(on)
    assert run_key(off) == run_key(saved) != run_key(on)


def test_a_negative_weight_is_refused():
    with pytest.raises(ValueError, match="loss_gaussian_depth must be >= 0"):
        _transform(-1.0)
