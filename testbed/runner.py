"""The Monte-Carlo runner: a study is a grid of truth cells and a list of pipelines.

A *truth cell* is one (scenario, anomaly case, seed): its telemetry is simulated once and cached on disk by
content hash. A *pipeline* is a named configuration replayed on every cell's telemetry. The runner knows no
registry: the study passes two callables,

* ``simulate_cell(cell) -> Telemetry`` and
* ``evaluate(cell, pipeline, telemetry) -> dict`` (one result row: metrics, timings),

and the runner does the rest: caching, resuming, parallel execution (joblib locally, a Dask cluster when a
``dask.distributed.Client`` or scheduler address is given), plug-in modules in every worker, progress, and failure
isolation. Every (cell, pipeline) result is written at once as its own small JSON file (atomic rename), so an
interrupted study resumes where it stopped and loses nothing. :func:`collect` gathers the rows into a DataFrame.

**Result identity** (DESIGN.md "Version 2"). A stored result belongs to its *result key*: the cell's telemetry key,
the hash of the pipeline's full configuration (``PipelineSpec.params``: the study records the class and every
constructor parameter there) and the *code fingerprint* (:func:`code_fingerprint`: a hash of the source files of
``testbed``, ``anomalies``, ``estimators``, ``fdir``, of the modules defining the two callables and of the plug-in
modules, plus the versions of every dependency that changes a number). A stored result whose key differs is
*stale* and is recomputed, unless ``reuse_stale`` (the CLI's ``--reuse-stale``) keeps it, saying so. The telemetry
cache is keyed likewise (cell key + fingerprint of ``testbed``/``anomalies`` and the simulating module).

**Failures.** A run whose evaluation raises is written as a row with ``status = "error"``, ``failed = True``, the
error and its full traceback; the next run of the study retries it unless ``keep_failed`` (``--keep-failed``).
:func:`failure_summary` lists them. A result file that is not valid JSON is moved aside to ``<name>.corrupt``,
named on stderr, and recomputed.

**Provenance.** Every row holds ``versions`` (JSON: python, testbed, gtsam, numba, filterpy, scikit-learn, numpy,
scipy, sgp4, ppigrf, pandas, the project's git commit and a dirty flag), ``wall_s`` and ``cpu_s`` of the run
(so a table's header can state the time of the runs that produced it, also on a resumed rerun).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

from testbed import __version__
from testbed.plugins import import_plugins, plugin_paths

if TYPE_CHECKING:
    import pandas as pd

    from testbed.scenario import Scenario
    from testbed.telemetry import Telemetry

__all__ = ["CODE_PACKAGES", "NUMERIC_DEPENDENCIES", "Cell", "PipelineSpec", "StudyError", "cached_telemetry",
           "code_fingerprint", "collect", "config_hash", "failure_summary", "provenance", "run_study"]

#: Packages whose source decides a result's numbers (hashed into the code fingerprint).
CODE_PACKAGES = ("testbed", "anomalies", "estimators", "fdir")
#: Packages whose source decides a telemetry's numbers.
TELEMETRY_PACKAGES = ("testbed", "anomalies")
#: Distributions whose version can change a number (recorded in every row, part of the code fingerprint).
NUMERIC_DEPENDENCIES = ("gtsam", "numba", "filterpy", "scikit-learn", "numpy", "scipy", "sgp4", "ppigrf", "pandas")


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
        """Content hash of the cell (scenario incl. anomalies, seed, telemetry format): the telemetry key."""
        from testbed.telemetry import FORMAT as TELEMETRY_FORMAT

        blob = json.dumps({"scenario": self.scenario.content_hash(), "seed": self.seed, "case": self.case,
                           "format": TELEMETRY_FORMAT,
                           "extra": [list(x) for x in self.extra]}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class PipelineSpec:
    """A named pipeline configuration: ``params`` must hold its full configuration (class and every parameter);
    they are recorded in every row and hashed into the result key."""

    name: str
    params: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)


def config_hash(pipeline: PipelineSpec) -> str:
    """Hash of a pipeline's configuration (``params``, canonical JSON)."""
    blob = json.dumps(pipeline.params, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------- provenance
def _dist_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _git(root: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


@lru_cache(maxsize=1)
def provenance() -> dict[str, Any]:
    """Versions of python, the testbed and every number-changing dependency, the git commit and a dirty flag.

    ``commit`` is ``"unknown"`` outside a git checkout; ``dirty`` is True when tracked or untracked files differ
    from the commit (the code fingerprint then tells the sources apart).
    """
    root = Path(__file__).resolve().parents[1]
    commit = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain", "--untracked-files=no") if commit else None
    out: dict[str, Any] = {"python": platform.python_version(), "testbed": __version__}
    out.update({name: _dist_version(name) for name in NUMERIC_DEPENDENCIES})
    out["commit"] = commit or "unknown"
    out["dirty"] = bool(status) if commit else None
    return out


def _module_files(names: Iterable[str]) -> list[Path]:
    files: list[Path] = []
    for name in names:
        try:
            mod = sys.modules.get(name) or importlib.import_module(name)
        except ImportError:
            continue
        f = getattr(mod, "__file__", None)
        if not f:
            continue
        f = Path(f)
        if f.name == "__init__.py":
            files.extend(sorted(p for p in f.parent.rglob("*.py") if "__pycache__" not in p.parts))
        else:
            files.append(f)
    return files


def _callable_modules(*fns: Any) -> list[str]:
    out = []
    for fn in fns:
        while isinstance(fn, partial):
            fn = fn.func
        mod = getattr(fn, "__module__", None) if callable(fn) and hasattr(fn, "__qualname__") else \
            type(fn).__module__
        if mod and mod != "__main__":
            out.append(mod)
        elif mod == "__main__" and getattr(sys.modules.get("__main__"), "__file__", None):
            out.append("__main__")
    return out


def code_fingerprint(modules: Iterable[str] = CODE_PACKAGES) -> str:
    """Hash of the source files of ``modules`` (a package: all its ``.py`` files) and the versions of
    :data:`NUMERIC_DEPENDENCIES` and Python."""
    h = hashlib.sha256()
    for f in sorted(set(_module_files(modules)), key=str):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    prov = provenance()
    h.update(json.dumps({k: prov[k] for k in ("python", "testbed", *NUMERIC_DEPENDENCIES)},
                        sort_keys=True).encode())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------------------------------------- files
def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _telemetry_path(cache_dir: Path, cell: Cell, fingerprint: str | None) -> Path:
    return cache_dir / (f"{cell.key}-{fingerprint[:10]}.parquet" if fingerprint else f"{cell.key}.parquet")


def cached_telemetry(cell: Cell, simulate_cell: Callable[[Cell], Telemetry], cache_dir: Path,
                     fingerprint: str | None = None) -> Telemetry:
    """The cell's telemetry from the cache, simulated and stored (atomically) if absent.

    ``fingerprint`` (the code fingerprint of the simulating code) is part of the file name: telemetry simulated
    by other code is not used (and is removed when the new file is written).
    """
    from testbed.telemetry import Telemetry

    cache_dir.mkdir(parents=True, exist_ok=True)
    path = _telemetry_path(cache_dir, cell, fingerprint)
    if path.exists():
        try:
            return Telemetry.from_parquet(path)
        except Exception:  # a truncated or foreign file: simulate again
            path.unlink(missing_ok=True)
    tel = simulate_cell(cell)
    tel.to_parquet(path)
    for old in cache_dir.glob(f"{cell.key}*.parquet"):
        if old != path:
            old.unlink(missing_ok=True)
    return tel


def _result_path(results_dir: Path, cell: Cell, pipeline: PipelineSpec) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in pipeline.name)
    return results_dir / f"{cell.key}__{safe}.json"


def _read_result(path: Path) -> dict[str, Any] | None:
    """The stored row, or None after moving a corrupt file aside (named on stderr)."""
    try:
        row = json.loads(path.read_text())
        if not isinstance(row, dict) or "status" not in row:
            raise ValueError("not a result row (no 'status')")
        return row
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        aside = path.with_name(path.name + ".corrupt")
        path.replace(aside)
        print(f"runner: corrupt result file {path} ({type(exc).__name__}: {exc}); moved to {aside.name}, "
              "recomputing", file=sys.stderr)
        return None


def result_key(cell: Cell, pipeline: PipelineSpec, fingerprint: str) -> str:
    """The identity of a result: telemetry key, configuration hash, code fingerprint."""
    blob = f"{cell.key}|{config_hash(pipeline)}|{fingerprint}"
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


@dataclass(frozen=True)
class _Context:
    """What every worker needs besides the pair: the callables, folders, identity and plug-ins."""

    simulate_cell: Callable
    evaluate: Callable
    cache_dir: Path
    results_dir: Path
    fingerprint: str
    telemetry_fingerprint: str
    versions: str
    plugins: tuple[str, ...] = ()
    plugin_paths: tuple[str, ...] = ()


def _run_one(cell: Cell, pipeline: PipelineSpec, ctx: _Context) -> dict[str, Any]:
    """Evaluate one (cell, pipeline) and write its row; never raises an ``Exception`` (errors become rows)."""
    path = _result_path(ctx.results_dir, cell, pipeline)
    row: dict[str, Any] = {"case": cell.case, "seed": cell.seed, "pipeline": pipeline.name,
                           "cell_key": cell.key, "scenario_hash": cell.scenario.content_hash(),
                           "params": json.dumps(pipeline.params, sort_keys=True, default=str),
                           "config_hash": config_hash(pipeline), "code_fingerprint": ctx.fingerprint,
                           "result_key": result_key(cell, pipeline, ctx.fingerprint), "versions": ctx.versions,
                           # the cell's drawn dispersions (testbed.dispersions), a column per quantity
                           **{f"disp_{k}": v for k, v in cell.extra}}
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        import_plugins(ctx.plugins, ctx.plugin_paths)
        tel = cached_telemetry(cell, ctx.simulate_cell, ctx.cache_dir, ctx.telemetry_fingerprint)
        metrics = ctx.evaluate(cell, pipeline, tel)
        row.update(metrics)
        row["status"] = "ok"
        row["failed"] = False
        row["error"] = ""
    except Exception as exc:  # recorded, not fatal
        row["status"] = "error"
        row["failed"] = True
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc()
    row["wall_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0
    _atomic_write_text(path, json.dumps(row, sort_keys=True, default=_json_default))
    return row


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def run_study(cells: Sequence[Cell], pipelines: Sequence[PipelineSpec], simulate_cell: Callable[[Cell], Telemetry],
              evaluate: Callable[[Cell, PipelineSpec, Telemetry], dict[str, Any]], out_dir: str | Path,
              jobs: int = 1, client: Any = None, scheduler: str | None = None, progress: bool = True, *,
              plugins: Sequence[str] = (), reuse_stale: bool = False, keep_failed: bool = False,
              warm: Callable[[], Any] | None = None, code: Sequence[str] = ()) -> pd.DataFrame:
    """Run every (cell, pipeline) without a current result and return all rows (done before and now).

    Parameters
    ----------
    cells, pipelines : sequences
        The truth grid and the pipelines; each pair is one run.
    simulate_cell, evaluate : callables
        See the module docstring. Both must be picklable (module-level functions) for parallel execution.
    out_dir : path
        ``out_dir/telemetry`` caches telemetry, ``out_dir/runs`` holds one JSON row per run.
    jobs : int
        Local worker processes (joblib/loky); 1 runs in this process.
    client : dask.distributed.Client, optional
        Run on this Dask cluster instead (joblib's Dask backend); ``scheduler`` (``tcp://host:8786``) connects one.
    progress : bool
        Show a tqdm progress bar (runs done / total, ETA; started after the warm-up so compilation is not in it).
    plugins : sequence of str
        Modules imported in this process and in every worker before its first run (they register estimators,
        anomalies, detectors …); their sources are part of the code fingerprint.
    reuse_stale : bool
        Keep stored results whose key differs (changed configuration or code) instead of recomputing them.
    keep_failed : bool
        Keep stored failed runs instead of retrying them.
    warm : callable, optional
        Called once in this process before any worker starts, when there is work to do (a study warms numba's
        on-disk cache here, so the workers load compiled kernels instead of compiling each).
    code : sequence of str
        Further modules whose sources decide the numbers (e.g. the study helpers), added to the fingerprint.

    Returns
    -------
    pandas.DataFrame
        One row per (cell, pipeline), from :func:`collect`; ``stale`` marks rows reused under ``reuse_stale``.
    """
    if not cells:
        raise StudyError("cells: the study has no truth cells (zero seeds or no cases?)")
    if not pipelines:
        raise StudyError("pipelines: the study has no pipelines")
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
        raise StudyError(f"jobs: must be an integer >= 1, got {jobs!r}")
    names = [p.name for p in pipelines]
    if len(set(names)) != len(names):
        raise StudyError(f"pipelines: names must be unique, got {names}")
    plugins = tuple(plugins)
    import_plugins(plugins)
    paths = plugin_paths(plugins)
    own = _callable_modules(simulate_cell, evaluate)
    fingerprint = code_fingerprint([*CODE_PACKAGES, *code, *own, *plugins])
    tel_fp = code_fingerprint([*TELEMETRY_PACKAGES, *code, *_callable_modules(simulate_cell), *plugins])
    out_dir = Path(out_dir)
    cache_dir, results_dir = out_dir / "telemetry", out_dir / "runs"
    results_dir.mkdir(parents=True, exist_ok=True)
    ctx = _Context(simulate_cell, evaluate, cache_dir, results_dir, fingerprint, tel_fp,
                   json.dumps(provenance(), sort_keys=True), plugins, paths)

    todo: list[tuple[Cell, PipelineSpec]] = []
    stale_keys: set[str] = set()
    n_stale = n_retry = n_reused = 0
    for c in cells:
        for p in pipelines:
            path = _result_path(results_dir, c, p)
            row = _read_result(path) if path.exists() else None
            if row is None:
                todo.append((c, p))
            elif row.get("result_key") != result_key(c, p, fingerprint):
                if reuse_stale:
                    n_reused += 1
                    stale_keys.add(str(row.get("result_key")))
                else:
                    n_stale += 1
                    todo.append((c, p))
            elif row.get("status") != "ok" and not keep_failed:
                n_retry += 1
                todo.append((c, p))
    if n_stale:
        print(f"runner: {n_stale} stored result(s) are stale (configuration or code changed): recomputing "
              "(--reuse-stale keeps them)", file=sys.stderr)
    if n_reused:
        print(f"runner: reusing {n_reused} stale result(s) computed with another configuration or code "
              "(--reuse-stale); their rows have stale = True", file=sys.stderr)
    if n_retry:
        print(f"runner: retrying {n_retry} failed run(s) (--keep-failed keeps them)", file=sys.stderr)
    total = len(cells) * len(pipelines)

    if todo and warm is not None:
        t0 = time.perf_counter()
        print("runner: compiling the numba kernels once for this machine (on-disk cache, loaded by every worker)…",
              file=sys.stderr, flush=True)
        warm()
        print(f"runner: compiled in {time.perf_counter() - t0:.0f} s (not counted in the ETA)", file=sys.stderr)

    bar = None
    if progress and todo:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, initial=total - len(todo), unit="run", desc="study", smoothing=0.05)

    # Simulate each needed cell once first (so pipelines of one cell never race to write its telemetry).
    needed = list({c.key: c for c, _ in todo}.values())
    if needed:
        _map(partial(_simulate_only, ctx=ctx), needed, jobs, client, scheduler, None)
    _map(partial(_run_pair, ctx=ctx), todo, jobs, client, scheduler, bar)
    if bar is not None:
        bar.close()
    keys = {(c.key, p.name) for c in cells for p in pipelines}
    df = collect(out_dir)
    df = df[[(k, p) in keys for k, p in zip(df["cell_key"], df["pipeline"], strict=True)]].reset_index(drop=True)
    df["stale"] = df["result_key"].astype(str).isin(stale_keys) if "result_key" in df else False
    return df


def _simulate_only(cell: Cell, ctx: _Context) -> None:
    try:
        import_plugins(ctx.plugins, ctx.plugin_paths)
        cached_telemetry(cell, ctx.simulate_cell, ctx.cache_dir, ctx.telemetry_fingerprint)
    except Exception:  # the run rows will record the error
        pass


def _run_pair(pair: tuple[Cell, PipelineSpec], ctx: _Context) -> dict[str, Any]:
    return _run_one(pair[0], pair[1], ctx)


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
    """All result rows written under ``out_dir/runs`` as a DataFrame (sorted by case, seed, pipeline).

    A file that is not a valid row is moved aside (``.corrupt``) and named on stderr.
    """
    import pandas as pd

    rows = []
    for p in sorted((Path(out_dir) / "runs").glob("*.json")):
        row = _read_result(p)
        if row is not None:
            rows.append(row)
    if not rows:
        return pd.DataFrame(columns=["case", "seed", "pipeline", "cell_key", "status", "error", "failed"])
    df = pd.DataFrame(rows)
    return df.sort_values(["case", "seed", "pipeline"], kind="stable").reset_index(drop=True)


def failure_summary(df: pd.DataFrame, limit: int = 20) -> str | None:
    """``None`` when every run succeeded, else one line: the count and the failed runs (case/seed/pipeline)."""
    if df.empty or "status" not in df:
        return None
    bad = df[df["status"] != "ok"]
    if bad.empty:
        return None
    names = [f"{r.case}/seed {r.seed}/{r.pipeline}" for r in bad.itertuples()]
    more = f", … ({len(names) - limit} more)" if len(names) > limit else ""
    errors = sorted(set(bad["error"].astype(str)))
    return (f"{len(bad)} of {len(df)} run(s) failed: {', '.join(names[:limit])}{more}. Errors: "
            f"{'; '.join(errors[:3])}{' …' if len(errors) > 3 else ''} (tracebacks in runs/*.json; rerun retries "
            "them unless --keep-failed)")
