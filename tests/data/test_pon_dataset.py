"""PON's monocular samples: one camera per item, PON's input size, the targets on the camera-plane grid."""

import pickle

import numpy as np
import pytest
import torch

from bevkit.data.pon import PON_CLASSES, PONGrid, pon_targets, sensor_to_global, to_bev_raster
from bevkit.data.pon_dataset import PONDataset
from bevkit.data.protocol import CAMERAS, DataError


def test_each_camera_of_each_keyframe_is_a_sample_on_pons_grid(world, nusc):
    from nuscenes.map_expansion.map_api import NuScenesMap

    ds = PONDataset(world.root, world.version, world.val_split)
    keyframes = len({token for token, _ in ds.items})
    assert len(ds) == keyframes * len(CAMERAS) and ds.items[0][1] == CAMERAS[0]
    item = ds[1]
    # 800 x 600, padded at the bottom to 608 rows for the backbones' stride 32
    assert item["images"].shape == (1, 3, 608, 800) and 0 <= item["images"].min() <= item["images"].max() <= 1
    assert item["images"][0, :, 600:].abs().max() == 0 and item["images"][0, :, :600].max() > 0
    assert item["labels"].shape == (len(PON_CLASSES), 196, 200) and item["valid"].shape == (196, 200)
    sd = nusc.get("sample_data", nusc.get("sample", item["sample_token"])["data"][item["camera"]])
    # The camera-plane frame composes back to the devkit's camera pose.
    cam_to_global = item["ego_pose"].numpy() @ item["cam_to_ego"][0].double().numpy()
    np.testing.assert_allclose(cam_to_global, sensor_to_global(nusc, sd), atol=1e-6)
    # A point projects to the same place of the resized image as of the original, scaled.
    K0 = np.asarray(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"])
    p = np.array([1.2, -0.4, 9.0])
    u0, u1 = K0 @ p, item["intrinsics"][0].double().numpy() @ p
    np.testing.assert_allclose(
        u1[:2] / u1[2], u0[:2] / u0[2] * [800 / sd["width"], 600 / sd["height"]], rtol=1e-6
    )
    location = nusc.get(
        "log", nusc.get("scene", nusc.get("sample", item["sample_token"])["scene_token"])["log_token"]
    )
    want = pon_targets(
        nusc, NuScenesMap(dataroot=str(world.root), map_name=location["location"]), sd["token"], PONGrid()
    )
    np.testing.assert_array_equal(item["labels"].numpy(), to_bev_raster(want.masks))
    np.testing.assert_array_equal(item["valid"].numpy(), to_bev_raster(want.valid))
    assert item["labels"].dtype == torch.bool
    # A DataLoader worker gets the dataset without the devkit tables and reloads them.
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._nusc is None and torch.equal(clone[1]["labels"], item["labels"])


def test_a_pon_split_on_a_root_without_its_scenes_is_one_line(world):
    with pytest.raises(DataError, match=r"split 'pon_val' .* 148 .* missing"):
        PONDataset(world.root, world.version, "pon_val")


def test_targets_are_cached_under_the_datas_identity_and_read_back_equal(world, tmp_path, monkeypatch):
    import bevkit.data.pon_dataset as pon_dataset
    from bevkit.data.roots import data_root_identity

    args = (world.root, world.version, world.val_split)
    fresh = PONDataset(*args)[0]
    cached = PONDataset(*args, cache_targets=True, cache_dir=tmp_path)
    first = cached[0]
    (path,) = tmp_path.rglob("*.npz")
    assert data_root_identity(world.root, world.version) in path.parts
    assert torch.equal(first["labels"], fresh["labels"]) and torch.equal(first["valid"], fresh["valid"])

    def no_ray_cast(*a, **k):
        raise AssertionError("targets were recomputed instead of read from the cache")

    monkeypatch.setattr(pon_dataset, "pon_targets", no_ray_cast)
    again = PONDataset(*args, cache_targets=True, cache_dir=tmp_path)[0]
    assert torch.equal(again["labels"], fresh["labels"]) and torch.equal(again["valid"], fresh["valid"])
    # A damaged file is recomputed (here: the ray cast is called) and replaced.
    path.write_bytes(b"not an npz")
    with pytest.raises(AssertionError, match="recomputed"):
        PONDataset(*args, cache_targets=True, cache_dir=tmp_path)[0]


def test_max_samples_spreads_over_the_split_and_exact_depth_is_resized_like_the_image(world):
    full = PONDataset(world.root, world.version, world.val_split)
    few = PONDataset(world.root, world.version, world.val_split, max_samples=4, depth_source="exact")
    assert len(few) == 4 and few.items[0] == full.items[0] and few.items[-1] == full.items[-1]
    item = few[0]
    assert item["depth"].shape == (1, 1, 608, 800) and item["depth_valid"].shape == item["depth"].shape
    assert item["depth"][..., 600:, :].abs().max() == 0 and item["depth_valid"][..., :600, :].any()
