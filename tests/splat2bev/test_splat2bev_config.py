"""Splat2BEV's presets: overlays of only what differs from the defaults, resolving to the same values as
before they became overlays (the values below were read from the code before the change)."""

from __future__ import annotations

import dataclasses

import pytest
from omegaconf import OmegaConf

from bevkit.config import build_config
from bevkit.config.schema import ADDED_TRANSFORM_FIELDS
from bevkit.transforms.splat2bev import Splat2BEVConfig

CPU = {
    "feature_dim": 32,
    "image_scale": 0.5,
    "gaussian_stride": 2,
    "num_depth_candidates": 32,
    "near": 1.0,
    "far": 60.0,
    "initial_depth": 10.0,
    "multiview_channels": 32,
    "attention_blocks": 1,
    "attention_heads": 2,
    "attention_window": 8,
    "cross_view_pool": 8,
    "cost_volume_stride": 8,
    "matching_channels": 32,
    "monocular_preset": "tiny",
    "monocular_weights": "auto",  # issue 13: the synthetic stand-in on the demo world
    "monocular_layers": [],
    "monocular_input_scale": 1.0,
    "monocular_channels": 32,
    "use_backbone_features": True,
    "unet_channels": [32, 48, 64],
    "scale_min": 0.5,
    "scale_max": 15.0,
    "scale_footprint": "ground",  # added with issue 13: the CPU preset departs from MVSplat's "pixel"
    "scale_max_stretch": 8.0,
    "reconstruction": "auto",
    "render_stride": 8,
    "distill": True,
    "teacher_weights": "auto",  # issue 13: the synthetic stand-in on the demo world
    "teacher_preset": "tiny",  # the stand-in's size; the paper preset keeps vits14
    "teacher_cache_dir": None,
    "loss_render": 1.0,
    "loss_depth_l1": 0.2,
    "loss_depth_silog": 0.8,
    "loss_feat": 0.1,
    "depth_min_valid": 0.1,
    "bev_camera_height": 3.0,
    "bev_opacity_channel": True,
    "bev_height_channel": True,
    "bev_colour_channel": True,
    "render_backend": "auto",
    "pretrain_epochs": 1,
    "head_epochs": 2,
    "joint_epochs": 1,
    "pretrain_lr": 1e-3,
    "monocular_lr": None,
    "head_lr": 2e-3,
    "joint_lr": 5e-4,
    "joint_generator_lr": 2e-5,
    # Added since; hashed only off this value (bevkit.config.schema.ADDED_TRANSFORM_FIELDS).
    "oracle_geometry": False,
    "loss_gaussian_depth": 0.0,  # not the paper's; off in both presets
    "oracle_depth_scale": 1.0,  # diagnostics of the oracle
    "oracle_depth_noise": 0.0,
}
PAPER = {
    **CPU,
    "feature_dim": 128,
    "image_scale": 1.0,
    "gaussian_stride": 4,
    "num_depth_candidates": 128,
    "multiview_channels": 128,
    "attention_blocks": 6,
    "attention_heads": 4,
    "cost_volume_stride": 4,
    "matching_channels": 128,
    "monocular_preset": "vits14",
    "monocular_channels": 128,
    "unet_channels": [128, 128, 256, 256],
    "scale_footprint": "pixel",
    "monocular_weights": None,  # the paper's weights are real files, given by path
    "teacher_weights": None,
    "teacher_preset": "vits14",
    "render_stride": 4,
    "bev_height_channel": False,
    "bev_colour_channel": False,
    "pretrain_epochs": 10,
    "head_epochs": 10,
    "joint_epochs": 20,
    "pretrain_lr": 2e-4,
    "monocular_lr": 2e-6,
    "head_lr": 2e-4,
    "joint_lr": 2e-6,
    "joint_generator_lr": None,
}


def resolved(*overrides: str) -> dict:
    cfg = build_config(["transform=splat2bev", *overrides]).transform
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


@pytest.mark.parametrize(
    ("overrides", "expected"), [((), CPU), (("preset=paper",), PAPER)], ids=["cpu", "paper"]
)
def test_presets_resolve_to_the_values_of_before(overrides, expected):
    values = resolved(*overrides)
    # No field renamed, none added outside ADDED_TRANSFORM_FIELDS: results and fingerprints use the keys.
    assert set(values) == set(expected)
    assert all(expected[k] == v for k, v in ADDED_TRANSFORM_FIELDS.items() if k in expected)
    for name, value in expected.items():
        assert values[name] == value and type(values[name]) is type(value), name


def test_the_defaults_are_the_cpu_preset_and_a_preset_lists_only_what_differs():
    assert resolved("preset=cpu") == resolved() == dataclasses.asdict(Splat2BEVConfig())
    defaults = OmegaConf.structured(Splat2BEVConfig)
    for preset, items in Splat2BEVConfig.PRESETS.items():
        keys = [item.split("=", 1)[0] for item in items]
        assert len(keys) == len(set(keys)), f"preset {preset!r} sets a key twice"
        overlay = OmegaConf.from_dotlist(items)
        for key in keys:
            assert overlay[key] != defaults[key], f"preset {preset!r} restates the default {key}"
