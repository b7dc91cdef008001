"""Where the default demo world lives, and generating it on first use.

``default_data_root()``: ``$BEVKIT_DATA_ROOT`` if set, else ``$BEVKIT_CACHE_DIR/synthetic-v1``,
else ``~/.cache/bevkit/synthetic-v1``. ``ensure_default_world()`` generates the demo world
there when it is missing or stale (its ``bevkit_world.json`` marker does not match), under
an exclusive lock so that two processes never generate it twice: the second one waits and
uses the first one's world. An interrupted first generation continues where it stopped.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, replace
from pathlib import Path

from bevkit.io import exclusive_lock

from .world import GENERATOR_VERSION, SYNTHETIC_VERSION, WORLD_MARKER, WorldConfig, generate_world

__all__ = [
    "DEFAULT_WORLD",
    "PON_WORLD",
    "cache_base",
    "default_data_root",
    "ensure_default_world",
    "ensure_pon_world",
    "read_world_marker",
    "world_is_current",
]

logger = logging.getLogger(__name__)

DATA_ROOT_ENV = "BEVKIT_DATA_ROOT"
CACHE_DIR_ENV = "BEVKIT_CACHE_DIR"
_CACHE_NAME = "synthetic-v1"
_PON_CACHE_NAME = "synthetic-pon-v1"

# The demo world: 18 train and 6 val scenes of 10 keyframes, 800 x 450 images.
DEFAULT_WORLD = WorldConfig(
    num_scenes=24,
    samples_per_scene=10,
    seed=0,
    image_width=800,
    image_height=450,
    val_fraction=0.25,
    lidar_beams=32,
    sweeps_per_sample=1,
)
#: The world of PON's multi-class setting (issue 17): the demo world's sizes, seed and split with the
#: ``"pon"`` vehicle mix (trucks, buses, trailers, construction vehicles and motorcycles common).
PON_WORLD = replace(DEFAULT_WORLD, vehicle_mix="pon")
#: CPU seconds per 800 x 450 sample on one core (docs/synthetic-world.md: 0.50-0.53 s measured on a
#: quiet 2-core Xeon; the whole demo world took 67 s there with 2 workers).
CPU_SECONDS_PER_SAMPLE = 0.55


def cache_base() -> Path:
    """``$BEVKIT_CACHE_DIR``, else ``~/.cache/bevkit``: where generated worlds and weights are kept."""
    cache = os.environ.get(CACHE_DIR_ENV)
    return Path(cache).expanduser() if cache else Path.home() / ".cache" / "bevkit"


def default_data_root() -> Path:
    """The data root commands use when none is given (see the module docstring)."""
    root = os.environ.get(DATA_ROOT_ENV)
    if root:
        return Path(root).expanduser()
    return cache_base() / _CACHE_NAME


def read_world_marker(root) -> dict | None:
    """The ``bevkit_world.json`` of a generated world, or None if absent or unreadable."""
    try:
        with open(Path(root) / WORLD_MARKER, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def world_is_current(root, config: WorldConfig | None = None) -> bool:
    """True if ``root`` holds a complete world of this generator version and ``config`` (default: demo)."""
    config = DEFAULT_WORLD if config is None else config
    marker = read_world_marker(root)
    if not marker:
        return False
    expected = {"generator_version": GENERATOR_VERSION, "version": SYNTHETIC_VERSION, **config.recorded()}
    same = all(marker.get(k) == v for k, v in expected.items())
    # A setting left out at its default (WorldConfig.recorded) must be at its default in the marker too.
    same = same and marker.get("vehicle_mix", "nuscenes") == config.vehicle_mix
    return same and (Path(root) / SYNTHETIC_VERSION).is_dir()


def ensure_default_world(progress: bool = True) -> Path:
    """The default data root, with the demo world generated there on first use.

    If ``$BEVKIT_DATA_ROOT`` names a non-empty directory that is not a generated world
    (real nuScenes, say), it is returned untouched.
    """
    root = default_data_root()
    user_root = bool(os.environ.get(DATA_ROOT_ENV))
    if world_is_current(root, DEFAULT_WORLD):
        return root
    if user_root and root.is_dir() and any(root.iterdir()) and read_world_marker(root) is None:
        return root
    return _ensure_world(root, DEFAULT_WORLD, "the synthetic demo world", progress)


def ensure_pon_world(progress: bool = True) -> Path:
    """The world of PON's multi-class setting (:data:`PON_WORLD`), generated on first use.

    It lives in ``$BEVKIT_CACHE_DIR/synthetic-pon-v1`` (``$BEVKIT_DATA_ROOT`` names the demo
    world's place only).
    """
    root = cache_base() / _PON_CACHE_NAME
    return _ensure_world(root, PON_WORLD, "the synthetic PON-setting world", progress)


def _ensure_world(root: Path, c: WorldConfig, what: str, progress: bool) -> Path:
    """``root`` holding the world of ``c``, generated under an exclusive lock unless it is current."""
    if world_is_current(root, c):
        return root
    with exclusive_lock(root.parent / f".{root.name}.lock"):
        if world_is_current(root, c):  # another process generated it while we waited
            return root
        samples = c.num_scenes * c.samples_per_scene
        rate = CPU_SECONDS_PER_SAMPLE * c.image_width * c.image_height / (800 * 450)
        logger.info(
            "generating %s (%d scenes x %d samples, %dx%d) in %s, once: about "
            "%.2g s per sample on one core, %d samples over the CPU cores; an interrupted run continues "
            "where it stopped. Set %s to use other data or %s to move the cache",
            what,
            c.num_scenes,
            c.samples_per_scene,
            c.image_width,
            c.image_height,
            root,
            rate,
            samples,
            DATA_ROOT_ENV,
            CACHE_DIR_ENV,
        )
        generate_world(root, **asdict(c), progress=progress, overwrite=True)
    return root
