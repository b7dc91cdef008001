"""The optional kernels' probe works whatever grad mode its first call comes in."""

import pytest
import torch

from bevkit.render.numba_runtime import PROBES, KernelProbe

pytest.importorskip("numba")


def _probe_functions():
    from bevkit.render import numba_backend
    from bevkit.transforms import lss_intervals, simplebev_numba

    return {
        "render": numba_backend._probe_kernels,
        "lss pooling": lss_intervals._probe_pooling,
        "simplebev operator": simplebev_numba._probe_builder,
    }


@pytest.mark.parametrize("name", ["render", "lss pooling", "simplebev operator"])
def test_a_probe_first_called_under_inference_mode_still_finds_its_kernel(name):
    # `bevkit eval` and the memory probe's fresh process call the model first under
    # torch.inference_mode(), where the probe's backward once failed and sent the whole process to
    # the torch paths with a warning.
    probe = KernelProbe(name, "the torch path", _probe_functions()[name])
    try:
        with torch.inference_mode():
            assert probe.ready(torch.float32), probe.broken
        assert probe.broken is None and torch.float32 in probe.ready_dtypes
    finally:
        PROBES.remove(probe)


def test_a_failing_kernel_still_falls_back_with_one_warning():
    def broken(dtype):
        raise RuntimeError("no kernel here\nsecond line")

    probe = KernelProbe("bevkit: a test kernel", "torch's", broken)
    try:
        with pytest.warns(
            UserWarning,
            match=r"^bevkit: a test kernel failed \(RuntimeError: no kernel here\); using torch's$",
        ):
            assert not probe.ready(torch.float32)
        assert not probe.ready(torch.float64)  # broken for the process: no second warning
    finally:
        PROBES.remove(probe)
