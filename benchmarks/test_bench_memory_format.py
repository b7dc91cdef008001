"""A CPU training step of the CPU-preset models in the default and the channels-last memory layout.

bevkit trains in the default (contiguous) layout. Channels-last makes an LSS step about 1.2x
faster on the 2-core AMD dev machine (and Simple-BEV's slower), but torch 2.14.1's CPU backward of a
strided 1x1 convolution on a channels-last input with fewer than 16 channels corrupts the heap
(docs/training.md, "Where a CPU step goes"), so the layout is not adopted. This benchmark keeps
the gain measurable for the torch version that fixes it.

Run: .venv/bin/pytest benchmarks/test_bench_memory_format.py --benchmark-enable -q
"""

import pytest
import torch
from bench_common import rig_batch

from bevkit.config import build_config, build_model
from bevkit.losses import bev_loss

TASKS = ("vehicle", "pedestrian", "lane")


def _train_step(name: str, layout: str):
    """One optimiser step of ``bevkit train transform=NAME`` (CPU preset, three heads, random
    weights, batch 2): forward, the BEV loss, backward, AdamW."""
    torch.manual_seed(0)
    cfg = build_config([f"transform={name}", "model.backbone.init=random", "task=vehicle,ped,lane"])
    model = build_model(cfg).train()
    if layout == "channels_last":
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = rig_batch(2, tasks=TASKS)

    def step():
        loss, _ = bev_loss(model(batch).preds, batch.targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
@pytest.mark.parametrize("name", ["lss", "simplebev"])
def test_bench_train_step_layout(benchmark, name, layout):
    step = _train_step(name, layout)
    benchmark.pedantic(step, rounds=5, warmup_rounds=2)
