"""PON's monocular samples: each camera image of each keyframe on its own, with its targets on
PON's camera-frame grid (:mod:`bevkit.data.pon`), read through the real devkit.

A sample is a rig with one camera, so every view transform takes it unchanged: its reference
("ego") frame is the camera-plane frame :data:`~bevkit.data.pon.PLANE_FROM_CAMERA` (origin at
the camera, x forward, y left, z up along the camera's -y), whose BEV grid is
:meth:`PONGrid.as_bev_grid`. The image is resized whole to PON's input size, 800 x 600 by
default (not cropped: PON changes the aspect ratio), with the intrinsics scaled to match. bevkit's
backbones need sizes divisible by their coarsest stride (32), which 600 is not, so the image is
then padded at the bottom with black rows to the next multiple (800 x 608; the intrinsics do not
change): a departure from PON, whose FPN takes any size.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from bevkit.geometry import resize_affine
from bevkit.io import atomic_write

from .cache import default_cache_dir
from .depth import ReferenceDepth
from .nuscenes_dataset import _check_root_and_version, resolve_split
from .pon import (
    PLANE_FROM_CAMERA,
    PONGrid,
    layer_polygons,
    pon_targets,
    sensor_to_global,
    to_bev_raster,
)
from .protocol import CAMERAS, DataError
from .roots import data_root_identity

__all__ = ["PONDataset", "PON_INPUT_SIZE", "PON_TARGETS_VERSION", "collate_pon"]

#: PON's input ``(height, width)`` (``img_size: [800, 600]`` in its configs, width first).
PON_INPUT_SIZE = (600, 800)
#: Bumped whenever :func:`~bevkit.data.pon.pon_targets` changes its output: part of the cache key.
PON_TARGETS_VERSION = 1


class PONDataset(torch.utils.data.Dataset):
    """(keyframe, camera) pairs of a split, in scene order, then camera order.

    Each item holds ``images [1, 3, H, W]`` float in [0, 1], ``intrinsics [1, 3, 3]`` for
    ``(H, W)``, ``cam_to_ego [1, 4, 4]`` (camera to the camera-plane frame), ``ego_pose [4, 4]``
    (camera-plane frame to global), ``labels [14, X, Y]`` bool in :data:`PON_CLASSES` order and
    ``valid [X, Y]`` bool on the grid's bevkit raster (row 0 farthest, column 0 leftmost),
    ``sample_token`` and ``camera``.

    Args:
        root, version, split: the data root, its version, and a split (``pon_train`` /
            ``pon_val`` on nuScenes trainval, or a synthetic world's own).
        cameras: the channels whose images become samples (PON uses all six).
        grid: PON's grid.
        input_size: ``(height, width)`` the images are resized to.
        pad_multiple: black rows added at the bottom up to a multiple of this (1: none).
        depth_source: None, or a file-based reference depth (``"exact"``, ``"dir:<path>"``; see
            :class:`~bevkit.data.depth.ReferenceDepth`), resized like the image: ``depth [1, 1, H, W]``
            and ``depth_valid`` are added to each item.
        max_samples: keep N items, evenly spaced over the split (so every scene counts).
        cache_targets: keep each item's targets in a cache file (they cost a lidar ray cast):
            ``<cache_dir>/<version>/<root identity>/pon-<grid>-v<PON_TARGETS_VERSION>/<token>.npz``.
        cache_dir: the cache root; None for :func:`~bevkit.data.cache.default_cache_dir`.
    """

    def __init__(
        self,
        root,
        version: str = "v1.0-trainval",
        split: str = "pon_train",
        cameras=CAMERAS,
        grid: PONGrid = PONGrid(),  # noqa: B008 - frozen dataclass
        input_size: tuple[int, int] = PON_INPUT_SIZE,
        pad_multiple: int = 32,
        depth_source: str | None = None,
        max_samples: int | None = None,
        cache_targets: bool = False,
        cache_dir=None,
    ) -> None:
        self.root, self.version, self.split = Path(root).expanduser(), str(version), str(split)
        self.grid, self.input_size, self.cameras = grid, tuple(int(v) for v in input_size), tuple(cameras)
        if pad_multiple < 1:
            raise DataError(f"pad_multiple must be at least 1, got {pad_multiple}")
        self.pad_multiple = int(pad_multiple)
        _check_root_and_version(self.root, self.version)
        self._nusc = None
        scenes = set(resolve_split(self.root, self.version, self.split, [s["name"] for s in self.nusc.scene]))
        self.items: list[tuple[str, str]] = []
        self._location: dict[str, str] = {}
        self._scene_of: dict[str, str] = {}  # sample token -> scene name
        for scene in self.nusc.scene:
            if scene["name"] not in scenes:
                continue
            token = scene["first_sample_token"]
            while token:
                sample = self.nusc.get("sample", token)
                missing = [c for c in self.cameras if c not in sample["data"]]
                if missing:
                    raise DataError(f"sample {token} has no {', '.join(missing)}; pass cameras= the rig has")
                self.items += [(token, channel) for channel in self.cameras]
                self._location[token] = self.nusc.get("log", scene["log_token"])["location"]
                self._scene_of[token] = scene["name"]
                token = sample["next"]
        if max_samples is not None and 0 < max_samples < len(self.items):
            picks = np.linspace(0, len(self.items) - 1, max_samples).round().astype(int)
            self.items = [self.items[i] for i in picks]
        self._maps: dict = {}
        self.depth = ReferenceDepth(depth_source, self.root) if depth_source else None
        if self.depth is not None and self.depth.kind == "lidar":
            raise DataError(
                "PONDataset reads depth maps from files (exact, dir:<path>); lidar depth is not built for "
                "PON's samples: give depth_source=None"
            )
        self.target_dir = self._target_dir(cache_dir) if cache_targets else None

    def _target_dir(self, cache_dir) -> Path:
        """The folder of this data's and grid's cached targets (see the class docstring)."""
        blob = json.dumps(self.grid.as_dict(), sort_keys=True, default=str).encode()
        key = f"pon-{hashlib.sha1(blob).hexdigest()[:8]}-v{PON_TARGETS_VERSION}"
        base = default_cache_dir(self.root) if cache_dir is None else Path(cache_dir).expanduser()
        return base / self.version / data_root_identity(self.root, self.version) / key

    def __len__(self) -> int:
        return len(self.items)

    @property
    def nusc(self):
        """The devkit ``NuScenes``, loaded on first use (and again in each DataLoader worker)."""
        if self._nusc is None:
            from nuscenes.nuscenes import NuScenes

            try:
                self._nusc = NuScenes(version=self.version, dataroot=str(self.root), verbose=False)
            except (OSError, ValueError, KeyError, AssertionError) as err:
                raise DataError(
                    f"the devkit cannot load {self.version} under {self.root} "
                    f"({type(err).__name__}: {err}); check its tables or regenerate it"
                ) from None
        return self._nusc

    def identity(self) -> dict:
        """What this dataset is, for results: version, split, size, a hash of the items, grid, cameras."""
        digest = hashlib.sha1("\n".join(f"{t}/{c}" for t, c in self.items).encode()).hexdigest()[:12]
        return {
            "version": self.version,
            "split": self.split,
            "num_samples": len(self),
            "num_scenes": len({self._scene_of.get(t) for t, _ in self.items}),
            "samples_hash": digest,
            "setting": "pon",
            "cameras": list(self.cameras),
            "input_size": list(self.input_size),
            "pad_multiple": self.pad_multiple,
            "grid": self.grid.as_dict(),
            "targets_version": PON_TARGETS_VERSION,
        }

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_nusc"], state["_maps"] = None, {}  # reloaded in the worker, not pickled
        return state

    def _map(self, location: str):
        """``(NuScenesMap, layer -> polygons)`` of a location, extracted once per process."""
        if location not in self._maps:
            from nuscenes.map_expansion.map_api import NuScenesMap

            from .pon import MAP_CLASSES

            nusc_map = NuScenesMap(dataroot=str(self.root), map_name=location)
            self._maps[location] = (
                nusc_map,
                {layer: layer_polygons(nusc_map, layer) for layer in MAP_CLASSES.values()},
            )
        return self._maps[location]

    def targets(self, sample_token: str, sd: dict) -> tuple[np.ndarray, np.ndarray]:
        """``(labels [14, X, Y], valid [X, Y])`` bool on the bevkit raster, from the cache where present."""
        path = None if self.target_dir is None else self.target_dir / f"{sd['token']}.npz"
        if path is not None and path.is_file():
            try:
                with np.load(path) as npz:
                    shape = tuple(npz["shape"])
                    bits = np.unpackbits(npz["bits"])[: int(np.prod(shape))].reshape(shape).astype(bool)
                return bits[:-1], bits[-1]
            except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
                pass  # a damaged file is recomputed and replaced
        nusc_map, polygons = self._map(self._location[sample_token])
        t = pon_targets(self.nusc, nusc_map, sd["token"], self.grid, polygons)
        labels, valid = to_bev_raster(t.masks), to_bev_raster(t.valid)
        if path is not None:
            self._cache(path, np.concatenate([labels, valid[None]]))
        return labels, valid

    def _cache(self, path: Path, stacked: np.ndarray) -> None:
        try:
            with atomic_write(path, "wb") as fh:
                np.savez_compressed(fh, bits=np.packbits(stacked), shape=np.asarray(stacked.shape))
        except PermissionError:
            raise DataError(
                f"cannot write the target cache under {self.target_dir.parent.parent}; give data.cache_dir= "
                "(or BEVKIT_CACHE_DIR) a writable folder"
            ) from None

    def __getitem__(self, index: int) -> dict:
        sample_token, channel = self.items[index]
        sd = self.nusc.get("sample_data", self.nusc.get("sample", sample_token)["data"][channel])
        labels, valid = self.targets(sample_token, sd)
        height, width = self.input_size
        image = Image.open(self.root / sd["filename"]).convert("RGB").resize((width, height), Image.BILINEAR)
        K = np.asarray(self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"])
        K = resize_affine(width / sd["width"], height / sd["height"]) @ K  # bevkit's half-pixel rule
        plane_to_global = sensor_to_global(self.nusc, sd) @ np.linalg.inv(PLANE_FROM_CAMERA)
        padded = np.zeros((-(-height // self.pad_multiple) * self.pad_multiple, width, 3), np.uint8)
        padded[:height] = np.asarray(image)
        item = {
            "images": torch.from_numpy(padded.transpose(2, 0, 1).copy()).float().div_(255)[None],
            "intrinsics": torch.from_numpy(K).float()[None],
            "cam_to_ego": torch.from_numpy(PLANE_FROM_CAMERA).float()[None],
            "ego_pose": torch.from_numpy(plane_to_global),
            "labels": torch.from_numpy(np.ascontiguousarray(labels)),
            "valid": torch.from_numpy(np.ascontiguousarray(valid)),
            "sample_token": sample_token,
            "camera": channel,
        }
        if self.depth is not None:
            item["depth"] = torch.from_numpy(self._depth(sd, padded.shape[0]))[None, None]
            item["depth_valid"] = item["depth"] > 0
        return item

    def _depth(self, sd: dict, padded_height: int) -> np.ndarray:
        """``[H_padded, W]`` reference depth of a camera image, resized like it, zero in the padding."""
        height, width = self.input_size
        depth = np.zeros((padded_height, width), np.float32)
        A = resize_affine(width / sd["width"], height / sd["height"])
        path = self.depth.depth_file(sd["channel"], sd["filename"])
        source_hw = (int(sd["height"]), int(sd["width"]))
        depth[:height] = self.depth.from_file(path, source_hw, A, (height, width), sd["sample_token"])
        return depth


def collate_pon(items: list[dict]):
    """Collate :class:`PONDataset` items into a :class:`~bevkit.data.batch.Batch` of one-camera rigs
    (``images [B, 1, 3, H, W]``) whose ``classes`` holds ``labels [B, 14, X, Y]`` and ``valid [B, X, Y]``.
    """
    from .batch import Batch, ClassTargets, stack_rigs

    if not items:
        raise ValueError("collate_pon got an empty list")
    images, cameras = stack_rigs(items)
    depth = depth_valid = None
    if items[0].get("depth") is not None:
        depth = torch.stack([it["depth"] for it in items])
        depth_valid = torch.stack([it["depth_valid"] for it in items])
    return Batch(
        images=images,
        cameras=cameras,
        ego_pose=torch.stack([it["ego_pose"] for it in items]),
        targets={},
        depth=depth,
        depth_valid=depth_valid,
        sample_tokens=[it["sample_token"] for it in items],
        classes=ClassTargets(
            torch.stack([it["labels"] for it in items]), torch.stack([it["valid"] for it in items])
        ),
        item_keys=[f"{it['sample_token']}/{it['camera']}" for it in items],
    )
