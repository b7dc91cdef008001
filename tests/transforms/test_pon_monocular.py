"""PON's monocular setting end to end: every built-in transform takes a one-camera sample on the
camera-plane grid unchanged, and the multi-class head, loss and metric learn a sample pair."""

from __future__ import annotations

import warnings

import pytest
import torch

from bevkit.data.pon import PON_CLASS_WEIGHTS, PON_CLASSES, PON_PRIORS, PONGrid
from bevkit.data.pon_dataset import PONDataset, collate_pon
from bevkit.data.synthetic import SYNTHETIC_VERSION
from bevkit.eval.metrics import MultiClassIoU
from bevkit.losses import multiclass_loss
from bevkit.transforms.bev_model import build_bev_model

GRID = PONGrid().as_bev_grid()
# A one-camera rig: BEVFormer's camera embedding is sized by its config.
ONE_CAMERA = {"bevformer": {"num_cams": 1}}


@pytest.fixture(scope="module")
def pon_pair(tiny_world):
    ds = PONDataset(tiny_world, SYNTHETIC_VERSION, "train", cameras=("CAM_FRONT",), input_size=(128, 192))
    return collate_pon([ds[0], ds[len(ds) - 1]])


def _model(name: str):
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Splat2BEV: no teacher on a random backbone
        return build_bev_model(
            name,
            ONE_CAMERA.get(name),
            backbone="tiny",
            bev_width=32,
            grid=GRID,
            classes=PON_CLASSES,
            class_priors=PON_PRIORS,
        )


@pytest.mark.parametrize(
    "name", ["lss", "simplebev", "splat2bev", "cvt", "bevformer", "gaussianlss", "pointbev", "ipm"]
)
def test_every_builtin_transform_takes_a_monocular_sample_on_pons_grid(pon_pair, name):
    batch = pon_pair
    labels = batch.classes.labels
    with torch.no_grad():
        seg = _model(name).eval()(batch).preds["classes"]["seg"]
    assert seg.shape == labels.shape == (2, 14, 196, 200) and torch.isfinite(seg).all()


def test_lss_learns_pons_classes_on_a_sample_pair(pon_pair):
    """20 steps on two camera samples: PON's balanced BCE falls and the map classes are found."""
    batch = pon_pair
    labels, valid = batch.classes.labels, batch.classes.valid
    model = _model("lss")
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses, first = [], None
    for _ in range(20):
        logits = model(batch).preds["classes"]["seg"]
        if first is None:
            first = _iou(logits, labels, valid)
        loss = multiclass_loss(logits, labels, valid, "pon_bce", PON_CLASS_WEIGHTS)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    iou = _iou(logits, labels, valid)
    assert losses[-1] < 0.6 * losses[0], losses
    assert iou["drivable_area"] > max(0.6, first["drivable_area"] + 0.25), (first, iou)
    assert iou["walkway"] > max(0.4, first["walkway"] + 0.25), (first, iou)


def _iou(logits, labels, valid) -> dict:
    metric = MultiClassIoU(PON_CLASSES)
    metric.update(logits, labels, valid)
    return metric.compute()
