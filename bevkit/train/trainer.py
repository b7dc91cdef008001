"""The trainer behind ``bevkit train``: stages, optimisation, validation, checkpoints, DDP.

One loop serves every transform. A transform's :meth:`stages` decide which modules train,
their learning rates, epoch counts and the objective; the trainer only follows them.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from bevkit.config import (
    PON_TASK,
    ConfigError,
    RunConfig,
    build_dataset,
    build_model,
    config_fingerprint,
    config_to_dict,
    parse_every,
    resolve_data_root,
    resolve_init,
)
from bevkit.data.batch import Batch, collate_samples
from bevkit.data.pon import PON_CLASSES, TABLE_CLASSES
from bevkit.data.pon_dataset import collate_pon
from bevkit.errors import BevkitError
from bevkit.eval.cost import machine_info, reference_matmul
from bevkit.eval.metrics import BEVIoU, MultiClassIoU
from bevkit.io import write_bytes_atomic, write_json_atomic
from bevkit.losses.bev import BEVLossWeights, bev_loss, masked_targets
from bevkit.transforms.base import ViewTransform

from .checkpoint import latest_checkpoint, load_checkpoint, restore_rng_state, rng_state, save_checkpoint
from .distributed import DistInfo, ShardedEpochSampler, cleanup_distributed, init_distributed
from .init_from import initialise_from
from .metrics_log import MetricLogger
from .optim import make_optimizer, make_scheduler
from .stages import apply_frozen_modes, configure_stage, resolve_stages

__all__ = [
    "TrainingDiverged",
    "TrainResult",
    "Trainer",
    "train",
    "seed_everything",
    "compute_loss",
    "MetricLogger",
    "DistInfo",
]

logger = logging.getLogger(__name__)


class TrainingDiverged(BevkitError, RuntimeError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


@dataclass
class TrainResult:
    run_dir: Path
    stages: list[str]
    steps: int
    metrics: dict[str, dict] = field(default_factory=dict)  # stage -> last validation metrics
    checkpoints: dict[str, str] = field(default_factory=dict)  # stage -> checkpoint path
    seconds: float = 0.0
    reports: dict[str, dict] = field(default_factory=dict)  # stage -> the transform's after_stage metrics
    notes: dict[str, str] = field(default_factory=dict)  # the transform's run_notes()
    session: dict = field(default_factory=dict)  # this process's entry of sessions.json (main rank)


def seed_everything(seed: int, deterministic: bool = False) -> None:
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)


def compute_loss(model_out, batch: Batch, objective: str, loss_cfg=None) -> tuple[torch.Tensor, dict]:
    """The stage's objective: ``bev`` (L_BEV, weighted by ``loss_cfg``), ``transform`` (its own) or both.

    In PON's setting (``batch.classes`` set) the BEV part is the multi-class loss of
    ``loss_cfg.multiclass`` over the valid cells (and the transform's ``bev_mask``).
    """
    parts: dict[str, float] = {}
    total = None
    if objective in ("bev", "bev+transform") and batch.classes is not None:
        total = _multiclass_objective(model_out, batch, loss_cfg)
        parts["multiclass"] = float(total.detach())
    elif objective in ("bev", "bev+transform"):
        kwargs = {}
        if loss_cfg is not None:
            kwargs = dict(
                weights=BEVLossWeights(focal=loss_cfg.focal, center=loss_cfg.center, offset=loss_cfg.offset),
                focal_gamma=loss_cfg.focal_gamma,
                focal_alpha=loss_cfg.focal_alpha,
            )
        targets = masked_targets(batch.targets, model_out.transform.bev_mask)
        total, bev_parts = bev_loss(model_out.preds, targets, **kwargs)
        parts.update({k: float(v) for k, v in bev_parts.items()})
    if objective in ("transform", "bev+transform"):
        own = model_out.transform.losses
        if not own:
            raise RuntimeError(
                f"stage objective {objective!r} needs the transform's own losses, but it returned none"
            )
        t = sum(own.values())
        parts.update({k: float(v.detach()) for k, v in own.items()})
        total = t if total is None else total + t
    parts["loss"] = float(total.detach())
    return total, parts


def _multiclass_objective(model_out, batch: Batch, loss_cfg) -> torch.Tensor:
    from bevkit.data.pon import PON_CLASS_WEIGHTS
    from bevkit.losses import multiclass_loss

    valid = batch.classes.valid
    if model_out.transform.bev_mask is not None:
        valid = valid & model_out.transform.bev_mask.bool()
    rule = "pon_bce" if loss_cfg is None else loss_cfg.multiclass
    focal = {} if loss_cfg is None else {"gamma": loss_cfg.focal_gamma, "alpha": loss_cfg.focal_alpha}
    logits = model_out.preds["classes"]["seg"]
    return multiclass_loss(logits, batch.classes.labels, valid, rule, PON_CLASS_WEIGHTS, **focal)


@dataclass
class _Position:
    """Where a run starts: stage index, epoch, batch within the epoch, global step, and the checkpoint."""

    stage: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    step: int = 0
    ckpt: dict | None = None


class Trainer:
    """Runs a :class:`RunConfig`: every selected stage, resumable at any step.

    ``log`` receives the trainer's progress messages; by default they go to the ``bevkit`` logger.
    """

    def __init__(self, cfg: RunConfig, *, log=None):
        self.cfg = cfg
        self.log = log or logger.info

    # ------------------------------------------------------------------ setup
    def _setup(self) -> _Position:
        """Build data, model and stages, and find the resume point; write the run folder only then."""
        cfg = self.cfg
        self.dist, self.device = init_distributed(cfg.train.device)
        torch.set_num_threads(max(1, torch.get_num_threads()))
        seed_everything(cfg.train.seed, cfg.train.deterministic)
        self.run_dir = Path(cfg.train.out_dir or f"runs/{cfg.transform_name}-{cfg.task.replace(',', '+')}")
        self.fingerprint = config_fingerprint(cfg)
        self.checkpoint_every = parse_every(cfg.train.checkpoint_every)
        root, version = resolve_data_root(cfg, progress=cfg.train.progress and self.dist.is_main)
        if self.dist.enabled:
            dist.barrier()
        self.collate = collate_pon if cfg.setting == "pon" else collate_samples
        self.train_set = build_dataset(cfg, cfg.data.train_split, train=True, root=root, version=version)
        self.val_set = build_dataset(cfg, cfg.data.val_split, train=False, root=root, version=version)
        init = resolve_init(cfg, root=root, progress=cfg.train.progress and self.dist.is_main)
        # What the backbone started from goes into config.json and every checkpoint's config (so
        # into every eval result); it is not hashed, so run keys stay those of what was asked for.
        backbone = replace(cfg.model.backbone, init_resolved=init.backbone, init_sha256=init.backbone_sha256)
        self.cfg = cfg = replace(cfg, model=replace(cfg.model, backbone=backbone))
        self.init = dict(init.record)
        self.model = build_model(cfg, init=init).to(self.device)
        self.stages = resolve_stages(self.model.view_transform.stages(), cfg.train)
        self.notes = {str(k): str(v) for k, v in self.model.view_transform.run_notes().items()}
        start = self._resume_position()
        # Everything a user's input can break is built by now: a failed run leaves no stray folder.
        if self.dist.is_main:
            (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
            write_json_atomic(
                self.run_dir / "config.json", json.loads(json.dumps(config_to_dict(cfg), default=str))
            )
            write_json_atomic(self.run_dir / "notes.json", self.notes)
            # A transform logs its own warnings (Splat2BEV: distillation off) once; repeating the
            # notes here would print them twice. They are in notes.json and in every result.
            for key, value in self.notes.items():
                logger.debug("%s %s: %s", cfg.transform_name, key, value)
        self.use_amp = cfg.train.amp == "auto" and self.device.type == "cuda"
        bf16 = self.use_amp and torch.cuda.is_bf16_supported()
        self.amp_dtype = torch.bfloat16 if bf16 else torch.float16
        self.metric_logger = MetricLogger(self.run_dir, self.dist.is_main, cfg.train.tensorboard)
        self._last_save = time.time()
        return start

    def _resume_position(self) -> _Position:
        resume = self._find_resume()
        if resume is None:
            if self.cfg.train.init_from:
                self.init["train.init_from"] = initialise_from(self.model, self.cfg.train.init_from)
            return _Position()
        ckpt = load_checkpoint(
            resume,
            expect_transform=self.cfg.transform_name,
            expect_fingerprint=self.fingerprint,
            map_location=self.device,
        )
        self.model.load_state_dict(ckpt["model"])
        # The run's own checkpoint holds the initialised weights; keep the record of where they came from.
        if "train.init_from" in ckpt.get("init", {}):
            self.init["train.init_from"] = ckpt["init"]["train.init_from"]
        names = [s.name for s in self.stages]
        if ckpt["stage"] not in names:
            raise ConfigError(
                f"checkpoint {resume} is at stage {ckpt['stage']!r}, which this run "
                f"does not include ({names}); pick train.stages to include it"
            )
        pos = _Position(names.index(ckpt["stage"]), ckpt["epoch"], ckpt["batch_in_epoch"], ckpt["step"], ckpt)
        if ckpt["finished_stage"]:
            pos = _Position(pos.stage + 1, 0, 0, pos.step, None)  # the next stage builds a fresh optimiser
        self.log(
            f"resuming from {resume} (stage {names[min(pos.stage, len(names) - 1)]}, "
            f"epoch {pos.epoch}, step {pos.step})"
        )
        return pos

    def _find_resume(self) -> Path | None:
        r = self.cfg.train.resume
        if r == "never":
            return None
        if r == "auto":
            return latest_checkpoint(self.run_dir)
        return Path(r)

    def _loader(
        self, dataset, *, shuffle: bool, epoch: int, start: int, seed_offset: int = 0, whole: bool = False
    ):
        # whole: every sample on this rank (the main rank's end-of-stage report), not its shard.
        rank, world_size = (0, 1) if whole else (self.dist.rank, self.dist.world_size)
        sampler = ShardedEpochSampler(
            len(dataset),
            shuffle=shuffle,
            seed=self.cfg.train.seed + seed_offset,
            rank=rank,
            world_size=world_size,
        )
        sampler.set_epoch(epoch, start)
        # A private generator: worker seeds follow (seed, epoch), and the global RNG is left untouched.
        generator = torch.Generator().manual_seed(self.cfg.train.seed * 7919 + epoch + seed_offset)
        return DataLoader(
            dataset,
            batch_size=self.cfg.data.batch_size,
            sampler=sampler,
            num_workers=self.cfg.data.num_workers,
            collate_fn=self.collate,
            persistent_workers=False,
            pin_memory=self.device.type == "cuda",
            worker_init_fn=_seed_worker,
            generator=generator,
            drop_last=False,
        )

    # --------------------------------------------------------------- training
    def fit(self) -> TrainResult:
        start = self._setup()
        # The clock starts after the set-up: a first run there may generate the world or build
        # the stand-in backbone and teacher (minutes), which are not the run's training time.
        t0 = time.time()
        # A run's minutes mean little without the machine's speed (these VMs differ up to 3x).
        reference_before = reference_matmul(self.device) if self.dist.is_main else None
        result = TrainResult(
            run_dir=self.run_dir,
            stages=[s.name for s in self.stages],
            steps=start.step,
            notes=dict(self.notes),
        )
        self._collect_finished_stages(result, start.stage)
        step = start.step
        try:
            for si in range(start.stage, len(self.stages)):
                here = start if si == start.stage else _Position(si, 0, 0, step, None)
                step = self._run_stage(si, self.stages[si], replace(here, step=step), result)
        finally:
            self.metric_logger.close()
            cleanup_distributed()
        result.steps = step
        result.seconds = time.time() - t0
        if self.dist.is_main:
            result.session = self._record_session(start.step, step, result.seconds, reference_before)
        return result

    def _record_session(self, from_step: int, to_step: int, seconds: float, reference_before) -> dict:
        """Append this process's training to ``sessions.json``: its steps, minutes, machine and
        reference benchmark before and after. A resumed run gets one entry per process that
        trained it to its end (an interrupted or killed process leaves none); a no-op resume none."""
        session = {
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(time.time() - seconds)),
            "from_step": int(from_step),
            "to_step": int(to_step),
            "seconds": round(seconds, 1),
            "machine": machine_info(self.device),
            "reference_before": reference_before,
            "reference_after": reference_matmul(self.device),
        }
        if to_step > from_step:
            path = self.run_dir / "sessions.json"
            write_json_atomic(path, [*_earlier_sessions(path), session])
        return session

    def _collect_finished_stages(self, result: TrainResult, first_stage: int) -> None:
        """Stage checkpoints and metrics of the stages a resumed run finished before."""
        for earlier in self.stages[:first_stage]:
            path = self.run_dir / "checkpoints" / f"stage-{earlier.name}.pt"
            if path.is_file():
                result.checkpoints[earlier.name] = str(path)
                saved = torch.load(path, map_location="cpu", weights_only=True)
                result.metrics[earlier.name] = saved.get("metrics", {})

    def _stage_optimisation(self, stage, ckpt):
        """The stage's optimiser, schedule and gradient scaler, restored from ``ckpt`` when resuming."""
        optimizer = make_optimizer(configure_stage(self.model, stage), self.cfg.train)
        scheduler = make_scheduler(optimizer, self.cfg.train, stage.epochs * self._steps_per_epoch())
        scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp and self.amp_dtype == torch.float16)
        if ckpt is not None:
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            if ckpt.get("scaler"):
                scaler.load_state_dict(ckpt["scaler"])
            restore_rng_state(ckpt["rng"])
        return optimizer, scheduler, scaler

    def _run_stage(self, si, stage, start: _Position, result: TrainResult) -> int:
        opt = self._stage_optimisation(stage, start.ckpt)
        train_model = self.model
        if self.dist.enabled:
            train_model = torch.nn.parallel.DistributedDataParallel(
                self.model,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=True,
            )
        steps_per_epoch = self._steps_per_epoch()
        state = {"stage": stage, "stage_index": si, "step": start.step, "metrics": {}, "opt": opt}
        self.log(
            f"stage {si + 1}/{len(self.stages)} '{stage.name}': {stage.epochs} epochs x "
            f"{steps_per_epoch} steps, objective {stage.objective}, trainable {', '.join(stage.trainable)}"
        )
        step = start.step
        for epoch in range(start.epoch, stage.epochs):
            skip = start.batch_in_epoch if epoch == start.epoch else 0
            try:
                step = self._train_epoch(train_model, epoch, skip, step, steps_per_epoch, state)
            except KeyboardInterrupt:
                path = self._save(
                    state,
                    state["epoch"],
                    state["batch_in_epoch"],
                    state["step"],
                    finished=False,
                    rng=state.get("rng"),
                    buffers=state.get("buffers"),
                )
                self.log(f"interrupted; checkpoint saved to {path}. Run the same command to resume.")
                raise
            self._end_epoch(state, epoch, step, result)
        result.metrics[stage.name] = state["metrics"]
        return step

    def _end_epoch(self, state: dict, epoch: int, step: int, result: TrainResult) -> None:
        """Validate (when due), the transform's end-of-stage report, and the epoch's checkpoint."""
        stage = state["stage"]
        finished = epoch + 1 == stage.epochs
        # A stage that does not train on L_BEV (Splat2BEV's pretrain) leaves the heads as they
        # were, so its IoU would say nothing; its after_stage report is what counts.
        every = self.cfg.train.val_every
        if stage.trains_bev and (finished or (every and (epoch + 1) % every == 0)):
            state["metrics"] = self.validate(stage.name, epoch, step)
        if finished:
            result.reports[stage.name] = self.after_stage(stage.name, epoch, step)
        path = self._save(state, epoch + 1, 0, step, finished=finished)
        if finished and self.dist.is_main:
            stage_path = path.with_name(f"stage-{stage.name}.pt")
            write_bytes_atomic(stage_path, path.read_bytes())
            result.checkpoints[stage.name] = str(stage_path)

    def _steps_per_epoch(self) -> int:
        n = -(-len(self.train_set) // self.dist.world_size)
        steps = max(1, n // (self.cfg.data.batch_size * self.cfg.train.accumulate))
        if self.cfg.train.max_steps_per_epoch:
            steps = min(steps, self.cfg.train.max_steps_per_epoch)
        return steps

    def _progress_bar(self, stage, epoch: int, skip: int, steps_per_epoch: int):
        if not (self.cfg.train.progress and self.dist.is_main):
            return None
        from tqdm.auto import tqdm

        return tqdm(
            total=steps_per_epoch,
            initial=skip // self.cfg.train.accumulate,
            desc=f"{stage.name} {epoch + 1}/{stage.epochs}",
            unit="step",
            dynamic_ncols=True,
            file=sys.stderr,
        )

    def _train_epoch(self, train_model, epoch, skip, step, steps_per_epoch, state) -> int:
        cfg, stage = self.cfg, state["stage"]
        optimizer, scheduler, scaler = state["opt"]
        train_model.train()
        apply_frozen_modes(self.model)
        loader = self._loader(
            self.train_set,
            shuffle=True,
            epoch=epoch + 1000 * state["stage_index"],
            start=skip * cfg.data.batch_size,
        )
        bar = self._progress_bar(stage, epoch, skip, steps_per_epoch)
        state.update(epoch=epoch, batch_in_epoch=skip, step=step)
        t_start, n_samples = time.time(), 0
        accum = cfg.train.accumulate
        optimizer.zero_grad(set_to_none=True)
        for i, batch in enumerate(loader, start=skip):
            if i >= steps_per_epoch * accum:
                break
            batch = batch.to(self.device, non_blocking=True)
            if (i - skip) % accum == 0:
                # An interrupt mid-step resumes this step as if it never started: same randomness,
                # and batch-norm statistics from before its forward pass.
                state["rng"] = rng_state()
                state["buffers"] = {k: b.detach().clone() for k, b in self.model.named_buffers()}
            parts = self._forward_backward(train_model, batch, stage, epoch, step, scaler, accum)
            n_samples += batch.batch_size * self.dist.world_size
            if (i + 1) % accum != 0 and i + 1 < steps_per_epoch * accum:
                continue
            parts["grad_norm"] = self._optimiser_step(optimizer, scheduler, scaler)
            step += 1
            state.update(batch_in_epoch=i + 1, step=step)
            if bar is not None:
                bar.update(1)
                rate = n_samples / max(time.time() - t_start, 1e-9)
                bar.set_postfix(loss=f"{parts['loss']:.4f}", samples_s=f"{rate:.2f}")
            self._after_step(state, epoch, i + 1, step, parts, optimizer)
        if bar is not None:
            bar.close()
        return step

    def _forward_backward(self, train_model, batch, stage, epoch, step, scaler, accum) -> dict:
        # A stage without L_BEV (Splat2BEV's pretrain) needs no BEV: skipping the splat, the encoder
        # and the heads saves about a quarter of its step (docs/splat2bev.md, Benchmarks).
        with torch.autocast(self.device.type, dtype=self.amp_dtype, enabled=self.use_amp):
            out = train_model(batch, decode=stage.trains_bev)
            loss, parts = compute_loss(out, batch, stage.objective, self.cfg.loss)
        if not math.isfinite(parts["loss"]):
            last = latest_checkpoint(self.run_dir)
            raise TrainingDiverged(
                f"loss became {parts['loss']} at stage '{stage.name}' epoch {epoch + 1} step {step}; "
                f"stopped without saving this state. Last good checkpoint: {last or 'none yet'}. "
                "Try a lower train.lr or train.grad_clip, or check the data."
            )
        scaler.scale(loss / accum).backward()
        return parts

    def _optimiser_step(self, optimizer, scheduler, scaler) -> float:
        scaler.unscale_(optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for g in optimizer.param_groups for p in g["params"]], self.cfg.train.grad_clip
        )
        scaler.step(optimizer)
        scaler.update()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        return float(grad_norm)

    def _after_step(
        self, state: dict, epoch: int, batch_in_epoch: int, step: int, parts: dict, optimizer
    ) -> None:
        """Per-step logging, the step-interval checkpoint and the transform's pictures, when due."""
        cfg = self.cfg
        if step % cfg.train.log_every == 0:
            self.metric_logger.log(
                state["stage"].name, epoch, step, "train", {**parts, "lr": optimizer.param_groups[0]["lr"]}
            )
        if self._checkpoint_due(step):
            # Saved between steps: the weights, optimiser and RNG are exactly those the next step starts from.
            self._save(state, epoch, batch_in_epoch, step, finished=False)
        if cfg.train.pictures_every and step % cfg.train.pictures_every == 0:
            self.step_pictures(state["stage"].name, step)

    def _checkpoint_due(self, step: int) -> bool:
        kind, every = self.checkpoint_every
        if kind == "steps":
            return step % every == 0
        if kind == "off":
            return False
        due = time.time() - self._last_save >= every * 60
        if self.dist.enabled:  # every rank must agree, or the save's barrier would hang
            flag = torch.tensor([int(due)], device=self.device)
            dist.broadcast(flag, 0)
            due = bool(flag.item())
        return due

    # ------------------------------------------------------------- evaluation
    @torch.no_grad()
    def validate(self, stage_name: str, epoch: int, step: int) -> dict:
        """IoU over the validation split, summed across ranks."""
        self.model.eval()
        pon = self.cfg.setting == "pon"
        metric = (MultiClassIoU(PON_CLASSES) if pon else BEVIoU(self.cfg.tasks)).to(self.device)
        loader = self._loader(self.val_set, shuffle=False, epoch=0, start=0)
        seen = set()
        for batch in loader:
            batch = batch.to(self.device)
            # The sampler pads by wrap-around; count each item once on this rank.
            keep = [j for j, key in enumerate(batch.keys) if key not in seen]
            seen.update(batch.keys)
            if not keep:
                continue
            with torch.autocast(self.device.type, dtype=self.amp_dtype, enabled=self.use_amp):
                out = self.model(batch)
            if pon:
                classes = batch.classes.index(keep)
                metric.update(out.preds["classes"]["seg"][keep].float(), classes.labels, classes.valid)
                continue
            preds = {t: {k: v[keep].float() for k, v in p.items()} for t, p in out.preds.items()}
            targets = {t: _index_targets(tt, keep) for t, tt in batch.targets.items()}
            metric.update(preds, targets)
        values = _multiclass_values(metric) if pon else metric.compute()
        flat = {f"{task}/{k}": float(v) for task, d in values.items() for k, v in d.items()}
        self.metric_logger.log(stage_name, epoch, step, "val", flat)
        if self.dist.is_main:
            msg = ", ".join(f"{t} IoU@0.5 {100 * d['iou@0.5']:.1f}" for t, d in values.items())
            self.log(f"val after {stage_name} epoch {epoch + 1}: {msg}")
        self._back_to_training()
        return values

    def _back_to_training(self) -> None:
        self.model.train()
        apply_frozen_modes(self.model)

    def after_stage(self, stage_name: str, epoch: int, step: int) -> dict[str, float]:
        """The transform's end-of-stage report on the whole validation split (main rank only).

        Its metrics are logged like validation metrics; its pictures go to ``<run_dir>/pictures``.
        """
        transform = self.model.view_transform
        if not self.dist.is_main or type(transform).after_stage is ViewTransform.after_stage:
            return {}
        loader = self._loader(self.val_set, shuffle=False, epoch=0, start=0, whole=True)
        pictures = self.run_dir / "pictures"
        try:
            batches = (b.to(self.device) for b in loader)
            values = transform.after_stage(stage_name, self.model, batches, pictures)
        finally:
            self._back_to_training()
        values = {str(k): float(v) for k, v in (values or {}).items()}
        if values:
            self.metric_logger.log(stage_name, epoch, step, "val", values)
            shown = ", ".join(f"{k} {v:.3g}" for k, v in values.items())
            self.log(f"{self.cfg.transform_name} after {stage_name}: {shown}")
        if pictures.is_dir():
            self.log(f"pictures after {stage_name} in {pictures}")
        return values

    @torch.no_grad()
    def step_pictures(self, stage_name: str, step: int) -> list[Path]:
        """The transform's pictures of the first validation batch, mid-stage (``train.pictures_every``)."""
        transform = self.model.view_transform
        if not self.dist.is_main or type(transform).pictures is ViewTransform.pictures:
            return []
        # The first validation samples directly: a DataLoader would start its workers for one batch.
        first = range(min(self.cfg.data.batch_size, len(self.val_set)))
        batch = self.collate([self.val_set[i] for i in first])
        out_dir = self.run_dir / "pictures" / stage_name / f"step-{step:06d}"
        self.model.eval()
        try:
            paths = list(transform.pictures(self.model, batch.to(self.device), out_dir) or [])
        finally:
            self._back_to_training()
        if paths:
            self.log(f"pictures at step {step} in {out_dir}")
        return paths

    # ------------------------------------------------------------ checkpoints
    def _save(self, state: dict, epoch, batch_in_epoch, step, *, finished, rng=None, buffers=None) -> Path:
        path = self.run_dir / "checkpoints" / "last.pt"
        optimizer, scheduler, scaler = state["opt"]
        stage = state["stage"]
        if self.dist.is_main:
            save_checkpoint(
                path,
                {
                    "transform": self.cfg.transform_name,
                    "config": config_to_dict(self.cfg),
                    "fingerprint": self.fingerprint,
                    "protocol": {**self.cfg.data.protocol.as_dict(), "grid": self.cfg.data.grid.as_dict()},
                    "stage": stage.name,
                    "stage_index": state["stage_index"],
                    "epoch": epoch,
                    "batch_in_epoch": batch_in_epoch,
                    "step": step,
                    "finished_stage": finished,
                    # What the pre-trained parts started from: {"model.backbone": "synthetic:<key>", ...}
                    "init": dict(self.init),
                    # The transform's run notes (the rasteriser, ...): eval results record the training's.
                    "notes": dict(self.notes),
                    "model": _with_buffers(self.model.state_dict(), buffers),
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "scaler": scaler.state_dict() if scaler.is_enabled() else {},
                    "rng": rng if rng is not None else rng_state(),
                    "metrics": _plain(state["metrics"]),
                },
            )
        if self.dist.enabled:
            dist.barrier()
        self._last_save = time.time()
        return path


def _earlier_sessions(path: Path) -> list:
    """The entries of an existing ``sessions.json``; an unreadable one is set aside, not lost."""
    if not path.is_file():
        return []
    try:
        earlier = json.loads(path.read_text())
        if isinstance(earlier, list):
            return earlier
    except (OSError, ValueError):
        pass
    kept = path.with_suffix(".json.unreadable")
    path.replace(kept)
    logger.warning("%s is not a JSON list; kept as %s, a new one started", path, kept)
    return []


def _with_buffers(state: dict, buffers: dict | None) -> dict:
    # Non-persistent buffers (normalisation constants) are not part of a state dict.
    return {**state, **{k: v for k, v in (buffers or {}).items() if k in state}}


def _multiclass_values(metric: MultiClassIoU) -> dict[str, dict[str, float]]:
    """``{"pon": {"iou@0.5": mean over the paper's 11 classes, "<class>": IoU, ...}}`` (NaN for undefined)."""
    ious = metric.compute()
    return {PON_TASK: {"iou@0.5": metric.mean(TABLE_CLASSES), **ious}}


def _index_targets(t, keep):
    return replace(
        t, **{name: getattr(t, name)[keep] for name in ("seg", "visibility", "center", "offset", "valid")}
    )


def _plain(metrics: dict) -> dict:
    return json.loads(json.dumps(metrics, default=float))


def _seed_worker(worker_id: int) -> None:
    import random

    import numpy as np

    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def train(cfg: RunConfig) -> TrainResult:
    """Run ``bevkit train`` for a config (the CLI's entry point)."""
    return Trainer(cfg).fit()
