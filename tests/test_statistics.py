"""Paired statistics of the study tables (testbed.statistics; DESIGN.md "Metrics", issue 13 item 2).

The synthetic runs mimic study metrics: a positive, skewed error per run (log-normal) made of a run effect
shared by both pipelines (the run's geometry and dispersions) times a pipeline-specific factor. Tolerances of
Monte-Carlo rates are three binomial standard errors of the number of trials, so a correct method fails with
probability ~0.1 % and the draws are seeded (deterministic).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from testbed.statistics import compare_table, format_cell, holm, median_ci, paired_comparison

N_STUDY = 10  # the runs per cell of the headline studies (issue 13 item 6: n >= 10)


def _runs(rng: np.random.Generator, n: int, shift: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    run_effect = rng.lognormal(mean=np.log(0.3), sigma=0.5, size=n)  # deg, spread between runs
    a = run_effect * rng.lognormal(0.0, 0.1, size=n)
    b = run_effect * rng.lognormal(0.0, 0.1, size=n) * shift
    return a, b


def _three_sigma(p: float, m: int) -> float:
    return 3.0 * math.sqrt(p * (1.0 - p) / m)


def test_false_positive_rate_at_most_alpha_when_both_sides_come_from_one_distribution():
    rng = np.random.default_rng(1)
    m = 600
    hits = 0
    for _ in range(m):
        a, b = _runs(rng, N_STUDY)
        hits += paired_comparison(a, b, rng, n_resamples=999).significant
    rate = hits / m
    assert rate <= 0.05 + _three_sigma(0.05, m), rate


def test_family_wise_false_positive_rate_with_holm_over_a_table():
    """A table of 11 cells, all null: the chance of any verdict in the table stays at most α (Holm)."""
    rng = np.random.default_rng(2)
    m = 200
    any_hit = 0
    for _ in range(m):
        pairs = []
        for c in range(11):
            a, b = _runs(rng, N_STUDY)
            pairs.append((f"a{c}", a, f"b{c}", b))
        res = compare_table(pairs, rng, n_resamples=499)
        any_hit += any(r.significant for r in res)
    rate = any_hit / m
    assert rate <= 0.05 + _three_sigma(0.05, m), rate


def test_finds_a_known_shift_at_the_study_n():
    """A 25 % higher error on the same runs (log effect 0.22 against a 0.14 paired noise) is found with the
    conventional power of at least 80 % at n = 10, and the verdict names the right direction."""
    rng = np.random.default_rng(3)
    m = 300
    found = 0
    for _ in range(m):
        a, b = _runs(rng, N_STUDY, shift=1.25)
        r = paired_comparison(a, b, rng, names=("A", "B"), n_resamples=999)
        if r.significant:
            assert r.median_diff < 0
            assert r.verdict().startswith("A lower than B")
            found += 1
    assert found / m >= 0.80, found / m


def test_two_seeds_never_give_a_verdict():
    """The two-sided Wilcoxon test cannot reach p < 0.05 below n = 6 (smallest p = 2/2^n)."""
    rng = np.random.default_rng(4)
    for n in (2, 3, 4, 5):
        a = np.arange(1.0, n + 1.0)
        r = paired_comparison(a, a + 10.0, rng)
        assert r.p == pytest.approx(2.0 / 2**n)
        assert not r.significant
        assert r.verdict().startswith(f"no difference detected at n = {n}")


def test_median_ci_order_statistics_and_coverage():
    # n = 10: the 95 % interval is [x_(2), x_(9)], coverage 1 - 2 P(B <= 1) = 0.9785 (binomial, exact)
    m = median_ci(np.arange(10.0))
    assert (m.low, m.high, m.n) == (1.0, 8.0, 10)
    assert m.coverage == pytest.approx(1.0 - 2.0 * stats.binom.cdf(1, 10, 0.5))
    # coverage of the population median, checked by simulation on a skewed distribution
    rng = np.random.default_rng(5)
    true_median = math.exp(0.0)
    trials = 2000
    covered = 0
    for _ in range(trials):
        ci = median_ci(rng.lognormal(0.0, 1.0, size=12))
        covered += ci.low <= true_median <= ci.high
    nominal = median_ci(np.arange(12.0)).coverage
    assert covered / trials >= nominal - _three_sigma(nominal, trials)
    # below n = 6 the range, with its (lower) achieved coverage, and a star in the cell
    small = median_ci([1.0, 2.0, 3.0])
    assert (small.low, small.high) == (1.0, 3.0)
    assert small.coverage == pytest.approx(0.75)
    assert format_cell([1.0, 2.0, 3.0]).endswith("*")
    assert format_cell(np.arange(10.0)) == "4.50 [1.00–8.00]"


def test_holm_against_hand_computation():
    # Holm (1979): sorted p (0.01, 0.02, 0.03, 0.04) times (4, 3, 2, 1) = (0.04, 0.06, 0.06, 0.04) -> monotone
    adj = holm([0.03, 0.01, 0.04, 0.02])
    np.testing.assert_allclose(adj, [0.06, 0.04, 0.06, 0.06])
    assert holm([0.9, 0.8])[0] == 1.0


def test_bad_input_is_named():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="same runs"):
        paired_comparison([1.0, 2.0], [1.0], rng, names=("mekf", "fg-l2"))
    with pytest.raises(ValueError, match="non-finite"):
        paired_comparison([1.0, np.nan], [1.0, 2.0], rng)
    with pytest.raises(ValueError, match="confidence"):
        median_ci([1.0], confidence=1.5)
    with pytest.raises(ValueError, match=r"holm\.p"):
        holm([0.5, 1.5])


def test_cell_table_and_paired_verdicts_on_a_study_frame():
    import pandas as pd

    from testbed.statistics import cell_table, paired_verdicts

    rng = np.random.default_rng(6)
    rows = []
    for seed in range(12):
        base = rng.lognormal(np.log(0.3), 0.3)
        for case, shift in (("nominal", 1.0), ("reflection", 3.0)):
            rows.append({"case": case, "pipeline": "mekf", "seed": seed, "rms": base * shift})
            rows.append({"case": case, "pipeline": "mekf-huber", "seed": seed, "rms": base * 1.01})
    rows.append({"case": "nominal", "pipeline": "mekf-huber", "seed": 99, "rms": 5.0})  # unpaired: dropped
    df = pd.DataFrame(rows)
    tab = cell_table(df, "rms", "case", "pipeline", digits=2)
    assert list(tab.columns) == ["mekf", "mekf-huber", "n"]
    assert tab.loc["nominal", "n"] == "12–13" and tab.loc["reflection", "n"] == "12"
    v = paired_verdicts(df, "rms", "case", "pipeline", "seed", [("mekf-huber", "mekf")], rng, n_resamples=999)
    assert list(v["row"]) == ["nominal", "reflection"]
    assert v.loc[v.row == "nominal", "n"].item() == 12
    assert v.loc[v.row == "reflection", "verdict"].item().startswith("mekf-huber lower than mekf")
    # 1 % systematic difference with no noise is found too (it is real), with its tiny median difference
    assert v.loc[v.row == "nominal", "median_diff"].item() > 0
