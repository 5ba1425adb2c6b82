"""The estimator-versus-anomaly study: every estimator on identical telemetry of every anomaly.

``python -m studies.estimator_vs_anomaly [--orbits X] [--seeds N] [--jobs J] [--scheduler tcp://host:8786]
[--estimators a,b,…] [--anomalies a,b,…] [--out DIR] [--full]``

Truth side: the thesis scenario, one telemetry per (anomaly case, seed), simulated in the reference loop
(controller on the true state, so every estimator is judged on the same attitude history) and cached by
content hash. Replay side: each registered estimator configuration replays each telemetry from the same seeded
initial error (5°, 0.01°/s; SCENARIO.md). Physical anomalies act from the first step, as in the thesis (their
labels follow their physical condition); generic faults and the wheel failure act during the middle third of the
run, so that "during" and "after" (time to recover) mean something.

Cells are medians [IQR] over seeds. Written to ``--out``: ``tables.md`` (also printed), ``runs.csv`` and
``runs.parquet`` (one row per run, with the configuration, scenario hash, seed and versions), ``series/`` (the
error history of each run), ``figures/`` (error versus time per anomaly, eclipse shaded; a heat map of the main
table). An interrupted study resumes where it stopped (``runs/`` holds one file per finished run).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed import metrics
from testbed.runner import Cell, PipelineSpec, StudyError, run_study
from testbed.scenario import AnomalySpec, Scenario
from testbed.simulator import simulate
from testbed.telemetry import Telemetry

# ---------------------------------------------------------------------------------------------- the grid
#: anomaly cases: name -> (list of anomaly tables, windowed?) ; a windowed case acts in the middle third
CASES: dict[str, tuple[list[dict[str, Any]], bool]] = {
    "nominal": ([], False),
    "reflection": ([{"name": "reflection", "target": "sun_fine"}], False),
    "moon_horizon": ([{"name": "moon_horizon"}], False),
    "panel_dipole": ([{"name": "panel_dipole"}], False),
    "wheel_failure": ([{"name": "wheel_failure", "target": "wheel_y"}], True),
    "bias_mag": ([{"name": "bias", "target": "mag", "magnitude": 0.05}], True),
    "drift_sun_fine": ([{"name": "drift", "target": "sun_fine", "rate_per_s": 5e-5}], True),
    "noise_x5_nadir": ([{"name": "noise", "target": "nadir", "factor": 5.0}], True),
    "stuck_mag": ([{"name": "stuck", "target": "mag"}], True),
    "dropout_sun_fine": ([{"name": "dropout", "target": "sun_fine"}], True),
    "spikes_sun_fine": ([{"name": "spikes", "target": "sun_fine", "event_probability": 0.1, "angle_deg": 30.0}],
                        True),
}

DEFAULT_ESTIMATORS = ("ekf-thesis", "ekf-matched", "mekf", "mekf-huber", "fg-l2", "fg-huber", "fg-cauchy", "fg-gnc")
BURN_IN_S = 300.0  # convergence from the 5° initial error is excluded from the error statistics
SEED_OFFSET = 0  # evaluation seeds 0..N-1; FDIR training data uses disjoint seeds (fdir.build_dataset)


def build_cells(cases: list[str], seeds: int, orbits: float, base: Scenario | None = None,
                start_s: float = 0.0) -> list[Cell]:
    """Truth cells: one per (case, seed); generic faults scheduled over the middle third of the run.

    ``start_s`` moves the start of the runs that many seconds after the TLE epoch (e.g. 4700 s puts the
    thesis orbit's sunrise, and with it the reflection, into a short run).
    """
    base = base or Scenario()
    start_jd = None
    if start_s:
        from testbed.environment import start_time

        jd, fr = start_time(base)
        start_jd = jd + fr + start_s / 86400.0
    base = base.replace(time=dataclasses.replace(base.time, n_orbits=orbits, duration_s=None, start_jd=start_jd))
    from testbed.environment import n_steps

    length_s = n_steps(base) * base.time.dt_s
    cells = []
    for case in cases:
        specs, windowed = CASES[case]
        tables = []
        for spec in specs:
            spec = dict(spec)
            if windowed:
                spec.setdefault("onset_s", round(length_s / 3.0))
                spec.setdefault("duration_s", round(length_s / 3.0))
            tables.append(AnomalySpec.from_mapping(spec))
        sc = base.replace(anomalies=tuple(tables))
        cells.extend(Cell(case, sc, SEED_OFFSET + s) for s in range(seeds))
    return cells


def simulate_cell(cell: Cell) -> Telemetry:
    """Reference-loop telemetry of a cell (anomalies built by the registry from the scenario's tables)."""
    import anomalies

    sc = cell.scenario.replace(seed=cell.seed)
    return simulate(sc, anomalies=anomalies.from_scenario(sc))


def _window(cell: Cell) -> tuple[float, float] | None:
    for a in cell.scenario.anomalies:
        d = a.as_dict()
        if "duration_s" in d:
            return float(d.get("onset_s", 0.0)), float(d.get("onset_s", 0.0)) + float(d["duration_s"])
    return None


LOCKOUT_WEIGHT = 0.1  # the lock-out floor of estimators.monitor.Monitored (weight_floor)


def evaluate(cell: Cell, pipeline: PipelineSpec, tel: Telemetry, series_dir: Path | None = None) -> dict[str, Any]:
    """Replay one estimator on one telemetry and summarise its errors (one result row)."""
    import estimators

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
    if series_dir is not None:
        save_series(series_dir, cell, pipeline, t, err, tel["eclipse"], active)
    return row


def save_series(series_dir: Path, cell: Cell, pipeline: PipelineSpec, t_s: np.ndarray, err_deg: np.ndarray,
                eclipse: np.ndarray, active: np.ndarray) -> None:
    """Write one run's error history (read back by :func:`figures`) as ``<cell key>__<pipeline>.npz``."""
    series_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(series_dir / f"{cell.key}__{pipeline.name}.npz", t_s=t_s, err_deg=err_deg.astype(np.float32),
                        eclipse=eclipse, active=active)


class _Evaluate:
    """Picklable evaluate bound to the study's output folder (writes the error series)."""

    def __init__(self, series_dir: Path) -> None:
        self.series_dir = series_dir

    def __call__(self, cell: Cell, pipeline: PipelineSpec, tel: Telemetry) -> dict[str, Any]:
        return evaluate(cell, pipeline, tel, self.series_dir)


# ---------------------------------------------------------------------------------------------- tables
def _fmt(x: pd.Series, digits: int) -> str:
    x = x.dropna()
    if x.empty:
        return "–"
    q1, med, q3 = np.percentile(x, [25, 50, 75])
    if len(x) == 1:
        return f"{med:.{digits}f}"
    return f"{med:.{digits}f} [{q1:.{digits}f}–{q3:.{digits}f}]"


def table(df: pd.DataFrame, column: str, cases: list[str], pipelines: list[str], digits: int = 2) -> pd.DataFrame:
    """Case × pipeline table of ``column``: median [IQR] over seeds (failed runs shown as 'error')."""
    out = pd.DataFrame(index=cases, columns=pipelines, dtype=object)
    for case in cases:
        for p in pipelines:
            sel = df[(df["case"] == case) & (df["pipeline"] == p)]
            if sel.empty:
                out.loc[case, p] = "–"
            elif (sel["status"] != "ok").all():
                out.loc[case, p] = "error"
            else:
                out.loc[case, p] = _fmt(sel.loc[sel["status"] == "ok", column].astype(float), digits)
    return out


TABLES = [
    ("rms_deg", "Attitude error RMS (deg), after the 300 s burn-in", 2),
    ("during_rms_deg", "Attitude error RMS while the anomaly is active (deg)", 2),
    ("p95_deg", "Attitude error p95 (deg)", 2),
    ("max_deg", "Attitude error max (deg)", 1),
    ("after_rms_deg", "Attitude error RMS after a windowed anomaly ends (deg)", 2),
    ("anees", "ANEES (1 = consistent; 6-dof NEES / 6)", 2),
    ("estimation_metric_mean_deg", "Thesis estimation metric, mean over the run (deg)", 2),
    ("reinit_per_run", "Re-initialisations per run (lock-out / divergence monitor)", 0),
    ("locked_out_s", "Time locked out [s] (every robust weight below 0.1 while measurements are valid)", 0),
    ("cpu_us_per_step", "CPU per step, median (µs)", 0),
]


def to_markdown(df: pd.DataFrame, index: bool = True) -> str:
    """A DataFrame as a GitHub Markdown table (no extra dependency)."""
    cols = ([df.index.name or ""] if index else []) + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        cells = ([str(idx)] if index else []) + [str(v) for v in row.tolist()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_tables(df: pd.DataFrame, cases: list[str], pipelines: list[str], header: str) -> str:
    parts = [header]
    for col, title, digits in TABLES:
        if col not in df.columns:
            continue
        parts.append(f"\n### {title}\n\n" + to_markdown(table(df, col, cases, pipelines, digits)))
    errors = df[df["status"] != "ok"]
    if not errors.empty:
        parts.append("\n### Failed runs\n\n" + to_markdown(errors[["case", "seed", "pipeline", "error"]], index=False))
    return "\n".join(parts) + "\n"


# ---------------------------------------------------------------------------------------------- figures
def figures(df: pd.DataFrame, cases: list[str], pipelines: list[str], out: Path) -> None:
    from studies.plotting import plt, shade_eclipse

    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    seed0 = df["seed"].min()
    for case in cases:
        fig, ax = plt.subplots(figsize=(10, 4))
        shaded = False
        for p in pipelines:
            sel = df[(df["case"] == case) & (df["pipeline"] == p) & (df["seed"] == seed0) & (df["status"] == "ok")]
            if sel.empty:
                continue
            f = out / "series" / f"{sel['cell_key'].iloc[0]}__{p}.npz"
            if not f.exists():
                continue
            d = np.load(f)
            t = d["t_s"] / 60.0
            if not shaded:
                shade_eclipse(ax, t, d["eclipse"])
                if d["active"].any():
                    ax.fill_between(t, 1e-3, 1e3, where=d["active"], color="orange", alpha=0.25, lw=0,
                                    label="anomaly active")
                shaded = True
            ax.semilogy(t, np.maximum(d["err_deg"], 1e-3), lw=0.8, label=p)
        ax.set_ylim(1e-3, 1e3)
        ax.set_xlabel("time (min); grey: eclipse")
        ax.set_ylabel("attitude error (deg)")
        ax.set_title(f"{case} (seed {seed0})")
        ax.legend(fontsize=7, ncol=4, loc="upper right")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(fig_dir / f"error_{case}.png", dpi=100)
        plt.close(fig)
    # heat map of the median RMS
    med = np.full((len(cases), len(pipelines)), np.nan)
    for i, c in enumerate(cases):
        for j, p in enumerate(pipelines):
            sel = df[(df["case"] == c) & (df["pipeline"] == p) & (df["status"] == "ok")]
            if not sel.empty:
                med[i, j] = np.median(sel["rms_deg"].astype(float))
    fig, ax = plt.subplots(figsize=(1.2 * len(pipelines) + 3, 0.45 * len(cases) + 2))
    im = ax.imshow(np.log10(np.maximum(med, 1e-3)), cmap="viridis", aspect="auto")
    for i in range(len(cases)):
        for j in range(len(pipelines)):
            if np.isfinite(med[i, j]):
                ax.text(j, i, f"{med[i, j]:.2g}", ha="center", va="center", fontsize=7, color="w")
    ax.set_xticks(range(len(pipelines)), pipelines, rotation=30, ha="right")
    ax.set_yticks(range(len(cases)), cases)
    fig.colorbar(im, ax=ax, label="log10 median RMS error (deg)")
    ax.set_title("Attitude error RMS, median over seeds")
    fig.tight_layout()
    fig.savefig(fig_dir / "heatmap_rms.png", dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- main
def parse_list(text: str | None, known: list[str], what: str) -> list[str]:
    if text is None:
        return list(known)
    items = [x.strip() for x in text.split(",") if x.strip()]
    unknown = [x for x in items if x not in known]
    if unknown:
        raise StudyError(f"--{what}: unknown {what} {unknown} (known: {', '.join(known)})")
    if not items:
        raise StudyError(f"--{what}: empty list")
    return items


def main(argv: list[str] | None = None) -> pd.DataFrame:
    import estimators

    ap = argparse.ArgumentParser(description="Estimator × anomaly tables on identical telemetry.")
    ap.add_argument("--orbits", type=float, default=None, help="run length in orbits (default 1; --full: 30)")
    ap.add_argument("--seeds", type=int, default=None, help="Monte-Carlo seeds per cell (default 2; --full: 20)")
    ap.add_argument("--jobs", type=int, default=2, help="local worker processes")
    ap.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786")
    ap.add_argument("--estimators", default=None, help="comma-separated registry names")
    ap.add_argument("--anomalies", default=None, help="comma-separated case names")
    ap.add_argument("--start-s", type=float, default=0.0, help="start of the runs after the TLE epoch (s)")
    ap.add_argument("--out", type=Path, default=Path("out/estimator_vs_anomaly"))
    ap.add_argument("--full", action="store_true", help="thesis scale: 30 orbits, 20 seeds")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    orbits = args.orbits if args.orbits is not None else (30.0 if args.full else 1.0)
    seeds = args.seeds if args.seeds is not None else (20 if args.full else 2)
    try:
        if seeds < 1:
            raise StudyError(f"--seeds: must be >= 1, got {seeds}")
        if not orbits > 0:
            raise StudyError(f"--orbits: must be > 0, got {orbits}")
        known_est = [e for e in DEFAULT_ESTIMATORS if e in estimators.ESTIMATORS] + sorted(
            e for e in estimators.ESTIMATORS if e not in DEFAULT_ESTIMATORS)
        default_est = [e for e in DEFAULT_ESTIMATORS if e in estimators.ESTIMATORS]
        pipes = parse_list(args.estimators, known_est, "estimators") if args.estimators else default_est
        cases = parse_list(args.anomalies, list(CASES), "anomalies")
    except StudyError as exc:
        ap.error(str(exc))
    cells = build_cells(cases, seeds, orbits, start_s=args.start_s)
    pipelines = [PipelineSpec(p, {"estimator": p, **estimators.make(p).get_params()}) for p in pipes]
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    df = run_study(cells, pipelines, simulate_cell, _Evaluate(args.out / "series"), args.out, jobs=args.jobs,
                   scheduler=args.scheduler, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    df.to_csv(args.out / "runs.csv", index=False)
    df.astype({c: str for c in df.columns if df[c].dtype == object}).to_parquet(args.out / "runs.parquet")
    header = (f"## Estimator × anomaly, thesis scenario: {orbits:g} orbit(s), {seeds} seed(s), "
              f"{len(df)} runs, {wall:.0f} s wall on {args.jobs} worker(s)\n\n"
              "Cells: median [interquartile range] over seeds. Rows: anomaly cases (`CASES` in "
              "`studies/estimator_vs_anomaly.py`); columns: estimator configurations (`estimators.ESTIMATORS`).")
    text = markdown_tables(df, cases, pipes, header)
    (args.out / "tables.md").write_text(text)
    figures(df, cases, pipes, args.out)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, runs.csv/parquet and figures/ in {args.out}", file=sys.stderr)
    return df


if __name__ == "__main__":
    main()
