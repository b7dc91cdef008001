"""PointBeV: the pulled features against a brute-force projection and bilinear sampling, the
fine-pass selection against a direct top-k, the pillars and the embedding by hand, the two-pass
merge and the loss mask, config errors, and an overfit on a tiny synthetic world."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import torch
from overfit_world import OVERFIT_GRID, four_sample_batch, vehicle_iou

from bevkit.data.batch import TaskTargets
from bevkit.geometry import BEVGrid, Cameras
from bevkit.losses.bev import masked_targets
from bevkit.transforms import simplebev
from bevkit.transforms.base import TransformConfigError, TransformInputs, TransformOutput
from bevkit.transforms.bev_model import EMPTY_LOGIT, merge_passes, predict_unsampled_empty
from bevkit.transforms.pointbev import (
    FourierEmbedding,
    PointBeVConfig,
    PointBeVTransform,
    fine_cells,
    fourier_frequencies,
    pillar_points,
    pull_features,
    strided_cells,
)

GRID = BEVGrid(x_bounds=(-16.0, 16.0), y_bounds=(-16.0, 16.0), resolution=1.0)


# ----------------------------------------------------------------------------- the pulling
def _brute_force_pull(features: np.ndarray, K: np.ndarray, T: np.ndarray, point: np.ndarray) -> np.ndarray:
    """One point, by hand: project into each camera, keep z > 0 and 0.5 <= u <= w - 0.5 (and v),
    bilinear between the four pixel centres around it, mean over the cameras kept."""
    N, C, h, w = features.shape
    samples = []
    for n in range(N):
        R, t = T[n, :3, :3], T[n, :3, 3]
        cam = R.T @ (point - t)  # ego -> camera
        if cam[2] <= 0:
            continue
        u, v = (K[n] @ cam)[:2] / cam[2]
        if not (0.5 <= u <= w - 0.5 and 0.5 <= v <= h - 0.5):
            continue
        x, y = u - 0.5, v - 0.5  # pixel centres at integers
        j, i = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - j, y - i
        value = np.zeros(C)
        for di, dj, weight in (
            (0, 0, (1 - fx) * (1 - fy)),
            (0, 1, fx * (1 - fy)),
            (1, 0, (1 - fx) * fy),
            (1, 1, fx * fy),
        ):
            ii, jj = min(i + di, h - 1), min(j + dj, w - 1)
            value += weight * features[n, :, ii, jj]
        samples.append(value)
    return np.mean(samples, axis=0) if samples else np.zeros(C)


def _use_builder(monkeypatch, builder: str) -> None:
    """Build the sampling operator with numba's compiled builder (the CPU default) or torch's."""
    if builder == "torch":
        monkeypatch.setattr("bevkit.transforms.simplebev.lift_builder_available", lambda dtype: False)


@pytest.mark.parametrize("builder", ["compiled", "torch"])
def test_pulled_features_equal_a_brute_force_projection_and_bilinear_sampling(
    rig_factory, monkeypatch, builder
):
    _use_builder(monkeypatch, builder)
    cams = rig_factory(batch=2, image_hw=(64, 128), jitter=0.3, seed=1).scaled(8)  # 8 x 16 features
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn(2, 6, 5, 8, 16, generator=gen, dtype=torch.float64)
    cells = torch.tensor([[0, 17, 300, 528, 1023], [5, 6, 400, 700, 1000]])
    points = pillar_points(GRID, cells, (-3.375, 5.375), 8).double()  # [2, 5, 8, 3]
    got = pull_features(feats, cams.to(dtype=torch.float64), points.view(2, -1, 3)).view(2, 5, 8, 5)
    K, T = cams.intrinsics.double().numpy(), cams.cam_to_ego.double().numpy()
    seen = 0
    for b in range(2):
        for p in range(5):
            for z in range(8):
                expected = _brute_force_pull(feats[b].numpy(), K[b], T[b], points[b, p, z].numpy())
                np.testing.assert_allclose(got[b, p, z].numpy(), expected, atol=1e-10)
                seen += bool(np.any(expected))
    assert seen > 40  # most of the 80 points are seen by some camera


def test_both_builders_pull_the_same_features_and_gradients(rig_factory, monkeypatch):
    cams = rig_factory(batch=2, image_hw=(64, 128), jitter=0.3, seed=2).scaled(8)
    feats = torch.randn(2, 6, 4, 8, 16, generator=torch.Generator().manual_seed(1))
    n_cells = GRID.shape[0] * GRID.shape[1]
    cells = torch.randint(0, n_cells, (2, 200), generator=torch.Generator().manual_seed(2))
    points = pillar_points(GRID, cells, (-3.375, 5.375), 8).view(2, -1, 3)
    weights = torch.randn(2, points.shape[1], 4, generator=torch.Generator().manual_seed(3))
    compiled_builds = []
    real = simplebev.compiled_lift_matrix
    monkeypatch.setattr(simplebev, "compiled_lift_matrix", lambda *a: compiled_builds.append(1) or real(*a))
    results = {}
    for builder in ("compiled", "torch"):
        with monkeypatch.context() as patch:
            _use_builder(patch, builder)
            leaf = feats.clone().requires_grad_()
            pulled = pull_features(leaf, cams, points)
            (pulled * weights).sum().backward()
            results[builder] = (pulled.detach(), leaf.grad)
    assert compiled_builds == [1]  # the first pass built through numba, the second did not
    assert results["torch"][0].abs().sum() > 0
    for got, want in zip(results["compiled"], results["torch"], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_pillars_sit_at_cell_centres_with_the_authors_heights():
    cells = torch.tensor([[0, 33]])  # row 0 col 0; row 1 col 1 on the 32 x 32 grid
    points = pillar_points(GRID, cells, (-3.375, 5.375), 8)
    assert points[0, 0, 0].tolist() == pytest.approx([15.5, 15.5, -3.375])  # front-left corner cell
    assert points[0, 1, -1].tolist() == pytest.approx([14.5, 14.5, 5.375])
    assert torch.diff(points[0, 0, :, 2]).tolist() == pytest.approx([1.25] * 7)


def test_fourier_embedding_codes_by_hand():
    assert fourier_frequencies(8).tolist() == [0, 1, 2, 4, 8, 16, 32, 64]  # the authors' integer 2**(k-1)
    emb = FourierEmbedding(3, 8, 0, 4)
    v = torch.tensor([[0.25, -0.1, 0.5]])
    code = []
    for value in v[0].tolist():
        phases = [2 * math.pi * f * value for f in (0.0, 1.0, 2.0)]
        code += [math.cos(a) for a in phases] + [math.sin(a) for a in phases]
    lin = emb.mlp.layers[0]
    expected = torch.tensor(code) @ lin.weight.T + lin.bias
    torch.testing.assert_close(emb(v)[0], expected, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- which cells
def test_fine_cells_are_the_windows_of_a_direct_top_k():
    scores = torch.zeros(1, 10, 10)
    scores[0, 2, 3], scores[0, 7, 7], scores[0, 5, 0] = 0.9, 0.8, 0.3  # top 2: (2, 3), (7, 7)
    cells = fine_cells(scores, anchors=2, window=3, count=18)
    expected = sorted(
        r * 10 + c
        for ar, ac in ((2, 3), (7, 7))
        for r in range(ar - 1, ar + 2)
        for c in range(ac - 1, ac + 2)
    )
    assert cells[0].tolist() == expected  # the two 3 x 3 windows, row-major
    more = fine_cells(scores, anchors=2, window=3, count=25, generator=torch.Generator().manual_seed(0))
    assert more[0, :18].tolist() == expected and len(set(more[0].tolist())) == 25  # 7 random others
    assert not set(more[0, 18:].tolist()) & set(expected)
    fewer = fine_cells(scores, anchors=2, window=3, count=5)
    assert fewer[0].tolist() == expected[:5]  # the first ones in row-major order, as the authors'
    edge = fine_cells(torch.eye(10)[None] * torch.arange(10.0), anchors=1, window=3, count=4)
    assert edge[0].tolist() == [88, 89, 98, 99]  # the window is clipped by the grid's border


def test_strided_cells_of_the_coarse_inference_pass():
    cells = strided_cells((8, 8), 4)
    assert cells.tolist() == [2 * 8 + 2, 2 * 8 + 6, 6 * 8 + 2, 6 * 8 + 6]


# ----------------------------------------------------------------------------- passes and masks
def _transform(**overrides) -> PointBeVTransform:
    torch.manual_seed(0)
    small = dict(embed_dims=8, coord_hidden=8, anchors=4, fine_window=3, **overrides)
    return PointBeVTransform(small, in_channels=6, grid=GRID)


def _inputs(rig_factory) -> TransformInputs:
    cams = rig_factory(batch=2, image_hw=(64, 128), jitter=0.3).scaled(8)
    feats = torch.randn(2, 6, 6, 8, 16, generator=torch.Generator().manual_seed(0))
    return TransformInputs(features=feats, cameras=cams, image_cameras=cams, grid=GRID)


def test_training_pass_computes_its_share_and_eval_is_dense(rig_factory):
    t, inputs = _transform(train_share=0.25), _inputs(rig_factory)
    out = t.train()(inputs)
    assert out.bev_mask.shape == (2, 32, 32) and out.bev_mask.sum(dim=(1, 2)).tolist() == [256, 256]
    assert (out.bev.abs().sum(1) > 0).eq(out.bev_mask).all()  # features only where computed
    dense = t.eval()(inputs)
    assert dense.bev_mask is None and (dense.bev.abs().sum(1) > 0).all()
    assert t.refine(inputs, dense, {}) is None  # no fine pass after a dense one


def test_coarse_to_fine_inference_is_the_strided_pass_then_the_top_windows(rig_factory):
    t, inputs = (
        _transform(eval_mode="coarse_to_fine", eval_coarse_stride=4, fine_share=36 / 1024),
        _inputs(rig_factory),
    )
    coarse = t.eval()(inputs)
    assert coarse.bev_mask.sum(dim=(1, 2)).tolist() == [64, 64]
    seg = torch.randn(2, 1, 32, 32, generator=torch.Generator().manual_seed(1))
    fine = t.refine(inputs, coarse, {"vehicle": {"seg": seg}})
    expected = fine_cells(seg[:, 0].sigmoid() * coarse.bev_mask, 4, 3, 36)
    assert torch.equal(fine.aux["cells"], expected)


def test_two_passes_merge_as_the_authors_and_unsampled_cells_are_predicted_empty():
    B, X, Y = 1, 2, 3
    m1 = torch.tensor([[[1, 1, 0], [0, 0, 0]]], dtype=torch.bool)
    m2 = torch.tensor([[[0, 1, 1], [0, 0, 0]]], dtype=torch.bool)
    first = TransformOutput(bev=torch.full((B, 1, X, Y), 2.0), bev_mask=m1, losses={"a": torch.tensor(1.0)})
    second = TransformOutput(bev=torch.full((B, 1, X, Y), 4.0), bev_mask=m2, losses={"a": torch.tensor(2.0)})
    p1 = {"vehicle": {"seg": torch.full((B, 1, X, Y), 1.0)}}
    p2 = {"vehicle": {"seg": torch.full((B, 1, X, Y), 3.0)}}
    out, preds = merge_passes(first, p1, second, p2)
    assert preds["vehicle"]["seg"][0, 0].tolist() == [[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]  # mean where both
    assert out.bev_mask.tolist() == (m1 | m2).tolist() and float(out.losses["a"]) == 3.0
    empty = predict_unsampled_empty(preds, out.bev_mask)["vehicle"]["seg"][0, 0]
    assert empty.tolist() == [[1.0, 2.0, 3.0], [EMPTY_LOGIT] * 3]


def test_the_loss_counts_only_the_computed_cells():
    seg = torch.zeros(1, 1, 2, 2)
    t = TaskTargets(
        seg=seg,
        visibility=torch.zeros(1, 2, 2, dtype=torch.uint8),
        center=seg,
        offset=torch.zeros(1, 2, 2, 2),
        valid=torch.tensor([[[[True, True], [False, True]]]]),
    )
    mask = torch.tensor([[[True, False], [True, True]]])
    assert masked_targets({"v": t}, mask)["v"].valid[0, 0].tolist() == [[True, False], [False, True]]
    assert masked_targets({"v": t}, None)["v"] is t


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"train_share": 0.0}, "train_share"),
        ({"train_share": 1.5}, "train_share"),
        ({"fine_share": -0.1}, "fine_share"),
        ({"anchors": 2000}, "anchors"),
        ({"fine_window": 4}, "fine_window"),
        ({"eval_mode": "sparse"}, "eval_mode"),
        ({"z_bounds": (2.0, 1.0)}, "z_bounds"),
    ],
)
def test_config_errors_are_one_line(overrides, message):
    with pytest.raises(TransformConfigError, match=message) as err:
        PointBeVTransform(overrides, in_channels=8, grid=GRID)  # 1024 cells: 2000 anchors is too many
    assert "\n" not in str(err.value)


def test_defaults_are_the_authors():
    cfg = PointBeVConfig()
    assert (cfg.z_bounds, cfg.z_points, cfg.embed_dims, cfg.height_layers) == ((-3.375, 5.375), 8, 128, 4)
    assert (round(cfg.train_share * 40000), round(cfg.fine_share * 40000), cfg.anchors, cfg.fine_window) == (
        2500,
        2500,
        100,
        9,
    )
    assert (cfg.eval_mode, cfg.fine, cfg.coord_frequencies, cfg.coord_hidden) == ("dense", True, 8, 256)


# ----------------------------------------------------------------------------- overfit
OVERFIT_CONFIG = {
    "embed_dims": 16,
    "coord_hidden": 16,
    "train_share": 0.25,
    "fine_share": 0.25,
    "anchors": 20,
}
OVERFIT_STEPS, OVERFIT_IOU, OVERFIT_DROP = 400, 0.70, 0.2


@pytest.mark.slow
def test_overfits_four_synthetic_samples(tmp_path):
    """4 samples of a tiny synthetic world, full-batch AdamW; vehicle IoU (eval mode, dense) above
    0.70, and at least 0.2 lower when each sample is given another sample's images and cameras.

    Measured: IoU 0.56 after 100 steps, 0.78 after 150 (where it stops), 0.47 with another
    sample's images; 160 s on one core of the 2-core dev machine while a training run used both.
    """
    from bevkit.losses.bev import bev_loss
    from bevkit.transforms import build_bev_model

    start = time.monotonic()
    batch = four_sample_batch(tmp_path)
    torch.manual_seed(0)
    model = build_bev_model(
        "pointbev",
        OVERFIT_CONFIG,
        backbone="tiny",
        feature_channels=16,
        bev_width=16,
        tasks=("vehicle",),
        grid=OVERFIT_GRID,
    )
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    iou = 0.0
    for step in range(1, OVERFIT_STEPS + 1):
        model.train()
        out = model(batch)
        loss, _ = bev_loss(out.preds, masked_targets(batch.targets, out.transform.bev_mask))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 0:
            iou = vehicle_iou(model, batch)
            print(f"step {step}: loss {loss.item():.3f}, IoU {iou:.3f}, {time.monotonic() - start:.0f} s")
            if iou > OVERFIT_IOU:
                break
    assert iou > OVERFIT_IOU, f"vehicle IoU {iou:.3f} after {step} steps"
    rolled = Cameras(
        batch.cameras.intrinsics.roll(1, 0), batch.cameras.cam_to_ego.roll(1, 0), batch.cameras.image_hw
    )
    other = vehicle_iou(
        model, dataclasses.replace(batch, images=batch.images.roll(1, 0), cameras=rolled), batch.targets
    )
    print(f"IoU with the images of another sample: {other:.3f}")
    assert other < iou - OVERFIT_DROP, (iou, other)
