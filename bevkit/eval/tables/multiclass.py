"""The Splat2BEV paper's second table: multi-class IoU in PON's monocular setting.

One column per class of the paper's table (4 map classes, then 7 object classes, in the paper's
order), then their mean, then the cost columns. A class's IoU is the one the result's threshold
rule reports for that class; the mean is over the 11 classes of each run (then over seeds), and
is left empty where a class has neither ground truth nor predictions, as PON's NaN would be.
Published numbers (``splat2bev_tab_multiclass_nuscenes`` in the reported CSV) form the separate
"reported" block.
"""

from __future__ import annotations

import statistics

from bevkit.data.pon import TABLE_CLASSES

from ..reported import ReportedResult, load_reported, select_reported
from ..results import PON_ENTRY, class_task
from .layouts import _cost_columns, _dataset_label, _finish
from .model import Column, Notes, RowSource, Table, fill_rows, settings_title, size_label, table_settings

__all__ = ["PON_TABLE_NAME", "build_pon_table", "pon_mean_iou"]

PON_TABLE_NAME = "pon"
_REPORTED_SOURCE = "splat2bev_tab_multiclass_nuscenes"
#: The reported CSV's name of a class where it differs from PON's.
_REPORTED_NAME = {"drivable_area": "drivable"}
_SHORT = {
    "drivable_area": "Drivable",
    "walkway": "Walkway",
    "ped_crossing": "Crossing",
    "carpark": "Carpark",
    "car": "Car",
    "truck": "Truck",
    "bus": "Bus",
    "trailer": "Trailer",
    "construction_vehicle": "Constr. veh.",
    "pedestrian": "Pedestrian",
    "motorcycle": "Motorcycle",
}
_MAP = ("drivable_area", "walkway", "ped_crossing", "carpark")


def pon_mean_iou(result: dict, classes=TABLE_CLASSES) -> float | None:
    """The mean IoU at 0.5 of a PON result over ``classes`` (None if any class is undefined)."""
    values = [result["iou"][class_task(c)][PON_ENTRY]["iou@0.5"] for c in classes]
    return None if any(v is None for v in values) else statistics.fmean(values)


def _columns(size) -> list[Column]:
    s = size_label(size)
    cols = []
    for name in TABLE_CLASSES:
        group = "Map classes" if name in _MAP else "Object classes"
        cols.append(
            Column(
                f"{class_task(name)}/{s}",
                _SHORT[name],
                _SHORT[name],
                "iou",
                class_task(name),
                size,
                group=group,
            )
        )
    members = tuple(class_task(c) for c in TABLE_CLASSES)
    cols.append(Column(f"pon/mean/{s}", "Mean", "Mean", "iou", members[0], size, members=members))
    return cols


def _reported(columns: list[Column], reported: list[ReportedResult]) -> list[tuple[str, dict]]:
    by_method: dict[str, dict[str, float]] = {}
    for col in columns:
        name = "mean" if col.members else col.task[len("pon/") :]
        task = _REPORTED_NAME.get(name, name)
        for r in select_reported(reported, source=_REPORTED_SOURCE, task=task, pon_multiclass=True):
            by_method.setdefault(r.method, {})[col.key] = r.iou
    return list(by_method.items())


def build_pon_table(
    sources: list[RowSource],
    size,
    *,
    reported: bool = False,
    allow_mixed_protocols: bool = False,
    missing_hint: str | None = None,
    reported_rows: list[ReportedResult] | None = None,
) -> Table:
    """PON's multi-class table at input ``size``: a column per class of the paper's 11 and their mean.

    Args are those of :func:`bevkit.eval.tables.build_task_table`; ``sources`` hold PON-setting
    results (``setting: "pon"``), one per seed.
    """
    size = tuple(int(v) for v in size)
    iou_cols = _columns(size)
    columns = iou_cols + _cost_columns(PON_TABLE_NAME, size)
    for col in columns[len(iou_cols) :]:
        col.task = iou_cols[0].task  # a cost column reads the result its row picked for the classes
    notes = Notes()
    rule, budget = table_settings(sources, PON_TABLE_NAME)
    rows = fill_rows(columns, sources, notes, allow_mixed_protocols, PON_TABLE_NAME)
    results = [r for s in sources for r in s.results]
    title = (
        f"Multi-class IoU (%, higher is better), PON's monocular setting (cells seen by the lidar); "
        f"{settings_title(rule, budget)}; measured on {_dataset_label(results)}"
    )
    block = None
    if reported:
        block = _reported(iou_cols, load_reported() if reported_rows is None else reported_rows)
    table = Table(name=PON_TABLE_NAME, title=title, corner="Method", columns=columns, rows=rows)
    table.threshold_rule, table.budget = rule, budget
    table = _finish(table, sources, notes, missing_hint, block)
    table.notes.append("mean: over the 11 classes of each run (PON's mean), then over seeds")
    return table
