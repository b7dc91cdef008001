"""PON's multi-class setting (Roddick and Cipolla, CVPR 2020): the camera-frame grid, the 14
classes, and one camera's targets with their lidar visibility mask, through the devkit.

Every definition follows PON's public code (tom-roddick/mono-semantic-maps, commit 5d365c2:
``configs/defaults.yml``, ``src/data/utils.py``, ``src/data/nuscenes/utils.py`` and
``scripts/make_nuscenes_labels.py``), and ``docs/protocol.md`` ("PON's multi-class setting")
records each one:

- **Grid.** The camera's own frame, seen from above: x to the right across ``[-25, 25)`` m
  and z forward along ``[1, 50)`` m, 0.25 m cells, ``[196, 200]`` (row = z, col = x; row 0
  nearest the camera). PON draws with ``cv2.fillPoly`` on ``(p - (x_min, z_min)) / res``
  rounded to integers and samples its masks at ``arange(x_min, x_max, res)``, so the centre
  of cell ``(i, j)`` is ``(x_min + j res, z_min + i res)``: the grid's corners, not its
  half-cell offsets. bevkit keeps that convention, so its targets equal PON's cell for cell.
- **Plane.** Points go from the global frame to the camera's ``(x, z)`` plane through the
  camera-to-global transform's x and z columns (PON's ``[[0, 1, 3]][:, [0, 2, 3]]`` affine):
  the camera's y axis is taken as vertical, so heights are dropped.
- **Classes.** 4 map layers (``drivable_area``, ``ped_crossing``, ``walkway``,
  ``carpark_area``) and the devkit's 10 detection classes (``category_to_detection_name``);
  the paper's table shows 11 of the 14 (:data:`TABLE_CLASSES`).
- **Ignored cells.** A cell is ignored in loss and IoU when it is outside the image's
  columns (PON's ``get_visible_mask``), when the lidar sweep does not reach it (PON's
  ``get_occlusion_mask``: rays binned by ``x / z``, a cell is occluded when the farthest
  lidar point of its ray is nearer than the cell), or when a box of a category without a
  detection class (an animal, debris, an emergency vehicle) covers it (PON draws those into
  its ignore mask).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bevkit.geometry import BEVGrid, invert_rigid, make_transform

from .protocol import DataError

__all__ = [
    "PON_CLASSES",
    "MAP_CLASSES",
    "OBJECT_CLASSES",
    "TABLE_CLASSES",
    "PON_CLASS_WEIGHTS",
    "PON_PRIORS",
    "PONGrid",
    "PONTargets",
    "PLANE_FROM_CAMERA",
    "camera_plane_affine",
    "to_bev_raster",
    "fov_mask",
    "occlusion_mask",
    "rasterize_polygon",
    "object_masks",
    "map_masks",
    "pon_targets",
    "layer_polygons",
    "sensor_to_global",
]

#: PON's 14 classes in its label order (``NUSCENES_CLASS_NAMES``).
PON_CLASSES = (
    "drivable_area",
    "ped_crossing",
    "walkway",
    "carpark",
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
#: The map classes and the devkit map layer each is drawn from.
MAP_CLASSES = {
    "drivable_area": "drivable_area",
    "ped_crossing": "ped_crossing",
    "walkway": "walkway",
    "carpark": "carpark_area",
}
#: The object classes: the devkit's detection names, in its order.
OBJECT_CLASSES = PON_CLASSES[4:]
#: PON's class weights of positive cells in its balanced BCE (``configs/defaults.yml``), per class.
PON_CLASS_WEIGHTS = (1.7, 5.9, 3.3, 4.6, 8.0, 10.3, 10.6, 6.9, 11.8, 30.1, 33.6, 41.2, 44.3, 15.9)
#: PON's prior probability of a positive cell per class, which its classifier's bias starts at.
PON_PRIORS = (
    0.44679,
    0.02407,
    0.14491,
    0.02994,
    0.02086,
    0.00477,
    0.00156,
    0.00189,
    0.00084,
    0.00119,
    0.00019,
    0.00012,
    0.00031,
    0.00176,
)
#: The 11 classes of the multi-class tables (PON, DiffBEV, TaDe, Splat2BEV), in their column order.
TABLE_CLASSES = (
    "drivable_area",
    "walkway",
    "ped_crossing",
    "carpark",
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
)


@dataclass(frozen=True)
class PONGrid:
    """PON's camera-frame grid: ``x`` in ``[x_min, x_max)``, ``z`` in ``[z_min, z_max)``, metres."""

    x_min: float = -25.0
    z_min: float = 1.0
    x_max: float = 25.0
    z_max: float = 50.0
    resolution: float = 0.25

    @property
    def shape(self) -> tuple[int, int]:
        """``(n_z, n_x)``: rows along z (forward), columns along x (right); ``(196, 200)`` by default."""
        return (
            int((self.z_max - self.z_min) / self.resolution),
            int((self.x_max - self.x_min) / self.resolution),
        )

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x [n_x], z [n_z])``: the camera-frame coordinates of the cells (PON's ``arange``)."""
        n_z, n_x = self.shape
        return self.x_min + self.resolution * np.arange(n_x), self.z_min + self.resolution * np.arange(n_z)

    def to_cells(self, xz: np.ndarray) -> np.ndarray:
        """Camera-frame ``(x, z) [..., 2]`` to continuous ``(col, row)``, integer at cell centres."""
        xz = np.asarray(xz, dtype=np.float64)
        return (xz - np.array([self.x_min, self.z_min])) / self.resolution

    def as_bev_grid(self, z_bounds: tuple[float, float] = (-4.0, 2.0)) -> BEVGrid:
        """The same cells as a :class:`BEVGrid` of the camera-plane frame (:data:`PLANE_FROM_CAMERA`).

        bevkit's rasters run row 0 at the front and column 0 at the left; a PON mask becomes one
        with :func:`to_bev_raster`. The cells' centres are PON's exactly, so the bounds sit half a
        cell off PON's extents: x (forward) in ``[z_min - res / 2, z_max - res / 2]``, y (left)
        in ``[-x_max + res / 2, -x_min + res / 2]``. ``z_bounds`` is PON's vertical region of
        interest (``ymin = -2``, ``ymax = 4`` m along the camera's y, pointing down), in the
        plane frame's up axis.
        """
        half = self.resolution / 2.0
        return BEVGrid(
            x_bounds=(self.z_min - half, self.z_max - half),
            y_bounds=(-self.x_max + half, -self.x_min + half),
            resolution=self.resolution,
            z_bounds=z_bounds,
        )

    def as_dict(self) -> dict:
        return {
            "frame": "camera (x right, z forward), cell (i, j) at (x_min + j res, z_min + i res)",
            "x": [self.x_min, self.x_max],
            "z": [self.z_min, self.z_max],
            "resolution": self.resolution,
            "shape": list(self.shape),
        }


@dataclass
class PONTargets:
    """One camera's targets: ``masks [14, n_z, n_x]`` bool in :data:`PON_CLASSES` order, and
    ``valid [n_z, n_x]`` bool (in the image, reached by the lidar, not an unmapped object)."""

    masks: np.ndarray
    valid: np.ndarray

    def of(self, name: str) -> np.ndarray:
        """The ``[n_z, n_x]`` mask of one class of :data:`PON_CLASSES`."""
        if name not in PON_CLASSES:
            raise DataError(f"{name!r} is not one of PON's 14 classes: {', '.join(PON_CLASSES)}")
        return self.masks[PON_CLASSES.index(name)]


#: The monocular sample's reference frame from the camera's: x forward (camera z), y left
#: (camera -x), z up (camera -y), origin at the camera; PON's plane is its z = 0 plane.
PLANE_FROM_CAMERA = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def to_bev_raster(mask: np.ndarray) -> np.ndarray:
    """PON-order ``[..., n_z, n_x]`` (row 0 nearest) to bevkit's ``[..., n_x, n_y]`` raster of
    :meth:`PONGrid.as_bev_grid` (row 0 farthest, column 0 leftmost): the rows reversed."""
    return np.ascontiguousarray(mask[..., ::-1, :])


def camera_plane_affine(cam_to_global: np.ndarray) -> np.ndarray:
    """``[3, 3]`` affine from camera-plane ``(x, z, 1)`` to global ``(x, y, 1)`` (PON's ``tfm``)."""
    T = np.asarray(cam_to_global, dtype=np.float64)
    return T[[0, 1, 3]][:, [0, 2, 3]]


def global_to_plane(xy_global: np.ndarray, cam_to_global: np.ndarray) -> np.ndarray:
    """Global ``(x, y) [N, 2]`` to camera-plane ``(x, z) [N, 2]`` (the inverse of the affine)."""
    inv = np.linalg.inv(camera_plane_affine(cam_to_global))
    xy = np.asarray(xy_global, dtype=np.float64)
    return xy @ inv[:2, :2].T + inv[:2, 2]


def rasterize_polygon(mask: np.ndarray, polygon_xz: np.ndarray, grid: PONGrid, value: int = 1) -> None:
    """Fill a camera-plane polygon ``[K, 2]`` into ``mask [n_z, n_x]`` in place, as PON does
    (vertices to cell units, rounded, ``cv2.fillPoly``: a cell is filled when its centre is
    inside the rounded polygon or on its edge)."""
    if len(polygon_xz) == 0:
        return
    cells = np.ascontiguousarray(grid.to_cells(polygon_xz)).round().astype(np.int32)
    cv2.fillPoly(mask, [cells], value)


def fov_mask(grid: PONGrid, intrinsics: np.ndarray, image_width: int) -> np.ndarray:
    """``[n_z, n_x]`` bool: cells whose centre projects inside the image's columns (PON's
    ``get_visible_mask``: ``0 <= f_u x / z + c_u < width``; the rows are not checked)."""
    K = np.asarray(intrinsics, dtype=np.float64)
    x, z = grid.centres()
    u = x[None, :] / z[:, None] * K[0, 0] + K[0, 2]
    return (u >= 0) & (u < image_width)


def occlusion_mask(grid: PONGrid, points_cam: np.ndarray) -> np.ndarray:
    """``[n_z, n_x]`` bool: cells no lidar ray passes through (PON's ``get_occlusion_mask``).

    Rays are bins of ``x / z`` of width ``res / z_max`` (the angle one cell spans at the far
    edge); a cell is occluded when the farthest lidar point of its bin (camera z) is nearer
    than the cell, so cells behind the first surface along each ray, and rays without points,
    are occluded.

    Args:
        points_cam: ``[N, 3]`` lidar points in the camera frame (OpenCV: x right, z forward).
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    ray_width = grid.resolution / grid.z_max
    ray_offset = grid.x_min / ray_width
    max_rays = int((grid.x_max - grid.x_min) / ray_width)
    depth = pts[:, 2]
    ahead = depth > 0
    ray = np.full(len(pts), -1.0)
    ray[ahead] = np.round(pts[ahead, 0] / depth[ahead] / ray_width - ray_offset)
    keep = ahead & (ray > 0) & (ray < max_rays)
    farthest = np.zeros(max_rays)
    np.maximum.at(farthest, ray[keep].astype(np.int64), depth[keep])
    x, z = grid.centres()
    cell_ray = np.round(x[None, :] / z[:, None] / ray_width - ray_offset).astype(np.int64)
    return farthest[cell_ray] < z[:, None]


def object_masks(boxes, cam_to_global: np.ndarray, grid: PONGrid) -> tuple[np.ndarray, np.ndarray]:
    """``(masks [10, n_z, n_x] uint8 in OBJECT_CLASSES order, unmapped [n_z, n_x] uint8)`` of
    devkit ``Box``es in the global frame: each box's bottom corners, moved into the camera
    plane, filled as one polygon. Boxes of categories without a detection class go to
    ``unmapped`` (ignored cells)."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    n_z, n_x = grid.shape
    masks = np.zeros((len(OBJECT_CLASSES), n_z, n_x), np.uint8)
    unmapped = np.zeros((n_z, n_x), np.uint8)
    for box in boxes:
        name = category_to_detection_name(box.name)
        target = masks[OBJECT_CLASSES.index(name)] if name in OBJECT_CLASSES else unmapped
        corners = global_to_plane(box.bottom_corners()[:2].T, cam_to_global)
        rasterize_polygon(target, corners, grid)
    return masks, unmapped


def layer_polygons(nusc_map, layer: str) -> list:
    """Every valid shapely polygon of a devkit map layer (``drivable_area`` records hold several)."""
    records = getattr(nusc_map, layer)
    if layer == "drivable_area":
        tokens = [t for r in records for t in r["polygon_tokens"]]
    else:
        tokens = [r["polygon_token"] for r in records]
    polygons = (nusc_map.extract_polygon(t) for t in tokens)
    return [p for p in polygons if p.is_valid]


def _fill_shapely(mask: np.ndarray, geometry, grid: PONGrid, to_plane) -> None:
    """Fill a (multi)polygon's exteriors and clear its holes, in camera-plane cells."""
    if geometry.is_empty:
        return
    if geometry.geom_type == "Polygon":
        rasterize_polygon(mask, to_plane(np.asarray(geometry.exterior.coords)), grid, 1)
        for hole in geometry.interiors:
            rasterize_polygon(mask, to_plane(np.asarray(hole.coords)), grid, 0)
        return
    for part in getattr(geometry, "geoms", []):
        if part.geom_type in ("Polygon", "MultiPolygon", "GeometryCollection"):
            _fill_shapely(mask, part, grid, to_plane)


def map_masks(nusc_map, cam_to_global: np.ndarray, grid: PONGrid, polygons=None) -> np.ndarray:
    """``[4, n_z, n_x]`` uint8 masks of the map classes (:data:`MAP_CLASSES` order).

    Each layer's polygons that meet the grid's patch (the grid rectangle moved to the global
    frame) are clipped to it, moved into the camera plane and filled, holes cleared (PON's
    ``get_layer_mask``). ``polygons`` (``layer -> [polygon]``) may be passed to reuse one map's
    extracted polygons across cameras; by default they are extracted here.
    """
    from shapely import affinity
    from shapely.geometry import box as shapely_box

    tfm = camera_plane_affine(cam_to_global)
    a, b, tx, c, d, ty = tfm.reshape(-1)[:6]
    patch = affinity.affine_transform(
        shapely_box(grid.x_min, grid.z_min, grid.x_max, grid.z_max), [a, b, c, d, tx, ty]
    )
    n_z, n_x = grid.shape
    out = np.zeros((len(MAP_CLASSES), n_z, n_x), np.uint8)
    for k, layer in enumerate(MAP_CLASSES.values()):
        of_layer = polygons[layer] if polygons is not None else layer_polygons(nusc_map, layer)
        for polygon in of_layer:
            if not polygon.intersects(patch):
                continue
            _fill_shapely(
                out[k], polygon.intersection(patch), grid, lambda p: global_to_plane(p, cam_to_global)
            )
    return out


def pon_targets(nusc, nusc_map, camera_token: str, grid: PONGrid = PONGrid(), polygons=None) -> PONTargets:
    """The targets of one camera ``sample_data`` token: its map and object masks, and the
    cells that count (in the image, reached by the keyframe's ``LIDAR_TOP`` sweep, not an
    unmapped object), all through the devkit."""
    from nuscenes.utils.data_classes import LidarPointCloud

    cam = nusc.get("sample_data", camera_token)
    cam_to_global = sensor_to_global(nusc, cam)
    objects, unmapped = object_masks(nusc.get_boxes(camera_token), cam_to_global, grid)
    static = map_masks(nusc_map, cam_to_global, grid, polygons)
    sample = nusc.get("sample", cam["sample_token"])
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cloud = LidarPointCloud.from_file(nusc.get_sample_data_path(lidar["token"])).points[:3].T
    lidar_to_cam = invert_rigid(cam_to_global) @ sensor_to_global(nusc, lidar)
    points_cam = cloud @ lidar_to_cam[:3, :3].T + lidar_to_cam[:3, 3]
    intrinsics = np.asarray(nusc.get("calibrated_sensor", cam["calibrated_sensor_token"])["camera_intrinsic"])
    valid = fov_mask(grid, intrinsics, cam["width"]) & ~occlusion_mask(grid, points_cam) & (unmapped == 0)
    masks = np.concatenate([static, objects]).astype(bool)
    return PONTargets(masks=masks, valid=valid)


def sensor_to_global(nusc, sample_data: dict) -> np.ndarray:
    """``sensor_to_global [4, 4]`` of a sample_data record: its ego pose times its calibration."""
    sensor = nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sample_data["ego_pose_token"])
    ego_to_global = make_transform(pose["rotation"], pose["translation"])
    return ego_to_global @ make_transform(sensor["rotation"], sensor["translation"])
