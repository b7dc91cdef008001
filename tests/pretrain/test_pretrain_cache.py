"""The stand-in cache: keyed by world, network, recipe and images; built once; loadable; resumable."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from pretrain_helpers import TINY_RECIPE

from bevkit.data.protocol import Protocol
from bevkit.data.roots import data_root_identity
from bevkit.data.synthetic import SYNTHETIC_VERSION, read_world_config
from bevkit.data.synthetic.pretraining import pretraining_world_config, pretraining_world_root
from bevkit.models import build_backbone
from bevkit.pretrain import (
    BackboneSpec,
    PretrainImages,
    TeacherSpec,
    build_dense_net,
    ensure_pretrained,
    pretrained_identity,
    pretrained_key,
    read_pretrained_meta,
    train_dense_net,
)
from bevkit.pretrain import loop as loop_mod
from bevkit.transforms.splat2bev.monocular import build_vit, load_vit_checkpoint
from tests.interrupt import interrupted_at_call

PROTOCOL = Protocol(input_size=(64, 128))


def test_the_key_changes_with_the_world_the_network_the_recipe_and_the_images():
    base = pretrained_key(pretrained_identity(BackboneSpec(), "synth-a", TINY_RECIPE, PROTOCOL))
    others = [
        pretrained_identity(BackboneSpec(), "synth-b", TINY_RECIPE, PROTOCOL),
        pretrained_identity(BackboneSpec(out_channels=32), "synth-a", TINY_RECIPE, PROTOCOL),
        pretrained_identity(BackboneSpec(stride=16), "synth-a", TINY_RECIPE, PROTOCOL),
        pretrained_identity(BackboneSpec(name="mobilenetv3_small"), "synth-a", TINY_RECIPE, PROTOCOL),
        pretrained_identity(TeacherSpec("tiny"), "synth-a", TINY_RECIPE, PROTOCOL),
        pretrained_identity(BackboneSpec(), "synth-a", replace(TINY_RECIPE, steps=4), PROTOCOL),
        pretrained_identity(BackboneSpec(), "synth-a", replace(TINY_RECIPE, lr=1e-3), PROTOCOL),
        pretrained_identity(BackboneSpec(), "synth-a", replace(TINY_RECIPE, depth_weight=2.0), PROTOCOL),
        pretrained_identity(BackboneSpec(), "synth-a", TINY_RECIPE, Protocol(input_size=(96, 160))),
    ]
    keys = {pretrained_key(identity) for identity in others}
    assert base not in keys and len(keys) == len(others)
    # How often it checkpoints does not change what it computes.
    same = pretrained_identity(BackboneSpec(), "synth-a", replace(TINY_RECIPE, checkpoint_every=9), PROTOCOL)
    assert pretrained_key(same) == base


def _check_world_identity(built, world) -> None:
    """The key's world is the identity of the run's own pretraining world."""
    root = pretraining_world_root(pretraining_world_config(world, TINY_RECIPE.scenes))
    meta = read_pretrained_meta(built.path)
    assert meta["identity"]["world"] == data_root_identity(root, SYNTHETIC_VERSION)
    assert meta["key"] == built.key == pretrained_key(meta["identity"])


@pytest.mark.slow
def test_two_worlds_never_share_a_backbone(tiny_world, tiny_recipes):
    world = read_world_config(tiny_world)
    other = replace(world, seed=world.seed + 1)
    a = ensure_pretrained(BackboneSpec(out_channels=16), world, PROTOCOL, progress=False, num_workers=0)
    b = ensure_pretrained(BackboneSpec(out_channels=16), other, PROTOCOL, progress=False, num_workers=0)
    assert a.path != b.path and a.key != b.key
    _check_world_identity(a, world)
    _check_world_identity(b, other)


def test_a_tiny_pretraining_writes_a_backbone_that_build_backbone_loads(
    tiny_world, tiny_recipes, monkeypatch
):
    world = read_world_config(tiny_world)
    spec = BackboneSpec(out_channels=16)
    built = ensure_pretrained(spec, world, PROTOCOL, progress=False, num_workers=0)
    _check_world_identity(built, world)
    saved = torch.load(built.path, weights_only=True)
    assert set(saved) == {"bevkit_pretrained", "model"}
    assert {k.split(".")[0] for k in saved["model"]} == {"trunk", "neck"}  # no dense heads
    assert not list(built.path.parent.glob("*.partial.pt"))

    torch.manual_seed(0)
    random = build_backbone("tiny", out_channels=16).eval()
    torch.manual_seed(0)
    loaded = build_backbone("tiny", out_channels=16, pretrained_path=str(built.path)).eval()
    assert loaded.weights_layout == "backbone"
    for key, value in loaded.state_dict().items():
        torch.testing.assert_close(value, saved["model"][key], rtol=0, atol=0)
    x = torch.rand(2, 3, 64, 128)
    with torch.no_grad():
        assert (loaded(x) - random(x)).abs().max() > 1e-3

    # Found, not rebuilt: a second call does not train.
    monkeypatch.setattr(loop_mod, "dense_losses", None)
    again = ensure_pretrained(spec, world, PROTOCOL, progress=False, num_workers=0)
    assert again == built
    # A file for other settings is refused with the reason.
    with pytest.raises(ValueError, match="pre-trained for backbone 'tiny' \\(16 channels"):
        build_backbone("tiny", out_channels=16, stride=16, pretrained_path=str(built.path))


def test_a_tiny_teacher_is_a_timm_vit_checkpoint(tiny_world, tiny_recipes):
    built = ensure_pretrained(
        TeacherSpec("tiny"), read_world_config(tiny_world), PROTOCOL, progress=False, num_workers=0
    )
    saved = torch.load(built.path, weights_only=True)
    vit = build_vit("tiny")
    assert load_vit_checkpoint(vit, str(built.path)) == "timm"
    for key, value in vit.state_dict().items():
        torch.testing.assert_close(value, saved["model"][key], rtol=0, atol=0)
    assert saved["bevkit_pretrained"]["kind"] == "teacher"


def test_an_interrupted_pretraining_resumes_to_the_uninterrupted_weights(
    tiny_world, tiny_recipes, tmp_path, monkeypatch
):
    root = tiny_world  # any synthetic world with semantics will do for the loop itself
    dataset = PretrainImages(root, SYNTHETIC_VERSION, PROTOCOL)
    recipe = replace(TINY_RECIPE, steps=4, checkpoint_every=2)
    identity = {"test": 1}

    def fresh():
        torch.manual_seed(3)
        return build_dense_net(BackboneSpec(out_channels=16), dataset.num_classes)

    straight = fresh()
    train_dense_net(straight, dataset, recipe, identity=identity, progress=False, num_workers=0)

    partial = tmp_path / "partial.pt"
    with interrupted_at_call(monkeypatch, loop_mod, "dense_losses"):
        train_dense_net(
            fresh(), dataset, recipe, identity=identity, partial=partial, progress=False, num_workers=0
        )
    assert torch.load(partial, weights_only=True)["step"] == 2
    resumed = fresh()  # a new process: the same seeded start, then the partial checkpoint
    train_dense_net(
        resumed, dataset, recipe, identity=identity, partial=partial, progress=False, num_workers=0
    )
    for (name, a), (_, b) in zip(straight.state_dict().items(), resumed.state_dict().items(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
