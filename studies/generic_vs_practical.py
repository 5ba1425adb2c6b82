"""Generic versus practical training: detectors and isolators trained on one anomaly family, tested on both.

``python -m studies.generic_vs_practical [--orbits X] [--seeds N] [--jobs J] [--scheduler tcp://…]
[--anomalies a,b,…] [--pipelines a,b,…] [--out DIR] [--full]``

One training database (:func:`fdir.dataset.build`, every anomaly, seeds 10,000 + i, disjoint from the
evaluation seeds 0, 1, …) and three training subsets of its runs (:func:`fdir.train.fit_component` on a row
mask): **generic** faults only (bias, drift, noise, stuck, …), **practical** (physical) anomalies only
(reflection, moon, dipole, wheel failure/ramp/oscillation) and **both**; the nominal run is in every subset.
Each subset trains a detector (random forest ``rf``, decision tree ``dt-10``) and a random-forest isolator,
run as detector + isolator + ignore on the MEKF. Evaluation: practical and generic cases of
:mod:`studies.estimator_vs_anomaly` on seeds 0, 1, …; the transfer matrices give, per training subset
(rows) and test family (columns), the event-wise F0.5 and the attitude error RMS (median [IQR] over the
family's cases and seeds), with the MEKF without FDIR and the perfect oracle as references.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
import pandas as pd

from studies import _common as sc
from studies import _fdir_common as fc
from studies._common import CASES as EVA_CASES
from studies._common import figures, simulate_cell, to_markdown
from studies._common import fmt as _fmt
from testbed.runner import run_study

PRACTICAL_CASES = ("reflection", "moon_horizon", "panel_dipole", "wheel_failure")
GENERIC_CASES = ("bias_mag", "drift_sun_fine", "noise_x5_nadir", "stuck_mag", "dropout_sun_fine", "spikes_sun_fine")
CASES: dict[str, tuple[list[dict[str, Any]], bool]] = {
    c: EVA_CASES[c] for c in ("nominal", *PRACTICAL_CASES, *GENERIC_CASES)}

#: training subsets of the anomaly registry (read in :func:`subset_names` after ``--plugin`` modules registered theirs)
SUBSETS: tuple[str, ...] = ("generic", "practical", "both")


def subset_names(subset: str) -> tuple[str, ...] | None:
    """The anomaly registry names of a training subset (None: all)."""
    return {"generic": fc.GENERIC, "practical": fc.PRACTICAL, "both": None}[subset]
DETECTORS = ("rf", "dt-10")
#: name -> (detector, training subset); every learned pipeline isolates with the rf isolator of its subset
PIPELINES: dict[str, tuple[str | None, str | None]] = {
    "mekf": (None, None),
    "ref-perfect": ("perfect", None),
    **{f"{d}-{s}": (d, s) for d in DETECTORS for s in SUBSETS},
}
TABLES = [
    ("f05_e", "Detection: event-wise F0.5", 2),
    ("false_alarms_per_h", "Detection: false alarms per hour of nominal time", 1),
    ("isolation_accuracy", "Isolation accuracy on anomalous steps", 2),
    ("rms_deg", "Attitude error RMS after the 300 s burn-in (deg)", 2),
    ("during_rms_deg", "Attitude error RMS while the anomaly is active (deg)", 2),
    ("cpu_us_per_step", "CPU per step, median (µs)", 0),
]


def transfer(df: pd.DataFrame, column: str, pipes: list[str], digits: int = 2) -> pd.DataFrame:
    """Pipeline (training subset) × test family matrix of ``column``: median [IQR] over cases and seeds."""
    ok = df[(df["status"] == "ok") & (df["case"] != "nominal")]
    out = pd.DataFrame(index=pipes, columns=["practical", "generic"], dtype=object)
    out.index.name = "detector-training set"
    for p in pipes:
        for fam in out.columns:
            sel = ok[(ok["pipeline"] == p) & (ok["anomaly_family"] == fam)]
            out.loc[p, fam] = _fmt(sel[column].astype(float), digits) if column in sel else "–"
    return out


def main(argv: list[str] | None = None) -> pd.DataFrame:
    sa = fc.parse_study_args(
        "Detectors trained on generic / practical / both anomaly families.", "out/generic_vs_practical",
        list(CASES), list(PIPELINES), argv)
    args, seeds, orbits, train_seeds = sa.args, sa.seeds, sa.orbits, sa.train_seeds
    cases, pipes, t_orbits, t_dur = sa.cases, sa.pipelines, sa.train_orbits, sa.train_duration_s
    t0 = time.perf_counter()
    used = sorted({PIPELINES[p][1] for p in pipes if PIPELINES[p][1]})
    dets = sorted({PIPELINES[p][0] for p in pipes if PIPELINES[p][1]})
    paths = fc.train_models(args.models_dir or args.out / "models", {s: subset_names(s) for s in used}, dets, ["rf"],
                            seeds=range(train_seeds), n_orbits=t_orbits, duration_s=t_dur, start_s=args.start_s,
                            max_rows=args.train_rows, n_jobs=args.jobs) if used else {}
    t_train = time.perf_counter() - t0
    specs = []
    for p in pipes:
        det, sub = PIPELINES[p]
        if det is None:
            specs.append(fc.make_spec(p, "mekf"))
        elif sub is None:
            specs.append(fc.make_spec(p, "mekf", det, "perfect", "ignore"))
        else:
            specs.append(fc.make_spec(p, "mekf", det, "rf", "ignore", paths[sub], training_set=sub))
    cells = fc.build_cells(CASES, cases, seeds, orbits, start_s=args.start_s)
    df = run_study(cells, specs, simulate_cell, fc.Evaluate(args.out / "series"), args.out,
                   warm=sc.warm_up(cells, specs, simulate_cell, fc.evaluate_run), **sc.runner_kwargs(args))
    wall = time.perf_counter() - t0
    learned = [p for p in pipes if PIPELINES[p][1]]
    refs = [p for p in pipes if not PIPELINES[p][1]]
    mats = []
    for col, title, digits in (("f05_e", "event-wise F0.5", 2), ("rms_deg", "attitude error RMS (deg)", 2),
                               ("isolation_accuracy", "isolation accuracy", 2)):
        m = transfer(df, col, learned + refs, digits)
        m.to_csv(args.out / f"transfer_{col}.csv")
        mats.append(f"\n### Transfer matrix: {title} (rows: detector-training set; columns: test family)\n\n"
                    + to_markdown(m))
    header = (f"## Generic versus practical training: {orbits:g} orbit(s) from t0 + {args.start_s:g} s, "
              f"evaluation seeds 0–{seeds - 1}, training seeds 10,000–{10_000 + train_seeds - 1}, {len(df)} runs, "
              f"{sc.run_time(df, args.jobs)}, this invocation {wall:.0f} s wall (training {t_train:.0f} s)\n\n"
              f"Versions: {fc.versions_line(df)}. Every learned pipeline: detector + random-forest isolator "
              "trained on the named subset, ignore, MEKF. Practical test cases: "
              f"{', '.join(c for c in PRACTICAL_CASES if c in cases)}; generic: "
              f"{', '.join(c for c in GENERIC_CASES if c in cases)}.\n" + "".join(mats))
    text = header + "\n" + fc.sections(df, cases, pipes, TABLES)
    fc.write_outputs(df, args.out, text)
    figures(df, cases, pipes, args.out)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, transfer_*.csv, runs.csv/parquet and figures/ in {args.out}",
          file=sys.stderr)
    sc.report_failures(df)
    return df


if __name__ == "__main__":
    np.seterr(invalid="ignore")
    sys.exit(sc.exit_code(main()))
