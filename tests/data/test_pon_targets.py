"""PON's multi-class setting: the camera-frame grid, its masks and its lidar visibility, each
against an independent computation (a 3D projection, the devkit's own camera-frame boxes and
``get_map_mask``, a hand-worked lidar wall)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from shapely import contains_xy
from shapely.geometry import Polygon

from bevkit.data.pon import (
    MAP_CLASSES,
    OBJECT_CLASSES,
    PLANE_FROM_CAMERA,
    PON_CLASSES,
    TABLE_CLASSES,
    PONGrid,
    camera_plane_affine,
    fov_mask,
    map_masks,
    object_masks,
    occlusion_mask,
    pon_targets,
    to_bev_raster,
)
from bevkit.geometry import make_transform

GRID = PONGrid()


def _dilate(mask: np.ndarray) -> np.ndarray:
    """3 x 3 binary dilation."""
    padded = np.pad(mask, 1)
    h, w = mask.shape
    return np.any([padded[i : i + h, j : j + w] for i in range(3) for j in range(3)], axis=0)


def _off_the_boundary(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Cells where ``got`` and ``want`` differ, leaving out those within one cell of ``want``'s edges
    (rounded polygon vertices against exact point-in-polygon)."""
    want = want.astype(bool)
    edge = _dilate(want) & _dilate(~want)
    return (got.astype(bool) != want) & ~_dilate(edge)


def test_the_grid_is_pons_camera_frame_grid():
    assert GRID.shape == (196, 200)
    x, z = GRID.centres()
    assert (x[0], x[-1], z[0], z[-1]) == (-25.0, 24.75, 1.0, 49.75)
    np.testing.assert_allclose(GRID.to_cells([[-25.0, 1.0], [0.0, 10.0]]), [[0, 0], [100, 36]])
    assert len(PON_CLASSES) == 14 and set(TABLE_CLASSES) <= set(PON_CLASSES) and len(TABLE_CLASSES) == 11
    assert OBJECT_CLASSES[0] == "car" and list(MAP_CLASSES.values())[-1] == "carpark_area"


def test_the_bev_grid_view_has_pons_cell_centres_in_the_plane_frame():
    """Every bevkit cell centre of ``as_bev_grid``, moved back to the camera frame, is the PON
    cell centre that ``to_bev_raster`` puts there."""
    bev = GRID.as_bev_grid()
    assert bev.shape == (196, 200)
    centres = bev.cell_centers(dtype=torch.float64).numpy()  # [196, 200, 2] plane (x, y)
    camera_from_plane = np.linalg.inv(PLANE_FROM_CAMERA)
    n = centres.shape[0] * centres.shape[1]
    plane = np.concatenate([centres.reshape(n, 2), np.zeros((n, 1)), np.ones((n, 1))], axis=1)
    cam = (plane @ camera_from_plane.T)[:, [0, 2]].reshape(*centres.shape[:2], 2)  # camera (x, z)
    x, z = GRID.centres()
    pon_xz = np.stack(np.broadcast_arrays(x[None, :], z[:, None]), axis=-1)  # [196, 200, 2]
    np.testing.assert_allclose(cam, to_bev_raster(np.moveaxis(pon_xz, -1, 0)).transpose(1, 2, 0), atol=1e-12)


def test_fov_mask_equals_projecting_each_cell_centre():
    K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    got = fov_mask(GRID, K, 1600)
    x, z = GRID.centres()
    want = np.zeros_like(got)
    for i, zc in enumerate(z):
        for j, xc in enumerate(x):
            p = K @ np.array([xc, 0.0, zc])
            want[i, j] = 0 <= p[0] / p[2] < 1600
    np.testing.assert_array_equal(got, want)
    assert 0.2 < got.mean() < 0.8  # a 65-degree camera sees part of the 90-degree grid


def test_occlusion_by_a_lidar_wall_hand_worked():
    """Points every centimetre on a wall at z = 12 m across x in [-10, 10]: cells in front of it
    are seen, cells behind it or beside its rays are not."""
    wall_x = np.arange(-10.0, 10.0, 0.01)
    points = np.stack([wall_x, np.zeros_like(wall_x), np.full_like(wall_x, 12.0)], axis=1)
    occluded = occlusion_mask(GRID, points)
    x, z = GRID.centres()
    ratio = np.abs(x[None, :] / z[:, None])
    depth = np.broadcast_to(z[:, None], ratio.shape)
    margin = 2 * GRID.resolution / GRID.z_max
    inside = ratio < 10.0 / 12.0 - margin
    assert not occluded[inside & (depth < 11.9)].any()
    assert occluded[depth > 12.1].all()
    assert occluded[ratio > 10.0 / 12.0 + margin].all()
    assert occlusion_mask(GRID, np.zeros((0, 3))).all()  # no lidar: nothing is known to be seen


def test_a_hand_placed_box_fills_its_footprint_in_the_camera_plane():
    """A camera at the global origin looking along global +x (camera x = global -y): a 2 m x 4 m
    box 10 m ahead, 3 m to the left, lands at camera x = -3, z = 10."""
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in global
    cam_to_global = make_transform(R, [0.0, 0.0, 1.5])
    box = Box([10.0, 3.0, 0.8], [2.0, 4.0, 1.6], Quaternion(axis=[0, 0, 1], angle=0.0), name="vehicle.car")
    masks, unmapped = object_masks([box], cam_to_global, GRID)
    car = masks[OBJECT_CLASSES.index("car")]
    rows, cols = np.nonzero(car)
    x, z = GRID.centres()
    # Length 4 m along global x = camera z, width 2 m along global y = camera -x.
    assert (x[cols].min(), x[cols].max()) == (-4.0, -2.0)
    assert (z[rows].min(), z[rows].max()) == (8.0, 12.0)
    assert car.sum() == 9 * 17 and not unmapped.any()
    np.testing.assert_allclose(camera_plane_affine(cam_to_global) @ [-3.0, 10.0, 1.0], [10.0, 3.0, 1.0])
    animal = Box([10.0, 3.0, 0.4], [0.5, 1.0, 0.8], Quaternion(), name="animal")
    masks, unmapped = object_masks([animal], cam_to_global, GRID)
    assert not masks.any() and unmapped.any()  # no detection class: ignored, as PON does


def _camera_tokens(nusc, channel="CAM_FRONT"):
    return [s["data"][channel] for s in nusc.sample]


def test_object_masks_equal_the_devkits_camera_frame_boxes(world, nusc):
    """Point-in-polygon of every cell centre in the devkit's own camera-frame boxes (its 3D
    moves, not the plane affine); a cell may differ only within one cell of a box's edge, where
    PON's rounded vertices move the outline by up to half a cell."""
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.utils.geometry_utils import BoxVisibility
    from shapely import points
    from shapely.ops import unary_union

    from bevkit.data.pon import sensor_to_global

    x, z = GRID.centres()
    xx, zz = np.meshgrid(x, z)
    checked = 0
    for token in _camera_tokens(nusc):
        cam_to_global = sensor_to_global(nusc, nusc.get("sample_data", token))
        masks, _ = object_masks(nusc.get_boxes(token), cam_to_global, GRID)
        _, boxes, _ = nusc.get_sample_data(token, box_vis_level=BoxVisibility.NONE)
        for k, name in enumerate(OBJECT_CLASSES):
            polygons = [
                Polygon(box.bottom_corners()[[0, 2]].T)  # camera (x, z)
                for box in boxes
                if category_to_detection_name(box.name) == name
            ]
            want = np.zeros(GRID.shape, bool)
            for polygon in polygons:
                want |= contains_xy(polygon, xx, zz)
            rows, cols = np.nonzero(masks[k].astype(bool) != want)
            if rows.size:
                outline = unary_union([p.boundary for p in polygons])
                far = outline.distance(points(np.stack([x[cols], z[rows]], 1))) > GRID.resolution
                assert not far.any(), f"{name}: {int(far.sum())} cells differ away from the outlines"
            checked += int(want.sum())
    assert checked > 100, "the test world must put objects in front of its cameras"


def test_map_masks_equal_the_devkits_get_map_mask(world, nusc):
    from nuscenes.map_expansion.map_api import NuScenesMap

    from bevkit.data.pon import sensor_to_global

    res, half = 0.25, 80.0
    n = int(2 * half / res)
    totals = np.zeros(len(MAP_CLASSES), int)
    for token in _camera_tokens(nusc)[:3]:
        sd = nusc.get("sample_data", token)
        scene = nusc.get("scene", nusc.get("sample", sd["sample_token"])["scene_token"])
        location = nusc.get("log", scene["log_token"])["location"]
        nusc_map = NuScenesMap(dataroot=str(world.root), map_name=location)
        cam_to_global = sensor_to_global(nusc, sd)
        got = map_masks(nusc_map, cam_to_global, GRID)
        cx, cy = cam_to_global[:2, 3]
        canvas = nusc_map.get_map_mask((cx, cy, 2 * half, 2 * half), 0.0, list(MAP_CLASSES.values()), (n, n))
        # Each cell centre to global (x, y), then to the axis-aligned canvas's pixel.
        x, z = GRID.centres()
        xz1 = np.stack(np.broadcast_arrays(x[None, :], z[:, None], 1.0), axis=-1)
        xy = xz1 @ camera_plane_affine(cam_to_global)[:2].T
        col = np.floor((xy[..., 0] - (cx - half)) / res).astype(int)
        row = np.floor((xy[..., 1] - (cy - half)) / res).astype(int)
        for k in range(len(MAP_CLASSES)):
            want = canvas[k][row, col]
            assert not _off_the_boundary(got[k], want).any(), list(MAP_CLASSES)[k]
            totals[k] += int(want.sum())
    assert totals[0] > 1000, f"the test world's cameras must see road: {totals}"


def test_pon_targets_of_a_camera(world, nusc):
    from nuscenes.map_expansion.map_api import NuScenesMap

    token = _camera_tokens(nusc)[0]
    scene = nusc.get("scene", nusc.sample[0]["scene_token"])
    nusc_map = NuScenesMap(dataroot=str(world.root), map_name=nusc.get("log", scene["log_token"])["location"])
    targets = pon_targets(nusc, nusc_map, token)
    assert targets.masks.shape == (14, 196, 200) and targets.masks.dtype == bool
    assert targets.valid.shape == (196, 200)
    # Some of the grid is seen and some is not (beside the image, behind surfaces).
    assert 0.05 < targets.valid.mean() < 0.95
    assert targets.of("drivable_area")[targets.valid].any()
    with pytest.raises(ValueError, match="'tram' is not one of PON's 14 classes: drivable_area"):
        targets.of("tram")


def _lidar_in_camera_by_the_devkit(nusc, cam: dict) -> np.ndarray:
    """The keyframe's LIDAR_TOP points in the camera frame, moved the devkit's own way
    (``map_pointcloud_to_image``: lidar -> ego -> global -> ego at the camera's time -> camera)."""
    from nuscenes.utils.data_classes import LidarPointCloud
    from pyquaternion import Quaternion

    lidar = nusc.get("sample_data", nusc.get("sample", cam["sample_token"])["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(nusc.get_sample_data_path(lidar["token"]))
    for record in (
        nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]),
        nusc.get("ego_pose", lidar["ego_pose_token"]),
    ):
        pc.rotate(Quaternion(record["rotation"]).rotation_matrix)
        pc.translate(np.array(record["translation"]))
    for record in (
        nusc.get("ego_pose", cam["ego_pose_token"]),
        nusc.get("calibrated_sensor", cam["calibrated_sensor_token"]),
    ):
        pc.translate(-np.array(record["translation"]))
        pc.rotate(Quaternion(record["rotation"]).rotation_matrix.T)
    return pc.points[:3].T


def test_occlusion_equals_a_brute_force_ray_cast_of_the_worlds_lidar(world, nusc):
    """Each cell's ray (PON's ``x / z`` bin), then every lidar point on it: the cell is seen when a
    point of its ray lies at or beyond it. Points and cells are walked one by one in Python, from
    points the devkit moved; the targets' valid cells (bevkit's own move of the points) agree."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    token = _camera_tokens(nusc)[0]
    cam = nusc.get("sample_data", token)
    points = _lidar_in_camera_by_the_devkit(nusc, cam)
    width = GRID.resolution / GRID.z_max
    offset, rays = GRID.x_min / width, int((GRID.x_max - GRID.x_min) / width)
    deepest: dict[int, float] = {}
    for px, _, pz in points:
        if pz <= 0:
            continue
        ray = round(px / pz / width - offset)
        if 0 < ray < rays:
            deepest[ray] = max(deepest.get(ray, 0.0), pz)
    x, z = GRID.centres()
    seen = np.zeros(GRID.shape, bool)
    for i in range(len(z)):
        for j in range(len(x)):
            seen[i, j] = deepest.get(round(x[j] / z[i] / width - offset), 0.0) >= z[i]
    assert 0.05 < seen.mean() < 0.95
    np.testing.assert_array_equal(occlusion_mask(GRID, points), ~seen)
    scene = nusc.get("scene", nusc.get("sample", cam["sample_token"])["scene_token"])
    nusc_map = NuScenesMap(dataroot=str(world.root), map_name=nusc.get("log", scene["log_token"])["location"])
    valid = pon_targets(nusc, nusc_map, token).valid
    K = np.asarray(nusc.get("calibrated_sensor", cam["calibrated_sensor_token"])["camera_intrinsic"])
    in_view = fov_mask(GRID, K, cam["width"])
    assert not (valid & ~seen).any()  # a valid cell is always one the lidar saw
    # ... and a seen cell in view is valid unless a box of a class PON does not map covers it.
    assert (in_view & seen & ~valid).mean() < 0.01
