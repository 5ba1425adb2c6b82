"""The estimator-versus-anomaly study: every estimator on identical telemetry of every anomaly.

``python -m studies.estimator_vs_anomaly [--scenario dispersed|thesis|FILE] [--orbits X] [--seeds N] [--jobs J]
[--scheduler tcp://host:8786]
[--estimators a,b,…] [--anomalies a,b,…] [--plugin module,…] [--reuse-stale] [--keep-failed] [--out DIR] [--full]``
(the runner options and their rules: ``studies/_common.py`` and docs/studies.md)

Truth side: the thesis scenario, one telemetry per (anomaly case, seed), simulated in the reference loop
(controller on the true state, so every estimator is judged on the same attitude history) and cached by
content hash. Replay side: each registered estimator configuration replays each telemetry from the same seeded
initial error (5°, 0.01°/s; SCENARIO.md). Physical anomalies act from the first step, as in the thesis (their
labels follow their physical condition); generic faults and the wheel failure act during the middle third of the
run, so that "during" and "after" (time to recover) mean something.

Cells are medians with a 95 % CI of the median over the n runs, with paired verdicts (docs/studies.md).
``--scenario dispersed`` (the default) draws each seed's run from ``scenarios/dispersed.toml``; ``--scenario
thesis`` reproduces the thesis preset with dispersions off. Written to ``--out``: ``tables.md`` (also printed),
``runs.csv`` and ``runs.parquet`` (one row per run, with the configuration, scenario hash, seed, versions and the
drawn dispersions as ``disp_*`` columns, and the time to recover and lock-out flag computed after the study from
the series), ``rates.csv`` (per case and pipeline the share of diverged and of locked-out runs), ``series/`` (the
error history of each run), ``figures/`` (error versus time per anomaly, eclipse shaded; a heat map of the main
table). An interrupted study resumes where it stopped (``runs/`` holds one file per finished run).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from studies import _common as sc
from studies._common import (  # noqa: F401 - the grid and helpers, re-exported for this study's users
    BURN_IN_S,
    CASES,
    SEED_OFFSET,
    build_cells,
    figures,
    save_series,
    simulate_cell,
    table,
    to_markdown,
)
from studies._common import window as _window

if TYPE_CHECKING:
    import pandas as pd

    from testbed.runner import Cell, PipelineSpec
    from testbed.telemetry import Telemetry

#: ``fg-cauchy`` (no verdict pair) is left out of the default to keep the 13 cases within 10 minutes;
#: ``--estimators`` adds it or any registered name.
DEFAULT_ESTIMATORS = ("ekf-thesis", "ekf-matched", "mekf", "mekf-huber", "fg-l2", "fg-huber", "fg-gnc")
#: The default size: the dispersed preset, 10 runs per cell (the paired tests need n >= 6 to reach p < 0.05 at
#: all; 10 gives them power, tests/test_statistics.py), 0.3 orbit each (what fits the README's 10 minutes on
#: 2 cores: docs/studies.md). ``--seeds 50`` is the publication setting.
DEFAULT_SCENARIO = "dispersed"
DEFAULT_SEEDS = 10
DEFAULT_ORBITS = 0.3


LOCKOUT_WEIGHT = 0.1  # the lock-out floor of estimators.monitor.Monitored (weight_floor)


def evaluate(cell: Cell, pipeline: PipelineSpec, tel: Telemetry, series_dir: Path | None = None) -> dict[str, Any]:
    """Replay one estimator on one telemetry and summarise its errors (one result row)."""
    import estimators
    from testbed import metrics
    from testbed.interfaces import DIRECTION_SENSORS

    est = estimators.make(pipeline.name)
    rng = np.random.default_rng([cell.seed, 0x5EED])  # the same initial error for every pipeline of the cell
    hist = estimators.run(tel, est, rng=rng)
    t = tel["t_s"]
    err = metrics.attitude_error_deg(tel["q_bo"], hist.q_bo)
    est_metric = metrics.estimation_metric_deg(tel["q_bo"], hist.q_bo)
    after_burn = t >= BURN_IN_S
    labels = [tel[f"label_{n}"] for n in tel.label_names]
    active = np.any(labels, axis=0) if labels else np.zeros(len(t), bool)
    row: dict[str, Any] = {}
    for key, mask in (("", after_burn), ("during_", after_burn & active)):
        s = metrics.summary(err, mask)
        row[f"{key}rms_deg"], row[f"{key}p95_deg"], row[f"{key}max_deg"] = s["rms"], s["p95"], s["max"]
    row["active_fraction"] = float(active.mean())
    # the reviewer's metrics (issue 13 item 5): sunlit and eclipse separately, per event of an intermittent
    # anomaly, and the share of steps where fewer than two independent directions were measured
    ph = metrics.phase_rms_deg(err, tel["eclipse"], after_burn)
    row["sunlit_rms_deg"], row["eclipse_rms_deg"] = ph["sunlit_rms"], ph["eclipse_rms"]
    ev = metrics.per_event_rms_deg(err, active, after_burn)
    row["n_events"] = int(ev.size)
    row["event_rms_median_deg"] = float(np.median(ev)) if ev.size else float("nan")
    n_dir = metrics.independent_directions({s: tel[f"valid_{s}"] for s in DIRECTION_SENSORS},
                                           tel["star_valid"] if "star_valid" in tel.arrays else None)
    row["under_two_vectors_fraction"] = float(np.mean(n_dir[after_burn] < 2))
    nees = metrics.nees(tel["q_bo"], tel["omega_bi_b"], hist.q_bo, hist.omega_bi_b, hist.P)
    row["anees"] = metrics.anees(nees[after_burn])
    row["estimation_metric_mean_deg"] = float(np.mean(est_metric))
    row["diverged"] = bool(metrics.diverged(err, tel.dt_s, hist.q_bo, hist.omega_bi_b))
    row["cpu_us_per_step"] = float(np.median(hist.cpu_s) * 1e6)
    row["cpu_us_p99"] = float(np.percentile(hist.cpu_s, 99) * 1e6)
    # lock-out (issue 14): steps with every used direction sensor's robust weight below the monitor's floor
    if hist.weights:
        W = np.column_stack([hist.weights[s] for s in hist.weights])
        seen = np.isfinite(W)
        locked = seen.any(axis=1) & np.all(np.where(seen, W, 0.0) < LOCKOUT_WEIGHT, axis=1)
        row["locked_out_s"] = float(locked[after_burn].sum() * tel.dt_s)
    else:
        row["locked_out_s"] = 0.0
    row["reinit_per_run"] = int(hist.reinit.sum())
    win = _window(cell)
    if win is not None:
        after = after_burn & (t >= win[1])
        s = metrics.summary(err, after)
        row["after_rms_deg"] = s["rms"]
        row["window_start_s"], row["window_end_s"] = win
    # the anomaly's end (window end, or the last active step of an anomaly acting from the first step) and how
    # long the run goes on after it: what time to recover and lock-out are judged on (after the study)
    if active.any():
        end_s = win[1] if win is not None else float(t[np.flatnonzero(active)[-1]]) + tel.dt_s
        row["anomaly_end_s"] = float(end_s)
        row["observed_after_s"] = float(t[-1] + tel.dt_s - end_s)
    else:
        row["anomaly_end_s"] = row["observed_after_s"] = float("nan")
    if series_dir is not None:
        save_series(series_dir, cell, pipeline, t, err, tel["eclipse"], active)
    return row


class _Evaluate:
    """Picklable evaluate bound to the study's output folder (writes the error series)."""

    def __init__(self, series_dir: Path) -> None:
        self.series_dir = series_dir

    def __call__(self, cell: Cell, pipeline: PipelineSpec, tel: Telemetry) -> dict[str, Any]:
        return evaluate(cell, pipeline, tel, self.series_dir)


# ---------------------------------------------------------------------------------------------- tables
TABLES = [
    ("rms_deg", "Attitude error RMS (deg), after the 300 s burn-in", 2),
    ("sunlit_rms_deg", "Attitude error RMS in sunlight (deg), after the burn-in", 2),
    ("eclipse_rms_deg", "Attitude error RMS in eclipse (deg), after the burn-in", 2),
    ("during_rms_deg", "Attitude error RMS while the anomaly is active (deg)", 2),
    ("event_rms_median_deg", "Attitude error RMS per anomaly event, median over the run's events (deg)", 2),
    ("p95_deg", "Attitude error p95 (deg)", 2),
    ("max_deg", "Attitude error max (deg)", 1),
    ("after_rms_deg", "Attitude error RMS after a windowed anomaly ends (deg)", 2),
    ("anees", "ANEES (1 = consistent; 6-dof NEES / 6)", 2),
    ("estimation_metric_mean_deg", "Thesis estimation metric, mean over the run (deg)", 2),
    ("n_events", "Anomaly events per run after the burn-in (maximal runs of active steps; the per-event RMS "
                 "above is over these)", 0),
    ("time_to_recover_s", "Time to recover (s): from the anomaly's end until the error stays below 3× the "
                          "pipeline's median nominal RMS for 60 s (inf: locked out)", 0),
    ("under_two_vectors_fraction", "Share of steps after the burn-in with fewer than two independent measured "
                                   "directions (telemetry: the same for every estimator)", 3),
    ("reinit_per_run", "Re-initialisations per run (lock-out / divergence monitor)", 0),
    ("locked_out_s", "Time locked out [s] (every robust weight below 0.1 while measurements are valid)", 0),
    ("cpu_us_per_step", "CPU per step, median (µs)", 0),
]

#: Paired comparisons (``--pairs`` declares others): each robust form against its own base estimator with the L2
#: cost, and the factor graph against the MEKF (difference of the first minus the second). One verdict table per
#: pair, Holm-corrected over its cells (the anomaly cases): at n = 10 runs the exact Wilcoxon test's smallest p is
#: 2/2¹⁰ ≈ 0.002, so a family of m cells can reach p < 0.05 only if m ≤ 25 (13 cases: yes, when (nearly) every run
#: agrees); ``--seeds 50`` is the publication setting.
PAIRS = (("mekf-huber", "mekf"), ("fg-huber", "fg-l2"), ("fg-gnc", "fg-l2"), ("fg-l2", "mekf"))
#: A run's lock-out is judged only when the run goes on at least this long after the anomaly's end (the burn-in:
#: the time an estimator takes to converge from its initial error); an earlier end is censored (NaN, not counted).
JUDGE_AFTER_S = BURN_IN_S


def add_recovery(df: pd.DataFrame, out: Path) -> pd.DataFrame:
    """Add ``time_to_recover_s`` (:func:`studies._fdir_common.add_time_to_recover`: from the anomaly's end until
    the error stays below 3× the pipeline's median nominal RMS for 60 s, read from the saved error series),
    ``locked_out`` (1.0: the error never again stays below that threshold, i.e. time to recover = inf; 0.0:
    recovered) and ``diverged_run`` (``diverged`` as 1.0 / 0.0).

    A run that has not recovered but was observed less than :data:`JUDGE_AFTER_S` after the anomaly's end is
    censored: its time to recover and lock-out are NaN; so is a run whose anomaly ended inside the burn-in (its
    error is still the convergence from the initial error). Runs without an active anomaly step have NaN.
    """
    import pandas as pd

    from studies import _fdir_common as fc

    df = fc.add_time_to_recover(df, out)
    ttr = df["time_to_recover_s"].astype(float)
    obs = df["observed_after_s"].astype(float) if "observed_after_s" in df else pd.Series(np.nan, index=df.index)
    end = df["anomaly_end_s"].astype(float) if "anomaly_end_s" in df else pd.Series(np.nan, index=df.index)
    censored = (np.isinf(ttr) & ~(obs >= JUDGE_AFTER_S)) | (end < BURN_IN_S)
    ttr = ttr.mask(censored)
    df["time_to_recover_s"] = ttr
    df["locked_out"] = np.where(ttr.isna(), np.nan, np.isinf(ttr).astype(float))
    if "diverged" in df:
        d = df["diverged"]
        df["diverged_run"] = np.where(d.isna() | (df["status"] != "ok"), np.nan, d.astype(bool).astype(float))
    return df


def rates_frame(df: pd.DataFrame) -> pd.DataFrame:
    """Per (case, pipeline): judged runs and the share of diverged and locked-out runs (``rates.csv``)."""
    import pandas as pd

    ok = df[df["status"] == "ok"]
    rows = []
    for (c, p), g in ok.groupby(["case", "pipeline"], sort=False):
        r: dict[str, Any] = {"case": c, "pipeline": p}
        for col, name in (("diverged_run", "diverged"), ("locked_out", "locked_out")):
            x = g[col].astype(float).dropna() if col in g else pd.Series(dtype=float)
            r[f"n_{name}"] = int(x.size)
            r[f"{name}_share"] = float(x.mean()) if x.size else float("nan")
        rows.append(r)
    return pd.DataFrame(rows)


def markdown_tables(df: pd.DataFrame, cases: list[str], pipelines: list[str], header: str,
                    pairs: tuple[tuple[str, str], ...] = PAIRS) -> str:
    parts = [header]
    for col, title, digits in TABLES:
        if col not in df.columns:
            continue
        parts.append(f"\n### {title}\n\n" + to_markdown(table(df, col, cases, pipelines, digits)))
    for col, title in (("diverged_run", "Divergence rate: runs whose error exceeds 30° for more than 60 s, or "
                                        "non-finite (`testbed.metrics.diverged`)"),
                       ("locked_out", "Lock-out rate: runs whose error after the anomaly never again stays below "
                                      "3× the pipeline's median nominal RMS for 60 s (time to recover = inf; runs "
                                      f"observed less than {JUDGE_AFTER_S:g} s after the anomaly's end, or whose "
                                      "anomaly ended in the burn-in, are not judged)")):
        rt = sc.rate_table(df, col, cases, pipelines, share=True)
        if not rt.empty:
            parts.append(f"\n### {title}, k/n (share)\n\n" + to_markdown(rt))
    for a, b in pairs:
        parts.append(sc.paired_section(df, "rms_deg", cases, [(a, b)],
                                       f"Paired verdicts, RMS error after the burn-in: {a} − {b}"))
    errors = df[df["status"] != "ok"]
    if not errors.empty:
        parts.append("\n### Failed runs\n\n" + to_markdown(errors[["case", "seed", "pipeline", "error"]], index=False))
    return "\n".join(parts) + "\n"


# ---------------------------------------------------------------------------------------------- main
def parser() -> argparse.ArgumentParser:
    """The command line (built without importing any estimator module, so ``--help`` is immediate)."""
    ap = argparse.ArgumentParser(description="Estimator × anomaly tables on identical telemetry.")
    sc.add_size_args(ap, DEFAULT_SEEDS, DEFAULT_ORBITS)
    sc.add_scenario_arg(ap, DEFAULT_SCENARIO)
    sc.add_runner_args(ap)
    ap.add_argument("--estimators", default=None,
                    help="comma-separated registry names (default: " + ",".join(DEFAULT_ESTIMATORS) + "); "
                    + sc.names_help(sc.estimator_names()))
    ap.add_argument("--anomalies", default=None,
                    help="comma-separated case names (default: every case of CASES; also "
                    + ", ".join(sc.SCENARIO_CASES) + "); " + sc.names_help(list(CASES), plugins=False))
    ap.add_argument("--pairs", default=None, metavar="A:B[,C:D]",
                    help="paired comparisons A − B, one verdict table each, Holm-corrected over its cases (default: "
                         + ",".join(f"{a}:{b}" for a, b in PAIRS) + ")")
    ap.add_argument("--start-s", type=sc.finite_nonnegative_float, default=0.0,
                    help="start of the runs after the TLE epoch (s)")
    ap.add_argument("--out", type=Path, default=Path("out/estimator_vs_anomaly"))
    return ap


def main(argv: list[str] | None = None) -> pd.DataFrame:
    ap = parser()
    args = ap.parse_args(argv)
    seeds, orbits = sc.sizes(args, DEFAULT_SEEDS, DEFAULT_ORBITS)
    sc.check_out(ap, args.out)
    base = sc.load_scenario(ap, args)
    if base.dispersions is not None and base.dispersions.enabled and args.start_s:
        # build_cells would fix every run's start at the preset's epoch + start_s and so undo the drawn epoch
        ap.error(f"--start-s: {args.start_s:g} with the dispersed scenario {base.name!r}; its runs draw their epoch "
                 "and orbit phase (use --scenario thesis for a fixed start)")
    sc.load_plugins(ap, args)  # before the names are checked: plug-ins add names
    import estimators

    try:
        known_est = [e for e in DEFAULT_ESTIMATORS if e in estimators.ESTIMATORS] + sorted(
            e for e in estimators.ESTIMATORS if e not in DEFAULT_ESTIMATORS)
        default_est = [e for e in DEFAULT_ESTIMATORS if e in estimators.ESTIMATORS]
        pipes = sc.parse_list(args.estimators, known_est, "estimators") if args.estimators else default_est
        # the default: CASES; sc.SCENARIO_CASES (cases that also change the scenario) by name
        cases = (sc.parse_list(args.anomalies, [*CASES, *sc.SCENARIO_CASES], "anomalies") if args.anomalies
                 else list(CASES))
        pairs = PAIRS
        if args.pairs is not None:
            items = [x.strip() for x in args.pairs.split(",") if x.strip()]
            if not items or any(x.count(":") != 1 for x in items):
                raise sc.StudyUsageError(f"--pairs: expected A:B[,C:D], got {args.pairs!r}")
            pairs = tuple(tuple(x.split(":")) for x in items)
            bad = sorted({n for pr in pairs for n in pr if n not in pipes})
            if bad:
                raise sc.StudyUsageError(f"--pairs: {bad} not among the study's estimators ({', '.join(pipes)})")
    except sc.StudyUsageError as exc:
        ap.error(str(exc))
    from testbed.runner import PipelineSpec, run_study

    cells = build_cells(cases, seeds, orbits, base=base, start_s=args.start_s)
    pipelines = [PipelineSpec(p, sc.estimator_params(p)) for p in pipes]
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    df = run_study(cells, pipelines, simulate_cell, _Evaluate(args.out / "series"), args.out,
                   warm=sc.warm_up(cells, pipelines, simulate_cell, evaluate), **sc.runner_kwargs(args))
    wall = time.perf_counter() - t0
    df = add_recovery(df, args.out)  # from the saved series: no replay
    rates_frame(df).to_csv(args.out / "rates.csv", index=False)
    dispersed = base.dispersions is not None and base.dispersions.enabled
    what = ("dispersed runs (a seed draws the orbit, epoch, initial state, inertia, aerodynamics, sensor and actuator "
            "errors and the anomaly's onset, duration and size: docs/dispersions.md)" if dispersed
            else "dispersions off (a seed draws the sensor noise and the initial estimation error only)")
    header = (f"## Estimator × anomaly, scenario `{base.name}`: {orbits:g} orbit(s), n = {seeds} run(s) per cell, "
              f"{what}; {len(df)} replays, {sc.run_time(df, args.jobs)}; this invocation {wall:.0f} s wall\n\n"
              f"Versions: {sc.versions_line(df)}.\n\n"
              "Cells: median [95 % CI of the median] over the n runs (distribution-free order-statistic interval; "
              "* = fewer than 6 runs, the range). Every cell of a row replays the same n runs; verdicts are paired. "
              "Rows: anomaly cases (`CASES` in `studies/_common.py`); columns: estimator configurations "
              "(`estimators.ESTIMATORS`).")
    text = markdown_tables(df, cases, pipes, header, pairs)
    sc.write_outputs(df, args.out, text)
    figures(df, cases, pipes, args.out)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, runs.csv/parquet and figures/ in {args.out}", file=sys.stderr)
    sc.report_failures(df)
    return df


if __name__ == "__main__":
    sys.exit(sc.exit_code(main()))
