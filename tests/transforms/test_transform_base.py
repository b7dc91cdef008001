"""The ViewTransform interface: stages, configs, metadata."""

from __future__ import annotations

import pytest
import torch

from bevkit.geometry import BEVGrid
from bevkit.transforms import Stage, TransformConfigError, get_transform_class
from bevkit.transforms.lss import LSSConfig, LSSTransform


def test_stage_longest_prefix_wins_and_default_covers_the_rest():
    stage = Stage(
        "joint",
        trainable=("backbone", "view_transform"),
        lr={"default": 1e-3, "view_transform": 1e-4, "view_transform.head": 5e-4},
        epochs=2,
    )
    assert stage.lr_for("view_transform.head.conv.weight") == 5e-4
    assert stage.lr_for("view_transform.headless.weight") == 1e-4  # a prefix matches whole names only
    assert stage.lr_for("view_transform.depth_net.bias") == 1e-4
    assert stage.lr_for("backbone.trunk.stem.weight") == 1e-3
    assert stage.is_trainable("backbone.trunk.stem.weight")
    assert not stage.is_trainable("bev_encoder.stem.0.weight")
    assert not stage.is_trainable("backbones.x")


def test_only_a_stage_without_l_bev_skips_the_bev():
    trains = {
        o: Stage("s", trainable=("heads",), objective=o).trains_bev
        for o in ("bev", "transform", "bev+transform")
    }
    assert trains == {"bev": True, "transform": False, "bev+transform": True}


def test_stage_rejects_bad_values():
    with pytest.raises(ValueError, match="objective"):
        Stage("train", trainable=("heads",), objective="depth")
    with pytest.raises(ValueError, match="does not start with"):
        Stage("train", trainable=("decoder",))
    with pytest.raises(ValueError, match="trains nothing"):
        Stage("train", trainable=())
    with pytest.raises(ValueError, match="epochs"):
        Stage("train", trainable=("heads",), epochs=0)


def test_default_schedule_is_one_stage_with_trainer_defaults():
    for name in ("lss", "simplebev"):
        model = get_transform_class(name)(None, in_channels=8, grid=BEVGrid())
        (stage,) = model.stages()
        assert stage.name == "train" and stage.objective == "bev"
        assert stage.trainable == ("backbone", "view_transform", "bev_encoder", "heads")
        assert stage.lr == {"default": None} and stage.epochs is None


def test_config_from_dict_instance_or_none_and_unknown_keys_name_the_valid_ones():
    assert LSSTransform.make_config(None) == LSSConfig()
    assert LSSTransform.make_config({"context_channels": 32}).context_channels == 32
    cfg = LSSConfig(z_cells=2)
    assert LSSTransform.make_config(cfg) is cfg
    with pytest.raises(
        TransformConfigError, match=r"unknown config key\(s\) \['depth_bin'\]; valid keys: .*depth_bounds"
    ):
        LSSTransform.make_config({"depth_bin": 3})
    with pytest.raises(TransformConfigError, match="must be None, a dict"):
        LSSTransform.make_config(3)


def test_optional_hooks_do_nothing_by_default(tmp_path):
    model = LSSTransform(None, in_channels=8, grid=BEVGrid())
    assert model.run_notes() == {}
    assert model.after_stage("train", model, [], tmp_path) == {}
    assert model.pictures(model, None, tmp_path / "pictures") == []
    assert not (tmp_path / "pictures").exists()


def test_repr_shows_the_metadata():
    model = LSSTransform(None, in_channels=8, grid=BEVGrid())
    text = repr(model)
    assert "name='lss'" in text and "arxiv.org/abs/2008.05711" in text and "Lift-Splat-Shoot" in text
    assert LSSTransform.metadata()["paper_url"] == "https://arxiv.org/abs/2008.05711"


def test_cells_to_bev_and_contiguous_bev_match_a_plain_permute():
    from bevkit.transforms.base import cells_to_bev, contiguous_bev

    cells = torch.randn(2 * 3 * 5, 4, requires_grad=True)  # B = 2, X = 3, Y = 5, C = 4; row-major cells
    bev = cells_to_bev(cells, 3, 5)
    expected = cells.view(2, 3, 5, 4).permute(0, 3, 1, 2)
    assert bev.is_contiguous() and torch.equal(bev, expected)
    assert bev[1, 2, 0, 4] == cells[1 * 15 + 0 * 5 + 4, 2]  # item 1, channel 2, row 0, col 4
    weights = torch.randn_like(bev)
    (grad,) = torch.autograd.grad((bev * weights).sum(), cells)
    torch.testing.assert_close(grad, weights.permute(0, 2, 3, 1).reshape(-1, 4))

    channels_last = expected.detach().contiguous(memory_format=torch.channels_last)
    out = contiguous_bev(channels_last)
    assert out.is_contiguous() and torch.equal(out, expected)
    plain = torch.randn(1, 2, 3, 4)
    assert contiguous_bev(plain) is plain
    with pytest.raises(ValueError, match="is not B x 3 x 4"):
        cells_to_bev(torch.randn(13, 2), 3, 4)
