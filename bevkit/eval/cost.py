"""What a model costs: parameters, batch-1 latency, peak memory, and the machine it was measured on.

One place for these measurements: ``bevkit eval`` records them in every result, ``bevkit
compare`` shows them in its cost columns and the benchmarks time with the same functions.
"""

from __future__ import annotations

import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from time import monotonic

import torch

from bevkit.config import build_model_from_dict
from bevkit.data.batch import Batch
from bevkit.geometry import Cameras

from .checkpoint import EvalError

__all__ = [
    "REFERENCE_BENCHMARK",
    "REFERENCE_REUSE_S",
    "SPEED_DRIFT",
    "count_parameters",
    "device_name",
    "machine_info",
    "measure_latency",
    "measure_peak_memory",
    "reference_matmul",
    "reference_text",
]

_PROBE_TIMEOUT_S = 900


def count_parameters(model: torch.nn.Module) -> tuple[int, dict[str, int]]:
    """Total parameter count and the count per child (``backbone``, ``view_transform``, ...)."""
    parts = {name: sum(p.numel() for p in child.parameters()) for name, child in model.named_children()}
    return sum(p.numel() for p in model.parameters()), parts


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(device=None) -> dict:
    """The machine a result was measured on: OS, Python, CPU, core count, torch, threads, GPU."""
    gpu = None
    if device is not None and str(device).startswith("cuda") and torch.cuda.is_available():
        gpu = torch.cuda.get_device_name(torch.device(device))
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "gpu": gpu,
        "cuda": torch.version.cuda if gpu else None,
    }


REFERENCE_BENCHMARK = "2048^3 fp32 matmul"
#: Two speeds of one machine more than this factor apart (by their reference benchmark) do not
#: compare: a kept time-budget warm-up is then said to be stale, a table's latencies not comparable.
SPEED_DRIFT = 1.5
#: Seconds for which :func:`reference_matmul` returns its last measurement instead of a new one.
REFERENCE_REUSE_S = 60.0
# (device, size, repeats, threads) -> (monotonic time, record) of the last measurement.
_RECENT: dict[tuple, tuple[float, dict]] = {}


def reference_matmul(
    device=None, *, size: int = 2048, repeats: int = 5, max_age_s: float | None = None
) -> dict:
    """The machine's reference benchmark: the best of ``repeats`` ``size``-cubed fp32 matmuls.

    The same VM type runs 2048^3 matmuls at 100 to 300 GFLOP/s from one day to the next, and a
    latency or a training time means little without it: bevkit records it beside every such
    figure (each result's ``machine.reference``, a time budget's warm-up) so a reader compares
    speeds only at similar references. About ``(repeats + 1) x`` 75 ms on a 2-core AMD EPYC at
    2 threads. A measurement of this process at most ``max_age_s`` old (default
    :data:`REFERENCE_REUSE_S`) is returned again, with its age: a machine's speed does not change
    within a minute, and an evaluation right after a training, or a test suite's hundred small
    evaluations, need not time it again. Returns ``{"benchmark", "best_ms", "median_ms",
    "gflops", "threads", "device", "age_s"}``.
    """
    device = torch.device(device or "cpu")
    key = (str(device), size, repeats, torch.get_num_threads())
    max_age_s = REFERENCE_REUSE_S if max_age_s is None else max_age_s
    if key in _RECENT and monotonic() - _RECENT[key][0] <= max_age_s:
        measured_at, record = _RECENT[key]
        return {**record, "age_s": round(monotonic() - measured_at, 1)}
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    times = []
    with torch.inference_mode():
        for _ in range(repeats + 1):
            _sync(device)
            t0 = time.perf_counter()
            a @ b
            _sync(device)
            times.append((time.perf_counter() - t0) * 1000.0)
    times = times[1:]  # the first is a warm-up (allocation, kernel selection)
    best = min(times)
    record = {
        "benchmark": REFERENCE_BENCHMARK if size == 2048 else f"{size}^3 fp32 matmul",
        "best_ms": round(best, 3),
        "median_ms": round(statistics.median(times), 3),
        "gflops": round(2.0 * size**3 / (best / 1000.0) / 1e9, 1),
        "threads": torch.get_num_threads(),
        "device": device_name(device),
        "age_s": 0.0,
    }
    _RECENT[key] = (monotonic(), record)
    return dict(record)


def reference_text(reference: dict | None) -> str:
    """``"2048^3 fp32 matmul 73.5 ms (234 GFLOP/s)"``, or ``"not recorded"``."""
    if not reference:
        return "not recorded"
    gflops = reference["gflops"]
    rate = f"{gflops:.0f}" if gflops >= 10 else f"{gflops:.2g}"
    return f"{reference['benchmark']} {reference['best_ms']:.1f} ms ({rate} GFLOP/s)"


def device_name(device: torch.device) -> str:
    """``"cpu (<processor>, 2 threads)"`` or ``"cuda:0 (NVIDIA H100 80GB HBM3)"``."""
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return f"cuda:{index} ({torch.cuda.get_device_name(index)})"
    return f"cpu ({_cpu_name()}, {torch.get_num_threads()} threads)"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure_latency(model: torch.nn.Module, batch: Batch, *, warmup: int = 3, runs: int = 10) -> dict:
    """Median wall time of ``runs`` forward passes after ``warmup`` untimed ones (``model.eval()``,
    ``torch.inference_mode()``, CUDA synchronised around each pass). ``batch`` should be batch 1."""
    if runs < 1 or warmup < 0:
        raise EvalError(f"latency needs runs >= 1 and warmup >= 0, got runs={runs}, warmup={warmup}")
    device = batch.images.device
    model.eval()
    times = []
    with torch.inference_mode():
        for _ in range(warmup):
            model(batch)
        _sync(device)
        for _ in range(runs):
            t0 = time.perf_counter()
            model(batch)
            _sync(device)
            times.append((time.perf_counter() - t0) * 1000.0)
    return {
        "median_ms": statistics.median(times),
        "mean_ms": statistics.fmean(times),
        "min_ms": min(times),
        "max_ms": max(times),
        "times_ms": [round(t, 4) for t in times],
        "warmup": warmup,
        "runs": runs,
        "batch_size": batch.batch_size,
        "cameras": int(batch.images.shape[1]),
        "input_size": list(batch.images.shape[-2:]),
        "threads": torch.get_num_threads(),
        "dtype": "float32",
        "mode": "model.eval() + torch.inference_mode(); backbone, view transform, BEV encoder and heads; "
        "no data loading",
    }


def measure_peak_memory(
    model_config: dict,
    state_dict_path: str | Path | None,
    batch: Batch,
    device: torch.device,
    model: torch.nn.Module | None = None,
) -> dict:
    """Peak memory of one batch-1 forward pass, in MB (2**20 bytes).

    - CUDA: ``torch.cuda.max_memory_allocated`` over one forward pass, after
      ``reset_peak_memory_stats``, in this process: weights + input + activations.
    - CPU: in a fresh Python process (so nothing else this process allocated counts): the
      resident set size after importing torch and bevkit is the baseline; the model is built,
      its weights loaded and the input made; the peak-RSS counter is reset
      (``/proc/self/clear_refs``); one forward pass runs; the result is peak RSS (``VmHWM``)
      minus the baseline: weights + input + activations + allocator slack. Linux only.

    Returns ``{"peak_memory_mb", "method", "what", ...}`` or, when it cannot be measured,
    ``{"peak_memory_mb": None, "error": ...}``.
    """
    if device.type == "cuda":
        if model is None:
            raise ValueError("measure_peak_memory on CUDA needs the loaded model")
        return _cuda_peak_memory(model, batch, device)
    with tempfile.TemporaryDirectory(prefix="bevkit-mem-") as tmp:
        out = _run_memory_probe(Path(tmp), model_config, state_dict_path, batch)
    if out.get("peak_memory_mb") is None:
        return out
    return {
        **out,
        "method": "peak RSS (VmHWM) of a fresh process during one forward pass minus its RSS "
        "before the model was built",
        "what": "weights + input + activations + allocator slack of one batch-1 forward pass on CPU",
    }


def _cuda_peak_memory(model: torch.nn.Module, batch: Batch, device: torch.device) -> dict:
    model.eval()
    torch.cuda.synchronize(device)
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats(device)
    before = torch.cuda.memory_allocated(device)
    with torch.inference_mode():
        model(batch)
    torch.cuda.synchronize(device)
    peak = torch.cuda.max_memory_allocated(device)
    return {
        "peak_memory_mb": peak / 2**20,
        "resident_before_mb": before / 2**20,
        "method": "torch.cuda.max_memory_allocated",
        "what": "weights + input + activations of one "
        "batch-1 forward pass (tensors allocated by PyTorch on the GPU)",
    }


def _run_memory_probe(tmp: Path, model_config: dict, state_dict_path, batch: Batch) -> dict:
    """Run :func:`_memory_probe` in a fresh interpreter; its JSON line, or ``peak_memory_mb: None``."""
    inputs = tmp / "inputs.pt"
    torch.save(
        {
            "images": batch.images.cpu(),
            "intrinsics": batch.cameras.intrinsics.cpu(),
            "cam_to_ego": batch.cameras.cam_to_ego.cpu(),
            "ego_pose": batch.ego_pose.cpu(),
            # Only a diagnostic that reads depth at inference gets it (bevkit.eval.evaluate).
            "depth": None if batch.depth is None else batch.depth.cpu(),
            "depth_valid": None if batch.depth_valid is None else batch.depth_valid.cpu(),
        },
        inputs,
    )
    spec = tmp / "spec.json"
    weights = str(state_dict_path) if state_dict_path else None
    threads = torch.get_num_threads()
    spec.write_text(
        json.dumps({"config": model_config, "weights": weights, "inputs": str(inputs), "threads": threads})
    )
    code = "import sys; from bevkit.eval.cost import _memory_probe; _memory_probe(sys.argv[1])"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    try:
        proc = subprocess.run(
            [sys.executable, "-c", code, str(spec)],
            capture_output=True,
            text=True,
            timeout=_PROBE_TIMEOUT_S,
            env=env,
        )
    except subprocess.TimeoutExpired:
        return {"peak_memory_mb": None, "error": f"the memory probe ran over {_PROBE_TIMEOUT_S} s"}
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return {"peak_memory_mb": None, "error": f"memory probe failed: {tail[:300]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _read_status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise OSError(f"/proc/self/status has no {field}")


def _memory_probe(spec_path: str) -> None:
    """Child side of :func:`measure_peak_memory` on CPU: prints one JSON line (its only output)."""
    spec = json.loads(Path(spec_path).read_text())
    torch.set_num_threads(int(spec["threads"]))
    import bevkit.transforms.bev_model  # noqa: F401 - code is imported before the baseline, like torch
    from bevkit.render.numba_runtime import ready_all
    from bevkit.transforms.registry import get_transform_class

    get_transform_class(spec["config"]["transform_name"])  # its module too: code is not the model's memory
    # Its compiled kernels too (numba loads them on first use): once per process, not per forward.
    # Before 2026-12-24 they loaded inside the measured pass and, the first call being under
    # inference mode, failed to the torch paths (KernelProbe).
    ready_all(torch.float32)

    gc.collect()
    baseline_kb = _read_status_kb("VmRSS")
    model = build_model_from_dict(spec["config"])
    if spec["weights"]:
        state = torch.load(spec["weights"], map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"] if "model" in state else state)
        del state
    model.eval()
    x = torch.load(spec["inputs"], weights_only=True)
    image_hw = tuple(x["images"].shape[-2:])
    cams = Cameras(intrinsics=x["intrinsics"], cam_to_ego=x["cam_to_ego"], image_hw=image_hw)
    batch = Batch(
        images=x["images"],
        cameras=cams,
        ego_pose=x["ego_pose"],
        targets={},
        depth=x.get("depth"),
        depth_valid=x.get("depth_valid"),
        sample_tokens=["probe"],
    )
    gc.collect()
    before_kb = _read_status_kb("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak-RSS counter to the current RSS
    with torch.inference_mode():
        model(batch)
    peak_kb = _read_status_kb("VmHWM")
    summary = {
        "peak_memory_mb": (peak_kb - baseline_kb) / 1024.0,
        "resident_before_mb": (before_kb - baseline_kb) / 1024.0,
        "baseline_rss_mb": baseline_kb / 1024.0,
    }
    sys.stdout.write(json.dumps(summary) + "\n")  # the parent reads this line; it is the probe's protocol
