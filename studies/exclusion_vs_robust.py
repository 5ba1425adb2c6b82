"""Exclusion (detect → isolate → ignore) versus robust-cost rejection: controlled families, tuned on a tuning set.

``python -m studies.exclusion_vs_robust [--scenario dispersed|thesis|FILE] [--orbits X] [--seeds N]
[--tuning-seeds M] [--tuning-trials K] [--search-seed S] [--exclusion chi2w-ss,rf-rf] [--anomalies a,b,…]
[--pipelines mekf.l2,…] [--jobs J] [--out DIR] [--full]`` (the runner options: docs/studies.md)

Columns: each base estimator (the MEKF and the factor graph) in four forms (:mod:`studies._tuning`): ``l2`` (the
L2 cost, no FDIR), ``excl`` (L2 + detect–isolate–exclude: χ² window gate + solution separation, or the random-forest
detector + isolator), ``robust`` (Huber, Cauchy or GNC cost) and ``both`` (robust cost with exclusion in front).
So every comparison of two forms is on one base estimator, never the factor graph against the MEKF.

Procedure.

1. **Training** (only when an ``rf-rf`` member is in a budget): the random-forest detector and isolator are
   trained on runs drawn from the scenario's dispersions in the **training** stream (seeds 10,000 + i;
   :func:`fdir.dataset.build`), so no training run shares its orbit, epoch or anomaly onset with a tuning or
   evaluation run.
2. **Tuning**: every family gets the same budget of ``--tuning-trials`` configurations (members' defaults, then a
   seeded random draw from the grid of gate α, kernel threshold and process-noise scale, :func:`studies._tuning.
   trials`), each run on the **tuning set**: seeds 1000 + i, dispersions drawn in the ``tuning`` stream. The
   family's configuration is the one of lowest geometric mean over the cases of its median RMS over the tuning
   runs (:func:`studies._tuning.select`). Every trial's score and the chosen values are printed.
3. **Evaluation**: the chosen configuration of each family on the **evaluation set** (seeds 0 … n − 1, the
   ``evaluation`` stream; the same runs for every family, so comparisons are paired). Tables: median [95 % CI of the
   median] over the n runs with n stated; verdicts: the best exclusion form against the best robust form per base
   estimator and case (median paired difference, bootstrap CI, Wilcoxon, Holm over the table's cells:
   :func:`testbed.statistics.paired_verdicts`).

Headline metrics per family and case: RMS after the burn-in, sunlit and eclipse RMS, time to recover, lock-out
rate (runs whose RMS after the anomaly stays above 3× the family's median nominal RMS), divergence rate, and for
the FDIR and robust forms the detection delay, false alarms per hour on the fault-free (nominal) runs and the
corrected event-wise F0.5 (:mod:`fdir.metrics`; a robust estimator is scored by its weights, score = 1 − w of the
target sensor, a step flagged at w < 0.5).

Written to ``--out``: ``tables.md`` (also printed), ``tuning.csv`` (every trial and its score), ``chosen.csv``,
``verdicts.csv``, ``runs.csv``/``runs.parquet`` (evaluation runs), ``tuning/runs.csv`` (tuning runs), ``figures/``.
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

from studies import _common as sc
from studies import _fdir_common as fc
from studies import _tuning as tu
from studies._common import CASES as EVA_CASES
from studies._common import figures, simulate_cell, to_markdown
from testbed.runner import PipelineSpec, run_study

#: Anomaly cases (format of ``studies._common.CASES``): practical from the first step, generic windowed. On the
#: dispersed preset each run draws the anomaly's onset, duration and size (docs/dispersions.md).
CASES: dict[str, tuple[list[dict[str, Any]], bool]] = {
    "nominal": EVA_CASES["nominal"],
    "reflection": EVA_CASES["reflection"],
    "reflection_graded": EVA_CASES["reflection_graded"],
    # flown with yaw steering / with the coils' field on the magnetometer (sc.SCENARIO_CASES, applied by name)
    "reflection_yaw": sc.SCENARIO_CASES["reflection_yaw"][:2],
    "coil_coupling": sc.SCENARIO_CASES["coil_coupling"][:2],
    "coil_blanked": sc.SCENARIO_CASES["coil_blanked"][:2],
    "albedo": EVA_CASES["albedo"],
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
#: The default cases: the fault-free runs (false alarms, the nominal RMS that time to recover and lock-out refer
#: to), a practical anomaly, an actuator failure and four generic faults of different kinds.
DEFAULT_CASES = ("nominal", "reflection", "reflection_graded", "panel_dipole", "wheel_failure", "bias_mag_0.05",
                 "spikes_30deg_sun_fine", "stuck_mag")
#: The table's columns: ``<base>.<form>``.
FAMILIES = tuple(f"{b}.{f}" for b in tu.BASES for f in tu.FORMS)

#: Default sizes (cost: docs/studies.md, about 14 min on an idle 2-core machine): 0.3-orbit runs of the dispersed
#: preset, n = 10 evaluation runs per cell (the paired tests need n >= 6 to reach p < 0.05 at all), 3 tuning runs
#: per case, 4 trials per family.
#: ``--full``: 1-orbit runs, 50 evaluation runs, 20 tuning runs, 12 trials, 5 training seeds.
DEFAULT_SCENARIO = "dispersed"
DEFAULT_SEEDS, DEFAULT_ORBITS, DEFAULT_TUNING_SEEDS, DEFAULT_TRIALS = 10, 0.3, 3, 4
FULL = {"seeds": 50, "orbits": 1.0, "tuning_seeds": 20, "trials": 12, "train_seeds": 5}
#: Tuning seeds are 1000 + i (evaluation 0 … n − 1, training 10,000 + i): no seed is shared between the sets.
TUNING_SEED_OFFSET = 1000

TABLES = [
    ("rms_deg", "Attitude error RMS (deg), after the 300 s burn-in", 2),
    ("sunlit_rms_deg", "Attitude error RMS in sunlight (deg), after the burn-in", 2),
    ("eclipse_rms_deg", "Attitude error RMS in eclipse (deg), after the burn-in", 2),
    ("time_to_recover_s", "Time to recover (s): from the anomaly's end to 3× the family's nominal RMS held "
     "for 60 s (inf: never)", 0),
    ("delay_median_s", "Detection: median delay (s)", 0),
    ("f05_e", "Detection: corrected event-wise F0.5 (robust forms: weights as scores, flag w < 0.5)", 2),
    ("during_rms_deg", "Attitude error RMS while the anomaly is active (deg)", 2),
    ("after_rms_deg", "Attitude error RMS after the anomaly (deg; after its end, outside its label)", 2),
    ("recall_e", "Detection: event-wise recall", 2),
    ("isolation_accuracy", "Isolation accuracy on anomalous steps (robust: the sensor of lowest weight)", 2),
    ("wrong_exclusion_rate", "Wrong-exclusion rate (exclusions of a healthy sensor / exclusions)", 2),
    ("cpu_us_per_step", "CPU per step, median (µs; replay loop: FDIR + estimator)", 0),
]
#: Paired verdicts of the best exclusion form against the best robust form, per base estimator.
PAIRS = tuple((f"{b}.excl", f"{b}.robust") for b in tu.BASES)


# ---------------------------------------------------------------------------------------------- evaluation
class Evaluate:
    """One result row (:func:`studies._fdir_common.evaluate_run`) plus the sunlit and eclipse RMS
    (:func:`testbed.metrics.phase_rms_deg`) from the error series it writes. Picklable."""

    def __init__(self, series_dir: Path | None) -> None:
        self.series_dir = None if series_dir is None else Path(series_dir)

    def __call__(self, cell: Any, pipeline: PipelineSpec, tel: Any) -> dict[str, Any]:
        from testbed import metrics

        row = fc.evaluate_run(cell, pipeline, tel, self.series_dir)
        if self.series_dir is not None:
            d = np.load(self.series_dir / f"{cell.key}__{pipeline.name}.npz")
            ph = metrics.phase_rms_deg(d["err_deg"].astype(float), d["eclipse"], d["t_s"] >= fc.BURN_IN_S)
            row["sunlit_rms_deg"], row["eclipse_rms_deg"] = ph["sunlit_rms"], ph["eclipse_rms"]
        return row


def spec_of(name: str, cfg: tu.Config, models: Path | None) -> PipelineSpec:
    """The pipeline of a configuration: its registry names, the overrides (applied by
    :func:`studies._fdir_common.build_pipeline`) and the full configuration with the overrides in it."""
    import estimators

    ov, dov = cfg.estimator_overrides(), cfg.detector_overrides()
    needs = "rf" in (cfg.detector, cfg.isolator)
    spec = fc.make_spec(name, cfg.estimator, cfg.detector, cfg.isolator, "ignore" if cfg.detector else None,
                        models if needs else None, estimator_overrides=ov, detector_overrides=dov,
                        tuned_family=cfg.family, tuned_member=cfg.member, tuned=cfg.label())
    est = estimators.make(cfg.estimator, **ov)
    cls = type(est)
    spec.params["config"]["estimator"] = {"estimator": cfg.estimator, "class": f"{cls.__module__}.{cls.__qualname__}",
                                          **est.get_params()}
    if dov:
        spec.params["config"]["detector_overrides"] = dov
    return spec


def add_lockout(df: pd.DataFrame) -> pd.DataFrame:
    """``locked_out``: the run's RMS after the anomaly above ``RECOVERY_FACTOR`` (3) × the same pipeline's median
    nominal RMS (NaN for nominal runs and where the run has no after-anomaly steps)."""
    from testbed.metrics import RECOVERY_FACTOR

    df = df.copy()
    df["locked_out"] = np.nan
    if "after_rms_deg" not in df or "rms_deg" not in df:
        return df
    ok = df["status"] == "ok"
    nom = df[ok & (df["case"] == "nominal")].groupby("pipeline")["rms_deg"].median()
    sel = ok & (df["case"] != "nominal") & df["after_rms_deg"].notna() & df["pipeline"].isin(nom.index)
    ref = df.loc[sel, "pipeline"].map(nom).astype(float)
    df.loc[sel, "locked_out"] = (df.loc[sel, "after_rms_deg"].astype(float) > RECOVERY_FACTOR * ref).astype(float)
    return df


# ---------------------------------------------------------------------------------------------- text
def chosen_table(tuning: pd.DataFrame, trial_of: dict[str, tu.Config]) -> pd.DataFrame:
    """Per family: the chosen member and values, its tuning score and the trials it was chosen from."""
    rows = []
    for fam, g in tuning.groupby("family", sort=False):
        ch = g[g["chosen"]]
        if ch.empty:
            rows.append({"family": fam, "member": "none eligible", "values": "–", "tuning score (deg)": "–",
                         "trials": len(g)})
            continue
        cfg = trial_of[ch["trial"].iloc[0]]
        rows.append({"family": fam, "member": cfg.member, "values": cfg.values(),
                     "tuning score (deg)": f"{ch['score_deg'].iloc[0]:.3g}", "trials": len(g)})
    return pd.DataFrame(rows).set_index("family")


def trial_table(tuning: pd.DataFrame, cases: list[str]) -> pd.DataFrame:
    """Every trial: configuration, median RMS per tuning case, failed runs (not eligible), score, chosen."""
    t = tuning.copy()
    out = pd.DataFrame({"family": t["family"], "trial": t["trial"], "configuration": t["config"],
                        **{c: t[f"median_{c}"].map(lambda x: f"{x:.3g}") for c in cases},
                        "failed runs": t["failed"],
                        "score (deg)": t["score_deg"].map(lambda x: f"{x:.3g}"),
                        "chosen": t["chosen"].map({True: "**yes**", False: ""})})
    return out.set_index("family")


def headline(df: pd.DataFrame, cases: list[str], pipes: list[str], header: str, chosen: pd.DataFrame,
             trials_md: str, verdicts: str) -> str:
    """The study's Markdown: header, chosen values, verdicts, headline metric tables, the rest, the trials."""
    parts = [header, "\n### Chosen configurations (on the tuning set)\n\n" + to_markdown(chosen), verdicts]
    for col, title, digits in TABLES[:6]:
        if col in df and df[col].notna().any():
            parts.append(f"\n### {title}\n\n" + to_markdown(sc.table(df, col, cases, pipes, digits)))
    if "nominal" in cases and "false_alarms_per_h" in df:
        parts.append("\n### Detection: false alarms per hour on the fault-free (nominal) runs\n\n"
                     + to_markdown(sc.table(df, "false_alarms_per_h", ["nominal"], pipes, 1)))
    lock = sc.rate_table(df, "locked_out", cases, pipes)
    if not lock.empty:
        parts.append("\n### Lock-out rate: runs whose RMS after the anomaly stays above 3× the family's median "
                     "nominal RMS, k/n\n\n" + to_markdown(lock))
    div = sc.rate_table(df.assign(diverged=df["diverged"].astype(float)) if "diverged" in df else df, "diverged",
                     cases, pipes)
    if not div.empty:
        parts.append("\n### Divergence rate (`testbed.metrics.diverged`), k/n\n\n" + to_markdown(div))
    parts.append(fc.sections(df, cases, pipes, TABLES[6:]).rstrip())
    # (no "RMS" in this title: studies.report would bold a "lowest" cell across unlike columns)
    parts.append("\n### Tuning trials: per case the median over the tuning runs (deg), score = their geometric "
                 "mean over the cases\n\n" + trials_md)
    return "\n".join(parts) + "\n"


# ---------------------------------------------------------------------------------------------- command line
def parser() -> argparse.ArgumentParser:
    """The command line (``--help`` imports no estimator module)."""
    ap = argparse.ArgumentParser(description="Exclusion versus robust cost: controlled families, tuned on a "
                                             "tuning set, compared on a disjoint evaluation set.")
    fc.add_common_args(ap, "out/exclusion_vs_robust", DEFAULT_SEEDS, DEFAULT_ORBITS, list(CASES), list(FAMILIES))
    sc.add_scenario_arg(ap, DEFAULT_SCENARIO)
    ap.add_argument("--tuning-seeds", type=sc.positive_int, default=None,
                    help=f"tuning runs per case (seeds {TUNING_SEED_OFFSET} + i, tuning stream; default "
                         f"{DEFAULT_TUNING_SEEDS}; --full: {FULL['tuning_seeds']})")
    ap.add_argument("--tuning-trials", type=sc.positive_int, default=None,
                    help=f"configurations tried per family (default {DEFAULT_TRIALS}; --full: {FULL['trials']})")
    ap.add_argument("--search-seed", type=int, default=0, help="seed of the random search (default 0)")
    ap.add_argument("--exclusion", default=None,
                    help="exclusion members of the excl and both forms (default: all): "
                         + ", ".join(tu.EXCLUSION))
    return ap


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Resolved sizes of a run of the study."""

    seeds: int
    orbits: float
    tuning_seeds: int
    trials: int
    train_seeds: int


def sizes(args: argparse.Namespace) -> Sizes:
    """The sizes from the options (``--full``: :data:`FULL`; explicit options win)."""
    full = bool(args.full)

    def pick(v: Any, key: str, default: Any) -> Any:
        return v if v is not None else (FULL[key] if full else default)

    return Sizes(pick(args.seeds, "seeds", DEFAULT_SEEDS), pick(args.orbits, "orbits", DEFAULT_ORBITS),
                 pick(args.tuning_seeds, "tuning_seeds", DEFAULT_TUNING_SEEDS),
                 pick(args.tuning_trials, "trials", DEFAULT_TRIALS), pick(args.train_seeds, "train_seeds", 1))


def _warm_specs(specs: list[PipelineSpec]) -> list[PipelineSpec]:
    """One pipeline per (estimator, detector): what compiles differently."""
    seen: dict[tuple[Any, Any], PipelineSpec] = {}
    for s in specs:
        seen.setdefault((s.params["estimator"], s.params["detector"]), s)
    return list(seen.values())


def main(argv: list[str] | None = None) -> pd.DataFrame:
    ap = parser()
    args = ap.parse_args(argv)
    sc.check_out(ap, args.out)
    base = sc.load_scenario(ap, args)
    sc.load_plugins(ap, args)
    z = sizes(args)
    try:
        cases = sc.parse_list(args.anomalies, list(CASES), "anomalies") if args.anomalies else list(DEFAULT_CASES)
        fams = sc.parse_list(args.pipelines, list(FAMILIES), "pipelines") if args.pipelines else list(FAMILIES)
        excl = sc.parse_list(args.exclusion, list(tu.EXCLUSION), "exclusion")
        t_orbits, t_dur = fc.train_length(args, z.orbits)
    except (sc.StudyUsageError, fc.StudyError) as exc:
        ap.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    dispersed = base.dispersions is not None and base.dispersions.enabled
    t0 = time.perf_counter()

    # ---- the trials of every family (same budget)
    trial_of: dict[str, tu.Config] = {}
    for fam in fams:
        b, f = fam.split(".")
        for i, cfg in enumerate(tu.trials(b, f, z.trials, args.search_seed, excl)):
            trial_of[f"{fam}#{i}"] = cfg

    # ---- training (training stream of the dispersions)
    models = None
    if any(c.detector == "rf" or c.isolator == "rf" for c in trial_of.values()):
        models = fc.train_models(args.models_dir or args.out / "models", {"all": None}, ["rf"], ["rf"],
                                 seeds=range(z.train_seeds), n_orbits=t_orbits, duration_s=t_dur,
                                 start_s=args.start_s, max_rows=args.train_rows, n_jobs=args.jobs,
                                 base=base if dispersed else None)["all"]
    t_train = time.perf_counter() - t0
    kw = {**sc.runner_kwargs(args), "code": (*sc.CODE, "studies._tuning")}

    # ---- tuning set: its own seeds, dispersions in the tuning stream
    tbase = base.replace(dispersions=dataclasses.replace(base.dispersions, stream="tuning")) if dispersed else base
    tcells = sc.build_cells(cases, z.tuning_seeds, z.orbits, base=tbase, start_s=args.start_s, table=CASES,
                            seed_offset=TUNING_SEED_OFFSET)
    tspecs = [spec_of(n, c, models) for n, c in trial_of.items()]
    tdir = args.out / "tuning"
    tdf = run_study(tcells, tspecs, simulate_cell, Evaluate(None), tdir,
                    warm=sc.warm_up(tcells, _warm_specs(tspecs), simulate_cell, fc.evaluate_run), **kw)
    tdf.to_csv(tdir / "runs.csv", index=False)
    tuning = tu.select(tdf, trial_of, cases)
    tuning.to_csv(args.out / "tuning.csv", index=False)
    t_tune = time.perf_counter() - t0 - t_train

    # ---- evaluation set: the chosen configuration of each family
    chosen = {r.family: trial_of[r.trial] for r in tuning[tuning["chosen"]].itertuples()}
    pipes = [f for f in fams if f in chosen]
    especs = [spec_of(f, chosen[f], models) for f in pipes]
    cells = sc.build_cells(cases, z.seeds, z.orbits, base=base, start_s=args.start_s, table=CASES)
    df = run_study(cells, especs, simulate_cell, Evaluate(args.out / "series"), args.out,
                   warm=sc.warm_up(cells, _warm_specs(especs), simulate_cell, fc.evaluate_run), **kw)
    df = add_lockout(fc.add_time_to_recover(df, args.out))
    wall = time.perf_counter() - t0

    ctab = chosen_table(tuning, trial_of)
    ctab.to_csv(args.out / "chosen.csv")
    pairs = [p for p in PAIRS if p[0] in pipes and p[1] in pipes]
    verdicts = sc.paired_section(df, "rms_deg", cases, pairs, "Paired verdicts, RMS error after the burn-in: best "
                                 "exclusion form − best robust form, per base estimator (evaluation set)")
    ok = df[df["status"] == "ok"]
    if pairs and not ok.empty:
        from testbed.statistics import paired_verdicts

        paired_verdicts(ok, "rms_deg", "case", "pipeline", "seed", pairs, np.random.default_rng(0),
                        row_order=cases).to_csv(args.out / "verdicts.csv", index=False)
    what = ("dispersed runs (a seed draws the orbit, epoch, initial state, inertia, aerodynamics, sensor and actuator "
            "errors and the anomaly's onset, duration and size: docs/dispersions.md)" if dispersed
            else "dispersions off (a seed draws the sensor noise and the initial estimation error only)")
    header = (
        f"## Exclusion versus robust cost, scenario `{base.name}`: {z.orbits:g} orbit(s) per run, {what}\n\n"
        f"- **Evaluation set**: n = {z.seeds} run(s) per cell (seeds 0–{z.seeds - 1}, evaluation stream), "
        f"{len(df)} replays, {sc.run_time(df, args.jobs)}.\n"
        f"- **Tuning set**: {z.tuning_seeds} run(s) per case (seeds {TUNING_SEED_OFFSET}–"
        f"{TUNING_SEED_OFFSET + z.tuning_seeds - 1}, {'tuning stream' if dispersed else 'no dispersions'}), "
        f"{len(tdf)} replays; budget {z.trials} trial(s) per family (search seed {args.search_seed}: each member's "
        "default, then a seeded random draw from the grid of gate α, kernel threshold and process-noise scale, "
        "`studies/_tuning.py`); chosen: the lowest geometric mean over the cases of the median RMS over the tuning "
        "runs.\n"
        + (f"- **Training** (rf-rf): {z.train_seeds} training seed(s) (10,000 + i, "
           f"{'training stream' if dispersed else 'no dispersions'}), {t_train:.0f} s.\n" if models else "")
        + f"- This invocation {wall:.0f} s wall (training {t_train:.0f} s, tuning {t_tune:.0f} s). "
        f"Versions: {sc.versions_line(df)}.\n\n"
        "Columns: `<base>.<form>` — base estimator `mekf` or `fg` (factor graph) in the form `l2` (L2 cost, no FDIR), "
        "`excl` (L2 + detect–isolate–exclude), `robust` (robust cost) or `both` (robust cost + exclusion); each "
        "family's configuration was chosen on the tuning set (below). Cells: median [95 % CI of the median] over the "
        "n runs (order statistics; * = fewer than 6 runs, the range), n in the last column.")
    text = headline(df, cases, pipes, header, ctab, to_markdown(trial_table(tuning, cases)), verdicts)
    fc.write_outputs(df, args.out, text)
    figures(df, cases, pipes, args.out)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, tuning.csv, chosen.csv, verdicts.csv, runs.csv/parquet and figures/ in "
          f"{args.out}", file=sys.stderr)
    sc.report_failures(pd.concat([tdf, df], ignore_index=True))
    return df


if __name__ == "__main__":
    sys.exit(sc.exit_code(main()))
