"""fdir.metrics against hand-computed cases (and scikit-learn's average precision as an outside check)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdir import metrics

EXACT = 1e-12  # hand-computed ratios: only round-off

# Two true events [1, 3) and [6, 7); predictions hit the first and raise one false alarm at step 4.
Y_TRUE = np.array([0, 1, 1, 0, 0, 0, 1, 0, 0, 0], dtype=bool)
Y_PRED = np.array([0, 0, 1, 0, 1, 0, 0, 0, 0, 0], dtype=bool)


def test_pointwise_and_mcc_by_hand():
    pw = metrics.pointwise(Y_TRUE, Y_PRED)
    # TP = 1 (step 2), FP = 1 (step 4), FN = 2 (steps 1, 6), TN = 6
    assert (pw["tp"], pw["fp"], pw["fn"], pw["tn"]) == (1, 1, 2, 6)
    assert pw["precision"] == pytest.approx(0.5, abs=EXACT)
    assert pw["recall"] == pytest.approx(1 / 3, abs=EXACT)
    assert pw["f1"] == pytest.approx(2 * 0.5 * (1 / 3) / (0.5 + 1 / 3), abs=EXACT)
    assert metrics.mcc(Y_TRUE, Y_PRED) == pytest.approx((1 * 6 - 1 * 2) / math.sqrt(2 * 3 * 7 * 8), abs=EXACT)
    # degenerate marginals: MCC 0, precision undefined
    assert metrics.mcc(Y_TRUE, np.zeros(10, bool)) == 0.0
    assert math.isnan(metrics.pointwise(Y_TRUE, np.zeros(10, bool))["precision"])


def test_event_bounds_and_run_boundaries():
    np.testing.assert_array_equal(metrics.event_bounds(Y_TRUE), [[1, 3], [6, 7]])
    np.testing.assert_array_equal(metrics.event_bounds([1, 1, 1, 1], run_ids=[0, 0, 1, 1]), [[0, 2], [2, 4]])
    np.testing.assert_array_equal(metrics.event_bounds([1, 0, 1], run_ids=[0, 1, 1]), [[0, 1], [2, 3]])
    assert metrics.event_bounds([0, 0, 0]).shape == (0, 2)


def test_eventwise_corrected_precision_by_hand():
    ev = metrics.eventwise(Y_TRUE, Y_PRED, dt_s=1.0)
    # TP_e = 1 of 2 events; predicted events [2,3) (overlaps) and [4,5) (FP_e); t_FP = 1 s of t_nominal = 7 s
    assert (ev["tp_e"], ev["fp_e"], ev["n_events"]) == (1, 1, 2)
    p = 1 / 2 * (1 - 1 / 7)
    r = 1 / 2
    assert ev["precision"] == pytest.approx(p, abs=EXACT)
    assert ev["recall"] == pytest.approx(r, abs=EXACT)
    assert ev["f05"] == pytest.approx(1.25 * p * r / (0.25 * p + r), abs=EXACT)
    # the correction scales with time, not steps: the same ratio at any dt
    assert metrics.eventwise(Y_TRUE, Y_PRED, dt_s=2.0)["precision"] == pytest.approx(p, abs=EXACT)


def test_eventwise_no_point_adjust():
    """A long event detected at one step counts once, and point-wise recall stays low (no point-adjust)."""
    y = np.r_[np.zeros(10), np.ones(100), np.zeros(10)].astype(bool)
    p = np.zeros_like(y)
    p[50] = True
    assert metrics.eventwise(y, p)["recall"] == 1.0
    assert metrics.pointwise(y, p)["recall"] == pytest.approx(0.01, abs=EXACT)


def test_never_firing_detector_scores_zero():
    ev = metrics.eventwise(Y_TRUE, np.zeros(10, bool))
    assert math.isnan(ev["precision"]) and ev["recall"] == 0.0 and ev["f05"] == 0.0


def test_detection_delay_and_false_alarms_by_hand():
    np.testing.assert_allclose(metrics.detection_delays_s(Y_TRUE, Y_PRED, dt_s=1.0), [1.0])  # second missed
    np.testing.assert_allclose(metrics.detection_delays_s(Y_TRUE, Y_PRED, dt_s=2.0), [2.0])
    # a fault-free hour with three alarm events (one of two steps)
    p = np.zeros(3600, bool)
    p[[10, 11, 500, 2000]] = True
    assert metrics.false_alarms_per_hour(p, dt_s=1.0) == pytest.approx(3.0, abs=EXACT)
    # with labels: only the alarm outside the events counts, per hour of nominal time (7 s here)
    assert metrics.false_alarms_per_hour(Y_PRED, 1.0, Y_TRUE) == pytest.approx(1 / (7 / 3600), abs=1e-9)


def test_auc_pr_by_hand_and_against_sklearn():
    # ranks 0.9(+) 0.5(−) 0.4(+) 0.1(−): AP = 0.5·1 + 0.5·(2/3)
    assert metrics.auc_pr([0, 1, 1, 0], [0.1, 0.9, 0.4, 0.5]) == pytest.approx(0.5 + 1 / 3, abs=EXACT)
    assert metrics.auc_pr([0, 1], [np.inf, np.inf]) == pytest.approx(0.5, abs=EXACT)  # a tie of two
    assert math.isnan(metrics.auc_pr([0, 0], [0.1, 0.2]))


@settings(max_examples=40, deadline=None)
@given(st.integers(min_value=0, max_value=2**31 - 1))
def test_auc_pr_matches_sklearn_average_precision(seed):
    from sklearn.metrics import average_precision_score

    rng = np.random.default_rng(seed)
    y = rng.random(60) < 0.3
    if not y.any():
        y[0] = True
    s = np.round(rng.random(60), 1)  # ties included
    assert metrics.auc_pr(y, s) == pytest.approx(average_precision_score(y, s), abs=1e-12)


def test_isolation_metrics_by_hand():
    tt = ["nominal", "mag", "mag", "mag", "nominal", "sun_both", "sun_both"]
    tp = [None, "nadir", "mag", "mag", None, None, "sun_coarse"]
    cm = metrics.confusion_matrix(tt, tp, labels=["nominal", "mag", "nadir", "sun_both", "sun_coarse", "none"])
    assert cm.loc["mag", "mag"] == 2 and cm.loc["mag", "nadir"] == 1 and cm.loc["nominal", "none"] == 2
    y = np.array([t != "nominal" for t in tt])
    # event [1, 4): right at its second step (1 s); event [5, 7): either sun sensor is right, at its second step
    np.testing.assert_allclose(metrics.time_to_isolate_s(y, tt, tp), [1.0, 1.0])
    assert metrics.isolation_accuracy(tt[1:4], tp[1:4]) == pytest.approx(2 / 3, abs=EXACT)
    excluded = [(), ("nadir",), ("mag",), ("mag",), ("sun_fine",), (), ("sun_coarse",)]
    # exclusions at 5 steps; wrong: nadir excluded during a mag fault, sun_fine excluded while nominal
    assert metrics.wrong_exclusion_rate(excluded, tt) == pytest.approx(2 / 5, abs=EXACT)


def test_robust_weight_score():
    w = {"a": np.array([1.0, 0.2, np.nan]), "b": np.array([0.5, 1.0, 1.0])}
    np.testing.assert_allclose(metrics.robust_weight_score(w), [0.5, 0.8, 0.0])


def test_detection_report_has_every_metric():
    rep = metrics.detection_report(Y_TRUE, Y_PRED, Y_PRED.astype(float), dt_s=1.0)
    for key in ("precision", "recall", "f1", "mcc", "auc_pr", "precision_e", "recall_e", "f05_e",
                "delay_median_s", "delay_p95_s", "false_alarms_per_h"):
        assert key in rep


# ---------------------------------------------------------------------------------------------- telemeval oracle
# telemeval 0.3.4 (ESA-ADB's event-wise metrics, an outside implementation) on the same sequences, exported in the
# ESA-ADB layout by fdir.export. Its module docstring states its semantics; against ours:
# * recall: identical definition (an event is detected if any flagged step lies in it) → equal to round-off;
# * precision: telemeval's is run-based, true alarm runs / all alarm runs, with no false-positive-time
#   correction; ours is TP_e/(TP_e + FP_e)·(1 − t_FP/t_nominal) with TP_e counted over *true events*. Our
#   ``precision_uncorrected`` therefore equals telemeval's exactly unless one alarm run spans several events
#   or one event is hit by several runs (then the counts TP_e and "true alarm runs" differ) — the test
#   asserts equality where that cannot happen and the stated inequality where it does;
# * F0.5 follows from P and R with the same formula.
import telemeval  # noqa: E402 - a test extra (pyproject.toml); imported, never skipped


def _telemeval_scores(y_true, y_pred):
    from fdir.export import to_esa_adb

    tables = to_esa_adb(y_true, y_pred, np.arange(len(y_true), dtype=float))
    inputs = telemeval.build_metric_inputs(tables["labels"], tables["predictions"])
    return telemeval.score_event_wise(inputs, beta=0.5)


def _one_to_one(y_true, y_pred):
    """Every alarm run hits at most one event and every event is hit by at most one alarm run."""
    t_ev = metrics.event_bounds(y_true)
    p_ev = metrics.event_bounds(y_pred)
    # an alarm run hits an event when their step ranges overlap (every step of a run is flagged)
    hits = np.array([[min(b, d) > max(a, c) for c, d in p_ev] for a, b in t_ev], dtype=bool).reshape(
        len(t_ev), len(p_ev))
    return bool(np.all(hits.sum(axis=0) <= 1) and np.all(hits.sum(axis=1) <= 1))


def test_telemeval_oracle_on_the_hand_case():
    tm = _telemeval_scores(Y_TRUE, Y_PRED)
    ev = metrics.eventwise(Y_TRUE, Y_PRED)
    assert tm["total_events"] == ev["n_events"] == 2
    assert tm["event_wise_recall"] == pytest.approx(ev["recall"], abs=EXACT)
    assert tm["event_wise_precision"] == pytest.approx(ev["precision_uncorrected"], abs=EXACT)
    assert tm["false_alarms"] == ev["fp_e"]
    # the ESA correction (1 − t_FP/t_nominal) is ours only: 1 false step of 7 nominal
    assert ev["precision"] == pytest.approx(ev["precision_uncorrected"] * (1 - 1 / 7), abs=EXACT)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.booleans(), min_size=2, max_size=80), st.lists(st.booleans(), min_size=2, max_size=80))
def test_telemeval_oracle_on_random_sequences(a, b):
    n = min(len(a), len(b))
    y_true, y_pred = np.array(a[:n]), np.array(b[:n])
    tm = _telemeval_scores(y_true, y_pred)
    ev = metrics.eventwise(y_true, y_pred)
    assert tm["total_events"] == ev["n_events"]
    if ev["n_events"]:
        assert tm["event_wise_recall"] == pytest.approx(ev["recall"], abs=EXACT)
    assert tm["false_alarms"] == ev["fp_e"]  # alarm runs hitting no event: the same count in both
    if tm["predicted_alarms"]:
        # the whole difference in precision is the true-positive count (see above): both are that count over
        # itself plus the same false-alarm count
        t_a = tm["true_alarms"]
        assert tm["event_wise_precision"] == pytest.approx(t_a / (t_a + ev["fp_e"]), abs=EXACT)
        assert ev["precision_uncorrected"] == pytest.approx(ev["tp_e"] / (ev["tp_e"] + ev["fp_e"]), abs=EXACT)
        if _one_to_one(y_true, y_pred):
            assert t_a == ev["tp_e"]
            assert tm["event_wise_precision"] == pytest.approx(ev["precision_uncorrected"], abs=EXACT)
            assert tm["event_wise_fbeta"] == pytest.approx(
                metrics.f_beta(ev["precision_uncorrected"], ev["recall"], 0.5), abs=EXACT)


def test_esa_adb_export_layout(tmp_path):
    from fdir.export import to_esa_adb, write_esa_adb

    y = np.array([0, 1, 1, 0, 1, 1, 1, 0], dtype=bool)
    run = np.array([0, 0, 0, 0, 0, 1, 1, 1])  # the run boundary splits the second event
    tables = to_esa_adb({"mag": y}, {"mag": y}, np.arange(8.0), run_ids=run)
    lab = tables["labels"]
    assert list(lab.columns) == ["ID", "Channel", "StartTime", "EndTime"]
    assert len(lab) == 3 and list(tables["anomaly_types"]["Length"]) == ["Subsequence", "Point", "Subsequence"]
    assert lab["EndTime"].iloc[0] == "2017-06-20T15:30:16.000000Z"  # inclusive: the last labelled step (t = 2 s)
    out = write_esa_adb(tmp_path / "adb", tables)
    back = telemeval.validate_labels(__import__("pandas").read_csv(out / "labels.csv"))
    assert len(back) == 3
    assert (out / "predictions" / "mag.csv").exists()
    with pytest.raises(ValueError, match="mag"):
        to_esa_adb({"mag": y[:5]}, {"mag": y}, np.arange(8.0))
