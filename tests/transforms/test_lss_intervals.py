"""LSS's compiled interval pooling against the torch pooling, values and gradients, and its rig cache."""

from __future__ import annotations

import pytest
import torch

from bevkit.geometry import BEVGrid
from bevkit.transforms import lss as lss_module
from bevkit.transforms import lss_intervals
from bevkit.transforms.lss import voxel_pool
from bevkit.transforms.lss_intervals import PoolingIntervals, interval_pool
from bevkit.transforms.rig_cache import RigCache

GRID = BEVGrid(x_bounds=(-8.0, 8.0), y_bounds=(-6.0, 10.0), resolution=1.0, z_bounds=(-1.0, 2.0))
DEPTHS = torch.arange(2.0, 14.0, 1.0)


def _rig(rig_factory, seed=3):
    return rig_factory(batch=2, image_hw=(24, 40), num_cameras=3, jitter=0.6, seed=seed).scaled(8)


def _pool(pooling, monkeypatch, depth, context, cams, z_cells):
    monkeypatch.setattr(lss_module, "POOLING", pooling)
    return voxel_pool(depth, context, cams, DEPTHS, GRID, (-1.0, 2.0), z_cells)


@pytest.mark.parametrize("z_cells", [1, 3])
def test_interval_pooling_equals_the_torch_pooling_values_and_gradients(rig_factory, monkeypatch, z_cells):
    torch.manual_seed(0)
    cams = _rig(rig_factory)
    shape_d, shape_c = (2, 3, DEPTHS.numel(), 3, 5), (2, 3, 4, 3, 5)
    depth, context = torch.rand(*shape_d, dtype=torch.float64), torch.randn(*shape_c, dtype=torch.float64)
    grad = torch.randn(2, z_cells * 4, 16, 16, dtype=torch.float64)
    results = {}
    for pooling in ("torch", "intervals"):
        d, c = depth.clone().requires_grad_(), context.clone().requires_grad_()
        bev = _pool(pooling, monkeypatch, d, c, cams, z_cells)
        (bev * grad).sum().backward()
        results[pooling] = (bev, d.grad, c.grad)
    for name, a, b in zip(
        ("bev", "d depth", "d context"), results["torch"], results["intervals"], strict=True
    ):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12, msg=name)
    assert results["intervals"][0].abs().sum() > 0 and (results["intervals"][1] == 0).any()  # points fall out


def test_gradcheck_of_the_interval_pooling(rig_factory, monkeypatch):
    torch.manual_seed(1)
    cams = _rig(rig_factory)
    monkeypatch.setattr(lss_module, "POOLING", "intervals")
    depth = torch.rand(2, 3, DEPTHS.numel(), 3, 5, dtype=torch.float64, requires_grad=True)
    context = torch.randn(2, 3, 2, 3, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda d, c: voxel_pool(d, c, cams, DEPTHS, GRID, (-1.0, 2.0), 2), (depth, context), fast_mode=True
    )


def test_intervals_are_cached_per_rig_and_a_moved_camera_gets_its_own(rig_factory, monkeypatch):
    monkeypatch.setattr(lss_intervals, "CACHE", RigCache(size=8))
    calls = []
    real = lss_intervals._intervals_from_cells
    monkeypatch.setattr(lss_intervals, "_intervals_from_cells", lambda *a: calls.append(1) or real(*a))
    depth, context = torch.rand(2, 3, DEPTHS.numel(), 3, 5), torch.randn(2, 3, 4, 3, 5)
    cams = _rig(rig_factory)
    first = _pool("intervals", monkeypatch, depth, context, cams, 1)
    again = _pool("intervals", monkeypatch, depth, context, cams, 1)
    assert len(calls) == 1 and torch.equal(first, again)
    moved = _rig(rig_factory, seed=4)
    other = _pool("intervals", monkeypatch, depth, context, moved, 1)
    assert len(calls) == 2 and not torch.equal(first, other)
    torch.testing.assert_close(other, _pool("torch", monkeypatch, depth, context, moved, 1))
    assert len(lss_intervals.CACHE) == 2 and lss_intervals.CACHE.misses == 2


def test_mixed_dtypes_are_one_line_errors(rig_factory):
    iv = PoolingIntervals(*(torch.zeros(1, dtype=torch.int64).numpy() for _ in range(4)), shape=(1, 1, 1, 1))
    with pytest.raises(ValueError, match="must be one float dtype"):
        interval_pool(torch.zeros(1, 1), torch.zeros(1, 1, dtype=torch.float64), iv)


def test_a_broken_compiled_pooling_falls_back_to_torch_with_one_warning(rig_factory, monkeypatch):
    import warnings

    monkeypatch.setattr(lss_intervals.PROBE, "broken", None)
    monkeypatch.setattr(lss_intervals.PROBE, "ready_dtypes", set())

    def broken(*args, **kwargs):
        raise RuntimeError("LLVM ERROR: simulated")

    monkeypatch.setattr(lss_intervals, "interval_pool", broken)
    depth, context = torch.rand(2, 3, DEPTHS.numel(), 3, 5), torch.randn(2, 3, 4, 3, 5)
    cams = _rig(rig_factory)
    with pytest.warns(UserWarning, match=r"interval pooling failed \(RuntimeError: LLVM ERROR: simulated\)"):
        got = _pool("intervals", monkeypatch, depth, context, cams, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once only
        again = _pool("intervals", monkeypatch, depth, context, cams, 1)
    want = _pool("torch", monkeypatch, depth, context, cams, 1)
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(again, want)


def test_the_first_pool_under_no_grad_still_gets_the_compiled_path(monkeypatch):
    monkeypatch.setattr(lss_intervals.PROBE, "broken", None)
    monkeypatch.setattr(lss_intervals.PROBE, "ready_dtypes", set())
    with torch.no_grad():
        assert lss_intervals.intervals_available(torch.float32)
    assert lss_intervals.PROBE.broken is None
