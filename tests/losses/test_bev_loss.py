"""L_BEV against numbers worked by hand and against an explicit per-cell Python loop."""

import math

import pytest
import torch

from bevkit.data.batch import TaskTargets
from bevkit.losses import BEVLossWeights, bev_loss, task_bev_loss

LN3 = math.log(3.0)


def make_targets(seg, center, offset, valid, visibility=None) -> TaskTargets:
    seg = torch.as_tensor(seg, dtype=torch.float32)
    if visibility is None:
        visibility = (seg[:, 0] > 0.5).to(torch.uint8) * 4
    return TaskTargets(
        seg=seg,
        visibility=visibility,
        center=torch.as_tensor(center, dtype=torch.float32),
        offset=torch.as_tensor(offset, dtype=torch.float32),
        valid=torch.as_tensor(valid, dtype=torch.bool),
    )


def hand_case():
    """A 1 x 2 x 2 grid; every term of every cell is worked out in the comments below.

    cell (0,0): object, valid. seg logit 0 -> p = 0.5; focal = -ln(0.5) * 0.5^2 = 0.25 ln 2.
                center logit 0 vs target 1 -> (0.5 - 1)^2 = 0.25.
                offset (1, -2) vs (0.5, 0.5) -> |0.5| + |-2.5| = 3.0.
    cell (0,1): background, valid. seg logit ln 3 -> p = 0.75; focal = -ln(0.25) * 0.75^2.
                center logit ln 3 -> 0.75 vs 0 -> 0.5625. Offset not counted (no object).
    cell (1,0): object but INVALID (below min_visibility): huge errors that must not count.
    cell (1,1): background, valid. seg logit 0 -> focal = 0.25 ln 2. center 0.5 vs 0.5 -> 0.
    """
    preds = {
        "seg": torch.tensor([[[[0.0, LN3], [-8.0, 0.0]]]]),
        "center": torch.tensor([[[[0.0, LN3], [9.0, 0.0]]]]),
        "offset": torch.tensor([[[[1.0, 50.0], [70.0, -30.0]], [[-2.0, 40.0], [-60.0, 20.0]]]]),
    }
    targets = make_targets(
        seg=[[[[1.0, 0.0], [1.0, 0.0]]]],
        center=[[[[1.0, 0.0], [0.0, 0.5]]]],
        offset=[[[[0.5, 0.0], [0.0, 0.0]], [[0.5, 0.0], [0.0, 0.0]]]],
        valid=[[[[True, True], [False, True]]]],
        visibility=torch.tensor([[[4, 0], [1, 0]]], dtype=torch.uint8),
    )
    return preds, targets


# The hand-worked means: focal over 3 valid cells, center over 3 valid cells, offset over 1 object cell.
HAND_FOCAL = (0.25 * math.log(2) + (-math.log(0.25)) * 0.5625 + 0.25 * math.log(2)) / 3  # 0.375454722803
HAND_CENTER = (0.25 + 0.5625 + 0.0) / 3  # 0.270833333333
HAND_OFFSET = 3.0


def test_terms_match_hand_computed_values_with_masks():
    preds, targets = hand_case()
    terms = task_bev_loss(preds, targets)
    assert terms["focal"].item() == pytest.approx(0.375454722803, abs=1e-6)
    assert terms["focal"].item() == pytest.approx(HAND_FOCAL, abs=1e-6)
    assert terms["center"].item() == pytest.approx(HAND_CENTER, abs=1e-6)
    assert terms["offset"].item() == pytest.approx(HAND_OFFSET, abs=1e-6)


def test_total_is_weighted_sum_with_default_weights():
    preds, targets = hand_case()
    total, parts = bev_loss({"vehicle": preds}, {"vehicle": targets})
    # 0.375454722803 + 2.0 * 0.270833333333 + 0.1 * 3.0
    assert total.item() == pytest.approx(1.21712138947, abs=1e-6)
    assert parts["vehicle/focal"].item() == pytest.approx(HAND_FOCAL, abs=1e-6)
    assert parts["vehicle/center"].item() == pytest.approx(HAND_CENTER, abs=1e-6)
    assert parts["vehicle/offset"].item() == pytest.approx(HAND_OFFSET, abs=1e-6)
    assert parts["vehicle/total"].item() == pytest.approx(1.21712138947, abs=1e-6)
    assert parts["total"].item() == pytest.approx(1.21712138947, abs=1e-6)
    assert all(not v.requires_grad for v in parts.values())


def test_custom_weights_and_mean_over_tasks():
    preds, targets = hand_case()
    # A second task without objects: its offset term is 0 by definition.
    empty_preds = {
        "seg": torch.zeros(1, 1, 2, 2),
        "center": torch.zeros(1, 1, 2, 2),
        "offset": torch.ones(1, 2, 2, 2),
    }
    empty_targets = make_targets(
        seg=torch.zeros(1, 1, 2, 2),
        center=torch.zeros(1, 1, 2, 2),
        offset=torch.zeros(1, 2, 2, 2),
        valid=torch.ones(1, 1, 2, 2, dtype=torch.bool),
    )
    weights = BEVLossWeights(focal=2.0, center=0.5, offset=1.0)
    total, parts = bev_loss(
        {"vehicle": preds, "pedestrian": empty_preds},
        {"vehicle": targets, "pedestrian": empty_targets, "lane": empty_targets},  # extra task ignored
        weights=weights,
    )
    # Empty task: 4 cells of logit 0 with y = 0: focal = 0.25 ln 2 each; center 0.25 each; offset 0.
    ped_total = 2.0 * 0.25 * math.log(2) + 0.5 * 0.25 + 1.0 * 0.0
    veh_total = 2.0 * HAND_FOCAL + 0.5 * HAND_CENTER + 1.0 * HAND_OFFSET
    assert parts["pedestrian/offset"].item() == 0.0
    assert parts["pedestrian/total"].item() == pytest.approx(ped_total, abs=1e-6)
    assert total.item() == pytest.approx((ped_total + veh_total) / 2, abs=1e-6)
    assert "lane/total" not in parts


def loop_reference(preds, targets, gamma, alpha, weights):
    """Per-cell Python loop with math.*, written from the formulas (no torch losses)."""
    seg, cen, off = preds["seg"].tolist(), preds["center"].tolist(), preds["offset"].tolist()
    y, ct = targets.seg.tolist(), targets.center.tolist()
    ot, va = targets.offset.tolist(), targets.valid.tolist()
    focal = center = offset = 0.0
    n_valid = n_obj = 0
    for b in range(len(seg)):
        for i in range(len(seg[b][0])):
            for j in range(len(seg[b][0][i])):
                if not va[b][0][i][j]:
                    continue
                n_valid += 1
                p = 1.0 / (1.0 + math.exp(-seg[b][0][i][j]))
                is_pos = y[b][0][i][j] > 0.5
                p_t = p if is_pos else 1.0 - p
                alpha_t = 1.0 if alpha < 0 else (alpha if is_pos else 1.0 - alpha)
                focal += -alpha_t * (1.0 - p_t) ** gamma * math.log(p_t)
                q = 1.0 / (1.0 + math.exp(-cen[b][0][i][j]))
                center += (q - ct[b][0][i][j]) ** 2
                if is_pos:
                    n_obj += 1
                    offset += abs(off[b][0][i][j] - ot[b][0][i][j]) + abs(off[b][1][i][j] - ot[b][1][i][j])
    focal /= max(n_valid, 1)
    center /= max(n_valid, 1)
    offset = offset / n_obj if n_obj else 0.0
    return focal, center, offset, weights.focal * focal + weights.center * center + weights.offset * offset


@pytest.mark.parametrize("gamma,alpha", [(2.0, -1.0), (2.0, 0.25), (0.0, -1.0), (1.5, 0.75)])
def test_matches_loop_on_random_tensors(gamma, alpha):
    gen = torch.Generator().manual_seed(int(gamma * 10 + alpha * 100) % 1000)
    shape = (2, 1, 4, 5)
    preds = {
        "seg": torch.randn(shape, generator=gen) * 3,
        "center": torch.randn(shape, generator=gen) * 2,
        "offset": torch.randn(2, 2, 4, 5, generator=gen) * 4,
    }
    seg = (torch.rand(shape, generator=gen) > 0.6).float()
    targets = make_targets(
        seg=seg,
        center=torch.rand(shape, generator=gen) * seg,
        offset=torch.randn(2, 2, 4, 5, generator=gen) * 2 * seg,
        valid=torch.rand(shape, generator=gen) > 0.3,
    )
    weights = BEVLossWeights()
    focal, center, offset, total_ref = loop_reference(preds, targets, gamma, alpha, weights)
    total, parts = bev_loss({"t": preds}, {"t": targets}, focal_gamma=gamma, focal_alpha=alpha)
    assert parts["t/focal"].item() == pytest.approx(focal, rel=1e-5, abs=1e-7)
    assert parts["t/center"].item() == pytest.approx(center, rel=1e-5, abs=1e-7)
    assert parts["t/offset"].item() == pytest.approx(offset, rel=1e-5, abs=1e-7)
    assert total.item() == pytest.approx(total_ref, rel=1e-5)


def test_invalid_cells_get_no_gradient_and_all_invalid_is_zero():
    preds, targets = hand_case()
    preds = {k: v.clone().requires_grad_(True) for k, v in preds.items()}
    total, _ = bev_loss({"vehicle": preds}, {"vehicle": targets})
    total.backward()
    for key in ("seg", "center", "offset"):
        grad = preds[key].grad
        assert torch.all(grad[..., 1, 0] == 0), key  # the invalid cell
    assert preds["seg"].grad[0, 0, 0, 0] != 0
    # Offset gradient only on the one valid object cell.
    assert torch.count_nonzero(preds["offset"].grad) == 2

    all_invalid = TaskTargets(**{**targets.__dict__, "valid": torch.zeros_like(targets.valid)})
    total, parts = bev_loss({"vehicle": preds}, {"vehicle": all_invalid})
    assert total.item() == 0.0 and math.isfinite(total.item())


def test_bad_inputs_raise_clear_errors():
    preds, targets = hand_case()
    with pytest.raises(KeyError, match="no targets for task"):
        bev_loss({"vehicle": preds}, {"lane": targets})
    with pytest.raises(ValueError, match="same BEV grid"):
        bev_loss({"vehicle": {**preds, "seg": torch.zeros(1, 1, 3, 3)}}, {"vehicle": targets})
    with pytest.raises(KeyError, match="'center'"):
        bev_loss({"vehicle": {"seg": preds["seg"], "offset": preds["offset"]}}, {"vehicle": targets})
    with pytest.raises(ValueError, match="no predictions"):
        bev_loss({}, {"vehicle": targets})
