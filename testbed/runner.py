"""The Monte-Carlo runner: a study is a grid of truth cells and a list of pipelines.

A *truth cell* is one (scenario, anomaly case, seed): its telemetry is simulated once and cached on disk by
content hash. A *pipeline* is a named configuration replayed on every cell's telemetry. The runner knows no
registry: the study passes two callables,

* ``simulate_cell(cell) -> Telemetry`` and
* ``evaluate(cell, pipeline, telemetry) -> dict`` (one result row: metrics, timings),

and the runner does the rest: caching, resuming, parallel execution (joblib locally, a Dask cluster when a
``dask.distributed.Client`` or scheduler address is given), progress, and failure isolation. Every finished
(cell, pipeline) result is written at once as its own small JSON file (atomic rename), so an interrupted study
resumes where it stopped and loses nothing; a failing run is recorded with its error and does not stop the
others. :func:`collect` gathers the rows into a DataFrame.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed import __version__
from testbed.scenario import Scenario
from testbed.telemetry import FORMAT as TELEMETRY_FORMAT
from testbed.telemetry import Telemetry

__all__ = ["Cell", "PipelineSpec", "StudyError", "cached_telemetry", "collect", "run_study"]


class StudyError(ValueError):
    """A study argument is wrong (the message names it)."""


@dataclass(frozen=True)
class Cell:
    """One truth cell: a scenario (with its anomalies), a case name for the tables and the seed."""

    case: str
    scenario: Scenario
    seed: int
    extra: tuple[tuple[str, Any], ...] = ()

    @property
    def key(self) -> str:
        """Content hash of the cell (scenario incl. anomalies, seed, telemetry format): the telemetry cache key."""
        blob = json.dumps({"scenario": self.scenario.content_hash(), "seed": self.seed, "case": self.case,
                           "format": TELEMETRY_FORMAT,
                           "extra": [list(x) for x in self.extra]}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class PipelineSpec:
    """A named pipeline configuration (what to build is the study's business: ``params`` are recorded)."""

    name: str
    params: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def cached_telemetry(cell: Cell, simulate_cell: Callable[[Cell], Telemetry], cache_dir: Path) -> Telemetry:
    """The cell's telemetry from the cache, simulated and stored (atomically) if absent."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"{cell.key}.parquet"
    if path.exists():
        try:
            return Telemetry.from_parquet(path)
        except Exception:  # a truncated or foreign file: simulate again
            path.unlink(missing_ok=True)
    tel = simulate_cell(cell)
    tel.to_parquet(path)
    return tel


def _result_path(results_dir: Path, cell: Cell, pipeline: PipelineSpec) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in pipeline.name)
    return results_dir / f"{cell.key}__{safe}.json"


def _versions() -> dict[str, str]:
    import scipy

    return {"testbed": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "python": platform.python_version()}


def _run_one(cell: Cell, pipeline: PipelineSpec, simulate_cell: Callable, evaluate: Callable, cache_dir: Path,
             results_dir: Path) -> dict[str, Any]:
    """Evaluate one (cell, pipeline) and write its row; never raises (errors become rows)."""
    path = _result_path(results_dir, cell, pipeline)
    row: dict[str, Any] = {"case": cell.case, "seed": cell.seed, "pipeline": pipeline.name,
                           "cell_key": cell.key, "scenario_hash": cell.scenario.content_hash(),
                           "params": json.dumps(pipeline.params, sort_keys=True, default=str),
                           "versions": json.dumps(_versions(), sort_keys=True)}
    t0 = time.perf_counter()
    try:
        tel = cached_telemetry(cell, simulate_cell, cache_dir)
        metrics = evaluate(cell, pipeline, tel)
        row.update(metrics)
        row["status"] = "ok"
        row["error"] = ""
    except Exception as exc:  # recorded, not fatal
        row["status"] = "error"
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=8)
    row["wall_s"] = time.perf_counter() - t0
    _atomic_write_text(path, json.dumps(row, sort_keys=True, default=_json_default))
    return row


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def run_study(cells: Sequence[Cell], pipelines: Sequence[PipelineSpec], simulate_cell: Callable[[Cell], Telemetry],
              evaluate: Callable[[Cell, PipelineSpec, Telemetry], dict[str, Any]], out_dir: str | Path,
              jobs: int = 1, client: Any = None, scheduler: str | None = None, progress: bool = True
              ) -> pd.DataFrame:
    """Run every (cell, pipeline) not already done and return all rows (done before and now).

    Parameters
    ----------
    cells, pipelines : sequences
        The truth grid and the pipelines; each pair is one run.
    simulate_cell, evaluate : callables
        See the module docstring. Both must be picklable (module-level functions) for parallel execution.
    out_dir : path
        ``out_dir/telemetry`` caches telemetry, ``out_dir/runs`` holds one JSON row per finished run.
    jobs : int
        Local worker processes (joblib/loky); 1 runs in this process.
    client : dask.distributed.Client, optional
        Run on this Dask cluster instead (joblib's Dask backend); ``scheduler`` (``tcp://host:8786``) connects one.
    progress : bool
        Show a tqdm progress bar (runs done / total, ETA).

    Returns
    -------
    pandas.DataFrame
        One row per (cell, pipeline), from :func:`collect`.
    """
    if not cells:
        raise StudyError("cells: the study has no truth cells (zero seeds or no cases?)")
    if not pipelines:
        raise StudyError("pipelines: the study has no pipelines")
    if jobs < 1:
        raise StudyError(f"jobs: must be >= 1, got {jobs}")
    names = [p.name for p in pipelines]
    if len(set(names)) != len(names):
        raise StudyError(f"pipelines: names must be unique, got {names}")
    out_dir = Path(out_dir)
    cache_dir, results_dir = out_dir / "telemetry", out_dir / "runs"
    results_dir.mkdir(parents=True, exist_ok=True)
    todo = [(c, p) for c in cells for p in pipelines if not _result_path(results_dir, c, p).exists()]
    total = len(cells) * len(pipelines)

    bar = None
    if progress and todo:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, initial=total - len(todo), unit="run", desc="study", smoothing=0.05)

    # Simulate each needed cell once first (so pipelines of one cell never race to write its telemetry).
    needed = list({c.key: c for c, _ in todo}.values())
    if needed:
        _map(partial(_simulate_only, simulate_cell=simulate_cell, cache_dir=cache_dir), needed, jobs, client,
             scheduler, None)
    _map(partial(_run_pair, simulate_cell=simulate_cell, evaluate=evaluate, cache_dir=cache_dir,
                 results_dir=results_dir), todo, jobs, client, scheduler, bar)
    if bar is not None:
        bar.close()
    keys = {(c.key, p.name) for c in cells for p in pipelines}
    df = collect(out_dir)
    return df[[(k, p) in keys for k, p in zip(df["cell_key"], df["pipeline"], strict=True)]].reset_index(drop=True)


def _simulate_only(cell: Cell, simulate_cell: Callable, cache_dir: Path) -> None:
    try:
        cached_telemetry(cell, simulate_cell, cache_dir)
    except Exception:  # the run rows will record the error
        pass


def _run_pair(pair: tuple[Cell, PipelineSpec], simulate_cell: Callable, evaluate: Callable, cache_dir: Path,
              results_dir: Path) -> dict[str, Any]:
    return _run_one(pair[0], pair[1], simulate_cell, evaluate, cache_dir, results_dir)


def _map(fn: Callable, items: Sequence[Any], jobs: int, client: Any, scheduler: str | None, bar: Any) -> None:
    if not items:
        return
    if client is None and scheduler is not None:
        from dask.distributed import Client

        client = Client(scheduler)
    if client is None and jobs == 1:
        for it in items:
            fn(it)
            if bar is not None:
                bar.update(1)
        return
    from joblib import Parallel, delayed, parallel_config

    backend = "dask" if client is not None else "loky"
    n_jobs = -1 if client is not None else jobs
    with parallel_config(backend=backend, n_jobs=n_jobs):
        gen = Parallel(return_as="generator_unordered")(delayed(fn)(it) for it in items)
        for _ in gen:
            if bar is not None:
                bar.update(1)


def collect(out_dir: str | Path) -> pd.DataFrame:
    """All result rows written under ``out_dir/runs`` as a DataFrame (sorted by case, seed, pipeline)."""
    rows = []
    for p in sorted((Path(out_dir) / "runs").glob("*.json")):
        rows.append(json.loads(p.read_text()))
    if not rows:
        return pd.DataFrame(columns=["case", "seed", "pipeline", "cell_key", "status", "error"])
    df = pd.DataFrame(rows)
    return df.sort_values(["case", "seed", "pipeline"], kind="stable").reset_index(drop=True)
