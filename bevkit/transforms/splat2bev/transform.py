"""Splat2BEV (Lu et al.): reconstruct the scene as 3D Gaussians, splat them top-down into BEV features.

Forward pass: the :class:`~.generator.GaussianGenerator` turns the surround images (plus the shared
backbone's features) into Gaussians in the ego frame; :func:`~.bev_splat.ortho_bev_splat` rasterises
their features (plus alpha, optionally height and colour) through the orthographic BEV camera;
the result goes to the shared BEV encoder and heads.

Pre-training: the same Gaussians are rendered back into the input views and compared with the
images (``L_render``), the reference depth (``L_depth``: L1 + SILog) and, when a teacher is
given, the frozen DINO features (``L_feat``). The weighted terms are returned in
``TransformOutput.losses`` under ``recon/...``.

When the losses are computed (``transform.reconstruction``):

* ``"auto"`` (default): when grad is enabled and ``view_transform.reconstruction_head`` trains,
  which :meth:`Splat2BEVTransform.stages` makes true in ``pretrain`` only. The ``head`` and
  ``joint`` stages (objective ``bev``) and evaluation skip the re-rendering.
* ``"always"``: whenever grad is enabled; ``"never"``: not at all.

What changes what a run means (distillation off, no reference depth) is logged once as a warning
through :mod:`logging`; :meth:`Splat2BEVTransform.run_notes` records it with the results.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from pathlib import Path

import torch
from einops import rearrange
from torch import Tensor, nn

from bevkit.errors import UserInputError
from bevkit.geometry import BEVGrid
from bevkit.losses.reconstruction import ReconstructionLossWeights, gaussian_depth_loss, reconstruction_losses
from bevkit.render import backend_note

from ..base import Stage, TransformInputs, TransformOutput, ViewTransform
from .bev_splat import bev_channel_names, ortho_bev_splat
from .config import Splat2BEVConfig
from .gaussians import Gaussians, footprint_note, gaussian_grid_cameras, grid_reference_depth
from .generator import GaussianGenerator
from .monocular import patch_features_at_pixels
from .report import config_oracle_gaussians, reconstruction_report
from .rerender import ViewRenders, reference_depth, reference_views, render_input_views
from .teacher import DINOTeacher, resolve_teacher

__all__ = ["Splat2BEVTransform", "ReconstructionHead"]

logger = logging.getLogger(__name__)
# Notices already logged in this process: a run that builds the model twice (train, then eval) says it once.
_logged_notices: set[str] = set()


def log_notice_once(message: str) -> None:
    """Log ``message`` as a warning, unless this process already did."""
    if message not in _logged_notices:
        _logged_notices.add(message)
        logger.warning(message)


def perturbed_depth(depth: Tensor, scale: float, noise: float) -> Tensor:
    """``depth * scale * exp(noise * N(0, 1))``, a fresh draw per pixel (``depth`` itself at 1 and 0)."""
    if scale == 1 and not noise:
        return depth
    out = depth * scale
    return out * torch.exp(noise * torch.randn_like(out)) if noise else out


class ReconstructionHead(nn.Module):
    """What only the reconstruction losses use: the background colour of the re-rendered views and
    the 1 x 1 decoder from the ``C`` Gaussian features to the teacher's ``E`` channels.

    The decoder is there only with a teacher (``teacher_channels > 0``). Its existence is also what
    tells ``reconstruction="auto"`` that pre-training is running (it trains in ``pretrain`` only).
    """

    def __init__(self, feature_dim: int, teacher_channels: int = 0):
        super().__init__()
        self.background_logit = nn.Parameter(torch.zeros(3))  # sigmoid(0) = mid grey
        self.decoder = nn.Conv2d(feature_dim, teacher_channels, 1) if teacher_channels else None

    @property
    def background(self) -> Tensor:
        return torch.sigmoid(self.background_logit)

    def decode(self, features: Tensor) -> Tensor:
        """``[V, C, h, w]`` rendered features -> ``[V, E, h, w]`` in the teacher's space."""
        if self.decoder is None:
            raise RuntimeError("ReconstructionHead has no feature decoder: distillation is off")
        return self.decoder(features)


class Splat2BEVTransform(ViewTransform):
    """Splat2BEV: Gaussians from the images, rasterised top-down into BEV features.

    Built as ``Splat2BEVTransform(config, in_channels=C_backbone, grid=grid)``. Input
    :class:`TransformInputs` with ``images [B, N, 3, H, W]`` (needed), ``features [B, N, C, h, w]``
    (fed to the generator's U-Net when ``use_backbone_features``), and ``depth``/``depth_valid``
    ``[B, N, 1, H, W]`` for the depth losses. Output ``bev [B, C + extras, X, Y]`` (bev).

    Children: ``generator`` (``multiview``, ``monocular``, ``unet``, ``heads``) and
    ``reconstruction_head``. The DINO teacher is not a child: it is frozen and never checkpointed.
    """

    name = "splat2bev"
    description = "Splat2BEV: 3D Gaussians from the images, rasterised top-down into BEV features"
    # No public URL was available to us; the title identifies the paper.
    paper_url = (
        "Lu et al., Reconstruction Matters: Learning Geometry-Aligned BEV Representation through "
        "3D Gaussian Splatting"
    )
    Config = Splat2BEVConfig
    needs_images = True
    wants_reference_depth = True  # L_depth: exact depth on the synthetic world, lidar on nuScenes
    results_stale_before = (
        "2026-12-24T00:00:00+00:00",
        "its generator used the pixel footprint whatever transform.scale_footprint said",
    )

    def __init__(self, config=None, *, in_channels: int, grid: BEVGrid) -> None:
        super().__init__(config, in_channels=in_channels, grid=grid)
        # bevkit.config resolves the stand-in weight fields to files; built directly, "auto" is none.
        self.config = self.config.without_standins()
        c: Splat2BEVConfig = self.config
        self.generator = GaussianGenerator(c, backbone_channels=in_channels if c.use_backbone_features else 0)
        self.teacher: DINOTeacher | None
        self.teacher, self.distillation = resolve_teacher(
            c.distill, c.teacher_weights, c.teacher_preset, c.teacher_cache_dir
        )
        self.reconstruction_head = ReconstructionHead(
            c.feature_dim, self.teacher.channels if self.teacher else 0
        )
        self.loss_weights = ReconstructionLossWeights(
            c.loss_render, c.loss_depth_l1, c.loss_depth_silog, c.loss_feat, c.loss_gaussian_depth
        )
        self.bev_channels = bev_channel_names(
            c.feature_dim,
            opacity=c.bev_opacity_channel,
            height=c.bev_height_channel,
            colour=c.bev_colour_channel,
        )
        self.out_channels = len(self.bev_channels)
        self._warned_no_depth = False
        if c.distill and self.teacher is None:
            log_notice_once(f"Splat2BEV: feature distillation is {self.distillation}")

    # ------------------------------------------------------------------ schedule
    def stages(self) -> list[Stage]:
        """``pretrain`` (generator on the reconstruction losses), ``head`` (BEV encoder + heads on
        L_BEV, generator frozen), ``joint`` (everything on L_BEV)."""
        c: Splat2BEVConfig = self.config
        generator = (
            ("backbone", "view_transform.generator")
            if c.use_backbone_features
            else ("view_transform.generator",)
        )
        mono_lr = (
            {} if self.monocular_lr is None else {"view_transform.generator.monocular": self.monocular_lr}
        )
        # Longest prefix wins (Stage.lr_for), so the monocular rate overrides the generator's.
        generator_lr = {} if c.joint_generator_lr is None else dict.fromkeys(generator, c.joint_generator_lr)
        return [
            Stage(
                "pretrain",
                trainable=(*generator, "view_transform.reconstruction_head"),
                lr={**mono_lr, "default": c.pretrain_lr},
                epochs=c.pretrain_epochs,
                objective="transform",
            ),
            Stage(
                "head",
                trainable=("bev_encoder", "heads"),
                lr={"default": c.head_lr},
                epochs=c.head_epochs,
                objective="bev",
            ),
            Stage(
                "joint",
                trainable=(*generator, "bev_encoder", "heads"),
                lr={**generator_lr, **mono_lr, "default": c.joint_lr},
                epochs=c.joint_epochs,
                objective="bev",
            ),
        ]

    @property
    def monocular_lr(self) -> float | None:
        """The monocular branch's lr in ``pretrain`` and ``joint``; None = the stage's default lr."""
        c: Splat2BEVConfig = self.config
        if c.monocular_lr is not None:
            return c.monocular_lr
        return 2e-6 if c.monocular_weights else None

    def run_notes(self) -> dict[str, str]:
        """What a results file must record about this run: distillation, teacher, weights and rasteriser."""
        c: Splat2BEVConfig = self.config
        monocular = self.generator.monocular
        if monocular.weights_meta is not None:
            key = monocular.weights_meta.get("key")
            mono = f"synthetic stand-in ViT {c.monocular_preset} {key} from {c.monocular_weights}"
        elif c.monocular_weights:
            mono = f"{c.monocular_weights} ({monocular.weights_layout})"
        else:
            mono = "none: random initialisation"
        notes = {
            "distillation": self.distillation,
            "monocular_weights": mono,
            "bev_camera_height_m": f"{c.bev_camera_height:g}",
            "gaussian_scales": footprint_note(c.scale_footprint, c.scale_max_stretch),
            "rasteriser": backend_note(c.render_backend, next(self.parameters()).device),
        }
        if self.teacher is not None:
            notes["teacher_sha256"] = self.teacher.weights_sha256
        if c.loss_gaussian_depth:
            notes["gaussian_depth_loss"] = (
                f"NOT THE PAPER'S: the depth terms also on each Gaussian's own depth, weight "
                f"{c.loss_gaussian_depth:g}"
            )
        if c.oracle_geometry:
            notes["geometry"] = (
                "ORACLE (diagnostic, not the method): every Gaussian at the reference depth with the "
                "scale rule's middle scale; opacities, colours and features from the generator"
            )
            if c.oracle_depth_scale != 1 or c.oracle_depth_noise:
                notes["geometry"] += (
                    f"; that depth times {c.oracle_depth_scale:g} and a log-normal error of sigma "
                    f"{c.oracle_depth_noise:g} per Gaussian"
                )
        return notes

    @classmethod
    def reads_depth_at_inference(cls, config) -> bool:
        """``transform.oracle_geometry`` places the Gaussians at the reference depth, in evaluation too."""
        return bool(cls.make_config(config).oracle_geometry)

    def after_stage(
        self,
        stage_name: str,
        model,
        batches,
        out_dir=None,
        *,
        max_batches: int | None = None,
        camera_names: list[str] | None = None,
    ) -> dict[str, float]:
        """What to report when a stage ends (for the trainer to call; it knows no Splat2BEV specifics).

        After ``pretrain`` it returns the validation PSNR of the re-rendered views and depth
        AbsRel / delta < 1.25 (``recon/psnr``, ``recon/abs_rel``, ``recon/delta1``), the AbsRel and
        signed bias of the Gaussians' own depths (``recon/gaussian_abs_rel``, ``recon/gaussian_bias``:
        what the BEV splat uses), and the share of
        ground-truth vehicle (and pedestrian) cells the top-down splat covers, of the generator's
        Gaussians and of oracle ones at the reference depth (``recon/vehicle_coverage``,
        ``recon/vehicle_coverage_oracle``, ``recon/pedestrian_coverage``, ...; :mod:`.report`);
        after every stage it saves :meth:`pictures` of the first batch under ``out_dir/<stage>/``
        when given.

        Args:
            stage_name: the stage that just ended.
            model: the ``BEVModel`` holding this transform.
            batches: validation :class:`~bevkit.data.batch.Batch` es (an iterable, read once).
            out_dir: folder of the pictures, or None for none.
            max_batches: stop after this many batches.
            camera_names: titles of the views in the pictures.
        """
        device = next(model.parameters()).device
        batches = iter(batches)
        first = next(batches, None)
        if first is None:
            return {}
        metrics: dict[str, float] = {}
        if stage_name == "pretrain":
            values = reconstruction_report(
                model, itertools.chain([first], batches), device=device, max_batches=max_batches
            )
            metrics = {f"recon/{k}": v for k, v in values.items()}
        if out_dir is not None:
            self.pictures(model, first, Path(out_dir) / stage_name, camera_names=camera_names)
        return metrics

    def pictures(self, model, batch, out_dir: Path, *, camera_names: list[str] | None = None) -> list[Path]:
        """``reconstruction.png`` (every input view beside its re-render, rendered and reference depth)
        and ``bev.png`` (the top-down colour splat, opacity, PCA of the projected and of the encoded
        BEV features, the first task's target) of the first sample of ``batch``, under ``out_dir``.

        Called at the end of every stage (:meth:`after_stage`) and, by the trainer, every
        ``train.pictures_every`` steps. ``model`` is the ``BEVModel`` holding this transform; it is
        run in eval mode without grad, and its training mode is restored.
        """
        from .pictures import save_pictures

        device = next(model.parameters()).device
        return save_pictures(model, batch.to(device), Path(out_dir), camera_names=camera_names)

    # ------------------------------------------------------------------ forward
    def wants_reconstruction(self) -> bool:
        """Whether this forward pass computes the reconstruction losses (see the module docstring)."""
        mode = self.config.reconstruction
        if mode == "never" or not torch.is_grad_enabled():
            return False
        if mode == "always":
            return True
        return any(p.requires_grad for p in self.reconstruction_head.parameters())

    def generate(self, inputs: TransformInputs) -> tuple[Gaussians, dict[str, Tensor]]:
        """The Gaussians of a batch (ego frame) and the generator's diagnostics.

        With ``oracle_geometry`` they are moved to the reference depth (:meth:`with_oracle_geometry`),
        so the BEV splat, the re-rendered views, the end-of-stage report and the pictures all show
        the Gaussians the run uses.
        """
        self.check_inputs(inputs)
        c: Splat2BEVConfig = self.config
        gaussians, diag = self.generator(
            inputs.images, inputs.image_cameras, inputs.features if c.use_backbone_features else None
        )
        if c.oracle_geometry:
            gaussians = self.with_oracle_geometry(gaussians, inputs)
        return gaussians, diag

    def splat_bev(self, gaussians: Gaussians) -> Tensor:
        """``[B, out_channels, X, Y]`` (bev): the orthographic splat."""
        c: Splat2BEVConfig = self.config
        return ortho_bev_splat(
            gaussians,
            self.grid,
            c.bev_camera_height,
            opacity=c.bev_opacity_channel,
            height=c.bev_height_channel,
            colour=c.bev_colour_channel,
            backend=c.render_backend,
        )

    def with_oracle_geometry(self, gaussians: Gaussians, inputs: TransformInputs) -> Gaussians:
        """``gaussians`` with the means, covariances and depth of the oracle Gaussians at the
        reference depth (ego); opacity is the generator's, zeroed where there is no depth."""
        if inputs.depth is None or inputs.depth_valid is None:
            raise UserInputError(
                "transform.oracle_geometry=true needs reference depth in the batch: set "
                "data.depth_source=exact (synthetic world) or dir:<path>"
            )
        depth = perturbed_depth(inputs.depth, self.config.oracle_depth_scale, self.config.oracle_depth_noise)
        oracle = config_oracle_gaussians(depth, inputs.depth_valid, inputs.image_cameras, self.config)
        dtype = gaussians.means.dtype
        return dataclasses.replace(
            gaussians,
            means=oracle.means.to(dtype),
            covariances=oracle.covariances.to(dtype),
            opacities=gaussians.opacities * oracle.opacities.to(dtype),
            depth=oracle.depth.to(dtype),
        )

    def forward(self, inputs: TransformInputs) -> TransformOutput:
        gaussians, diag = self.generate(inputs)
        bev = self.splat_bev(gaussians) if inputs.bev_wanted else None
        aux = {"gaussian_depth": gaussians.depth, "seen": diag["seen"]}
        losses: dict[str, Tensor] = {}
        if self.wants_reconstruction():
            renders = self.render_views(gaussians, inputs)
            losses = self.reconstruction_losses(renders, inputs)
            losses.update(self.gaussian_depth_losses(gaussians, inputs))
        return TransformOutput(bev=bev, aux=aux, losses=losses)

    # ------------------------------------------------------------------ reconstruction
    def render_views(
        self, gaussians: Gaussians, inputs: TransformInputs, *, features: bool | None = None
    ) -> ViewRenders:
        """Render the Gaussians into the input views at ``1 / render_stride`` (features when distilling)."""
        c: Splat2BEVConfig = self.config
        want_features = self.teacher is not None if features is None else features
        return render_input_views(
            gaussians,
            inputs.image_cameras,
            c.render_stride,
            background=self.reconstruction_head.background,
            features=want_features,
            backend=c.render_backend,
        )

    def teacher_targets(self, images: Tensor, out_hw: tuple[int, int]) -> Tensor:
        """``[B, N, 3, H, W]`` -> ``[B * N, E, h, w]`` teacher features at the render pixels (cached)."""
        if self.teacher is None:
            raise RuntimeError(f"no teacher: distillation is {self.distillation}")
        flat = rearrange(images, "b n c h w -> (b n) c h w")
        feats = self.teacher.features(flat)
        H, W = flat.shape[-2:]
        scale = self.teacher.input_scale
        size = (max(14, round(H * scale)), max(14, round(W * scale))) if scale != 1.0 else (H, W)
        return patch_features_at_pixels(feats, DINOTeacher.patch, size, out_hw)

    def reconstruction_losses(self, renders: ViewRenders, inputs: TransformInputs) -> dict[str, Tensor]:
        """The weighted ``recon/render``, ``recon/depth_l1``, ``recon/depth_silog``, ``recon/feat`` terms."""
        c: Splat2BEVConfig = self.config
        target = reference_views(inputs.images, c.render_stride)
        ref = valid = None
        if inputs.depth is not None:
            if inputs.depth_valid is None:
                raise ValueError("TransformInputs.depth is given without depth_valid; give both")
            ref, valid = reference_depth(inputs.depth, inputs.depth_valid, c.render_stride, c.depth_min_valid)
        elif not self._warned_no_depth:
            self._warned_no_depth = True
            logger.warning(
                "Splat2BEV pre-training got no reference depth, so L_depth is off; set "
                "data.depth_source=exact (synthetic world), lidar or dir:<path>"
            )
        teacher = student = None
        if self.teacher is not None:
            teacher = self.teacher_targets(inputs.images, tuple(renders.colour.shape[-2:]))
            student = self.reconstruction_head.decode(renders.features)
        terms = reconstruction_losses(
            renders.colour, target, renders.depth, ref, valid, student, teacher, self.loss_weights
        )
        return {f"recon/{k}": v for k, v in terms.items()}

    def gaussian_depth_losses(self, gaussians: Gaussians, inputs: TransformInputs) -> dict[str, Tensor]:
        """``{"recon/gaussian_depth": ...}`` when ``loss_gaussian_depth`` > 0 and the batch has
        reference depth (not the paper's; see :func:`~bevkit.losses.reconstruction.gaussian_depth_loss`)."""
        c: Splat2BEVConfig = self.config
        if not c.loss_gaussian_depth or inputs.depth is None or inputs.depth_valid is None:
            return {}
        grid = gaussian_grid_cameras(inputs.image_cameras, c.image_scale, c.gaussian_stride)
        ref, valid = grid_reference_depth(inputs.depth, inputs.depth_valid, inputs.image_cameras, grid)
        valid = valid & (ref > c.depth_min_valid)
        flat = [rearrange(t, "b n 1 h w -> (b n) 1 h w") for t in (gaussians.depth, ref, valid)]
        return {"recon/gaussian_depth": gaussian_depth_loss(*flat, self.loss_weights)}

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, distillation={self.distillation!r}"
