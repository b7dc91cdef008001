"""The pretraining world: scenes of their own seed, for the stand-in backbone and teacher.

bevkit pre-trains its ImageNet / DINOv2 stand-ins (``docs/pretraining.md``) on a world that
no train or val split ever sees: the same generator, image size and keyframes per scene as
the world a run trains on, with a seed derived from that world's seed, every scene in one
``train`` split and no lidar sweeps between keyframes (nothing reads them). Its scenes differ
from the training world's in layout, objects, appearance and tokens, which
``tests/data/test_pretraining_world.py`` checks on the files, not on scene names.

It is generated once under ``$BEVKIT_CACHE_DIR/pretrain-world-<key>`` (the key hashes its
config and the generator version), under an exclusive lock, and continues where it stopped
if interrupted, like the demo world.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, replace
from pathlib import Path

from bevkit.io import exclusive_lock

from .cache import cache_base, world_is_current
from .world import GENERATOR_VERSION, WorldConfig, generate_world, read_world_config

__all__ = [
    "PRETRAIN_SCENES",
    "PRETRAIN_SEED_OFFSET",
    "pretraining_world_config",
    "pretraining_world_root",
    "ensure_pretraining_world",
    "world_config_of",
]

logger = logging.getLogger(__name__)

#: Scenes of the pretraining world (of the 164 map tiles). 32 x 10 keyframes x 6 cameras = 1920 images.
PRETRAIN_SCENES = 32
#: Added to the training world's seed. Every random stream of a scene is seeded by
#: ``[seed, scene index, stream]``, so another seed gives other layouts, objects and tokens.
PRETRAIN_SEED_OFFSET = 7_919_000


def pretraining_world_config(world: WorldConfig, num_scenes: int = PRETRAIN_SCENES) -> WorldConfig:
    """The pretraining world of ``world``: its image size and keyframes, its own seed, one split."""
    return replace(
        world,
        num_scenes=num_scenes,
        seed=world.seed + PRETRAIN_SEED_OFFSET,
        val_fraction=0.0,
        sweeps_per_sample=0,
    )


def pretraining_world_root(config: WorldConfig) -> Path:
    """``$BEVKIT_CACHE_DIR/pretrain-world-<key>`` of a pretraining world config."""
    blob = json.dumps({"generator_version": GENERATOR_VERSION, **config.recorded()}, sort_keys=True)
    return cache_base() / f"pretrain-world-{hashlib.sha1(blob.encode()).hexdigest()[:12]}"


def ensure_pretraining_world(
    world: WorldConfig, num_scenes: int = PRETRAIN_SCENES, progress: bool = True
) -> Path:
    """The data root of ``world``'s pretraining world, generated on first use."""
    config = pretraining_world_config(world, num_scenes)
    root = pretraining_world_root(config)
    if world_is_current(root, config):
        return root
    with exclusive_lock(root.parent / f".{root.name}.lock"):
        if world_is_current(root, config):  # another process generated it while we waited
            return root
        logger.info(
            "generating the pretraining world (%d scenes x %d samples, %dx%d, seed %d) in %s, once",
            config.num_scenes,
            config.samples_per_scene,
            config.image_width,
            config.image_height,
            config.seed,
            root,
        )
        generate_world(root, **asdict(config), progress=progress, overwrite=True)
    return root


def world_config_of(root) -> WorldConfig | None:
    """The :class:`WorldConfig` of a generated synthetic world at ``root``; None if it is not one."""
    try:
        return read_world_config(root)
    except (FileNotFoundError, KeyError, ValueError):
        return None
