"""Generate a synthetic world in the exact nuScenes on-disk format.

Layout under the data root::

    v1.0-bevkit-synth/<13 tables>.json, bevkit_splits.json
    maps/<map token>.png, maps/expansion/<location>.json
    samples/CAM_*/<scene>__CAM_*__<timestamp>.jpg, samples/LIDAR_TOP/*.pcd.bin
    sweeps/LIDAR_TOP/*.pcd.bin
    depth/CAM_*/<image stem>.png
    bevkit_world.json

The world is written to a temporary sibling directory and renamed into place, so a data
root either holds a complete world or nothing. The same arguments give byte-identical
files.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from bevkit.geometry import make_transform, yaw_to_quaternion

from .depth import encode_depth_png, exact_depth_path
from .layout import KEYFRAME_INTERVAL_S, SceneLayout, build_layout
from .map_expansion import LOCATIONS, MapExpansionBuilder, tile_centers
from .render import Frame, SceneRenderer, encode_jpeg
from .rig import (
    CAMERA_CALIBRATION,
    CAMERA_CHANNELS,
    LIDAR_CALIBRATION,
    LIDAR_CHANNEL,
    camera_intrinsics,
)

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
]

SYNTHETIC_VERSION = "v1.0-bevkit-synth"
GENERATOR_VERSION = 1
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
TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)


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
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"synthetic world: {msg} (got {self})")
        capacity = sum(len(tile_centers(loc)) for loc in LOCATIONS)
        if self.num_scenes > capacity:
            raise ValueError(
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
    names = WorldConfig.__dataclass_fields__
    return WorldConfig(**{k: marker[k] for k in names})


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


def build_scene(config: WorldConfig, index: int) -> SceneSpec:
    """Build scene ``index`` of a world (a pure function of the config's seed and sizes)."""
    config.validate()
    if not 0 <= index < config.num_scenes:
        raise IndexError(f"scene index {index} is outside the {config.num_scenes} scenes of this world")
    location, center = _scene_slots(config)[index]
    layout_rng = np.random.default_rng([config.seed, index, 0])
    local = build_layout(layout_rng, config.samples_per_scene, location)
    rotation = float(np.random.default_rng([config.seed, index, 3]).uniform(-math.pi, math.pi))
    travel = local.ego_speed * max(config.samples_per_scene - 1, 1) * KEYFRAME_INTERVAL_S
    c, s = math.cos(rotation), math.sin(rotation)
    mid = np.array([travel / 2, 0.0])
    origin = np.asarray(center) - np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]])
    placed = local.to_global(origin, rotation)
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


# ------------------------------------------------------------------------------- writing
def _write_bytes(root: Path, rel: str, data: bytes) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _quat(yaw: float) -> list[float]:
    return [float(v) for v in yaw_to_quaternion(yaw)]


def _generate_scene(config: WorldConfig, index: int, root: Path, shared: dict, progress_cb=None) -> dict:
    """Render and write the files of one scene; return its table records and map layout."""
    spec = build_scene(config, index)
    tok = _Tokens([config.seed, index, 2])
    rec: dict[str, list] = {
        k: []
        for k in (
            "log",
            "scene",
            "sample",
            "sample_data",
            "ego_pose",
            "calibrated_sensor",
            "instance",
            "sample_annotation",
        )
    }
    log_tok, scene_tok = tok(), tok()
    rec["log"].append(
        {
            "token": log_tok,
            "logfile": f"bevkit-synth-seed{config.seed}-{spec.name}",
            "vehicle": "bevkit-synth",
            "date_captured": "2018-08-01",
            "location": spec.location,
        }
    )
    # Calibrated sensors: one record per sensor per scene, as nuScenes has per log.
    calib = {}
    for ch in CAMERA_CHANNELS:
        ct = tok()
        calib[ch] = ct
        K = camera_intrinsics(ch, config.image_width, config.image_height)
        rec["calibrated_sensor"].append(
            {
                "token": ct,
                "sensor_token": shared["sensor_tokens"][ch],
                "translation": list(CAMERA_CALIBRATION[ch]["translation"]),
                "rotation": list(CAMERA_CALIBRATION[ch]["rotation"]),
                "camera_intrinsic": [[float(v) for v in row] for row in K],
            }
        )
    calib[LIDAR_CHANNEL] = tok()
    rec["calibrated_sensor"].append(
        {
            "token": calib[LIDAR_CHANNEL],
            "sensor_token": shared["sensor_tokens"][LIDAR_CHANNEL],
            "translation": list(LIDAR_CALIBRATION["translation"]),
            "rotation": [float(v) for v in LIDAR_CALIBRATION["rotation"]],
            "camera_intrinsic": [],
        }
    )

    n = config.samples_per_scene
    t0 = _SCENE_START_US + index * 3_600_000_000 + config.seed % 1000 * 1000
    interval_us = int(KEYFRAME_INTERVAL_S * 1e6)
    sample_tokens = [tok() for _ in range(n)]
    key_times = [k * KEYFRAME_INTERVAL_S for k in range(n)]
    ego_key = [spec.ego_to_global(t) for t in key_times]

    # Which objects are annotated: those that come within range of the ego at a keyframe.
    objects = spec.placed.objects
    annotated = []
    for i, ob in enumerate(objects):
        if not ob.annotated:
            continue
        near = False
        for t, E in zip(key_times, ego_key, strict=True):
            x, y, _ = ob.pose(t)
            if math.hypot(x - E[0, 3], y - E[1, 3]) <= ANNOTATION_RANGE_M:
                near = True
                break
        if near:
            annotated.append(i)
    inst_tokens = {i: objects[i].instance_token for i in annotated}
    ann_tokens = {(i, k): tok() for i in annotated for k in range(n)}

    sd_chain: dict[str, list[dict]] = {ch: [] for ch in (*CAMERA_CHANNELS, LIDAR_CHANNEL)}

    def add_sd(channel, k_sample, ts, filename, fileformat, is_key, w, h, ego):
        ep_tok = tok()
        x, y = float(ego[0, 3]), float(ego[1, 3])
        yaw = math.atan2(ego[1, 0], ego[0, 0])
        rec["ego_pose"].append(
            {"token": ep_tok, "timestamp": ts, "rotation": _quat(yaw), "translation": [x, y, 0.0]}
        )
        sd = {
            "token": tok(),
            "sample_token": sample_tokens[k_sample],
            "ego_pose_token": ep_tok,
            "calibrated_sensor_token": calib[channel],
            "timestamp": ts,
            "fileformat": fileformat,
            "is_key_frame": is_key,
            "height": h,
            "width": w,
            "filename": filename,
            "prev": "",
            "next": "",
        }
        sd_chain[channel].append(sd)

    W, H = config.image_width, config.image_height
    for k in range(n):
        ts_key = t0 + k * interval_us
        # Lidar sweeps between the previous keyframe and this one belong to this sample.
        if k > 0:
            for j in range(1, config.sweeps_per_sample + 1):
                ts = t0 + (k - 1) * interval_us + j * interval_us // (config.sweeps_per_sample + 1)
                t = (ts - t0) / 1e6
                frame = spec.frame(t)
                sweep = spec.renderer.render_lidar(frame)
                fn = f"sweeps/{LIDAR_CHANNEL}/{spec.name}__{LIDAR_CHANNEL}__{ts}.pcd.bin"
                _write_bytes(root, fn, sweep.points.tobytes())
                add_sd(LIDAR_CHANNEL, k, ts, fn, "pcd", False, 0, 0, frame.ego_to_global)
        t = key_times[k]
        frame = spec.frame(t)
        visible = np.zeros(len(objects) + 1, dtype=np.int64)
        unocc = np.zeros(len(objects) + 1, dtype=np.int64)
        for ch in CAMERA_CHANNELS:
            img = spec.renderer.render_camera(ch, frame)
            fn = f"samples/{ch}/{spec.name}__{ch}__{ts_key}.jpg"
            _write_bytes(root, fn, encode_jpeg(img.rgb, _JPEG_QUALITY))
            dpath = exact_depth_path(root, fn)
            _write_bytes(root, str(dpath.relative_to(root)), encode_depth_png(img.depth))
            for oid, cnt in img.visible.items():
                visible[oid] += cnt
            for oid, cnt in img.unoccluded.items():
                unocc[oid] += cnt
            add_sd(ch, k, ts_key, fn, "jpg", True, W, H, frame.ego_to_global)
        sweep = spec.renderer.render_lidar(frame)
        fn = f"samples/{LIDAR_CHANNEL}/{spec.name}__{LIDAR_CHANNEL}__{ts_key}.pcd.bin"
        _write_bytes(root, fn, sweep.points.tobytes())
        add_sd(LIDAR_CHANNEL, k, ts_key, fn, "pcd", True, 0, 0, frame.ego_to_global)
        lidar_counts = np.bincount(np.maximum(sweep.ids, 0), minlength=len(objects) + 1)

        rec["sample"].append(
            {
                "token": sample_tokens[k],
                "timestamp": ts_key,
                "prev": sample_tokens[k - 1] if k > 0 else "",
                "next": sample_tokens[k + 1] if k < n - 1 else "",
                "scene_token": scene_tok,
            }
        )
        for i in annotated:
            ob = objects[i]
            x, y, yaw = ob.pose(t)
            w, l, h = ob.size_wlh
            oid = i + 1
            attr = shared["attribute_tokens"][ob.attribute] if ob.attribute else None
            rec["sample_annotation"].append(
                {
                    "token": ann_tokens[(i, k)],
                    "sample_token": sample_tokens[k],
                    "instance_token": inst_tokens[i],
                    "visibility_token": visibility_token(int(visible[oid]), int(unocc[oid])),
                    "attribute_tokens": [attr] if attr else [],
                    "translation": [float(x), float(y), float(h / 2)],
                    "size": [float(w), float(l), float(h)],
                    "rotation": _quat(yaw),
                    "prev": ann_tokens[(i, k - 1)] if k > 0 else "",
                    "next": ann_tokens[(i, k + 1)] if k < n - 1 else "",
                    "num_lidar_pts": int(lidar_counts[oid]),
                    "num_radar_pts": 0,
                }
            )
        if progress_cb is not None:
            progress_cb(1)

    for chain in sd_chain.values():
        for a, b in zip(chain[:-1], chain[1:], strict=True):
            a["next"], b["prev"] = b["token"], a["token"]
        rec["sample_data"].extend(chain)
    for i in annotated:
        rec["instance"].append(
            {
                "token": inst_tokens[i],
                "category_token": shared["category_tokens"][objects[i].category],
                "nbr_annotations": n,
                "first_annotation_token": ann_tokens[(i, 0)],
                "last_annotation_token": ann_tokens[(i, n - 1)],
            }
        )
    rec["scene"].append(
        {
            "token": scene_tok,
            "log_token": log_tok,
            "nbr_samples": n,
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "name": spec.name,
            "description": spec.placed.description,
        }
    )
    # Only the map geometry travels back from a worker process.
    map_only = replace(spec.placed, objects=[], paint=[], lanes=[])
    return {"records": rec, "location": spec.location, "log_token": log_tok, "placed": map_only}


def _scene_job(job: tuple[WorldConfig, int, str]) -> dict:
    """One scene in a worker process (spawned: it shares nothing but its arguments)."""
    config, index, root = job
    cv2.setNumThreads(1)
    shared, _ = _shared_tables(config)
    return _generate_scene(config, index, Path(root), shared)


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


def _scene_results(config: WorldConfig, root: Path, shared: dict, workers: int, bar) -> list[dict]:
    """Per-scene outputs in scene order (so the tables do not depend on ``workers``)."""
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        jobs = [(config, index, str(root)) for index in range(config.num_scenes)]
        try:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                results = []
                for out in pool.map(_scene_job, jobs):
                    bar.update(config.samples_per_scene)
                    results.append(out)
                return results
        except BrokenProcessPool:
            # A worker died (e.g. it re-ran a script without a __main__ guard): render here instead.
            warnings.warn(
                "synthetic world: worker processes failed; generating in this process", stacklevel=3
            )
            bar.reset()
    return [
        _generate_scene(config, index, root, shared, progress_cb=bar.update)
        for index in range(config.num_scenes)
    ]


def _write_world(config: WorldConfig, root: Path, progress: bool, workers: int) -> None:
    from tqdm import tqdm

    shared, tables = _shared_tables(config)
    for k in (
        "instance",
        "calibrated_sensor",
        "ego_pose",
        "log",
        "scene",
        "sample",
        "sample_data",
        "sample_annotation",
    ):
        tables[k] = []
    logs_per_location: dict[str, list[str]] = {}
    builders: dict[str, MapExpansionBuilder] = {}
    total = config.num_scenes * config.samples_per_scene
    with tqdm(total=total, desc="synthetic world", unit="sample", disable=not progress, leave=False) as bar:
        for out in _scene_results(config, root, shared, workers, bar):
            for k, rows in out["records"].items():
                tables[k].extend(rows)
            loc = out["location"]
            logs_per_location.setdefault(loc, []).append(out["log_token"])
            if loc not in builders:
                builders[loc] = MapExpansionBuilder(loc, _Tokens([config.seed, 0x3A9, LOCATIONS.index(loc)]))
            builders[loc].add_scene(out["placed"])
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
    for name in TABLES:
        _dump_json(version_dir / f"{name}.json", tables[name])
    _dump_json(version_dir / SPLITS_FILE, config.split())
    # The marker goes last: its presence means the world is complete.
    _dump_json(
        root / WORLD_MARKER,
        {
            "generator": "bevkit.data.synthetic",
            "generator_version": GENERATOR_VERSION,
            "version": SYNTHETIC_VERSION,
            **asdict(config),
        },
    )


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
    progress: bool = True,
    overwrite: bool = False,
    workers: int | None = None,
) -> Path:
    """Write a complete synthetic world in the nuScenes format under ``out_dir``.

    The world is rendered into ``out_dir.parent/.<name>.tmp-<pid>`` and renamed to
    ``out_dir`` at the end, so ``out_dir`` never holds half a world.

    Args:
        out_dir: the data root to create (``NuScenes(SYNTHETIC_VERSION, out_dir)`` loads it).
        num_scenes, samples_per_scene: world size; keyframes are 0.5 s apart.
        seed: the same seed and sizes give byte-identical files.
        image_width, image_height: camera image size (intrinsics are scaled to it).
        val_fraction: share of scenes in bevkit's val split (``bevkit_splits.json``).
        lidar_beams: beams of the LIDAR_TOP sweeps.
        sweeps_per_sample: non-keyframe lidar sweeps between two keyframes.
        progress: show a tqdm progress bar on stderr.
        overwrite: replace an existing non-empty ``out_dir``.
        workers: processes that render scenes in parallel; None picks up to the CPU count
            (one for tiny worlds). The files do not depend on it.

    Returns:
        ``out_dir`` as an absolute :class:`~pathlib.Path`.

    Raises:
        FileExistsError: if ``out_dir`` exists, is not empty and ``overwrite`` is False.
        ValueError: on invalid sizes.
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
    )
    config.validate()
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ValueError(f"synthetic world: workers must be a positive integer or None, got {workers!r}")
    workers = _default_workers(config) if workers is None else workers
    out = Path(out_dir).expanduser().absolute()
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise FileExistsError(
            f"{out} exists and is not empty; pass overwrite=True to replace it or choose another directory"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        _write_world(config, tmp, progress, workers)
        old = None
        if out.exists():
            if out.is_dir() and any(out.iterdir()):
                old = out.parent / f".{out.name}.old-{os.getpid()}"
                os.replace(out, old)
            elif out.is_dir():
                out.rmdir()
            else:
                out.unlink()
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
