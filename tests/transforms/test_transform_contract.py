"""Every registered transform, plugins included, honours the ViewTransform contract inside a BEVModel."""

from __future__ import annotations

import warnings

import pytest
import torch

from bevkit.data.batch import Batch
from bevkit.geometry import BEVGrid
from bevkit.transforms import BEVModel, TransformOutput, available_transforms, build_bev_model
from bevkit.transforms.registry import _module_findable

GRID = BEVGrid(x_bounds=(-16.0, 16.0), y_bounds=(-16.0, 16.0), resolution=1.0)
TASKS = ("vehicle", "pedestrian")
IMAGE_HW = (64, 128)  # the tiny backbone's coarsest stride is 32


def registered():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return available_transforms()


def build(info, seed: int = 0) -> BEVModel:
    module = info.target.split(":")[0]
    if info.origin == "builtin" and not _module_findable(module):
        pytest.skip(f"{module} is not in this tree yet; it joins this test when it lands")
    torch.manual_seed(seed)
    return build_bev_model(
        info.name, None, backbone="tiny", feature_channels=16, bev_width=16, tasks=TASKS, grid=GRID
    )


def make_batch(rig_factory, seed: int = 0) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    cams = rig_factory(batch=2, image_hw=IMAGE_HW, jitter=0.3, seed=seed)
    images = torch.rand(2, 6, 3, *IMAGE_HW, generator=gen)
    depth = 2.0 + 30.0 * torch.rand(2, 6, 1, *IMAGE_HW, generator=gen)
    return Batch(
        images=images,
        cameras=cams,
        ego_pose=torch.eye(4).expand(2, 4, 4).clone(),
        targets={},
        depth=depth,
        depth_valid=torch.ones_like(depth, dtype=torch.bool),
    )


def scalar_objective(out) -> torch.Tensor:
    total = sum(p.float().mean() for task in out.preds.values() for p in task.values())
    return total + sum(loss for loss in out.transform.losses.values())


@pytest.mark.parametrize("info", registered(), ids=lambda info: info.name)
def test_transform_contract(info, rig_factory):
    """Output shapes, finite values, determinism under a seed, a backward pass that reaches the backbone."""
    batch = make_batch(rig_factory)
    runs = []
    for _ in range(2):  # the same seeds twice: the same model and the same outputs, bit for bit
        model = build(info, seed=3)
        torch.manual_seed(5)
        runs.append((model, model(batch)))
    (model, out), (_, again) = runs
    assert [name for name, _ in model.named_children()] == [
        "backbone",
        "view_transform",
        "bev_encoder",
        "heads",
    ]
    vt = model.view_transform
    assert vt.name == info.name and vt.description and vt.paper_url and vt.out_channels >= 1

    assert isinstance(out.transform, TransformOutput)
    assert out.transform.bev.shape == (2, vt.out_channels, *GRID.shape)
    for task in TASKS:
        assert out.preds[task]["seg"].shape == (2, 1, *GRID.shape)
        assert out.preds[task]["center"].shape == (2, 1, *GRID.shape)
        assert out.preds[task]["offset"].shape == (2, 2, *GRID.shape)
        assert all(torch.isfinite(p).all() for p in out.preds[task].values())
        for key in ("seg", "center", "offset"):
            torch.testing.assert_close(out.preds[task][key], again.preds[task][key], rtol=0, atol=0)
    assert torch.isfinite(out.transform.bev).all()
    torch.testing.assert_close(out.transform.bev, again.transform.bev, rtol=0, atol=0)
    assert all(torch.isfinite(v).all() for v in out.transform.losses.values())

    scalar_objective(out).backward()
    backbone_grads = [p.grad for p in model.backbone.parameters() if p.grad is not None]
    assert backbone_grads, f"{info.name}: no gradient reached the backbone"
    assert all(torch.isfinite(g).all() for g in backbone_grads)
    assert sum(g.abs().sum() for g in backbone_grads) > 0, f"{info.name}: the backbone gradient is zero"
    vt_params = [p for p in vt.parameters() if p.requires_grad]
    if vt_params:
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in vt_params)


def test_the_plugin_is_among_the_parametrised_transforms():
    assert "ipm" in {info.name for info in registered()}, "install the plugin: pip install -e bevkit_plugins"
