"""Tables from hand-written results: values, best marks, the protocol guard, the reported block."""

import csv
import io
import re
from dataclasses import replace

import pytest

from bevkit.data.protocol import Protocol
from bevkit.eval.reported import load_reported, parse_setting, select_reported
from bevkit.eval.results import RESULT_SCHEMA, validate_result
from bevkit.eval.tables import (
    AblationRow,
    ProtocolMismatchError,
    RowSource,
    build_ablation_tables,
    build_paper_tables,
    render_all,
    render_csv,
    render_latex,
    render_markdown,
    render_terminal,
)

DATASET = {"version": "v1.0-bevkit-synth", "split": "val", "num_samples": 6, "samples_hash": "abc123"}


def make_result(
    transform,
    size=(224, 480),
    iou=None,
    *,
    tasks=("vehicle", "pedestrian", "lane"),
    params=1_000_000,
    latency=10.0,
    memory=100.0,
    protocol=None,
    dataset=None,
    epochs=2,
):
    """A schema-valid result; ``iou`` maps (task, min_vis) -> IoU fraction at 0.5."""
    protocol = replace(protocol or Protocol(), input_size=tuple(size))
    iou = iou or {}
    entries = {}
    for task in tasks:
        entries[task] = {}
        for vis in (1, 2):
            v = iou.get((task, vis), 0.1)
            entries[task][f"min_vis={vis}"] = {
                "iou@0.5": v,
                "iou@0.4": v,
                "iou_best": v,
                "best_threshold": 0.5,
            }
    result = {
        "schema": RESULT_SCHEMA,
        "transform": transform,
        "tasks": list(tasks),
        "iou": entries,
        "input_size": list(size),
        "params": params,
        "latency_ms": latency,
        "peak_memory_mb": memory,
        "device": "cpu",
        "protocol": {"settings": protocol.as_dict(), "key": protocol.key()},
        "config": {
            "settings": {"preset": "cpu", "model": {"backbone": "tiny"}, "train": {"epochs": epochs}},
            "fingerprint": "f" * 12,
        },
        "code_version": "test",
        "dataset": dict(dataset or DATASET),
        "machine": {},
        "created": "now",
        "path": f"{transform}-{size[0]}x{size[1]}.json",
    }
    return validate_result(result)


def two_transforms(**kw):
    a = make_result(
        "lss",
        iou={("vehicle", 1): 0.30, ("vehicle", 2): 0.35, ("pedestrian", 2): 0.10, ("lane", 1): 0.20},
        params=2_000_000,
        latency=20.0,
        memory=300.0,
        **kw,
    )
    b = make_result(
        "simplebev",
        iou={("vehicle", 1): 0.25, ("vehicle", 2): 0.40, ("pedestrian", 2): 0.12, ("lane", 1): 0.20},
        params=3_000_000,
        latency=15.0,
        memory=400.0,
        **kw,
    )
    return [a, b]


def csv_rows(tables):
    return list(csv.DictReader(io.StringIO(render_csv(tables))))


def test_cells_hold_the_results_in_percent_and_best_is_the_column_extreme():
    tables = build_paper_tables(two_transforms(), sizes=[(224, 480)])
    assert [t.name for t in tables] == ["vehicle", "pedestrian", "lane"]
    vehicle = {r.label: r for r in tables[0].rows}
    assert vehicle["lss"].cells["vehicle/224x480/min_vis=1"].value == pytest.approx(30.0)
    assert vehicle["simplebev"].cells["vehicle/224x480/min_vis=2"].value == pytest.approx(40.0)
    # Brute force over the CSV: in every column the marked cells are exactly the extreme ones.
    rows = [r for r in csv_rows(tables) if r["block"] == "measured" and r["value"]]
    by_col = {}
    for r in rows:
        by_col.setdefault((r["table"], r["column_group"], r["column"]), []).append(r)
    checked = 0
    for (_, _, _), cells in by_col.items():
        values = [float(c["display"]) for c in cells]
        lower = cells[0]["kind"] != "iou"
        extreme = min(values) if lower else max(values)
        expected = {c["row"] for c, v in zip(cells, values, strict=False) if v == extreme}
        if len(set(values)) == 1:  # all rows equal: nothing is best
            expected = set()
        marked = {c["row"] for c in cells if c["best"] == "1"}
        assert marked == expected, (cells[0]["table"], cells[0]["column"])
        checked += 1
    assert checked == 5 + 4 + 4  # vehicle: 2 IoU + 3 cost; ped: 1 + 3; lane: 1 + 3
    # Hand-picked: simplebev has the lower latency, lss the fewer parameters; lane: both rows
    # show 20.0, so neither is marked.
    assert vehicle["simplebev"].cells["latency/vehicle/224x480"].best
    assert (
        vehicle["lss"].cells["params/vehicle"].best and not vehicle["simplebev"].cells["params/vehicle"].best
    )
    lane = {r.label: r for r in tables[2].rows}
    assert not lane["lss"].cells["lane/224x480/min_vis=1"].best
    assert not lane["simplebev"].cells["lane/224x480/min_vis=1"].best
    # A tie of two rows at the top of three marks both.
    third = make_result("ipm", iou={("lane", 1): 0.05})
    lane3 = {r.label: r for r in build_paper_tables([*two_transforms(), third], tasks=["lane"])[0].rows}
    assert [lane3[k].cells["lane/224x480/min_vis=1"].best for k in ("lss", "simplebev", "ipm")] == [
        True,
        True,
        False,
    ]


def test_every_format_marks_the_same_cells():
    tables = build_paper_tables(two_transforms(), sizes=[(224, 480)])
    n_best = sum(c.best for t in tables for r in t.rows for c in r.cells.values())
    out = render_all(tables)
    assert set(out) == {"txt", "md", "csv", "tex"}
    assert len(re.findall(r"\*\*[0-9.]+\*\*", out["md"])) == n_best
    assert len(re.findall(r"\\textbf\{[0-9.]+\}", out["tex"])) == n_best
    assert len(re.findall(r"\d\*(?=\s|$)", out["txt"], flags=re.M)) == n_best
    assert sum(r["best"] == "1" for r in csv_rows(tables)) == n_best
    assert "30.0*" in out["txt"] and "**40.0**" in out["md"]
    tex = render_latex(tables[0])
    assert "\\multicolumn{2}{c}{\\textbf{No visibility filtering}}" not in tex  # one size: span of 1
    assert "\\multicolumn{1}{c}{\\textbf{No visibility filtering}}" in tex
    assert tex.count("\\begin{tabular}") == 1 and "\\toprule" in tex and "\\bottomrule" in tex


def test_vehicle_table_has_the_papers_four_iou_columns_and_explains_empty_cells():
    results = two_transforms() + [make_result("lss", size=(448, 800), iou={("vehicle", 1): 0.5})]
    table = build_paper_tables(
        results,
        tasks=["vehicle"],
        sizes=[(224, 480), (448, 800)],
        missing_hint="run with --sizes 224x480,448x800",
    )[0]
    iou_cols = [c for c in table.columns if c.kind == "iou"]
    assert [(c.group, c.header) for c in iou_cols] == [
        ("No visibility filtering", "224x480"),
        ("No visibility filtering", "448x800"),
        ("Visibility filtering", "224x480"),
        ("Visibility filtering", "448x800"),
    ]
    rows = {r.label: r for r in table.rows}
    assert rows["lss"].cells["vehicle/448x800/min_vis=1"].value == pytest.approx(50.0)
    empty = rows["simplebev"].cells["vehicle/448x800/min_vis=1"]
    assert empty.value is None and empty.missing == "no result at 448x800"
    text = render_terminal(table)
    assert (
        "empty cell (-): no result at 448x800 (simplebev)" in text
        and "run with --sizes 224x480,448x800" in text
    )
    tex = render_latex(table)
    assert "\\multicolumn{2}{c}{\\textbf{No visibility filtering}}" in tex and "224 $\\times$ 480" in tex


def test_mismatched_protocols_are_refused_and_footnoted_only_on_request():
    a, b = two_transforms()
    b = make_result("cvt_like", iou={("vehicle", 1): 0.9}, protocol=Protocol(vehicle_classes="cvt"))
    with pytest.raises(ProtocolMismatchError) as err:
        build_paper_tables([a, b], tasks=["vehicle"])
    msg = str(err.value)
    assert "\n" not in msg and "protocol.vehicle_classes='cvt'" in msg and "vehicle_all" in msg
    table = build_paper_tables([a, b], tasks=["vehicle"], allow_mixed_protocols=True)[0]
    rows = {r.label: r for r in table.rows}
    cell = rows["lss"].cells["vehicle/224x480/min_vis=1"]  # a tie: the first row is the reference
    other = rows["cvt_like"].cells["vehicle/224x480/min_vis=1"]
    assert other.marks == ["a"] and not cell.marks
    assert not other.best  # 90 % would win, but it was measured differently
    assert any(n.startswith("[a] cvt_like: measured under a different protocol") for n in table.notes)
    assert "90.0[a]" in render_terminal(table)
    assert "90.0<sup>a</sup>" in render_markdown(table)


def test_different_validation_data_never_share_a_column():
    a = make_result("lss")
    b = make_result("simplebev", dataset={**DATASET, "samples_hash": "zzz"})
    with pytest.raises(ProtocolMismatchError, match="dataset.samples_hash"):
        build_paper_tables([a, b], tasks=["lane"])


def test_same_protocol_at_another_size_is_not_a_mismatch():
    results = two_transforms() + [
        make_result("lss", size=(448, 800)),
        make_result("simplebev", size=(448, 800)),
    ]
    tables = build_paper_tables(results, sizes=[(224, 480), (448, 800)])
    assert not any(c.marks for t in tables for r in t.rows for c in r.cells.values())


def test_reported_block_is_separate_labelled_and_never_ranked():
    tables = build_paper_tables(two_transforms(), sizes=[(224, 480), (448, 800)], reported=True)
    vehicle = tables[0]
    # Independent read of the packaged CSV with the csv module.
    from importlib import resources

    text = (resources.files("bevkit") / "resources" / "reported_results.csv").read_text()
    expected = {
        (r["method"], r["setting"]): float(r["iou"])
        for r in csv.DictReader(io.StringIO(text))
        if r["source"] == "splat2bev_tab_vehicle"
    }
    assert len(expected) == 28
    got = {}
    for row in vehicle.reported_rows:
        assert row.block == "reported" and not any(c.best for c in row.cells.values())
        for col in vehicle.columns:
            v = row.cells[col.key].value
            if col.kind == "iou" and v is not None:
                got[(row.label, f"{col.header};min_vis={col.visibility}")] = v
            if col.kind != "iou":
                assert v is None and row.cells[col.key].missing == "not reported"
    assert got == expected
    assert {r.label for r in vehicle.rows} == {"lss", "simplebev"}  # measured rows untouched
    text = render_terminal(vehicle)
    lines = text.splitlines()
    label_at = next(i for i, line in enumerate(lines) if line.startswith("Reported (published nuScenes"))
    measured_at = [i for i, line in enumerate(lines) if line.startswith(("lss", "simplebev"))]
    reported_at = [i for i, line in enumerate(lines) if line.startswith(("BEVFormer", "Splat2BEV", "CVT"))]
    assert max(measured_at) < label_at < min(reported_at)
    assert "not measured by bevkit" in lines[label_at]
    assert any("the two blocks are not comparable" in n for n in vehicle.notes)  # synthetic vs nuScenes
    assert "44.6" in lines[reported_at[-1]] and "*" not in "".join(lines[i] for i in reported_at)
    md = render_markdown(vehicle)
    assert md.count("| Method |") == 2  # the reported block is its own markdown table
    tex = render_latex(vehicle)
    assert "\\textit{Reported (published nuScenes numbers" in tex
    assert "\\textbf{48.2}" not in tex  # the paper bolds its own row; bevkit never ranks reported rows
    reported_csv = [r for r in csv_rows([vehicle]) if r["block"] == "reported"]
    assert reported_csv and all(r["best"] == "0" for r in reported_csv)


def test_reported_pedestrian_and_lane_blocks():
    tables = build_paper_tables(two_transforms(), reported=True)
    ped = {r.label: r.cells["pedestrian/224x480/min_vis=2"].value for r in tables[1].reported_rows}
    lane = {r.label: r.cells["lane/224x480/min_vis=1"].value for r in tables[2].reported_rows}
    assert ped["LSS"] == 15.0 and ped["Splat2BEV"] == 20.1 and len(ped) == 7
    assert lane["PETRv2"] == 44.8 and lane["Splat2BEV"] == 60.2 and len(lane) == 6


def test_ablation_tables_follow_the_papers_layout():
    variants = ["full", "wo_dino", "wo_3stage", "wo_joint", "height_0", "height_3", "height_5"]
    rows = [
        AblationRow(v, [make_result("splat2bev", iou={("vehicle", 1): 0.1 + 0.01 * i})])
        for i, v in enumerate(variants)
    ]
    modules, height = build_ablation_tables(rows, reported=True)
    assert [r.label for r in modules.rows] == ["Ours (full)", "w/o DINO", "w/o 3-stage", "w/o joint"]
    assert [r.label for r in height.rows] == ["0 m", "3 m", "5 m"]
    assert [c.header for c in modules.columns if c.kind == "iou"] == ["Vehicle", "Ped.", "Lane"]
    assert modules.rows[3].cells["vehicle/224x480/min_vis=1"].best  # 13 % is the highest of the four
    rep = {
        r.label: [r.cells[c.key].value for c in modules.columns if c.kind == "iou"]
        for r in modules.reported_rows
    }
    assert rep == {
        "Ours (full)": [39.6, 20.1, 60.2],
        "w/o DINO": [37.9, 17.6, 56.3],
        "w/o 3-stage": [38.3, 18.1, 56.7],
        "w/o joint": [34.5, 15.9, 49.2],
    }
    rep_h = {
        r.label: [r.cells[c.key].value for c in height.columns if c.kind == "iou"]
        for r in height.reported_rows
    }
    assert rep_h == {"0 m": [37.4, 17.5, 58.9], "3 m": [39.6, 20.1, 60.2], "5 m": [39.2, 19.1, 59.9]}
    with pytest.raises(ValueError, match="unknown ablation variant"):
        build_ablation_tables([AblationRow("w/o everything", [])])


def test_setup_differences_between_rows_are_noted():
    a = make_result("lss", epochs=2)
    b = make_result("simplebev", epochs=5)
    table = build_paper_tables([a, b], tasks=["lane"])[0]
    assert "rows differ in train.epochs (lss: 2, simplebev: 5)" in table.notes


def test_transform_notes_are_listed_under_the_table_once_per_row():
    a = make_result("lss")
    b = make_result("splat2bev")
    b["transform_notes"] = {"distillation": "OFF: no teacher weights"}
    for task in ("vehicle", "lane"):
        notes = build_paper_tables([a, b], tasks=[task])[0].notes
        assert notes.count("splat2bev: distillation: OFF: no teacher weights") == 1
        assert not any(n.startswith("lss:") for n in notes)


def test_a_training_note_that_the_evaluation_does_not_repeat_is_listed_too():
    gpu, cpu = "gsplat ('auto' on cuda float32)", "numba ('auto' on cpu float32)"
    same = make_result("gaussianlss")
    same["transform_notes"] = {"rasteriser": cpu}
    same["checkpoint"] = {"training_notes": {"rasteriser": cpu}}
    moved = make_result("splat2bev")
    moved["transform_notes"] = {"rasteriser": cpu}
    moved["checkpoint"] = {"training_notes": {"rasteriser": gpu}}
    notes = build_paper_tables([same, moved], tasks=["vehicle"])[0].notes
    assert f"gaussianlss: rasteriser: {cpu}" in notes and f"splat2bev: rasteriser: {cpu}" in notes
    assert f"splat2bev: rasteriser in training: {gpu}" in notes
    assert not any(n.startswith("gaussianlss: rasteriser in training") for n in notes)


def _started_from(result, init_resolved, init_sha256=None):
    result["config"]["settings"]["model"] = {"backbone": {"name": "tiny", "init_resolved": init_resolved}}
    if init_sha256 is not None:
        result["config"]["settings"]["model"]["backbone"]["init_sha256"] = init_sha256
    return result


def test_the_backbone_initialisation_is_named_under_the_table():
    def notes(*results):
        return [
            n for n in build_paper_tables(list(results), tasks=["vehicle"])[0].notes if "initialisation" in n
        ]

    assert notes(make_result("lss"), make_result("simplebev")) == []  # results from before the record
    same = [
        _started_from(make_result(t), "synthetic:123917ec367cbc05", "ab" * 32) for t in ("lss", "simplebev")
    ]
    assert notes(*same) == [
        f"backbone initialisation, every row: synthetic:123917ec367cbc05 (sha256 {'ab' * 32})"
    ]
    # Same key, other bytes (a stand-in rebuilt on another CPU), and a result without the sha256.
    rebuilt = _started_from(make_result("simplebev"), "synthetic:123917ec367cbc05", "cd" * 32)
    older = _started_from(make_result("cvt"), "synthetic:123917ec367cbc05")
    assert notes(same[0], rebuilt, older, _started_from(make_result("pointbev"), "random")) == [
        f"lss: backbone initialisation: synthetic:123917ec367cbc05 (sha256 {'ab' * 32})",
        f"simplebev: backbone initialisation: synthetic:123917ec367cbc05 (sha256 {'cd' * 32})",
        "cvt: backbone initialisation: synthetic:123917ec367cbc05 (sha256 not recorded)",
        "pointbev: backbone initialisation: random",
    ]


def test_two_results_for_one_cell_are_an_error():
    with pytest.raises(ValueError, match="2 results for vehicle at 224x480"):
        build_paper_tables(
            [], tasks=["vehicle"], rows=[RowSource("lss", [make_result("lss"), make_result("lss")])]
        )


def test_reported_csv_parsing():
    assert parse_setting("224x480;min_vis=2") == {"input_size": (224, 480), "min_vis": 2}
    assert parse_setting("pon_multiclass") == {"pon_multiclass": True}
    rows = load_reported()
    assert len(rows) == 176
    got = select_reported(rows, source="splat2bev_tab_height", task="lane", bev_cam_height=5)
    assert [(r.method, r.iou) for r in got] == [("Splat2BEV", 59.9)]
