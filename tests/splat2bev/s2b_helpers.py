"""Helpers of the Splat2BEV tests: a level six-camera ring and a ground-plane depth, from first principles."""

from __future__ import annotations

import math

import torch

from bevkit.geometry import Cameras, pixel_centers

# (yaw in degrees counter-clockwise from ego forward, horizontal field of view), in nuScenes' camera order.
RING = ((0.0, 70.0), (-55.0, 70.0), (-110.0, 70.0), (180.0, 110.0), (110.0, 70.0), (55.0, 70.0))


def ring_cameras(
    batch: int = 1,
    image_hw: tuple[int, int] = (224, 480),
    cameras: tuple[int, ...] = tuple(range(6)),
    height: float = 1.5,
    dtype=torch.float32,
) -> Cameras:
    """Level cameras at ``height`` m, 1 m out from the ego origin along their yaw, OpenCV axes."""
    H, W = image_hw
    N = len(cameras)
    K = torch.zeros(batch, N, 3, 3, dtype=dtype)
    T = torch.zeros(batch, N, 4, 4, dtype=dtype)
    for n, idx in enumerate(cameras):
        yaw_deg, fov = RING[idx]
        yaw = math.radians(yaw_deg)
        f = (W / 2) / math.tan(math.radians(fov / 2))
        K[:, n] = torch.tensor([[f, 0.0, W / 2], [0.0, f, 0.45 * H], [0.0, 0.0, 1.0]], dtype=dtype)
        forward = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=dtype)
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=dtype)
        T[:, n, :3, 0], T[:, n, :3, 1], T[:, n, :3, 2] = (
            right,
            torch.tensor([0.0, 0.0, -1.0], dtype=dtype),
            forward,
        )
        T[:, n, :3, 3] = torch.tensor([math.cos(yaw), math.sin(yaw), height], dtype=dtype)
        T[:, n, 3, 3] = 1.0
    return Cameras(intrinsics=K, cam_to_ego=T, image_hw=image_hw)


def ground_depth(cameras: Cameras, max_depth: float = 60.0) -> tuple[torch.Tensor, torch.Tensor]:
    """z-depth of the ground plane ego z = 0 in every pixel, ``[B, N, 1, H, W]``, and where it is valid."""
    H, W = cameras.image_hw
    uv = pixel_centers(H, W)
    rays = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    rays_cam = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(cameras.intrinsics), rays)
    rays_ego = torch.einsum("bnij,bnhwj->bnhwi", cameras.cam_to_ego[..., :3, :3], rays_cam)
    z0 = cameras.cam_to_ego[..., 2, 3][..., None, None]
    depth = -z0 / rays_ego[..., 2].clamp_max(-1e-6)  # rays_cam has z = 1, so this is the z-depth
    valid = (rays_ego[..., 2] < -1e-3) & (depth < max_depth)
    depth = torch.where(valid, depth, torch.zeros_like(depth))
    return depth.unsqueeze(2), valid.unsqueeze(2)


#: A Splat2BEV config small enough for unit tests (2 cameras of 64 x 96).
SMALL_CONFIG = dict(
    feature_dim=8,
    image_scale=1.0,
    render_stride=4,
    multiview_channels=16,
    attention_heads=2,
    attention_window=4,
    cross_view_pool=4,
    matching_channels=8,
    num_depth_candidates=8,
    monocular_preset="tiny",
    monocular_input_scale=1.0,
    monocular_channels=8,
    unet_channels=[16, 16],
    # The paper's layout (the CPU preset upsamples to stride 2 and adds height and colour channels).
    gaussian_stride=4,
    bev_height_channel=False,
    bev_colour_channel=False,
)


def small_batch(batch: int = 1, image_hw=(64, 96), cameras=(0, 5), grid=None, seed: int = 0):
    """A Batch of random images over a ground plane: exact ground depth, empty vehicle targets."""
    from bevkit.data.batch import Batch, TaskTargets
    from bevkit.geometry import BEVGrid

    grid = grid or BEVGrid()
    gen = torch.Generator().manual_seed(seed)
    cams = ring_cameras(batch, image_hw, cameras)
    depth, valid = ground_depth(cams)
    images = torch.rand(batch, len(cameras), 3, *image_hw, generator=gen)
    X, Y = grid.shape
    seg = torch.zeros(batch, 1, X, Y)
    seg[:, :, X // 2 - 6 : X // 2 - 2, Y // 2 - 2 : Y // 2 + 2] = 1.0
    targets = {
        "vehicle": TaskTargets(
            seg=seg,
            visibility=(seg[:, 0] * 4).to(torch.uint8),
            center=seg.clone(),
            offset=torch.zeros(batch, 2, X, Y),
            valid=torch.ones(batch, 1, X, Y, dtype=torch.bool),
        )
    }
    return Batch(
        images=images,
        cameras=cams,
        ego_pose=torch.eye(4).expand(batch, 4, 4).clone(),
        targets=targets,
        depth=depth,
        depth_valid=valid,
        sample_tokens=[f"s{i}" for i in range(batch)],
    )


def write_meta_checkpoint(path, preset: str = "tiny", seed: int = 0):
    """A DINOv2 checkpoint in Meta's key layout from a randomly initialised timm model; returns the model."""
    from bevkit.transforms.splat2bev.monocular import build_vit

    torch.manual_seed(seed)
    model = build_vit(preset)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    state["mask_token"] = torch.zeros(1, model.embed_dim)
    torch.save(state, path)
    return model.eval()


def image_only_inputs(batch):
    """``TransformInputs`` of ``batch`` for a generator that reads only the images: one zero
    backbone channel at stride 8, the rig at the input size, the default grid."""
    from bevkit.geometry import BEVGrid
    from bevkit.transforms.base import TransformInputs

    B, N, _, H, W = batch.images.shape
    return TransformInputs(
        features=torch.zeros(B, N, 1, H // 8, W // 8),
        cameras=batch.cameras.scaled(8),
        image_cameras=batch.cameras,
        grid=BEVGrid(),
        images=batch.images,
    )


def inputs_with_depth(batch):
    """:func:`image_only_inputs` of ``batch`` with its reference depth and validity."""
    inputs = image_only_inputs(batch)
    inputs.depth, inputs.depth_valid = batch.depth, batch.depth_valid
    return inputs
