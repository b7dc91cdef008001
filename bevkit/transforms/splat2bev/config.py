"""Every switch of Splat2BEV as one dataclass, with the CPU and paper presets as data.

The defaults are the CPU preset, sized so that the three stages on the synthetic demo world
take about 15 minutes on two cores (measured figures in ``docs/splat2bev.md``).
A preset is an overlay of only what differs from those defaults: ``preset=paper`` applies
:attr:`Splat2BEVConfig.PRESETS` ``["paper"]`` (the paper's sizes, learning rates and epoch counts)
under the user's overrides, and ``preset=cpu`` adds nothing.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

__all__ = [
    "Splat2BEVConfig",
    "MONOCULAR_PRESETS",
    "RECONSTRUCTION_MODES",
    "SCALE_FOOTPRINTS",
    "STANDIN_WEIGHTS",
]

#: ``"vits14"``: DINOv2 ViT-S/14 (Depth Anything V2's encoder); ``"tiny"``: the same family, CPU-sized.
MONOCULAR_PRESETS = ("vits14", "tiny")
#: What the Gaussian scales are relative to (``gaussians.SCALE_FOOTPRINTS``; kept here so that the config
#: imports nothing of the model).
SCALE_FOOTPRINTS = ("pixel", "ground")
#: Values of ``teacher_weights`` / ``monocular_weights`` other than a local file or None, resolved by
#: ``bevkit.config``: ``"synthetic"`` = the stand-in ViT pre-trained on the run's pretraining world,
#: ``"auto"`` = that on the default demo world and None elsewhere (``docs/pretraining.md``).
STANDIN_WEIGHTS = ("auto", "synthetic")
#: ``"auto"``: re-render only while the reconstruction head trains (the pretrain stage);
#: ``"always"``: re-render on every forward pass with grad; ``"never"``: not at all.
RECONSTRUCTION_MODES = ("auto", "always", "never")


@dataclass
class Splat2BEVConfig:
    """Hyper-parameters and switches of Splat2BEV.

    Generator:
        feature_dim: ``C``, channels of the feature vector ``f_j`` of every Gaussian.
        image_scale: the generator sees the images resized by this factor (0.5 on CPU: 112 x 240 for
            224 x 480 inputs); every stride below is relative to that resized image.
        gaussian_stride: 4 = one Gaussian per pixel of the 1/4-resolution grid; 2 or 1 = the U-Net
            output upsampled to that stride. The CPU preset uses 2 on its half-size images: at 4
            the top-down splat is rings of dots beyond ~15 m and the heads learn little from it.
        num_depth_candidates: ``D`` plane-sweep candidates, spaced linearly in inverse depth.
        near, far: z-depth range of the candidates in metres.
        initial_depth: the untrained generator's depth in metres (a prior on the depth head's bias).
        multiview_channels: channels of the multi-view CNN and transformer (1/4 resolution).
        attention_blocks: transformer blocks (windowed self-attention + ring-neighbour cross-attention).
        attention_heads: heads of each attention.
        attention_window: side of the square self-attention windows, in 1/4-resolution pixels.
        cross_view_pool: neighbour tokens are average-pooled by this factor before cross-attention.
        cost_volume_stride: stride of the plane sweep (4 = the Gaussian grid, 8 = half of it, upsampled).
        matching_channels: channels of the features correlated by the plane sweep.
        monocular_preset: ``"vits14"`` or ``"tiny"``.
        monocular_weights: a local Depth Anything V2, DINOv2 (Meta format) or timm checkpoint, None
            (random init), ``"synthetic"`` or ``"auto"`` (:data:`STANDIN_WEIGHTS`: the synthetic
            stand-in of ``monocular_preset``, the same file as the teacher's, as Depth Anything V2
            starts from DINOv2). CPU preset ``"auto"``; paper preset None (give real weights).
        monocular_layers: ViT blocks taken as intermediate layers; empty = the preset's
            (``[2, 5, 8, 11]`` for vits14).
        monocular_input_scale: the ViT sees the generator's images resized by this factor.
        monocular_channels: channels of the monocular features after their 1 x 1 projection.
        use_backbone_features: concatenate the shared image backbone's features into the U-Net input.
        unet_channels: channels of the U-Net levels, finest first.
        scale_min, scale_max: Gaussian scales span ``[scale_min, scale_max] * 0.1 * footprint``
            (MVSplat's parametrisation).
        scale_footprint: what that footprint is (``gaussians.footprint_frames``): ``"pixel"``, MVSplat's
            ``depth / f`` on every camera axis (``f`` at the Gaussian grid; the paper preset); ``"ground"``,
            the pixel's footprint on a level surface at its depth, ``depth / f`` across the ray and
            vertically and ``depth / (f sin(elevation))`` along the ray's ground direction (the CPU
            preset: with ``"pixel"`` consecutive Gaussian rows land metres apart on the ground and the
            top-down splat is rings of dots; measured in ``docs/splat2bev.md``).
        scale_max_stretch: ``"ground"`` only: the along-ray footprint is at most this many ``depth / f``
            (8: the measured knee of coverage against re-render PSNR, ``docs/splat2bev.md``).

    Pre-training:
        reconstruction: ``"auto"``, ``"always"`` or ``"never"`` (see :data:`RECONSTRUCTION_MODES`).
        render_stride: the input views are re-rendered at ``1 / render_stride`` of the input image size
            (not the generator's resized one).
        distill: distil a frozen DINO teacher into the Gaussian features (needs ``teacher_weights``).
        teacher_weights: a local DINOv2 ViT-S/14 checkpoint (Meta or timm format), None (no
            distillation), ``"synthetic"`` or ``"auto"`` (:data:`STANDIN_WEIGHTS`: the synthetic
            stand-in ViT of ``teacher_preset``). CPU preset ``"auto"``; paper preset None.
        teacher_preset: architecture of the teacher: ``"vits14"`` for DINOv2 (the paper preset),
            ``"tiny"`` for the CPU preset's stand-in.
        teacher_cache_dir: where teacher features are cached per image; None = ``$BEVKIT_CACHE_DIR`` or
            ``~/.cache/bevkit``, under ``dino_teacher/``.
        loss_render, loss_depth_l1, loss_depth_silog, loss_feat: weights of the four terms.
        loss_gaussian_depth: not the paper's (0 in both presets): the two depth terms applied, at
            this weight, to each Gaussian's own depth besides the rendered depth
            (:func:`~bevkit.losses.reconstruction.gaussian_depth_loss`); the BEV splat uses the
            Gaussians' own depth, which the rendered one leaves too far (``docs/splat2bev.md``).
        depth_min_valid: reference depths below this (metres) are ignored by the depth losses.

    BEV projection:
        bev_camera_height: height of the orthographic top-down camera in ego metres; Gaussians
            above it are culled.
        bev_opacity_channel, bev_height_channel, bev_colour_channel: extra BEV channels besides
            the ``C`` features: the accumulated alpha, the alpha-blended ego height, the colour
            (the paper preset has alpha only; the CPU preset adds height and colour: pre-training
            trains them through L_depth and L_render, while the ``C`` features learn only from
            L_feat and so start the ``head`` stage untrained when there is no DINO teacher).
        render_backend: passed to the rasteriser (``"auto"``, ``"torch"``, ``"numba"`` or ``"gsplat"``).

    Stages:
        pretrain_epochs, head_epochs, joint_epochs: epochs of the three stages.
        pretrain_lr: the generator (multi-view branch, U-Net, heads, shared backbone) in pre-training.
        monocular_lr: the monocular ViT in pre-training and joint fine-tuning; None = 2e-6 when
            ``monocular_weights`` are given (to keep them, as the paper does) and the stage's lr otherwise
            (a randomly initialised ViT has nothing to keep).
        head_lr: the BEV encoder and heads in the ``head`` stage.
        joint_lr: the BEV encoder and heads in ``joint``, and the generator too unless
            ``joint_generator_lr`` is set (the paper prints 2e-6 for all of them).
        joint_generator_lr: the generator (except its monocular branch) and the shared backbone in
            ``joint``; None = ``joint_lr``. The CPU preset keeps it low: on L_BEV alone a high rate
            undoes the geometry that pre-training built (``docs/splat2bev.md``), while the heads,
            after only a few ``head`` epochs, still need a high one.

    Diagnostics (not the method):
        oracle_geometry: put every Gaussian where a perfect generator would (the reference depth,
            the scale rule's middle scale, no rotation: :func:`~.gaussians.oracle_gaussians`) and keep
            the generator's opacities, colours and features; an upper bound of what better geometry
            gives the BEV heads. Needs reference depth in every split (``data.depth_source=exact``).
        oracle_depth_scale, oracle_depth_noise: with ``oracle_geometry``, the oracle's reference depth
            times ``oracle_depth_scale`` and, per image pixel (so per Gaussian) and per forward pass,
            ``exp(oracle_depth_noise * N(0, 1))``: how much a known depth error costs the BEV
            (1 and 0: the true depth).
    """

    # ------------------------------------------------------------------ generator
    feature_dim: int = 32
    image_scale: float = 0.5
    gaussian_stride: int = 2
    num_depth_candidates: int = 32
    near: float = 1.0
    far: float = 60.0
    initial_depth: float = 10.0
    multiview_channels: int = 32
    attention_blocks: int = 1
    attention_heads: int = 2
    attention_window: int = 8
    cross_view_pool: int = 8
    cost_volume_stride: int = 8
    matching_channels: int = 32
    monocular_preset: str = "tiny"
    monocular_weights: str | None = "auto"
    monocular_layers: list[int] = field(default_factory=list)
    monocular_input_scale: float = 1.0
    monocular_channels: int = 32
    use_backbone_features: bool = True
    unet_channels: list[int] = field(default_factory=lambda: [32, 48, 64])
    scale_min: float = 0.5
    scale_max: float = 15.0
    scale_footprint: str = "ground"
    scale_max_stretch: float = 8.0
    # ------------------------------------------------------------------ pre-training
    reconstruction: str = "auto"
    render_stride: int = 8
    distill: bool = True
    teacher_weights: str | None = "auto"
    teacher_preset: str = "tiny"
    teacher_cache_dir: str | None = None
    loss_render: float = 1.0
    loss_depth_l1: float = 0.2
    loss_depth_silog: float = 0.8
    loss_feat: float = 0.1
    loss_gaussian_depth: float = 0.0
    depth_min_valid: float = 0.1
    # ------------------------------------------------------------------ BEV projection
    bev_camera_height: float = 3.0
    bev_opacity_channel: bool = True
    bev_height_channel: bool = True
    bev_colour_channel: bool = True
    render_backend: str = "auto"
    # ------------------------------------------------------------------ stages
    pretrain_epochs: int = 1
    head_epochs: int = 2
    joint_epochs: int = 1
    pretrain_lr: float = 1e-3
    monocular_lr: float | None = None
    head_lr: float = 2e-3
    joint_lr: float = 5e-4
    joint_generator_lr: float | None = 2e-5
    # ------------------------------------------------------------------ diagnostics
    oracle_geometry: bool = False
    oracle_depth_scale: float = 1.0
    oracle_depth_noise: float = 0.0

    # The weight fields bevkit.config resolves (STANDIN_WEIGHTS): field -> (stand-in kind, its preset field).
    PRETRAINED_WEIGHTS: ClassVar[dict[str, tuple[str, str]]] = {
        "teacher_weights": ("teacher", "teacher_preset"),
        "monocular_weights": ("teacher", "monocular_preset"),
    }

    # Per-preset overlays (``transform.`` is prefixed by bevkit.config): only what differs from the
    # defaults above, which are the CPU preset. Keys stay flat: results and fingerprints depend on them.
    PRESETS: ClassVar[dict[str, list[str]]] = {
        "cpu": [],
        "paper": [
            "feature_dim=128",
            "image_scale=1.0",
            "gaussian_stride=4",
            "bev_height_channel=false",
            "bev_colour_channel=false",
            "render_stride=4",
            "multiview_channels=128",
            "attention_blocks=6",
            "attention_heads=4",
            "cost_volume_stride=4",
            "matching_channels=128",
            "num_depth_candidates=128",
            "monocular_preset=vits14",
            "monocular_weights=null",
            "teacher_weights=null",
            "teacher_preset=vits14",
            "monocular_channels=128",
            "unet_channels=[128,128,256,256]",
            "scale_footprint=pixel",
            "pretrain_epochs=10",
            "head_epochs=10",
            "joint_epochs=20",
            "pretrain_lr=2e-4",
            "head_lr=2e-4",
            "joint_lr=2e-6",
            "joint_generator_lr=null",
            "monocular_lr=2e-6",
        ],
    }

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(f"Splat2BEVConfig: {msg}")

        need(self.feature_dim >= 1, f"feature_dim must be >= 1, got {self.feature_dim}")
        need(
            self.gaussian_stride in (1, 2, 4),
            f"gaussian_stride must be 1, 2 or 4, got {self.gaussian_stride}",
        )
        need(
            self.num_depth_candidates >= 2,
            f"num_depth_candidates must be >= 2, got {self.num_depth_candidates}",
        )
        need(0 < self.near < self.far, f"need 0 < near < far (metres), got near={self.near}, far={self.far}")
        need(
            self.near < self.initial_depth < self.far,
            f"initial_depth must lie in (near, far) = ({self.near}, {self.far}), got {self.initial_depth}",
        )
        need(0 < self.image_scale <= 1, f"image_scale must be in (0, 1], got {self.image_scale}")
        need(
            self.cost_volume_stride in (4, 8),
            f"cost_volume_stride must be 4 or 8, got {self.cost_volume_stride}",
        )
        need(
            self.render_stride in (1, 2, 4, 8),
            f"render_stride must be 1, 2, 4 or 8, got {self.render_stride}",
        )
        need(
            self.monocular_preset in MONOCULAR_PRESETS,
            f"monocular_preset must be one of {MONOCULAR_PRESETS}, got {self.monocular_preset!r}",
        )
        need(
            self.teacher_preset in MONOCULAR_PRESETS,
            f"teacher_preset must be one of {MONOCULAR_PRESETS}, got {self.teacher_preset!r}",
        )
        need(
            self.reconstruction in RECONSTRUCTION_MODES,
            f"reconstruction must be one of {RECONSTRUCTION_MODES}, got {self.reconstruction!r}",
        )
        need(
            self.multiview_channels % self.attention_heads == 0,
            f"multiview_channels ({self.multiview_channels}) must be divisible by attention_heads "
            f"({self.attention_heads})",
        )
        need(
            self.attention_window >= 1 and self.cross_view_pool >= 1,
            "attention_window and cross_view_pool must be >= 1",
        )
        need(
            0 < self.monocular_input_scale <= 2,
            f"monocular_input_scale must be in (0, 2], got {self.monocular_input_scale}",
        )
        need(
            len(self.unet_channels) >= 1 and min(self.unet_channels) >= 1,
            f"unet_channels must list positive channel counts, got {list(self.unet_channels)}",
        )
        need(
            0 < self.scale_min < self.scale_max,
            f"need 0 < scale_min < scale_max, got {self.scale_min}, {self.scale_max}",
        )
        need(
            self.scale_footprint in SCALE_FOOTPRINTS,
            f"scale_footprint must be one of {SCALE_FOOTPRINTS}, got {self.scale_footprint!r}",
        )
        need(self.scale_max_stretch >= 1, f"scale_max_stretch must be >= 1, got {self.scale_max_stretch}")
        for name in ("pretrain_epochs", "head_epochs", "joint_epochs"):
            need(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("pretrain_lr", "head_lr", "joint_lr", "monocular_lr", "joint_generator_lr"):
            lr = getattr(self, name)
            need(lr is None or lr > 0, f"{name} must be > 0, got {lr}")
        for name in ("loss_render", "loss_depth_l1", "loss_depth_silog", "loss_feat", "loss_gaussian_depth"):
            need(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        need(self.oracle_depth_scale > 0, f"oracle_depth_scale must be > 0, got {self.oracle_depth_scale}")
        need(self.oracle_depth_noise >= 0, f"oracle_depth_noise must be >= 0, got {self.oracle_depth_noise}")
        need(
            self.oracle_geometry or (self.oracle_depth_scale == 1 and self.oracle_depth_noise == 0),
            "oracle_depth_scale and oracle_depth_noise change the oracle: add transform.oracle_geometry=true",
        )
        self.monocular_layers = [int(v) for v in self.monocular_layers]
        self.unet_channels = [int(v) for v in self.unet_channels]

    def without_standins(self) -> Splat2BEVConfig:
        """This config with ``"auto"`` weight fields as None; for a transform built without
        ``bevkit.config`` (which resolves them). ``"synthetic"`` needs the run's world: an error."""
        changes = {}
        for name in self.PRETRAINED_WEIGHTS:
            value = getattr(self, name)
            if value == "synthetic":
                raise ValueError(
                    f"Splat2BEVConfig: {name}='synthetic' is resolved by bevkit.config.build_model (it "
                    "needs the run's world); build the model there, or give a local file"
                )
            if value == "auto":
                changes[name] = None
        return dataclasses.replace(self, **changes) if changes else self
