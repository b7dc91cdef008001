"""The ``bevkit`` command through its real entry points."""

import subprocess
import sys

import pytest

from bevkit.cli import main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "bevkit", *args], capture_output=True, text=True,
                          timeout=300)


def test_help_lists_commands():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for command in ("train", "data", "transforms"):
        assert command in proc.stdout


def test_transforms_list_shows_builtins_without_importing_them():
    code = ("import sys; from bevkit.cli import main; main(['transforms', 'list']); "
            "print('IMPORTED' if 'bevkit.transforms.lss' in sys.modules or "
            "'bevkit.transforms.splat2bev' in sys.modules else 'LAZY')")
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
    proc = run_cli("data", "synth", "--out", str(out), "--scenes", "2", "--samples", "2", "--seed", "3",
                   "--width", "320", "--height", "180", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert (out / "v1.0-bevkit-synth" / "sample.json").is_file()
    png = tmp_path / "sample.png"
    proc = run_cli("data", "show", "--out", str(png), f"data.root={out}", "data.version=v1.0-bevkit-synth",
                   "task=vehicle,pedestrian,lane", "--split", "train")
    assert proc.returncode == 0, proc.stderr
    assert png.stat().st_size > 10_000
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_train_default_command_runs_one_step(tmp_path):
    proc = run_cli("train", "transform=lss", f"train.out_dir={tmp_path / 'run'}", "train.epochs=1",
                   "train.max_steps_per_epoch=1", "data.max_val_samples=1", "data.num_workers=0")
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
