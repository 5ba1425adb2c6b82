"""Exclusion (detect → isolate → ignore) versus robust-cost rejection, on identical telemetry.

``python -m studies.exclusion_vs_robust [--orbits X] [--seeds N] [--jobs J] [--scheduler tcp://…]
[--anomalies a,b,…] [--pipelines a,b,…] [--out DIR] [--full]``

Rows: nominal, the practical anomalies (reflection, moon on the horizon, panel dipole, wheel failure) and
generic faults at two or three sizes (bias, drift, noise, spikes) plus stuck and dropout. Columns (families):

* ``none`` — L2 estimators without FDIR (``mekf``, ``fg-l2``);
* ``exclusion`` — detector + isolator + ``ignore`` on the MEKF: the χ² window gate + solution separation
  (model-based), the random forest detector + isolator (trained on the study's own database, seeds
  10,000 + i) and the perfect oracle (the reference, ``ref-`` prefix; not a candidate for "best");
* ``robust`` — ``mekf-huber``, ``fg-huber``, ``fg-cauchy``, ``fg-gnc`` without FDIR;
* ``both`` — exclusion in front of a robust estimator.

Detection metrics are computed for both families on the same definitions (:mod:`fdir.metrics`): an exclusion
pipeline by its decisions, a robust estimator by its weights (score = 1 − w of the target sensor, flag when a
weight < 0.5). A generated summary names, per anomaly, the best pipeline of each family (median RMS) and
whether the best exclusion and best robust pipelines differ by more than the seed spread (IQRs disjoint).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import pandas as pd

from studies import _common as sc
from studies import _fdir_common as fc
from studies._common import CASES as EVA_CASES
from studies._common import figures, simulate_cell, to_markdown
from testbed.runner import PipelineSpec, run_study

#: Anomaly cases (format of ``estimator_vs_anomaly.CASES``): practical from the first step, generic windowed.
CASES: dict[str, tuple[list[dict[str, Any]], bool]] = {
    "nominal": EVA_CASES["nominal"],
    "reflection": EVA_CASES["reflection"],
    "moon_horizon": EVA_CASES["moon_horizon"],
    "panel_dipole": EVA_CASES["panel_dipole"],
    "wheel_failure": EVA_CASES["wheel_failure"],
    "bias_mag_0.02": ([{"name": "bias", "target": "mag", "magnitude": 0.02}], True),
    "bias_mag_0.05": ([{"name": "bias", "target": "mag", "magnitude": 0.05}], True),
    "bias_mag_0.2": ([{"name": "bias", "target": "mag", "magnitude": 0.2}], True),
    "drift_sun_fine_2e-5": ([{"name": "drift", "target": "sun_fine", "rate_per_s": 2e-5}], True),
    "drift_sun_fine_1e-4": ([{"name": "drift", "target": "sun_fine", "rate_per_s": 1e-4}], True),
    "noise_x3_nadir": ([{"name": "noise", "target": "nadir", "factor": 3.0}], True),
    "noise_x10_nadir": ([{"name": "noise", "target": "nadir", "factor": 10.0}], True),
    "spikes_10deg_sun_fine": ([{"name": "spikes", "target": "sun_fine", "event_probability": 0.1,
                                "angle_deg": 10.0}], True),
    "spikes_30deg_sun_fine": ([{"name": "spikes", "target": "sun_fine", "event_probability": 0.1,
                                "angle_deg": 30.0}], True),
    "stuck_mag": EVA_CASES["stuck_mag"],
    "dropout_sun_fine": EVA_CASES["dropout_sun_fine"],
}

#: Pipelines: name -> (estimator, detector, isolator, recovery); "rf" components come from the study's models.
PIPELINES: dict[str, tuple[str, str | None, str | None, str | None]] = {
    "mekf": ("mekf", None, None, None),
    "fg-l2": ("fg-l2", None, None, None),
    "chi2w-ss.mekf": ("mekf", "chi2-window", "solution-separation", "ignore"),
    "rf-rf.mekf": ("mekf", "rf", "rf", "ignore"),
    "ref-perfect.mekf": ("mekf", "perfect", "perfect", "ignore"),
    "mekf-huber": ("mekf-huber", None, None, None),
    "fg-huber": ("fg-huber", None, None, None),
    "fg-cauchy": ("fg-cauchy", None, None, None),
    "fg-gnc": ("fg-gnc", None, None, None),
    "chi2w-ss.mekf-huber": ("mekf-huber", "chi2-window", "solution-separation", "ignore"),
    "chi2w-ss.fg-huber": ("fg-huber", "chi2-window", "solution-separation", "ignore"),
    "rf-rf.fg-huber": ("fg-huber", "rf", "rf", "ignore"),
}

#: The default selection (``--pipelines`` picks any of ``PIPELINES``): ``fg-l2``, ``fg-cauchy``,
#: ``chi2w-ss.mekf-huber`` and ``rf-rf.fg-huber`` are left out of the default to keep it within ~15 min on 2 cores.
DEFAULT_PIPELINES = ("mekf", "chi2w-ss.mekf", "rf-rf.mekf", "ref-perfect.mekf", "mekf-huber", "fg-huber", "fg-gnc",
                     "chi2w-ss.fg-huber")

TABLES = [
    ("rms_deg", "Attitude error RMS (deg), after the 300 s burn-in", 2),
    ("p95_deg", "Attitude error p95 (deg)", 2),
    ("during_rms_deg", "Attitude error RMS while the anomaly is active (deg)", 2),
    ("after_rms_deg", "Attitude error RMS after the anomaly (deg; after its end, outside its label)", 2),
    ("time_to_recover_s", "Time to recover (s): from the anomaly's end to 3× the pipeline's nominal RMS held "
     "for 60 s (inf: never)", 0),
    ("f05_e", "Detection: event-wise F0.5 (robust estimators: weights as scores, flag w < 0.5)", 2),
    ("recall_e", "Detection: event-wise recall", 2),
    ("false_alarms_per_h", "Detection: false alarms per hour of nominal time", 1),
    ("delay_median_s", "Detection: median delay (s)", 0),
    ("isolation_accuracy", "Isolation accuracy on anomalous steps (robust: the sensor of lowest weight)", 2),
    ("wrong_exclusion_rate", "Wrong-exclusion rate (exclusions of a healthy sensor / exclusions)", 2),
    ("cpu_us_per_step", "CPU per step, median (µs; replay loop: FDIR + estimator)", 0),
    ("wall_us_per_step", "Wall time per step incl. batch feature scoring (µs)", 0),
]


def specs(names: list[str], models: Path | None) -> list[PipelineSpec]:
    """The pipeline specifications of ``names``."""
    out = []
    for n in names:
        est, det, iso, rec = PIPELINES[n]
        needs = det == "rf" or iso == "rf"
        out.append(fc.make_spec(n, est, det, iso, rec, models if needs else None))
    return out


def summary(df: pd.DataFrame, cases: list[str], pipes: list[str]) -> pd.DataFrame:
    """Per anomaly: best pipeline of each family (lowest median RMS; the oracle excluded) and whether the best
    exclusion and best robust pipelines differ by more than the seed spread."""
    ok = df[df["status"] == "ok"]
    fam = {p: fc.family_of_spec({"estimator": PIPELINES[p][0], "detector": PIPELINES[p][1]}) for p in pipes}
    rows = []
    for case in cases:
        sel = ok[ok["case"] == case]
        med = sel.groupby("pipeline")["rms_deg"].median()
        row: dict[str, Any] = {"anomaly": case}
        best: dict[str, str] = {}
        for f in ("none", "exclusion", "robust", "both"):
            cand = [p for p in pipes if fam[p] == f and not p.startswith("ref-") and p in med.index]
            if cand:
                b = min(cand, key=lambda p: med[p])
                best[f] = b
                row[f"best {f}"] = f"{b} ({med[b]:.3g}°)"
            else:
                row[f"best {f}"] = "–"
        if "exclusion" in best and "robust" in best:
            a = sel.loc[sel["pipeline"] == best["exclusion"], "rms_deg"]
            b = sel.loc[sel["pipeline"] == best["robust"], "rms_deg"]
            winner = "exclusion" if med[best["exclusion"]] < med[best["robust"]] else "robust"
            if min(len(a), len(b)) < 2:
                row["exclusion vs robust"] = f"{winner} lower (one seed: no spread to compare with)"
            elif fc.iqr_overlap(a, b):
                row["exclusion vs robust"] = f"{winner} lower; within the seed spread (IQRs overlap)"
            else:
                row["exclusion vs robust"] = f"{winner} lower, by more than the seed spread (IQRs disjoint)"
        rows.append(row)
    return pd.DataFrame(rows).set_index("anomaly")


def main(argv: list[str] | None = None) -> pd.DataFrame:
    sa = fc.parse_study_args(
        "Exclusion versus robust-cost rejection on identical telemetry.", "out/exclusion_vs_robust",
        list(CASES), list(PIPELINES), argv,
        default_pipelines=list(DEFAULT_PIPELINES))
    args, seeds, orbits, train_seeds = sa.args, sa.seeds, sa.orbits, sa.train_seeds
    cases, pipes, t_orbits, t_dur = sa.cases, sa.pipelines, sa.train_orbits, sa.train_duration_s
    t0 = time.perf_counter()
    models = None
    if any("rf" in (PIPELINES[p][1], PIPELINES[p][2]) for p in pipes):
        models = fc.train_models(args.models_dir or args.out / "models", {"all": None}, ["rf"], ["rf"],
                                 seeds=range(train_seeds), n_orbits=t_orbits, duration_s=t_dur,
                                 start_s=args.start_s, max_rows=args.train_rows, n_jobs=args.jobs)["all"]
    t_train = time.perf_counter() - t0
    cells = fc.build_cells(CASES, cases, seeds, orbits, start_s=args.start_s)
    pspecs = specs(pipes, models)
    df = run_study(cells, pspecs, simulate_cell, fc.Evaluate(args.out / "series"), args.out,
                   warm=sc.warm_up(cells, pspecs, simulate_cell, fc.evaluate_run), **sc.runner_kwargs(args))
    df = fc.add_time_to_recover(df, args.out)
    wall = time.perf_counter() - t0
    summ = summary(df, cases, pipes)
    header = (f"## Exclusion versus robust-cost rejection: {orbits:g} orbit(s) from t0 + {args.start_s:g} s, "
              f"seeds 0–{seeds - 1}, {len(df)} runs, {sc.run_time(df, args.jobs)}, this invocation {wall:.0f} s wall "
              f"(training {t_train:.0f} s, {train_seeds} training seed(s) from 10,000)\n\n"
              f"Versions: {fc.versions_line(df)}. Cells: median [IQR] over seeds. Families: none = "
              "L2 estimator without FDIR; exclusion = detector + isolator + ignore on the MEKF (`ref-` = oracle "
              "reference); robust = robust-cost estimator without FDIR; both = exclusion in front of a robust "
              "estimator.\n\n### Summary (generated): best pipeline of each family by median RMS\n\n"
              + to_markdown(summ))
    text = header + "\n" + fc.sections(df, cases, pipes, TABLES)
    fc.write_outputs(df, args.out, text)
    summ.to_csv(args.out / "summary.csv")
    figures(df, cases, pipes, args.out)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, runs.csv/parquet, summary.csv and figures/ in {args.out}",
          file=sys.stderr)
    sc.report_failures(df)
    return df


if __name__ == "__main__":
    sys.exit(sc.exit_code(main()))
