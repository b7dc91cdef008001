"""Per-task heads: outputs, the low seg prior, separate parameters per task; the multi-class head."""

import math

import pytest
import torch

from bevkit.data.pon import PON_CLASSES, PON_PRIORS
from bevkit.models import SEG_PRIOR, BEVHeads
from bevkit.models.heads import MultiClassHead


def test_outputs_per_task():
    heads = BEVHeads(8, ["vehicle", "pedestrian", "lane"]).eval()
    with torch.no_grad():
        out = heads(torch.rand(2, 8, 20, 30))
    assert list(out) == ["vehicle", "pedestrian", "lane"]
    for task_out in out.values():
        assert task_out["seg"].shape == (2, 1, 20, 30)
        assert task_out["center"].shape == (2, 1, 20, 30)
        assert task_out["offset"].shape == (2, 2, 20, 30)


def test_seg_starts_at_the_prior():
    heads = BEVHeads(8, ["vehicle"]).eval()
    # Zero features: the eval-mode BN (running mean 0, var 1) and ReLU give 0, so seg = its bias.
    with torch.no_grad():
        out = heads(torch.zeros(1, 8, 5, 5))["vehicle"]
    assert torch.allclose(torch.sigmoid(out["seg"]), torch.full((1, 1, 5, 5), 0.1), atol=1e-6)
    assert SEG_PRIOR == 0.1
    assert heads.heads["vehicle"].seg.bias.item() == pytest.approx(-math.log(9.0))  # -2.1972
    assert torch.all(out["offset"] == 0)


def test_tasks_have_separate_parameters():
    heads = BEVHeads(4, ["vehicle", "lane"])
    out = heads(torch.rand(1, 4, 6, 6))
    out["vehicle"]["seg"].sum().backward()
    assert heads.heads["vehicle"].seg.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in heads.heads["lane"].parameters())


@pytest.mark.parametrize("tasks", [[], "vehicle", ["vehicle", "vehicle"], ["a.b"]])
def test_bad_task_lists(tasks):
    with pytest.raises(ValueError):
        BEVHeads(4, tasks)


def test_multiclass_head_starts_each_class_at_its_prior():
    head = MultiClassHead(8, PON_CLASSES, PON_PRIORS)
    torch.nn.init.zeros_(head.seg.weight)
    out = head(torch.randn(2, 8, 5, 6))["classes"]["seg"]
    assert out.shape == (2, 14, 5, 6)
    torch.testing.assert_close(torch.sigmoid(out[0, :, 0, 0]), torch.tensor(PON_PRIORS), rtol=1e-5, atol=0)
    with pytest.raises(ValueError, match="14 priors in"):
        MultiClassHead(8, PON_CLASSES, [0.5])
