"""Generate a synthetic world in the exact nuScenes on-disk format.

Layout under the data root::

    v1.0-bevkit-synth/<13 tables>.json, bevkit_splits.json
    maps/<map token>.png, maps/expansion/<location>.json
    samples/CAM_*/<scene>__CAM_*__<timestamp>.jpg, samples/LIDAR_TOP/*.pcd.bin
    sweeps/LIDAR_TOP/*.pcd.bin
    depth/CAM_*/<image stem>.png, semantics/CAM_*/<image stem>.png
    bevkit_world.json

Scenes are rendered one by one into a staging area beside the data root (see
:func:`staging_dir`), each recorded there when all of its files are written; the tables
and the marker follow when every scene is done, and the folder is renamed into place. A
data root therefore holds a complete world or nothing, an interrupted run continues from
its finished scenes, and the same arguments give byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import shutil
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from queue import Empty

import cv2
import numpy as np

from bevkit.geometry import make_transform, yaw_to_quaternion
from bevkit.io import exclusive_lock, write_json_atomic

from ..protocol import DataError
from ..roots import NUSCENES_TABLES
from .depth import encode_depth_png, exact_depth_path
from .layout import KEYFRAME_INTERVAL_S, VEHICLE_MIXES, SceneLayout, build_layout
from .map_expansion import LOCATIONS, MapExpansionBuilder, tile_centers
from .render import Frame, SceneRenderer, encode_jpeg
from .rig import (
    CAMERA_CALIBRATION,
    CAMERA_CHANNELS,
    LIDAR_CALIBRATION,
    LIDAR_CHANNEL,
    camera_intrinsics,
)
from .semantics import encode_semantics_png, semantics_path

__all__ = [
    "SYNTHETIC_VERSION",
    "GENERATOR_VERSION",
    "WORLD_MARKER",
    "SPLITS_FILE",
    "WorldConfig",
    "generate_world",
    "build_scene",
    "read_world_config",
    "scene_name",
    "SceneSpec",
    "visibility_token",
    "ANNOTATION_RANGE_M",
    "WorldExistsError",
    "staging_dir",
]

logger = logging.getLogger(__name__)

SYNTHETIC_VERSION = "v1.0-bevkit-synth"
# 2: per-pixel semantic labels (semantics/CAM_*/<stem>.png).
GENERATOR_VERSION = 2
WORLD_MARKER = "bevkit_world.json"
SPLITS_FILE = "bevkit_splits.json"
# Objects within this distance of the ego at some keyframe are annotated in every keyframe.
ANNOTATION_RANGE_M = 75.0
_SCENE_START_US = 1_533_000_000_000_000
_JPEG_QUALITY = 90

CATEGORIES = {
    "human.pedestrian.adult": "Adult subcategory.",
    "human.pedestrian.child": "Child subcategory.",
    "human.pedestrian.wheelchair": "Wheelchairs.",
    "human.pedestrian.stroller": "Strollers.",
    "human.pedestrian.personal_mobility": "A small, electric or self-propelled vehicle.",
    "human.pedestrian.police_officer": "Police officer.",
    "human.pedestrian.construction_worker": "Construction worker.",
    "animal": "All animals.",
    "vehicle.car": "Vehicle designed primarily for personal use.",
    "vehicle.motorcycle": "Gasoline or electric powered 2-wheeled vehicle.",
    "vehicle.bicycle": "Human or electric powered 2-wheeled vehicle.",
    "vehicle.bus.bendy": "Bendy bus subcategory.",
    "vehicle.bus.rigid": "Rigid bus subcategory.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo.",
    "vehicle.construction": "Vehicles primarily designed for construction.",
    "vehicle.emergency.ambulance": "All types of ambulances.",
    "vehicle.emergency.police": "All types of police vehicles.",
    "vehicle.trailer": "Any vehicle trailer.",
    "movable_object.barrier": "Temporary road barrier.",
    "movable_object.trafficcone": "All types of traffic cones.",
    "movable_object.pushable_pullable": "Objects that a pedestrian may push or pull.",
    "movable_object.debris": "Movable object that is left on the driveable surface.",
    "static_object.bicycle_rack": "Area or device intended to park or secure the bicycles.",
}
ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver or rider, is stationary but has an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}
VISIBILITY_LEVELS = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)


class WorldExistsError(DataError):
    """The output folder of a world already holds something and ``overwrite`` was not given."""


@dataclass(frozen=True)
class WorldConfig:
    """Sizes of a synthetic world (recorded in ``bevkit_world.json``)."""

    num_scenes: int = 24
    samples_per_scene: int = 10
    seed: int = 0
    image_width: int = 800
    image_height: int = 450
    val_fraction: float = 0.25
    lidar_beams: int = 32
    sweeps_per_sample: int = 1
    vehicle_mix: str = "nuscenes"  # a key of layout.VEHICLE_MIXES; "pon" for PON's multi-class setting

    def recorded(self) -> dict:
        """The fields the marker records and world identities hash.

        A setting added after the demo world existed is left out at its default, so the demo
        world's marker, identity and every cache keyed by it stay what they were.
        """
        d = asdict(self)
        if d["vehicle_mix"] == "nuscenes":
            del d["vehicle_mix"]
        return d

    def validate(self) -> None:
        checks = [
            (isinstance(self.num_scenes, int) and self.num_scenes >= 1, "num_scenes must be an integer >= 1"),
            (
                isinstance(self.samples_per_scene, int) and self.samples_per_scene >= 1,
                "samples_per_scene must be an integer >= 1",
            ),
            (
                isinstance(self.image_width, int)
                and isinstance(self.image_height, int)
                and self.image_width >= 32
                and self.image_height >= 32,
                "image_width and image_height must be >= 32",
            ),
            (0.0 <= self.val_fraction < 1.0, "val_fraction must be in [0, 1)"),
            (
                isinstance(self.lidar_beams, int) and self.lidar_beams >= 1,
                "lidar_beams must be an integer >= 1",
            ),
            (
                isinstance(self.sweeps_per_sample, int) and self.sweeps_per_sample >= 0,
                "sweeps_per_sample must be an integer >= 0",
            ),
            (isinstance(self.seed, int) and self.seed >= 0, "seed must be a non-negative integer"),
            (
                self.vehicle_mix in VEHICLE_MIXES,
                f"vehicle_mix must be one of {', '.join(VEHICLE_MIXES)}",
            ),
        ]
        for ok, msg in checks:
            if not ok:
                raise DataError(f"synthetic world: {msg} (got {self})")
        capacity = sum(len(tile_centers(loc)) for loc in LOCATIONS)
        if self.num_scenes > capacity:
            raise DataError(
                f"synthetic world: num_scenes={self.num_scenes} exceeds the {capacity} scene tiles "
                f"of the four official map canvases; generate fewer scenes"
            )

    def split(self) -> dict[str, list[str]]:
        """``{"train": names, "val": names}``; the last ``round(num_scenes * val_fraction)`` are val."""
        names = [scene_name(i) for i in range(self.num_scenes)]
        n_val = int(round(self.num_scenes * self.val_fraction))
        if self.val_fraction > 0 and self.num_scenes >= 2:
            n_val = min(max(n_val, 1), self.num_scenes - 1)
        return {"train": names[: self.num_scenes - n_val], "val": names[self.num_scenes - n_val :]}


def read_world_config(root) -> WorldConfig:
    """The :class:`WorldConfig` a world under ``root`` was generated with (from its marker file).

    Raises:
        FileNotFoundError: if ``root`` holds no ``bevkit_world.json``.
    """
    path = Path(root) / WORLD_MARKER
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {root} is not a generated synthetic world")
    with open(path, encoding="utf-8") as f:
        marker = json.load(f)
    defaults = asdict(WorldConfig())
    return WorldConfig(**{k: marker.get(k, defaults[k]) for k in defaults})


def scene_name(index: int) -> str:
    return f"synth-{index:04d}"


def visibility_token(visible: int, unoccluded: int) -> str:
    """nuScenes visibility token from visible over unoccluded pixels (summed over the six cameras)."""
    if unoccluded <= 0:
        return "1"
    frac = visible / unoccluded
    if frac < 0.4:
        return "1"
    if frac < 0.6:
        return "2"
    if frac < 0.8:
        return "3"
    return "4"


class _Tokens:
    """32-hex tokens from a seeded generator."""

    def __init__(self, seed_seq):
        self.rng = np.random.default_rng(seed_seq)

    def __call__(self) -> str:
        return self.rng.bytes(16).hex()


def _world_tokens(seed: int) -> _Tokens:
    return _Tokens([seed, 0x5EED, 0])


@dataclass
class SceneSpec:
    """One scene: its index, name, location, local and placed layouts, and its renderer."""

    index: int
    name: str
    location: str
    local: SceneLayout
    placed: SceneLayout
    renderer: SceneRenderer
    config: WorldConfig

    def ego_to_global(self, t: float) -> np.ndarray:
        x, y, yaw = self.placed.ego_pose(t)
        return make_transform(yaw_to_quaternion(yaw), [x, y, 0.0])

    def frame(self, t: float) -> Frame:
        return self.renderer.frame(t, self.ego_to_global(t))


def _scene_slots(config: WorldConfig) -> list[tuple[str, tuple[float, float]]]:
    """(location, tile centre) per scene: locations in turn, tiles in a seeded order."""
    rng = np.random.default_rng([config.seed, 0x711E])
    free = {}
    for loc in LOCATIONS:
        centers = tile_centers(loc)
        order = rng.permutation(len(centers))
        free[loc] = [centers[i] for i in order]
    slots = []
    k = 0
    for _ in range(config.num_scenes):
        for _try in range(len(LOCATIONS)):
            loc = LOCATIONS[k % len(LOCATIONS)]
            k += 1
            if free[loc]:
                slots.append((loc, free[loc].pop(0)))
                break
    return slots


def _placement(config: WorldConfig, index: int, local: SceneLayout, center) -> tuple[np.ndarray, float]:
    """``(origin, rotation)`` that put a scene's local layout on its map tile, the ego path centred."""
    rotation = float(np.random.default_rng([config.seed, index, 3]).uniform(-math.pi, math.pi))
    travel = local.ego_speed * max(config.samples_per_scene - 1, 1) * KEYFRAME_INTERVAL_S
    c, s = math.cos(rotation), math.sin(rotation)
    mid = np.array([travel / 2, 0.0])
    origin = np.asarray(center) - np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]])
    return origin, rotation


def build_scene(config: WorldConfig, index: int) -> SceneSpec:
    """Build scene ``index`` of a world (a pure function of the config's seed and sizes)."""
    config.validate()
    if not 0 <= index < config.num_scenes:
        raise IndexError(f"scene index {index} is outside the {config.num_scenes} scenes of this world")
    location, center = _scene_slots(config)[index]
    layout_rng = np.random.default_rng([config.seed, index, 0])
    local = build_layout(layout_rng, config.samples_per_scene, location, config.vehicle_mix)
    placed = local.to_global(*_placement(config, index, local, center))
    # Instance tokens for every object of an annotated category (only those in range get annotations).
    inst = _Tokens([config.seed, index, 5])
    for ob in placed.objects:
        if ob.annotated:
            ob.instance_token = inst()
    renderer = SceneRenderer(
        local,
        placed,
        np.random.default_rng([config.seed, index, 1]),
        (config.image_height, config.image_width),
        config.lidar_beams,
    )
    return SceneSpec(index, scene_name(index), location, local, placed, renderer, config)


# ------------------------------------------------------------------------------- one scene
def _write_bytes(root: Path, rel: str, data: bytes) -> None:
    # A plain write: a scene counts as done only once its record is written (atomically) after all
    # of its files, and a scene that was cut short is rendered again over the same names.
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _quat(yaw: float) -> list[float]:
    return [float(v) for v in yaw_to_quaternion(yaw)]


_SCENE_TABLES = (
    "log",
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "calibrated_sensor",
    "instance",
    "sample_annotation",
)


class _SceneWriter:
    """Renders one scene sample by sample, writes its files and collects its table records.

    The tokens come from one seeded stream, drawn in a fixed order: log and scene, the
    calibrated sensors, the samples, the annotations, then per sample an ego pose and a
    sample_data per sweep and sensor.
    """

    def __init__(self, config: WorldConfig, index: int, root: Path, shared: dict):
        self.config, self.root, self.shared = config, root, shared
        self.spec = build_scene(config, index)
        self.tok = _Tokens([config.seed, index, 2])
        self.rec: dict[str, list] = {k: [] for k in _SCENE_TABLES}
        self.log_token, self.scene_token = self.tok(), self.tok()
        self.rec["log"].append(
            {
                "token": self.log_token,
                "logfile": f"bevkit-synth-seed{config.seed}-{self.spec.name}",
                "vehicle": "bevkit-synth",
                "date_captured": "2018-08-01",
                "location": self.spec.location,
            }
        )
        self.calib = self._calibrated_sensors()
        n = config.samples_per_scene
        self.t0 = _SCENE_START_US + index * 3_600_000_000 + config.seed % 1000 * 1000
        self.interval_us = int(KEYFRAME_INTERVAL_S * 1e6)
        self.sample_tokens = [self.tok() for _ in range(n)]
        self.key_times = [k * KEYFRAME_INTERVAL_S for k in range(n)]
        self.annotated = self._annotated_objects()
        self.inst_tokens = {i: self.spec.placed.objects[i].instance_token for i in self.annotated}
        self.ann_tokens = {(i, k): self.tok() for i in self.annotated for k in range(n)}
        self.sd_chain: dict[str, list[dict]] = {ch: [] for ch in (*CAMERA_CHANNELS, LIDAR_CHANNEL)}

    def _calibrated_sensors(self) -> dict[str, str]:
        """One calibrated_sensor record per sensor per scene, as nuScenes has per log."""
        config, calib = self.config, {}
        for ch in CAMERA_CHANNELS:
            calib[ch] = self.tok()
            K = camera_intrinsics(ch, config.image_width, config.image_height)
            self.rec["calibrated_sensor"].append(
                {
                    "token": calib[ch],
                    "sensor_token": self.shared["sensor_tokens"][ch],
                    "translation": list(CAMERA_CALIBRATION[ch]["translation"]),
                    "rotation": list(CAMERA_CALIBRATION[ch]["rotation"]),
                    "camera_intrinsic": [[float(v) for v in row] for row in K],
                }
            )
        calib[LIDAR_CHANNEL] = self.tok()
        self.rec["calibrated_sensor"].append(
            {
                "token": calib[LIDAR_CHANNEL],
                "sensor_token": self.shared["sensor_tokens"][LIDAR_CHANNEL],
                "translation": list(LIDAR_CALIBRATION["translation"]),
                "rotation": [float(v) for v in LIDAR_CALIBRATION["rotation"]],
                "camera_intrinsic": [],
            }
        )
        return calib

    def _annotated_objects(self) -> list[int]:
        """Indices of the annotated objects that come within range of the ego at some keyframe."""
        ego_xy = [self.spec.ego_to_global(t)[:2, 3] for t in self.key_times]
        annotated = []
        for i, ob in enumerate(self.spec.placed.objects):
            if not ob.annotated:
                continue
            for t, (ex, ey) in zip(self.key_times, ego_xy, strict=True):
                x, y, _ = ob.pose(t)
                if math.hypot(x - ex, y - ey) <= ANNOTATION_RANGE_M:
                    annotated.append(i)
                    break
        return annotated

    def _add_sample_data(self, channel, k, ts, filename, fileformat, is_key, w, h, ego) -> None:
        ep_tok = self.tok()
        x, y = float(ego[0, 3]), float(ego[1, 3])
        yaw = math.atan2(ego[1, 0], ego[0, 0])
        self.rec["ego_pose"].append(
            {"token": ep_tok, "timestamp": ts, "rotation": _quat(yaw), "translation": [x, y, 0.0]}
        )
        self.sd_chain[channel].append(
            {
                "token": self.tok(),
                "sample_token": self.sample_tokens[k],
                "ego_pose_token": ep_tok,
                "calibrated_sensor_token": self.calib[channel],
                "timestamp": ts,
                "fileformat": fileformat,
                "is_key_frame": is_key,
                "height": h,
                "width": w,
                "filename": filename,
                "prev": "",
                "next": "",
            }
        )

    def _lidar(self, k: int, ts: int, frame: Frame, folder: str, is_key: bool):
        sweep = self.spec.renderer.render_lidar(frame)
        fn = f"{folder}/{LIDAR_CHANNEL}/{self.spec.name}__{LIDAR_CHANNEL}__{ts}.pcd.bin"
        _write_bytes(self.root, fn, sweep.points.tobytes())
        self._add_sample_data(LIDAR_CHANNEL, k, ts, fn, "pcd", is_key, 0, 0, frame.ego_to_global)
        return sweep

    def sample(self, k: int) -> None:
        """Render and write keyframe ``k`` (and the sweeps before it); add its records."""
        config, spec = self.config, self.spec
        ts_key = self.t0 + k * self.interval_us
        # Lidar sweeps between the previous keyframe and this one belong to this sample.
        if k > 0:
            for j in range(1, config.sweeps_per_sample + 1):
                ts = (
                    self.t0
                    + (k - 1) * self.interval_us
                    + j * self.interval_us // (config.sweeps_per_sample + 1)
                )
                self._lidar(k, ts, spec.frame((ts - self.t0) / 1e6), "sweeps", False)
        frame = spec.frame(self.key_times[k])
        n_ids = len(spec.placed.objects) + 1
        visible, unocc = np.zeros(n_ids, dtype=np.int64), np.zeros(n_ids, dtype=np.int64)
        for ch in CAMERA_CHANNELS:
            img = spec.renderer.render_camera(ch, frame)
            fn = f"samples/{ch}/{spec.name}__{ch}__{ts_key}.jpg"
            _write_bytes(self.root, fn, encode_jpeg(img.rgb, _JPEG_QUALITY))
            depth_rel = exact_depth_path(self.root, fn).relative_to(self.root)
            _write_bytes(self.root, str(depth_rel), encode_depth_png(img.depth))
            labels_rel = semantics_path(self.root, fn).relative_to(self.root)
            _write_bytes(self.root, str(labels_rel), encode_semantics_png(img.semantics))
            for oid, cnt in img.visible.items():
                visible[oid] += cnt
            for oid, cnt in img.unoccluded.items():
                unocc[oid] += cnt
            self._add_sample_data(
                ch, k, ts_key, fn, "jpg", True, config.image_width, config.image_height, frame.ego_to_global
            )
        sweep = self._lidar(k, ts_key, frame, "samples", True)
        lidar_counts = np.bincount(np.maximum(sweep.ids, 0), minlength=n_ids)
        n = config.samples_per_scene
        self.rec["sample"].append(
            {
                "token": self.sample_tokens[k],
                "timestamp": ts_key,
                "prev": self.sample_tokens[k - 1] if k > 0 else "",
                "next": self.sample_tokens[k + 1] if k < n - 1 else "",
                "scene_token": self.scene_token,
            }
        )
        self._annotations(k, visible, unocc, lidar_counts)

    def _annotations(self, k: int, visible, unocc, lidar_counts) -> None:
        n, t = self.config.samples_per_scene, self.key_times[k]
        for i in self.annotated:
            ob = self.spec.placed.objects[i]
            x, y, yaw = ob.pose(t)
            w, l, h = ob.size_wlh
            oid = i + 1
            attr = self.shared["attribute_tokens"][ob.attribute] if ob.attribute else None
            self.rec["sample_annotation"].append(
                {
                    "token": self.ann_tokens[(i, k)],
                    "sample_token": self.sample_tokens[k],
                    "instance_token": self.inst_tokens[i],
                    "visibility_token": visibility_token(int(visible[oid]), int(unocc[oid])),
                    "attribute_tokens": [attr] if attr else [],
                    "translation": [float(x), float(y), float(h / 2)],
                    "size": [float(w), float(l), float(h)],
                    "rotation": _quat(yaw),
                    "prev": self.ann_tokens[(i, k - 1)] if k > 0 else "",
                    "next": self.ann_tokens[(i, k + 1)] if k < n - 1 else "",
                    "num_lidar_pts": int(lidar_counts[oid]),
                    "num_radar_pts": 0,
                }
            )

    def finish(self) -> dict:
        """The scene's records once every sample is written: chains linked, instances and scene added."""
        n, objects = self.config.samples_per_scene, self.spec.placed.objects
        for chain in self.sd_chain.values():
            for a, b in zip(chain[:-1], chain[1:], strict=True):
                a["next"], b["prev"] = b["token"], a["token"]
            self.rec["sample_data"].extend(chain)
        for i in self.annotated:
            self.rec["instance"].append(
                {
                    "token": self.inst_tokens[i],
                    "category_token": self.shared["category_tokens"][objects[i].category],
                    "nbr_annotations": n,
                    "first_annotation_token": self.ann_tokens[(i, 0)],
                    "last_annotation_token": self.ann_tokens[(i, n - 1)],
                }
            )
        self.rec["scene"].append(
            {
                "token": self.scene_token,
                "log_token": self.log_token,
                "nbr_samples": n,
                "first_sample_token": self.sample_tokens[0],
                "last_sample_token": self.sample_tokens[-1],
                "name": self.spec.name,
                "description": self.spec.placed.description,
            }
        )
        return {"records": self.rec, "location": self.spec.location, "log_token": self.log_token}


def _generate_scene(config: WorldConfig, index: int, root: Path, shared: dict, progress_cb=None) -> dict:
    """Render and write the files of one scene; return its table records, location and log token."""
    writer = _SceneWriter(config, index, root, shared)
    for k in range(config.samples_per_scene):
        writer.sample(k)
        if progress_cb is not None:
            progress_cb(1)
    return writer.finish()


def _map_layout(config: WorldConfig, index: int) -> SceneLayout:
    """Scene ``index``'s map geometry on the global map (its layout without objects, paint or lanes)."""
    location, center = _scene_slots(config)[index]
    rng = np.random.default_rng([config.seed, index, 0])
    local = build_layout(rng, config.samples_per_scene, location, config.vehicle_mix)
    placed = local.to_global(*_placement(config, index, local, center))
    return replace(placed, objects=[], paint=[], lanes=[])


# ------------------------------------------------------------------------------- the staging area
_SCENE_RECORDS = ".scenes"


def _marker(config: WorldConfig) -> dict:
    return {
        "generator": "bevkit.data.synthetic",
        "generator_version": GENERATOR_VERSION,
        "version": SYNTHETIC_VERSION,
        **config.recorded(),
    }


def _generator_digest() -> str:
    """A hash of the generator's own source files: a staging area of edited code is not continued."""
    h = hashlib.sha1()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def staging_dir(out_dir, config: WorldConfig) -> Path:
    """Where an unfinished world for ``out_dir`` and ``config`` keeps its finished scenes.

    ``<parent>/.<name>.partial-<key>``, the key a hash of the marker fields (all of ``config``
    and ``GENERATOR_VERSION``) and of the generator's source, so another configuration or
    another generator never continues it.
    """
    out = Path(out_dir).expanduser().absolute()
    blob = json.dumps({**_marker(config), "source": _generator_digest()}, sort_keys=True).encode()
    return out.parent / f".{out.name}.partial-{hashlib.sha1(blob).hexdigest()[:16]}"


class _Staging:
    """The unfinished world: files in their final layout, plus one record file per finished scene."""

    def __init__(self, out: Path, config: WorldConfig):
        self.out, self.config = out, config
        self.root = staging_dir(out, config)
        for other in sorted(out.parent.glob(f".{out.name}.partial-*")):
            if other != self.root:
                logger.info(
                    "synthetic world: discarding %s, the unfinished world of another configuration", other
                )
                shutil.rmtree(other, ignore_errors=True)
        self.records_dir = self.root / _SCENE_RECORDS
        self.records_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.root / ".config.json", _marker(config))
        done = self.done()
        if done:
            logger.info(
                "synthetic world: continuing in %s, %d of %d scenes already done",
                self.root,
                len(done),
                config.num_scenes,
            )

    def record_path(self, index: int) -> Path:
        return self.records_dir / f"{scene_name(index)}.json"

    def done(self) -> list[int]:
        return [i for i in range(self.config.num_scenes) if self.record_path(i).is_file()]

    def save(self, index: int, result: dict) -> None:
        write_json_atomic(self.record_path(index), result, indent=None)

    def load(self, index: int) -> dict:
        with open(self.record_path(index), encoding="utf-8") as f:
            return json.load(f)

    def finalize(self) -> Path:
        """Drop the bookkeeping and leftovers of killed writes; rename the world to ``out``."""
        shutil.rmtree(self.records_dir)
        (self.root / ".config.json").unlink()
        for leftover in self.root.rglob(".*.tmp*"):
            leftover.unlink()
        old = None
        if self.out.exists() or self.out.is_symlink():
            if self.out.is_dir() and any(self.out.iterdir()):
                old = self.out.parent / f".{self.out.name}.old-{os.getpid()}"
                self.out.rename(old)
            elif self.out.is_dir():
                self.out.rmdir()
            else:
                self.out.unlink()
        self.root.rename(self.out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.out


# ------------------------------------------------------------------------------- scenes, in parallel or not
_progress_queue = None


@contextmanager
def _one_thread():
    """OpenCV and BLAS on one thread: their pools spin idle cores for no gain on these small operations."""
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # optional: without it BLAS keeps its threads
            yield
        else:
            with threadpool_limits(1):
                yield
    finally:
        cv2.setNumThreads(previous)


def _init_worker(queue) -> None:
    global _progress_queue
    _progress_queue = queue
    cv2.setNumThreads(1)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(1)


def _report_sample(n: int) -> None:
    _progress_queue.put(n)


def _scene_job(job: tuple[WorldConfig, int, str, str]) -> int:
    """One scene in a worker process (spawned: it shares nothing but its arguments)."""
    config, index, root, records = job
    shared, _ = _shared_tables(config)
    result = _generate_scene(config, index, Path(root), shared, progress_cb=_report_sample)
    write_json_atomic(Path(records), result, indent=None)
    return index


def _default_workers(config: WorldConfig) -> int:
    total = config.num_scenes * config.samples_per_scene
    if total < 24:  # starting processes costs more than it saves
        return 1
    return max(1, min(os.cpu_count() or 1, config.num_scenes, 8))


def _shared_tables(config: WorldConfig) -> tuple[dict, dict]:
    tok = _world_tokens(config.seed)
    category = [{"token": tok(), "name": n, "description": d} for n, d in CATEGORIES.items()]
    attribute = [{"token": tok(), "name": n, "description": d} for n, d in ATTRIBUTES.items()]
    visibility = [{"token": t, "level": lv, "description": d} for t, lv, d in VISIBILITY_LEVELS]
    sensor = [{"token": tok(), "channel": ch, "modality": "camera"} for ch in CAMERA_CHANNELS]
    sensor.append({"token": tok(), "channel": LIDAR_CHANNEL, "modality": "lidar"})
    map_tokens = {loc: tok() for loc in LOCATIONS}
    shared = {
        "category_tokens": {c["name"]: c["token"] for c in category},
        "attribute_tokens": {a["name"]: a["token"] for a in attribute},
        "sensor_tokens": {s["channel"]: s["token"] for s in sensor},
        "map_tokens": map_tokens,
    }
    tables = {"category": category, "attribute": attribute, "visibility": visibility, "sensor": sensor}
    return shared, tables


def _dump_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1)


def _render_in_workers(staging: _Staging, todo: list[int], shared: dict, workers: int, bar) -> None:
    """Render scenes ``todo`` in ``workers`` spawned processes; the bar moves per sample."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    config, ctx = staging.config, mp.get_context("spawn")
    queue = ctx.Queue()

    def drain() -> None:
        while True:
            try:
                bar.update(queue.get_nowait())
            except Empty:
                return

    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(queue,))
    try:
        jobs = [(config, i, str(staging.root), str(staging.record_path(i))) for i in todo]
        pending = {pool.submit(_scene_job, job) for job in jobs}
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            drain()
            for future in done:
                future.result()
        drain()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _render_scenes(staging: _Staging, shared: dict, workers: int, bar) -> None:
    """Render every scene not yet in ``staging``; each is recorded as soon as it is written."""
    from concurrent.futures.process import BrokenProcessPool

    config = staging.config
    todo = [i for i in range(config.num_scenes) if i not in set(staging.done())]
    if workers > 1 and len(todo) > 1:
        try:
            _render_in_workers(staging, todo, shared, min(workers, len(todo)), bar)
            return
        except BrokenProcessPool:
            # A worker died (e.g. it re-ran a script without a __main__ guard): render here instead.
            logger.warning("synthetic world: worker processes failed; generating in this process")
            todo = [i for i in range(config.num_scenes) if i not in set(staging.done())]
            bar.n = (config.num_scenes - len(todo)) * config.samples_per_scene
            bar.refresh()
    with _one_thread():
        for index in todo:
            staging.save(index, _generate_scene(config, index, staging.root, shared, progress_cb=bar.update))


def _write_tables(staging: _Staging) -> None:
    """The maps, the 13 tables, the splits and (last) the marker, from the scene records."""
    config, root = staging.config, staging.root
    shared, tables = _shared_tables(config)
    for k in _SCENE_TABLES:
        tables[k] = []
    logs_per_location: dict[str, list[str]] = {}
    builders: dict[str, MapExpansionBuilder] = {}
    for index in range(config.num_scenes):
        out = staging.load(index)
        for k, rows in out["records"].items():
            tables[k].extend(rows)
        loc = out["location"]
        logs_per_location.setdefault(loc, []).append(out["log_token"])
        if loc not in builders:
            builders[loc] = MapExpansionBuilder(loc, _Tokens([config.seed, 0x3A9, LOCATIONS.index(loc)]))
        builders[loc].add_scene(_map_layout(config, index))
    # The map table: one semantic-prior PNG per location that has scenes (a small blank image).
    tables["map"] = []
    blank = cv2.imencode(".png", np.zeros((8, 8), dtype=np.uint8))[1].tobytes()
    for loc in LOCATIONS:
        if loc not in logs_per_location:
            continue
        mt = shared["map_tokens"][loc]
        fn = f"maps/{mt}.png"
        _write_bytes(root, fn, blank)
        tables["map"].append(
            {"token": mt, "log_tokens": logs_per_location[loc], "filename": fn, "category": "semantic_prior"}
        )
        _dump_json(root / "maps" / "expansion" / f"{loc}.json", builders[loc].data)
    version_dir = root / SYNTHETIC_VERSION
    for name in NUSCENES_TABLES:
        _dump_json(version_dir / f"{name}.json", tables[name])
    _dump_json(version_dir / SPLITS_FILE, config.split())
    # The marker goes last: its presence means the world is complete.
    _dump_json(root / WORLD_MARKER, _marker(config))


def generate_world(
    out_dir,
    *,
    num_scenes: int = 24,
    samples_per_scene: int = 10,
    seed: int = 0,
    image_width: int = 800,
    image_height: int = 450,
    val_fraction: float = 0.25,
    lidar_beams: int = 32,
    sweeps_per_sample: int = 1,
    vehicle_mix: str = "nuscenes",
    progress: bool = True,
    overwrite: bool = False,
    workers: int | None = None,
) -> Path:
    """Write a complete synthetic world in the nuScenes format under ``out_dir``.

    Scenes are rendered into the staging area :func:`staging_dir` (``out_dir.parent/.<name>.partial-<key>``),
    each recorded there once all of its files are written; the tables and the marker are written
    when every scene is done, and the whole folder is then renamed to ``out_dir``, so ``out_dir``
    never holds half a world. An interrupted run (Ctrl-C, a killed process) keeps its finished
    scenes: the same call continues from them and writes the same bytes as an uninterrupted one.
    A staging area of any other configuration is discarded.

    Args:
        out_dir: the data root to create (``NuScenes(SYNTHETIC_VERSION, out_dir)`` loads it).
        num_scenes, samples_per_scene: world size; keyframes are 0.5 s apart.
        seed: the same seed and sizes give byte-identical files.
        image_width, image_height: camera image size (intrinsics are scaled to it).
        val_fraction: share of scenes in bevkit's val split (``bevkit_splits.json``).
        lidar_beams: beams of the LIDAR_TOP sweeps.
        sweeps_per_sample: non-keyframe lidar sweeps between two keyframes.
        vehicle_mix: the vehicles traffic draws (``layout.VEHICLE_MIXES``): ``"nuscenes"`` or
            ``"pon"`` (more trucks, buses, trailers, construction vehicles and motorcycles).
        progress: show a tqdm progress bar on stderr (it moves per sample, with a time estimate).
        overwrite: replace an existing non-empty ``out_dir``.
        workers: processes that render scenes in parallel; None picks up to the CPU count
            (one for tiny worlds). The files do not depend on it.

    Returns:
        ``out_dir`` as an absolute :class:`~pathlib.Path`.

    Raises:
        WorldExistsError: if ``out_dir`` exists, is not empty and ``overwrite`` is False.
        DataError: on invalid sizes or workers.
    """
    config = WorldConfig(
        num_scenes,
        samples_per_scene,
        seed,
        image_width,
        image_height,
        val_fraction,
        lidar_beams,
        sweeps_per_sample,
        vehicle_mix,
    )
    config.validate()
    workers = _check_workers(workers, config)
    out = Path(out_dir).expanduser().absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    with exclusive_lock(out.parent / f".{out.name}.generating.lock"):
        _refuse_existing(out, overwrite)
        staging = _Staging(out, config)
        with _progress_bar(staging, progress) as bar:
            shared, _ = _shared_tables(config)
            _render_scenes(staging, shared, workers, bar)
        _write_tables(staging)
        return staging.finalize()


def _check_workers(workers, config: WorldConfig) -> int:
    """``workers`` as given (a positive int) or, for None, the default for ``config``."""
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise DataError(f"synthetic world: workers must be a positive integer or None, got {workers!r}")
    return _default_workers(config) if workers is None else workers


def _refuse_existing(out: Path, overwrite: bool) -> None:
    """Raise :class:`WorldExistsError` if ``out`` is a file or a non-empty folder, unless ``overwrite``."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise WorldExistsError(
            f"{out} exists and is not empty; pass overwrite=True (--overwrite) to replace it "
            f"or choose another directory"
        )


def _progress_bar(staging: _Staging, progress: bool):
    """A tqdm bar over every sample of the world, starting at the samples of the scenes already staged."""
    from tqdm import tqdm

    config = staging.config
    return tqdm(
        total=config.num_scenes * config.samples_per_scene,
        initial=len(staging.done()) * config.samples_per_scene,
        desc="synthetic world",
        unit="sample",
        disable=not progress,
        leave=False,
    )
