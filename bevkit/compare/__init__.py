"""``bevkit compare``: the grid of runs, reusing or producing results, then the paper's tables.

One layer above ``train`` and ``eval``: it builds data and configs with :mod:`bevkit.config`,
trains a missing run with :mod:`bevkit.train`, evaluates with :mod:`bevkit.eval.evaluate` and
renders with :mod:`bevkit.eval.tables` and :mod:`bevkit.eval.plots`. :mod:`.budget` sets the runs'
lengths (equal steps, or equal time timed on this machine). It parses no arguments and
prints nothing: notices go to the ``bevkit`` logger (or a ``log`` callable), progress to stderr.
"""

from .budget import Budget, parse_budget
from .grid import (
    ABLATIONS,
    DEFAULT_TRANSFORMS,
    PAPER_SIZES,
    AblationVariant,
    CompareError,
    RunSpec,
    ablation_grid,
    build_grid,
    check_distinct_rows,
    check_grid_tasks,
    parse_names,
    parse_sizes,
    row_label,
)
from .runner import CompareResult, GridRun, render_outputs, run_compare, run_grid

__all__ = [
    "ABLATIONS",
    "DEFAULT_TRANSFORMS",
    "PAPER_SIZES",
    "AblationVariant",
    "Budget",
    "CompareError",
    "CompareResult",
    "GridRun",
    "RunSpec",
    "ablation_grid",
    "build_grid",
    "check_distinct_rows",
    "check_grid_tasks",
    "parse_budget",
    "parse_names",
    "parse_sizes",
    "render_outputs",
    "row_label",
    "run_compare",
    "run_grid",
]
