"""Simple-BEV's compiled operator builder equals the torch builder; a broken one falls back."""

from __future__ import annotations

import pytest
import torch

from bevkit.geometry import BEVGrid
from bevkit.transforms import simplebev, simplebev_numba
from bevkit.transforms.rig_cache import RigCache
from bevkit.transforms.simplebev import bilinear_lift_matrix, compiled_lift_matrix, lift_voxels, voxel_centers

GRID = BEVGrid(x_bounds=(-12.0, 12.0), y_bounds=(-10.0, 14.0), resolution=1.0, z_bounds=(-2.0, 3.0))


def _dense(matrix: torch.Tensor) -> torch.Tensor:
    return matrix.to_dense()


@pytest.mark.parametrize(
    "per_item,margin", [(False, 0.0), (True, 0.5)], ids=["shared-voxels", "per-item-pillars"]
)
def test_compiled_operator_equals_the_torch_one(rig_factory, per_item, margin):
    """Same rows, columns, weights, camera counts and transpose, on a jittered rig in float64."""
    cams = rig_factory(batch=2, image_hw=(96, 160), jitter=0.5, seed=1).scaled(8).to(dtype=torch.float64)
    points = voxel_centers(GRID, 4, GRID.z_bounds, dtype=torch.float64).view(-1, 3)
    if per_item:  # PointBeV's form: each batch item its own points
        g = torch.Generator().manual_seed(3)
        points = torch.stack([points[torch.randperm(len(points), generator=g)[:300]] for _ in range(2)])
    want = bilinear_lift_matrix(cams, (12, 20), points, 0.1, margin)
    got = compiled_lift_matrix(cams, (12, 20), points, 0.1, margin)
    assert torch.equal(got.camera_count, want.camera_count) and int(want.camera_count.max()) >= 2
    for a, b in ((got.matrix, want.matrix), (got.matrix_t, want.transposed())):
        assert a.shape == b.shape
        assert torch.equal(a.crow_indices().long(), b.crow_indices())
        assert torch.equal(a.col_indices().long(), b.col_indices())  # same entries in the same order
        torch.testing.assert_close(a.values(), b.values(), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(_dense(got.matrix_t), _dense(got.matrix).T)


def test_float32_operator_agrees_to_rounding_on_the_nuscenes_rig(rig_factory):
    """float32: the torch builder projects in float32 (pixel coordinates carry ~1e-5 of rounding),
    the compiled one in float64, and a sample on a pixel boundary may take the other corner pair
    with the same weights: the operators agree to float32 projection rounding."""
    cams = rig_factory(batch=1, image_hw=(224, 480)).scaled(8)
    points = voxel_centers(BEVGrid(), 8, BEVGrid().z_bounds).view(-1, 3)
    want = bilinear_lift_matrix(cams, (28, 60), points, 0.1)
    got = compiled_lift_matrix(cams, (28, 60), points, 0.1)
    assert torch.equal(got.camera_count, want.camera_count)
    features = torch.randn(6 * 28 * 60, 3, dtype=torch.float64)
    torch.testing.assert_close(
        got.matrix.to(torch.float64) @ features, want.matrix.to(torch.float64) @ features, rtol=0, atol=1e-4
    )


def test_a_broken_builder_falls_back_to_torch_with_one_warning(rig_factory, monkeypatch):
    monkeypatch.setattr(simplebev, "LIFT_CACHE", RigCache(size=2))
    monkeypatch.setattr(simplebev_numba.PROBE, "broken", None)
    monkeypatch.setattr(simplebev_numba.PROBE, "ready_dtypes", set())

    def broken(*args, **kwargs):
        raise RuntimeError("LLVM exploded")

    monkeypatch.setattr(simplebev_numba, "lift_operator_numba", broken)
    cams = rig_factory(batch=1, image_hw=(96, 160), jitter=0.5, seed=1).scaled(8).to(dtype=torch.float64)
    features = torch.randn(1, 6, 5, 12, 20, dtype=torch.float64)
    with pytest.warns(UserWarning, match="compiled operator builder failed") as caught:
        fallback, _ = lift_voxels(features, cams, GRID, 4)
        lift_voxels(features, cams.to(dtype=torch.float64), BEVGrid(resolution=2.0), 4)  # no second warning
    assert len([w for w in caught if "builder failed" in str(w.message)]) == 1
    monkeypatch.setattr(simplebev_numba.PROBE, "broken", None)
    monkeypatch.undo()
    monkeypatch.setattr(simplebev, "LIFT_CACHE", RigCache(size=2))
    compiled, _ = lift_voxels(features, cams, GRID, 4)
    torch.testing.assert_close(compiled, fallback, rtol=1e-12, atol=1e-12)
