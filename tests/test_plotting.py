"""Time-series figures over runs: median line and band per pipeline, legend outside the data, marked spans."""

import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from studies import plotting
from studies.plotting import band_of, error_band_figure, heatmap, plt, spans


def _runs(n_runs: int, n: int, level: float, seed: int) -> np.ndarray:
    return level * np.exp(np.random.default_rng(seed).normal(0.0, 0.3, (n_runs, n)))


def test_spans_are_the_maximal_runs():
    assert spans(np.array([0, 1, 1, 0, 0, 1, 0, 1], dtype=bool)) == [(1, 2), (5, 5), (7, 7)]
    assert spans(np.zeros(4, dtype=bool)) == []


def test_band_is_the_median_and_quartiles_or_range():
    runs = np.arange(20.0).reshape(5, 4)  # column j holds j, j+4, …, j+16
    med, lo, hi, what = band_of(runs)
    np.testing.assert_array_equal(med, np.arange(4.0) + 8)
    np.testing.assert_array_equal(lo, np.arange(4.0) + 4)  # 25 % of 5 values: the second (linear quantile)
    np.testing.assert_array_equal(hi, np.arange(4.0) + 12)
    assert what == "25–75 %"
    _med, lo3, hi3, what3 = band_of(runs[:3])
    np.testing.assert_array_equal(lo3, runs[0])
    np.testing.assert_array_equal(hi3, runs[2])
    assert what3 == "min–max"


def test_error_figure_has_median_band_spans_and_outside_legend():
    n = 1200
    t = np.arange(n, dtype=float)
    active = (t >= 400) & (t < 800)
    eclipse = t >= 1000
    runs = {"a": _runs(5, n, 0.1, 0), "b": _runs(5, n, 0.3, 1)}
    fig = error_band_figure(t, runs, eclipse=eclipse, active=active, burn_in_s=300.0, title="x")
    ax = fig.axes[0]
    # one median line per pipeline, equal to the median over runs (floored), labelled with its name
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert set(lines) == {"a", "b"}
    np.testing.assert_allclose(lines["b"].get_ydata(), np.median(np.maximum(runs["b"], plotting.FLOOR_DEG), axis=0))
    np.testing.assert_allclose(lines["a"].get_xdata(), t / 60.0)
    # one band per pipeline spanning the interquartile range
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 2
    lo, hi = np.quantile(runs["a"], (0.25, 0.75), axis=0)
    verts = bands[0].get_paths()[0].vertices
    assert verts[:, 1].min() == pytest.approx(lo.min()) and verts[:, 1].max() == pytest.approx(hi.max())
    # the spans: burn-in from 0 to 5 min, anomaly 400–800 s, eclipse from 1000 s, each labelled once
    patches = {p.get_label(): p for p in ax.patches if not p.get_label().startswith("_")}
    assert set(patches) == {"burn-in (300 s, not scored)", "anomaly active", "eclipse"}

    def x_extent(p):  # axvspan: a Rectangle (matplotlib >= 3.9) in data x
        return float(p.get_x()), float(p.get_x() + p.get_width())

    assert x_extent(patches["burn-in (300 s, not scored)"]) == pytest.approx((0.0, 5.0))
    assert x_extent(patches["anomaly active"]) == pytest.approx((400 / 60, 800 / 60))
    assert x_extent(patches["eclipse"]) == pytest.approx((1000 / 60, (n - 1) / 60))
    # the legend states the band and lies entirely right of the axes (outside the data)
    leg = ax.get_legend()
    texts = [tx.get_text() for tx in leg.get_texts()]
    assert any("median over 5 run(s)" in tx and "25–75 %" in tx for tx in texts)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    assert leg.get_window_extent(renderer).x0 >= ax.get_window_extent(renderer).x1
    plt.close(fig)


def test_heatmap_outlines_the_best_of_each_row():
    v = np.array([[0.3, 0.1, 0.2], [5.0, np.nan, 4.0]])
    fig = heatmap(v, ["r0", "r1"], ["a", "b", "c"], title="t", colorbar="deg")
    ax = fig.axes[0]
    boxes = [p for p in ax.patches if isinstance(p, plt.Rectangle) and not p.get_fill()]
    centres = sorted((round(b.get_x() + b.get_width() / 2), round(b.get_y() + b.get_height() / 2)) for b in boxes)
    assert centres == [(1, 0), (2, 1)]  # (column, row) of the lowest cell of each row
    bold = [tx.get_text() for tx in ax.texts if tx.get_fontweight() == "bold"]
    assert sorted(bold) == ["0.1", "4"]
    plt.close(fig)
