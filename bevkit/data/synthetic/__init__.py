"""The synthetic world: procedural scenes rendered and written in the exact nuScenes format.

``generate_world(out_dir, ...)`` writes the 13 tables under ``v1.0-bevkit-synth/``, the map
expansion, camera JPEGs, exact depth PNGs and lidar sweeps; the official devkit loads it
like any nuScenes release. ``ensure_default_world()`` makes the demo world on first use.
See ``docs/synthetic-world.md``.
"""

from .cache import (
    DEFAULT_WORLD,
    PON_WORLD,
    default_data_root,
    ensure_default_world,
    ensure_pon_world,
    read_world_marker,
    world_is_current,
)
from .depth import DEPTH_SCALE, exact_depth_path, load_exact_depth
from .semantics import SEMANTIC_CLASSES, load_semantics, semantics_path
from .world import (
    GENERATOR_VERSION,
    SPLITS_FILE,
    SYNTHETIC_VERSION,
    WORLD_MARKER,
    WorldConfig,
    build_scene,
    generate_world,
    read_world_config,
    visibility_token,
)

__all__ = [
    "DEFAULT_WORLD",
    "PON_WORLD",
    "DEPTH_SCALE",
    "GENERATOR_VERSION",
    "SEMANTIC_CLASSES",
    "SPLITS_FILE",
    "SYNTHETIC_VERSION",
    "WORLD_MARKER",
    "WorldConfig",
    "build_scene",
    "default_data_root",
    "ensure_default_world",
    "ensure_pon_world",
    "exact_depth_path",
    "generate_world",
    "load_exact_depth",
    "load_semantics",
    "read_world_config",
    "read_world_marker",
    "semantics_path",
    "visibility_token",
    "world_is_current",
]
