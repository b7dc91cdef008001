"""WorldConfig.vehicle_mix: PON's world draws the classes its table needs, and the demo world stays itself."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from bevkit.data.protocol import DataError
from bevkit.data.synthetic import DEFAULT_WORLD, PON_WORLD, SYNTHETIC_VERSION, WORLD_MARKER, world_is_current
from bevkit.data.synthetic.layout import build_layout
from bevkit.data.synthetic.world import GENERATOR_VERSION, WorldConfig, read_world_config

#: Categories of PON's table classes that the demo world's mix makes rare.
RARE = ("vehicle.truck", "vehicle.trailer", "vehicle.construction", "vehicle.bus.rigid", "vehicle.motorcycle")


def _counts(mix: str, scenes: int = 10) -> Counter:
    counts = Counter()
    for i in range(scenes):
        layout = build_layout(np.random.default_rng([3, i, 0]), 10, "boston-seaport", mix)
        counts.update(ob.category for ob in layout.objects if (ob.category or "").startswith("vehicle."))
    return counts


def test_pons_mix_draws_the_rare_vehicle_classes_about_twice_as_often():
    # 10 scenes of one seed: 14 % of the demo mix's vehicles are of these classes, 28 % of PON's
    # (carparks, which draw cars either way, dilute the ratio).
    demo, pon = _counts("nuscenes"), _counts("pon")
    share = {name: sum(c[k] for k in RARE) / sum(c.values()) for name, c in (("demo", demo), ("pon", pon))}
    assert share["pon"] > 1.8 * share["demo"], share
    assert all(pon[k] > 0 for k in RARE), pon
    assert pon["vehicle.trailer"] > 2 * demo["vehicle.trailer"], (demo, pon)


def test_the_default_mix_is_left_out_of_the_record_so_the_demo_worlds_identity_stays():
    assert "vehicle_mix" not in DEFAULT_WORLD.recorded()
    assert PON_WORLD.recorded()["vehicle_mix"] == "pon"
    assert {**DEFAULT_WORLD.recorded(), "vehicle_mix": "pon"} == PON_WORLD.recorded()


def _fake_world(root, config: WorldConfig):
    (root / SYNTHETIC_VERSION).mkdir(parents=True)
    marker = {"generator_version": GENERATOR_VERSION, "version": SYNTHETIC_VERSION, **config.recorded()}
    (root / WORLD_MARKER).write_text(json.dumps(marker))
    return root


def test_a_world_of_one_mix_is_never_current_for_the_other(tmp_path):
    demo = _fake_world(tmp_path / "demo", DEFAULT_WORLD)
    pon = _fake_world(tmp_path / "pon", PON_WORLD)
    assert world_is_current(demo, DEFAULT_WORLD) and not world_is_current(demo, PON_WORLD)
    assert world_is_current(pon, PON_WORLD) and not world_is_current(pon, DEFAULT_WORLD)
    # A marker written before the option existed reads as the default mix.
    assert read_world_config(demo).vehicle_mix == "nuscenes" and read_world_config(pon) == PON_WORLD


def test_an_unknown_mix_is_one_line():
    with pytest.raises(DataError, match="vehicle_mix must be one of nuscenes, pon"):
        replace(DEFAULT_WORLD, vehicle_mix="cars-only").validate()
