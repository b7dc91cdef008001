"""``transform.oracle_geometry``: the generator's Gaussians moved to the reference depth (a diagnostic)."""

from __future__ import annotations

import pytest
import torch
from s2b_helpers import SMALL_CONFIG, image_only_inputs, inputs_with_depth, small_batch

from bevkit.config import config_fingerprint
from bevkit.errors import UserInputError
from bevkit.eval.results import run_key
from bevkit.geometry import BEVGrid
from bevkit.transforms.splat2bev import Splat2BEVTransform


def _transform(oracle: bool) -> Splat2BEVTransform:
    torch.manual_seed(3)
    config = dict(SMALL_CONFIG, use_backbone_features=False, oracle_geometry=oracle)
    return Splat2BEVTransform(config, in_channels=1, grid=BEVGrid()).eval()


def test_oracle_geometry_puts_the_gaussians_on_the_ground_and_keeps_their_appearance():
    """Over a level ground (depth from the ray-plane intersection, s2b_helpers): every Gaussian with
    a depth lies on ego z = 0, below the horizon; opacities are the generator's there and 0 above
    it, and colours and features are the generator's unchanged."""
    batch = small_batch(image_hw=(64, 96), cameras=(0, 5))
    oracle, plain = _transform(oracle=True), _transform(oracle=False)
    plain.load_state_dict(oracle.state_dict())
    inputs = inputs_with_depth(batch)
    with torch.no_grad():
        learned, _ = plain.generate(inputs)
        moved, _ = oracle.generate(inputs)
    h, w = moved.grid_hw
    # Grid pixel (i, j) at stride 4 takes image pixel (4i + 2, 4j + 2): its validity.
    has_depth = batch.depth_valid[0, :, 0, 2::4, 2::4].reshape(-1)
    assert has_depth.any() and (~has_depth).any()
    assert moved.means[0][has_depth][:, 2].abs().max() < 1e-4
    assert not torch.allclose(learned.means[0][has_depth][:, 2], torch.zeros(()), atol=0.5)
    torch.testing.assert_close(moved.opacities[0][has_depth], learned.opacities[0][has_depth])
    assert bool((moved.opacities[0][~has_depth] == 0).all())
    assert torch.equal(moved.colours, learned.colours) and torch.equal(moved.features, learned.features)
    assert moved.depth.shape == learned.depth.shape == (1, 2, 1, h, w)


def test_the_forward_pass_splats_the_moved_gaussians():
    """With the setting on, the BEV features are the splat of the moved Gaussians, not of the learned
    ones (the re-rendered views, the report and the pictures read the same ``generate``)."""
    batch = small_batch(image_hw=(64, 96), cameras=(0, 5))
    inputs = inputs_with_depth(batch)
    oracle, plain = _transform(oracle=True), _transform(oracle=False)
    plain.load_state_dict(oracle.state_dict())
    with torch.no_grad():
        out = oracle(inputs)
        learned, _ = plain.generate(inputs)
        want = plain.splat_bev(plain.with_oracle_geometry(learned, inputs))
        unmoved = plain(inputs).bev
    torch.testing.assert_close(out.bev, want)
    assert not torch.allclose(out.bev, unmoved)


def test_oracle_geometry_without_reference_depth_is_a_one_line_error():
    batch = small_batch(image_hw=(64, 96), cameras=(0, 5))
    with pytest.raises(UserInputError, match="data.depth_source=exact") as info:
        with torch.no_grad():
            _transform(oracle=True)(image_only_inputs(batch))
    assert "\n" not in str(info.value)


def test_the_setting_is_noted_read_at_inference_and_hashed_only_when_on():
    """The run notes name it and the evaluator is told to load depth; a config saved before the
    setting existed has the fingerprint and run key of the same config with it off."""
    assert "ORACLE" in _transform(oracle=True).run_notes()["geometry"]
    assert "geometry" not in _transform(oracle=False).run_notes()
    assert Splat2BEVTransform.reads_depth_at_inference({"oracle_geometry": True})
    assert not Splat2BEVTransform.reads_depth_at_inference({})
    saved = {"transform_name": "splat2bev", "task": "vehicle", "model": {}, "transform": {"feature_dim": 8}}
    off = {**saved, "transform": {"feature_dim": 8, "oracle_geometry": False}}
    on = {**saved, "transform": {"feature_dim": 8, "oracle_geometry": True}}
    assert config_fingerprint(off) == config_fingerprint(saved) != config_fingerprint(on)
    assert run_key(off) == run_key(saved) != run_key(on)


def _perturbed(scale: float = 1.0, noise: float = 0.0) -> Splat2BEVTransform:
    torch.manual_seed(3)
    config = dict(
        SMALL_CONFIG,
        use_backbone_features=False,
        oracle_geometry=True,
        oracle_depth_scale=scale,
        oracle_depth_noise=noise,
    )
    return Splat2BEVTransform(config, in_channels=1, grid=BEVGrid()).eval()


def test_a_scaled_oracle_moves_every_gaussian_along_its_ray():
    """``oracle_depth_scale=1.25``: each Gaussian's depth is 1.25 x the true oracle's, and its mean
    lies on the same ray from its camera at 1.25 x the distance (by hand: centre + 1.25 (p - centre))."""
    batch = small_batch(image_hw=(64, 96), cameras=(0, 5))
    inputs = inputs_with_depth(batch)
    true, scaled = _perturbed(), _perturbed(scale=1.25)
    with torch.no_grad():
        g_true, _ = true.generate(inputs)
        g_scaled, _ = scaled.generate(inputs)
    has = batch.depth_valid[0, :, 0, 2::4, 2::4].reshape(-1)
    torch.testing.assert_close(g_scaled.depth.flatten()[has], 1.25 * g_true.depth.flatten()[has])
    N, (h, w) = 2, g_true.grid_hw
    centres = batch.cameras.cam_to_ego[0, :, :3, 3].repeat_interleave(h * w, dim=0)  # [N * h * w, 3]
    want = centres + 1.25 * (g_true.means[0] - centres)
    torch.testing.assert_close(g_scaled.means[0][has], want[has], rtol=1e-5, atol=1e-4)
    assert N * h * w == has.numel()


def test_a_noisy_oracle_has_the_log_normal_error_it_names():
    """``oracle_depth_noise=0.2``: log(depth / true depth) over the Gaussians has mean 0 and std 0.2
    (768 draws: within 15 %), and a second forward pass draws afresh."""
    batch = small_batch(image_hw=(64, 96), cameras=(0, 5))
    inputs = inputs_with_depth(batch)
    true, noisy = _perturbed(), _perturbed(noise=0.2)
    with torch.no_grad():
        g_true, _ = true.generate(inputs)
        first, _ = noisy.generate(inputs)
        second, _ = noisy.generate(inputs)
    has = batch.depth_valid[0, :, 0, 2::4, 2::4].reshape(-1)
    log_ratio = (first.depth.flatten()[has] / g_true.depth.flatten()[has]).log()
    assert has.sum() > 300
    assert abs(float(log_ratio.mean())) < 0.03 and 0.17 < float(log_ratio.std()) < 0.23
    assert not torch.allclose(first.depth, second.depth)


def test_the_perturbation_needs_the_oracle_and_is_noted_and_hashed_only_when_on():
    with pytest.raises(ValueError, match="oracle_geometry=true"):
        Splat2BEVTransform(dict(SMALL_CONFIG, oracle_depth_scale=1.2), in_channels=1, grid=BEVGrid())
    with pytest.raises(ValueError, match="oracle_depth_noise must be >= 0"):
        _perturbed(noise=-0.1)
    assert "times 1.25" in _perturbed(scale=1.25).run_notes()["geometry"]
    assert "times" not in _perturbed().run_notes()["geometry"]
    saved = {
        "transform_name": "splat2bev",
        "task": "vehicle",
        "model": {},
        "transform": {"oracle_geometry": True},
    }
    same = {
        **saved,
        "transform": {"oracle_geometry": True, "oracle_depth_scale": 1.0, "oracle_depth_noise": 0.0},
    }
    scaled = {**saved, "transform": {"oracle_geometry": True, "oracle_depth_scale": 1.25}}
    assert config_fingerprint(same) == config_fingerprint(saved) != config_fingerprint(scaled)
