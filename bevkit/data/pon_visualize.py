"""A picture of one PON-setting sample (``bevkit data show setting=pon``): the camera image and
its 14-class targets on the camera-plane grid, with the cells the lidar did not see faded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from bevkit.geometry import BEVGrid
from bevkit.io import atomic_write

from .pon import PON_CLASSES

__all__ = ["CLASS_COLORS", "class_overlay", "draw_pon_sample"]

#: RGB per class, painted in PON's order (map classes first, objects on top).
CLASS_COLORS = {
    "drivable_area": (0.36, 0.38, 0.42),
    "ped_crossing": (0.85, 0.80, 0.62),
    "walkway": (0.32, 0.50, 0.36),
    "carpark": (0.45, 0.36, 0.55),
    "car": (0.20, 0.55, 1.00),
    "truck": (0.00, 0.80, 0.80),
    "bus": (0.95, 0.30, 0.80),
    "trailer": (0.60, 0.90, 0.30),
    "construction_vehicle": (1.00, 0.80, 0.00),
    "pedestrian": (1.00, 0.45, 0.10),
    "motorcycle": (0.90, 0.10, 0.10),
    "bicycle": (0.70, 0.40, 0.10),
    "traffic_cone": (1.00, 1.00, 1.00),
    "barrier": (0.55, 0.55, 0.55),
}
_BACKGROUND = np.asarray((0.10, 0.11, 0.13), np.float32)


def class_overlay(labels: np.ndarray, valid: np.ndarray, invalid_fade: float = 0.3) -> np.ndarray:
    """``[X, Y, 3]`` RGB of ``labels [14, X, Y]`` (PON_CLASSES order), cells not ``valid [X, Y]`` faded."""
    image = np.empty((*labels.shape[1:], 3), np.float32)
    image[:] = _BACKGROUND
    for k, name in enumerate(PON_CLASSES):
        image[labels[k].astype(bool)] = CLASS_COLORS[name]
    invalid = ~valid.astype(bool)
    image[invalid] = invalid_fade * image[invalid] + (1 - invalid_fade) * np.asarray((0.85, 0.85, 0.85))
    return image


def draw_pon_sample(item: dict, out_path, grid: BEVGrid) -> Path:
    """Draw a :class:`~bevkit.data.pon_dataset.PONDataset` item to a PNG; returns its path.

    Left the camera image as the network sees it (with its padding), right the targets on the
    camera-plane grid (forward up, the camera's left on the left, metres), cells outside the
    image or unseen by the lidar drawn pale; the legend lists the classes present.
    """
    out_path = Path(out_path)
    labels, valid = np.asarray(item["labels"]), np.asarray(item["valid"])
    fig = Figure(figsize=(13, 5.6), dpi=100, facecolor="white")
    cam, bev = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.35, 1.0]})
    cam.imshow(np.clip(np.asarray(item["images"][0]).transpose(1, 2, 0), 0, 1))
    cam.set_title(f"{item.get('camera', '?')} (input {tuple(item['images'].shape[-2:])})", fontsize=9)
    cam.axis("off")
    extent = (grid.y_bounds[1], grid.y_bounds[0], grid.x_bounds[0], grid.x_bounds[1])
    bev.imshow(class_overlay(labels, valid), extent=extent, interpolation="nearest")
    bev.set_xlabel("left of the camera (m)")
    bev.set_ylabel("forward (m)")
    present = [name for k, name in enumerate(PON_CLASSES) if (labels[k] & valid).any()]
    handles = [Patch(color=CLASS_COLORS[n], label=n.replace("_", " ")) for n in present]
    handles.append(Patch(color=(0.85, 0.85, 0.85), label="ignored (out of view or unseen by the lidar)"))
    bev.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    bev.set_title(f"PON targets, {valid.mean() * 100:.0f} % of cells valid", fontsize=9)
    fig.suptitle(f"sample {item.get('sample_token', '?')}, PON's setting", fontsize=10)
    fig.tight_layout()
    with atomic_write(out_path, "wb") as fh:
        fig.savefig(fh, format="png")
    return out_path
