"""BEVCalibration's reliability bins against a hand-worked case and a brute-force loop (the bins
an evaluation records are checked against its own IoU counts in test_evaluate.py)."""

import math

import pytest
import torch

from bevkit.eval.calibration import (
    BEVCalibration,
    calibration_summary,
    edge_iou,
    pool_calibration,
    recalibrated_best_iou,
)
from bevkit.eval.plots import reliability_figure
from bevkit.eval.results import visibility_key
from tests.eval.test_metrics import logit, targets_from


def preds_of(probs) -> dict:
    logits = torch.tensor([[[[logit(p) for p in row] for row in probs]]], dtype=torch.float32)
    return {"vehicle": {"seg": logits}}


def test_four_bins_by_hand():
    # Six valid cells and one invalid (its probability 0.95 and target 0 must not count).
    probs = [[0.1, 0.1, 0.3, 0.6], [0.9, 0.9, 0.95, 0.2]]
    seg = [[[[0.0, 1.0, 0.0, 1.0], [1.0, 1.0, 0.0, 0.0]]]]
    valid = [[[[True, True, True, True], [True, True, False, False]]]]
    metric = BEVCalibration(["vehicle"], bins=4)
    metric.update(preds_of(probs), {"vehicle": targets_from(seg, valid=valid)})
    got = metric.compute()["vehicle"]
    # Bins [0, .25): 0.1, 0.1 (one positive); [.25, .5): 0.3; [.5, .75): 0.6 (positive); [.75, 1]: 0.9, 0.9.
    assert got["cells"] == [2, 1, 1, 2] and got["positives"] == [1, 0, 1, 2]
    assert got["prob_sum"] == pytest.approx([0.2, 0.3, 0.6, 1.8], abs=1e-6)
    assert got["ece"] == pytest.approx((0.8 + 0.3 + 0.4 + 0.2) / 6, abs=1e-6)
    assert got["positive_rate"] == pytest.approx(4 / 6) and got["mean_prob"] == pytest.approx(
        2.9 / 6, abs=1e-6
    )
    assert got["positives_above"] == pytest.approx({"0.25": 0.75, "0.5": 0.75, "0.75": 0.5})
    # At 0.25: 3 of the 4 predicted cells positive, 4 positives: 3 / (4 + 4 - 3); at 0.5: 3 / 4.
    assert edge_iou(got) == pytest.approx({"0.25": 0.6, "0.5": 0.75, "0.75": 0.5})
    # Bins by positive rate: 1.0 (2 cells), 1.0 (1), 0.5 (2 cells, 1 positive), 0.0: the best keeps
    # the first three, 4 of 5 predicted cells positive, every positive found: IoU 0.8, F1 8 / 9.
    assert recalibrated_best_iou(got) == pytest.approx({"iou": 0.8, "f1": 8 / 9, "rate": 0.5})


def test_the_ece_equals_a_brute_force_loop_and_pools_across_batches():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 1, 8, 8, generator=gen) * 2
    seg = (torch.rand(2, 1, 8, 8, generator=gen) < torch.sigmoid(logits) ** 2).float()
    whole = BEVCalibration(["vehicle"], bins=10)
    whole.update({"vehicle": {"seg": logits}}, {"vehicle": targets_from(seg)})
    halves = []
    for i in range(2):
        half = BEVCalibration(["vehicle"], bins=10)
        half.update({"vehicle": {"seg": logits[i : i + 1]}}, {"vehicle": targets_from(seg[i : i + 1])})
        halves.append(half.compute()["vehicle"])
    # Brute force: every cell into its bin, one at a time.
    cells, pos, psum = [0] * 10, [0] * 10, [0.0] * 10
    for p, t in zip(torch.sigmoid(logits).flatten().tolist(), seg.flatten().tolist(), strict=True):
        b = min(int(p * 10), 9)
        cells[b], pos[b], psum[b] = cells[b] + 1, pos[b] + t, psum[b] + p
    ece = sum(n / 128 * abs(k / n - s / n) for n, k, s in zip(cells, pos, psum, strict=True) if n)
    got = whole.compute()["vehicle"]
    assert got["cells"] == cells and got["positives"] == pos and got["ece"] == pytest.approx(ece, abs=1e-6)
    pooled = pool_calibration(halves)
    assert pooled["cells"] == cells and pooled["ece"] == pytest.approx(ece, abs=1e-6)


def test_empty_bins_and_no_positives_give_nan_not_an_error():
    empty = calibration_summary([0.0] * 4, [0.0] * 4, [0.0] * 4)
    assert math.isnan(empty["ece"]) and math.isnan(empty["positives_above"]["0.5"])
    with pytest.raises(ValueError, match="one bin count"):
        pool_calibration([calibration_summary([1.0] * 4, [0.0] * 4, [0.1] * 4), {"bins": 5}])


def seed_bins(cells, positives, prob_sum) -> dict:
    """A result holding only vehicle reliability bins at the charts' headline visibility (vis>=2)."""
    return {"calibration": {"vehicle": {visibility_key(2): calibration_summary(cells, positives, prob_sum)}}}


def test_the_reliability_picture_draws_the_seeds_bins_summed():
    # Two seeds, four bins; the third bin has 30 + 10 cells, under the 50 a point needs.
    seeds = [
        seed_bins([900.0, 60.0, 30.0, 40.0], [9.0, 30.0, 20.0, 36.0], [90.0, 21.0, 18.0, 34.0]),
        seed_bins([1100.0, 40.0, 10.0, 60.0], [11.0, 20.0, 5.0, 54.0], [110.0, 14.0, 6.0, 51.0]),
    ]
    fig = reliability_figure([("lss", seeds)], ["vehicle"])
    (ax,) = fig.axes
    curve = ax.get_lines()[1]  # the first line is the diagonal
    assert curve.get_xdata() == pytest.approx([200 / 2000, 35 / 100, 85 / 100])
    assert curve.get_ydata() == pytest.approx([20 / 2000, 50 / 100, 90 / 100])
    ece = (abs(20 - 200) + abs(50 - 35) + abs(25 - 24) + abs(90 - 85)) / 2240  # 2240 cells
    # Positives at or above 0.5: the last two bins' 25 + 90 of 185.
    assert ax.get_legend().get_texts()[0].get_text() == f"lss: ECE {ece:.3f}, {100 * 115 / 185:.0f} % >= 0.5"
    assert "summed over 2 seeds" in fig.get_suptitle()


def test_a_seed_without_bins_is_not_counted_and_the_legend_says_so():
    # Seed 0 was evaluated before results kept bins: the row pools one seed of two.
    with_bins = seed_bins([900.0, 100.0], [9.0, 60.0], [90.0, 55.0])
    fig = reliability_figure([("lss", [{}, with_bins]), ("cvt", [with_bins, with_bins])], ["vehicle"])
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert texts[0].startswith("lss (1 of 2 seeds): ECE ")
    assert texts[1].startswith("cvt: ECE ")
    assert "summed over each row's seeds" in fig.get_suptitle()
    fig = reliability_figure([("lss", [{}, with_bins])], ["vehicle"])
    assert "summed over" not in fig.get_suptitle()  # one seed's bins: nothing summed
