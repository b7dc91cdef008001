"""Result JSON files: schema checks, atomic writes, NaN handling and the file-name lookup key."""

import json
import math
import os

import pytest

import bevkit
from bevkit.config import build_config, config_to_dict
from bevkit.data.protocol import Protocol
from bevkit.eval.cost import machine_info
from bevkit.eval.results import (
    RESULT_SCHEMA,
    ResultError,
    checkpoint_tag,
    code_version,
    load_result,
    load_results,
    result_path,
    run_key,
    validate_result,
    write_result,
)


def minimal_result(**changes):
    protocol = Protocol()
    entry = {"iou@0.5": 0.25, "iou@0.4": 0.3, "iou_best": 0.3, "best_threshold": 0.4}
    result = {
        "schema": RESULT_SCHEMA,
        "transform": "lss",
        "tasks": ["vehicle"],
        "iou": {"vehicle": {"min_vis=1": dict(entry), "min_vis=2": dict(entry)}},
        "input_size": [224, 480],
        "params": 123,
        "latency_ms": 1.5,
        "peak_memory_mb": 10.0,
        "device": "cpu",
        "protocol": {"settings": protocol.as_dict(), "key": protocol.key()},
        "config": {"settings": {}, "fingerprint": "abc"},
        "code_version": "x",
        "dataset": {},
        "machine": {},
        "created": "2025-01-01T00:00:00+00:00",
    }
    result.update(changes)
    return result


def test_round_trip_and_nan_becomes_null(tmp_path):
    r = minimal_result()
    r["iou"]["vehicle"]["min_vis=2"] = {
        "iou@0.5": math.nan,
        "iou@0.4": math.nan,
        "iou_best": math.nan,
        "best_threshold": math.nan,
    }
    path = write_result(r, tmp_path / "r.json")
    raw = path.read_text()
    assert "NaN" not in raw and json.loads(raw)["iou"]["vehicle"]["min_vis=2"]["iou@0.5"] is None
    back = load_result(path)
    assert back["iou"]["vehicle"]["min_vis=1"]["iou@0.5"] == 0.25 and back["params"] == 123
    assert back["path"] == str(path)
    assert [x["transform"] for x in load_results(tmp_path)] == ["lss"]
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask  # as readable as a plain open() would make it


def test_write_is_atomic(tmp_path, monkeypatch):
    path = write_result(minimal_result(params=1), tmp_path / "r.json")

    def crash(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        write_result(minimal_result(params=2), path)
    assert load_result(path)["params"] == 1  # the old result survives
    assert os.listdir(tmp_path) == ["r.json"]  # and no temporary file is left


@pytest.mark.parametrize(
    "change, message",
    [
        (
            {"schema": "bevkit.result/2"},
            "schema version 'bevkit.result/2', this bevkit reads 'bevkit.result/1'",
        ),
        ({"schema": "something/else"}, "unknown schema 'something/else'"),
        ({"tasks": ["vehicle", "lane"]}, "'iou' must hold exactly the tasks"),
        ({"params": -1}, "'params' must be a non-negative integer"),
        ({"input_size": [224]}, "'input_size' must be [H, W]"),
    ],
)
def test_bad_results_get_one_line_errors(tmp_path, change, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(minimal_result(**change)))
    with pytest.raises(ResultError) as err:
        load_result(path)
    assert message in str(err.value) and "\n" not in str(err.value) and str(path) in str(err.value)


def test_missing_fields_iou_range_and_files():
    r = minimal_result()
    del r["machine"]
    with pytest.raises(ResultError, match=r"lacks field\(s\) \['machine'\]"):
        validate_result(r)
    r = minimal_result()
    r["iou"]["vehicle"]["min_vis=1"]["iou@0.5"] = 25.0  # a percentage where a fraction belongs
    with pytest.raises(ResultError, match="is not a fraction in"):
        validate_result(r)
    with pytest.raises(ResultError, match="has no 'schema' field"):
        validate_result({"iou": {}})
    with pytest.raises(ResultError, match="does not exist"):
        load_result("/nonexistent/result.json")


def test_unreadable_json(tmp_path):
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ResultError, match="is not readable JSON"):
        load_results(tmp_path)


def cfg_dict(*overrides):
    return config_to_dict(build_config(["transform=lss", *overrides]))


def test_result_path_is_a_lookup_by_protocol_and_config(tmp_path):
    base = result_path(tmp_path, cfg_dict())
    assert base.parent == tmp_path and base.name.startswith("lss-224x480-")
    p = Protocol()
    assert f"-{p.key()}-" in base.name
    # Logging, worker counts and output paths do not change what a run measures ...
    assert (
        result_path(
            tmp_path, cfg_dict("train.out_dir=/elsewhere", "data.num_workers=0", "train.progress=false")
        )
        == base
    )
    # ... but the budget, the model, the input size and the protocol do.
    others = [
        cfg_dict("train.epochs=1"),
        cfg_dict("model.bev_width=16"),
        cfg_dict("data.protocol.input_size=[448,800]"),
        cfg_dict("data.protocol.vehicle_classes=cvt"),
        cfg_dict("train.stages=[train]"),
    ]
    names = {result_path(tmp_path, c).name for c in others}
    assert len(names) == len(others) and base.name not in names
    assert result_path(tmp_path, cfg_dict(), "head") != base
    assert "-448x800-" in result_path(tmp_path, others[2]).name


def test_checkpoint_tags():
    assert checkpoint_tag("joint", finished_stage=True, is_last_stage=True, step=9) == "final"
    assert checkpoint_tag("head", finished_stage=True, is_last_stage=False, step=9) == "head"
    assert checkpoint_tag("head", finished_stage=False, is_last_stage=False, step=9) == "head@9"
    assert run_key({"a": 1}, "final") != run_key({"a": 1}, "head")


def test_provenance():
    assert code_version().startswith(bevkit.__version__)
    m = machine_info("cpu")
    assert m["cpu_count"] == os.cpu_count() and m["torch"] and m["gpu"] is None and m["threads"] >= 1


def test_summary_lines_for_the_cli():
    from bevkit.eval.results import summarize_result

    r = minimal_result(params=2_500_000, peak_memory_mb=None)
    r["iou"]["vehicle"]["min_vis=2"]["iou@0.5"] = None
    text = summarize_result(r, "results/x.json")
    assert "min_vis=1 25.0, min_vis=2 n/a" in text and "params 2.50 M" in text and "peak memory n/a" in text
    assert text.splitlines()[-1] == "  result: results/x.json"


def test_run_key_of_an_older_config_survives_the_new_settings():
    """A result measured before checkpoint_every, pictures_every and loss.* existed keeps its run key."""
    from bevkit.config import build_config, config_to_dict
    from bevkit.eval.results import run_key

    new = config_to_dict(build_config(["transform=lss"]))
    old = {k: v for k, v in new.items() if k != "loss"}
    old["train"] = {k: v for k, v in new["train"].items() if k not in ("checkpoint_every", "pictures_every")}
    assert run_key(new) == run_key(old)
    assert run_key(config_to_dict(build_config(["transform=lss", "loss.center=1.0"]))) != run_key(old)
    assert run_key(config_to_dict(build_config(["transform=lss", "train.checkpoint_every=off"]))) == run_key(
        old
    )
    # train.epochs_scale came later: 1 keeps the key, another value is another run.
    old["train"].pop("epochs_scale")
    assert run_key(new) == run_key(old)
    assert run_key(config_to_dict(build_config(["transform=lss", "train.epochs_scale=2"]))) != run_key(old)
