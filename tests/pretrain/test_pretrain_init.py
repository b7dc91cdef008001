"""How a run's initialisation is resolved (``model.backbone.init``, Splat2BEV's weights) and recorded."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import pytest
import timm
import torch
from pretrain_helpers import TINY_INPUT

from bevkit.cli import main
from bevkit.config import (
    ConfigError,
    build_config,
    build_model,
    config_fingerprint,
    config_to_dict,
    resolve_init,
)
from bevkit.config import builders as builders_mod
from bevkit.data.synthetic import cache as synthetic_cache
from bevkit.data.synthetic import read_world_config
from bevkit.eval.results import run_key
from bevkit.pretrain import pretrained_path

SMALL = [TINY_INPUT, "model.backbone.out_channels=16"]


def _standins(cache: Path) -> set[str]:
    return {p.name for p in (cache / "pretrained").glob("*.pt")} if (cache / "pretrained").is_dir() else set()


@pytest.fixture
def demo_world(tiny_world, monkeypatch):
    """The session's tiny world stands in for the default demo world (no data.root given)."""
    monkeypatch.setenv("BEVKIT_DATA_ROOT", str(tiny_world))
    monkeypatch.setattr(synthetic_cache, "DEFAULT_WORLD", read_world_config(tiny_world))
    return tiny_world


def test_auto_is_random_on_a_given_root_and_says_once_how_to_get_a_standin(
    tiny_world, tiny_recipes, pretrain_cache, monkeypatch, caplog
):
    monkeypatch.setattr(builders_mod, "_logged_notices", set())  # as in a fresh process
    caplog.set_level(logging.INFO, logger="bevkit")
    before = _standins(pretrain_cache)
    cfg = build_config([f"data.root={tiny_world}", *SMALL])
    for _ in range(2):
        init = resolve_init(cfg)
    assert init.record["model.backbone"] == "random" and init.backbone_weights is None
    assert _standins(pretrain_cache) == before  # nothing was pre-trained
    notices = [r.getMessage() for r in caplog.records if "model.backbone.init" in r.getMessage()]
    assert len(notices) == 1 and "model.backbone.init=synthetic pre-trains" in notices[0]


def test_auto_is_synthetic_on_the_default_demo_world(demo_world, tiny_recipes):
    cfg = build_config(SMALL)  # no data.root
    assert cfg.data.root is None
    init = resolve_init(cfg)
    assert init.backbone.startswith("synthetic:")
    saved = torch.load(init.backbone_weights, weights_only=True)
    assert init.backbone == f"synthetic:{saved['bevkit_pretrained']['key']}"
    model = build_model(cfg, init=init)
    for key, value in model.backbone.state_dict().items():
        torch.testing.assert_close(value, saved["model"][key], rtol=0, atol=0)
    # An explicit random init on the demo world is another run: another fingerprint and run key.
    random = build_config([*SMALL, "model.backbone.init=random"])
    assert resolve_init(random).backbone == "random"
    assert config_fingerprint(random) != config_fingerprint(cfg)
    assert run_key(config_to_dict(random)) != run_key(config_to_dict(cfg))


def test_the_default_init_and_its_record_keep_the_keys_of_before():
    cfg = build_config(["transform=lss"])  # pinned in tests/train/test_config.py too
    assert (config_fingerprint(cfg), run_key(config_to_dict(cfg))) == ("b2d9405a7f80", "ae75eb43fb")
    recorded = config_to_dict(cfg)
    recorded["model"]["backbone"]["init_resolved"] = "synthetic:0123456789abcdef"
    assert (config_fingerprint(recorded), run_key(recorded)) == ("b2d9405a7f80", "ae75eb43fb")
    with pytest.raises(ConfigError, match="model.backbone.init='imagenet'; choose one of auto, random"):
        build_config(["model.backbone.init=imagenet"])


def test_weights_take_precedence_over_init(tiny_world, tiny_recipes, pretrain_cache, tmp_path):
    path = tmp_path / "regnetx_002.pth"
    torch.manual_seed(1)
    torch.save(timm.create_model("regnetx_002").state_dict(), path)
    before = _standins(pretrain_cache)
    cfg = build_config(
        [f"data.root={tiny_world}", *SMALL, "model.backbone.init=synthetic", f"model.backbone.weights={path}"]
    )
    init = resolve_init(cfg)
    assert init.record["model.backbone"] == f"file:{path}" and init.backbone_weights == str(path)
    assert _standins(pretrain_cache) == before
    model = build_model(cfg, init=init)
    trunk = torch.load(path, weights_only=True)
    torch.testing.assert_close(model.backbone.trunk.stem.conv.weight, trunk["stem.conv.weight"])


def test_synthetic_on_a_root_that_is_not_synthetic_is_a_one_line_error(tmp_path, tiny_recipes, capsys):
    (tmp_path / "v1.0-mini").mkdir()
    cfg = build_config([f"data.root={tmp_path}", "model.backbone.init=synthetic"])
    with pytest.raises(ConfigError) as err:
        resolve_init(cfg)
    message = str(err.value)
    assert "\n" not in message and "is not one; use model.backbone.init=random" in message
    assert main(["pretrain", "backbone", f"data.root={tmp_path}"]) == 2
    assert "bevkit: error: stand-ins are pre-trained on a bevkit synthetic world" in capsys.readouterr().err


def test_the_trainer_and_eval_record_the_resolved_init(tiny_world, tiny_recipes, tmp_path):
    from bevkit.eval.evaluate import evaluate_checkpoint
    from bevkit.train.trainer import Trainer
    from tests.tiny_run import tiny_overrides

    out = tmp_path / "run"
    cfg = build_config(
        tiny_overrides(
            tiny_world,
            out,
            "model.backbone.init=synthetic",
            "train.epochs=1",
            "data.max_train_samples=1",
            "data.max_val_samples=1",
        )
    )
    Trainer(cfg, log=lambda m: None).fit()
    config = json.loads((out / "config.json").read_text())
    label = config["model"]["backbone"]["init_resolved"]
    assert label.startswith("synthetic:") and cfg.model.backbone.init_resolved is None  # not mutated
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["init"] == {"model.backbone": label}
    assert ckpt["config"]["model"]["backbone"]["init_resolved"] == label
    # The bytes too: a stand-in rebuilt on another CPU keeps its key, not always its weights.
    stand_in = pretrained_path("backbone", label.removeprefix("synthetic:"))
    sha = hashlib.sha256(stand_in.read_bytes()).hexdigest()
    assert config["model"]["backbone"]["init_sha256"] == sha
    assert ckpt["config"]["model"]["backbone"]["init_sha256"] == sha
    ev = evaluate_checkpoint(
        out / "checkpoints" / "last.pt",
        ["data.max_val_samples=1"],
        results_dir=tmp_path / "results",
        warmup=0,
        runs=1,
        measure_memory=False,
        preview_samples=0,
        progress=False,
    )
    assert ev.result["config"]["settings"]["model"]["backbone"]["init_resolved"] == label
    assert ev.result["config"]["settings"]["model"]["backbone"]["init_sha256"] == sha


# ----------------------------------------------------------------------------- Splat2BEV
def synthetic_splat2bev(root, *extra) -> list[str]:
    return [
        "transform=splat2bev",
        f"data.root={root}",
        *SMALL,
        "transform.teacher_weights=synthetic",
        "transform.monocular_weights=synthetic",
        *extra,
    ]


def test_splat2bev_teacher_and_monocular_start_from_one_standin(tiny_world, tiny_recipes):
    cfg = build_config(synthetic_splat2bev(tiny_world))
    init = resolve_init(cfg, backbone=False)
    teacher = init.record["transform.teacher_weights"]
    assert teacher.startswith("synthetic:") and init.record["transform.monocular_weights"] == teacher
    assert "model.backbone" not in init.record
    vt = build_model(cfg, init=init).view_transform
    key = teacher.split(":", 1)[1]
    assert (
        vt.distillation
        == f"on: synthetic stand-in ViT tiny {key} from {init.transform_config.teacher_weights}"
    )
    notes = vt.run_notes()
    assert notes["monocular_weights"].startswith(f"synthetic stand-in ViT tiny {key} from ")
    saved = torch.load(init.transform_config.teacher_weights, weights_only=True)["model"]
    for (
        name,
        value,
    ) in vt.generator.monocular.vit.state_dict().items():  # as Depth Anything starts from DINOv2
        torch.testing.assert_close(value, saved[name], rtol=0, atol=0)
        torch.testing.assert_close(vt.teacher.model.state_dict()[name], saved[name], rtol=0, atol=0)
    # "w/o DINO" trains without the teacher and its feature decoder; the default has both.
    assert vt.reconstruction_head.decoder is not None
    off = build_model(build_config(synthetic_splat2bev(tiny_world, "transform.distill=false")))
    assert off.view_transform.teacher is None and off.view_transform.reconstruction_head.decoder is None


def test_splat2bev_defaults_use_the_standin_only_on_the_demo_world(
    demo_world, tiny_world, tiny_recipes, pretrain_cache
):
    demo = resolve_init(build_config(["transform=splat2bev", *SMALL]), backbone=False)
    assert demo.record["transform.teacher_weights"].startswith("synthetic:")
    assert demo.record["transform.monocular_weights"] == demo.record["transform.teacher_weights"]
    before = _standins(pretrain_cache)
    given = resolve_init(
        build_config(["transform=splat2bev", f"data.root={tiny_world}", *SMALL]), backbone=False
    )
    paper = resolve_init(build_config(["transform=splat2bev", "preset=paper", *SMALL]), backbone=False)
    for init in (given, paper):  # another root; the paper preset needs real DINOv2 files
        assert init.record == {"transform.teacher_weights": "none", "transform.monocular_weights": "none"}
        assert init.transform_config.teacher_weights is None
    assert _standins(pretrain_cache) == before


def test_bevkit_pretrain_builds_or_finds_both_standins(tiny_world, tiny_recipes, capsys):
    assert main(["pretrain", "--quiet", "all", f"data.root={tiny_world}", *SMALL]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split(":")[1].strip() for line in lines] == ["backbone", "teacher"]
    for line, kind in zip(lines, ("backbone", "teacher"), strict=True):
        path = Path(line.split(": ", 2)[2].split(" (")[0])
        meta = torch.load(path, weights_only=True)["bevkit_pretrained"]
        assert meta["kind"] == kind and f"(synthetic:{meta['key']}, " in line
