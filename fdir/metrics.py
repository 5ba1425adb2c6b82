"""Detection and isolation metrics (DESIGN.md "Metrics"), each defined once.

Inputs are per-step arrays over one run or several runs concatenated: ``y_true`` (N,) bool/int ground-truth
label (1 = anomalous step), ``y_pred`` (N,) bool/int detector decision, ``score`` (N,) float (higher = more
anomalous), ``run_ids`` (N,) optional run identifier (events never cross a run boundary). Times are in
seconds with a step ``dt_s``. No metric point-adjusts (a detection inside an event never marks the whole
event as detected point-wise).

=========================  =============================================================================
metric                     definition
=========================  =============================================================================
point-wise P/R/F1          over steps: ``P = TP/(TP+FP)``, ``R = TP/(TP+FN)``, ``F1 = 2PR/(P+R)``
AUC-PR                     average precision ``Σ_n (R_n − R_{n−1}) P_n`` over score thresholds (the
                           step-wise area under the precision–recall curve, no interpolation)
MCC                        ``(TP·TN − FP·FN)/√((TP+FP)(TP+FN)(TN+FP)(TN+FN))`` (0 if a factor is 0)
event                      a maximal run of consecutive labelled steps (within one run)
event-wise recall          ``R_e = detected events / true events``; an event is detected if at least one
                           of its steps is flagged
event-wise precision       ``P_e = TP_e/(TP_e + FP_e) · (1 − t_FP/t_nominal)`` (ESA anomaly-detection
                           benchmark, Kotowski et al. 2024): ``TP_e`` detected true events, ``FP_e``
                           predicted events (maximal runs of flagged steps) overlapping no true event,
                           ``t_FP`` flagged time outside all events, ``t_nominal`` time outside all events
event-wise F0.5            ``F0.5 = 1.25·P_e·R_e/(0.25·P_e + R_e)``
detection delay            per detected event: time from its first step to its first flagged step (s);
                           summarised by median and 95th percentile
false alarms per hour      predicted events overlapping no true event, per hour of nominal time (on a
                           fault-free run: alarm events per hour of run)
confusion matrix           isolation: rows true target, columns predicted target, over labelled steps
isolation accuracy         steps whose isolated channel set is a non-empty subset of the true one (it names
                           only faulty channels) / steps
channel scores             multi-label: per channel P/R/F1 over steps; exact-match ratio (predicted set =
                           true set), mean Jaccard ``|T ∩ P|/|T ∪ P|`` (1 where both are empty), Hamming loss
                           (wrong channel decisions / (steps × channels))
time to isolate            per event: from its first step to the first step isolated correctly (as above)
wrong-exclusion rate       steps where a recovery excluded something healthy (outside the true channel set)
                           / steps with any exclusion
robust-weight score        ``1 − w`` of a robust-cost estimator (max over sensors): its detector score
=========================  =============================================================================

Isolation targets are channel sets written as class names (:mod:`fdir.labels`: ``"mag"``, ``"torque"``,
``"mag+torque"``, legacy ``"sun_both"``; ``None``/``"nominal"`` the empty set).

Undefined ratios (a zero denominator) are NaN, except MCC (0, the convention of Chicco & Jurman 2020) and
F-scores (0 when either term is 0 — e.g. a detector that never fires has undefined precision and zero
recall — NaN when a term is undefined and the other non-zero).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from fdir.labels import channel_indicator, channel_set

__all__ = [
    "SUN_BOTH",
    "auc_pr",
    "channel_scores",
    "confusion_matrix",
    "detection_delays_s",
    "detection_report",
    "event_bounds",
    "eventwise",
    "f_beta",
    "false_alarms_per_hour",
    "isolation_accuracy",
    "mcc",
    "pointwise",
    "robust_weight_score",
    "time_to_isolate_s",
    "wrong_exclusion_rate",
]

#: The reflection anomaly may target both sun sensors at once (legacy target ``sun_both``).
SUN_BOTH = ("sun_fine", "sun_coarse")


def _bool(a: ArrayLike, name: str) -> NDArray[np.bool_]:
    arr = np.asarray(a)
    if arr.ndim != 1:
        raise ValueError(f"{name}: must be one-dimensional, got shape {arr.shape}")
    return arr.astype(bool)


def _same_length(**arrays: np.ndarray) -> int:
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"lengths differ: {lengths}")
    return next(iter(lengths.values()))


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else float("nan")


def f_beta(precision: float, recall: float, beta: float = 1.0) -> float:
    """``(1 + β²) P R / (β² P + R)``: 0 if either is 0 (a detector that never fires scores 0), else NaN if
    either is undefined (NaN)."""
    if precision == 0 or recall == 0:
        return 0.0
    if not (np.isfinite(precision) and np.isfinite(recall)):
        return float("nan")
    den = beta * beta * precision + recall
    return float((1 + beta * beta) * precision * recall / den) if den > 0 else 0.0


# ---------------------------------------------------------------------------------------------- point-wise
def pointwise(y_true: ArrayLike, y_pred: ArrayLike) -> dict[str, float]:
    """Point-wise precision, recall and F1 over steps.

    Returns
    -------
    dict with ``precision``, ``recall``, ``f1``, ``tp``, ``fp``, ``fn``, ``tn``
    """
    t = _bool(y_true, "y_true")
    p = _bool(y_pred, "y_pred")
    _same_length(y_true=t, y_pred=p)
    tp = int(np.sum(t & p))
    fp = int(np.sum(~t & p))
    fn = int(np.sum(t & ~p))
    tn = int(np.sum(~t & ~p))
    prec = _ratio(tp, tp + fp)
    rec = _ratio(tp, tp + fn)
    return {"precision": prec, "recall": rec, "f1": f_beta(prec, rec, 1.0), "tp": tp, "fp": fp, "fn": fn,
            "tn": tn}


def mcc(y_true: ArrayLike, y_pred: ArrayLike) -> float:
    """Matthews correlation coefficient of binary decisions (0 when a marginal is empty)."""
    c = pointwise(y_true, y_pred)
    tp, fp, fn, tn = (float(c[k]) for k in ("tp", "fp", "fn", "tn"))
    den = (tp + fp) * (tp + fn) * (tn + fp) * (tn + fn)
    return float((tp * tn - fp * fn) / np.sqrt(den)) if den > 0 else 0.0


def auc_pr(y_true: ArrayLike, score: ArrayLike) -> float:
    """Area under the precision–recall curve as average precision ``Σ (R_n − R_{n−1}) P_n``.

    Thresholds are every distinct score (ties flagged together); NaN if there are no positive steps.
    Non-finite scores rank lowest (never flagged before a finite one).
    """
    t = _bool(y_true, "y_true")
    s = np.asarray(score, dtype=float)
    _same_length(y_true=t, score=s)
    n_pos = int(t.sum())
    if n_pos == 0:
        return float("nan")
    s = np.where(np.isfinite(s), s, -np.inf)
    order = np.argsort(-s, kind="mergesort")
    s_sorted = s[order]
    t_sorted = t[order]
    tp = np.cumsum(t_sorted)
    fp = np.cumsum(~t_sorted)
    last = np.r_[np.flatnonzero(s_sorted[1:] != s_sorted[:-1]), len(s_sorted) - 1]  # end of each tie group
    tp, fp = tp[last], fp[last]
    precision = tp / (tp + fp)
    recall = tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


# ---------------------------------------------------------------------------------------------- events
def event_bounds(labels: ArrayLike, run_ids: ArrayLike | None = None) -> NDArray[np.int64]:
    """Maximal runs of consecutive set steps: array (n_events, 2) of ``[start, stop)`` indices.

    With ``run_ids`` (N,), a run boundary also ends an event.
    """
    x = _bool(labels, "labels")
    n = len(x)
    if n == 0:
        return np.zeros((0, 2), dtype=np.int64)
    cut = np.zeros(n + 1, dtype=bool)  # cut[i]: a boundary between step i-1 and step i
    cut[0] = cut[n] = True
    if run_ids is not None:
        r = np.asarray(run_ids)
        _same_length(labels=x, run_ids=r)
        cut[1:n] |= r[1:] != r[:-1]
    prev = np.r_[False, x[:-1]] & ~cut[:n]
    nxt = np.r_[x[1:], False] & ~cut[1:]
    starts = np.flatnonzero(x & ~prev)
    ends = np.flatnonzero(x & ~nxt) + 1
    return np.stack([starts, ends], axis=1).astype(np.int64)


def eventwise(y_true: ArrayLike, y_pred: ArrayLike, dt_s: float = 1.0,
              run_ids: ArrayLike | None = None) -> dict[str, float]:
    """Event-wise precision (corrected for false-positive time), recall and F0.5 (ESA benchmark).

    Parameters
    ----------
    y_true, y_pred : array_like (N,) of bool
    dt_s : float
        Step (s), for ``t_FP`` and ``t_nominal``.
    run_ids : array_like (N,) or None
        Events (true and predicted) end at run boundaries.

    Returns
    -------
    dict with ``precision``, ``recall``, ``f05``, ``tp_e``, ``fp_e``, ``n_events``, ``t_fp_s``,
    ``t_nominal_s``, ``precision_uncorrected``
    """
    t = _bool(y_true, "y_true")
    p = _bool(y_pred, "y_pred")
    _same_length(y_true=t, y_pred=p)
    true_ev = event_bounds(t, run_ids)
    pred_ev = event_bounds(p, run_ids)
    cp = np.r_[0, np.cumsum(p)]
    ct = np.r_[0, np.cumsum(t)]
    tp_e = int(sum(cp[b] - cp[a] > 0 for a, b in true_ev))
    fp_e = int(sum(ct[b] - ct[a] == 0 for a, b in pred_ev))
    t_fp = float(np.sum(p & ~t)) * dt_s
    t_nom = float(np.sum(~t)) * dt_s
    prec_raw = _ratio(tp_e, tp_e + fp_e)
    corr = 1.0 - t_fp / t_nom if t_nom > 0 else 1.0
    prec = prec_raw * corr
    rec = _ratio(tp_e, len(true_ev))
    return {"precision": prec, "recall": rec, "f05": f_beta(prec, rec, 0.5), "tp_e": tp_e, "fp_e": fp_e,
            "n_events": len(true_ev), "t_fp_s": t_fp, "t_nominal_s": t_nom,
            "precision_uncorrected": prec_raw}


def detection_delays_s(y_true: ArrayLike, y_pred: ArrayLike, dt_s: float = 1.0,
                       run_ids: ArrayLike | None = None) -> NDArray[np.float64]:
    """Per detected true event, the time from its first step to its first flagged step (s); missed events
    are left out (they count in the event-wise recall)."""
    t = _bool(y_true, "y_true")
    p = _bool(y_pred, "y_pred")
    _same_length(y_true=t, y_pred=p)
    out = []
    for a, b in event_bounds(t, run_ids):
        hit = np.flatnonzero(p[a:b])
        if hit.size:
            out.append(hit[0] * dt_s)
    return np.asarray(out, dtype=float)


def false_alarms_per_hour(y_pred: ArrayLike, dt_s: float = 1.0, y_true: ArrayLike | None = None,
                          run_ids: ArrayLike | None = None) -> float:
    """Alarm events overlapping no true event, per hour of nominal time.

    On a fault-free run (``y_true`` None or all zero) every alarm event is false and the time is the run's.
    """
    p = _bool(y_pred, "y_pred")
    t = np.zeros_like(p) if y_true is None else _bool(y_true, "y_true")
    _same_length(y_true=t, y_pred=p)
    ct = np.r_[0, np.cumsum(t)]
    n_false = sum(ct[b] - ct[a] == 0 for a, b in event_bounds(p, run_ids))
    hours = float(np.sum(~t)) * dt_s / 3600.0
    return _ratio(n_false, hours)


def detection_report(y_true: ArrayLike, y_pred: ArrayLike, score: ArrayLike | None = None, dt_s: float = 1.0,
                     run_ids: ArrayLike | None = None) -> dict[str, float]:
    """Every detection metric of this module in one flat dict (what a study table row records)."""
    pw = pointwise(y_true, y_pred)
    ev = eventwise(y_true, y_pred, dt_s, run_ids)
    d = detection_delays_s(y_true, y_pred, dt_s, run_ids)
    return {
        "precision": pw["precision"], "recall": pw["recall"], "f1": pw["f1"],
        "mcc": mcc(y_true, y_pred),
        "auc_pr": auc_pr(y_true, score) if score is not None else float("nan"),
        "precision_e": ev["precision"], "recall_e": ev["recall"], "f05_e": ev["f05"],
        "n_events": ev["n_events"],
        "delay_median_s": float(np.median(d)) if d.size else float("nan"),
        "delay_p95_s": float(np.percentile(d, 95)) if d.size else float("nan"),
        "false_alarms_per_h": false_alarms_per_hour(y_pred, dt_s, y_true, run_ids),
    }


# ---------------------------------------------------------------------------------------------- isolation
def confusion_matrix(target_true: Sequence[Any], target_pred: Sequence[Any],
                     labels: Sequence[str] | None = None) -> pd.DataFrame:
    """Isolation confusion matrix: rows true target, columns predicted target (counts of steps).

    ``None`` predictions are shown as ``"none"``. ``labels`` fixes the row/column order (default: sorted
    union of what occurs).
    """
    tt = np.asarray(["none" if v is None else str(v) for v in target_true], dtype=object)
    tp = np.asarray(["none" if v is None else str(v) for v in target_pred], dtype=object)
    _same_length(target_true=tt, target_pred=tp)
    names = list(labels) if labels is not None else sorted(set(tt) | set(tp))
    index = {n: i for i, n in enumerate(names)}
    m = np.zeros((len(names), len(names)), dtype=np.int64)
    for a, b in zip(tt, tp, strict=True):
        if a in index and b in index:
            m[index[a], index[b]] += 1
    return pd.DataFrame(m, index=pd.Index(names, name="true"), columns=pd.Index(names, name="predicted"))


def _correct(true: str, pred: str | None) -> bool:
    """The predicted channel set is non-empty and names only faulty channels (``sun_both``: either counts)."""
    p = set(channel_set(pred))
    return bool(p) and p <= set(channel_set(true))


def isolation_accuracy(target_true: Sequence[Any], target_pred: Sequence[Any]) -> float:
    """Fraction of steps whose isolated channel set is a non-empty subset of the true one (``sun_both``:
    either sun sensor counts; ``"mag+torque"``: ``mag``, ``torque`` or both)."""
    pairs = list(zip(target_true, target_pred, strict=True))
    if not pairs:
        return float("nan")
    return float(np.mean([_correct(str(a), None if b is None else str(b)) for a, b in pairs]))


def time_to_isolate_s(y_true: ArrayLike, target_true: Sequence[Any], target_pred: Sequence[Any],
                      dt_s: float = 1.0, run_ids: ArrayLike | None = None) -> NDArray[np.float64]:
    """Per true event: time from its first step to the first step isolated as its true target (s);
    ``inf`` if that never happens inside the event."""
    t = _bool(y_true, "y_true")
    tt = list(target_true)
    tp = list(target_pred)
    _same_length(y_true=t, target_true=np.empty(len(tt)), target_pred=np.empty(len(tp)))
    out = []
    for a, b in event_bounds(t, run_ids):
        hit = [i for i in range(a, b) if _correct(str(tt[i]), None if tp[i] is None else str(tp[i]))]
        out.append((hit[0] - a) * dt_s if hit else np.inf)
    return np.asarray(out, dtype=float)


def wrong_exclusion_rate(excluded: Sequence[Sequence[str]], target_true: Sequence[Any]) -> float:
    """Fraction of the steps with any exclusion where a healthy sensor or actuator was excluded.

    Parameters
    ----------
    excluded : sequence (N,) of sequences of str
        What the recovery excluded at each step (direction sensors, wheels).
    target_true : sequence (N,)
        True faulty target per step (``"nominal"`` or ``None`` on fault-free steps).
    """
    n_excl = 0
    n_wrong = 0
    for ex, tt in zip(excluded, target_true, strict=True):
        if not ex:
            continue
        n_excl += 1
        faulty = set(channel_set(None if tt is None else str(tt)))
        if any(e not in faulty for e in ex):
            n_wrong += 1
    return _ratio(n_wrong, n_excl)


def channel_scores(target_true: Sequence[Any], target_pred: Sequence[Any],
                   channels: Sequence[str] | None = None) -> dict[str, Any]:
    """Multi-label isolation scores of channel sets (module docstring, "channel scores").

    Parameters
    ----------
    target_true, target_pred : sequence (N,) of class names or None
    channels : sequence of str or None
        Channels scored (default: every channel that occurs in either, in canonical order).

    Returns
    -------
    dict with ``exact_match``, ``jaccard``, ``hamming_loss`` (floats) and ``per_channel`` (DataFrame indexed by
    channel: ``precision``, ``recall``, ``f1``, ``support`` = true steps)
    """
    tt = [None if v is None else str(v) for v in target_true]
    tp = [None if v is None else str(v) for v in target_pred]
    _same_length(target_true=np.empty(len(tt)), target_pred=np.empty(len(tp)))
    if channels is None:
        seen = {c for v in (*tt, *tp) for c in channel_set(v)}
        channels = list(channel_set("+".join(sorted(seen)))) if seen else []
    T = channel_indicator(tt, channels)
    P = channel_indicator(tp, channels)
    n = len(tt)
    inter = (T & P).sum(axis=1)
    union = (T | P).sum(axis=1)
    rows = []
    for j, c in enumerate(channels):
        pw = pointwise(T[:, j], P[:, j])
        rows.append({"channel": c, "precision": pw["precision"], "recall": pw["recall"], "f1": pw["f1"],
                     "support": int(T[:, j].sum())})
    per = pd.DataFrame(rows, columns=["channel", "precision", "recall", "f1", "support"]).set_index("channel")
    return {
        "exact_match": float(np.mean((T == P).all(axis=1))) if n else float("nan"),
        "jaccard": float(np.mean(np.where(union > 0, inter / np.maximum(union, 1), 1.0))) if n else float("nan"),
        "hamming_loss": float(np.mean(T != P)) if n and len(channels) else float("nan"),
        "per_channel": per,
    }


def robust_weight_score(weights: Mapping[str, ArrayLike]) -> NDArray[np.float64]:
    """Detector score of a robust-cost estimator: ``max over sensors of (1 − w)`` per step.

    Parameters
    ----------
    weights : mapping sensor -> array (N,)
        Robust weights in [0, 1] (NaN where a sensor was not used: it contributes 0).
    """
    arrs = [np.asarray(w, dtype=float) for w in weights.values()]
    if not arrs:
        raise ValueError("weights: no sensors")
    stack = np.stack(arrs, axis=0)
    return np.max(np.where(np.isfinite(stack), 1.0 - stack, 0.0), axis=0)
