"""The numba blend kernels of two or more versions of ``rasterize_numba.py``, on the same inputs.

For kernel work on a noisy machine: every version's forward and backward kernels run on the
same binned inputs of one benchmark scene (captured from one real render), in alternating
calls within one process, and each version's images and gradients are compared with the
first one's. ``--threads 1`` (the default) times process CPU time, which a busy machine distorts
far less than wall time; ``--threads 2`` times wall time.

    .venv/bin/python benchmarks/blend_kernels_ab.py OLD/bevkit/render/rasterize_numba.py \\
        bevkit/render/rasterize_numba.py --scene bev_40k --rounds 7

(``OLD`` a ``git worktree`` of the commit to compare with.) Each version is loaded as a module
of its own, without numba's on-disk cache, so the first call of each compiles its kernels.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))

SCENES = ("bev_40k", "bev_160k", "six_views_32k_each")


def load_version(path: Path, index: int):
    """``path`` as a module of its own, its relative imports resolved in ``bevkit.render``."""
    source = path.read_text().replace("from .", "from bevkit.render.").replace("cache=True", "cache=False")
    name = f"blend_version_{index}"
    spec = importlib.util.spec_from_loader(name, loader=None)
    module = importlib.util.module_from_spec(spec)
    module.__file__ = str(path)
    sys.modules[name] = module
    exec(compile(source, str(path), "exec"), module.__dict__)
    return module


def captured_inputs(scene: str):
    """The binned inputs of the scene's largest blend (one view for the six views)."""
    from test_bench_render import _bev_step, bev_scene, six_views_step

    import bevkit.render.rasterize_numba as rn

    if scene.startswith("six"):
        step = six_views_step("numba")
    else:
        step = _bev_step(bev_scene(int(scene[4:-1]) * 1000), "numba")
    captured = {}
    forward = rn.NumbaBlend.forward

    def capturing(ctx, *args):
        out = forward(ctx, *args)
        if "binned" not in captured or ctx.binned[0].shape[0] > captured["binned"][0].shape[0]:
            captured["binned"] = ctx.binned
        return out

    rn.NumbaBlend.forward = staticmethod(capturing)
    try:
        step()
    finally:
        rn.NumbaBlend.forward = staticmethod(forward)
    return captured["binned"]


def run_kernels(module, binned, grad_images, clock):
    """``(forward s, backward s, images, (g_geo, g_feats, g_depths))`` of one call of each kernel."""
    from bevkit.render.numba_runtime import kernel_call, prefaulted, workers

    packed, table, offsets, ids, t_final, n_walked = binned
    forward, backward = module._compiled()[2:4]
    feats = table[0]
    images = tuple(prefaulted(g.shape, feats.dtype) for g in grad_images)  # each image's gradient
    t_out, walked = prefaulted(t_final.shape, np.float64), prefaulted(t_final.shape, np.int64)
    n = workers()
    grads = (
        prefaulted((n, packed.shape[0], 6), np.float64),
        prefaulted((n, *feats.shape), feats.dtype),
        prefaulted((n, feats.shape[0]), np.float64),
    )
    with kernel_call():
        t0 = clock()
        forward(packed, table, offsets, ids, images, t_out, walked, n)
        t1 = clock()
        backward(packed, table, offsets, ids, t_out, walked, grad_images, *grads)
        t2 = clock()
    return t1 - t0, t2 - t1, images, tuple(g.sum(0) for g in grads)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "versions", nargs="+", type=Path, help="rasterize_numba.py files; the first is the reference"
    )
    parser.add_argument("--scene", default="bev_40k", choices=SCENES)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    clock = time.process_time if args.threads == 1 else time.perf_counter
    binned = captured_inputs(args.scene)
    (H, W), feats = binned[4].shape, binned[1][0]
    rng = np.random.default_rng(0)
    grad_images = tuple(
        rng.standard_normal(shape).astype(feats.dtype) for shape in ((H, W, feats.shape[1]), (H, W), (H, W))
    )
    modules = [load_version(path, i) for i, path in enumerate(args.versions)]
    first = [run_kernels(m, binned, grad_images, clock) for m in modules]  # compiles
    for path, (_, _, images, grads) in zip(args.versions[1:], first[1:], strict=True):
        image_diff = max(float(np.abs(a - b).max()) for a, b in zip(images, first[0][2], strict=True))
        grad_diff = max(float(np.abs(a - b).max()) for a, b in zip(grads, first[0][3], strict=True))
        print(f"{path}: images differ by at most {image_diff:.3g}, gradients by {grad_diff:.3g}")
    times = {i: [] for i in range(len(modules))}
    for _ in range(args.rounds):
        for i, module in enumerate(modules):
            times[i].append(run_kernels(module, binned, grad_images, clock)[:2])
    for i, path in enumerate(args.versions):
        fwd, bwd = (sorted(t[k] * 1e3 for t in times[i]) for k in (0, 1))
        print(
            f"{path}: forward median {statistics.median(fwd):.1f} ms (min {fwd[0]:.1f}), "
            f"backward median {statistics.median(bwd):.1f} ms (min {bwd[0]:.1f})"
        )


if __name__ == "__main__":
    main()
