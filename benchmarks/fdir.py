"""FDIR speed: fit time and per-step cost of every detector and isolator, feature and pipeline costs.

``python -m benchmarks.fdir [--data DIR] [--no-write]`` — on the default training database (built first with
``python -m fdir.build_dataset`` defaults if ``DIR`` has none): for each registered detector and isolator the
fit time on the training split (:func:`fdir.train.split`, the ``fdir.train`` defaults), the online per-step
cost of ``update(x, k)`` (median over 2,000 rows, the path a closed loop or an estimator-dependent feature
takes) and the batch cost per row of one ``predict`` call over a run (the replay shortcut); then the online
cost per step of each feature block and of whole pipelines over one orbit of the preset. Writes the
figures into ``docs/benchmarks.md`` under ``## FDIR`` (only that section).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import pandas as pd

from benchmarks.docs_section import write_section

N_ONLINE = 2000  # rows timed one by one per component
DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"


def _median_us(f, rows, ks) -> float:
    t = np.empty(len(rows))
    clock = time.perf_counter
    for i, (x, k) in enumerate(zip(rows, ks, strict=True)):
        t0 = clock()
        f(x, k)
        t[i] = clock() - t0
    return float(np.median(t) * 1e6)


def components(ds, n_online: int = N_ONLINE) -> pd.DataFrame:
    """Fit time, online per-step cost and batch cost per row of every registered detector and isolator."""
    from fdir.labels import step_labels  # noqa: F401  (registry import order)
    from fdir.registry import DETECTORS, ISOLATORS, REFERENCE
    from fdir.train import MODEL_BASED, fit_component, split

    tr, te = split(ds)
    rng = np.random.default_rng(0)
    test_rows = np.flatnonzero(te) if te.any() else np.arange(len(ds.frame))
    pick = np.sort(rng.choice(test_rows, min(n_online, len(test_rows)), replace=False))
    X_all = ds.frame[ds.feature_columns]
    X_on = X_all.to_numpy(dtype=float)[pick]
    run0 = ds.frame["run_id"].iloc[test_rows[0]]
    one_run = ds.frame[ds.frame["run_id"] == run0]
    out = []
    for kind, reg in (("detector", DETECTORS), ("isolator", ISOLATORS)):
        for name in reg:
            if name == "eif":
                try:
                    import isotree  # noqa: F401
                except ImportError:
                    out.append({"kind": kind, "name": name, "note": "isotree not installed"})
                    continue
            if name in REFERENCE:
                n = len(ds.frame)
                truth = ds.frame["label"].to_numpy() if kind == "detector" else ds.frame["target"].to_numpy()
                comp = reg[name](truth)
                t0 = time.perf_counter()
                comp.fit(X_all.iloc[:10])
                fit_s = time.perf_counter() - t0
                del n
            else:
                rows = tr if (kind == "detector" or name in MODEL_BASED) else tr & (ds.frame["label"] == 1).to_numpy()
                comp, fit_s = fit_component(kind, name, ds, rows)
            online = _median_us(comp.update, X_on, pick)
            Xr = one_run[ds.feature_columns] if not comp.is_oracle else one_run
            t0 = time.perf_counter()
            comp.predict(Xr)
            batch = (time.perf_counter() - t0) / len(one_run) * 1e6
            out.append({"kind": kind, "name": name, "fit_s": fit_s, "online_us_per_step": online,
                        "batch_us_per_row": batch, "columns": len(getattr(comp, "columns_in_", []))})
            print(f"{kind:8s} {name:20s} fit {fit_s:8.2f} s  online {online:9.1f} µs/step  batch {batch:8.2f} µs/row")
    return pd.DataFrame(out)


def feature_costs(ds) -> pd.DataFrame:
    """Online cost per step of each feature block of the database's extractor over one orbit of the preset."""
    import estimators
    from fdir.features import RunData, StepInputs
    from testbed.interfaces import Controls, Estimate
    from testbed.scenario import Scenario
    from testbed.simulator import simulate

    tel = simulate(Scenario(seed=1))
    hist = estimators.run(tel, estimators.make("mekf"), np.random.default_rng(0))
    fx = ds.extractor.copy()
    ests = [Estimate(hist.q_bo[i], hist.omega_bi_b[i], hist.P[i]) for i in range(hist.n_steps)]
    meas = [tel.measurements(k) for k in range(tel.n_steps)]
    ctrls = [Controls(np.zeros(3), np.zeros(3), np.zeros(3))] + [tel.controls(k) for k in range(tel.n_steps - 1)]
    fx.reset()
    per_block = {b.name: np.empty(tel.n_steps) for b in fx.blocks}
    out = np.empty(fx.n_features)
    clock = time.perf_counter
    for k in range(tel.n_steps):
        inp = StepInputs(k, meas[k], ctrls[k], ests[k - 1] if k else None, float(hist.t_s[k - 1]) if k else None)
        for b, sl in zip(fx.blocks, fx.slices_, strict=True):
            t0 = clock()
            out[sl] = b.update(inp, out[: sl.start])
            per_block[b.name][k] = clock() - t0
    t0 = clock()
    fx.transform(RunData(tel, hist))
    batch = (clock() - t0) / tel.n_steps * 1e6
    rows = [{"block": n, "online_us_per_step": float(np.median(v) * 1e6)} for n, v in per_block.items()]
    rows.append({"block": "all (batch transform)", "online_us_per_step": batch})
    for r in rows:
        print(f"feature {r['block']:24s} {r['online_us_per_step']:9.1f} µs/step")
    return pd.DataFrame(rows)


def pipeline_costs(ds) -> pd.DataFrame:
    """Whole pipelines over one orbit: the FDIR part per step (median) and the whole replay."""
    import estimators
    import fdir
    from fdir.features import default_extractor
    from fdir.recovery import Ignore
    from fdir.registry import DETECTORS, ISOLATORS
    from fdir.train import fit_component, split
    from testbed.scenario import Scenario
    from testbed.simulator import simulate

    tel = simulate(Scenario(seed=2))
    tr, _ = split(ds)
    dt5, _ = fit_component("detector", "dt-5", ds, tr)
    rf_iso, _ = fit_component("isolator", "rf", ds, tr & (ds.frame["label"] == 1).to_numpy())
    chi2, _ = fit_component("detector", "chi2-window", ds, tr)
    ss, _ = fit_component("isolator", "solution-separation", ds, tr)
    lab, tgt, _ = fdir.step_labels(tel)
    del DETECTORS, ISOLATORS, default_extractor
    cases = {
        "MEKF alone": None,
        "chi2-window + solution-separation + ignore (online)": (chi2, ss, False),
        "dt-5 + rf + ignore (replay shortcut)": (dt5, rf_iso, True),
        "dt-5 + rf + ignore (online every step)": (dt5, rf_iso, False),
    }
    rows = []
    for name, spec in cases.items():
        est = estimators.make("mekf")
        t0 = time.perf_counter()
        if spec is None:
            h = estimators.run(tel, est, np.random.default_rng(0))
            fd = None
        else:
            det, iso, prep = spec
            h, fd = fdir.run(tel, fdir.Pipeline(det, iso, Ignore(), est, features=ds.extractor),
                             np.random.default_rng(0), prepare=prep)
        wall = time.perf_counter() - t0
        rows.append({"pipeline": name, "replay_s_per_orbit": wall,
                     "fdir_us_per_step": float(np.median(fd.fdir_s) * 1e6) if fd is not None else 0.0,
                     "step_us": float(np.median(h.cpu_s) * 1e6)})
        print(f"pipeline {name:55s} {wall:6.2f} s/orbit")
    del lab, tgt
    return pd.DataFrame(rows)


def _table(df: pd.DataFrame, cols: list[str], fmt: dict[str, str]) -> str:
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---:" if c in fmt else "---" for c in cols) + "|"]
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r.get(c)
            if c in fmt and isinstance(v, float | int) and np.isfinite(v):
                cells.append(format(v, fmt[c]))
            else:
                cells.append("" if v is None or (isinstance(v, float) and not np.isfinite(v)) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_fdir_section(comp: pd.DataFrame, feat: pd.DataFrame, pipe: pd.DataFrame, ds, path: Path = DOC) -> None:
    """Replace (or append) the ``## FDIR`` section of docs/benchmarks.md."""
    import numpy
    import sklearn

    from fdir.train import DEFAULT_MAX_ROWS

    n_runs = len(ds.manifest["runs"])
    head = (f"`python -m benchmarks.fdir` — on the default training database ({n_runs} runs, {len(ds.frame):,} rows, "
            f"{len(ds.feature_columns)} features; data hash `{ds.data_hash}`), {platform.machine()}, "
            f"{os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {numpy.__version__}, "
            f"scikit-learn {sklearn.__version__}. Fit: on the training split of `fdir.train` (its defaults: at most "
            f"{DEFAULT_MAX_ROWS:,} rows per model, class-stratified; isolators on the anomalous rows; forests on one "
            f"thread). Online: median wall time of one "
            f"`update(x, k)` (compiled trees, LOF and isolation forest; sklearn on one row otherwise). Batch: one "
            f"`predict` over a run, per row (what a replay pays with `Pipeline.prepare`).")
    comp = comp.copy()
    cols = ["kind", "name", "fit_s", "online_us_per_step", "batch_us_per_row"]
    if "note" in comp.columns:
        cols.append("note")
    body = [
        head, "",
        _table(comp.rename(columns={}), cols,
               {"fit_s": ".2f", "online_us_per_step": ".1f", "batch_us_per_row": ".2f"}), "",
        "Feature blocks online, per step (median over one orbit; the last row: the batch transform of all blocks, "
        "per step):", "",
        _table(feat, ["block", "online_us_per_step"], {"online_us_per_step": ".1f"}), "",
        "Pipelines over one orbit (5,671 steps) with the MEKF: wall time of the replay (`fdir.run`, including the "
        "batch shortcut's one-off work), and the medians per step of the FDIR part (features, detection, isolation, "
        "recovery) and of the whole step (FDIR + estimator, CPU time):", "",
        _table(pipe, ["pipeline", "replay_s_per_orbit", "fdir_us_per_step", "step_us"],
               {"replay_s_per_orbit": ".2f", "fdir_us_per_step": ".1f", "step_us": ".1f"}), "",
    ]
    write_section("## FDIR", "\n".join(body), path)


def main(argv: list[str] | None = None) -> None:
    from fdir import dataset as fds

    p = argparse.ArgumentParser(prog="python -m benchmarks.fdir", description=__doc__.splitlines()[0])
    p.add_argument("--data", default="out/fdir/dataset", help="training database (built if absent)")
    p.add_argument("--no-write", action="store_true", help="do not update docs/benchmarks.md")
    a = p.parse_args(argv)
    if not (Path(a.data) / "manifest.json").exists():
        print(f"building the default database in {a.data} ...")
        fds.build(a.data)
    ds = fds.load(a.data)
    comp = components(ds)
    feat = feature_costs(ds)
    pipe = pipeline_costs(ds)
    if not a.no_write:
        write_fdir_section(comp, feat, pipe, ds)
        print(f"wrote the FDIR section of {DOC}")


if __name__ == "__main__":
    main()
