"""Rigid transforms between bevkit's frames.

Frames (see ``docs/conventions.md``):

* ``global``: the nuScenes map frame, metres, z up.
* ``ego``: the vehicle frame of the LIDAR_TOP keyframe, ``x`` forward, ``y`` left, ``z`` up.
* ``cam``: OpenCV camera frame, ``x`` right, ``y`` down, ``z`` forward (z is the depth).

A transform named ``a_to_b`` is a ``[..., 4, 4]`` matrix that maps homogeneous points in
frame ``a`` to frame ``b``: ``p_b = a_to_b @ p_a``. Quaternions are ``(w, x, y, z)`` as in
nuScenes and pyquaternion.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = [
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "yaw_to_quaternion",
    "make_transform",
    "invert_rigid",
    "transform_points",
    "bev_camera_ego_to_cam",
]


def quaternion_to_matrix(q) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` to a 3 x 3 rotation matrix (numpy, float64)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0:
        raise ValueError("quaternion has zero norm")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R) -> list[float]:
    """3 x 3 rotation matrix to a unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x = 0.25 * s, (R[2, 1] - R[1, 2]) / s
        y, z = (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x = (R[2, 1] - R[1, 2]) / s, 0.25 * s
        y, z = (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s
        y, z = 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s
        y, z = (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([w, x, y, z])
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return [float(v) for v in q]


def yaw_to_quaternion(yaw: float) -> list[float]:
    """Rotation by ``yaw`` radians about +z as ``(w, x, y, z)``."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def make_transform(rotation, translation) -> np.ndarray:
    """A 4 x 4 rigid transform from a 3 x 3 rotation (or a ``(w, x, y, z)`` quaternion) and a translation."""
    R = np.asarray(rotation, dtype=np.float64)
    if R.shape == (4,):
        R = quaternion_to_matrix(R)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def invert_rigid(T):
    """Inverse of rigid ``[..., 4, 4]`` transforms, exactly (``R^T``, ``-R^T t``); numpy or torch."""
    if isinstance(T, torch.Tensor):
        R = T[..., :3, :3]
        t = T[..., :3, 3:]
        Rt = R.transpose(-1, -2)
        out = torch.zeros_like(T)
        out[..., :3, :3] = Rt
        out[..., :3, 3:] = -Rt @ t
        out[..., 3, 3] = 1
        return out
    T = np.asarray(T)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return out


def transform_points(T, points):
    """Apply ``[..., 4, 4]`` transforms to points ``[..., P, 3]`` (numpy or torch, broadcasting).

    Returns ``[..., P, 3]``. The leading dims of ``T`` broadcast against those of ``points``
    without the point dim.
    """
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    if isinstance(points, torch.Tensor):
        return points @ R.transpose(-1, -2) + t.unsqueeze(-2)
    return points @ np.swapaxes(R, -1, -2) + t[..., None, :]


def bev_camera_ego_to_cam(height: float, center_xy: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Ego-to-camera transform of the top-down orthographic BEV camera at ``height`` metres.

    The camera looks straight down (camera ``z`` = ego ``-z``), with camera ``x`` along
    ego ``-y`` (image columns run from the car's left to its right) and camera ``y`` along
    ego ``-x`` (image rows run from front to back). That makes its image exactly a BEV
    tensor under :class:`~bevkit.geometry.grid.BEVGrid`'s convention: forward up.
    A point at ego height ``z`` has camera depth ``height - z``, so points above the
    camera have negative depth and are culled.
    """
    R_cam_from_ego = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    cam_pos_ego = np.array([center_xy[0], center_xy[1], height], dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = R_cam_from_ego
    T[:3, 3] = -R_cam_from_ego @ cam_pos_ego
    return T
