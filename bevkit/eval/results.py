"""Result JSON files: the schema, atomic writes (through :mod:`bevkit.io`), schema checks, the file-name key.

A result is one evaluated checkpoint, written by :func:`bevkit.eval.evaluate.evaluate_checkpoint`
and read by tables and ``compare``. It is a plain JSON object (schema ``bevkit.result/1``)::

    {
      "schema": "bevkit.result/1",
      "transform": "lss",
      "tasks": ["vehicle", "pedestrian", "lane"],
      "iou": {task: {"min_vis=1": {"iou@0.4", "iou@0.5", "iou_best", "best_threshold"},
                     "min_vis=2": {...}}},          # fractions in [0, 1]; null for an empty class
      "counts": {task: {"min_vis=1": {"iou@0.5": {"tp", "fp", "fn"}, ...}}},
      "calibration": {task: {"min_vis=1": {"cells", "positives", "prob_sum", "ece", ...}}},  # reliability
      "input_size": [224, 480],
      "params": 1234567, "params_by_part": {"backbone": ..., "view_transform": ..., ...},
      "latency_ms": 12.3, "latency": {"batch_size": 1, "cameras": 6, "warmup": 3, "runs": 10, ...},
      "peak_memory_mb": 456.7, "memory": {"method": "...", "what": "..."},
      "device": "cpu (Intel(R) Xeon(R) ...)",
      "protocol": {"settings": {...Protocol.as_dict()}, "key": "..."},
      "config": {"settings": {...config_to_dict()}, "fingerprint": "...", "run_key": "..."},
      "checkpoint": {"path", "stage", "step", "tag", "training_protocol"},
      "threshold_rule": {"name": "fixed", "candidates": [0.5], "text": "..."},  # and iou[..]["rule"]
      "budget": {"setting": "steps", "steps": 600,    # or "time=30min" with seconds per step, warm-up
                 "training": {"steps", "minutes", "reference_before", "reference_after"}},
      "code_version": "v0.1.0-3-gabc1234-dirty" or "0.1.0",
      "dataset": {...dataset.identity()},
      "machine": {"platform", "python", "cpu_count", "torch", "threads", "gpu",
                  "reference": {"benchmark": "2048^3 fp32 matmul", "best_ms", "gflops", ...}},
      "created": "2025-01-01T12:00:00+00:00"
    }

The file name is ``<transform>-<H>x<W>-<protocol key>-<config fingerprint>-<run key>.json``, so
"a result with the same protocol and config" is a file lookup (:func:`result_path`). A result under
a threshold rule other than ``fixed`` adds the rule: ``...-<run key>-best_val.json``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
import subprocess
from datetime import datetime, timezone
from pathlib import Path

from bevkit.config.schema import flat_model_section, without_added_transform_defaults
from bevkit.errors import UserInputError
from bevkit.io import write_json_atomic
from bevkit.io.atomic import json_safe

from .metrics import threshold_key

__all__ = [
    "RESULT_SCHEMA",
    "RESULT_FIELDS",
    "THRESHOLD_RULES",
    "THRESHOLD_RULE_TEXT",
    "ResultError",
    "apply_threshold_rule",
    "check_threshold_rule",
    "pick_threshold",
    "result_budget",
    "threshold_rule_of",
    "visibility_key",
    "PON_ENTRY",
    "class_task",
    "entry_key",
    "run_key",
    "checkpoint_tag",
    "result_filename",
    "result_path",
    "validate_result",
    "write_result",
    "load_result",
    "load_results",
    "code_version",
    "utc_now",
    "summarize_result",
]

RESULT_SCHEMA = "bevkit.result/1"
#: Fields every result carries (more may be present).
RESULT_FIELDS = tuple(
    "schema transform tasks iou input_size params latency_ms peak_memory_mb device protocol config "
    "code_version dataset machine created".split()
)
#: The IoU entries of one (task, visibility) cell.
IOU_FIELDS = ("iou@0.5", "iou@0.4", "iou_best", "best_threshold")

# Config fields that change how a run is executed or logged but not what it measures.
_NOT_IN_RUN_KEY = tuple(
    tuple(key.split("."))
    for key in "train.out_dir train.resume train.progress train.tensorboard train.log_every train.device "
    "train.checkpoint_every train.pictures_every data.num_workers data.cache_dir".split()
)

#: The threshold rules of the IoU a table reports: the thresholds each rule chooses from.
THRESHOLD_RULES = {"fixed": (0.5,), "best-val": (0.4, 0.45, 0.5)}
#: How a table names each rule.
THRESHOLD_RULE_TEXT = {
    "fixed": "fixed 0.5",
    "best-val": "best-val (best of 0.4/0.45/0.5 per task, chosen on the split it is reported on)",
}

# Fields that never change the weights, hashed at the value every earlier run had: validating only
# at stage ends (val_every 0, what compare uses) trains the same model as validating every epoch.
_SAME_WEIGHTS = {("train", "val_every"): (0, 1)}

# Fields added to the config after results existed, with the value every earlier run had: left
# out of the run key while they hold it (a default-budget run keeps the key it had before).
_ADDED_FIELDS = {
    ("train", "budget"): "steps",
    ("train", "epochs_scale"): 1,
    ("loss", "multiclass"): "pon_bce",
    ("train", "init_from"): None,
}
# Top-level fields added likewise (``setting``: every earlier run was a surround one).
_ADDED_TOP = {"setting": "surround"}
# Sections added to the config after results existed: left out of the run key while they hold the
# values every earlier run used, so adding a setting does not orphan the results measured before it.
_ADDED_SECTIONS = {
    "loss": {"focal": 1.0, "center": 2.0, "offset": 0.1, "focal_gamma": 2.0, "focal_alpha": -1.0}
}


class ResultError(UserInputError):
    """A result file that is missing, unreadable or of an unknown schema; the message says what to do."""


def visibility_key(min_visibility: int) -> str:
    """The key of one visibility setting in ``result["iou"][task]``: ``1 -> "min_vis=1"``."""
    return f"min_vis={int(min_visibility)}"


#: The one entry key of a class in PON's setting: cells count where the lidar saw them (docs/protocol.md).
PON_ENTRY = "valid=lidar"


def class_task(name: str) -> str:
    """The ``result["iou"]`` key of one of PON's classes: ``"car" -> "pon/car"`` (never a surround task)."""
    return f"pon/{name}"


def entry_key(task: str, min_visibility: int) -> str:
    """``result["iou"][task]``'s key: :data:`PON_ENTRY` for a PON class, else :func:`visibility_key`."""
    return PON_ENTRY if task.startswith("pon/") else visibility_key(min_visibility)


def _short_hash(obj) -> str:
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:10]


def checkpoint_tag(stage: str, *, finished_stage: bool, is_last_stage: bool, step: int) -> str:
    """What a checkpoint is within its run: ``"final"``, a finished stage's name, or ``"<stage>@<step>"``."""
    if finished_stage and is_last_stage:
        return "final"
    if finished_stage:
        return stage
    return f"{stage}@{int(step)}"


def run_key(config: dict, tag: str = "final") -> str:
    """Short hash of everything that makes two results "the same run": the whole config (less
    output paths, worker counts and logging switches) and which checkpoint of the run (``tag``)."""
    d = json.loads(json.dumps(config, default=str))
    for section, name in _NOT_IN_RUN_KEY:
        d.get(section, {}).pop(name, None)
    for (section, name), (value, hashed_as) in _SAME_WEIGHTS.items():
        if d.get(section, {}).get(name) == value:
            d[section][name] = hashed_as
    for (section, name), default in _ADDED_FIELDS.items():
        if d.get(section, {}).get(name, default) == default:
            d.get(section, {}).pop(name, None)
    for name, default in _ADDED_TOP.items():
        if d.get(name, default) == default:
            d.pop(name, None)
    # The model section in the flat form every earlier result used (bevkit.config.flat_model_section).
    d["model"] = flat_model_section(d.get("model") or {})
    if "transform" in d:
        d["transform"] = without_added_transform_defaults(d["transform"])
    for section, defaults in _ADDED_SECTIONS.items():
        if d.get(section) == defaults:
            d.pop(section)
    return _short_hash({"config": d, "checkpoint": tag})


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.]+", "_", str(name)) or "_"


def result_filename(
    transform: str, input_size, protocol_key: str, fingerprint: str, key: str, threshold_rule: str = "fixed"
) -> str:
    """``<transform>-<H>x<W>-<protocol key>-<config fingerprint>-<run key>.json`` (``-<rule>`` before
    ``.json`` for a threshold rule other than ``fixed``)."""
    h, w = (int(v) for v in input_size)
    rule = "" if threshold_rule == "fixed" else f"-{_safe(threshold_rule)}"
    return f"{_safe(transform)}-{h}x{w}-{protocol_key}-{fingerprint}-{key}{rule}.json"


def result_path(
    results_dir: str | Path, config: dict, tag: str = "final", threshold_rule: str = "fixed"
) -> Path:
    """Where the result of ``config`` (a ``config_to_dict`` dict) at checkpoint ``tag`` lives.

    The protocol key and config fingerprint come from ``bevkit.data.protocol.Protocol`` and
    ``bevkit.config.config_fingerprint``, the same functions the evaluation records.
    """
    from bevkit.config import config_fingerprint
    from bevkit.data.protocol import Protocol

    protocol = Protocol.from_dict(config["data"]["protocol"])
    return Path(results_dir) / result_filename(
        config["transform_name"],
        protocol.input_size,
        protocol.key(),
        config_fingerprint(config),
        run_key(config, tag),
        threshold_rule,
    )


# ----------------------------------------------------------------------------- threshold rules
def check_threshold_rule(rule: str) -> str:
    if rule not in THRESHOLD_RULES:
        raise ResultError(f"unknown threshold rule {rule!r}; choose one of {', '.join(THRESHOLD_RULES)}")
    return rule


def pick_threshold(counts: dict, rule: str) -> tuple[float, float | None]:
    """The ``(threshold, IoU)`` that ``rule`` reports from TP / FP / FN counts keyed ``"iou@<t>"``.

    ``fixed`` reports 0.5. ``best-val`` reports the highest IoU among 0.4, 0.45 and 0.5; a tie goes
    to the candidate nearest 0.5, so it departs from the fixed rule only for a strict gain. The IoU
    is None for an empty class (no positive and no predicted cell at any candidate).
    """
    candidates = THRESHOLD_RULES[check_threshold_rule(rule)]
    missing = [threshold_key(t) for t in candidates if threshold_key(t) not in counts]
    if missing:
        raise ResultError(f"the counts lack {missing}, which rule {rule!r} needs; re-run bevkit eval")
    ious = {}
    for t in candidates:
        c = counts[threshold_key(t)]
        union = c["tp"] + c["fp"] + c["fn"]
        if union > 0:
            ious[t] = c["tp"] / union
    if not ious:
        return 0.5, None
    best = max(ious, key=lambda t: (ious[t], -abs(t - 0.5)))
    return best, ious[best]


def apply_threshold_rule(result: dict, rule: str) -> dict:
    """A copy of ``result`` that records ``rule``: ``threshold_rule`` and ``iou[task][vis]["rule"]``.

    The rule reads the result's own counts (every evaluated threshold is kept), so a result of
    one rule gives the other's without evaluating again.
    """
    out = copy.deepcopy(result)
    out["threshold_rule"] = {
        "name": check_threshold_rule(rule),
        "candidates": list(THRESHOLD_RULES[rule]),
        "text": THRESHOLD_RULE_TEXT[rule],
    }
    source = out.get("path", "<dict>")
    for task, by_vis in out["iou"].items():
        for vis, entry in by_vis.items():
            counts = (out.get("counts") or {}).get(task, {}).get(vis)
            if counts is None:
                _fail(source, f"has no counts for {task} {vis}; re-run bevkit eval")
            try:
                threshold, iou = pick_threshold(counts, rule)
            except ResultError as e:
                _fail(source, f"{task} {vis}: {e}")
            entry["rule"] = {"threshold": threshold, "iou": iou}
    return out


def threshold_rule_of(result: dict) -> str:
    """The threshold rule a result records; ``"fixed"`` (IoU at 0.5) for one written before rules were."""
    return (result.get("threshold_rule") or {}).get("name", "fixed")


def result_budget(result: dict) -> dict:
    """``{"setting": "steps" | "time=<M>min", "steps": N, ...}``: what set the run's length.

    A result written before budgets were recorded ran on equal steps; its steps are its checkpoint's.
    """
    settings = (result.get("config") or {}).get("settings") or {}
    recorded = dict(result.get("budget") or {})
    recorded.setdefault("setting", (settings.get("train") or {}).get("budget", "steps"))
    recorded.setdefault("steps", (result.get("checkpoint") or {}).get("step"))
    return recorded


# ----------------------------------------------------------------------------- checks
def _fail(source, msg: str):
    raise ResultError(f"result {source}: {msg}")


def validate_result(result, source: str | Path = "<dict>") -> dict:
    """Check a result dict against the schema; returns it. Raises :class:`ResultError` (one line)."""
    if not isinstance(result, dict):
        _fail(source, f"is a JSON {type(result).__name__}, not an object; it is not a bevkit result")
    schema = result.get("schema")
    if schema is None:
        _fail(source, "has no 'schema' field; it is not a bevkit result (write one with bevkit eval)")
    if schema != RESULT_SCHEMA:
        if isinstance(schema, str) and schema.startswith("bevkit.result/"):
            _fail(
                source,
                f"has schema version {schema!r}, this bevkit reads {RESULT_SCHEMA!r}; re-run "
                "bevkit eval on its checkpoint to rewrite it, or use the bevkit that wrote it",
            )
        _fail(
            source, f"has unknown schema {schema!r} (expected {RESULT_SCHEMA!r}); it is not a bevkit result"
        )
    missing = [f for f in RESULT_FIELDS if f not in result]
    if missing:
        _fail(
            source, f"lacks field(s) {missing} required by {RESULT_SCHEMA}; re-run bevkit eval to rewrite it"
        )
    tasks = result["tasks"]
    if not isinstance(tasks, list) or not tasks or not all(isinstance(t, str) for t in tasks):
        _fail(source, f"'tasks' must be a non-empty list of task names, got {tasks!r}")
    iou = result["iou"]
    if not isinstance(iou, dict) or sorted(iou) != sorted(tasks):
        got = sorted(iou) if isinstance(iou, dict) else type(iou).__name__
        _fail(source, f"'iou' must hold exactly the tasks {tasks}, got {got}")
    for task, by_vis in iou.items():
        if not isinstance(by_vis, dict) or not by_vis:
            _fail(source, f"iou[{task!r}] must map 'min_vis=N' to IoU entries")
        for vis, entry in by_vis.items():
            if not re.fullmatch(r"min_vis=[1-4]", vis) and vis != PON_ENTRY:
                _fail(
                    source,
                    f"iou[{task!r}] has key {vis!r}; keys are 'min_vis=1' .. 'min_vis=4' "
                    f"({PON_ENTRY!r} in PON's setting)",
                )
            lacking = [k for k in IOU_FIELDS if k not in entry]
            if lacking:
                _fail(source, f"iou[{task!r}][{vis!r}] lacks {lacking}")
            for k in IOU_FIELDS:
                v = entry[k]
                if v is not None and not isinstance(v, (int, float)):
                    _fail(source, f"iou[{task!r}][{vis!r}][{k!r}] must be a number or null, got {v!r}")
                if k != "best_threshold" and v is not None and not 0.0 <= v <= 1.0:
                    _fail(source, f"iou[{task!r}][{vis!r}][{k!r}] = {v} is not a fraction in [0, 1]")
    size = result["input_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) for v in size)):
        _fail(source, f"'input_size' must be [H, W] integers, got {size!r}")
    for section, keys in (("protocol", ("settings", "key")), ("config", ("settings", "fingerprint"))):
        block = result[section]
        if not isinstance(block, dict) or any(k not in block for k in keys):
            _fail(source, f"{section!r} must be an object with {list(keys)}")
    rule = threshold_rule_of(result)
    if rule not in THRESHOLD_RULES:
        _fail(source, f"has unknown threshold rule {rule!r}; known: {', '.join(THRESHOLD_RULES)}")
    if not isinstance(result["params"], int) or result["params"] < 0:
        _fail(source, f"'params' must be a non-negative integer, got {result['params']!r}")
    for k in ("latency_ms", "peak_memory_mb"):
        v = result[k]
        if v is not None and (not isinstance(v, (int, float)) or v < 0):
            _fail(source, f"{k!r} must be a non-negative number or null, got {v!r}")
    return result


# ----------------------------------------------------------------------------- io
def write_result(result: dict, path: str | Path) -> Path:
    """Validate ``result`` and write it atomically to ``path`` (a ``.json`` file)."""
    result = json_safe(result)
    validate_result(result, path)
    return write_json_atomic(path, result)


def load_result(path: str | Path) -> dict:
    """Read and validate one result file. Raises :class:`ResultError` with a one-line message."""
    path = Path(path)
    if not path.is_file():
        raise ResultError(f"result {path} does not exist; write it with bevkit eval checkpoint=PATH")
    try:
        result = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ResultError(
            f"result {path} is not readable JSON ({type(e).__name__}: {e}); delete it and re-run bevkit eval"
        ) from None
    result = validate_result(result, path)
    result.setdefault("path", str(path))
    return result


def load_results(results_dir: str | Path) -> list[dict]:
    """Every ``*.json`` result in ``results_dir`` (not recursive), sorted by file name."""
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise ResultError(
            f"results folder {results_dir} does not exist; run bevkit eval or bevkit compare first"
        )
    return [load_result(p) for p in sorted(results_dir.glob("*.json"))]


# ----------------------------------------------------------------------------- provenance
def code_version() -> str:
    """``git describe --always --dirty`` of the bevkit source tree, or ``bevkit.__version__``."""
    import bevkit

    source = Path(bevkit.__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"], cwd=source, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return bevkit.__version__
    described = out.stdout.strip()
    return f"{bevkit.__version__}+{described}" if out.returncode == 0 and described else bevkit.__version__


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def summarize_result(result: dict, path: str | Path | None = None) -> str:
    """A few lines for the CLI to print after ``bevkit eval``: where, what, IoU per task and setting, cost."""
    h, w = result["input_size"]
    d = result.get("dataset", {})
    tag = result.get("checkpoint", {}).get("tag", "?")
    where = f"{d.get('version', '?')} {d.get('split', '?')} ({d.get('num_samples', '?')} samples)"
    lines = [f"bevkit eval: {result['transform']} at {h}x{w} on {where}, checkpoint {tag}"]
    for task, by_vis in result["iou"].items():
        parts = []
        for vis, entry in sorted(by_vis.items()):
            v = entry.get("iou@0.5")
            parts.append(f"{vis} {'n/a' if v is None else f'{100 * v:.1f}'}")
        lines.append(f"  {task:<12} IoU@0.5 (%): {', '.join(parts)}")
    lat, mem = result.get("latency_ms"), result.get("peak_memory_mb")
    lat_text = "n/a" if lat is None else f"{lat:.1f} ms"
    mem_text = "n/a" if mem is None else f"{mem:.0f} MB"
    lines.append(
        f"  params {result['params'] / 1e6:.2f} M, latency {lat_text}, peak memory {mem_text} "
        f"on {result.get('device', '?')}"
    )
    if path is not None:
        lines.append(f"  result: {path}")
    return "\n".join(lines)
