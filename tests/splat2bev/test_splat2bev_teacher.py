"""The frozen DINO teacher: local weights only, features equal to the checkpoint's model, an atomic
per-image cache, and a loud 'distillation off' when no weights are given."""

from __future__ import annotations

import logging
import warnings

import pytest
import torch
from s2b_helpers import SMALL_CONFIG, small_batch, write_meta_checkpoint

from bevkit.geometry import BEVGrid
from bevkit.transforms.base import TransformInputs
from bevkit.transforms.splat2bev import Splat2BEVTransform
from bevkit.transforms.splat2bev import transform as transform_mod
from bevkit.transforms.splat2bev.monocular import build_vit
from bevkit.transforms.splat2bev.teacher import DINOTeacher, resolve_teacher


def test_no_weights_means_no_teacher_and_a_loud_status():
    with pytest.raises(ValueError, match="never done against a random teacher"):
        DINOTeacher("")
    teacher, status = resolve_teacher(True, None, "vits14", None)
    assert teacher is None and status.startswith("OFF") and "teacher_weights" in status
    teacher, status = resolve_teacher(False, "/does/not/matter.pth", "vits14", None)
    assert teacher is None and status == "off: transform.distill=false"


def test_teacher_features_are_the_checkpoint_models(tmp_path):
    source = write_meta_checkpoint(tmp_path / "teacher.pth", "tiny", seed=1)
    teacher = DINOTeacher(str(tmp_path / "teacher.pth"), preset="tiny", cache_dir="")
    images = torch.rand(2, 3, 42, 60)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        want = source.forward_intermediates(
            (images - mean) / std, indices=[3], norm=True, intermediates_only=True
        )[0]
    got = teacher.features(images)
    assert got.shape == (2, 96, 3, 5)  # 42 / 14 = 3 rows, 60 -> 70 / 14 = 5 cols
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert teacher.layout == "dinov2_meta" and not any(p.requires_grad for p in teacher.model.parameters())


def test_cache_stores_each_image_once_atomically_and_reads_it_back(tmp_path):
    write_meta_checkpoint(tmp_path / "teacher.pth", "tiny", seed=2)
    teacher = DINOTeacher(str(tmp_path / "teacher.pth"), preset="tiny", cache_dir=tmp_path / "cache")
    images = torch.rand(3, 3, 28, 42)
    first = teacher.features(images)
    assert (teacher.misses, teacher.hits) == (3, 0)
    files = sorted(teacher.cache_dir.rglob("*.pt"))
    assert len(files) == 3 and not list(teacher.cache_dir.rglob("*.tmp"))
    again = DINOTeacher(str(tmp_path / "teacher.pth"), preset="tiny", cache_dir=tmp_path / "cache")
    second = again.features(images[[2, 0]])
    assert (again.misses, again.hits) == (0, 2)
    torch.testing.assert_close(second, first[[2, 0]], rtol=1e-3, atol=2e-3)  # stored as float16
    # A corrupt entry is recomputed, not trusted.
    files[0].write_bytes(b"not a tensor")
    third = DINOTeacher(str(tmp_path / "teacher.pth"), preset="tiny", cache_dir=tmp_path / "cache")
    out = third.features(images)
    assert third.misses == 1 and third.hits == 2
    torch.testing.assert_close(out, first, rtol=1e-3, atol=2e-3)
    # Another image gets another key; another teacher file gets another folder.
    assert teacher.image_key(images[0]) != teacher.image_key(images[1])
    write_meta_checkpoint(tmp_path / "other.pth", "tiny", seed=3)
    other = DINOTeacher(str(tmp_path / "other.pth"), preset="tiny", cache_dir=tmp_path / "cache")
    assert other.cache_dir != teacher.cache_dir


def _inputs(batch, in_channels=4):
    cams = batch.cameras
    B, N = cams.intrinsics.shape[:2]
    feats = torch.randn(B, N, in_channels, 8, 12)
    return TransformInputs(
        features=feats,
        cameras=cams.scaled(8),
        image_cameras=cams,
        grid=BEVGrid(),
        images=batch.images,
        depth=batch.depth,
        depth_valid=batch.depth_valid,
    )


def test_transform_distils_with_a_teacher_and_says_so_without_one(tmp_path):
    write_meta_checkpoint(tmp_path / "teacher.pth", "tiny", seed=4)
    cfg = dict(
        SMALL_CONFIG,
        teacher_weights=str(tmp_path / "teacher.pth"),
        teacher_preset="tiny",
        teacher_cache_dir=str(tmp_path / "cache"),
        reconstruction="always",
    )
    vt = Splat2BEVTransform(cfg, in_channels=4, grid=BEVGrid())
    assert vt.distillation.startswith("on:")
    assert not any(k.startswith("teacher") for k in vt.state_dict())  # the teacher is never checkpointed
    out = vt(_inputs(small_batch()))
    assert set(out.losses) == {"recon/render", "recon/depth_l1", "recon/depth_silog", "recon/feat"}
    out.losses["recon/feat"].backward()
    assert vt.reconstruction_head.decoder.weight.grad.abs().sum() > 0
    assert (
        vt.generator.heads.feature.weight.grad.abs().sum() > 0
    )  # distillation reaches the Gaussian features

    quiet = Splat2BEVTransform(dict(SMALL_CONFIG, reconstruction="always"), in_channels=4, grid=BEVGrid())
    assert quiet.run_notes()["distillation"].startswith("OFF")
    assert quiet.reconstruction_head.decoder is None
    assert "recon/feat" not in quiet(_inputs(small_batch())).losses
    off = Splat2BEVTransform(dict(cfg, distill=False), in_channels=4, grid=BEVGrid())
    assert off.teacher is None and off.distillation == "off: transform.distill=false"


def test_distillation_off_is_said_once_through_logging(monkeypatch, caplog):
    monkeypatch.setattr(transform_mod, "_logged_notices", set())  # as in a fresh process
    caplog.set_level(logging.INFO, logger="bevkit")
    with warnings.catch_warnings(record=True) as python_warnings:
        warnings.simplefilter("always")
        for _ in range(2):  # a run that builds the model twice (train, then eval) says it once
            Splat2BEVTransform(dict(SMALL_CONFIG), in_channels=4, grid=BEVGrid())
    notices = [r for r in caplog.records if "distillation" in r.getMessage()]
    assert len(notices) == 1, [r.getMessage() for r in notices]
    assert notices[0].levelno == logging.WARNING and notices[0].name == transform_mod.__name__
    assert "feature distillation is OFF" in notices[0].getMessage()
    assert "teacher_weights" in notices[0].getMessage() and "\n" not in notices[0].getMessage()
    assert not [w for w in python_warnings if "distillation" in str(w.message)]  # not warnings.warn too
    caplog.clear()
    Splat2BEVTransform(dict(SMALL_CONFIG, distill=False), in_channels=4, grid=BEVGrid())
    assert not caplog.records  # turned off on purpose: nothing to say


def test_the_status_line_names_the_teacher_it_uses(tmp_path):
    torch.manual_seed(5)
    source = build_vit("tiny").eval()
    meta = {"kind": "teacher", "key": "0123456789abcdef"}
    standin = tmp_path / "teacher-0123456789abcdef.pt"
    torch.save({"bevkit_pretrained": meta, "model": source.state_dict()}, standin)
    teacher, status = resolve_teacher(True, str(standin), "tiny", "")
    assert status == f"on: synthetic stand-in ViT tiny 0123456789abcdef from {standin}"
    assert teacher.describe()["standin_key"] == "0123456789abcdef"
    images = torch.rand(1, 3, 28, 42)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        want = source.forward_intermediates(
            (images - mean) / std, indices=[3], norm=True, intermediates_only=True
        )[0]
    torch.testing.assert_close(teacher.features(images), want, rtol=0, atol=0)
    write_meta_checkpoint(tmp_path / "dinov2.pth", "tiny", seed=6)
    dino, status = resolve_teacher(True, str(tmp_path / "dinov2.pth"), "tiny", "")
    assert dino.standin is None
    assert status == f"on: DINOv2 tiny teacher from {tmp_path / 'dinov2.pth'} (dinov2_meta layout)"


def test_standin_values_left_unresolved_when_built_directly(monkeypatch):
    # bevkit.config resolves "auto" and "synthetic"; a transform built without it has no stand-in.
    monkeypatch.setattr(transform_mod, "_logged_notices", set())
    vt = Splat2BEVTransform(
        dict(SMALL_CONFIG, teacher_weights="auto", monocular_weights="auto"), in_channels=4, grid=BEVGrid()
    )
    assert vt.teacher is None and vt.distillation.startswith("OFF")
    assert vt.run_notes()["monocular_weights"] == "none: random initialisation"
    # The rasteriser its render_backend resolves to here: the compiled one on CPU, torch when asked.
    assert vt.run_notes()["rasteriser"] == "numba ('auto' on cpu float32)"
    forced = Splat2BEVTransform(dict(SMALL_CONFIG, render_backend="torch"), in_channels=4, grid=BEVGrid())
    assert forced.run_notes()["rasteriser"] == "torch ('torch' on cpu float32)"
    with pytest.raises(ValueError, match="resolved by bevkit.config.build_model"):
        Splat2BEVTransform(dict(SMALL_CONFIG, teacher_weights="synthetic"), in_channels=4, grid=BEVGrid())
