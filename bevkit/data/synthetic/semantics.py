"""Exact per-pixel semantic labels of the synthetic world's camera images.

The renderer knows what every pixel shows: the sky, a ground texel (terrain, road, walkway,
carpark, white or yellow paint) or the winning part of an object. These labels supervise the
backbone and teacher stand-ins that bevkit pre-trains on a pretraining world
(``docs/pretraining.md``); the BEV tasks never read them.

Layout: ``<dataroot>/semantics/<CHANNEL>/<image file stem>.png``, one per keyframe camera
image, the same size as the image. Format: 8-bit grey PNG, the value is the index into
:data:`SEMANTIC_CLASSES`.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from bevkit.data.augmentation import warp_nearest

from .ground import CARPARK, PAINT_WHITE, PAINT_YELLOW, ROAD, TERRAIN, WALKWAY

__all__ = [
    "SEMANTIC_CLASSES",
    "SKY",
    "VEHICLE",
    "PEDESTRIAN",
    "STRUCTURE",
    "GROUND_TO_SEMANTIC",
    "object_semantic_class",
    "semantics_path",
    "encode_semantics_png",
    "load_semantics",
    "input_semantics",
]

#: Label index -> name. ``structure`` is every unannotated object (poles, trees, walls, buildings).
SEMANTIC_CLASSES = (
    "sky",
    "terrain",
    "road",
    "walkway",
    "carpark",
    "paint_white",
    "paint_yellow",
    "vehicle",
    "pedestrian",
    "structure",
)
SKY, VEHICLE, PEDESTRIAN, STRUCTURE = 0, 7, 8, 9

#: Ground texture label (:mod:`.ground`) -> semantic label.
GROUND_TO_SEMANTIC = np.zeros(6, dtype=np.uint8)
for _ground, _name in (
    (TERRAIN, "terrain"),
    (ROAD, "road"),
    (WALKWAY, "walkway"),
    (CARPARK, "carpark"),
    (PAINT_WHITE, "paint_white"),
    (PAINT_YELLOW, "paint_yellow"),
):
    GROUND_TO_SEMANTIC[_ground] = SEMANTIC_CLASSES.index(_name)


def object_semantic_class(category: str | None) -> int:
    """The label of an object of nuScenes ``category`` (None: an unannotated distractor)."""
    if category is None:
        return STRUCTURE
    if category.startswith("vehicle."):
        return VEHICLE
    if category.startswith("human.pedestrian."):
        return PEDESTRIAN
    return STRUCTURE


def semantics_path(dataroot, image_filename: str) -> Path:
    """Path of the label map of a camera image, given its nuScenes ``filename`` (``samples/CAM_X/stem.jpg``).

    Raises:
        ValueError: if ``image_filename`` is not ``samples/<CHANNEL>/<name>``.
    """
    p = PurePosixPath(str(image_filename).replace("\\", "/"))
    if len(p.parts) < 3 or p.parts[-3] != "samples":
        raise ValueError(
            "semantics_path: expected a keyframe filename like 'samples/CAM_FRONT/x.jpg', "
            f"got {image_filename!r}"
        )
    return Path(dataroot) / "semantics" / p.parts[-2] / (p.stem + ".png")


def encode_semantics_png(labels: np.ndarray) -> bytes:
    """PNG bytes of ``[H, W]`` uint8 labels."""
    labels = np.asarray(labels)
    if labels.dtype != np.uint8 or labels.ndim != 2:
        raise TypeError(f"semantic labels must be [H, W] uint8, got {labels.shape} {labels.dtype}")
    ok, buf = cv2.imencode(".png", labels, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("semantic label PNG encoding failed")
    return buf.tobytes()


def load_semantics(path) -> np.ndarray:
    """Read a label map: ``[H, W]`` uint8.

    Raises:
        FileNotFoundError: if ``path`` does not exist (worlds of generator version 1 have none).
        ValueError: if the file is not an 8-bit single-channel PNG of valid labels.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"no semantic labels at {path}; the world was generated before they existed: generate it "
            f"again (bevkit data synth, or delete the cached world)"
        )
    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if labels is None or labels.dtype != np.uint8 or labels.ndim != 2:
        raise ValueError(f"{path} is not a single-channel 8-bit label PNG")
    if int(labels.max(initial=0)) >= len(SEMANTIC_CLASSES):
        raise ValueError(f"{path} holds labels >= {len(SEMANTIC_CLASSES)}: not a bevkit semantic map")
    return labels


def input_semantics(dataroot, image_filename: str, A: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """The labels of a camera image as the network sees it: ``[H, W]`` uint8 at ``out_hw``.

    ``A`` is the image's source-pixel affine (``ImageTransform.matrix()``); the labels are warped
    by it with nearest sampling, as exact depth maps are (``augmentation.warp_nearest``), so label,
    depth and image pixels line up. Pixels outside the source image get :data:`SKY` (0).
    """
    return warp_nearest(load_semantics(semantics_path(dataroot, image_filename)), A, out_hw)
