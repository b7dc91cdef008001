"""Splat2BEV in the full model: the three stages freeze what they should, the optimiser groups carry
the configured learning rates, the reconstruction losses appear only in pre-training, and the
ablation switches are plain config keys."""

from __future__ import annotations

import pytest
import torch
from s2b_helpers import SMALL_CONFIG, small_batch

from bevkit.config import TrainConfig, build_config
from bevkit.geometry import BEVGrid
from bevkit.losses.bev import bev_loss
from bevkit.train.stages import configure_stage, resolve_stages
from bevkit.transforms.bev_model import build_bev_model
from bevkit.transforms.registry import get_transform_class
from bevkit.transforms.splat2bev import Splat2BEVConfig, Splat2BEVTransform

GRID = BEVGrid(x_bounds=(-20.0, 20.0), y_bounds=(-20.0, 20.0))
MONO = "view_transform.generator.monocular"


@pytest.fixture(scope="module")
def model():
    # Distillation is OFF here (no teacher weights): logged once, see test_splat2bev_teacher.py.
    return build_bev_model(
        "splat2bev",
        dict(
            SMALL_CONFIG,
            pretrain_lr=2e-4,
            head_lr=2e-4,
            joint_lr=3e-6,
            joint_generator_lr=None,
            monocular_lr=2e-6,
        ),
        backbone="tiny",
        feature_channels=16,
        bev_width=16,
        tasks=["vehicle"],
        grid=GRID,
    )


def _stage(model, name):
    return {s.name: s for s in model.view_transform.stages()}[name]


def _lr_of_each_parameter(model, groups) -> dict[str, float]:
    by_id = {id(p): g["lr"] for g in groups for p in g["params"]}
    return {n: by_id[id(p)] for n, p in model.named_parameters() if id(p) in by_id}


def test_registry_builds_splat2bev_and_the_stage_table():
    assert get_transform_class("splat2bev") is Splat2BEVTransform
    assert Splat2BEVTransform.needs_images
    stages = Splat2BEVTransform(dict(SMALL_CONFIG, distill=False), in_channels=16, grid=GRID).stages()
    assert [(s.name, s.objective, s.epochs) for s in stages] == [
        ("pretrain", "transform", 1),
        ("head", "bev", 2),
        ("joint", "bev", 1),
    ]
    # Without monocular weights the ViT trains at the stage's lr; with weights (or set) at 2e-6.
    free = Splat2BEVTransform(dict(SMALL_CONFIG, distill=False), in_channels=16, grid=GRID)
    assert free.monocular_lr is None and set(free.stages()[0].lr) == {"default"}
    kept = Splat2BEVTransform(dict(SMALL_CONFIG, distill=False, monocular_lr=2e-6), in_channels=16, grid=GRID)
    assert kept.stages()[0].lr == {MONO: 2e-6, "default": 1e-3}
    paper = build_config(["transform=splat2bev", "preset=paper"]).transform
    assert paper.monocular_lr == 2e-6
    assert (paper.pretrain_epochs, paper.head_epochs, paper.joint_epochs) == (10, 10, 20)
    assert (paper.pretrain_lr, paper.monocular_lr, paper.head_lr, paper.joint_lr) == (2e-4, 2e-6, 2e-4, 2e-6)
    assert (paper.loss_render, paper.loss_depth_l1, paper.loss_depth_silog, paper.loss_feat) == (
        1.0,
        0.2,
        0.8,
        0.1,
    )


def test_head_stage_freezes_the_generator_and_uses_its_lr(model):
    batch = small_batch(grid=GRID)
    stage = _stage(model, "head")
    groups = configure_stage(model, stage)
    assert {g["lr"] for g in groups} == {2e-4}
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all(n.startswith(("bev_encoder.", "heads.")) for n in trainable)
    model.zero_grad(set_to_none=True)
    model.train()
    out = model(batch)
    assert out.transform.losses == {}  # no re-rendering outside pre-training
    loss, _ = bev_loss(out.preds, batch.targets)
    loss.backward()
    for name, p in model.named_parameters():
        if name.startswith(("backbone.", "view_transform.")):
            assert p.grad is None, f"{name} got a gradient in the head stage"
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.bev_encoder.parameters())


def test_pretrain_stage_groups_and_reconstruction_losses(model):
    batch = small_batch(grid=GRID)
    groups = configure_stage(model, _stage(model, "pretrain"))
    lrs = _lr_of_each_parameter(model, groups)
    assert lrs, "pretrain trains nothing"
    for name, lr in lrs.items():
        assert name.startswith(
            ("backbone.", "view_transform.generator.", "view_transform.reconstruction_head.")
        )
        assert lr == (2e-6 if name.startswith(MONO + ".") else 2e-4), name
    assert any(n.startswith(MONO + ".vit.") for n in lrs) and any(n.startswith("backbone.") for n in lrs)
    assert not any(n.startswith(("bev_encoder.", "heads.")) for n in lrs)
    model.zero_grad(set_to_none=True)
    out = model(batch)
    assert set(out.transform.losses) == {"recon/render", "recon/depth_l1", "recon/depth_silog"}
    sum(out.transform.losses.values()).backward()
    # The reconstruction losses reach the shared backbone through the U-Net input.
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.backbone.parameters())
    assert any(
        p.grad is not None and p.grad.abs().sum() > 0
        for p in model.view_transform.generator.monocular.parameters()
    )
    with torch.no_grad():
        assert model(batch).transform.losses == {}  # evaluation never re-renders


def test_joint_stage_trains_everything_with_the_monocular_lr(model):
    groups = configure_stage(model, _stage(model, "joint"))
    lrs = _lr_of_each_parameter(model, groups)
    for name, lr in lrs.items():
        assert lr == (2e-6 if name.startswith(MONO + ".") else 3e-6), name
    names = set(lrs)
    for prefix in (
        "backbone.",
        "view_transform.generator.multiview.",
        "view_transform.generator.unet.",
        "bev_encoder.",
        "heads.",
    ):
        assert any(n.startswith(prefix) for n in names), prefix
    assert not any(n.startswith("view_transform.reconstruction_head.") for n in names)
    batch = small_batch(grid=GRID)
    model.zero_grad(set_to_none=True)
    out = model(batch)
    assert out.transform.losses == {}
    loss, _ = bev_loss(out.preds, batch.targets)
    loss.backward()  # L_BEV reaches the generator through the BEV splat
    assert model.view_transform.generator.heads.feature.weight.grad.abs().sum() > 0
    assert model.view_transform.generator.heads.depth.weight.grad.abs().sum() > 0


def test_joint_generator_lr_splits_the_generator_from_the_encoder_and_heads(model):
    # The fixture's own stages (joint_lr only) are above; here a low generator rate, as the CPU preset has.
    split = Splat2BEVTransform(
        dict(
            SMALL_CONFIG,
            distill=False,
            joint_lr=3e-3,
            joint_generator_lr=2e-5,
            monocular_lr=2e-6,
        ),
        in_channels=16,
        grid=GRID,
    )
    joint = {s.name: s for s in split.stages()}["joint"]
    lrs = _lr_of_each_parameter(model, configure_stage(model, joint))
    for name, lr in lrs.items():
        if name.startswith(MONO + "."):
            assert lr == 2e-6, name
        elif name.startswith(("backbone.", "view_transform.generator.")):
            assert lr == 2e-5, name
        else:
            assert name.startswith(("bev_encoder.", "heads.")) and lr == 3e-3, name
    assert {2e-6, 2e-5, 3e-3} == set(lrs.values())
    cpu = build_config(["transform=splat2bev"]).transform
    assert cpu.joint_generator_lr is not None and cpu.joint_generator_lr < cpu.joint_lr
    assert build_config(["transform=splat2bev", "preset=paper"]).transform.joint_generator_lr is None
    with pytest.raises(ValueError, match="joint_generator_lr must be > 0"):
        Splat2BEVConfig(joint_generator_lr=0.0)


def test_ablation_switches_are_plain_config_keys():
    for height in ("0", "3", "5"):
        cfg = build_config(["transform=splat2bev", f"transform.bev_camera_height={height}"])
        assert cfg.transform.bev_camera_height == float(height)
    cfg = build_config(["transform=splat2bev", "transform.distill=false", "train.stages=[pretrain,joint]"])
    assert cfg.transform.distill is False
    vt = Splat2BEVTransform(cfg.transform, in_channels=16, grid=GRID)
    chosen = resolve_stages(vt.stages(), cfg.train)
    assert [s.name for s in chosen] == ["pretrain", "joint"]
    assert [s.name for s in resolve_stages(vt.stages(), TrainConfig())] == ["pretrain", "head", "joint"]
    # A time budget's epochs_scale multiplies every stage's epochs, keeping the 1 : 2 : 1 of the preset.
    scaled = resolve_stages(vt.stages(), TrainConfig(epochs_scale=3))
    assert [s.epochs for s in scaled] == [3 * s.epochs for s in resolve_stages(vt.stages(), TrainConfig())]
    assert [s.epochs for s in scaled] == [3, 6, 3]
    with pytest.raises(ValueError, match="reconstruction must be one of"):
        Splat2BEVConfig(reconstruction="sometimes")
    with pytest.raises(ValueError, match="divisible by 8"):
        vt2 = Splat2BEVTransform(dict(SMALL_CONFIG, distill=False), in_channels=16, grid=GRID)
        batch = small_batch(image_hw=(60, 90), grid=GRID)
        from bevkit.transforms.base import TransformInputs

        vt2(
            TransformInputs(
                features=torch.zeros(1, 2, 16, 8, 12),
                cameras=batch.cameras.scaled(8),
                image_cameras=batch.cameras,
                grid=GRID,
                images=batch.images,
            )
        )


def test_after_stage_reports_reconstruction_after_pretraining_and_saves_pictures(model, tmp_path):
    from PIL import Image

    batch = small_batch(grid=GRID)
    metrics = model.view_transform.after_stage("pretrain", model, [batch, batch], tmp_path)
    coverage = {"recon/vehicle_coverage", "recon/vehicle_coverage_oracle"}
    gaussian_depth = {"recon/gaussian_abs_rel", "recon/gaussian_bias"}
    assert (
        set(metrics)
        == {"recon/psnr", "recon/abs_rel", "recon/delta1", "recon/views"} | coverage | gaussian_depth
    )
    assert metrics["recon/views"] == 4 and 0 < metrics["recon/psnr"] < 60 and metrics["recon/abs_rel"] > 0
    # Shares of the batch's vehicle cells (their values are tested in test_splat2bev_footprint.py).
    assert all(0 <= metrics[k] <= 1 for k in coverage)
    for name in ("reconstruction.png", "bev.png"):
        with Image.open(tmp_path / "pretrain" / name) as img:
            assert img.size[0] > 200 and img.size[1] > 100
    assert model.view_transform.after_stage("head", model, [batch], None) == {}
    assert model.view_transform.after_stage("joint", model, [], tmp_path) == {}


def test_the_report_covers_each_object_task_with_its_own_targets(model):
    import dataclasses

    from bevkit.transforms.splat2bev.bev_splat import bev_alpha
    from bevkit.transforms.splat2bev.report import oracle_batch_gaussians, reconstruction_report

    batch = small_batch(grid=GRID)
    vehicle = batch.targets["vehicle"]
    X, Y = GRID.shape
    # Pedestrian cells elsewhere than the vehicle's: a 2 x 2 block ahead, a 1 x 3 strip behind.
    seg = torch.zeros_like(vehicle.seg)
    seg[:, :, X // 2 + 3 : X // 2 + 5, Y // 2 : Y // 2 + 2] = 1.0
    seg[:, :, X // 2 - 12, Y // 2 - 1 : Y // 2 + 2] = 1.0
    pedestrian = dataclasses.replace(vehicle, seg=seg, center=seg.clone())
    batch = dataclasses.replace(batch, targets={"vehicle": vehicle, "pedestrian": pedestrian})

    report = reconstruction_report(model, [batch])
    vt, c = model.view_transform, model.view_transform.config
    was_training = model.training
    model.eval()
    with torch.no_grad():
        splats = {
            "": vt.generate(model.transform_inputs(batch))[0],
            "_oracle": oracle_batch_gaussians(batch, c),
        }
        for suffix, gaussians in splats.items():
            covered = bev_alpha(gaussians, GRID, c.bev_camera_height) > 0.5  # [B, X, Y]
            for task, target in (("vehicle", vehicle), ("pedestrian", pedestrian)):
                cells = target.seg[:, 0] > 0.5
                expected = float((covered & cells).sum()) / float(cells.sum())
                assert report[f"{task}_coverage{suffix}"] == pytest.approx(expected), (task, suffix)
    model.train(was_training)
    # The two tasks' figures are their own cells', not one task's twice (these cells differ).
    assert report["pedestrian_coverage_oracle"] != report["vehicle_coverage_oracle"]


def test_pictures_hook_draws_one_batch_mid_stage_as_the_stage_end_does(model, tmp_path):
    import numpy as np
    from PIL import Image

    batch = small_batch(grid=GRID)
    model.train()
    out_dir = tmp_path / "pictures" / "head" / "step-000010"
    paths = model.view_transform.pictures(model, batch, out_dir)
    assert paths == [out_dir / "reconstruction.png", out_dir / "bev.png"]
    assert sorted(p.name for p in out_dir.iterdir()) == ["bev.png", "reconstruction.png"]  # no temp files
    assert model.training and model.view_transform.training  # the training mode is restored
    # The same pictures as the end of a stage draws for that batch, pixel for pixel.
    model.view_transform.after_stage("head", model, [batch], tmp_path / "end")
    for path in paths:
        with Image.open(path) as mid, Image.open(tmp_path / "end" / "head" / path.name) as end:
            assert mid.size == end.size and np.array_equal(np.asarray(mid), np.asarray(end))


def test_pca_rgb_puts_the_strongest_pattern_first():
    from bevkit.transforms.splat2bev.pictures import pca_rgb

    gen = torch.Generator().manual_seed(0)
    strong = torch.randn(20, 30, generator=gen)
    weak = torch.randn(20, 30, generator=gen)
    dirs = torch.linalg.qr(torch.randn(8, 2, generator=gen))[0]  # two orthonormal feature directions
    feats = 5.0 * strong[None] * dirs[:, 0, None, None] + 1.0 * weak[None] * dirs[:, 1, None, None]
    rgb = pca_rgb(feats)
    assert rgb.shape == (20, 30, 3) and rgb.min() >= 0 and rgb.max() <= 1
    corr = torch.corrcoef(
        torch.stack([rgb[..., 0].flatten(), strong.flatten(), rgb[..., 1].flatten(), weak.flatten()])
    )
    assert abs(corr[0, 1]) > 0.95 and abs(corr[2, 3]) > 0.95
    masked = pca_rgb(feats, mask=torch.zeros(20, 30, dtype=torch.bool))
    assert masked.abs().sum() == 0


def test_undecoded_forward_has_the_same_losses_and_splats_nothing(model, monkeypatch):
    """What the pretrain stage runs (``decode=False``): the same reconstruction losses, no BEV splat."""
    configure_stage(model, _stage(model, "pretrain"))  # the reconstruction losses are on
    batch = small_batch(grid=GRID)
    vt = model.view_transform
    was_training = model.training
    model.eval()  # one deterministic forward for both calls
    splats = []
    real = vt.splat_bev
    monkeypatch.setattr(vt, "splat_bev", lambda g: splats.append(1) or real(g))
    full = model(batch)  # with grad: the reconstruction losses are computed only then
    undecoded = model(batch, decode=False)
    model.train(was_training)
    assert len(splats) == 1 and undecoded.transform.bev is None and undecoded.preds == {}
    assert set(undecoded.transform.losses) == set(full.transform.losses) and full.transform.losses
    for name, value in full.transform.losses.items():
        torch.testing.assert_close(undecoded.transform.losses[name], value, rtol=0, atol=0)


def test_the_report_gives_the_gaussians_own_depth_error_against_a_per_pixel_loop(model):
    """``gaussian_abs_rel`` / ``gaussian_bias``: each Gaussian's z-depth against the reference depth
    of the image pixel under its grid centre, per view, then averaged over the views."""
    from bevkit.transforms.splat2bev.report import reconstruction_report

    batch = small_batch(grid=GRID)
    report = reconstruction_report(model, [batch])
    was_training = model.training
    model.eval()
    with torch.no_grad():
        pred = model.view_transform.generate(model.transform_inputs(batch))[0].depth.double()
    model.train(was_training)
    B, N, _, h, w = pred.shape
    H, W = batch.depth.shape[-2:]
    per_view_abs, per_view_bias = [], []
    for b in range(B):
        for n in range(N):
            rels = []
            for i in range(h):
                for j in range(w):
                    row, col = int((i + 0.5) * H / h), int((j + 0.5) * W / w)
                    ref = float(batch.depth[b, n, 0, row, col])
                    if bool(batch.depth_valid[b, n, 0, row, col]) and ref > 0:
                        rels.append((float(pred[b, n, 0, i, j]) - ref) / ref)
            if rels:
                per_view_abs.append(sum(abs(r) for r in rels) / len(rels))
                per_view_bias.append(sum(rels) / len(rels))
    assert len(per_view_abs) == B * N  # both views see the ground
    assert report["gaussian_abs_rel"] == pytest.approx(sum(per_view_abs) / len(per_view_abs), rel=1e-5)
    assert report["gaussian_bias"] == pytest.approx(sum(per_view_bias) / len(per_view_bias), rel=1e-5)
    assert report["gaussian_abs_rel"] > 0.01  # an untrained generator is measurably off
