"""The PON-setting sample picture: class colours where the labels are, pale where cells are ignored."""

from __future__ import annotations

import numpy as np

from bevkit.cli import main
from bevkit.data.pon import PON_CLASSES
from bevkit.data.pon_visualize import CLASS_COLORS, class_overlay


def test_the_overlay_paints_objects_over_the_map_and_fades_ignored_cells():
    labels = np.zeros((len(PON_CLASSES), 4, 5), bool)
    labels[PON_CLASSES.index("drivable_area"), :2] = True
    labels[PON_CLASSES.index("car"), 1, 1] = True  # a car on the road: drawn on top
    valid = np.ones((4, 5), bool)
    valid[3, 4] = False
    image = class_overlay(labels, valid)
    np.testing.assert_allclose(image[0, 0], CLASS_COLORS["drivable_area"])
    np.testing.assert_allclose(image[1, 1], CLASS_COLORS["car"])
    np.testing.assert_allclose(image[3, 3], (0.10, 0.11, 0.13), atol=1e-6)
    # An ignored cell is mostly the pale grey: 0.3 of the background, 0.7 of 0.85.
    np.testing.assert_allclose(image[3, 4], 0.3 * np.array((0.10, 0.11, 0.13)) + 0.7 * 0.85, atol=1e-6)


def test_data_show_draws_a_pon_sample(tiny_world, tmp_path):
    out = tmp_path / "pon.png"
    args = ["data", "show", "--out", str(out), "setting=pon", f"data.root={tiny_world}", "--index", "2"]
    assert main(args) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
