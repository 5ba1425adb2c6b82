"""Shared machinery of the FDIR studies: trained models, pipeline construction, one evaluation row per run.

The FDIR studies (:mod:`studies.exclusion_vs_robust`, :mod:`studies.thesis_results`,
:mod:`studies.generic_vs_practical`, :mod:`studies.closed_loop`) run on the same runner as
:mod:`studies.estimator_vs_anomaly` and share its grid (``CASES``, ``build_cells``, ``simulate_cell``) and table
helpers through :mod:`studies._common`. This module adds:

* **models** — a labelled database built with :func:`fdir.dataset.build` (training seeds 10,000 + i, disjoint
  from the evaluation seeds 0, 1, …) and components fitted with :func:`fdir.train.fit_component` on a subset
  of its runs (by anomaly family), cached on disk (``joblib``) so every worker process and every later run
  reads the same fitted models;
* **pipelines** — a :class:`testbed.runner.PipelineSpec` whose ``params`` name an estimator and, optionally, a
  detector, isolator and recovery policy (``fdir.registry`` names) and the model file;
* **evaluation** — estimation errors (RMS, p95, during and after the anomaly), thesis estimation metric,
  detection metrics for both families (exclusion: the pipeline's decisions; robust cost: the robust weights as
  scores, ``score = 1 − w`` of the target sensor), isolation accuracy, wrong exclusions, CPU per step; the error
  series for figures and the time to recover (computed after the study from the nominal RMS of the same
  pipeline, :func:`add_time_to_recover`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from studies import _common as sc
from studies._common import BURN_IN_S, save_series, sections, to_markdown, write_outputs  # noqa: F401 - re-exported
from studies._common import window as _window
from testbed.runner import Cell, PipelineSpec, StudyError

if TYPE_CHECKING:
    from testbed.scenario import Scenario
    from testbed.telemetry import Telemetry

__all__ = [
    "DIRECTION_SENSORS",
    "ROBUST_THRESHOLD",
    "add_time_to_recover",
    "build_pipeline",
    "evaluate_run",
    "family_of_case",
    "iqr_overlap",
    "load_models",
    "make_spec",
    "train_models",
]

DIRECTION_SENSORS = ("sun_fine", "sun_coarse", "nadir", "mag")
#: A robust-cost estimator "flags" a step when the weight of a sensor falls below this (w < 0.5: the
#: residual is more than twice the loss's threshold for Huber).
ROBUST_THRESHOLD = 0.5


def _families() -> tuple[tuple[str, ...], tuple[str, ...]]:
    import anomalies

    prac = tuple(n for n, c in anomalies.ANOMALIES.items() if c.kind == "physical")
    gen = tuple(n for n, c in anomalies.ANOMALIES.items() if c.kind != "physical")
    return prac, gen


def __getattr__(name: str) -> Any:
    """``PRACTICAL`` and ``GENERIC``: the practical (physical) and generic anomaly registry names, read from the
    registry on first use (after any ``--plugin`` module has registered its anomalies)."""
    if name in ("PRACTICAL", "GENERIC"):
        prac, gen = _families()
        return prac if name == "PRACTICAL" else gen
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def family_of_case(cell_or_specs: Any) -> str:
    """``"nominal"``, ``"practical"`` or ``"generic"`` for a cell (by its scenario's anomaly names)."""
    specs = cell_or_specs.scenario.anomalies if isinstance(cell_or_specs, Cell) else cell_or_specs
    names = [a.name for a in specs]
    if not names:
        return "nominal"
    return "practical" if names[0] in _families()[0] else "generic"


# ---------------------------------------------------------------------------------------------- models
def _base_scenario(start_s: float, base: Scenario | None = None) -> Scenario:
    from testbed.scenario import Scenario

    base = Scenario() if base is None else base
    if start_s:
        from testbed.environment import start_time

        jd, fr = start_time(base)
        base = base.replace(time=dataclasses.replace(base.time, start_jd=jd + fr + start_s / 86400.0))
    return base


def train_models(out_dir: Path, subsets: dict[str, Sequence[str] | None], detectors: Sequence[str],
                 isolators: Sequence[str], seeds: Sequence[int] = (0,), n_orbits: float = 1.0,
                 duration_s: float | None = None, start_s: float = 0.0, max_rows: int = 20_000,
                 n_jobs: int = 2, base: Scenario | None = None) -> dict[str, Path]:
    """Build (or reuse) the training database and fit the named components on each run subset.

    Parameters
    ----------
    out_dir : path
        ``out_dir/dataset`` holds the database (resumed by :func:`fdir.dataset.build`), ``out_dir/models-<tag>``
        the fitted components of each subset.
    subsets : dict
        Tag -> anomaly registry names whose runs train the models (``None``: every run). The nominal run is
        always included.
    detectors, isolators : sequences of str
        Learned component names of ``fdir.registry`` (the model-based ones need no training here).
    seeds : sequence of int
        Training seed indices (scenario seeds ``10,000 + i``, disjoint from the evaluation seeds).
    n_orbits, duration_s, start_s : run length and start of the training runs.
    max_rows : int
        Training rows per model at most (class-stratified subsample).
    n_jobs : int
        Workers for the database build.
    base : Scenario or None
        The scenario the training runs vary (the study's loaded scenario). ``None``: the thesis scenario, as
        before. A base with an enabled ``[dispersions]`` table is drawn per run in the **training** stream
        (:func:`fdir.dataset.build`, :data:`testbed.dispersions.STREAMS`), so no training run shares its
        geometry (epoch, orbit, orbit phase, anomaly onset) with a tuning or evaluation run; ``start_s`` must
        then be 0 (a fixed start would undo the drawn epoch). The base's content hash is part of the model
        cache key and names the database folder (``dataset-<hash>``), so a changed scenario never reuses
        old runs or models.

    Returns
    -------
    dict
        Tag -> path of the ``joblib`` file holding ``{"detector:<name>": model, "isolator:<name>": model}`` and
        ``"training_runs"``: the geometry of every run the models learned from (:func:`_training_runs`).
    """
    import joblib

    from fdir.dataset import build, load
    from fdir.features import thesis_extractor
    from fdir.train import fit_component

    out_dir = Path(out_dir)
    dispersed = base is not None and base.dispersions is not None and base.dispersions.enabled
    if dispersed and start_s:
        raise StudyError(f"start_s: {start_s:g} s with a dispersed base scenario; the start is drawn with the "
                         "epoch and orbit phase (use 0)")
    base_hash = base.content_hash() if base is not None else None
    data_dir = out_dir / ("dataset" if base_hash is None else f"dataset-{base_hash[:10]}")
    wanted: set[str] | None = set()
    for names in subsets.values():
        if names is None:
            wanted = None
            break
        wanted |= set(names)
    names_arg = None if wanted is None else sorted(wanted | {"nominal"})
    paths: dict[str, Path] = {}
    todo = {}
    for tag, names in subsets.items():
        key = json.dumps({"names": sorted(names) if names is not None else None, "det": list(detectors),
                          "iso": list(isolators), "seeds": list(seeds), "orbits": n_orbits, "dur": duration_s,
                          "start": start_s, "rows": max_rows, **({"base": base_hash} if base_hash else {})},
                         sort_keys=True)
        import hashlib

        h = hashlib.sha256(key.encode()).hexdigest()[:10]
        p = out_dir / f"models-{tag}-{h}.joblib"
        paths[tag] = p
        if not p.exists():
            todo[tag] = names
    if not todo:
        return paths
    # the estimator-independent thesis features (raw vectors, DMD, LOF): any estimator can run them
    build(data_dir, seeds=seeds, n_orbits=n_orbits, names=names_arg, extractor=thesis_extractor(innovations=False),
          base=(base_run := _base_scenario(start_s, base)), n_jobs=n_jobs, duration_s=duration_s)
    ds = load(data_dir, seeds=[10_000 + int(s) for s in seeds])
    geometry = _training_runs(ds.manifest, base_run, n_orbits, duration_s)
    run_anom = {r["run_id"]: r["anomaly"] for r in ds.manifest["runs"]}
    frame_anom = ds.frame["run_id"].map(run_anom).to_numpy(dtype=object)
    for tag, names in todo.items():
        allowed = set(run_anom.values()) if names is None else set(names) | {"nominal"}
        rows = np.isin(frame_anom, list(allowed))
        if not rows.any():
            raise StudyError(f"training subset {tag!r}: no runs of {sorted(allowed)} in the database")
        models: dict[str, Any] = {"extractor": ds.extractor, "names": sorted(allowed),
                                  "n_rows": int(rows.sum()), "fit_s": {},
                                  "training_runs": [g for g in geometry
                                                    if g["set"] == "fit" or g["anomaly"] in allowed]}
        for d in detectors:
            m, dt = fit_component("detector", d, ds, rows, "independent", max_rows, 0, n_jobs)
            models[f"detector:{d}"], models["fit_s"][f"detector:{d}"] = m, dt
        for i in isolators:
            m, dt = fit_component("isolator", i, ds, rows & (ds.frame["label"] == 1).to_numpy(), "independent",
                                  max_rows, 0, n_jobs)
            models[f"isolator:{i}"], models["fit_s"][f"isolator:{i}"] = m, dt
        tmp = paths[tag].with_suffix(".tmp")
        joblib.dump(models, tmp)
        tmp.replace(paths[tag])
    return paths


def _training_runs(manifest: dict[str, Any], base: Scenario, n_orbits: float,
                   duration_s: float | None) -> list[dict[str, Any]]:
    """The geometry of every run of a training database: its scenario (TOML), TLE, start and anomaly onset.

    The scenario of each run is drawn again by :func:`fdir.dataset.simulate_run`'s own rule and must hash to
    the ``scenario_hash`` its telemetry recorded in the manifest (an error otherwise), so the record is the
    scenario that was simulated. The feature-fit runs (nominal, seeds 20,000 + i: the DMD and LOF blocks learn
    from them) are recorded too (``set = "fit"``, onset NaN), without a stored hash to check against.
    """
    from fdir.dataset import FIT_SEED_OFFSET, _scenario
    from testbed.environment import start_time
    from testbed.scenario import dumps

    def scenario_of(seed: int) -> Scenario:
        s = _scenario(base, seed, n_orbits)
        if duration_s is not None:
            s = s.replace(time=dataclasses.replace(s.time, n_orbits=None, duration_s=float(duration_s)))
        return s

    def record(s: Scenario, **kw: Any) -> dict[str, Any]:
        jd, fr = start_time(s)
        return {**kw, "scenario_hash": s.content_hash(), "tle_line1": s.orbit.tle_line1,
                "tle_line2": s.orbit.tle_line2, "start_jd": jd + fr, "scenario_toml": dumps(s)}

    out = []
    for r in manifest["runs"]:
        s = scenario_of(int(r["seed"]))
        if s.content_hash() != r["scenario_hash"]:
            raise StudyError(f"training run {r['run_id']}: its scenario does not reproduce the simulated one "
                             f"(hash {s.content_hash()} against {r['scenario_hash']}); rebuild the database")
        out.append(record(s, set="training", run_id=r["run_id"], seed=int(r["seed"]), anomaly=r["anomaly"],
                          target=r["target"], onset_s=float(r["onset_s"]),
                          duration_s=float("nan") if r["duration_s"] is None else float(r["duration_s"])))
    for seed in manifest.get("fit_seeds", [FIT_SEED_OFFSET]):
        out.append(record(scenario_of(int(seed)), set="fit", run_id=f"fit{seed}", seed=int(seed),
                          anomaly="nominal", target="nominal", onset_s=float("nan"), duration_s=float("nan")))
    return out


_MODEL_CACHE: dict[str, dict[str, Any]] = {}


def load_models(path: str | Path) -> dict[str, Any]:
    """The fitted components of :func:`train_models` (cached per process)."""
    import joblib

    key = str(path)
    if key not in _MODEL_CACHE:
        _MODEL_CACHE[key] = joblib.load(path)
    return _MODEL_CACHE[key]


# ---------------------------------------------------------------------------------------------- pipelines
def make_spec(name: str, estimator: str, detector: str | None = None, isolator: str | None = None,
              recovery: str | None = None, models: Path | str | None = None, accuracy: float | None = None,
              **extra: Any) -> PipelineSpec:
    """A pipeline specification: ``params`` (recorded in every result row, hashed into its result key) hold the
    names and the full configuration of each part: the estimator's class and parameters, the detector's, isolator's
    and recovery policy's registry entries (class and preset arguments) and a content hash of the model file."""
    p: dict[str, Any] = {"estimator": estimator, "detector": detector, "isolator": isolator,
                         "recovery": recovery, "models": str(models) if models else None, "accuracy": accuracy}
    p.update(extra)
    p["config"] = _full_config(estimator, detector, isolator, recovery, models)
    return PipelineSpec(name, p)


def _full_config(estimator: str, detector: str | None, isolator: str | None, recovery: str | None,
                 models: Path | str | None) -> dict[str, Any]:
    import hashlib

    from fdir.registry import DETECTORS, ISOLATORS, RECOVERY_POLICIES

    def entry(reg: dict[str, Any], name: str | None) -> str | None:
        return None if name is None else repr(reg.get(name, "unknown"))

    out: dict[str, Any] = {"estimator": sc.estimator_params(estimator), "detector": entry(DETECTORS, detector),
                           "isolator": entry(ISOLATORS, isolator),
                           "recovery": entry(RECOVERY_POLICIES, recovery or ("ignore" if detector else None))}
    if models and Path(models).is_file():
        out["models_sha256"] = hashlib.sha256(Path(models).read_bytes()).hexdigest()[:16]
    return out


def family_of_spec(params: dict[str, Any]) -> str:
    """``none`` (bare L2 estimator), ``robust``, ``exclusion`` or ``both``."""
    robust = any(s in params["estimator"] for s in ("huber", "cauchy", "gnc"))
    excl = params.get("detector") is not None
    return {(False, False): "none", (True, False): "robust", (False, True): "exclusion",
            (True, True): "both"}[(robust, excl)]


def build_pipeline(params: dict[str, Any], tel: Telemetry, rng_seed: int = 0) -> Any:
    """The estimator, or an :class:`fdir.Pipeline` around it, of a pipeline specification.

    The oracles (``perfect``, ``simulated``) read this run's labels; a simulated component draws its errors
    from ``rng_seed``.
    """
    import estimators
    import fdir
    from fdir.features import default_extractor
    from fdir.registry import DETECTORS, ISOLATORS, RECOVERY_POLICIES, REFERENCE

    est = estimators.make(params["estimator"], **(params.get("estimator_overrides") or {}))
    det_name, iso_name = params.get("detector"), params.get("isolator")
    if det_name is None:
        return est
    lab, tgt, _ = fdir.step_labels(tel)
    models = load_models(params["models"]) if params.get("models") else {}
    features = None
    reference = False

    def component(kind: str, name: str | None) -> Any:
        nonlocal features, reference
        if name is None:
            return None
        reg = DETECTORS if kind == "detector" else ISOLATORS
        if name in REFERENCE:
            reference = True
            truth = {"labels": lab} if kind == "detector" else {"targets": tgt}
            kw: dict[str, Any] = {}
            if name == "simulated":
                kw = {"accuracy": float(params.get("accuracy") or 0.9), "random_state": int(rng_seed)}
            return reg[name](**truth, **kw)
        if name in ("chi2", "chi2-window", "largest-nis", "solution-separation"):
            features = features or default_extractor()
            fx = features
            X = pd.DataFrame(np.zeros((1, len(fx.names_))), columns=fx.names_)
            return reg[name](**(params.get(f"{kind}_overrides") or {})).fit(X)
        key = f"{kind}:{name}"
        if key not in models:
            raise StudyError(f"pipeline: {kind} {name!r} is not among the trained models {params.get('models')}")
        features = models["extractor"]
        return models[key]

    det = component("detector", det_name)
    iso = component("isolator", iso_name)
    rec = RECOVERY_POLICIES[params.get("recovery") or "ignore"]()
    return fdir.Pipeline(det, iso, rec, est, features=features, reference=reference)


# ---------------------------------------------------------------------------------------------- evaluation
def _target_of_run(tel: Telemetry) -> str | None:
    """The direction sensor the run's anomaly affects, from its effect-based channel labels (fdir.labels):
    one sensor, ``"sun_both"`` for the two sun sensors, None for none or others (e.g. a ``torque`` fault: a
    robust estimator is then scored by its lowest weight over all sensors)."""
    from fdir.labels import step_channels

    active, channels = step_channels(tel)
    touched = [c for c, on in zip(channels, active.any(axis=0), strict=True) if on and c in DIRECTION_SENSORS]
    if len(touched) == 1:
        return touched[0]
    if sorted(touched) == ["sun_coarse", "sun_fine"]:
        return "sun_both"
    return None


def _robust_decisions(weights: dict[str, np.ndarray], target: str | None) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
    """Score (1 − w of the target sensor, or max over sensors), flags and the sensor of lowest weight."""
    from fdir.metrics import SUN_BOTH, robust_weight_score

    names = [s for s in DIRECTION_SENSORS if s in weights]
    if not names:
        raise StudyError("robust estimator: no per-sensor weights in the history")
    if target in names:
        sc = np.where(np.isfinite(weights[target]), 1.0 - np.asarray(weights[target], float), 0.0)
    elif target == "sun_both":
        sc = robust_weight_score({s: weights[s] for s in SUN_BOTH if s in weights})
    else:
        sc = robust_weight_score({s: weights[s] for s in names})
    W = np.stack([np.where(np.isfinite(weights[s]), weights[s], 1.0) for s in names])
    lowest = np.asarray(names, dtype=object)[np.argmin(W, axis=0)]
    flag_any = np.min(W, axis=0) < ROBUST_THRESHOLD
    iso = np.where(flag_any, lowest, None)
    return sc, sc > (1.0 - ROBUST_THRESHOLD), iso


def evaluate_run(cell: Cell, pipeline: PipelineSpec, tel: Telemetry, series_dir: Path | None = None,
                 hist_override: Any = None) -> dict[str, Any]:
    """Replay one pipeline on one telemetry; one result row (errors, detection, isolation, cost).

    The initial estimate is drawn from ``default_rng([seed, 0x5EED])`` as in
    :func:`studies.estimator_vs_anomaly.evaluate`, so every pipeline of a cell starts from the same state.
    """
    import estimators
    import fdir
    from fdir import metrics as fm
    from testbed import metrics

    params = pipeline.params
    rng = np.random.default_rng([cell.seed, 0x5EED])
    obj = build_pipeline(params, tel, rng_seed=cell.seed)
    t0 = time.perf_counter()
    fh = None
    if hist_override is not None:
        hist = hist_override
    elif isinstance(obj, fdir.Pipeline):
        hist, fh = fdir.run(tel, obj, rng)
    else:
        hist = estimators.run(tel, obj, rng=rng)
    wall = time.perf_counter() - t0
    t = np.asarray(tel["t_s"], dtype=float)
    N = len(t)
    err = metrics.attitude_error_deg(tel["q_bo"], hist.q_bo)
    lab, tgt, _ = fdir.step_labels(tel)
    after_burn = t >= BURN_IN_S
    row: dict[str, Any] = {"family": family_of_spec(params), "anomaly_family": family_of_case(cell)}
    for key, mask in (("", after_burn), ("during_", after_burn & lab)):
        s = metrics.summary(err, mask)
        row[f"{key}rms_deg"], row[f"{key}p95_deg"], row[f"{key}max_deg"] = s["rms"], s["p95"], s["max"]
    win = _window(cell)
    end_s = win[1] if win is not None else (float(t[np.flatnonzero(lab)[-1]]) + tel.dt_s if lab.any() else None)
    row["anomaly_end_s"] = end_s if end_s is not None else float("nan")
    if end_s is not None:
        s = metrics.summary(err, after_burn & (t >= end_s) & ~lab)
        row["after_rms_deg"] = s["rms"]
    row["active_fraction"] = float(lab.mean())
    row["estimation_metric_mean_deg"] = float(np.mean(metrics.estimation_metric_deg(tel["q_bo"], hist.q_bo)))
    row["diverged"] = bool(metrics.diverged(err, tel.dt_s, hist.q_bo, hist.omega_bi_b))
    row["cpu_us_per_step"] = float(np.median(hist.cpu_s) * 1e6)
    row["wall_us_per_step"] = float(wall / N * 1e6)  # includes the batch scoring of fdir.run's prepare()
    # ---- detection and isolation, both families on the same metrics
    target = _target_of_run(tel)
    if fh is not None:
        pred, score, iso = fh.detected, fh.score, fh.target
        row["wrong_exclusion_rate"] = fm.wrong_exclusion_rate(fh.excluded, list(tgt))
        row["resets"] = int(fh.reset.sum())
    elif hist.weights and any(np.isfinite(np.asarray(w, float)).any() for w in hist.weights.values()):
        score, pred, iso = _robust_decisions(hist.weights, target)
    else:
        pred = score = iso = None
    if pred is not None:
        rep = fm.detection_report(lab, pred, score if score is not None and np.isfinite(score).all() else None,
                                  tel.dt_s)
        for k in ("f05_e", "precision_e", "recall_e", "f1", "auc_pr", "false_alarms_per_h", "delay_median_s"):
            row[k] = rep[k]
        row["flagged_fraction"] = float(np.mean(pred))
        row["accuracy"] = float(np.mean(np.asarray(pred, bool) == lab))
        if lab.any():
            row["isolation_accuracy"] = fm.isolation_accuracy(list(tgt[lab]), list(iso[lab]))
    if series_dir is not None:
        save_series(series_dir, cell, pipeline, t, err, tel["eclipse"], lab)
    return row


class Evaluate:
    """Picklable evaluation bound to a study's series folder."""

    def __init__(self, series_dir: Path) -> None:
        self.series_dir = Path(series_dir)

    def __call__(self, cell: Cell, pipeline: PipelineSpec, tel: Telemetry) -> dict[str, Any]:
        return evaluate_run(cell, pipeline, tel, self.series_dir)


def add_time_to_recover(df: pd.DataFrame, out: Path) -> pd.DataFrame:
    """Add ``time_to_recover_s``: from the anomaly's end until the error stays below 3× the nominal RMS of the
    same pipeline (its median over the nominal case's seeds) for 60 s (:func:`testbed.metrics.time_to_recover_s`).

    NaN where the study has no nominal case or the run has no anomaly; ``inf`` where it never recovers.
    """
    from testbed import metrics

    df = df.copy()
    df["time_to_recover_s"] = np.nan
    if "rms_deg" not in df.columns:
        return df
    ok = df["status"] == "ok"
    nominal = df[ok & (df["case"] == "nominal")].groupby("pipeline")["rms_deg"].median()
    # column arrays, not row Series: a row of a wide frame costs milliseconds, and the main study has ~900
    ends = (df["anomaly_end_s"].to_numpy(dtype=float) if "anomaly_end_s" in df
            else np.full(len(df), np.nan))
    cases, pipes, keys = (df[c].to_numpy() for c in ("case", "pipeline", "cell_key"))
    ttr = np.full(len(df), np.nan)
    for k in np.flatnonzero(ok.to_numpy()):
        if cases[k] == "nominal" or pipes[k] not in nominal or not np.isfinite(ends[k]):
            continue
        f = out / "series" / f"{keys[k]}__{pipes[k]}.npz"
        if not f.exists():
            continue
        d = np.load(f)
        ttr[k] = metrics.time_to_recover_s(d["err_deg"], d["t_s"], float(ends[k]), float(nominal[pipes[k]]))
    df["time_to_recover_s"] = ttr
    return df


def iqr_overlap(a: pd.Series, b: pd.Series) -> bool:
    """True when the interquartile ranges of two samples overlap (the difference is within the seed spread)."""
    a, b = a.dropna().astype(float), b.dropna().astype(float)
    if a.empty or b.empty:
        return True
    a1, a3 = np.percentile(a, [25, 75])
    b1, b3 = np.percentile(b, [25, 75])
    return bool(a1 <= b3 and b1 <= a3)


# ---------------------------------------------------------------------------------------------- grid and CLI
def build_cells(cases: dict[str, tuple[list[dict[str, Any]], bool]], names: Sequence[str], seeds: int,
                orbits: float, start_s: float = 0.0) -> list[Cell]:
    """Truth cells of ``names`` from a case table in the format of :data:`studies._common.CASES` (a windowed
    case acting over the middle third of the run)."""
    return sc.build_cells(list(names), seeds, orbits, start_s=start_s, table=cases)


@dataclass(frozen=True)
class StudyArgs:
    """Parsed and checked command line of an FDIR study."""

    args: Any
    seeds: int
    orbits: float
    train_seeds: int
    cases: list[str]
    pipelines: list[str]
    train_orbits: float
    train_duration_s: float | None


def parse_study_args(description: str, default_out: str, cases: list[str], pipelines: list[str],
                     argv: list[str] | None, default_pipelines: list[str] | None = None) -> StudyArgs:
    """The common command line of the FDIR studies, checked (bad values end in ``ArgumentParser.error``, exit 2,
    before anything is created); ``--plugin`` modules are imported here."""
    import argparse

    ap = argparse.ArgumentParser(description=description)
    add_common_args(ap, default_out, 2, 1.0, cases, pipelines)
    args = ap.parse_args(argv)
    sc.check_out(ap, args.out)
    sc.load_plugins(ap, args)
    try:
        seeds, orbits, train_seeds = resolve_sizes(args, 2, 1.0)
        sel_cases = sc.parse_list(args.anomalies, cases, "anomalies")
        if args.pipelines or default_pipelines is None:
            sel_pipes = sc.parse_list(args.pipelines, pipelines, "pipelines")
        else:
            sel_pipes = list(default_pipelines)
        t_orbits, t_dur = train_length(args, orbits)
    except (StudyError, sc.StudyUsageError) as exc:
        ap.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    return StudyArgs(args, seeds, orbits, train_seeds, sel_cases, sel_pipes, t_orbits, t_dur)


def add_common_args(ap: Any, default_out: str, default_seeds: int, default_orbits: float,
                    cases: Sequence[str] = (), pipelines: Sequence[str] = ()) -> None:
    """The options every FDIR study shares (sizes and runner options from :mod:`studies._common`)."""
    from pathlib import Path as _P

    sc.add_size_args(ap, default_seeds, default_orbits)
    sc.add_runner_args(ap)
    ap.add_argument("--anomalies", default=None, help="comma-separated case names (default: all); "
                    + sc.names_help(list(cases), plugins=False))
    ap.add_argument("--pipelines", default=None, help="comma-separated pipeline names; "
                    + sc.names_help(list(pipelines), plugins=False))
    ap.add_argument("--start-s", type=sc.finite_nonnegative_float, default=0.0,
                    help="start of the runs after the TLE epoch (s)")
    ap.add_argument("--train-seeds", type=sc.positive_int, default=None, help="training seeds (indices; scenario "
                    "seed 10,000 + i; default 1)")
    ap.add_argument("--train-duration-s", type=sc.positive_float, default=None,
                    help="length of each training run (s; default: the evaluation run length)")
    ap.add_argument("--train-rows", type=sc.positive_int, default=20_000, help="training rows per model at most")
    ap.add_argument("--models-dir", type=_P, default=None,
                    help="where the training database and models live (default OUT/models)")
    ap.add_argument("--out", type=_P, default=_P(default_out))


def resolve_sizes(args: Any, default_seeds: int, default_orbits: float) -> tuple[int, float, int]:
    """Seeds, orbits and training seeds from the options (``--full``: 30 orbits, 20 seeds, 5 training seeds)."""
    seeds, orbits = sc.sizes(args, default_seeds, default_orbits)
    train_seeds = args.train_seeds if args.train_seeds is not None else (5 if args.full else 1)
    return seeds, orbits, train_seeds


def train_length(args: Any, orbits: float) -> tuple[float, float | None]:
    """(n_orbits, duration_s) of the training runs: the evaluation length unless ``--train-duration-s``;
    capped at one orbit per run (more seeds rather than longer runs)."""
    if args.train_duration_s is not None:
        if not args.train_duration_s > 0:
            raise StudyError(f"--train-duration-s: must be > 0, got {args.train_duration_s}")
        return 1.0, float(args.train_duration_s)
    return min(orbits, 1.0), None


def versions_line(df: pd.DataFrame | None = None) -> str:
    """Versions of the testbed, its number-changing dependencies and the commit, for a study header."""
    return sc.versions_line(df)
