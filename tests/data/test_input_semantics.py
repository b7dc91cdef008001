"""``input_semantics``: the world's per-pixel labels at the network input, aligned with its exact depth."""

from __future__ import annotations

import numpy as np
import pytest

from bevkit.data import NuScenesBEVDataset
from bevkit.data.augmentation import base_image_transform
from bevkit.data.synthetic.semantics import GROUND_TO_SEMANTIC, SKY, VEHICLE, input_semantics
from bevkit.geometry.cameras import unproject_depth


def test_labels_line_up_with_the_exact_depth_the_network_sees(world):
    """Independent of how the labels are warped, the world's geometry says what each class is:
    ground pixels lie on z = 0 of the ego frame, vehicle pixels above it, the sky has no depth.
    A label map off by the crop (46 rows at 224 x 480) or the scale breaks all three."""
    if not (world.root / "semantics").is_dir():
        pytest.skip("this world has no semantic labels (a real nuScenes copy)")
    ds = NuScenesBEVDataset(
        world.root, world.version, world.val_split, tasks=("vehicle",), depth_source="exact"
    )
    item = ds[0]
    sample = ds.nusc.get("sample", item["sample_token"])
    ground = np.isin(np.arange(256), np.unique(GROUND_TO_SEMANTIC))
    ground_z, vehicle_z, sky_valid = [], [], []
    for i, channel in enumerate(ds.cameras):
        sd = ds.nusc.get("sample_data", sample["data"][channel])
        A = base_image_transform((int(sd["height"]), int(sd["width"])), ds.protocol).matrix()
        labels = input_semantics(world.root, sd["filename"], A, ds.protocol.input_size)
        assert labels.shape == tuple(ds.protocol.input_size) and labels.dtype == np.uint8
        depth, valid = item["depth"][i, 0].double(), item["depth_valid"][i, 0].numpy()
        K, cam_to_ego = item["intrinsics"][i].double(), item["cam_to_ego"][i].double()
        z = unproject_depth(depth, K, cam_to_ego)[..., 2].numpy()
        ground_z.append(z[ground[labels] & valid])
        vehicle_z.append(z[(labels == VEHICLE) & valid])
        sky_valid.append(valid[labels == SKY])
    ground_z, vehicle_z, sky_valid = map(np.concatenate, (ground_z, vehicle_z, sky_valid))
    assert (
        ground_z.size > 10_000 and vehicle_z.size > 100 and sky_valid.size > 1000
    )  # the checks saw all three
    assert (np.abs(ground_z) < 0.05).mean() > 0.98
    assert ((vehicle_z > 0.05) & (vehicle_z < 3.0)).mean() > 0.95
    assert (~sky_valid).mean() > 0.95
