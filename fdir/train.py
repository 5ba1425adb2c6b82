"""``python -m fdir.train``: fit detectors and isolators on the training database, score them, save them.

Split: with several training seeds, the runs of the last seed are the test set; with one, every third
anomalous run (in run-id order) and none of the nominal run. Learned components read the
estimator-independent features by default (``--features independent``: raw vectors, DMD, LOF — the thesis's
features, scored in one batch per run inside a replay) or every feature (``--features all``, adds the
innovations: per-step cost inside the loop). The χ² gate and the model-based isolators read the innovation
columns they need. Each model is saved with its feature definition and the database's data hash
(:mod:`fdir.persistence`); ``report.csv`` and ``report.md`` hold the test-set metrics (:mod:`fdir.metrics`)
and the fit times.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fdir import metrics
from fdir.dataset import Dataset, load
from fdir.persistence import save_model
from fdir.registry import DETECTORS, ISOLATORS

__all__ = ["DEFAULT_DETECTORS", "DEFAULT_ISOLATORS", "MODEL_BASED", "fit_component", "split", "train"]

DEFAULT_DETECTORS: tuple[str, ...] = ("chi2", "chi2-window", "iforest", "eif", "lof", "ocsvm", "dt-5", "dt-10",
                                      "dt-20", "dt-100", "rf", "svm")
DEFAULT_ISOLATORS: tuple[str, ...] = ("dt", "rf", "svm", "largest-nis", "solution-separation")
#: Components that choose their own (innovation) columns.
MODEL_BASED = frozenset({"chi2", "chi2-window", "largest-nis", "solution-separation"})
#: Training rows per model at most (class-stratified seeded subsample of the training split): a random forest
#: of 100 trees fits 50,000 rows × 72 features in ~30 s per core.
DEFAULT_MAX_ROWS = 50_000


def split(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """Row masks (train, test) of the database (see the module docstring)."""
    f = ds.frame
    seeds = sorted(f["seed"].unique())
    if len(seeds) > 1:
        test = (f["seed"] == seeds[-1]).to_numpy()
        return ~test, test
    runs = [r["run_id"] for r in ds.manifest["runs"] if r["anomaly"] != "nominal"]
    held = set(sorted(runs)[2::3])
    test = f["run_id"].isin(held).to_numpy()
    return ~test, test


def _columns_for(name: str, ds: Dataset, features: str) -> Any:
    if name in MODEL_BASED:
        return None
    if features == "all":
        return list(ds.feature_columns)
    if features != "independent":
        raise ValueError(f"features: 'independent' or 'all', got {features!r}")
    mask = ds.extractor.independent_mask()
    return [c for c, m in zip(ds.extractor.names_, mask, strict=True) if m]


def _subsample_rows(y: np.ndarray, n_max: int, seed: int) -> np.ndarray:
    from fdir.detectors import _subsample

    return _subsample(y, n_max, np.random.default_rng(seed))


def fit_component(kind: str, name: str, ds: Dataset, rows: np.ndarray, features: str = "independent",
                  max_rows: int = DEFAULT_MAX_ROWS, random_state: int = 0, n_jobs: int = 1,
                  **params: Any) -> tuple[Any, float]:
    """A fitted detector/isolator of registry ``name`` on the dataset rows ``rows`` (bool mask); fit time (s).

    The component is fitted on the full feature layout of the extractor (``columns`` selects), and records
    the extractor's feature hash and the database's data hash.
    """
    reg = DETECTORS if kind == "detector" else ISOLATORS
    cols = _columns_for(name, ds, features)
    kw: dict[str, Any] = dict(params)
    if cols is not None:
        kw["columns"] = cols
    comp = reg[name](**kw)
    params_all = comp.get_params(deep=True)  # a meta-detector's model parameters are ``estimator__*``
    if "random_state" in params_all:
        comp.set_params(random_state=random_state)
    jobs = {k: n_jobs for k in params_all if k == "n_jobs" or k.endswith("__n_jobs")}
    if jobs:
        comp.set_params(**jobs)
    f = ds.frame[rows]
    y_bin = f["label"].to_numpy(dtype=np.int64)
    idx = _subsample_rows(f["target"].to_numpy(dtype=str) if kind == "isolator" else y_bin, max_rows,
                          random_state)
    X = f.iloc[idx][ds.feature_columns]
    y = f["target"].to_numpy(dtype=object)[idx] if kind == "isolator" else y_bin[idx]
    t0 = time.perf_counter()
    comp.fit(X, y)
    dt = time.perf_counter() - t0
    comp.feature_hash_ = ds.feature_hash
    comp.data_hash_ = ds.data_hash
    return comp, dt


def _score_detector(det: Any, f: pd.DataFrame, cols: list[str]) -> dict[str, float]:
    X = f[cols]
    pred = det.predict(X)
    try:
        score = det.score_samples(X)
    except AttributeError:
        score = None
    rep = metrics.detection_report(f["label"].to_numpy(), pred, score, dt_s=1.0, run_ids=f["run_id"].to_numpy())
    nominal_runs = f["anomaly"].groupby(f["run_id"]).transform(lambda s: (s == "nominal").all()).to_numpy()
    if nominal_runs.any():
        g = f[nominal_runs]
        rep["false_alarms_per_h_fault_free"] = metrics.false_alarms_per_hour(
            pred[nominal_runs], 1.0, None, g["run_id"].to_numpy())
    return rep


def train(data: str | Path, out: str | Path, detectors: Sequence[str] = DEFAULT_DETECTORS,
          isolators: Sequence[str] = DEFAULT_ISOLATORS, features: str = "independent",
          max_rows: int = DEFAULT_MAX_ROWS, random_state: int = 0, n_jobs: int = 1,
          verbose: bool = True) -> pd.DataFrame:
    """Fit, score and save every component; returns the report (one row per component)."""
    ds = load(data)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tr, te = split(ds)
    f_te = ds.frame[te]
    rows = []
    for name in detectors:
        if name == "eif":
            try:
                from fdir.detectors import import_isotree

                import_isotree()
            except ImportError as exc:
                if verbose:
                    print(f"skip eif: {exc}")
                continue
        det, t_fit = fit_component("detector", name, ds, tr, features, max_rows, random_state, n_jobs)
        rep = _score_detector(det, f_te, ds.feature_columns) if te.any() else {}
        save_model(det, out / f"detector-{name}.joblib", ds.extractor, name, ds.data_hash, rep)
        rows.append({"kind": "detector", "name": name, "fit_s": t_fit, **rep})
        if verbose:
            print(f"detector {name:12s} fit {t_fit:7.2f} s  F0.5_e {rep.get('f05_e', float('nan')):.3f}  "
                  f"F1 {rep.get('f1', float('nan')):.3f}  AUC-PR {rep.get('auc_pr', float('nan')):.3f}")
    anom_te = f_te[f_te["label"] == 1]
    for name in isolators:
        iso, t_fit = fit_component("isolator", name, ds, tr & (ds.frame["label"] == 1).to_numpy()
                                   if name not in MODEL_BASED else tr, features, max_rows, random_state, n_jobs)
        rep: dict[str, Any] = {}
        if len(anom_te):
            pred = iso.predict(anom_te[ds.feature_columns])
            truth = anom_te["target"].to_numpy(dtype=object)
            rep["isolation_accuracy"] = metrics.isolation_accuracy(list(truth), list(pred))
            sens = np.isin(truth, ["sun_fine", "sun_coarse", "sun_both", "nadir", "mag"])
            if sens.any():
                # on the steps whose fault is in a direction sensor (what the model-based isolators can name)
                rep["isolation_accuracy_sensors"] = metrics.isolation_accuracy(list(truth[sens]), list(pred[sens]))
        save_model(iso, out / f"isolator-{name}.joblib", ds.extractor, name, ds.data_hash, rep)
        rows.append({"kind": "isolator", "name": name, "fit_s": t_fit, **rep})
        if verbose:
            print(f"isolator {name:20s} fit {t_fit:7.2f} s  accuracy {rep.get('isolation_accuracy', float('nan')):.3f}"
                  f"  (sensor faults {rep.get('isolation_accuracy_sensors', float('nan')):.3f})")
    report = pd.DataFrame(rows)
    report.to_csv(out / "report.csv", index=False)
    (out / "report.md").write_text(_markdown(report, ds))
    return report


def _markdown(report: pd.DataFrame, ds: Dataset) -> str:
    lines = [f"# FDIR models on database {ds.data_hash} (features {ds.feature_hash})", ""]
    cols = [c for c in ("kind", "name", "fit_s", "f05_e", "precision_e", "recall_e", "f1", "auc_pr", "mcc",
                        "delay_median_s", "false_alarms_per_h", "false_alarms_per_h_fault_free",
                        "isolation_accuracy", "isolation_accuracy_sensors") if c in report.columns]
    lines.append("| " + " | ".join(cols) + " |")
    lines.append("|" + "---|" * len(cols))
    for _, r in report.iterrows():
        cells = [f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> pd.DataFrame:
    p = argparse.ArgumentParser(prog="python -m fdir.train", description=__doc__.splitlines()[0])
    p.add_argument("--data", default="out/fdir/dataset", help="database directory (default %(default)s)")
    p.add_argument("--out", default="out/fdir/models", help="model directory (default %(default)s)")
    p.add_argument("--detectors", nargs="+", default=list(DEFAULT_DETECTORS))
    p.add_argument("--isolators", nargs="+", default=list(DEFAULT_ISOLATORS))
    p.add_argument("--features", choices=("independent", "all"), default="independent")
    p.add_argument("--max-rows", type=int, default=DEFAULT_MAX_ROWS, help="training rows per model at most "
                   "(default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random_state of every model")
    p.add_argument("--n-jobs", type=int, default=2, help="threads of the random forests (default 2)")
    a = p.parse_args(argv)
    return train(a.data, a.out, a.detectors, a.isolators, a.features, a.max_rows, a.seed, a.n_jobs)


if __name__ == "__main__":
    main()
