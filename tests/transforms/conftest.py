"""Fixtures of the transform tests: a nuScenes-like six-camera rig built from first principles."""

from __future__ import annotations

import math

import pytest
import torch

from bevkit.geometry import Cameras

# Yaw (deg, counter-clockwise from ego forward) and horizontal field of view of nuScenes' six cameras.
NUSCENES_LIKE_CAMERAS = (
    ("CAM_FRONT", 0.0, 70.0),
    ("CAM_FRONT_RIGHT", -55.0, 70.0),
    ("CAM_BACK_RIGHT", -110.0, 70.0),
    ("CAM_BACK", 180.0, 110.0),
    ("CAM_BACK_LEFT", 110.0, 70.0),
    ("CAM_FRONT_LEFT", 55.0, 70.0),
)


def make_rig(
    batch: int = 1,
    image_hw: tuple[int, int] = (224, 480),
    num_cameras: int = 6,
    height: float = 1.5,
    jitter: float = 0.0,
    seed: int = 0,
) -> Cameras:
    """A level camera ring at ``height`` m looking outwards, OpenCV camera axes.

    Camera ``x`` (right) is ego ``(sin yaw, -cos yaw, 0)``, camera ``y`` (down) is ego ``-z`` and
    camera ``z`` (forward) is ego ``(cos yaw, sin yaw, 0)``. ``jitter`` adds a random yaw (rad)
    per batch item so that batch items differ.
    """
    H, W = image_hw
    gen = torch.Generator().manual_seed(seed)
    intrinsics = torch.zeros(batch, num_cameras, 3, 3)
    cam_to_ego = torch.zeros(batch, num_cameras, 4, 4)
    for b in range(batch):
        for n, (_, yaw_deg, fov) in enumerate(NUSCENES_LIKE_CAMERAS[:num_cameras]):
            yaw = math.radians(yaw_deg) + jitter * float(torch.rand((), generator=gen) - 0.5)
            fx = (W / 2) / math.tan(math.radians(fov / 2))
            intrinsics[b, n] = torch.tensor([[fx, 0, W / 2], [0, fx, 0.4 * H], [0, 0, 1.0]])
            forward = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
            right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0])
            down = torch.tensor([0.0, 0.0, -1.0])
            cam_to_ego[b, n, :3, 0], cam_to_ego[b, n, :3, 1], cam_to_ego[b, n, :3, 2] = right, down, forward
            cam_to_ego[b, n, :3, 3] = torch.tensor([math.cos(yaw), math.sin(yaw), height])
            cam_to_ego[b, n, 3, 3] = 1.0
    return Cameras(intrinsics=intrinsics, cam_to_ego=cam_to_ego, image_hw=image_hw)


@pytest.fixture
def rig_factory():
    return make_rig
