"""Plot helpers shared by the study scripts (matplotlib, Agg backend).

Time-series figures over Monte-Carlo runs (:func:`error_band_figure`) draw, per pipeline, the **median over the
runs** (seeds) and a band (the interquartile range with four runs or more, the full range with fewer: stated in
the legend), on a log scale; the legend sits outside the data (right of the axes); shaded spans mark the burn-in
(excluded from the statistics), the anomaly window and the eclipses. :func:`heatmap` draws a table of medians
with the best cell of each row outlined.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["BAND_QUANTILES", "FLOOR_DEG", "band_of", "error_band_figure", "heatmap", "mark_spans", "plt",
           "shade_eclipse", "spans"]

#: Band quantiles over runs with four runs or more (interquartile range); fewer runs: min–max.
BAND_QUANTILES = (0.25, 0.75)
#: Floor of logarithmic error axes (deg): a zero error is drawn there.
FLOOR_DEG = 1e-3


def spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of true steps of a boolean mask (N,): ``(first, last)`` step indices, inclusive."""
    edges = np.flatnonzero(np.diff(np.r_[0, np.asarray(mask, dtype=int), 0]))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def mark_spans(ax: plt.Axes, t: np.ndarray, mask: np.ndarray, label: str | None = None, **style) -> list:
    """Shade every run of true steps of ``mask`` over the time axis ``t`` (N,); one legend entry (``label``).

    A run from step a to b covers [t_a, t_{b+1}) (the last one ends at t_{N−1}). Returns the patches.
    """
    t = np.asarray(t, dtype=float)
    out = []
    for a, b in spans(mask):
        out.append(ax.axvspan(t[a], t[min(b + 1, len(t) - 1)], label=label if not out else None, **style))
    return out


def shade_eclipse(ax: plt.Axes, t: np.ndarray, eclipse: np.ndarray, label: str | None = None) -> list:
    """Grey background where ``eclipse`` is true (the thesis's figure style); ``t`` in the axis' time unit."""
    return mark_spans(ax, t, eclipse, label=label, color="0.88", lw=0, zorder=0)


def band_of(runs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Median and band over runs of an (n_runs, N) array: ``(median, low, high, band description)``."""
    runs = np.asarray(runs, dtype=float)
    n = runs.shape[0]
    med = np.median(runs, axis=0)
    if n >= 4:
        lo, hi = np.quantile(runs, BAND_QUANTILES, axis=0)
        what = f"{100 * BAND_QUANTILES[0]:.0f}–{100 * BAND_QUANTILES[1]:.0f} %"
    else:
        lo, hi = runs.min(axis=0), runs.max(axis=0)
        what = "min–max"
    return med, lo, hi, what


def error_band_figure(t_s: np.ndarray, runs: Mapping[str, np.ndarray], *, eclipse: np.ndarray | None = None,
                      active: np.ndarray | None = None, burn_in_s: float = 0.0, title: str = "",
                      ylabel: str = "attitude error (deg)", path: str | Path | None = None) -> plt.Figure:
    """Error versus time of several pipelines over Monte-Carlo runs: median line and band per pipeline.

    Parameters
    ----------
    t_s : ndarray (N,)
        Time since the run start (s); drawn in minutes.
    runs : mapping str -> ndarray (n_runs, N)
        Per pipeline, the error of each run (deg; the same runs, e.g. seeds, for every pipeline); a non-finite
        value (a diverged estimate) is drawn at 180°.
    eclipse, active : ndarray (N,) of bool, optional
        Eclipse flag and anomaly-active flag (shaded: grey, orange).
    burn_in_s : float
        The burn-in excluded from the statistics (hatched span from 0).
    title : str
    path : path, optional
        Write the figure there (PNG, 110 dpi) and close it; else return it open.

    Returns
    -------
    Figure
        One Axes; its legend lies right of the axes (outside the data).
    """
    t = np.asarray(t_s, dtype=float) / 60.0
    fig, ax = plt.subplots(figsize=(11, 4.2))
    ax.set_yscale("log")
    if eclipse is not None and np.any(eclipse):
        shade_eclipse(ax, t, eclipse, label="eclipse")
    if active is not None and np.any(active):
        mark_spans(ax, t, active, label="anomaly active", color="tab:orange", alpha=0.22, lw=0, zorder=0)
    if burn_in_s > 0:
        ax.axvspan(t[0], t[0] + burn_in_s / 60.0, facecolor="none", edgecolor="0.7", hatch="///", lw=0,
                   label=f"burn-in ({burn_in_s:g} s, not scored)", zorder=0)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    n_runs, what = 0, ""
    lows = []
    for i, (name, arr) in enumerate(runs.items()):
        arr = np.atleast_2d(np.asarray(arr, dtype=float))
        # a non-finite error (diverged estimate) is drawn at 180°, the largest attitude error there is
        arr = np.maximum(np.where(np.isfinite(arr), arr, 180.0), FLOOR_DEG)
        med, lo, hi, what = band_of(arr)
        lows.append(np.nanpercentile(lo, 1.0))
        n_runs = arr.shape[0]
        c = colors[i % len(colors)]
        ax.fill_between(t, lo, hi, color=c, alpha=0.18, lw=0, zorder=1)
        ax.plot(t, med, color=c, lw=0.9, label=name, zorder=2)
    # from the decade below the band's 1st percentile: the data fill the axes, a few outlier steps are cut
    bottom = 10.0 ** np.floor(np.log10(max(min(lows), FLOOR_DEG))) if lows else FLOOR_DEG
    ax.set_ylim(bottom, None)
    ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("time (min)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both", lw=0.4)
    handles, labels = ax.get_legend_handles_labels()
    # the band's meaning, once, as a legend entry of its own
    from matplotlib.patches import Patch

    handles.append(Patch(color="0.5", alpha=0.3, lw=0))
    labels.append(f"lines: median over {n_runs} run(s)\nband: {what} over runs")
    ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8,
              frameon=False)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def heatmap(values: np.ndarray, rows: Sequence[str], cols: Sequence[str], *, title: str, colorbar: str,
            log: bool = True, lower_is_better: bool = True, path: str | Path | None = None) -> plt.Figure:
    """A table of values (n_rows, n_cols) as a colour map with the numbers written in; the best cell of each row
    (lowest when ``lower_is_better``) outlined in white. NaN cells stay empty."""
    values = np.asarray(values, dtype=float)
    fig, ax = plt.subplots(figsize=(1.2 * len(cols) + 3, 0.45 * len(rows) + 2))
    shown = np.log10(np.maximum(values, FLOOR_DEG)) if log else values
    im = ax.imshow(shown, cmap="viridis", aspect="auto")
    for i in range(len(rows)):
        row = values[i]
        ok = np.isfinite(row)
        best = (np.nanmin(row) if lower_is_better else np.nanmax(row)) if ok.any() else np.nan
        for j in range(len(cols)):
            if ok[j]:
                r, g, b, _ = im.cmap(im.norm(shown[i, j]))
                ink = "k" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "w"  # readable on light and dark cells
                ax.text(j, i, f"{row[j]:.2g}", ha="center", va="center", fontsize=8, color=ink,
                        fontweight="bold" if row[j] == best else "normal")
                if row[j] == best and ok.sum() > 1:
                    ax.add_patch(plt.Rectangle((j - 0.48, i - 0.46), 0.96, 0.92, fill=False, ec=ink, lw=1.8))
    ax.set_xticks(range(len(cols)), cols, rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), rows)
    fig.colorbar(im, ax=ax, label=("log10 " if log else "") + colorbar)
    ax.set_title(f"{title}\n(outlined, bold: the best of each row, {'lowest' if lower_is_better else 'highest'})",
                 fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig
