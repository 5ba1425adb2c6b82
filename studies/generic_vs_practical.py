"""Generic versus practical training: detectors and isolators trained on one anomaly family, tested on both.

``python -m studies.generic_vs_practical [--scenario dispersed|thesis|FILE] [--orbits X] [--seeds N] [--jobs J]
[--scheduler tcp://…] [--anomalies a,b,…] [--pipelines a,b,…] [--train-seeds N] [--train-duration-s S]
[--out DIR] [--full]``

Held-out split (issue 13 item 4). On the dispersed preset (the default, ``scenarios/dispersed.toml``) every run
is one draw of :func:`testbed.dispersions.disperse`: the **evaluation** runs (seeds 0, 1, …) in the evaluation
stream, one per (case, seed) as in :mod:`studies.estimator_vs_anomaly` (:func:`studies._common.build_cells`);
the **training** database (:func:`fdir.dataset.build` through :func:`studies._fdir_common.train_models`, every
anomaly, seeds 10,000 + i, and the DMD/LOF fit runs 20,000 + i) in the training stream. No training run shares a
(TLE, epoch, anomaly onset) with an evaluation run: the study checks this on the recorded runs and writes both
sets (``training_runs.csv``, ``evaluation_runs.csv``). ``--scenario thesis`` is the thesis preset with
dispersions off, where training and evaluation fly the same orbit (the check then lists the shared geometries).

Three training subsets of the database's runs (:func:`fdir.train.fit_component` on a row mask): **generic**
faults only (bias, drift, noise, stuck, …), **practical** (physical) anomalies only (reflection, moon, dipole,
wheel failure/ramp/oscillation) and **both**; the nominal run is in every subset. Each subset trains a detector
(random forest ``rf``, decision tree ``dt-10``) and a random-forest isolator, run as detector + isolator + ignore
on the MEKF, with the MEKF without FDIR and the perfect oracle as references.

Transfer matrices: per pipeline (rows) and test family (columns) the median [95 % CI of the median] over the
family's runs (cases × seeds) and n; F0.5 over the runs in which the anomaly occurred at least once. Paired
verdicts: each single-family subset against ``both`` with the same detector, per test family, matched on
(case, seed), Holm-corrected over the comparisons of each metric's table (:func:`testbed.statistics.
paired_verdicts`).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from studies import _common as sc
from studies import _fdir_common as fc
from studies._common import CASES as EVA_CASES
from studies._common import figures, simulate_cell, to_markdown
from studies._common import fmt as _fmt
from testbed.runner import StudyError, run_study

if TYPE_CHECKING:
    from testbed.runner import Cell
    from testbed.scenario import Scenario

PRACTICAL_CASES = ("reflection", "moon_horizon", "panel_dipole", "wheel_failure")
GENERIC_CASES = ("bias_mag", "drift_sun_fine", "noise_x5_nadir", "stuck_mag", "dropout_sun_fine", "spikes_sun_fine")
CASES: dict[str, tuple[list[dict[str, Any]], bool]] = {
    c: EVA_CASES[c] for c in ("nominal", *PRACTICAL_CASES, *GENERIC_CASES)}
DEFAULT_SCENARIO = "dispersed"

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
#: transfer-matrix metrics: column, title, digits, unit of the paired difference
TRANSFER = (("f05_e", "event-wise F0.5", 2, ""), ("rms_deg", "attitude error RMS (deg)", 2, "°"),
            ("isolation_accuracy", "isolation accuracy", 2, ""))
FAMILIES = ("practical", "generic")
#: what makes two runs the same geometry (issue 13 item 4)
GEOMETRY_KEY = ("tle_line1", "tle_line2", "start_jd", "onset_s")


# ---------------------------------------------------------------------------------------------- tables
def _transfer_rows(df: pd.DataFrame, column: str) -> pd.DataFrame:
    """The finished anomalous runs a transfer matrix of ``column`` summarises (F0.5: only runs in which the
    anomaly occurred, since event-wise recall is undefined without an event)."""
    ok = df[(df["status"] == "ok") & (df["case"] != "nominal")]
    if column == "f05_e" and "active_fraction" in ok:
        ok = ok[ok["active_fraction"].astype(float) > 0]
    return ok


def transfer(df: pd.DataFrame, column: str, pipes: list[str], digits: int = 2) -> pd.DataFrame:
    """Pipeline (training subset) × test family matrix of ``column``: median [95 % CI of the median] over the
    family's runs (cases × seeds, :func:`studies._common.fmt`) and n (runs) per family."""
    ok = _transfer_rows(df, column)
    cols = [c for fam in FAMILIES for c in (fam, f"n {fam}")]
    out = pd.DataFrame(index=pipes, columns=cols, dtype=object)
    out.index.name = "detector-training set"
    for p in pipes:
        for fam in FAMILIES:
            sel = ok[(ok["pipeline"] == p) & (ok["anomaly_family"] == fam)]
            x = sel[column].astype(float).dropna() if column in sel else pd.Series(dtype=float)
            out.loc[p, fam] = _fmt(x, digits)
            out.loc[p, f"n {fam}"] = int(x.size)
    return out


def transfer_pairs(pipes: Sequence[str]) -> list[tuple[str, str]]:
    """Each single-family training subset against ``both`` with the same detector (both in ``pipes``)."""
    return [(f"{d}-{s}", f"{d}-both") for d in DETECTORS for s in ("generic", "practical")
            if f"{d}-{s}" in pipes and f"{d}-both" in pipes]


def transfer_verdicts(df: pd.DataFrame, column: str, pipes: Sequence[str], unit: str = "",
                      seed: int = 0) -> pd.DataFrame:
    """Paired verdicts of :func:`transfer_pairs` per test family on ``column``: runs matched on (case, seed),
    difference ``a − b``, Holm over every comparison of the table (:func:`testbed.statistics.paired_verdicts`)."""
    from testbed.statistics import paired_verdicts

    pairs = transfer_pairs(pipes)
    ok = _transfer_rows(df, column)
    if not pairs or column not in ok or ok.empty:
        return pd.DataFrame(columns=["row", "a", "b", "n", "median_diff", "ci_low", "ci_high", "p", "p_holm",
                                     "verdict"])
    return paired_verdicts(ok, column, "anomaly_family", "pipeline", ["case", "seed"], pairs,
                           np.random.default_rng(seed), row_order=list(FAMILIES), unit=unit)


# ---------------------------------------------------------------------------------------------- held-out check
def evaluation_geometry(cells: Sequence[Cell]) -> pd.DataFrame:
    """One row per evaluation run: case, seed, cell key, scenario hash, TLE, start (JD) and anomaly onset (s;
    NaN for the nominal case), read from the run's concrete scenario."""
    from testbed.environment import start_time

    rows = []
    for c in cells:
        s = c.scenario.replace(seed=c.seed)  # what simulate_cell simulates
        jd, fr = start_time(s)
        onset = float(s.anomalies[0].as_dict().get("onset_s", 0.0)) if s.anomalies else float("nan")
        rows.append({"set": "evaluation", "case": c.case, "seed": c.seed, "cell_key": c.key,
                     "scenario_hash": s.content_hash(), "tle_line1": s.orbit.tle_line1,
                     "tle_line2": s.orbit.tle_line2, "start_jd": jd + fr, "onset_s": onset})
    return pd.DataFrame(rows)


def training_geometry(paths: dict[str, Path]) -> pd.DataFrame:
    """Every run the study's models learned from (database and feature-fit runs), from the model files
    (:func:`studies._fdir_common.train_models` records them with the scenario that was simulated)."""
    rows: dict[str, dict[str, Any]] = {}
    for p in paths.values():
        for r in fc.load_models(p).get("training_runs", []):
            rows.setdefault(r["run_id"], dict(r))
    return pd.DataFrame(list(rows.values()))


def _key(df: pd.DataFrame, cols: Sequence[str]) -> pd.Series:
    def one(r: pd.Series) -> tuple[Any, ...]:
        out = []
        for c in cols:
            v = r[c]
            if c == "start_jd":
                v = round(float(v), 9)  # 0.1 ms: the same start, not float noise
            elif c == "onset_s":
                v = "none" if not np.isfinite(float(v)) else round(float(v), 6)
            out.append(v)
        return tuple(out)

    return df.apply(one, axis=1) if len(df) else pd.Series(dtype=object)


def shared_geometry(training: pd.DataFrame, evaluation: pd.DataFrame,
                    key: Sequence[str] = GEOMETRY_KEY) -> pd.DataFrame:
    """The (training run, evaluation run) pairs with the same ``key`` (default TLE, start epoch and anomaly
    onset; a nominal run has no onset). Empty when the training set is held out."""
    if training.empty or evaluation.empty:
        return pd.DataFrame(columns=["run_id", "case", "seed"])
    tk, ek = _key(training, key), _key(evaluation, key)
    hits = [(i, j) for j, k in ek.items() for i in tk.index[tk == k]]
    return pd.DataFrame([{"run_id": training.loc[i, "run_id"], "case": evaluation.loc[j, "case"],
                          "seed": evaluation.loc[j, "seed"]} for i, j in hits], columns=["run_id", "case", "seed"])


# ---------------------------------------------------------------------------------------------- command line
def parse_args(argv: list[str] | None) -> tuple[fc.StudyArgs, Scenario]:
    """The FDIR studies' command line (:func:`studies._fdir_common.add_common_args`) plus ``--scenario``;
    checked (exit 2 before anything is created)."""
    ap = argparse.ArgumentParser(description="Detectors trained on generic / practical / both anomaly families.")
    fc.add_common_args(ap, "out/generic_vs_practical", 2, 1.0, list(CASES), list(PIPELINES))
    sc.add_scenario_arg(ap, DEFAULT_SCENARIO)
    args = ap.parse_args(argv)
    sc.check_out(ap, args.out)
    base = sc.load_scenario(ap, args)
    sc.load_plugins(ap, args)
    try:
        seeds, orbits, train_seeds = fc.resolve_sizes(args, 2, 1.0)
        cases = sc.parse_list(args.anomalies, list(CASES), "anomalies")
        pipes = sc.parse_list(args.pipelines, list(PIPELINES), "pipelines")
        t_orbits, t_dur = fc.train_length(args, orbits)
        if base.dispersions is not None and base.dispersions.enabled and args.start_s:
            raise sc.StudyUsageError(f"--start-s: {args.start_s:g} with the dispersed scenario {base.name!r}; its "
                                     "runs draw their epoch and orbit phase (a fixed start would undo it)")
    except (StudyError, sc.StudyUsageError) as exc:
        ap.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    return fc.StudyArgs(args, seeds, orbits, train_seeds, cases, pipes, t_orbits, t_dur), base


def _verdict_section(v: pd.DataFrame, title: str) -> str:
    if v.empty:
        return ""
    rows = [f"| {r.row} | {r.a} − {r.b} | {r.n} | {r.verdict} |" for r in v.itertuples()]
    return (f"\n### Paired verdicts, {title}: single-family training − both\n\nRuns matched on (case, seed); median "
            "paired difference with a 95 % bootstrap CI and the two-sided Wilcoxon signed-rank p, Holm-corrected "
            f"over the {len(v)} comparisons of this table; a verdict needs both the corrected p < 0.05 and a CI "
            "that excludes 0.\n\n| test family | pair | n | verdict |\n|---|---|---|---|\n" + "\n".join(rows) + "\n")


def main(argv: list[str] | None = None) -> pd.DataFrame:
    sa, base = parse_args(argv)
    args, seeds, orbits, train_seeds = sa.args, sa.seeds, sa.orbits, sa.train_seeds
    cases, pipes, t_orbits, t_dur = sa.cases, sa.pipelines, sa.train_orbits, sa.train_duration_s
    t0 = time.perf_counter()
    used = sorted({PIPELINES[p][1] for p in pipes if PIPELINES[p][1]})
    dets = sorted({PIPELINES[p][0] for p in pipes if PIPELINES[p][1]})
    paths = fc.train_models(args.models_dir or args.out / "models", {s: subset_names(s) for s in used}, dets, ["rf"],
                            seeds=range(train_seeds), n_orbits=t_orbits, duration_s=t_dur, start_s=args.start_s,
                            max_rows=args.train_rows, n_jobs=args.jobs, base=base) if used else {}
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
    cells = sc.build_cells(cases, seeds, orbits, base=base, start_s=args.start_s, table=CASES)
    df = run_study(cells, specs, simulate_cell, fc.Evaluate(args.out / "series"), args.out,
                   warm=sc.warm_up(cells, specs, simulate_cell, fc.evaluate_run), **sc.runner_kwargs(args))
    wall = time.perf_counter() - t0
    # ---- the held-out check on the recorded runs
    ev_geo = evaluation_geometry(cells)
    tr_geo = training_geometry(paths)
    ev_geo.to_csv(args.out / "evaluation_runs.csv", index=False)
    tr_geo.to_csv(args.out / "training_runs.csv", index=False)
    shared = shared_geometry(tr_geo, ev_geo)
    shared_orbit = shared_geometry(tr_geo, ev_geo, ("tle_line1", "tle_line2", "start_jd"))
    if tr_geo.empty:
        check = "no learned pipeline: no training runs."
    else:
        check = (f"{shared['run_id'].nunique()} of the {len(tr_geo)} training runs (database and feature-fit) share "
                 f"a (TLE, epoch, anomaly onset) with one of the {len(ev_geo)} evaluation runs; "
                 f"{shared_orbit['run_id'].nunique()} share even the TLE and epoch "
                 "(`training_runs.csv`, `evaluation_runs.csv`).")
    learned = [p for p in pipes if PIPELINES[p][1]]
    refs = [p for p in pipes if not PIPELINES[p][1]]
    mats = []
    for col, title, digits, unit in TRANSFER:
        m = transfer(df, col, learned + refs, digits)
        m.to_csv(args.out / f"transfer_{col}.csv")
        v = transfer_verdicts(df, col, pipes, unit)
        v.to_csv(args.out / f"verdicts_{col}.csv", index=False)
        note = " (runs in which the anomaly occurred)" if col == "f05_e" else ""
        mats.append(f"\n### Transfer matrix: {title}{note} (rows: detector-training set; columns: test family, "
                    "median [95 % CI of the median] over its cases × seeds, n runs)\n\n" + to_markdown(m) + "\n"
                    + _verdict_section(v, title))
    dispersed = base.dispersions is not None and base.dispersions.enabled
    what = ("dispersed runs: evaluation and training drawn in disjoint generator streams (docs/dispersions.md)"
            if dispersed else "dispersions off: training and evaluation fly the same orbit")
    header = (f"## Generic versus practical training, scenario `{base.name}` ({what}): {orbits:g} orbit(s), "
              f"n = {seeds} evaluation run(s) per case (seeds 0–{seeds - 1}), training seeds "
              f"10,000–{10_000 + train_seeds - 1} ({t_dur or t_orbits * 1.0:g} {'s' if t_dur else 'orbit(s)'} "
              f"each), {len(df)} replays, {sc.run_time(df, args.jobs)}, this invocation {wall:.0f} s wall "
              f"(training {t_train:.0f} s)\n\n"
              f"Versions: {fc.versions_line(df)}. Every learned pipeline: detector + random-forest isolator "
              "trained on the named subset, ignore, MEKF. Practical test cases: "
              f"{', '.join(c for c in PRACTICAL_CASES if c in cases)}; generic: "
              f"{', '.join(c for c in GENERIC_CASES if c in cases)}.\n\nHeld-out check: {check}\n" + "".join(mats))
    text = header + "\n" + fc.sections(df, cases, pipes, TABLES)
    fc.write_outputs(df, args.out, text)
    figures(df, cases, pipes, args.out)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, transfer_*.csv, verdicts_*.csv, training_runs.csv, evaluation_runs.csv, "
          f"runs.csv/parquet and figures/ in {args.out}", file=sys.stderr)
    sc.report_failures(df)
    return df


if __name__ == "__main__":
    np.seterr(invalid="ignore")
    sys.exit(sc.exit_code(main()))
