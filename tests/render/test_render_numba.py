"""The compiled numba blending: equal to torch's, gsplat's gradient rules, backend choice, fallback."""

import os
import subprocess
import sys
import warnings

import pytest
import torch

import bevkit.render.numba_backend as numba_backend
from bevkit.render import rasterize_sorted, select_backend
from bevkit.render.api import _torch_blend
from bevkit.render.numba_runtime import _choose_threading_layer
from bevkit.render.order_numba import front_to_back
from bevkit.render.rasterize_numba import TILE, numba_blend, numba_blend_visible

DT = torch.float64


def _scene_2d(M, seed, size, opacity=(0.3, 0.95), spread=6.0):
    """``M`` random 2D Gaussians (means, conics, opacities, 3 features) over a ``size`` x ``size`` image."""
    g = torch.Generator().manual_seed(seed)
    means2d = torch.rand(M, 2, generator=g, dtype=DT) * size
    A = torch.randn(M, 2, 2, generator=g, dtype=DT)
    inv = torch.linalg.inv(A @ A.transpose(1, 2) + spread * torch.eye(2, dtype=DT))
    conics = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], 1)
    lo, hi = opacity
    opac = lo + (hi - lo) * torch.rand(M, generator=g, dtype=DT)
    return means2d, conics, opac, torch.randn(M, 3, generator=g, dtype=DT)


@pytest.mark.parametrize("M,opacity", [(60, (0.3, 0.95)), (300, (0.7, 0.99))])
def test_blending_equals_the_torch_blending_across_tiles(M, opacity):
    """Footprints straddle the 16 x 16 tiles of a 40 x 37 image; the opaque scene stops early."""
    means2d, conics, opac, feats = _scene_2d(M, seed=M, size=38, opacity=opacity)
    ins = [t.clone().requires_grad_() for t in (means2d, conics, opac, feats)]
    ref = [t.clone().requires_grad_() for t in (means2d, conics, opac, feats)]
    got = numba_blend(*ins, 37, 40, splits=(2, 1))
    want = rasterize_sorted(*ref, 37, 40, splits=(2, 1))
    weights = torch.randn(37, 40, 3, generator=torch.Generator().manual_seed(1), dtype=DT)
    (torch.cat(got, -1) * weights).sum().backward()
    (torch.cat(want, -1) * weights).sum().backward()
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape and a.is_contiguous()
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)
    for name, a, b in zip(("means2d", "conics", "opacities", "features"), ins, ref, strict=True):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-10, msg=name)
    assert 37 > TILE and 40 > 2 * TILE  # several tiles in both directions


def test_features_read_through_rows_equal_a_sorted_copy_and_their_gradient_lands_in_place():
    means2d, conics, opac, feats = _scene_2d(40, seed=7, size=20)
    table = torch.randn(55, 3, generator=torch.Generator().manual_seed(3), dtype=DT)
    rows = torch.randperm(55, generator=torch.Generator().manual_seed(4))[:40]
    table_a, table_b = table.clone().requires_grad_(), table.clone().requires_grad_()
    got = numba_blend(means2d, conics, opac, table_a, 20, 20, rows=rows)
    want = numba_blend(means2d, conics, opac, table_b[rows], 20, 20)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    weights = torch.randn(20, 20, 3, generator=torch.Generator().manual_seed(5), dtype=DT)
    (got * weights).sum().backward()
    (want * weights).sum().backward()
    torch.testing.assert_close(table_a.grad, table_b.grad, rtol=0, atol=1e-12)
    unused = torch.ones(55, dtype=torch.bool)
    unused[rows] = False
    assert table_a.grad[unused].abs().max() == 0 and table_a.grad[rows].abs().sum() > 0
    with pytest.raises(ValueError, match="rows must be"):
        numba_blend(means2d, conics, opac, table, 20, 20, rows=rows + 55)
    with pytest.raises(ValueError, match="pass rows"):
        numba_blend(means2d, conics, opac, table, 20, 20)


@pytest.mark.parametrize("spread", [1.0, 60.0])
def test_the_renderers_blend_equals_the_torch_blend_with_depth_and_alpha_kept_apart(spread):
    """The renderer's blend, against the torch blend: the visible Gaussians sorted front to back by
    their depths (ties among them), every input read in place through that order, depth
    ``sum w z`` and alpha ``1 - T`` as their own images, where the torch blend stacks them as two
    more channels. ``spread`` 60 gives footprints wider than a tile, so the exponential is
    stepped along whole 16-pixel tile rows."""
    means2d, conics, opac, _ = _scene_2d(90, seed=11, size=40, opacity=(0.2, 0.9), spread=spread)
    g = torch.Generator().manual_seed(12)
    feats = torch.randn(90, 5, generator=g, dtype=DT)
    depths = torch.randint(1, 30, (90,), generator=g).to(DT)  # ties: torch's stable order must hold
    visible = torch.rand(90, generator=g) < 0.8
    ins = [t.clone().requires_grad_() for t in (means2d, conics, opac, feats, depths)]
    ref = [t.clone().requires_grad_() for t in (means2d, conics, opac, feats, depths)]
    got = numba_blend_visible(*ins, visible, 37, 40)
    want = _torch_blend(*ref, visible, 37, 40, pair_budget=2**22)
    loss_weights = [torch.randn(x.shape, generator=g, dtype=DT) for x in want]
    for out in (got, want):
        sum((x * w).sum() for x, w in zip(out, loss_weights, strict=True)).backward()
    for name, a, b in zip(("features", "depth", "alpha"), got, want, strict=True):
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10, msg=name)
    assert got[2].max() > 0.5 and got[1].max() > 1.0  # the scene covers pixels, at depth
    names = ("means2d", "conics", "opacities", "features", "depths")
    for name, a, b in zip(names, ins, ref, strict=True):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-10, msg=name)
        assert a.grad[~visible].abs().max() == 0, f"{name}: a hidden Gaussian got a gradient"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_front_to_back_is_torchs_stable_sort_of_the_visible_depths(dtype):
    g = torch.Generator().manual_seed(3)
    depths = torch.cat([
        torch.rand(5000, generator=g) * 60.0,  # spread over many exponents
        torch.randint(1, 8, (3000,), generator=g).float(),  # many ties
        torch.tensor([1e-3, 1e9, 2.0**-20, 7.0]),
    ]).to(dtype)  # fmt: skip
    depths = depths[torch.randperm(depths.shape[0], generator=g)]
    visible = torch.rand(depths.shape[0], generator=g) < 0.7
    shown = torch.nonzero(visible).squeeze(1)
    want = shown[torch.sort(depths[shown], stable=True)[1]]
    assert torch.equal(front_to_back(depths, visible), want)
    signed = depths - 30.0  # negative keys order below positive ones, as floats do
    assert torch.equal(front_to_back(signed, visible), shown[torch.sort(signed[shown], stable=True)[1]])
    assert front_to_back(depths, torch.zeros_like(visible)).shape == (0,)


def test_float32_stepping_keeps_float32_precision_over_whole_tile_rows():
    """Footprints wider than a tile, in float32: the exponential stepped along 16-pixel rows stays
    at float32 rounding of the float64 render (6e-7 here); stepping with exp(-a) computed in float32
    drifted to 3.7e-6."""
    means2d, conics, opac, feats = _scene_2d(120, seed=5, size=48, opacity=(0.2, 0.9), spread=60.0)
    want = rasterize_sorted(means2d, conics, opac, feats, 48, 48)
    got = numba_blend(means2d.float(), conics.float(), opac.float(), feats.float(), 48, 48)
    assert want.abs().max() > 1.0
    torch.testing.assert_close(got.double(), want, rtol=0, atol=1.5e-6)


def test_long_tile_lists_stop_late_or_never():
    """Faint Gaussians piled on a 16 x 16 image: each tile lists hundreds; the dense middle stops
    after hundreds of them, the corners never stop."""
    g = torch.Generator().manual_seed(5)
    M = 768
    means2d = 8.0 + 2.5 * torch.randn(M, 2, generator=g, dtype=DT)
    conics = torch.tensor([0.08, 0.01, 0.06], dtype=DT).repeat(M, 1)
    opac = 0.03 + 0.05 * torch.rand(M, generator=g, dtype=DT)
    feats = torch.randn(M, 4, generator=g, dtype=DT)
    ins = [t.clone().requires_grad_() for t in (means2d, conics, opac, feats)]
    ref = [t.clone().requires_grad_() for t in (means2d, conics, opac, feats)]
    got, want = numba_blend(*ins, 16, 16), rasterize_sorted(*ref, 16, 16)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-10)
    weights = torch.randn(16, 16, 4, generator=torch.Generator().manual_seed(2), dtype=DT)
    (got * weights).sum().backward()
    (want * weights).sum().backward()
    for name, a, b in zip(("means2d", "conics", "opacities", "features"), ins, ref, strict=True):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-10, msg=name)
    # Each pixel's transmittance by hand: which pixels stop, and where in the list.
    py, px = torch.meshgrid(torch.arange(16, dtype=DT) + 0.5, torch.arange(16, dtype=DT) + 0.5, indexing="ij")
    dx, dy = means2d[:, 0, None, None] - px, means2d[:, 1, None, None] - py
    a, b, c = (conics[:, k, None, None] for k in range(3))
    alpha = opac[:, None, None] * torch.exp(-(0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy))
    log_t = torch.cumsum(torch.log1p(-torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))), 0)
    stopped = log_t[-1] < torch.log(torch.tensor(1e-4, dtype=DT))
    first_stop = torch.argmax((log_t < torch.log(torch.tensor(1e-4, dtype=DT))).to(torch.int8), 0)
    assert stopped.any() and not stopped.all()
    assert (first_stop[stopped] >= 256).any(), "some pixel must stop after its list's first 256 entries"


def test_kernels_run_on_numbas_workqueue_layer_unless_the_user_names_one(monkeypatch):
    """numba's omp layer is a second OpenMP pool beside torch's; workqueue is chosen (fresh process)."""
    code = (
        "import torch, numba\n"
        "from bevkit.render.rasterize_numba import numba_blend\n"
        "numba_blend(torch.zeros(1, 2), torch.ones(1, 3), torch.ones(1) * 0.5, torch.ones(1, 1), 4, 4)\n"
        "print(numba.threading_layer())\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert run.stdout.strip() == "workqueue"
    import numba

    monkeypatch.setenv("NUMBA_THREADING_LAYER", "tbb")
    monkeypatch.setattr(numba.config, "THREADING_LAYER", "tbb")
    _choose_threading_layer(numba)
    assert numba.config.THREADING_LAYER == "tbb"  # the user's choice stands


def test_gradcheck_with_early_stop():
    means2d, conics, opac, feats = _scene_2d(14, seed=2, size=12, opacity=(0.75, 0.95))
    means2d = means2d * 0.25 + 4.5  # piled up in the middle
    # Without the stop, T would be the product of (1 - alpha) over every Gaussian (by hand).
    py, px = torch.meshgrid(torch.arange(12, dtype=DT) + 0.5, torch.arange(12, dtype=DT) + 0.5, indexing="ij")
    dx, dy = means2d[:, 0, None, None] - px, means2d[:, 1, None, None] - py
    a, b, c = (conics[:, k, None, None] for k in range(3))
    alpha = torch.clamp(
        opac[:, None, None] * torch.exp(-(0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy)), max=0.999
    )
    full_t = torch.prod(torch.where(alpha >= 1 / 255, 1 - alpha, torch.ones_like(alpha)), dim=0)
    assert (full_t < 1e-4).sum() > 10, "the early stop must fire in this scene"
    inputs = [t.clone().requires_grad_() for t in (means2d, conics, opac, feats)]
    assert torch.autograd.gradcheck(
        lambda m, c, o, f: numba_blend(m, c, o, f, 12, 12), inputs, eps=1e-6, atol=1e-6, rtol=1e-4
    )


def test_clamped_alpha_passes_no_gradient_to_opacity_and_empty_input_renders_zero():
    conics = torch.tensor([[1e-6, 0.0, 1e-6]], dtype=DT)  # flat: every pixel has sigma ~ 0
    opac = torch.tensor([1.0], dtype=DT, requires_grad=True)
    out = numba_blend(torch.tensor([[4.5, 4.5]], dtype=DT), conics, opac, torch.ones(1, 1, dtype=DT), 9, 9)
    assert torch.allclose(out, torch.full_like(out, 0.999))
    out.sum().backward()
    assert opac.grad.abs().max() == 0
    empty = [torch.zeros(0, n, dtype=torch.float32) for n in (2, 3)]
    out = numba_blend(*empty, torch.zeros(0), torch.zeros(0, 4), 5, 7)
    assert out.shape == (5, 7, 4) and out.abs().max() == 0


def test_auto_picks_numba_on_cpu_and_names_what_is_wrong():
    assert select_backend("auto", torch.device("cpu"), torch.float32) == "numba"
    assert select_backend("auto", torch.device("cpu"), torch.float64) == "numba"
    assert select_backend("numba", torch.device("cpu"), torch.float32) == "numba"
    assert select_backend("auto", torch.device("cpu"), torch.float16) == "torch"
    with pytest.raises(ValueError, match="runs on CPU float32 or float64 tensors"):
        select_backend("numba", torch.device("cuda"), torch.float32)


def test_a_broken_numba_falls_back_to_torch_with_one_warning(monkeypatch):
    monkeypatch.setattr(numba_backend.PROBE, "broken", None)
    monkeypatch.setattr(numba_backend.PROBE, "ready_dtypes", set())

    def broken(*args, **kwargs):
        raise RuntimeError("LLVM ERROR: simulated\nsecond line")

    # The probe runs the renderer's whole path: a failure in its depth order is caught too.
    monkeypatch.setattr("bevkit.render.order_numba.front_to_back", broken)
    with pytest.warns(UserWarning, match=r"numba backend failed \(RuntimeError: LLVM ERROR: simulated\)"):
        assert select_backend("auto", torch.device("cpu"), torch.float32) == "torch"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the second call is silent
        assert select_backend("auto", torch.device("cpu"), torch.float64) == "torch"
    with pytest.raises(ValueError, match="backend='numba' failed in this process"):
        select_backend("numba", torch.device("cpu"), torch.float32)


def test_a_missing_numba_falls_back_with_one_warning_and_by_name_is_one_line(monkeypatch):
    monkeypatch.setattr(numba_backend.PROBE, "broken", None)
    real = numba_backend.importlib.util.find_spec
    monkeypatch.setattr(
        numba_backend.importlib.util, "find_spec", lambda n, *a: None if n == "numba" else real(n, *a)
    )
    with pytest.raises(ValueError, match=r"needs the numba package: pip install numba"):
        select_backend("numba", torch.device("cpu"), torch.float32)
    with pytest.warns(UserWarning, match="numba is not installed"):
        assert select_backend("auto", torch.device("cpu"), torch.float32) == "torch"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert select_backend("auto", torch.device("cpu"), torch.float32) == "torch"


def test_the_first_render_under_no_grad_still_gets_numba(monkeypatch):
    """Evaluation renders under no_grad first: the one-time check must not mark numba broken."""
    monkeypatch.setattr(numba_backend.PROBE, "broken", None)
    monkeypatch.setattr(numba_backend.PROBE, "ready_dtypes", set())
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("error")
        assert select_backend("auto", torch.device("cpu"), torch.float32) == "numba"
