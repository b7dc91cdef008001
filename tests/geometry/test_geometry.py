"""Geometry conventions, each checked against an independent computation."""

import math

import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

from bevkit.geometry import (
    BEVGrid,
    Cameras,
    bev_camera_ego_to_cam,
    crop_affine,
    frustum_points,
    ground_plane_depth,
    invert_rigid,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    resize_affine,
    rotation_affine,
    transform_points,
    unproject_depth,
)

CAM_FRONT_Q = [0.5, -0.5, 0.5, -0.5]  # the real nuScenes CAM_FRONT mounting


def test_default_grid_is_200_by_200_over_100m():
    grid = BEVGrid()
    assert grid.shape == (200, 200)
    assert grid.resolution == 0.5


@pytest.mark.parametrize(
    "xy, rc",
    [
        ((49.75, 49.75), (0.5, 0.5)),  # front-left corner cell centre
        ((0.0, 0.0), (100.0, 100.0)),  # ego origin: the shared corner of the 4 central cells
        ((-49.75, -49.75), (199.5, 199.5)),  # back-right corner cell centre
        ((10.0, 0.0), (80.0, 100.0)),  # 10 m ahead: 20 rows above the centre
        ((0.0, 10.0), (100.0, 80.0)),  # 10 m left: 20 columns left of the centre
    ],
)
def test_metric_to_cell_hand_worked(xy, rc):
    grid = BEVGrid()
    out = grid.metric_to_cell(np.array(xy))
    np.testing.assert_allclose(out, rc)
    np.testing.assert_allclose(grid.cell_to_metric(np.array(rc)), xy)


def test_cell_centers_round_trip_and_orientation():
    grid = BEVGrid()
    centers = grid.cell_centers()
    assert centers.shape == (200, 200, 2)
    assert centers[0, 0, 0] > centers[-1, 0, 0]  # row 0 is the front
    assert centers[0, 0, 1] > centers[0, -1, 1]  # col 0 is the left
    rc = grid.metric_to_cell(centers)
    idx = torch.floor(rc).long()
    rows, cols = torch.meshgrid(torch.arange(200), torch.arange(200), indexing="ij")
    assert torch.equal(idx[..., 0], rows) and torch.equal(idx[..., 1], cols)


def test_metric_to_pixel_matrix_matches_metric_to_cell():
    grid = BEVGrid(x_bounds=(-30, 40), y_bounds=(-20, 20), resolution=0.25)
    pts = np.random.default_rng(0).uniform(-20, 20, size=(50, 2))
    uv = (grid.metric_to_pixel_matrix() @ np.c_[pts, np.ones(50)].T).T[:, :2]
    rc = grid.metric_to_cell(pts)
    np.testing.assert_allclose(uv[:, 0], rc[:, 1])
    np.testing.assert_allclose(uv[:, 1], rc[:, 0])


def test_grid_rejects_bad_bounds():
    with pytest.raises(ValueError, match="x_bounds"):
        BEVGrid(x_bounds=(10, -10))
    with pytest.raises(ValueError, match="whole number"):
        BEVGrid(x_bounds=(-50, 50.2))


def test_quaternion_matches_pyquaternion():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(quaternion_to_matrix(q), Quaternion(q).rotation_matrix, atol=1e-12)
        back = matrix_to_quaternion(quaternion_to_matrix(q))
        np.testing.assert_allclose(np.abs(np.dot(back, q)), 1.0, atol=1e-9)


def test_cam_front_axes():
    # CAM_FRONT looks along ego +x: the camera z axis is ego x, camera x (right) is ego -y.
    R = quaternion_to_matrix(CAM_FRONT_Q)
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1], atol=1e-12)


def test_invert_and_transform_points_numpy_and_torch():
    T = make_transform(Quaternion(axis=[0.3, 0.2, 1.0], angle=0.7).elements, [1.0, -2.0, 0.5])
    np.testing.assert_allclose(invert_rigid(T), np.linalg.inv(T), atol=1e-12)
    Tt = torch.tensor(T)
    torch.testing.assert_close(invert_rigid(Tt), torch.linalg.inv(Tt))
    p = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 2.0]])
    expected = np.array([T @ np.r_[q, 1.0] for q in p])[:, :3]
    np.testing.assert_allclose(transform_points(T, p), expected)
    torch.testing.assert_close(transform_points(Tt, torch.tensor(p)), torch.tensor(expected))


def _front_rig(H=450, W=800, f=633.0):
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]], dtype=torch.float64)
    cam_to_ego = torch.tensor(make_transform(CAM_FRONT_Q, [1.7, 0.0, 1.5]))
    return Cameras(intrinsics=K[None, None], cam_to_ego=cam_to_ego[None, None], image_hw=(H, W))


def test_project_hand_worked_point():
    cams = _front_rig()
    # 10 m ahead of the camera, 1 m to the ego left, at camera height: u = cx - f * 1 / 10.
    pt = torch.tensor([[[[1.7 + 10.0, 1.0, 1.5]]]], dtype=torch.float64)
    uv, depth = cams.project(pt)
    torch.testing.assert_close(depth, torch.tensor([[[10.0]]], dtype=torch.float64))
    torch.testing.assert_close(uv, torch.tensor([[[[400 - 63.3, 225.0]]]], dtype=torch.float64))


def test_ground_plane_depth_of_a_level_camera_by_similar_triangles():
    """A level camera 1.5 m up: the ray of row v meets the ground at z = 1.5 f / (v - cy) below the
    principal row, and never at or above it; a pitched camera's ground points lie on z = 0."""
    cams = _front_rig(H=9, W=16, f=12.0)
    depth = ground_plane_depth(cams.intrinsics, cams.cam_to_ego, cams.image_hw)[0, 0]
    assert depth.shape == (9, 16)
    for row in range(9):
        v = row + 0.5
        want = 1.5 * 12.0 / (v - 4.5) if v > 4.5 else 0.0
        torch.testing.assert_close(depth[row], torch.full((16,), want, dtype=torch.float64))
    pitch = Quaternion(CAM_FRONT_Q) * Quaternion(axis=[1.0, 0.0, 0.0], angle=0.2)  # about the camera's x
    pitched = torch.tensor(make_transform(pitch.elements, [1.7, 0.0, 1.5]))[None, None]
    depth = ground_plane_depth(cams.intrinsics, pitched, (9, 16))
    points = unproject_depth(depth[0, 0], cams.intrinsics[0, 0], pitched[0, 0])
    hit = depth[0, 0] > 0
    assert 0 < int(hit.sum()) < 9 * 16
    torch.testing.assert_close(points[..., 2][hit], torch.zeros(int(hit.sum()), dtype=torch.float64))


def test_unproject_then_project_returns_pixel_centres():
    cams = _front_rig(H=9, W=16, f=12.0)
    depth = torch.rand(1, 1, 9, 16, dtype=torch.float64) * 30 + 1
    pts = cams.unproject(depth)
    uv, d = cams.project(pts.reshape(1, 1, -1, 3))
    v, u = torch.meshgrid(torch.arange(9) + 0.5, torch.arange(16) + 0.5, indexing="ij")
    torch.testing.assert_close(uv[0, 0], torch.stack([u, v], -1).reshape(-1, 2).double())
    torch.testing.assert_close(d[0, 0], depth.reshape(-1))


@pytest.mark.parametrize(
    "scale, crop, rot", [(0.6, (0, 46), 0.0), (0.3, (10, 20), 2.5), (1.0, (0, 0), -30.0)]
)
def test_image_affine_keeps_projection_consistent(scale, crop, rot):
    cams = _front_rig()
    A = rotation_affine(rot, (240.0, 112.0)) @ crop_affine(*crop) @ resize_affine(scale)
    pts = torch.tensor([[[[15.0, 3.0, 0.0], [30.0, -5.0, 2.0], [8.0, 0.5, 1.0]]]], dtype=torch.float64)
    uv, _ = cams.project(pts)
    uv_h = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)
    expected = (uv_h @ torch.tensor(A).T)[..., :2]
    K_aug = torch.tensor(A) @ cams.intrinsics
    aug = Cameras(K_aug, cams.cam_to_ego, (224, 480))
    uv2, _ = aug.project(pts)
    torch.testing.assert_close(uv2, expected)


def test_rotation_affine_sense_matches_pil():
    from PIL import Image

    img = Image.new("L", (64, 48))
    img.putpixel((50, 24), 255)  # a dot right of the centre
    rotated = img.rotate(90, resample=Image.NEAREST, center=(32, 24))
    arr = np.array(rotated)
    vy, ux = np.unravel_index(arr.argmax(), arr.shape)
    A = rotation_affine(90, (32.0, 24.0))
    u, v, _ = A @ [50.5, 24.5, 1.0]
    assert (ux, vy) == (int(math.floor(u)), int(math.floor(v)))


def test_scaled_intrinsics_for_stride():
    cams = _front_rig(H=224, W=480, f=300.0)
    s = cams.scaled(8)
    assert s.image_hw == (28, 60)
    torch.testing.assert_close(s.intrinsics[0, 0, 0, 0], torch.tensor(300.0 / 8, dtype=torch.float64))
    torch.testing.assert_close(s.intrinsics[0, 0, 0, 2], torch.tensor(240.0 / 8, dtype=torch.float64))


def test_frustum_points_equal_unproject_of_constant_depth():
    cams = _front_rig(H=14, W=30, f=20.0)
    depths = torch.arange(4.0, 45.0, 1.0)
    fr = frustum_points(cams.intrinsics, cams.cam_to_ego, depths, (14, 30))
    assert fr.shape == (1, 1, 41, 14, 30, 3)
    for i in (0, 17, 40):
        d = torch.full((1, 1, 14, 30), float(depths[i]), dtype=torch.float64)
        torch.testing.assert_close(fr[:, :, i], cams.unproject(d))


def test_bev_camera_maps_ego_to_bev_pixels():
    T = bev_camera_ego_to_cam(3.0)
    np.testing.assert_allclose(np.linalg.det(T[:3, :3]), 1.0)
    grid = BEVGrid()
    fx = fy = 1 / grid.resolution
    cx, cy = grid.y_bounds[1] / grid.resolution, grid.x_bounds[1] / grid.resolution
    pts = np.array([[10.0, 5.0, 0.0], [-20.0, -7.5, 1.0], [0.0, 0.0, 4.0]])
    p_cam = transform_points(T, pts)
    u = fx * p_cam[:, 0] + cx
    v = fy * p_cam[:, 1] + cy
    rc = grid.metric_to_cell(pts[:, :2])
    np.testing.assert_allclose(v, rc[:, 0])
    np.testing.assert_allclose(u, rc[:, 1])
    np.testing.assert_allclose(p_cam[:, 2], 3.0 - pts[:, 2])  # depth = height - z: z > 3 m is culled
