"""``BEVModel(batch, decode=False)``: a stage without L_BEV runs no BEV encoder or heads, and tells the
transform that it may skip its BEV output."""

from dataclasses import dataclass

import pytest
import torch
from torch import nn

from bevkit.data.batch import Batch
from bevkit.geometry import BEVGrid
from bevkit.models import BEVEncoder, BEVHeads, build_backbone
from bevkit.transforms.base import TransformOutput, ViewTransform
from bevkit.transforms.bev_model import BEVModel


@dataclass
class _Config:
    pass


class _Probe(ViewTransform):
    """Zeros of the grid's shape, or no BEV when the inputs do not want one (``skips``)."""

    name = "decode_probe"
    Config = _Config
    skips = True

    def __init__(self, config, *, in_channels, grid):
        super().__init__(config, in_channels=in_channels, grid=grid)
        self.out_channels = 4
        self.weight = nn.Parameter(torch.zeros(()))
        self.wanted: list[bool] = []

    def forward(self, inputs):
        self.wanted.append(inputs.bev_wanted)
        if self.skips and not inputs.bev_wanted:
            return TransformOutput(bev=None, losses={"own": self.weight.square()})
        B = inputs.features.shape[0]
        return TransformOutput(bev=torch.zeros(B, 4, *self.grid.shape) + self.weight)


class _Ignoring(_Probe):
    skips = False


class _Broken(_Probe):
    def forward(self, inputs):
        return TransformOutput(bev=None)


def _model(cls):
    grid = BEVGrid(x_bounds=(-10, 10), y_bounds=(-10, 10), resolution=1.0)
    return BEVModel(
        build_backbone("tiny", out_channels=8),
        cls(_Config(), in_channels=8, grid=grid),
        BEVEncoder(4, width=8),
        BEVHeads(8, ["vehicle"]),
    )


@pytest.fixture
def batch(rig_factory):
    cameras = rig_factory(batch=1, image_hw=(96, 160))
    return Batch(
        images=torch.rand(1, 6, 3, 96, 160), cameras=cameras, ego_pose=torch.eye(4)[None], targets={}
    )


def _count_calls(model) -> list[str]:
    calls: list[str] = []
    for name in ("bev_encoder", "heads"):
        getattr(model, name).register_forward_hook(lambda *_, name=name: calls.append(name))
    return calls


def test_without_decoding_no_encoder_or_head_runs_and_the_transform_may_skip_its_bev(batch):
    model = _model(_Probe)
    calls = _count_calls(model)
    out = model(batch, decode=False)
    assert out.preds == {} and out.transform.bev is None and "own" in out.transform.losses
    assert calls == [] and model.view_transform.wanted == [False]
    decoded = model(batch)
    assert calls == ["bev_encoder", "heads"] and model.view_transform.wanted == [False, True]
    assert decoded.preds["vehicle"]["seg"].shape == (1, 1, 20, 20)


def test_a_transform_that_ignores_the_hint_still_works_undecoded(batch):
    model = _model(_Ignoring)
    calls = _count_calls(model)
    out = model(batch, decode=False)
    assert out.preds == {} and out.transform.bev.shape == (1, 4, 20, 20) and calls == []


def test_no_bev_where_the_model_decodes_is_a_clear_error(batch):
    with pytest.raises(RuntimeError, match=r"'decode_probe' returned bev=None though the model decodes it"):
        _model(_Broken)(batch)
