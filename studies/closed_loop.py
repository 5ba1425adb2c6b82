"""Closed loop: the best pipelines of each family fly the satellite (the estimate drives the controller).

``python -m studies.closed_loop [--orbits X] [--seeds N] [--jobs J] [--scheduler tcp://…]
[--anomalies a,b,…] [--pipelines a,b,…] [--out DIR] [--full]``

Each run simulates the truth with the library's onboard loop (:class:`fdir.onboard.OnboardPipeline`) passed to
``testbed.simulator.simulate(..., onboard=...)``: measurements → pipeline (FDIR + estimator, or a bare
estimator) → :class:`testbed.controller.Controller` on the *estimate* → wheel and magnetorquer commands. So an
estimation error moves the real attitude, which the pointing metric (:func:`testbed.metrics.pointing_metric_deg`,
commanded versus true attitude) sees. Each row also holds the replay-mode figures of the same pipeline on the
same cell (the reference loop's telemetry, controller on the truth): ``replay_*`` columns.

Pipelines (defaults; the families' best candidates of :mod:`studies.exclusion_vs_robust` on its default run):
``mekf`` (no FDIR), ``chi2w-ss.mekf`` (χ² window gate + solution separation + ignore), ``rf-rf.mekf`` (random
forests trained on the study's database), ``mekf-huber`` and ``fg-huber`` (robust cost), ``chi2w-ss.fg-huber``
(both). Oracles are not flown: their labels would come from a different trajectory.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from studies import _common as sc
from studies import _fdir_common as fc
from studies._common import BURN_IN_S, simulate_cell
from studies._common import CASES as EVA_CASES
from testbed import metrics
from testbed.runner import Cell, PipelineSpec, run_study
from testbed.telemetry import Telemetry

CASES: dict[str, tuple[list[dict[str, Any]], bool]] = {
    c: EVA_CASES[c] for c in ("nominal", "reflection", "panel_dipole", "wheel_failure", "bias_mag",
                              "noise_x5_nadir", "spikes_sun_fine")}
PIPELINES: dict[str, tuple[str, str | None, str | None, str | None]] = {
    "mekf": ("mekf", None, None, None),
    "chi2w-ss.mekf": ("mekf", "chi2-window", "solution-separation", "ignore"),
    "rf-rf.mekf": ("mekf", "rf", "rf", "ignore"),
    "mekf-huber": ("mekf-huber", None, None, None),
    "fg-huber": ("fg-huber", None, None, None),
    "chi2w-ss.fg-huber": ("fg-huber", "chi2-window", "solution-separation", "ignore"),
}
TABLES = [
    ("pointing_metric_mean_deg", "Closed loop: thesis pointing metric, mean over the run (deg)", 2),
    ("replay_pointing_metric_mean_deg", "Replay (controller on the truth): pointing metric, mean (deg)", 2),
    ("estimation_metric_mean_deg", "Closed loop: thesis estimation metric, mean over the run (deg)", 2),
    ("replay_estimation_metric_mean_deg", "Replay: thesis estimation metric, mean over the run (deg)", 2),
    ("rms_deg", "Closed loop: attitude estimation error RMS after the 300 s burn-in (deg)", 2),
    ("replay_rms_deg", "Replay: attitude estimation error RMS after the burn-in (deg)", 2),
    ("f05_e", "Closed loop: detection event-wise F0.5", 2),
    ("diverged", "Closed loop: diverged (1 = yes)", 0),
    ("cpu_us_per_step", "Closed loop: CPU per step of the onboard software, median (µs)", 0),
]


def evaluate(cell: Cell, pipeline: PipelineSpec, tel: Telemetry, out: Path | None = None) -> dict[str, Any]:
    """Fly the pipeline in the closed loop and replay it on the reference telemetry; one row."""
    import anomalies
    import fdir
    from fdir.onboard import OnboardPipeline
    from testbed.simulator import simulate

    sc = cell.scenario.replace(seed=cell.seed)
    # replay-mode figures of the same pipeline on the reference loop's telemetry
    rep = fc.evaluate_run(cell, pipeline, tel)
    row: dict[str, Any] = {f"replay_{k}": v for k, v in rep.items()
                           if k in ("rms_deg", "p95_deg", "during_rms_deg", "estimation_metric_mean_deg", "f05_e")}
    row["replay_pointing_metric_mean_deg"] = float(np.mean(metrics.pointing_metric_deg(tel["q_c"], tel["q_bo"])))
    # closed loop: the pipeline's estimate drives the controller
    obj = fc.build_pipeline(pipeline.params, tel, rng_seed=cell.seed)
    if isinstance(obj, fdir.Pipeline):
        obj = obj.clone()
    onboard = OnboardPipeline(obj, sc, np.random.default_rng([cell.seed, 0x5EED]))
    t0 = time.perf_counter()
    cl = simulate(sc, anomalies=anomalies.from_scenario(sc), onboard=onboard)
    row["closed_loop_wall_s"] = time.perf_counter() - t0
    oh = onboard.history()
    # the closed-loop run scored like a replay (its own labels, its own truth)
    closed = fc.evaluate_run(cell, pipeline, cl, out / "series" if out else None, hist_override=oh.estimates)
    if oh.fdir is not None:
        fh = oh.fdir
        lab = fdir.step_labels(cl)[0]
        from fdir import metrics as fm

        closed["f05_e"] = fm.eventwise(lab, fh.detected, cl.dt_s)["f05"] if lab.any() else float("nan")
        closed["flagged_fraction"] = float(np.mean(fh.detected))
    row.update(closed)
    t = np.asarray(cl["t_s"], dtype=float)
    pm = metrics.pointing_metric_deg(cl["q_c"], cl["q_bo"])
    row["pointing_metric_mean_deg"] = float(np.mean(pm))
    row["pointing_metric_mean_after_burn_in_deg"] = float(np.mean(pm[t >= BURN_IN_S]))
    row["diverged"] = int(bool(row["diverged"]))
    return row


class _Evaluate:
    def __init__(self, out: Path) -> None:
        self.out = Path(out)

    def __call__(self, cell: Cell, pipeline: PipelineSpec, tel: Telemetry) -> dict[str, Any]:
        return evaluate(cell, pipeline, tel, self.out)


def main(argv: list[str] | None = None) -> pd.DataFrame:
    sa = fc.parse_study_args(
        "Closed loop: the estimate drives the controller.", "out/closed_loop",
        list(CASES), list(PIPELINES), argv)
    args, seeds, orbits, train_seeds = sa.args, sa.seeds, sa.orbits, sa.train_seeds
    cases, pipes, t_orbits, t_dur = sa.cases, sa.pipelines, sa.train_orbits, sa.train_duration_s
    t0 = time.perf_counter()
    models = None
    if any("rf" in PIPELINES[p][1:3] for p in pipes):
        models = fc.train_models(args.models_dir or args.out / "models", {"all": None}, ["rf"], ["rf"],
                                 seeds=range(train_seeds), n_orbits=t_orbits, duration_s=t_dur,
                                 start_s=args.start_s, max_rows=args.train_rows, n_jobs=args.jobs)["all"]
    t_train = time.perf_counter() - t0
    specs = []
    for p in pipes:
        est, det, iso, rec = PIPELINES[p]
        specs.append(fc.make_spec(p, est, det, iso, rec, models if "rf" in (det, iso) else None))
    cells = fc.build_cells(CASES, cases, seeds, orbits, start_s=args.start_s)
    df = run_study(cells, specs, simulate_cell, _Evaluate(args.out), args.out,
                   warm=sc.warm_up(cells, specs, simulate_cell, evaluate), **sc.runner_kwargs(args))
    wall = time.perf_counter() - t0
    header = (f"## Closed loop: {orbits:g} orbit(s) from t0 + {args.start_s:g} s, seeds 0–{seeds - 1}, {len(df)} "
              f"runs, {sc.run_time(df, args.jobs)}, this invocation {wall:.0f} s wall (training {t_train:.0f} s)\n\n"
              f"Versions: {fc.versions_line(df)}. Closed loop: the pipeline's estimate drives the controller; "
              "replay: the same pipeline on the reference loop's telemetry (controller on the truth; its pointing "
              "metric is the controller's own, the same for every pipeline).")
    text = header + "\n" + fc.sections(df, cases, pipes, TABLES)
    fc.write_outputs(df, args.out, text)
    _figure(df, cases, pipes, args.out)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, runs.csv/parquet and figures/ in {args.out}", file=sys.stderr)
    sc.report_failures(df)
    return df


def _figure(df: pd.DataFrame, cases: list[str], pipes: list[str], out: Path) -> None:
    """Bar chart: closed-loop versus replay pointing and estimation metrics (median over seeds, whiskers: the
    interquartile range); the legend below the axes."""
    from studies.plotting import plt

    ok = df[df["status"] == "ok"]
    (out / "figures").mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.4 * len(cases) * len(pipes) / 3 + 3.4))
    for ax, (cl, rp, title) in zip(axes, (("pointing_metric_mean_deg", "replay_pointing_metric_mean_deg",
                                            "pointing metric (deg)"),
                                           ("estimation_metric_mean_deg", "replay_estimation_metric_mean_deg",
                                            "estimation metric (deg)")), strict=True):
        labels, a, b = [], [], []
        for c in cases:
            for p in pipes:
                sel = ok[(ok["case"] == c) & (ok["pipeline"] == p)]
                if sel.empty:
                    continue
                labels.append(f"{c} / {p}")
                a.append(np.quantile(sel[cl].astype(float), (0.25, 0.5, 0.75)))
                b.append(np.quantile(sel[rp].astype(float), (0.25, 0.5, 0.75)))
        y = np.arange(len(labels))
        for off, q, name in ((-0.2, np.array(a).reshape(-1, 3), "closed loop"),
                             (0.2, np.array(b).reshape(-1, 3), "replay (controller on the truth)")):
            ax.barh(y + off, q[:, 1], 0.4, xerr=np.abs(q[:, [0, 2]].T - q[:, 1]), label=name,
                    error_kw={"lw": 0.8, "capsize": 2})
        ax.set_yticks(y, labels, fontsize=6)
        ax.set_xscale("log")
        ax.set_xlabel(title + ", median over seeds (whiskers: IQR)")
        ax.grid(alpha=0.3)
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(out / "figures" / "closed_vs_replay.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    np.seterr(invalid="ignore")
    sys.exit(sc.exit_code(main()))
