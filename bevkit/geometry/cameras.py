"""Pinhole cameras, image affines and the camera rig that travels with every sample.

Pixel convention: a pixel ``(row i, col j)`` covers ``[j, j+1) x [i, i+1)`` in continuous
image coordinates ``(u, v)``, so its centre is ``(j + 0.5, i + 0.5)`` (gsplat's and PIL's
rule). With this rule a resize by ``s`` is exactly ``u' = s u``, a crop is a shift, and a
feature map at stride ``k`` has intrinsics ``diag(1/k, 1/k, 1) @ K``.

Projection: ``[u, v, 1]^T ~ K p_cam``; the camera depth is ``p_cam.z`` (z-depth, not range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from .frames import invert_rigid, transform_points

__all__ = [
    "resize_affine",
    "crop_affine",
    "rotation_affine",
    "Cameras",
    "project_points",
    "unproject_depth",
    "ground_plane_depth",
    "pixel_centers",
]


# ----------------------------------------------------------------------------- image affines
def resize_affine(scale_x: float, scale_y: float | None = None) -> np.ndarray:
    """3 x 3 affine of a resize by ``(scale_x, scale_y)`` under the half-pixel rule."""
    scale_y = scale_x if scale_y is None else scale_y
    return np.diag([scale_x, scale_y, 1.0])


def crop_affine(left: float, top: float) -> np.ndarray:
    """3 x 3 affine of a crop whose top-left corner is at ``(left, top)`` of the input."""
    A = np.eye(3)
    A[0, 2] = -left
    A[1, 2] = -top
    return A


def rotation_affine(degrees: float, center_uv: tuple[float, float]) -> np.ndarray:
    """3 x 3 affine of an image rotation by ``degrees`` counter-clockwise as displayed.

    This is the sense of ``PIL.Image.rotate``: with ``v`` pointing down, a point right of
    the centre moves up.
    """
    t = math.radians(degrees)
    c, s = math.cos(t), math.sin(t)
    cu, cv = center_uv
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return crop_affine(-cu, -cv) @ R @ crop_affine(cu, cv)


# ------------------------------------------------------------------------------ projections
def pixel_centers(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Continuous ``(u, v)`` of every pixel centre, ``[H, W, 2]``."""
    v = torch.arange(height, device=device, dtype=dtype) + 0.5
    u = torch.arange(width, device=device, dtype=dtype) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def project_points(points_ego: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor):
    """Project ego points into cameras.

    Args:
        points_ego: ``[..., P, 3]`` in the ego frame.
        intrinsics: ``[..., 3, 3]``.
        cam_to_ego: ``[..., 4, 4]``.

    Returns:
        ``uv [..., P, 2]`` continuous pixel coordinates and ``depth [..., P]`` camera z.
        ``uv`` is only meaningful where ``depth > 0``.
    """
    ego_to_cam = invert_rigid(cam_to_ego)
    p_cam = transform_points(ego_to_cam, points_ego)
    depth = p_cam[..., 2]
    pix = p_cam @ intrinsics.transpose(-1, -2)
    uv = pix[..., :2] / depth.unsqueeze(-1).clamp_min(1e-6)
    return uv, depth


def unproject_depth(
    depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, uv: torch.Tensor | None = None
) -> torch.Tensor:
    """Lift a z-depth map to ego points.

    Args:
        depth: ``[..., H, W]`` camera z in metres.
        intrinsics: ``[..., 3, 3]`` for the resolution of ``depth``.
        cam_to_ego: ``[..., 4, 4]``.
        uv: optional ``[..., H, W, 2]`` pixel positions; pixel centres by default.

    Returns:
        ``[..., H, W, 3]`` points in the ego frame: ``cam_to_ego @ (depth * K^-1 [u, v, 1])``.
    """
    H, W = depth.shape[-2:]
    if uv is None:
        uv = pixel_centers(H, W, device=depth.device, dtype=depth.dtype)
    ones = torch.ones_like(uv[..., :1])
    rays = torch.cat([uv, ones], dim=-1)  # [..., H, W, 3]
    K_inv = torch.linalg.inv(intrinsics)
    rays_cam = torch.einsum("...ij,...hwj->...hwi", K_inv, rays)
    p_cam = rays_cam * depth.unsqueeze(-1)
    R = cam_to_ego[..., :3, :3]
    t = cam_to_ego[..., :3, 3]
    return torch.einsum("...ij,...hwj->...hwi", R, p_cam) + t[..., None, None, :]


def ground_plane_depth(
    intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, image_hw: tuple[int, int]
) -> torch.Tensor:
    """The z-depth at which each pixel centre's ray meets the ego ground plane z = 0.

    The ray of pixel ``(u, v)`` is ``c + z R K^-1 [u, v, 1]`` (camera centre ``c``, its camera z is
    ``z``), so it meets the plane at ``z = -c_z / d_z`` with ``d = R K^-1 [u, v, 1]``.

    Args:
        intrinsics: ``[..., 3, 3]`` for ``image_hw``; cam_to_ego: ``[..., 4, 4]``.

    Returns:
        ``[..., H, W]`` z-depth in metres; 0 where the ray does not go down to the plane (at or
        above the horizon, or a camera below the plane looking up).
    """
    H, W = image_hw
    ones = torch.ones(*intrinsics.shape[:-2], H, W, dtype=intrinsics.dtype, device=intrinsics.device)
    centre_z = cam_to_ego[..., 2, 3][..., None, None]
    ray_z = unproject_depth(ones, intrinsics, cam_to_ego)[..., 2] - centre_z
    down = (ray_z < -1e-9) & (centre_z > 0)
    return torch.where(down, centre_z / -torch.where(down, ray_z, -torch.ones_like(ray_z)), 0.0)


# ------------------------------------------------------------------------------- the rig
@dataclass
class Cameras:
    """The camera rig of a batch: one typed object from the data to the transform.

    Attributes:
        intrinsics: ``[B, N, 3, 3]`` for images of size ``image_hw`` (after augmentation).
        cam_to_ego: ``[B, N, 4, 4]``, camera frame (OpenCV) to ego frame.
        image_hw: ``(H, W)`` of the images the intrinsics refer to.
    """

    intrinsics: torch.Tensor
    cam_to_ego: torch.Tensor
    image_hw: tuple[int, int]

    def __post_init__(self) -> None:
        if self.intrinsics.shape[-2:] != (3, 3):
            raise ValueError(f"Cameras.intrinsics must be [..., 3, 3], got {tuple(self.intrinsics.shape)}")
        if self.cam_to_ego.shape[-2:] != (4, 4):
            raise ValueError(f"Cameras.cam_to_ego must be [..., 4, 4], got {tuple(self.cam_to_ego.shape)}")
        if self.intrinsics.shape[:-2] != self.cam_to_ego.shape[:-2]:
            raise ValueError(
                "Cameras.intrinsics and cam_to_ego disagree on the leading dims: "
                f"{tuple(self.intrinsics.shape[:-2])} vs {tuple(self.cam_to_ego.shape[:-2])}"
            )
        self.image_hw = (int(self.image_hw[0]), int(self.image_hw[1]))

    @property
    def ego_to_cam(self) -> torch.Tensor:
        """``[B, N, 4, 4]``, ego frame to camera frame."""
        return invert_rigid(self.cam_to_ego)

    @property
    def num_cameras(self) -> int:
        return self.intrinsics.shape[-3]

    def to(self, device=None, dtype=None) -> Cameras:
        return replace(
            self,
            intrinsics=self.intrinsics.to(device=device, dtype=dtype),
            cam_to_ego=self.cam_to_ego.to(device=device, dtype=dtype),
        )

    def scaled(self, stride: float) -> Cameras:
        """The rig for a feature map at ``stride`` (``H / stride`` x ``W / stride``).

        The intrinsics become ``diag(1/stride, 1/stride, 1) @ K``: under the half-pixel rule
        feature cell ``(i, j)`` of a stride-``k`` network covers image pixels
        ``[k j, k (j+1))``, whatever the rounding of the map's size.
        """
        H, W = self.image_hw
        h, w = int(math.ceil(H / stride)), int(math.ceil(W / stride))
        return self.resized(h, w, scale=(1.0 / stride, 1.0 / stride))

    def resized(self, height: int, width: int, scale: tuple[float, float] | None = None) -> Cameras:
        """The rig for images resized to ``(height, width)``; ``scale`` overrides ``(s_x, s_y)``."""
        H, W = self.image_hw
        sx, sy = scale if scale is not None else (width / W, height / H)
        S = torch.tensor(
            [[sx, 0, 0], [0, sy, 0], [0, 0, 1]], dtype=self.intrinsics.dtype, device=self.intrinsics.device
        )
        return replace(self, intrinsics=S @ self.intrinsics, image_hw=(height, width))

    def project(self, points_ego: torch.Tensor):
        """Ego points ``[B, N, P, 3]`` (or ``[B, 1, P, 3]``) to ``uv [B, N, P, 2]``, ``depth [B, N, P]``."""
        return project_points(points_ego, self.intrinsics, self.cam_to_ego)

    def unproject(self, depth: torch.Tensor) -> torch.Tensor:
        """``depth [B, N, H, W]`` at this rig's resolution to ego points ``[B, N, H, W, 3]``."""
        return unproject_depth(depth, self.intrinsics, self.cam_to_ego)

    def __getitem__(self, index) -> Cameras:
        return replace(self, intrinsics=self.intrinsics[index], cam_to_ego=self.cam_to_ego[index])
