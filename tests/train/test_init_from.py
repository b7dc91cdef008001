"""``train.init_from``: a fresh run starting from another run's checkpoint."""

import pytest
import torch

from bevkit.config import ConfigError, build_config, config_to_dict
from bevkit.eval.results import run_key
from bevkit.io import file_sha256
from bevkit.train import trainer as trainer_mod
from bevkit.train.checkpoint import CheckpointError
from bevkit.train.trainer import Trainer
from tests.interrupt import interrupted_at_call
from tests.tiny_run import tiny_overrides


def make_cfg(world, out, *extra):
    return build_config(tiny_overrides(world, out, *extra))


@pytest.fixture(scope="module")
def three_heads(tiny_world, tmp_path_factory):
    """A finished two-step run with vehicle, pedestrian and lane heads; its final checkpoint."""
    out = tmp_path_factory.mktemp("three-heads")
    Trainer(make_cfg(tiny_world, out, "task=vehicle,ped,lane", "train.epochs=1"), log=lambda m: None).fit()
    return out / "checkpoints" / "last.pt"


def _fresh_model(world, out, *extra):
    trainer = Trainer(make_cfg(world, out, *extra), log=lambda m: None)
    trainer._setup()
    return trainer


def test_a_fresh_run_starts_at_the_checkpoints_weights_where_they_fit(tiny_world, three_heads, tmp_path):
    source = torch.load(three_heads, weights_only=True)["model"]
    plain = _fresh_model(tiny_world, tmp_path / "plain", "task=ped").model.state_dict()
    trainer = _fresh_model(tiny_world, tmp_path / "ped", "task=ped", f"train.init_from={three_heads}")
    started = trainer.model.state_dict()
    for name, value in started.items():
        # Every tensor of the pedestrian-only model has a namesake in the three-head model.
        assert torch.equal(value, source[name]), name
    moved = [k for k in started if k in plain and not torch.equal(started[k], plain[k])]
    assert moved, "the initialisation changed nothing"
    record = trainer.init["train.init_from"]
    assert record["sha256"] == file_sha256(three_heads) and record["fresh"] == []
    assert record["transform"] == "lss" and record["step"] == 2 and record["loaded"] == len(started)


def test_tensors_that_do_not_fit_keep_their_fresh_values_and_are_named(
    tiny_world, three_heads, tmp_path, caplog
):
    plain = _fresh_model(tiny_world, tmp_path / "plain", "model.bev_encoder.width=8").model.state_dict()
    with caplog.at_level("WARNING"):
        trainer = _fresh_model(
            tiny_world, tmp_path / "narrow", "model.bev_encoder.width=8", f"train.init_from={three_heads}"
        )
    source = torch.load(three_heads, weights_only=True)["model"]
    started = trainer.model.state_dict()
    fresh = trainer.init["train.init_from"]["fresh"]
    assert any(name.startswith("bev_encoder") for name in fresh), fresh
    for name, value in started.items():
        fits = name in source and source[name].shape == value.shape
        assert torch.equal(value, source[name] if fits else plain[name]), name
        assert fits or any(name.startswith(m + ".") or name == m for m in fresh), name
    assert "kept fresh" in caplog.text


def test_an_interrupted_run_resumes_with_the_record_of_its_start(
    tiny_world, three_heads, tmp_path, monkeypatch
):
    out = tmp_path / "run"
    cfg = make_cfg(tiny_world, out, "task=ped", "train.epochs=2", f"train.init_from={three_heads}")
    with interrupted_at_call(monkeypatch, trainer_mod, "compute_loss"):
        Trainer(cfg, log=lambda m: None).fit()
    saved = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert saved["step"] == 2 and saved["init"]["train.init_from"]["sha256"] == file_sha256(three_heads)
    # The resumed process loads its own checkpoint, not the initialisation, and keeps the record.
    assert Trainer(cfg, log=lambda m: None).fit().steps == 4
    resumed = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert resumed["step"] == 4 and resumed["init"]["train.init_from"] == saved["init"]["train.init_from"]


def test_the_run_key_names_the_initialisation_and_keeps_the_old_key_without_it(tiny_world, tmp_path):
    plain = make_cfg(tiny_world, tmp_path)
    d = config_to_dict(plain)
    d["train"].pop("init_from")  # a result written before the field existed
    assert run_key(config_to_dict(plain)) == run_key(d)
    assert run_key(config_to_dict(make_cfg(tiny_world, tmp_path, "train.init_from=/x/a.pt"))) != run_key(d)


def test_bad_init_files_are_one_line_errors(tiny_world, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        _fresh_model(tiny_world, tmp_path / "a", f"train.init_from={tmp_path / 'missing.pt'}")
    alien = tmp_path / "alien.pt"
    alien_ckpt = {"format": 1, "transform": "x", "stage": "train", "step": 0, "model": {"w": torch.zeros(3)}}
    torch.save(alien_ckpt, alien)
    with pytest.raises(ConfigError, match="none of its 1 tensors fits this model") as err:
        _fresh_model(tiny_world, tmp_path / "b", f"train.init_from={alien}")
    assert "\n" not in str(err.value)
    assert not (tmp_path / "b").exists()  # nothing written for a run that could not start
    torch.save({"format": 1, "transform": "x"}, alien)  # no weights at all
    with pytest.raises(ConfigError, match="none of its 0 tensors fits this model"):
        _fresh_model(tiny_world, tmp_path / "c", f"train.init_from={alien}")


def test_a_three_head_run_from_a_pedestrian_only_one_names_the_two_new_heads(tiny_world, tmp_path):
    ped = tmp_path / "ped"
    Trainer(make_cfg(tiny_world, ped, "task=ped", "train.epochs=1"), log=lambda m: None).fit()
    trainer = _fresh_model(
        tiny_world,
        tmp_path / "three",
        "task=vehicle,ped,lane",
        f"train.init_from={ped / 'checkpoints' / 'last.pt'}",
    )
    heads = {name.split(".")[2] for name in trainer.model.state_dict() if name.startswith("heads.heads.")}
    assert heads == {"vehicle", "pedestrian", "lane"}
    assert trainer.init["train.init_from"]["fresh"] == ["heads.heads.vehicle", "heads.heads.lane"]


def test_fresh_modules_are_the_smallest_holding_no_loaded_tensor():
    from bevkit.train.init_from import _fresh_modules

    loaded = {"a.x.w": 0, "a.y.w": 0, "b.w": 0}
    fresh = ["a.z.w", "a.z.b", "c.0.w", "c.1.w", "b.b"]
    assert _fresh_modules(fresh, loaded) == ["a.z", "c", "b.b"]
