"""Statistics of study tables: medians with confidence intervals, paired comparisons, Holm correction.

DESIGN.md "Metrics": cells are the median over runs with a 95 % confidence interval and n stated; two
pipelines are compared only on the same runs (paired), by the median paired difference with a paired
bootstrap 95 % CI and a Wilcoxon signed-rank test, Holm-corrected across the cells of a table. There are no
IQR-overlap verdicts.

- :func:`median_ci` — the distribution-free confidence interval of a median from order statistics (the
  binomial method, Hahn & Meeker, *Statistical Intervals*, 1991, §5.2): exact coverage ≥ the stated level for
  any continuous distribution, no resampling. Below n = 6 no pair of order statistics reaches 95 %; the
  interval is then the sample range and its achieved coverage is reported.
- :func:`paired_comparison` — ``d = a − b`` per run; the median of ``d`` with a bootstrap CI
  (``scipy.stats.bootstrap``, percentile method, resampling runs, so the pairing is kept) and the two-sided Wilcoxon
  signed-rank p-value (``scipy.stats.wilcoxon``; exact distribution for small n without ties).
- :func:`holm` — Holm's step-down adjustment (Holm 1979, *Scand. J. Statist.* 6, 65–70) of a family of
  p-values; it controls the family-wise error rate at α for any dependence between the tests.
- :func:`compare_table` — every comparison of a table at once, Holm-adjusted, each with its verdict text.

A verdict says "A lower than B" only when the Holm-adjusted Wilcoxon p-value is below α **and** the bootstrap
CI of the median difference excludes 0 (both tests agree); otherwise "no difference detected at n = …". With
n < 6 paired runs the two-sided Wilcoxon test cannot reach p < 0.05 at all (its smallest p is 2/2ⁿ), so no
verdict is ever drawn from two or three seeds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

__all__ = [
    "MedianCI",
    "PairedResult",
    "cell_table",
    "compare_table",
    "format_cell",
    "holm",
    "median_ci",
    "paired_comparison",
    "paired_verdicts",
]


def _clean(x: np.ndarray | Sequence[float], name: str, allow_inf: bool = False) -> np.ndarray:
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        raise ValueError(f"{name}: no values")
    if not np.all(~np.isnan(a) if allow_inf else np.isfinite(a)):
        raise ValueError(f"{name}: {int(np.sum(~np.isfinite(a)))} non-finite value(s); a failed run must be "
                         "counted as failed, not averaged")
    return a


@dataclass(frozen=True)
class MedianCI:
    """Median of ``n`` values with a confidence interval ``[low, high]`` of achieved ``coverage``."""

    median: float
    low: float
    high: float
    n: int
    coverage: float


def median_ci(x: np.ndarray | Sequence[float], confidence: float = 0.95) -> MedianCI:
    """Median and its distribution-free confidence interval from order statistics.

    The interval ``[x_(l), x_(n+1−l)]`` (sorted values, 1-based) covers the population median with
    probability ``1 − 2·P(B ≤ l − 1)``, ``B ~ Binomial(n, 1/2)``; ``l`` is the largest index whose coverage is
    at least ``confidence``. When even ``l = 1`` (the range) falls short, the range is returned with its
    coverage ``1 − 2^(1−n)``.

    Parameters
    ----------
    x : array_like of shape (n,)
        Values (one per run); ±inf is allowed (e.g. a time to recover of a run that never recovers: order
        statistics stay defined), NaN is refused.
    confidence : float
        Nominal coverage in (0, 1).

    Returns
    -------
    MedianCI
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: must lie in (0, 1), got {confidence!r}")
    a = np.sort(_clean(x, "median_ci.x", allow_inf=True))
    n = a.size
    med = float(np.median(a))
    if n == 1:
        return MedianCI(med, med, med, 1, 0.0)
    best_l, best_cov = 1, 1.0 - 2.0 * stats.binom.cdf(0, n, 0.5)
    for l_ in range(1, n // 2 + 1):
        cov = 1.0 - 2.0 * stats.binom.cdf(l_ - 1, n, 0.5)
        if cov >= confidence:
            best_l, best_cov = l_, cov
        else:
            break
    return MedianCI(med, float(a[best_l - 1]), float(a[n - best_l]), n, float(best_cov))


@dataclass(frozen=True)
class PairedResult:
    """A paired comparison of pipeline ``a`` against ``b`` on the same ``n`` runs (difference ``a − b``)."""

    a: str
    b: str
    n: int
    median_diff: float
    ci_low: float
    ci_high: float
    p: float
    p_adj: float
    alpha: float

    @property
    def significant(self) -> bool:
        """Holm-adjusted p below α and the CI of the median difference excluding 0."""
        return bool(self.p_adj < self.alpha and (self.ci_high < 0.0 or self.ci_low > 0.0))

    def verdict(self, unit: str = "", digits: int = 3) -> str:
        """The table's words: "A lower than B (CI [x, y], p = …)" or "no difference detected at n = …"."""
        ci = f"CI [{self.ci_low:.{digits}g}, {self.ci_high:.{digits}g}]{unit}"
        if not self.significant:
            return f"no difference detected at n = {self.n} ({ci}, p = {self.p_adj:.2g})"
        word = "lower" if self.median_diff < 0 else "higher"
        return f"{self.a} {word} than {self.b} (median difference {self.median_diff:.{digits}g}{unit}, {ci}, " \
               f"p = {self.p_adj:.2g}, n = {self.n})"


def _bootstrap_median_ci(d: np.ndarray, confidence: float, n_resamples: int,
                         rng: np.random.Generator) -> tuple[float, float]:
    if np.all(d == d[0]):
        return float(d[0]), float(d[0])
    if d.size < 3:
        return float(d.min()), float(d.max())
    res = stats.bootstrap((d,), np.median, confidence_level=confidence, n_resamples=n_resamples,
                          method="percentile", random_state=rng, vectorized=True)
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (math.isfinite(lo) and math.isfinite(hi)):  # degenerate resamples
        return float(d.min()), float(d.max())
    return lo, hi


def _wilcoxon_p(d: np.ndarray) -> float:
    nz = d[d != 0.0]
    if nz.size == 0:
        return 1.0
    # zero differences dropped (Wilcoxon's original treatment); exact null distribution for small n
    return float(stats.wilcoxon(nz, alternative="two-sided", zero_method="wilcox").pvalue)


def paired_comparison(a: np.ndarray | Sequence[float], b: np.ndarray | Sequence[float], rng: np.random.Generator,
                      names: tuple[str, str] = ("A", "B"), confidence: float = 0.95, alpha: float = 0.05,
                      n_resamples: int = 4999) -> PairedResult:
    """Compare two pipelines run on the same runs (element ``i`` of ``a`` and ``b`` is run ``i``).

    Parameters
    ----------
    a, b : array_like of shape (n,)
        The metric per run (e.g. RMS error, deg) of the two pipelines, in the same run order.
    rng : numpy.random.Generator
        Seeds the bootstrap.
    names : (str, str)
        Pipeline names for the verdict.
    confidence, alpha : float
        CI level and test level.
    n_resamples : int
        Bootstrap resamples.

    Returns
    -------
    PairedResult
        Unadjusted (``p_adj = p``); :func:`compare_table` adjusts a family.
    """
    x = _clean(a, f"paired_comparison.a ({names[0]})")
    y = _clean(b, f"paired_comparison.b ({names[1]})")
    if x.shape != y.shape:
        raise ValueError(f"paired_comparison: {names[0]} has {x.size} runs, {names[1]} {y.size}: a paired "
                         "comparison needs the same runs on both sides")
    d = x - y
    lo, hi = _bootstrap_median_ci(d, confidence, n_resamples, rng)
    p = _wilcoxon_p(d)
    return PairedResult(names[0], names[1], int(d.size), float(np.median(d)), lo, hi, p, p, alpha)


def holm(p: np.ndarray | Sequence[float]) -> np.ndarray:
    """Holm step-down adjusted p-values, in the input order (monotone, capped at 1).

    Parameters
    ----------
    p : array_like of shape (m,)

    Returns
    -------
    ndarray of shape (m,)
    """
    pv = np.asarray(p, dtype=float).ravel()
    if pv.size == 0:
        return pv.copy()
    if np.any(~np.isfinite(pv)) or np.any(pv < 0) or np.any(pv > 1):
        raise ValueError("holm.p: p-values must be finite and in [0, 1]")
    m = pv.size
    order = np.argsort(pv, kind="stable")
    adj_sorted = np.maximum.accumulate((m - np.arange(m)) * pv[order])
    out = np.empty(m)
    out[order] = np.minimum(adj_sorted, 1.0)
    return out


def compare_table(pairs: Sequence[tuple[str, np.ndarray, str, np.ndarray]], rng: np.random.Generator,
                  confidence: float = 0.95, alpha: float = 0.05, n_resamples: int = 4999) -> list[PairedResult]:
    """Every paired comparison of one table, Holm-adjusted as one family.

    Parameters
    ----------
    pairs : sequence of (name_a, values_a, name_b, values_b)
        One comparison per cell of the table (each on its own paired runs).
    rng : numpy.random.Generator
    confidence, alpha, n_resamples
        As in :func:`paired_comparison`.

    Returns
    -------
    list of PairedResult
        In the input order, with ``p_adj`` the Holm-adjusted p-value.
    """
    raw = [paired_comparison(va, vb, rng, (na, nb), confidence, alpha, n_resamples) for na, va, nb, vb in pairs]
    adj = holm([r.p for r in raw])
    return [PairedResult(r.a, r.b, r.n, r.median_diff, r.ci_low, r.ci_high, r.p, float(pa), alpha)
            for r, pa in zip(raw, adj, strict=True)]


def format_cell(x: np.ndarray | Sequence[float], digits: int = 2, confidence: float = 0.95) -> str:
    """A table cell: ``median [low–high]`` with the distribution-free CI of the median (n in the table header).

    Non-finite values are refused (see :func:`median_ci`); an interval below the nominal coverage (n < 6) is
    marked with ``*``.
    """
    m = median_ci(x, confidence)
    star = "" if m.coverage >= confidence else "*"
    return f"{m.median:.{digits}f} [{m.low:.{digits}f}–{m.high:.{digits}f}]{star}"


# ------------------------------------------------------------------------------------------ tables
def cell_table(df: pd.DataFrame, value: str, rows: str, cols: str, row_order: Sequence[str] | None = None,
               col_order: Sequence[str] | None = None, digits: int = 2, confidence: float = 0.95) -> pd.DataFrame:
    """A study table: one cell per (row, column), ``median [CI of the median]`` over the runs of that cell.

    Parameters
    ----------
    df : DataFrame
        One row per run and pipeline, with columns ``value``, ``rows`` and ``cols``; failed runs are
        excluded by the caller and counted separately.
    value, rows, cols : str
        The metric column and the columns naming table rows (e.g. the anomaly case) and columns (pipelines).

    Returns
    -------
    DataFrame of str
        Cells ``"m [lo–hi]"`` (``*`` where n < 6 cannot reach the confidence), a column ``n`` (runs per cell;
        a range if cells differ) and missing cells as ``"—"``.
    """
    r_order = list(row_order) if row_order is not None else list(dict.fromkeys(df[rows]))
    c_order = list(col_order) if col_order is not None else list(dict.fromkeys(df[cols]))
    out = pd.DataFrame(index=r_order, columns=[*c_order, "n"], dtype=object)
    for r in r_order:
        ns = []
        for c in c_order:
            v = df.loc[(df[rows] == r) & (df[cols] == c), value].to_numpy(dtype=float)
            v = v[np.isfinite(v)]
            out.loc[r, c] = format_cell(v, digits, confidence) if v.size else "—"
            if v.size:
                ns.append(v.size)
        out.loc[r, "n"] = "—" if not ns else (str(ns[0]) if min(ns) == max(ns) else f"{min(ns)}–{max(ns)}")
    return out


def paired_verdicts(df: pd.DataFrame, value: str, rows: str, cols: str, run: str | Sequence[str],
                    pairs: Sequence[tuple[str, str]], rng: np.random.Generator,
                    row_order: Sequence[str] | None = None, alpha: float = 0.05, unit: str = "°",
                    n_resamples: int = 4999) -> pd.DataFrame:
    """Paired verdicts of pipeline pairs per table row, Holm-corrected over every comparison of the table.

    Parameters
    ----------
    df : DataFrame
        As for :func:`cell_table`, plus the column(s) ``run`` identifying a run (e.g. the seed): the two sides
        of a comparison are matched on it, and runs missing on either side are dropped (and counted).
    pairs : sequence of (a, b)
        Column values compared, difference ``a − b``.

    Returns
    -------
    DataFrame
        One row per (table row, pair): ``row``, ``a``, ``b``, ``n``, ``median_diff``, ``ci_low``, ``ci_high``,
        ``p``, ``p_holm``, ``verdict``.
    """
    run_cols = [run] if isinstance(run, str) else list(run)
    r_order = list(row_order) if row_order is not None else list(dict.fromkeys(df[rows]))
    jobs, meta = [], []
    for r in r_order:
        sub = df[df[rows] == r]
        for a, b in pairs:
            xa = sub[sub[cols] == a].set_index(run_cols)[value]
            xb = sub[sub[cols] == b].set_index(run_cols)[value]
            both = xa.index.intersection(xb.index)
            va, vb = xa.loc[both].to_numpy(float), xb.loc[both].to_numpy(float)
            ok = np.isfinite(va) & np.isfinite(vb)
            if ok.sum() == 0:
                continue
            jobs.append((a, va[ok], b, vb[ok]))
            meta.append(r)
    res = compare_table(jobs, rng, alpha=alpha, n_resamples=n_resamples) if jobs else []
    return pd.DataFrame([{"row": m, "a": x.a, "b": x.b, "n": x.n, "median_diff": x.median_diff,
                          "ci_low": x.ci_low, "ci_high": x.ci_high, "p": x.p, "p_holm": x.p_adj,
                          "verdict": x.verdict(unit)} for m, x in zip(meta, res, strict=True)],
                        columns=["row", "a", "b", "n", "median_diff", "ci_low", "ci_high", "p", "p_holm", "verdict"])
