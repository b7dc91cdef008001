"""The frozen DINO teacher of feature distillation, and its on-disk feature cache.

The teacher is a DINOv2-family ViT (timm's ViT-S/14 layout) with *local* weights, always: there
is no randomly initialised teacher, because one would silently be passed off as DINO. The
weights are either DINOv2's (Meta or timm layout) or bevkit's synthetic stand-in, a ViT
pre-trained on a pretraining world (``bevkit pretrain teacher``, ``docs/pretraining.md``);
the status line says which. Without weights :func:`resolve_teacher` returns ``None`` and
distillation is off, which Splat2BEV reports.

The teacher is frozen, so its feature map of an image never changes: it is computed once and
cached per image, keyed by a hash of the image's 8-bit pixels, its size, the architecture and
the weights file's hash. Each entry is one ``.pt`` file written atomically (``bevkit.io``), so
parallel workers and interrupted runs never leave a half-written one.
Augmented images have new pixels and so new keys; the cache pays off from the second epoch
of a run without augmentation, and across runs.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from bevkit.io import atomic_write, file_sha256
from bevkit.models.imagenet import imagenet_stats

from .monocular import build_vit, load_vit_checkpoint, standin_meta

__all__ = ["DINOTeacher", "default_cache_dir", "resolve_teacher"]


def default_cache_dir() -> Path:
    """``$BEVKIT_CACHE_DIR/dino_teacher``, else ``~/.cache/bevkit/dino_teacher``."""
    root = os.environ.get("BEVKIT_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "bevkit")
    return Path(root) / "dino_teacher"


class DINOTeacher:
    """A frozen DINOv2 ViT whose last-block patch features (final norm applied) are the targets.

    Not an ``nn.Module`` on purpose: it must not be in the student's state dict, optimiser or
    checkpoints. It follows the device of the images it is given.

    Args:
        weights: a local checkpoint (Meta DINOv2, Depth Anything V2 or timm layout, or a synthetic
            stand-in); required.
        preset: the architecture, a :data:`~.monocular.VIT_PRESETS` name (``"vits14"`` for DINOv2).
        cache_dir: folder of the feature cache; None = :func:`default_cache_dir`; ``""`` = no cache.
        input_scale: the teacher sees the images resized by this factor.
    """

    patch = 14

    def __init__(
        self,
        weights: str,
        preset: str = "vits14",
        cache_dir: str | Path | None = None,
        input_scale: float = 1.0,
    ):
        if not weights:
            raise ValueError(
                "DINOTeacher needs local weights (a DINOv2 ViT-S/14 checkpoint); without them "
                "distillation is off, never done against a random teacher"
            )
        self.model = build_vit(preset)
        self.layout = load_vit_checkpoint(self.model, weights)
        self.model.eval().requires_grad_(False)
        self.preset = preset
        self.weights = str(weights)
        self.weights_sha256 = file_sha256(weights)
        self.standin = standin_meta(weights)  # the stand-in's description, None for DINOv2 weights
        self.input_scale = float(input_scale)
        self.channels = self.model.embed_dim
        base = default_cache_dir() if cache_dir is None else (Path(cache_dir) if cache_dir != "" else None)
        self.cache_dir = (
            None if base is None else base / f"{preset}-{self.weights_sha256[:16]}-s{self.input_scale:g}"
        )
        self.hits = 0
        self.misses = 0

    # ------------------------------------------------------------------ features
    @torch.no_grad()
    def compute(self, images: Tensor) -> Tensor:
        """``[M, 3, H, W]`` in [0, 1] -> ``[M, E, ceil(H'/14), ceil(W'/14)]``, ``H' = H * input_scale``."""
        param = next(self.model.parameters())
        if param.device != images.device:
            self.model.to(images.device)
        x = images.float()
        if self.input_scale != 1.0:
            H, W = x.shape[-2:]
            size = (max(14, round(H * self.input_scale)), max(14, round(W * self.input_scale)))
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
        mean, std = imagenet_stats(x.device)
        last = len(self.model.blocks) - 1
        feats = self.model.forward_intermediates(
            (x - mean) / std, indices=[last], norm=True, output_fmt="NCHW", intermediates_only=True
        )[0]
        return feats.float()

    def image_key(self, image: Tensor) -> str:
        """Cache key of one ``[3, H, W]`` image: its 8-bit pixels and size (the teacher is in the folder)."""
        pixels = (image.detach().float().clamp(0, 1) * 255.0).round().to(torch.uint8).cpu().contiguous()
        digest = hashlib.sha256(pixels.numpy().tobytes())
        digest.update(str(tuple(image.shape)).encode())
        return digest.hexdigest()[:32]

    @torch.no_grad()
    def features(self, images: Tensor) -> Tensor:
        """Teacher features of ``[M, 3, H, W]`` images from the cache; misses are computed and stored."""
        if self.cache_dir is None:
            self.misses += images.shape[0]
            return self.compute(images)
        keys = [self.image_key(img) for img in images]
        out: list[Tensor | None] = []
        todo = []
        for i, key in enumerate(keys):
            path = self.cache_dir / key[:2] / f"{key}.pt"
            cached = _read(path)
            out.append(None if cached is None else cached.to(images.device, torch.float32))
            if cached is None:
                todo.append(i)
        self.hits += len(keys) - len(todo)
        self.misses += len(todo)
        if todo:
            fresh = self.compute(images[todo])
            for j, i in enumerate(todo):
                out[i] = fresh[j]
                # float16 halves the cache; DINO features are well within its range.
                _write_atomic(
                    self.cache_dir / keys[i][:2] / f"{keys[i]}.pt", fresh[j].to(torch.float16).cpu()
                )
        return torch.stack(out)  # type: ignore[arg-type]

    def describe(self) -> dict:
        return {
            "preset": self.preset,
            "weights": self.weights,
            "layout": self.layout,
            "weights_sha256": self.weights_sha256,
            "standin_key": (self.standin or {}).get("key"),
            "cache_dir": str(self.cache_dir) if self.cache_dir else None,
        }

    def status(self) -> str:
        """One line naming the teacher: the synthetic stand-in and its key, or DINOv2 and its file."""
        if self.standin is not None:
            return f"on: synthetic stand-in ViT {self.preset} {self.standin.get('key')} from {self.weights}"
        return f"on: DINOv2 {self.preset} teacher from {self.weights} ({self.layout} layout)"


def _read(path: Path) -> Tensor | None:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        return None
    except Exception:  # a corrupt entry (disk full, foreign file) is recomputed, not trusted
        return None


def _write_atomic(path: Path, tensor: Tensor) -> None:
    with atomic_write(path, "wb") as fh:
        torch.save(tensor.clone(), fh)  # a clone: a view would save its whole storage


def resolve_teacher(
    distill: bool, weights: str | None, preset: str, cache_dir: str | None, input_scale: float = 1.0
) -> tuple[DINOTeacher | None, str]:
    """The teacher a run uses and a one-line status: ``(None, reason)`` when distillation is off.

    ``weights`` is a local file or None (``bevkit.config`` resolves ``"auto"`` and ``"synthetic"``
    to the stand-in's file or None before the transform is built).
    """
    if not distill:
        return None, "off: transform.distill=false"
    if not weights:
        return None, (
            "OFF: transform.distill=true but no transform.teacher_weights was given, so L_feat is not "
            "used; give a local DINOv2 ViT-S/14 checkpoint, or transform.teacher_weights=synthetic on a "
            "synthetic world, to distil (no teacher is ever random)"
        )
    teacher = DINOTeacher(weights, preset=preset, cache_dir=cache_dir, input_scale=input_scale)
    return teacher, teacher.status()
