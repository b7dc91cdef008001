"""``bevkit.eval.cost``: parameter counts by hand, the device name, bad latency settings and the
reference benchmark."""

import pytest
import torch
from torch import nn

from bevkit.eval import cost
from bevkit.eval.checkpoint import EvalError
from bevkit.eval.cost import count_parameters, device_name, machine_info, measure_latency, reference_text


class TwoParts(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Linear(3, 4)  # 3 * 4 + 4 = 16
        self.heads = nn.Conv2d(4, 2, 1, bias=False)  # 4 * 2 = 8


def test_parameters_are_counted_in_total_and_per_part():
    assert count_parameters(TwoParts()) == (24, {"backbone": 16, "heads": 8})


def test_cpu_device_name_carries_the_processor_and_threads():
    name = device_name(torch.device("cpu"))
    assert name.startswith("cpu (") and name.endswith(f", {torch.get_num_threads()} threads)")
    assert machine_info("cpu")["cpu"] in name


def test_latency_needs_a_timed_run():
    with pytest.raises(EvalError, match="runs >= 1"):
        measure_latency(TwoParts(), None, warmup=0, runs=0)


class FakeClock:
    """A ``time`` whose ``perf_counter`` gives a start (0) and a stop per entry of ``durations_ms``."""

    def __init__(self, durations_ms):
        self.ticks = iter(t for d in durations_ms for t in (0.0, d / 1000.0))

    def perf_counter(self):
        return next(self.ticks)


def test_the_reference_benchmark_is_the_best_of_the_matmuls_after_the_first(monkeypatch):
    # The first (warm-up) matmul "takes" 9 ms and is not counted; the timed ones 3, 1, 2 ms.
    monkeypatch.setattr(cost, "time", FakeClock([9.0, 3.0, 1.0, 2.0]))
    monkeypatch.setattr(cost, "_RECENT", {})
    ref = cost.reference_matmul("cpu", size=64, repeats=3)
    # Within a minute the same measurement comes back (the clock would run out if timed again).
    again = cost.reference_matmul("cpu", size=64, repeats=3)
    assert {**again, "age_s": 0.0} == ref and 0.0 <= again["age_s"] < 60
    assert ref["best_ms"] == 1.0 and ref["median_ms"] == 2.0
    assert ref["gflops"] == round(2 * 64**3 / 1e-3 / 1e9, 1)  # 0.5 GFLOP/s, by hand
    assert ref["benchmark"] == "64^3 fp32 matmul" and ref["threads"] == torch.get_num_threads()
    assert (
        reference_text(ref) == "64^3 fp32 matmul 1.0 ms (0.5 GFLOP/s)"
        and reference_text(None) == "not recorded"
    )


def test_the_reference_benchmark_measures_a_real_matmul():
    ref = cost.reference_matmul("cpu", size=256, repeats=2, max_age_s=0.0)
    assert ref["age_s"] == 0.0
    assert 0 < ref["best_ms"] <= ref["median_ms"] and ref["device"] == device_name(torch.device("cpu"))
