"""The committed PON-setting table (``docs/results/pon``) re-renders byte for byte from its raw results.

Unlike the surround tables' test, the result JSONs behind this table are committed
(``docs/results/runs``, named in ``compare.json``), so the rows are the measured results
themselves: ``run_compare`` runs for real with only its grid step (training and evaluation)
replaced by reading them, and every table format must equal the committed file.
"""

from __future__ import annotations

import json
from pathlib import Path

from bevkit.compare import runner
from bevkit.compare.grid import RunSpec
from bevkit.eval.results import load_result

FOLDER = Path(__file__).resolve().parents[2] / "docs" / "results" / "pon"
FORMATS = ("txt", "md", "csv", "tex")


def _table_notes(label: str) -> dict[str, str]:
    """The transform's notes on this data as the committed markdown lists them (``- <label>: k: v``)."""
    notes = {}
    for line in (FOLDER / "tables.md").read_text().splitlines():
        if line.startswith(f"- {label}: "):
            key, value = line[len(f"- {label}: ") :].split(": ", 1)
            notes.setdefault(key, value)
    return notes


def _grid_runs(manifest: dict) -> list:
    out = []
    for run in manifest["runs"]:
        path = FOLDER / run["result"]
        result = load_result(path)
        spec = RunSpec(
            transform=run["transform"],
            input_size=tuple(run["input_size"]),
            tasks=tuple(run["tasks"]),
            overrides=(),
            label=run["label"],
            seed=run.get("seed", 0),
        )
        # Only notes the table prints as table notes (not the result's own transform notes).
        own = {str(k) for k in result.get("transform_notes", {})}
        notes = {k: v for k, v in _table_notes(run["label"]).items() if k not in own and k != "time budget"}
        out.append(runner.GridRun(spec, result, path, run["action"], run["seconds"], table_notes=notes))
    return out


def test_the_committed_pon_table_re_renders_byte_identically(tmp_path, monkeypatch):
    manifest = json.loads((FOLDER / "compare.json").read_text())
    grid_runs = _grid_runs(manifest)
    monkeypatch.setattr(runner, "run_grid", lambda specs, **kw: grid_runs)
    command = manifest["command"]
    assert command["setting"] == "pon"
    runner.run_compare(
        transforms=command["transforms"],
        sizes=command["sizes"],
        setting="pon",
        preset=command["preset"],
        reported=command["reported"],
        seeds=command.get("seeds", 1),
        budget=command.get("budget", "steps"),
        threshold_rule=command.get("threshold_rule", "fixed"),
        out_dir=tmp_path,
        pictures=False,
        progress=False,
        log=lambda m: None,
    )
    for ext in FORMATS:
        name = f"tables.{ext}"
        assert (tmp_path / name).read_text() == (FOLDER / name).read_text(), name
