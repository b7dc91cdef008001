"""``bevkit eval checkpoint=PATH``: evaluate a checkpoint and write a result JSON.

The model is rebuilt from the checkpoint's own config and the validation split is read, both
through the builders of :mod:`bevkit.config`: evaluation knows no trainer. Overrides may change
the data (``data.*``: root, split, sample count, input size, ``data.protocol.min_visibility``),
the task subset and the device, never the model.

A result holds (see :mod:`bevkit.eval.results`):

- IoU per task under each visibility setting: ``min_vis=1`` (no filtering), ``min_vis=2``
  and the protocol's own, accumulated over the whole split at thresholds 0.3 .. 0.6;
- the parameter count;
- latency: batch 1, all cameras, ``model.eval()`` and ``torch.inference_mode()``, the median
  of ``runs`` forward passes after ``warmup`` untimed ones, on the named device
  (:func:`bevkit.eval.cost.measure_latency`);
- peak memory of one batch-1 forward pass (:func:`bevkit.eval.cost.measure_peak_memory`);
- the protocol, the config, the code version, the dataset identity and the machine, with its
  reference benchmark (a 2048^3 fp32 matmul, :func:`bevkit.eval.cost.reference_matmul`) measured
  right after the latency;
- the threshold rule of the reported IoU (``fixed`` 0.5 or ``best-val``, see
  :data:`bevkit.eval.results.THRESHOLD_RULES`) and the budget that set the run's length.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from bevkit.config import (
    RunConfig,
    build_dataset,
    build_model_from_dict,
    config_fingerprint,
    config_to_dict,
    resolve_data_root,
    select_device,
)
from bevkit.data.batch import collate_samples
from bevkit.data.pon import PON_CLASSES
from bevkit.data.pon_dataset import collate_pon
from bevkit.data.protocol import Protocol

from .calibration import BEVCalibration
from .checkpoint import EvalError, config_from_checkpoint, read_checkpoint, split_checkpoint_override
from .cost import (
    count_parameters,
    device_name,
    machine_info,
    measure_latency,
    measure_peak_memory,
    reference_matmul,
)
from .metrics import BEVIoU, MultiClassIoU, threshold_key
from .plots import save_preview
from .results import (
    PON_ENTRY,
    RESULT_SCHEMA,
    THRESHOLD_RULES,
    apply_threshold_rule,
    check_threshold_rule,
    checkpoint_tag,
    class_task,
    code_version,
    result_path,
    run_key,
    utc_now,
    visibility_key,
    write_result,
)

__all__ = ["DEFAULT_THRESHOLDS", "EvalError", "Evaluation", "evaluate_checkpoint"]

logger = logging.getLogger(__name__)

#: IoU thresholds: 0.5 is the headline, 0.4 CVT's, 0.4 / 0.45 / 0.5 the candidates of the best-val
#: rule; the best over all of them is labelled optimistic.
DEFAULT_THRESHOLDS = (0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6)


@dataclass
class Evaluation:
    """What :func:`evaluate_checkpoint` returns: the result dict and where it and its preview were written."""

    result: dict
    path: Path
    preview: Path | None


@dataclass
class _Run:
    """A checkpoint loaded for evaluation: its payload, config (with the overrides) and model."""

    path: Path
    ckpt: dict
    cfg: RunConfig
    config: dict  # config_to_dict(cfg)
    model_config: dict  # the checkpoint's config on the evaluated grid
    model: torch.nn.Module
    device: torch.device
    tag: str


@dataclass
class _Preview:
    """The first few validation samples: thumbnails, targets and predicted probabilities."""

    tasks: list[str]
    size: int
    tokens: list[str] = field(default_factory=list)
    images: list[torch.Tensor] = field(default_factory=list)
    seg: dict = field(default_factory=dict)
    valid: dict = field(default_factory=dict)
    probs: dict = field(default_factory=dict)

    def add(self, batch, preds: dict) -> None:
        for j in range(batch.batch_size):
            if len(self.tokens) >= self.size:
                return
            self.tokens.append(batch.sample_tokens[j])
            self.images.append(_thumbnail(batch.images[j].cpu()))
            for t in self.tasks:
                self.seg.setdefault(t, []).append(batch.targets[t].seg[j, 0].cpu() > 0.5)
                self.valid.setdefault(t, []).append(batch.targets[t].valid[j, 0].cpu())
                self.probs.setdefault(t, []).append(torch.sigmoid(preds[t]["seg"][j, 0]).cpu())

    def save(self, path: Path, camera_names, grid) -> Path | None:
        if not self.tokens:
            return None

        def stack(d: dict) -> dict:
            return {t: torch.stack(d[t]).numpy() for t in self.tasks}

        seg, valid = stack(self.seg), stack(self.valid)
        return save_preview(
            path,
            sample_tokens=self.tokens,
            images=torch.stack(self.images).numpy(),
            targets={t: {"seg": seg[t], "valid": valid[t]} for t in self.tasks},
            probs=stack(self.probs),
            camera_names=camera_names,
            grid=grid,
        )


@dataclass
class _ClassPreview:
    """PON's setting: the first few camera samples' thumbnails, 14-class targets and probabilities.

    Saved as a preview whose "tasks" are PON's classes (one camera per sample), so the same
    file format and loader serve both settings.
    """

    size: int
    tokens: list[str] = field(default_factory=list)
    images: list[torch.Tensor] = field(default_factory=list)
    labels: list[torch.Tensor] = field(default_factory=list)
    valid: list[torch.Tensor] = field(default_factory=list)
    probs: list[torch.Tensor] = field(default_factory=list)

    def add(self, batch, logits: torch.Tensor) -> None:
        """``logits [B, 14, X, Y]`` (bev) of ``batch``, whose ``classes`` hold ``labels [B, 14, X, Y]``
        and ``valid [B, X, Y]``."""
        keys = batch.item_keys or batch.sample_tokens
        for j in range(batch.batch_size):
            if len(self.tokens) >= self.size:
                return
            self.tokens.append(keys[j])  # "<sample token>/<camera>": a keyframe has six samples
            self.images.append(_thumbnail(batch.images[j].cpu()))
            self.labels.append(batch.classes.labels[j].cpu() > 0.5)
            self.valid.append(batch.classes.valid[j].cpu() > 0.5)
            self.probs.append(torch.sigmoid(logits[j]).cpu())

    def save(self, path: Path, camera_names, grid) -> Path | None:
        if not self.tokens:
            return None
        labels, probs = torch.stack(self.labels).numpy(), torch.stack(self.probs).numpy()
        valid = torch.stack(self.valid).numpy()
        return save_preview(
            path,
            sample_tokens=self.tokens,
            images=torch.stack(self.images).numpy(),
            targets={c: {"seg": labels[:, k], "valid": valid} for k, c in enumerate(PON_CLASSES)},
            probs={c: probs[:, k] for k, c in enumerate(PON_CLASSES)},
            camera_names=camera_names,
            grid=grid,
        )


def _thumbnail(images: torch.Tensor, width: int = 240) -> torch.Tensor:
    """``[N, 3, H, W]`` in [0, 1] -> ``[N, h, w, 3]`` uint8 with ``w = width``."""
    H, W = images.shape[-2:]
    h = max(1, round(H * width / W))
    small = torch.nn.functional.interpolate(images.float(), size=(h, width), mode="area")
    return (small.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1)


# ----------------------------------------------------------------------------- the steps
def _load_run(checkpoint: str | Path, overrides) -> _Run:
    """Read the checkpoint, apply the overrides to its config and rebuild its model on the device."""
    path = Path(checkpoint)
    ckpt = read_checkpoint(path)
    cfg = config_from_checkpoint(ckpt["config"], overrides)
    config = config_to_dict(cfg)
    device = select_device(cfg.train.device)
    model_config = {**ckpt["config"], "data": {**ckpt["config"]["data"], "grid": config["data"]["grid"]}}
    model = build_model_from_dict(model_config)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        raise EvalError(
            f"checkpoint {path} does not fit the model its config describes "
            f"({first[0] if first else e}); was it written by another bevkit version?"
        ) from None
    model.to(device).eval()
    stages = [s.name for s in model.view_transform.stages()]
    stages = [n for n in stages if cfg.train.stages is None or n in cfg.train.stages]
    tag = checkpoint_tag(
        ckpt["stage"],
        finished_stage=bool(ckpt["finished_stage"]),
        is_last_stage=bool(stages) and ckpt["stage"] == stages[-1],
        step=ckpt["step"],
    )
    return _Run(path, ckpt, cfg, config, model_config, model, device, tag)


def _validation_data(cfg: RunConfig, progress: bool):
    """The validation split (no augmentation) and its root; checks it has the tasks.

    No reference depth, unless the transform's config reads it at inference (a diagnostic such as
    Splat2BEV's ``oracle_geometry``, which its run notes name)."""
    from bevkit.transforms.registry import get_transform_class

    root, version = resolve_data_root(cfg, progress=progress)
    if not get_transform_class(cfg.transform_name).reads_depth_at_inference(cfg.transform):
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, depth_source="none"))
    dataset = build_dataset(cfg, cfg.data.val_split, train=False, root=root, version=version)
    if len(dataset) == 0:
        raise EvalError(f"split {cfg.data.val_split!r} of {root} has no samples; choose data.val_split")
    if cfg.setting == "pon":
        return dataset, root
    lacking = [t for t in cfg.tasks if t not in dataset[0]["targets"]]
    if lacking:
        raise EvalError(
            f"the dataset at {root} ({version}) has no targets for task(s) {lacking}; choose task= "
            f"among {sorted(dataset[0]['targets'])}"
        )
    return dataset, root


def _collate(cfg: RunConfig):
    return collate_pon if cfg.setting == "pon" else collate_samples


def _progress(cfg: RunConfig, dataset, progress: bool):
    from tqdm.auto import tqdm

    return tqdm(
        total=len(dataset),
        desc=f"eval {cfg.transform_name}",
        unit="sample",
        file=sys.stderr,
        dynamic_ncols=True,
        leave=False,
        disable=not progress,
    )


def _val_loader(cfg: RunConfig, dataset):
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=cfg.data.batch_size,
        shuffle=False,
        num_workers=cfg.data.num_workers,
        collate_fn=_collate(cfg),
    )


def _accumulate(
    run: _Run, dataset, thresholds, preview: _Preview, progress: bool
) -> dict[int, tuple[BEVIoU, BEVCalibration]]:
    """One pass over the split: the IoU and the reliability bins per visibility setting, and the
    preview samples."""
    cfg, tasks = run.cfg, run.cfg.tasks
    visibilities = sorted({1, 2, int(cfg.data.protocol.min_visibility)})
    metrics = {
        v: (BEVIoU(tasks, thresholds=thresholds).to(run.device), BEVCalibration(tasks).to(run.device))
        for v in visibilities
    }
    with _progress(cfg, dataset, progress) as bar, torch.inference_mode():
        for batch in _val_loader(cfg, dataset):
            batch = batch.to(run.device)
            out = run.model(batch)
            preds = {t: {"seg": out.preds[t]["seg"].float()} for t in tasks}
            targets = {t: batch.targets[t] for t in tasks}
            for v, pair in metrics.items():
                for metric in pair:
                    metric.update(preds, targets, min_visibility=v)
            preview.add(batch, preds)
            bar.update(batch.batch_size)
    return metrics


def _accumulate_classes(
    run: _Run, dataset, thresholds, preview: _ClassPreview, progress: bool
) -> dict[float, MultiClassIoU]:
    """PON's setting: one pass over the split, a :class:`MultiClassIoU` per threshold, and the preview."""
    cfg = run.cfg
    metrics = {t: MultiClassIoU(PON_CLASSES, threshold=t).to(run.device) for t in thresholds}
    with _progress(cfg, dataset, progress) as bar, torch.inference_mode():
        for batch in _val_loader(cfg, dataset):
            batch = batch.to(run.device)
            logits = run.model(batch).preds["classes"]["seg"].float()
            for metric in metrics.values():
                metric.update(logits, batch.classes.labels, batch.classes.valid)
            preview.add(batch, logits)
            bar.update(batch.batch_size)
    return metrics


def _class_entries(metrics: dict[float, MultiClassIoU]) -> tuple[dict, dict]:
    """``iou["pon/<class>"]["valid=lidar"]`` for each of PON's 14 classes, and the TP/FP/FN counts."""
    iou, counts = {}, {}
    for k, name in enumerate(PON_CLASSES):
        tally = {
            threshold_key(t): {"tp": int(m.tp[k]), "fp": int(m.fp[k]), "fn": int(m.fn[k])}
            for t, m in metrics.items()
        }
        by_threshold = {key: _iou_or_none(c) for key, c in tally.items()}
        defined = {
            t: by_threshold[threshold_key(t)] for t in metrics if by_threshold[threshold_key(t)] is not None
        }
        best = max(defined, key=lambda t: (defined[t], -abs(t - 0.5))) if defined else None
        entry = {
            "iou@0.5": by_threshold.get(threshold_key(0.5)),
            "iou@0.4": by_threshold.get(threshold_key(0.4)),
            "iou_best": None if best is None else defined[best],
            "best_threshold": best,
            "by_threshold": by_threshold,
        }
        iou[class_task(name)] = {PON_ENTRY: entry}
        counts[class_task(name)] = {PON_ENTRY: tally}
    return iou, counts


def _iou_or_none(c: dict) -> float | None:
    union = c["tp"] + c["fp"] + c["fn"]
    return c["tp"] / union if union > 0 else None


def _iou_entries(metrics: dict[int, tuple[BEVIoU, BEVCalibration]], tasks) -> tuple[dict, dict]:
    """``iou[task]["min_vis=V"]`` (headline entries and every threshold) and the TP/FP/FN counts."""
    iou = {t: {} for t in tasks}
    counts = {t: {} for t in tasks}
    for v, (metric, _) in metrics.items():
        values, tallies = metric.compute(), metric.counts()
        for t in tasks:
            entry = {k: values[t][k] for k in ("iou@0.5", "iou@0.4", "iou_best", "best_threshold")}
            entry["by_threshold"] = {k: x for k, x in values[t].items() if k.startswith("iou@")}
            iou[t][visibility_key(v)] = entry
            counts[t][visibility_key(v)] = tallies[t]
    return iou, counts


def _calibration_entries(metrics: dict[int, tuple[BEVIoU, BEVCalibration]], tasks) -> dict:
    """``calibration[task]["min_vis=V"]``: the reliability bins (:mod:`bevkit.eval.calibration`)."""
    out = {t: {} for t in tasks}
    for v, (_, bins) in metrics.items():
        for t, summary in bins.compute().items():
            out[t][visibility_key(v)] = summary
    return out


def _measure_cost(run: _Run, sample: dict, warmup: int, runs: int, measure_memory: bool, log) -> dict:
    """Latency, peak memory and parameters of the model on one batch-1 sample."""
    one = _collate(run.cfg)([sample]).to(run.device)
    latency = measure_latency(run.model, one, warmup=warmup, runs=runs)
    memory = {"peak_memory_mb": None, "error": "not measured (measure_memory=False)"}
    if measure_memory:
        memory = measure_peak_memory(run.model_config, run.path, one, run.device, model=run.model)
        if memory.get("peak_memory_mb") is None:
            log(f"bevkit eval: peak memory not measured: {memory.get('error')}")
    params, params_by_part = count_parameters(run.model)
    return {
        "params": int(params),
        "params_by_part": params_by_part,
        "latency_ms": float(latency["median_ms"]),
        "latency": latency,
        "peak_memory_mb": memory.get("peak_memory_mb"),
        "memory": memory,
        "device": device_name(run.device),
    }


def _checkpoint_record(run: _Run) -> dict:
    ckpt = run.ckpt
    training = {k: v for k, v in (ckpt.get("protocol") or {}).items() if k != "grid"}
    return {
        "path": str(run.path),
        "stage": ckpt["stage"],
        "step": int(ckpt["step"]),
        "tag": run.tag,
        "finished_stage": bool(ckpt["finished_stage"]),
        "training_protocol": training,
        "training_protocol_key": Protocol.from_dict(training).key() if training else None,
        "bevkit_version": ckpt.get("bevkit_version"),
        # The transform's run notes when it was trained (None in checkpoints before 2026-12-24);
        # "transform_notes" are those of the model as evaluated, which may render on another device.
        "training_notes": ckpt.get("notes"),
    }


def _budget_record(run: _Run, budget: dict | None) -> dict:
    """What set the run's length: ``train.budget``, the steps taken, and what compare measured for it."""
    return {"setting": run.cfg.train.budget, "steps": int(run.ckpt["step"]), **(budget or {})}


def _result(run: _Run, metrics: dict, thresholds, cost: dict, dataset: dict) -> dict:
    """The result dict (schema :data:`~bevkit.eval.results.RESULT_SCHEMA`) up to the run's timing.

    In PON's setting (``setting: "pon"``) the tasks are its 14 classes (``"pon/<class>"``), each
    with one entry, :data:`~bevkit.eval.results.PON_ENTRY`.
    """
    cfg = run.cfg
    pon = cfg.setting == "pon"
    iou, counts = _class_entries(metrics) if pon else _iou_entries(metrics, cfg.tasks)
    # Reliability bins of the BEV tasks (none in PON's setting, whose classes share one head).
    calibration = {} if pon else {"calibration": _calibration_entries(metrics, cfg.tasks)}
    protocol = cfg.data.protocol
    return {
        "schema": RESULT_SCHEMA,
        "setting": cfg.setting,
        "transform": cfg.transform_name,
        "tasks": list(iou) if pon else list(cfg.tasks),
        "iou": iou,
        "counts": counts,
        **calibration,
        "thresholds": list(thresholds),
        "input_size": list(protocol.input_size),
        **cost,
        # What the transform says a reader must know about the run (e.g. distillation OFF).
        "transform_notes": {str(k): str(v) for k, v in run.model.view_transform.run_notes().items()},
        "protocol": {"settings": protocol.as_dict(), "key": protocol.key()},
        "config": {
            "settings": run.config,
            "fingerprint": config_fingerprint(run.config),
            "run_key": run_key(run.config, run.tag),
        },
        "checkpoint": _checkpoint_record(run),
        "code_version": code_version(),
        "dataset": dataset,
        # The machine's speed when its latency was measured: the same VM type differs up to 3x.
        "machine": {**machine_info(run.device), "reference": reference_matmul(run.device)},
    }


# ----------------------------------------------------------------------------- evaluation
def evaluate_checkpoint(
    checkpoint: str | Path | None = None,
    overrides=(),
    *,
    results_dir: str | Path = "results",
    warmup: int = 3,
    runs: int = 10,
    measure_memory: bool = True,
    preview_samples: int = 3,
    thresholds=DEFAULT_THRESHOLDS,
    threshold_rule: str = "fixed",
    budget: dict | None = None,
    progress: bool = True,
    log=None,
) -> Evaluation:
    """Evaluate a checkpoint on the validation split and write its result JSON atomically.

    Args:
        checkpoint: a ``.pt`` written by ``bevkit train``; ``None`` reads ``checkpoint=PATH``
            from ``overrides``.
        overrides: ``KEY=VALUE`` items over the checkpoint's config: ``data.*`` (e.g.
            ``data.root=DIR``, ``data.protocol.input_size=[448,800]``,
            ``data.protocol.min_visibility=1``), ``task=`` (a subset) and ``train.device``.
        results_dir: where the result goes, as ``<transform>-<H>x<W>-<protocol key>-
            <config fingerprint>-<run key>.json`` (:func:`bevkit.eval.results.result_path`).
        warmup, runs: untimed and timed batch-1 forward passes of the latency.
        measure_memory: measure peak memory (on CPU in a subprocess; a few seconds).
        preview_samples: validation samples whose predictions are kept for pictures (0 = none).
        thresholds: IoU thresholds (0.5 and the threshold rule's candidates must be among them).
        threshold_rule: ``"fixed"`` (IoU at 0.5) or ``"best-val"`` (the best of 0.4, 0.45 and 0.5 on
            this split); recorded in the result (``threshold_rule``, ``iou[task][vis]["rule"]``) and
            in its file name when not ``fixed``.
        budget: what ``bevkit compare`` measured to set the run's length (time budget: seconds per
            step, the warm-up); recorded under ``budget`` with ``train.budget`` and the steps taken.
        progress: a progress bar over the validation batches (stderr).
        log: a callable for one-line notices (default: this module's logger, as warnings).

    Returns:
        :class:`Evaluation` with the result dict, its path and the preview path.
    """
    log = log or logger.warning
    if checkpoint is None:
        checkpoint, overrides = split_checkpoint_override(overrides)
        if not checkpoint:
            raise EvalError("no checkpoint given: bevkit eval checkpoint=PATH [data.root=DIR ...]")
    if 0.5 not in tuple(thresholds):
        raise EvalError(f"thresholds {tuple(thresholds)} must include 0.5, the headline IoU threshold")
    lacking = [t for t in THRESHOLD_RULES[check_threshold_rule(threshold_rule)] if t not in tuple(thresholds)]
    if lacking:
        raise EvalError(f"thresholds {tuple(thresholds)} lack {lacking}, which rule {threshold_rule!r} needs")
    run = _load_run(checkpoint, overrides)
    dataset, root = _validation_data(run.cfg, progress)
    pon = run.cfg.setting == "pon"
    preview = _ClassPreview(preview_samples) if pon else _Preview(list(run.cfg.tasks), preview_samples)
    t0 = time.perf_counter()
    if pon:
        metrics = _accumulate_classes(run, dataset, thresholds, preview, progress)
    else:
        metrics = _accumulate(run, dataset, thresholds, preview, progress)
    eval_seconds = time.perf_counter() - t0
    first = dataset[0]
    cost = _measure_cost(run, first, warmup, runs, measure_memory, log)
    path = result_path(results_dir, run.config, run.tag, threshold_rule)
    # A PON sample is one camera, whichever it is (its name is in the preview's sample key).
    camera_names = ["camera"] if pon else (first.get("camera_channels") or dataset.cameras)
    preview_path = preview.save(path.with_suffix(".preview.npz"), camera_names, run.cfg.data.grid)
    result = _result(run, metrics, thresholds, cost, {**dataset.identity(), "root": str(root)})
    result.update(eval_seconds=eval_seconds, preview=preview_path.name if preview_path else None)
    result["budget"] = _budget_record(run, budget)
    result["created"] = utc_now()
    result = apply_threshold_rule(result, threshold_rule)
    write_result(result, path)
    return Evaluation(result=result, path=path, preview=preview_path)
