"""PON's multi-class table from hand-written results: class cells, the mean, seeds, best marks, reported."""

from __future__ import annotations

import statistics
from dataclasses import replace

import pytest

from bevkit.data.pon import PON_CLASSES, TABLE_CLASSES
from bevkit.data.protocol import Protocol
from bevkit.eval.reported import load_reported, select_reported
from bevkit.eval.results import PON_ENTRY, RESULT_SCHEMA, apply_threshold_rule, class_task, validate_result
from bevkit.eval.tables import RowSource, build_pon_table, pon_mean_iou, render_all, render_terminal

SIZE = (240, 320)
DATASET = {"version": "v1.0-bevkit-synth", "split": "val", "num_samples": 360, "samples_hash": "abc"}


def pon_result(transform, ious: dict[str, float | None], seed: int = 0, latency: float = 10.0) -> dict:
    """A schema-valid PON result; ``ious`` maps class -> IoU at 0.5 (others 0.2), from TP/FP/FN counts."""
    protocol = replace(Protocol(), input_size=SIZE)
    entries, counts = {}, {}
    for c in PON_CLASSES:
        v = ious.get(c, 0.2)
        tally = (
            {"tp": 0, "fp": 0, "fn": 0}
            if v is None
            else {"tp": round(1000 * v), "fp": 1000 - round(1000 * v), "fn": 0}
        )
        entries[class_task(c)] = {
            PON_ENTRY: {
                "iou@0.5": v,
                "iou@0.4": v,
                "iou_best": v,
                "best_threshold": None if v is None else 0.5,
            }
        }
        counts[class_task(c)] = {PON_ENTRY: {f"iou@{t:g}": tally for t in (0.4, 0.45, 0.5)}}
    result = {
        "schema": RESULT_SCHEMA,
        "setting": "pon",
        "transform": transform,
        "tasks": [class_task(c) for c in PON_CLASSES],
        "iou": entries,
        "counts": counts,
        "input_size": list(SIZE),
        "params": 2_000_000,
        "latency_ms": latency,
        "peak_memory_mb": 100.0,
        "device": "cpu",
        "protocol": {"settings": protocol.as_dict(), "key": protocol.key()},
        "config": {
            "settings": {"preset": "cpu", "setting": "pon", "train": {"seed": seed}},
            "fingerprint": "f" * 12,
        },
        "code_version": "test",
        "dataset": dict(DATASET),
        "machine": {},
        "created": "now",
        "path": f"{transform}-{seed}.json",
    }
    return apply_threshold_rule(validate_result(result), "fixed")


def _cell(table, row: int, key: str):
    return table.rows[row].cells[key]


def test_each_class_is_a_column_and_the_mean_is_over_the_papers_eleven():
    a = pon_result("lss", {"car": 0.30, "drivable_area": 0.70, "bicycle": 0.9})
    table = build_pon_table([RowSource("lss", [a])], SIZE)
    keys = [c.key for c in table.columns if c.kind == "iou"]
    assert keys == [f"{class_task(c)}/240x320" for c in TABLE_CLASSES] + ["pon/mean/240x320"]
    assert _cell(table, 0, "pon/car/240x320").value == pytest.approx(30.0)
    # By hand: 0.7 and 0.3, nine classes at 0.2; bicycle is not one of the table's classes.
    want = 100 * (0.7 + 0.3 + 9 * 0.2) / 11
    assert _cell(table, 0, "pon/mean/240x320").value == pytest.approx(want)
    assert pon_mean_iou(a) == pytest.approx(want / 100)


def test_seeds_give_mean_and_std_and_the_best_mark_needs_a_gap_beyond_the_spread():
    lss = [pon_result("lss", {"car": v}, seed=s) for s, v in enumerate((0.30, 0.34, 0.32))]
    ipm = [pon_result("ipm", {"car": v}, seed=s) for s, v in enumerate((0.10, 0.12, 0.11))]
    close = [pon_result("cvt", {"car": v}, seed=s) for s, v in enumerate((0.29, 0.31, 0.36))]
    table = build_pon_table([RowSource("lss", lss), RowSource("ipm", ipm)], SIZE)
    car = _cell(table, 0, "pon/car/240x320")
    assert car.value == pytest.approx(32.0) and car.std == pytest.approx(statistics.stdev([30, 34, 32]))
    assert car.n == 3 and car.best and not _cell(table, 1, "pon/car/240x320").best
    # cvt's mean (32.0) ties lss's: nothing is marked.
    tied = build_pon_table([RowSource("lss", lss), RowSource("cvt", close)], SIZE)
    assert not any(_cell(tied, i, "pon/car/240x320").best for i in range(2))


def test_an_undefined_class_leaves_the_mean_empty_with_the_reason():
    r = pon_result("lss", {"trailer": None})
    table = build_pon_table([RowSource("lss", [r])], SIZE)
    mean = _cell(table, 0, "pon/mean/240x320")
    assert mean.value is None and "pon/trailer has no positive and no predicted cells" in mean.missing
    assert pon_mean_iou(r) is None
    assert any("empty cell (-)" in n and "trailer" in n for n in table.notes)


def test_the_reported_block_holds_the_papers_multiclass_rows():
    table = build_pon_table([RowSource("lss", [pon_result("lss", {})])], SIZE, reported=True)
    labels = [r.label for r in table.reported_rows]
    assert {"VPN", "PON", "LSS", "PYVA", "DiffBEV", "Splat2BEV"} <= set(labels)
    rows = load_reported()
    splat = table.reported_rows[labels.index("Splat2BEV")]
    for name, task in (("drivable_area", "drivable"), ("trailer", "trailer"), ("mean", "mean")):
        published = select_reported(rows, source="splat2bev_tab_multiclass_nuscenes", task=task)
        (want,) = [r.iou for r in published if r.method == "Splat2BEV"]
        key = "pon/mean/240x320" if name == "mean" else f"{class_task(name)}/240x320"
        assert splat.cells[key].value == want
    text = render_terminal(table)
    assert "Reported" in text and "not measured by bevkit" in text
    assert set(render_all([table])) == {"txt", "md", "csv", "tex"}
