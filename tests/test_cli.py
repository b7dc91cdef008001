"""The ``bevkit`` command through its real entry points."""

import json
import subprocess
import sys

import pytest

from bevkit.cli import main


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "bevkit", *args], capture_output=True, text=True, timeout=300
    )


def test_help_lists_commands():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for command in ("train", "data", "transforms"):
        assert command in proc.stdout


def test_transforms_list_shows_builtins_without_importing_them():
    code = (
        "import sys; from bevkit.cli import main; main(['transforms', 'list']); "
        "print('IMPORTED' if 'bevkit.transforms.lss' in sys.modules or "
        "'bevkit.transforms.splat2bev' in sys.modules else 'LAZY')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for name in ("lss", "simplebev", "splat2bev"):
        assert name in proc.stdout
    assert proc.stdout.strip().endswith("LAZY")


def test_unknown_config_key_is_one_line_error(capsys):
    assert main(["train", "transform=lss", "train.epoch=2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert err.startswith("bevkit: error: unknown config key 'train.epoch'") and "train.epochs" in err


def test_unknown_transform_is_one_line_error_with_the_list(capsys):
    assert main(["train", "transform=lsss"]) == 2
    err = capsys.readouterr().err
    assert "lss" in err and "simplebev" in err


def test_missing_data_root_points_to_data_synth(tmp_path, capsys):
    assert main(["data", "show", "--out", str(tmp_path / "x.png"), f"data.root={tmp_path / 'nope'}"]) == 2
    assert "bevkit data synth" in capsys.readouterr().err


def test_data_synth_then_show(tmp_path):
    out = tmp_path / "world"
    proc = run_cli(
        "data",
        "synth",
        "--out",
        str(out),
        "--scenes",
        "2",
        "--samples",
        "2",
        "--seed",
        "3",
        "--width",
        "320",
        "--height",
        "180",
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / "v1.0-bevkit-synth" / "sample.json").is_file()
    png = tmp_path / "sample.png"
    proc = run_cli(
        "data",
        "show",
        "--out",
        str(png),
        f"data.root={out}",
        "data.version=v1.0-bevkit-synth",
        "task=vehicle,pedestrian,lane",
        "--split",
        "train",
    )
    assert proc.returncode == 0, proc.stderr
    assert png.stat().st_size > 10_000
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_train_default_command_runs_one_step(tmp_path):
    proc = run_cli(
        "train",
        "transform=lss",
        f"train.out_dir={tmp_path / 'run'}",
        "train.epochs=1",
        "train.max_steps_per_epoch=1",
        "data.max_val_samples=1",
        "data.num_workers=0",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "vehicle IoU@0.5" in proc.stdout


def test_eval_missing_checkpoint_is_one_line_error(tmp_path, capsys):
    assert main(["eval", f"checkpoint={tmp_path / 'missing.pt'}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "does not exist" in err


def test_compare_unknown_transform_lists_the_registered_ones(capsys):
    assert main(["compare", "--tasks", "vehicle", "--transforms", "lss,nosuch"]) == 2
    err = capsys.readouterr().err
    assert "nosuch" in err and "simplebev" in err


# ----------------------------------------------------------------------------- the new-user path (issue 11)
def _tiny_train_args(world, out, *extra):
    from tests.tiny_run import tiny_overrides

    return ["train", *tiny_overrides(world, out, "train.epochs=1", *extra)]


def test_eval_of_a_fresh_checkpoint_exits_0_and_prints_iou_and_latency(tiny_world, tmp_path, capsys):
    assert main(_tiny_train_args(tiny_world, tmp_path / "run")) == 0
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    capsys.readouterr()
    code = main(
        [
            "eval",
            f"checkpoint={ckpt}",
            "--results-dir",
            str(tmp_path / "results"),
            "--runs",
            "1",
            "--no-memory",
            "--preview-samples",
            "0",
            "--quiet",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert "vehicle: " in out and "min_vis=2 IoU@0.5" in out
    assert "latency" in out and " ms (median, batch 1) on cpu" in out
    [written] = (tmp_path / "results").glob("*.json")
    assert json.loads(written.read_text())["preview"] is None
    assert not list((tmp_path / "results").glob("*.npz"))


def test_compare_passes_preview_samples_and_label_and_refuses_a_negative(monkeypatch, capsys):
    import bevkit.compare

    seen = {}

    def fake_run_compare(**kwargs):
        seen.update(kwargs)
        raise SystemExit(0)

    monkeypatch.setattr(bevkit.compare, "run_compare", fake_run_compare)
    with pytest.raises(SystemExit):
        main(["compare", "--preview-samples", "0"])
    assert seen["preview_samples"] == 0 and seen["label"] is None
    with pytest.raises(SystemExit):
        main(["compare", "--label", "depth term"])
    assert seen["label"] == "depth term"
    with pytest.raises(SystemExit) as refused:
        main(["compare", "--preview-samples", "-1"])
    assert refused.value.code == 2
    assert "--preview-samples: must be 0 or more, got -1" in capsys.readouterr().err


def test_bad_task_fails_before_writing_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "transform=lss", "task=vehicles", f"train.out_dir={out}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "vehicles" in err and "vehicle" in err
    assert not out.exists()


def test_missing_data_root_fails_before_writing_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", f"data.root={tmp_path / 'nope'}", f"train.out_dir={out}"]) == 2
    assert not out.exists()


def test_bad_integer_is_one_line_without_omegaconf_details(capsys):
    assert main(["train", "transform=lss", "train.epochs=abc"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "train.epochs=abc" in err
    assert "full_key" not in err and "object_type" not in err and "reference_type" not in err


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_device_on_a_cpu_machine_is_one_line(tiny_world, tmp_path, capsys):
    assert main(_tiny_train_args(tiny_world, tmp_path / "run", "train.device=cuda")) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "CUDA is not available" in err and "train.device=cpu" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("kind", ["garbage", "truncated"])
def test_unreadable_checkpoint_is_one_line_without_weights_only_advice(tiny_world, tmp_path, capsys, kind):
    bad = tmp_path / "bad.pt"
    if kind == "garbage":
        bad.write_bytes(b"this is not a checkpoint at all" * 10)
    else:
        assert main(_tiny_train_args(tiny_world, tmp_path / "run")) == 0
        good = (tmp_path / "run" / "checkpoints" / "last.pt").read_bytes()
        bad.write_bytes(good[: len(good) // 2])
    capsys.readouterr()
    for argv in (
        ["eval", f"checkpoint={bad}"],
        _tiny_train_args(tiny_world, tmp_path / "r2", f"train.resume={bad}"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and str(bad) in err, err
        assert "weights_only" not in err and "Traceback" not in err


def test_cfg_prints_every_resolved_key_and_writes_nothing(tmp_path, capsys):
    from omegaconf import OmegaConf

    out = tmp_path / "run"
    assert main(["train", "--cfg", "transform=splat2bev", "train.epochs=3", f"train.out_dir={out}"]) == 0
    printed = OmegaConf.create(capsys.readouterr().out)
    assert printed.transform_name == "splat2bev" and printed.train.epochs == 3
    assert "joint_lr" in printed.transform and "gaussian_stride" in printed.transform
    assert printed.train.checkpoint_every == "10min" and printed.loss.center == 2.0
    assert "min_visibility" in printed.data.protocol
    assert not out.exists()


def test_train_help_lists_the_config_groups_and_cfg():
    proc = run_cli("train", "--help")
    assert proc.returncode == 0
    for group in (
        "transform=NAME",
        "preset=",
        "data.*",
        "data.protocol.*",
        "model.backbone.*",
        "model.bev_encoder.*",
        "model.heads.*",
        "loss.*",
        "train.*",
        "--cfg",
    ):
        assert group in proc.stdout


def test_quiet_flag_hides_info_messages(tiny_world, tmp_path, capsys):
    assert main(["-q", *_tiny_train_args(tiny_world, tmp_path / "run")]) == 0
    assert "stage 1/1" not in capsys.readouterr().err
    assert main(_tiny_train_args(tiny_world, tmp_path / "run2")) == 0
    assert "bevkit: stage 1/1 'train'" in capsys.readouterr().err
