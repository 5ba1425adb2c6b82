"""The labelled training database: simulated runs → features + labels → Parquet (``python -m fdir.build_dataset``).

Runs (one scenario seed each; **seeds are ``TRAIN_SEED_OFFSET + i`` = 10,000 + i**, disjoint from the
evaluation seeds of the studies, which count from 0; the nominal runs that fit the DMD predictor and the LOF
use ``FIT_SEED_OFFSET + i`` = 20,000 + i, so no training run is in-sample for a feature model):

* ``nominal``;
* every physical anomaly of the registry (``kind == "physical"``: reflection, moon on the horizon, panel
  dipole, wheel failure, wheel ramp and oscillation) on its default target, active from the first step (the
  thesis convention; its label holds only while its physical condition does);
* every generic fault on every target it fits (``bias``, ``drift``, ``noise``, ``stuck``, ``dropout``,
  ``scale``, ``spikes``, ``bit_flip``, ``sign_flip``, ``zero_bit`` on each direction sensor; inverted
  magnetorquer polarity), each with its default parameters and a seeded window: onset uniform in
  [0.1, 0.6] of the run, duration 0.25 of the run.

Each run is replayed through the feature estimator (default the MEKF, no FDIR) for the innovation features;
the features are the extractor's (default :func:`fdir.features.thesis_extractor`: raw vectors, DMD, LOF,
innovations). Output directory::

    DIR/manifest.json       feature definition + hash, columns, runs (id, seed, anomaly, target, file hash,
                            scenario hash), data hash, options
    DIR/extractor.joblib    the fitted FeatureExtractor
    DIR/runs/<run_id>.parquet  one row per step: run_id, seed, k, t_s, scenario_hash, anomaly, target, label,
                            chan_<channel> (int8, one per :data:`fdir.labels.CHANNELS`), then the feature
                            columns (float32)

Labels are effect-based (:mod:`fdir.labels`): ``target`` is the step's active channel set as one class name
(``"torque"``, ``"mag+torque"``, ``"nominal"``), the ``chan_*`` columns the same set as a multi-label
indicator, ``label`` whether the set is non-empty.

The *data hash* is the SHA-256 (16 hex) of the sorted ``(run_id, file SHA-256)`` pairs and the feature
hash; a trained model records it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fdir.features import FeatureExtractor, Innovations, RunData, thesis_extractor
from fdir.labels import CHANNELS, step_channels, step_labels
from testbed.scenario import Scenario
from testbed.telemetry import Telemetry

__all__ = [
    "CHANNEL_COLUMNS",
    "FIT_SEED_OFFSET",
    "META_COLUMNS",
    "TRAIN_SEED_OFFSET",
    "Dataset",
    "RunSpec",
    "build",
    "data_hash",
    "load",
    "make_estimator",
    "run_specs",
]

TRAIN_SEED_OFFSET = 10_000
FIT_SEED_OFFSET = 20_000
#: Window of the generic faults, as fractions of the run: onset uniform in ONSET_RANGE, duration fixed.
ONSET_RANGE = (0.1, 0.6)
DURATION_FRACTION = 0.25
#: The multi-label indicator columns: ``chan_<channel>`` for every channel of :data:`fdir.labels.CHANNELS`.
CHANNEL_COLUMNS = tuple(f"chan_{c}" for c in CHANNELS)
#: Bookkeeping columns of every dataset file (everything else is a feature).
META_COLUMNS = ("run_id", "seed", "k", "t_s", "scenario_hash", "anomaly", "target", "label", *CHANNEL_COLUMNS)
DATASET_VERSION = 2


@dataclass(frozen=True)
class RunSpec:
    """One labelled run: scenario seed and the anomaly injected (None: nominal)."""

    run_id: str
    seed: int
    anomaly: str | None = None
    target: str | None = None
    onset_s: float = 0.0
    duration_s: float | None = None

    def anomalies(self) -> list[Any]:
        """The anomaly objects to inject."""
        if self.anomaly is None:
            return []
        import anomalies

        kw: dict[str, Any] = {"target": self.target, "onset_s": self.onset_s}
        if self.duration_s is not None:
            kw["duration_s"] = self.duration_s
        return [anomalies.make(self.anomaly, **kw)]


def _scenario(base: Scenario, seed: int, n_orbits: float) -> Scenario:
    """The run's scenario; a base with ``[dispersions]`` is drawn in the **training** stream
    (:mod:`testbed.dispersions`), so no training run shares its geometry with a tuning or evaluation run."""
    s = base.replace(seed=int(seed), time=dataclasses.replace(base.time, n_orbits=float(n_orbits),
                                                               duration_s=None))
    if s.dispersions is not None and s.dispersions.enabled:
        from anomalies.registry import geometric, size_parameter
        from testbed.dispersions import disperse

        s, _ = disperse(s.replace(dispersions=dataclasses.replace(s.dispersions, stream="training")),
                        size_parameter, geometric)
    return s


def run_specs(seeds: Sequence[int], n_orbits: float = 1.0, names: Sequence[str] | None = None,
              base: Scenario | None = None, duration_s: float | None = None) -> list[RunSpec]:
    """The runs of the database for scenario ``seeds`` (already offset).

    Parameters
    ----------
    seeds : sequence of int
        Scenario seeds (e.g. ``TRAIN_SEED_OFFSET + i``).
    n_orbits : float
        Run length (orbits); ``duration_s`` overrides it.
    names : sequence of str or None
        Anomaly registry names to include (None: all, plus nominal); ``"nominal"`` selects the nominal run.
    base : Scenario or None
        Scenario the runs vary (default the thesis preset).
    """
    import anomalies

    base = Scenario() if base is None else base
    if duration_s is not None:
        length_s = float(duration_s)
    else:
        length_s = float(n_orbits) * _period_s(base)
    wanted = None if names is None else set(names)
    out: list[RunSpec] = []
    for seed in seeds:
        if wanted is None or "nominal" in wanted:
            out.append(RunSpec(f"s{seed}-nominal", int(seed)))
        for name, cls in anomalies.ANOMALIES.items():
            if wanted is not None and name not in wanted:
                continue
            if cls.kind == "physical":
                out.append(RunSpec(f"s{seed}-{name}-{cls.default_target}", int(seed), name, cls.default_target))
                continue
            for tgt in cls.targets:
                h = int(hashlib.sha256(f"{seed}/{name}/{tgt}".encode()).hexdigest()[:8], 16)
                rng = np.random.default_rng([int(seed), h])
                onset = float(np.round(rng.uniform(*ONSET_RANGE) * length_s))
                out.append(RunSpec(f"s{seed}-{name}-{tgt}", int(seed), name, tgt, onset,
                                   float(np.round(DURATION_FRACTION * length_s))))
    return out


def _period_s(base: Scenario) -> float:
    """One orbit of the scenario's TLE (s), the length ``time.n_orbits`` counts in."""
    from testbed.environment import n_steps

    one = base.replace(time=dataclasses.replace(base.time, n_orbits=None, duration_s=None))
    return float(n_steps(one) * base.time.dt_s)


def make_estimator(name: str) -> Any:
    """A new estimator of the ``estimators`` registry by name (``estimators.make``)."""
    import estimators

    return estimators.make(name)


def simulate_run(spec: RunSpec, base: Scenario, n_orbits: float, duration_s: float | None = None) -> Telemetry:
    """Telemetry of one run spec."""
    from testbed.simulator import simulate

    sc = _scenario(base, spec.seed, n_orbits)
    if duration_s is not None:
        sc = sc.replace(time=dataclasses.replace(sc.time, n_orbits=None, duration_s=float(duration_s)))
    return simulate(sc, anomalies=spec.anomalies())


def run_frame(spec: RunSpec, telemetry: Telemetry, extractor: FeatureExtractor, estimator: str) -> pd.DataFrame:
    """The dataset rows of one run: bookkeeping columns, then the features (float32)."""
    from estimators.run import run as run_estimator

    hist = None
    if extractor.estimator_dependent:
        hist = run_estimator(telemetry, make_estimator(estimator), np.random.default_rng(spec.seed))
    X = extractor.transform(RunData(telemetry, hist))
    lab, tgt, anom = step_labels(telemetry)
    active, names = step_channels(telemetry)
    N = telemetry.n_steps
    meta = pd.DataFrame({
        "run_id": np.full(N, spec.run_id, dtype=object), "seed": np.full(N, spec.seed, dtype=np.int64),
        "k": np.arange(N, dtype=np.int64), "t_s": np.asarray(telemetry["t_s"], dtype=float),
        "scenario_hash": np.full(N, telemetry.meta["scenario_hash"], dtype=object),
        "anomaly": anom, "target": tgt, "label": lab.astype(np.int8),
        **{f"chan_{c}": active[:, names.index(c)].astype(np.int8) for c in CHANNELS},
    })
    feats = pd.DataFrame(X.astype(np.float32), columns=extractor.names_)
    return pd.concat([meta, feats], axis=1)


def _file_sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def data_hash(runs: Sequence[dict[str, Any]], feature_hash: str) -> str:
    """SHA-256 (16 hex) of the sorted ``(run_id, file sha)`` pairs and the feature hash."""
    blob = json.dumps([feature_hash, sorted((r["run_id"], r["sha256"]) for r in runs)], separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _work(spec: RunSpec, base_toml: str, n_orbits: float, duration_s: float | None, extractor: FeatureExtractor,
          estimator: str, out_dir: str) -> dict[str, Any]:
    from testbed.scenario import loads

    t0 = time.perf_counter()
    tel = simulate_run(spec, loads(base_toml), n_orbits, duration_s)
    df = run_frame(spec, tel, extractor, estimator)
    path = Path(out_dir) / "runs" / f"{spec.run_id}.parquet"
    tmp = path.with_suffix(".parquet.tmp")
    df.to_parquet(tmp, index=False)
    tmp.replace(path)
    return {"run_id": spec.run_id, "seed": spec.seed, "anomaly": spec.anomaly or "nominal",
            "target": spec.target or "nominal", "onset_s": spec.onset_s, "duration_s": spec.duration_s,
            "file": f"runs/{spec.run_id}.parquet", "sha256": _file_sha(path),
            "scenario_hash": tel.meta["scenario_hash"], "n_steps": tel.n_steps,
            "n_anomalous": int(df["label"].sum()), "seconds": time.perf_counter() - t0}


def fit_extractor(extractor: FeatureExtractor, fit_seeds: Sequence[int], base: Scenario, n_orbits: float,
                  duration_s: float | None = None, n_jobs: int = 1) -> FeatureExtractor:
    """Fit the extractor's DMD / LOF blocks on nominal runs of ``fit_seeds`` (already offset)."""
    from joblib import Parallel, delayed

    specs = [RunSpec(f"fit{s}", int(s)) for s in fit_seeds]
    tels = Parallel(n_jobs=n_jobs)(delayed(simulate_run)(sp, base, n_orbits, duration_s) for sp in specs)
    extractor.fit([RunData(t) for t in tels])
    return extractor


def build(out_dir: str | Path, seeds: Sequence[int] = (0,), n_orbits: float = 1.0,
          fit_seeds: Sequence[int] = (0,), names: Sequence[str] | None = None, estimator: str = "mekf",
          extractor: FeatureExtractor | None = None, base: Scenario | None = None, n_jobs: int = 2,
          duration_s: float | None = None, resume: bool = True, progress: bool = False) -> dict[str, Any]:
    """Simulate, extract and write the database; returns the manifest.

    Parameters
    ----------
    out_dir : path
    seeds, fit_seeds : sequence of int
        Indices; the scenario seeds are ``TRAIN_SEED_OFFSET + i`` and ``FIT_SEED_OFFSET + i``.
    n_orbits : float
        Run length in orbits (``duration_s`` overrides it).
    names : anomaly names to include (None: all, and nominal).
    estimator : str
        Estimator registry name for the innovation features.
    extractor : FeatureExtractor or None
        Default :func:`fdir.features.thesis_extractor` with the innovations bound to ``estimator``.
    base : Scenario or None
        Default the thesis preset.
    n_jobs : int
        Parallel workers (joblib, loky).
    resume : bool
        Keep run files already present with the same feature hash.
    """
    import joblib
    from joblib import Parallel, delayed

    from testbed.scenario import dumps

    out = Path(out_dir)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    base = Scenario() if base is None else base
    est_name = type(make_estimator(estimator)).__name__
    if extractor is None:
        extractor = thesis_extractor()
    inn = extractor.block("innovations")
    if isinstance(inn, Innovations) and inn.estimator is None:
        inn.set_params(estimator=est_name)
    t0 = time.perf_counter()
    if not extractor.fitted_:
        fit_extractor(extractor, [FIT_SEED_OFFSET + int(s) for s in fit_seeds], base, n_orbits, duration_s, n_jobs)
    fhash = extractor.definition_hash
    t_fit = time.perf_counter() - t0
    specs = run_specs([TRAIN_SEED_OFFSET + int(s) for s in seeds], n_orbits, names, base, duration_s)
    old: dict[str, dict[str, Any]] = {}
    mpath = out / "manifest.json"
    if resume and mpath.exists():
        prev = json.loads(mpath.read_text())
        if prev.get("feature_hash") == fhash:
            old = {r["run_id"]: r for r in prev.get("runs", []) if (out / r["file"]).exists()}
    todo = [s for s in specs if s.run_id not in old]
    toml = dumps(base)
    results = Parallel(n_jobs=n_jobs)(
        delayed(_work)(sp, toml, n_orbits, duration_s, extractor, estimator, str(out)) for sp in todo)
    runs = [old[s.run_id] if s.run_id in old else next(r for r in results if r["run_id"] == s.run_id)
            for s in specs]
    joblib.dump(extractor, out / "extractor.joblib")
    manifest = {
        "version": DATASET_VERSION,
        "feature_definition": extractor.definition(),
        "feature_hash": fhash,
        "columns": list(extractor.names_),
        "meta_columns": list(META_COLUMNS),
        "estimator": estimator,
        "estimator_class": est_name,
        "seeds": [TRAIN_SEED_OFFSET + int(s) for s in seeds],
        "fit_seeds": [FIT_SEED_OFFSET + int(s) for s in fit_seeds],
        "seed_offset": TRAIN_SEED_OFFSET,
        "n_orbits": n_orbits,
        "duration_s": duration_s,
        "base_scenario_hash": base.content_hash(),
        "runs": runs,
        "data_hash": data_hash(runs, fhash),
        "build_seconds": {"fit": t_fit, "runs": float(sum(r.get("seconds", 0.0) for r in results))},
    }
    tmp = mpath.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=1, default=str))
    tmp.replace(mpath)
    return manifest


@dataclass
class Dataset:
    """A loaded database: all rows, the manifest and the fitted extractor."""

    frame: pd.DataFrame
    manifest: dict[str, Any]
    extractor: FeatureExtractor

    @property
    def feature_columns(self) -> list[str]:
        return list(self.manifest["columns"])

    @property
    def data_hash(self) -> str:
        return str(self.manifest["data_hash"])

    @property
    def feature_hash(self) -> str:
        return str(self.manifest["feature_hash"])

    def channels(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Multi-label targets (n, C) bool over :data:`fdir.labels.CHANNELS`, optionally of a row mask."""
        f = self.frame if rows is None else self.frame[rows]
        return f[list(CHANNEL_COLUMNS)].to_numpy(dtype=bool)

    def X(self, rows: np.ndarray | None = None) -> pd.DataFrame:
        """Feature columns (DataFrame, float32), optionally of a row mask."""
        f = self.frame if rows is None else self.frame[rows]
        return f[self.feature_columns]


def load(path: str | Path, verify: bool = True, seeds: Sequence[int] | None = None) -> Dataset:
    """Read a database written by :func:`build`.

    Parameters
    ----------
    verify : bool
        Check every file's SHA-256 against the manifest and the extractor against the feature hash.
    seeds : scenario seeds to load (default all).
    """
    import joblib

    path = Path(path)
    manifest = json.loads((path / "manifest.json").read_text())
    extractor = joblib.load(path / "extractor.joblib")
    if verify:
        if extractor.definition_hash != manifest["feature_hash"]:
            raise ValueError(f"{path}: extractor.joblib does not match the manifest's feature hash")
        if data_hash(manifest["runs"], manifest["feature_hash"]) != manifest["data_hash"]:
            raise ValueError(f"{path}: manifest data hash does not match its run list")
    frames = []
    for r in manifest["runs"]:
        if seeds is not None and r["seed"] not in set(seeds):
            continue
        f = path / r["file"]
        if verify and _file_sha(f) != r["sha256"]:
            raise ValueError(f"{f}: content differs from the manifest (sha256); rebuild the dataset")
        frames.append(pd.read_parquet(f))
    frame = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=[*META_COLUMNS,
                                                                                        *manifest["columns"]])
    return Dataset(frame, manifest, extractor)
