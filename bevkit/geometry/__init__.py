"""Geometry: the BEV grid, pinhole cameras, image affines and frame conversions.

Imports nothing else of bevkit. The conventions are in ``docs/conventions.md``.
"""

from .cameras import (
    Cameras,
    crop_affine,
    ground_plane_depth,
    pixel_centers,
    project_points,
    resize_affine,
    rotation_affine,
    unproject_depth,
)
from .frames import (
    bev_camera_ego_to_cam,
    invert_rigid,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    transform_points,
    yaw_to_quaternion,
)
from .frustum import frustum_points
from .grid import BEVGrid

__all__ = [
    "BEVGrid",
    "Cameras",
    "bev_camera_ego_to_cam",
    "crop_affine",
    "ground_plane_depth",
    "frustum_points",
    "invert_rigid",
    "make_transform",
    "matrix_to_quaternion",
    "pixel_centers",
    "project_points",
    "quaternion_to_matrix",
    "resize_affine",
    "rotation_affine",
    "transform_points",
    "unproject_depth",
    "yaw_to_quaternion",
]
