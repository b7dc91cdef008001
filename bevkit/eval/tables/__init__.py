"""Paper-style comparison tables from result dicts: terminal, markdown, CSV and LaTeX.

Results first, tables second: a :class:`Table` is built only from result dicts (see
:mod:`bevkit.eval.results`) and the packaged reported numbers, then rendered by pure functions
that return strings. Nothing here trains, evaluates or prints.

- :mod:`.model`: the table model, cells of several seeds (mean ± sample std), the protocol guard
  (:class:`ProtocolMismatchError` unless mixed protocols are allowed, then footnoted), one
  threshold rule and one budget per table (:class:`MixedSettingsError`) and the best marks
  (:data:`BEST_RULE`, :func:`best_marks`);
- :mod:`.layouts`: the Splat2BEV paper's layouts, the separate "reported" block and the notes;
- :mod:`.multiclass`: its second table, per-class IoU and their mean in PON's setting;
- :mod:`.render`: the renderers, through :class:`pandas.DataFrame` (``to_markdown``, ``to_csv``,
  ``Styler.to_latex``).
"""

from .layouts import (
    ABLATION_VARIANTS,
    AblationRow,
    build_ablation_tables,
    build_paper_tables,
    build_task_table,
)
from .model import (
    BEST_RULE,
    Cell,
    Column,
    MixedSettingsError,
    ProtocolMismatchError,
    Row,
    RowSource,
    Table,
    best_marks,
    size_label,
)
from .multiclass import PON_TABLE_NAME, build_pon_table, pon_mean_iou
from .render import render_all, render_csv, render_latex, render_markdown, render_terminal, table_frame

__all__ = [
    "ABLATION_VARIANTS",
    "BEST_RULE",
    "AblationRow",
    "Cell",
    "Column",
    "PON_TABLE_NAME",
    "MixedSettingsError",
    "ProtocolMismatchError",
    "Row",
    "RowSource",
    "Table",
    "build_ablation_tables",
    "build_paper_tables",
    "best_marks",
    "build_task_table",
    "build_pon_table",
    "pon_mean_iou",
    "render_all",
    "render_csv",
    "render_latex",
    "render_markdown",
    "render_terminal",
    "size_label",
    "table_frame",
]
