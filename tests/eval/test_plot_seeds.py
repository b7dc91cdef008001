"""The compare charts draw a row of several seeds at its mean with a ± std bar, as the tables print it."""

from __future__ import annotations

import statistics

import pytest
from matplotlib.container import ErrorbarContainer

from bevkit.eval import plots
from bevkit.eval.plots import iou_bars_figure, plot_iou_vs_latency, seed_iou
from bevkit.eval.results import visibility_key


def _result(vehicle: float, lane: float, latency: float) -> dict:
    """A result with IoU (fractions) at 0.5 for vehicle and lane. Vehicles at vis>=2 (the charts'
    headline) are ``vehicle``; without the filter (min_vis=1) a tenth lower, so a chart that
    mixed the two settings would draw other bars."""
    return {
        "iou": {
            "vehicle": {
                visibility_key(2): {"iou@0.5": vehicle},
                visibility_key(1): {"iou@0.5": vehicle - 0.1},
            },
            "lane": {visibility_key(1): {"iou@0.5": lane}},
        },
        "latency_ms": latency,
        "device": "cpu (test, 2 threads)",
    }


SEEDS = {
    "lss": [_result(0.10, 0.20, 90.0), _result(0.12, 0.22, 100.0), _result(0.14, 0.30, 110.0)],
    "simplebev": [_result(0.30, 0.05, 700.0)],
}


def test_seed_iou_is_the_tables_mean_and_sample_std():
    mean, std, n = seed_iou(SEEDS["lss"], "vehicle")
    assert n == 3
    assert mean == pytest.approx(12.0)
    assert std == pytest.approx(statistics.stdev([10.0, 12.0, 14.0]))  # 2.0, by hand
    assert seed_iou(SEEDS["simplebev"], "vehicle") == (pytest.approx(30.0), None, 1)
    assert seed_iou(SEEDS["lss"][0], "lane") == (pytest.approx(20.0), None, 1)  # a bare result
    assert seed_iou(SEEDS["lss"], "pedestrian") == (None, None, 0)
    mean, std, _ = seed_iou(SEEDS["lss"], "vehicle", vis=1)  # no filter: 0.0, 2.0 and 4.0
    assert (mean, std) == (pytest.approx(2.0), pytest.approx(2.0))


def test_the_bars_stand_at_the_seed_means_with_their_spread():
    fig = iou_bars_figure(list(SEEDS.items()), ["vehicle", "lane"])
    (ax,) = fig.axes
    heights = [round(bar.get_height(), 6) for bar in ax.patches]
    # bars of a row are drawn together: lss (vehicle vis>=2, vehicle no filter, lane), then simplebev
    assert heights == [12.0, 2.0, round(statistics.fmean([20.0, 22.0, 30.0]), 6), 30.0, 20.0, 5.0]
    labels = [t.get_text() for t in ax.texts]
    lane_std = statistics.stdev([20.0, 22.0, 30.0])
    assert labels == ["12.0±2.0", "2.0±2.0", f"24.0±{lane_std:.1f}", "30.0", "20.0", "5.0"]
    # One error-bar set, the lss row's (simplebev has one run): from mean - std to mean + std.
    (errorbars,) = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    segments = errorbars.lines[2][0].get_segments()
    assert [tuple(s[:, 1]) for s in segments] == [
        pytest.approx((10.0, 14.0)),
        pytest.approx((0.0, 4.0)),
        pytest.approx((24.0 - lane_std, 24.0 + lane_std)),
    ]
    assert ax.get_ylabel().endswith("mean ± std over up to 3 seeds")  # rows of 3 and of 1


def test_a_single_run_per_row_has_no_error_bars_and_no_seed_note():
    fig = iou_bars_figure([(k, v[0]) for k, v in SEEDS.items()], ["vehicle"])
    (ax,) = fig.axes
    assert [t.get_text() for t in ax.texts] == ["10.0", "0.0", "30.0", "20.0"]
    assert "seeds" not in ax.get_ylabel()
    assert not [c for c in ax.containers if isinstance(c, ErrorbarContainer)]


def test_the_latency_chart_accepts_rows_of_seeds(tmp_path):
    path = plot_iou_vs_latency(list(SEEDS.items()), ["vehicle", "lane"], tmp_path / "iou_vs_latency.png")
    assert path.is_file() and path.stat().st_size > 0


def test_the_latency_chart_has_a_panel_per_visibility_setting(monkeypatch):
    figures = []

    def keep_figure(fig, path):
        figures.append(fig)
        return path

    monkeypatch.setattr(plots, "_save_figure", keep_figure)
    plot_iou_vs_latency(list(SEEDS.items()), ["vehicle", "lane"], "not-written.png")
    axes = figures[0].axes
    assert [ax.get_title() for ax in axes] == ["vehicle (vis>=2)", "vehicle (no filter)", "lane"]
    # lss's dot in the no-filter panel stands at its no-filter mean, 2.0 (not the vis>=2 12.0)
    lss_dot = axes[1].lines[0]
    assert list(lss_dot.get_ydata()) == [pytest.approx(2.0)]


def test_each_task_is_named_with_the_visibility_its_bars_show():
    # vehicles get both settings (vis>=2 first, the headline), pedestrians vis>=2, lanes none
    fig = iou_bars_figure(list(SEEDS.items()), ["vehicle", "pedestrian", "lane"])
    (ax,) = fig.axes
    assert [t.get_text() for t in ax.get_xticklabels()] == [
        "vehicle (vis>=2)",
        "vehicle (no filter)",
        "pedestrian (vis>=2)",
        "lane",
    ]
