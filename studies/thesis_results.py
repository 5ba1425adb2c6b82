"""The thesis's results chapter (ch. 10) on the testbed, each figure beside the thesis's published one.

``python -m studies.thesis_results [--orbits X] [--seeds N] [--jobs J] [--scheduler tcp://…]
[--anomalies a,b,…] [--pipelines a,b,…] [--out DIR] [--full]``

Everything runs on the thesis EKF (``ekf-thesis``), anomalies from the first step as in the thesis, one orbit
(the thesis's "orbit 1"). Pipelines:

* ``ekf`` — no FDIR;
* ``perfect-<policy>`` — perfect detection and isolation with each recovery method of the author's code
  (``none``, ``ignore``, ``combination``, ``reset``, ``top2``); ``perfect+dt`` — perfect detection, decision-tree
  isolation, ignore (the thesis's dipole figure);
* ``iforest+dt``, ``lof+dt`` — unsupervised detection + supervised isolation, ignore;
* ``dt+dt``, ``rf+rf``, ``svm+svm`` — supervised detection + isolation, ignore (``dt`` = ``dt-10``);
* ``sim70`` … ``sim99`` — simulated detectors of 70/80/90/95/99 % per-step accuracy, perfect isolation, ignore.

The learned components are trained on the study's own database (every anomaly, seeds 10,000 + i) on the
thesis's estimator-independent features (raw vectors, DMD residual, LOF). The thesis metric is the
estimation metric (:func:`testbed.metrics.estimation_metric_deg`), mean over the run. ``comparison.md`` (also at
the top of ``tables.md``) lists each figure the thesis published next to the testbed's, with where and why
they differ.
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
from testbed.runner import run_study

#: Thesis convention: every anomaly on from the first step (its label follows its physical condition).
CASES: dict[str, tuple[list[dict[str, Any]], bool]] = {
    "nominal": EVA_CASES["nominal"],
    "reflection": EVA_CASES["reflection"],
    "panel_dipole": EVA_CASES["panel_dipole"],
    "moon_horizon": EVA_CASES["moon_horizon"],
    "wheel_failure": ([{"name": "wheel_failure", "target": "wheel_y"}], False),
}

EST = "ekf-thesis"
SIM_ACCURACIES = (0.70, 0.80, 0.90, 0.95, 0.99)
#: name -> (detector, isolator, recovery, accuracy)
PIPELINES: dict[str, tuple[str | None, str | None, str | None, float | None]] = {
    "ekf": (None, None, None, None),
    **{f"perfect-{r}": ("perfect", "perfect", r, None) for r in ("none", "ignore", "combination", "reset", "top2")},
    "perfect+dt": ("perfect", "dt", "ignore", None),
    "iforest+dt": ("iforest", "dt", "ignore", None),
    "lof+dt": ("lof", "dt", "ignore", None),
    "dt+dt": ("dt-10", "dt", "ignore", None),
    "rf+rf": ("rf", "rf", "ignore", None),
    "svm+svm": ("svm", "svm", "ignore", None),
    **{f"sim{round(a * 100)}": ("simulated", "perfect", "ignore", a) for a in SIM_ACCURACIES},
}
LEARNED_DETECTORS = ("iforest", "lof", "dt-10", "rf", "svm")
LEARNED_ISOLATORS = ("dt", "rf", "svm")

_GEOM = ("the author's geometry reflected on 4–5 % of the steps, the testbed's (SCENARIO.md, field of view "
         "checked) on ~0.5 % (one ~30 s event per orbit, at sunrise)")
#: What the thesis's nominal 2.32° is made of, measured by the ablation of ``python -m studies.author_telemetry``
#: (docs/results.md, "Ablation"; rows of :data:`ABLATION` below): on the author's own telemetry our filter
#: configured as the author's code (``ekf-author``) reproduces 2.3217°, the thesis text's filter gives 0.305°.
_QUIRKS = ("measured on the author's own telemetry: the thesis text's filter gives 0.305°, the author's "
           "non-chaining update alone (only the last valid sensor of a step counts) 2.585°, every other difference "
           "together < 0.1° (table: ABLATION, docs/results.md)")
#: (difference, effect on ekf-thesis replayed on the author's None run, effect on ekf-author on our preset) in
#: degrees of the orbit-1 estimation metric, from ``python -m studies.author_telemetry`` (2026-12-16, seed 0).
#: This table replaces the earlier "quirks" explanations; rerun the study to refresh it.
ABLATION: list[tuple[str, str, str]] = [
    ("baseline (metric)", "0.305 (ekf-thesis on the author's data)", "8.408 (ekf-author on the preset)"),
    ("sequential updates: last valid only / chained", "+2.281", "−8.256"),
    ("R = 0.5 I / σ² I (both filters switched)", "+1.908", "+69.586 (diverges)"),
    ("metric on the prior / posterior", "+0.004", "−0.007"),
    ("model update: the author's / ours", "−0.076", "−6.133"),
    ("  of it: Algorithm 4.2's ω integrator", "−0.076", "−4.033"),
    ("  of it: the filter's own wheel momentum", "−0.016", "+0.002"),
    ("Φ with T³F³/3 / without", "+1e-7", "−9e-6"),
    ("measurements raw / normalised", "−0.021", "−8e-13"),
    ("fine sun noise-free / σ = 1e-3 (telemetry)", "−1e-4", "−0.002"),
    ("fields of view hemispherical / the preset's (telemetry)", "+0.054", "0.000"),
    ("earth sensor zenith / nadir (telemetry)", "0 (exact)", "0 (exact)"),
    ("every option together", "+2.017 (= 2.322, ekf-author)", "−8.254 (= 0.154, ekf-thesis)"),
    ("the author's controller", "not switchable on recorded telemetry", "not implemented in the testbed"),
]


def ablation_markdown() -> str:
    """:data:`ABLATION` as a Markdown table (what explains the thesis's 2.32°)."""
    from studies._common import to_markdown

    return to_markdown(pd.DataFrame(ABLATION, columns=["difference (author / ours)",
                                                       "ekf-thesis on the author's telemetry",
                                                       "ekf-author on the testbed preset"]), index=False)

#: (case, pipeline, metric column, thesis value, where/why the testbed differs)
THESIS: list[tuple[str, str, str, str, str]] = [
    ("nominal", "ekf", "estimation_metric_mean_deg", "2.32",
     f"same filter and tuning (R = 0.5 I, Q of the author's code); {_QUIRKS}"),
    ("reflection", "ekf", "estimation_metric_mean_deg", "15.94", _GEOM + "; the mean over the orbit scales with it"),
    ("panel_dipole", "ekf", "estimation_metric_mean_deg", "7.50",
     "in SI units the dipole field at the magnetometer is ~95 nT (0.1–0.2°, below the 0.57° noise); the thesis's "
     "large effect came from its nT/T unit mix (44° median magnetometer error while lit, its telemetry); the "
     "testbed's effect is mostly the unmodelled torque. On the author's dipole telemetry ekf-author reproduces "
     "7.497°; filters that fuse every sensor give 23–58° there: the author's last-valid update drops the "
     "corrupted magnetometer whenever a sun sensor is valid"),
    ("moon_horizon", "ekf", "estimation_metric_mean_deg", "2.52 (author's code)",
     "tangent-cone limb instead of the thesis's disc projection; active on < 1 % of steps in both: no real effect"),
    ("wheel_failure", "ekf", "estimation_metric_mean_deg", "35.2 (author's code)",
     "the estimator keeps modelling the commanded torque of the stopped wheel in both; the reference loop here "
     "controls on the truth (replay mode), the author's code closed the loop on the estimate"),
    ("reflection", "perfect-ignore", "estimation_metric_mean_deg", "1.88",
     "ignore removes the reflected sensor on the labelled steps: back to the nominal level in both"),
    ("reflection", "perfect-combination", "estimation_metric_mean_deg", "1.99",
     "reset at every 20th change of the isolated target: one ~30 s event per orbit gives 2 changes, so no reset "
     "happens here and combination = ignore; the author's 4–5 % of reflected steps gave many changes"),
    ("reflection", "perfect-reset", "estimation_metric_mean_deg", "50.16",
     "a re-initialisation with P = I at each change: 2 per orbit here versus many in the author's geometry, so "
     "the testbed's reset is worse than ignore but not catastrophic"),
    ("panel_dipole", "perfect+dt", "estimation_metric_mean_deg", "2.78",
     "excluding the magnetometer while the panels are lit leaves only the sun sensors (the earth sensor is blinded "
     "by the sun in sun following): one vector, the rotation about the sun line is unobserved for the whole sunlit "
     "arc; the dipole itself is small here (SI units), so exclusion costs more than it saves"),
    ("all anomalous", "dt+dt", "accuracy", "0.84–0.85",
     "per-step detection accuracy over the evaluation runs (one orbit per case and seed); the thesis: 30 orbits "
     "of its own anomalies and geometry"),
    ("all anomalous", "rf+rf", "accuracy", "0.944", "as above"),
    ("all anomalous", "svm+svm", "accuracy", "0.977–0.982", "as above"),
    ("all anomalous", "iforest+dt", "flagged_fraction", "never fired",
     "the testbed's isolation forest is thresholded at the χ² gate's 1 % design false-alarm rate"),
    ("all anomalous", "lof+dt", "flagged_fraction", "never fired", "as above"),
]

TABLES = [
    ("estimation_metric_mean_deg", "Thesis estimation metric, mean over the run (deg)", 2),
    ("rms_deg", "Attitude error RMS after the 300 s burn-in (deg)", 2),
    ("during_rms_deg", "Attitude error RMS while the anomaly is active (deg)", 2),
    ("accuracy", "Detection: per-step accuracy", 3),
    ("f05_e", "Detection: event-wise F0.5", 2),
    ("flagged_fraction", "Detection: fraction of steps flagged", 3),
    ("isolation_accuracy", "Isolation accuracy on anomalous steps", 2),
    ("resets", "Re-initialisations per run", 0),
    ("active_fraction", "Fraction of steps with the anomaly active", 4),
    ("cpu_us_per_step", "CPU per step, median (µs)", 0),
]


def comparison(df: pd.DataFrame) -> pd.DataFrame:
    """The thesis's published figures beside the testbed's (median [IQR] over seeds)."""
    from studies._common import fmt as _fmt

    ok = df[df["status"] == "ok"]
    rows = []
    for case, pipe, col, thesis, why in THESIS:
        if case == "all anomalous":
            sel = ok[(ok["pipeline"] == pipe) & (ok["case"] != "nominal")]
        else:
            sel = ok[(ok["pipeline"] == pipe) & (ok["case"] == case)]
        val = _fmt(sel[col].astype(float), 3 if col != "estimation_metric_mean_deg" else 2) if (
            not sel.empty and col in sel) else "not run"
        rows.append({"case": case, "pipeline": pipe, "metric": col, "thesis": thesis, "testbed": val,
                     "where and why the testbed differs": why})
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> pd.DataFrame:
    sa = fc.parse_study_args(
        "The thesis's results chapter beside its published figures.", "out/thesis_results",
        list(CASES), list(PIPELINES), argv)
    args, seeds, orbits, train_seeds = sa.args, sa.seeds, sa.orbits, sa.train_seeds
    cases, pipes, t_orbits, t_dur = sa.cases, sa.pipelines, sa.train_orbits, sa.train_duration_s
    t0 = time.perf_counter()
    learned = [p for p in pipes if any(c in (*LEARNED_DETECTORS, *LEARNED_ISOLATORS) and c != "perfect"
                                       for c in PIPELINES[p][:2] if c)]
    models = None
    if learned:
        dets = sorted({PIPELINES[p][0] for p in learned} & set(LEARNED_DETECTORS))
        isos = sorted({PIPELINES[p][1] for p in learned} & set(LEARNED_ISOLATORS))
        models = fc.train_models(args.models_dir or args.out / "models", {"all": None}, dets, isos,
                                 seeds=range(train_seeds), n_orbits=t_orbits, duration_s=t_dur,
                                 start_s=args.start_s, max_rows=args.train_rows, n_jobs=args.jobs)["all"]
    t_train = time.perf_counter() - t0
    specs = [fc.make_spec(p, EST, *PIPELINES[p][:3], models=models if p in learned else None,
                          accuracy=PIPELINES[p][3]) for p in pipes]
    cells = fc.build_cells(CASES, cases, seeds, orbits, start_s=args.start_s)
    df = run_study(cells, specs, simulate_cell, fc.Evaluate(args.out / "series"), args.out,
                   warm=sc.warm_up(cells, specs, simulate_cell, fc.evaluate_run), **sc.runner_kwargs(args))
    wall = time.perf_counter() - t0
    comp = comparison(df)
    comp_md = to_markdown(comp, index=False)
    (args.out / "comparison.md").write_text(comp_md + "\n")
    comp.to_csv(args.out / "comparison.csv", index=False)
    header = (f"## Thesis results chapter on the testbed (thesis EKF): {orbits:g} orbit(s) from t0 + "
              f"{args.start_s:g} s, seeds 0–{seeds - 1}, {len(df)} runs, {wall:.0f} s wall on {args.jobs} "
              f"worker(s) (training {t_train:.0f} s, {train_seeds} training seed(s) from 10,000)\n\n"
              f"Versions: {fc.versions_line(df)}. The thesis's numbers come from its author's code: they are a "
              "reference, and the testbed is not tuned to hit them. What separates its nominal 2.32° from the "
              "testbed's, measured on the author's own telemetry (`python -m studies.author_telemetry`):\n\n"
              + ablation_markdown() + "\n\n"
              "### The thesis's figures beside the testbed's\n\n" + comp_md)
    text = header + "\n" + fc.sections(df, cases, pipes, TABLES)
    fc.write_outputs(df, args.out, text)
    figures(df, cases, pipes, args.out)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, comparison.md/csv, runs.csv/parquet and figures/ in {args.out}",
          file=sys.stderr)
    sc.report_failures(df)
    return df


if __name__ == "__main__":
    np.seterr(invalid="ignore")
    sys.exit(sc.exit_code(main()))
