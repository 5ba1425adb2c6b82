"""Detections and labels in the ESA anomaly-detection benchmark layout (ESA-ADB, Kotowski et al. 2024).

So a detector of this testbed can be scored by the community's tools (ESA-ADB's evaluator, ``telemeval``):

* ``labels.csv`` — one row per labelled event and channel: ``ID, Channel, StartTime, EndTime`` (UTC ISO 8601,
  ``EndTime`` inclusive: the time of the event's last labelled step);
* ``anomaly_types.csv`` — ``ID, Category, Dimensionality, Locality, Length`` per event (``Category`` =
  "Anomaly", ``Dimensionality`` "Univariate"/"Multivariate" by the number of channels of the event ID,
  ``Locality`` "Local", ``Length`` "Point" for one step, else "Subsequence");
* ``predictions/<channel>.csv`` — ``Timestamp, Score`` per step (binary detections, or a continuous score
  with a threshold given to the evaluator).

Events are the maximal runs of labelled steps of :func:`fdir.metrics.event_bounds` (they end at run boundaries,
whose runs get separate time ranges: run ``r`` is placed at ``epoch + r·run_gap_s``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from fdir.metrics import event_bounds

__all__ = ["to_esa_adb", "write_esa_adb"]

DEFAULT_EPOCH = "2017-06-20T15:30:14"  # the thesis preset's epoch (SCENARIO.md)


def _times(t_s: np.ndarray, epoch_utc: str, run_ids: np.ndarray | None, run_gap_s: float) -> pd.DatetimeIndex:
    off = np.asarray(t_s, dtype=float).copy()
    if run_ids is not None:
        _, idx = np.unique(run_ids, return_inverse=True)
        off = off + idx * run_gap_s
    return pd.Timestamp(epoch_utc) + pd.to_timedelta(np.round(off * 1e6).astype(np.int64), unit="us")


def to_esa_adb(labels: Mapping[str, ArrayLike] | ArrayLike, predictions: Mapping[str, ArrayLike] | ArrayLike,
               t_s: ArrayLike, epoch_utc: str = DEFAULT_EPOCH, run_ids: ArrayLike | None = None,
               run_gap_s: float = 1e6, channel: str = "attitude") -> dict[str, object]:
    """Labels and detections as ESA-ADB tables.

    Parameters
    ----------
    labels : mapping channel → (N,) bool, or (N,) bool
        Ground-truth labels per channel (e.g. per anomaly target ``"mag"``, ``"sun_fine"``); a plain array is
        one channel named ``channel``.
    predictions : mapping channel → (N,) bool/float, or (N,)
        Detections (or scores) per channel, the same channels (or one ``channel``).
    t_s : array_like (N,)
        Step times (s since ``epoch_utc``).
    run_ids : array_like (N,) or None
        Run of each step (several runs concatenated): events end at run boundaries, runs are spaced
        ``run_gap_s`` apart in time.

    Returns
    -------
    dict with ``labels`` (DataFrame), ``anomaly_types`` (DataFrame), ``predictions`` (dict channel →
    DataFrame ``Timestamp, Score``).
    """
    lab = dict(labels) if isinstance(labels, Mapping) else {channel: labels}
    pred = dict(predictions) if isinstance(predictions, Mapping) else {channel: predictions}
    t = np.asarray(t_s, dtype=float)
    n = t.shape[0]
    r = None if run_ids is None else np.asarray(run_ids)
    for name, arr in (*lab.items(), *pred.items()):
        if np.asarray(arr).shape != (n,):
            raise ValueError(f"{name}: expected shape ({n},) like t_s, got {np.asarray(arr).shape}")
    if r is not None and r.shape != (n,):
        raise ValueError(f"run_ids: expected shape ({n},), got {r.shape}")
    times = _times(t, epoch_utc, r, run_gap_s)
    iso = times.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    rows = []
    n_channels: dict[str, int] = {}
    for ch, y in lab.items():
        for i, (a, b) in enumerate(event_bounds(np.asarray(y, dtype=bool), r)):
            eid = f"id_{ch}_{i}"
            rows.append({"ID": eid, "Channel": ch, "StartTime": iso[a], "EndTime": iso[b - 1], "_len": b - a})
            n_channels[eid] = n_channels.get(eid, 0) + 1
    labels_df = pd.DataFrame(rows, columns=["ID", "Channel", "StartTime", "EndTime", "_len"])
    types = pd.DataFrame({
        "ID": labels_df["ID"], "Category": "Anomaly",
        "Dimensionality": ["Multivariate" if n_channels[i] > 1 else "Univariate" for i in labels_df["ID"]],
        "Locality": "Local", "Length": np.where(labels_df["_len"] == 1, "Point", "Subsequence")})
    preds = {ch: pd.DataFrame({"Timestamp": iso, "Score": np.asarray(p).astype(float) if np.asarray(p).dtype.kind == "f"
                               else np.asarray(p).astype(np.uint8)}) for ch, p in pred.items()}
    return {"labels": labels_df.drop(columns="_len"), "anomaly_types": types, "predictions": preds}


def write_esa_adb(out_dir: str | Path, tables: Mapping[str, object]) -> Path:
    """Write the tables of :func:`to_esa_adb` as ``labels.csv``, ``anomaly_types.csv`` and
    ``predictions/<channel>.csv`` under ``out_dir`` (created); returns it."""
    out = Path(out_dir)
    (out / "predictions").mkdir(parents=True, exist_ok=True)
    tables["labels"].to_csv(out / "labels.csv", index=False)  # type: ignore[union-attr]
    tables["anomaly_types"].to_csv(out / "anomaly_types.csv", index=False)  # type: ignore[union-attr]
    for ch, df in tables["predictions"].items():  # type: ignore[union-attr]
        df.to_csv(out / "predictions" / f"{ch}.csv", index=False)
    return out
