"""``bevkit compare --setting pon``: what it refuses before anything trains (one line each)."""

from __future__ import annotations

import pytest

from bevkit.compare import run_compare
from bevkit.compare.grid import CompareError, check_grid_tasks


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"ablation": "splat2bev"}, "--ablation runs in the surround setting"),
        ({"tasks": "vehicle"}, "drop --tasks vehicle"),
        ({"overrides": ["setting=pon"]}, "give --setting instead"),
        ({"setting": "mono"}, "unknown setting 'mono'"),
    ],
)
def test_compare_in_pons_setting_refuses_what_it_cannot_run(tmp_path, kwargs, message):
    kwargs = {"setting": "pon", **kwargs}
    with pytest.raises(CompareError, match=message):
        run_compare(
            transforms="lss", results_dir=tmp_path, runs_dir=tmp_path / "runs", progress=False, **kwargs
        )


def test_pons_task_stands_alone_in_a_grid():
    assert check_grid_tasks("pon") == ("pon",)
    with pytest.raises(CompareError, match="cannot be mixed"):
        check_grid_tasks("pon,vehicle")
