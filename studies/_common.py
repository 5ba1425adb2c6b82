"""Helpers every study shares: the anomaly grid, the command line, tables, series, figures, warm-up, exit code.

No study imports from another study: what two studies share lives here (FDIR-specific machinery in
:mod:`studies._fdir_common`). The module imports only the standard library at the top, so that
``python -m studies.NAME --help`` answers at once (numpy, pandas, numba, gtsam and scikit-learn are imported inside
the functions that need them).

Command line (every study with a runner): ``--jobs`` (integer ≥ 1), ``--scheduler`` (Dask), ``--plugin
module[,module]`` (imported here and in every worker), ``--reuse-stale``, ``--keep-failed``, ``--no-progress``;
sizes ``--orbits`` (finite, > 0), ``--seeds`` (integer ≥ 1), ``--full``. A mistake ends in a one-line usage error
with exit status 2 (``argparse``'s ``parser.error``) before anything is created; a study whose runs failed exits
with status 1 after listing them (:func:`exit_code`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd

    from testbed.runner import Cell, PipelineSpec
    from testbed.scenario import Scenario
    from testbed.telemetry import Telemetry

# ---------------------------------------------------------------------------------------------- the grid
#: anomaly cases: name -> (list of anomaly tables, windowed?) ; a windowed case acts in the middle third
CASES: dict[str, tuple[list[dict[str, Any]], bool]] = {
    "nominal": ([], False),
    # the thesis's worst case (the fine sensor reports the reflected ray), pinned so the studies keep the thesis
    # comparison; the graded model (the anomaly's default) is its own case
    "reflection": ([{"name": "reflection", "target": "sun_fine", "mode": "reflected_ray"}], False),
    "reflection_graded": ([{"name": "reflection", "target": "sun_fine", "mode": "centroid"}], False),
    "moon_horizon": ([{"name": "moon_horizon"}], False),
    "panel_dipole": ([{"name": "panel_dipole"}], False),
    # a bright Earth on the coarse sun sensor's photodiodes: albedo 0.5, which the dispersed preset's size scale
    # U(0.5, 2) spreads over 0.25–1.0 (the physical limit), against the 0.25–0.40 nominal it already carries (a
    # draw below the run's nominal adds nothing: its effect-based label stays off)
    "albedo": ([{"name": "albedo", "albedo": 0.5}], False),
    "wheel_failure": ([{"name": "wheel_failure", "target": "wheel_y"}], True),
    "bias_mag": ([{"name": "bias", "target": "mag", "magnitude": 0.05}], True),
    "drift_sun_fine": ([{"name": "drift", "target": "sun_fine", "rate_per_s": 5e-5}], True),
    "noise_x5_nadir": ([{"name": "noise", "target": "nadir", "factor": 5.0}], True),
    "stuck_mag": ([{"name": "stuck", "target": "mag"}], True),
    "dropout_sun_fine": ([{"name": "dropout", "target": "sun_fine"}], True),
    "spikes_sun_fine": ([{"name": "spikes", "target": "sun_fine", "event_probability": 0.1, "angle_deg": 30.0}],
                        True),
}

#: Cases that also change the scenario: name -> (anomaly tables, windowed?, scenario overrides as nested tables
#: applied to the base before the dispersions, :func:`with_overrides`). Run by name (``--anomalies``); not in the
#: main study's default set (its 10-minute budget). ``reflection_yaw`` flies the yaw-steering profile, under
#: which the graded reflection occurs twice an orbit when |β| < 38° (docs/anomalies.md); ``coil_coupling`` puts
#: the magnetorquers' own field on the magnetometer, ``coil_blanked`` the same with the onboard blanking.
SCENARIO_CASES: dict[str, tuple[list[dict[str, Any]], bool, dict[str, Any]]] = {
    "reflection_yaw": ([{"name": "reflection", "target": "sun_fine", "mode": "centroid"}], False,
                       {"controller": {"attitude_profile": "nadir_yaw_steering"}}),
    "coil_coupling": ([], False, {"actuators": {"magnetorquers": {"field_at_magnetometer": True}}}),
    "coil_blanked": ([], False, {"actuators": {"magnetorquers": {"field_at_magnetometer": True}},
                                 "controller": {"mag_blanking": True}}),
}

BURN_IN_S = 300.0  # convergence from the 5° initial error is excluded from the error statistics
SEED_OFFSET = 0  # evaluation seeds 0..N-1; FDIR training data uses disjoint seeds (fdir.build_dataset)
#: Modules (besides the library packages and the study's own) whose sources decide a study's numbers.
CODE = ("studies._common", "studies._fdir_common")


def with_overrides(scenario: Any, overrides: dict[str, Any], where: str = "scenario") -> Any:
    """``scenario`` (a frozen dataclass) with nested fields replaced: ``{"controller": {"mag_blanking": True}}``.

    Raises
    ------
    StudyError
        Naming the dotted field that does not exist.
    """
    from testbed.runner import StudyError

    changes = {}
    for key, value in overrides.items():
        if not hasattr(scenario, key):
            raise StudyError(f"{where}.{key}: no such field")
        cur = getattr(scenario, key)
        changes[key] = (with_overrides(cur, value, f"{where}.{key}")
                        if isinstance(value, dict) and dataclasses.is_dataclass(cur) else value)
    return dataclasses.replace(scenario, **changes)


def build_cells(cases: list[str], seeds: int, orbits: float, base: Scenario | None = None,
                start_s: float = 0.0, table: dict[str, tuple[list[dict[str, Any]], bool]] | None = None,
                seed_offset: int = 0) -> list[Cell]:
    """Truth cells: one per (case, seed); generic faults scheduled over the middle third of the run.

    A ``base`` with a ``[dispersions]`` table (e.g. ``scenarios/dispersed.toml``) is drawn per seed in the
    evaluation stream (:func:`testbed.dispersions.disperse`): every cell holds its concrete run scenario (its drawn
    anomaly onset, duration and size replace the middle-third window) and ``Cell.extra`` the drawn values.

    ``start_s`` moves the start of the runs that many seconds after the TLE epoch (e.g. 4700 s puts the
    thesis orbit's sunrise, and with it the reflection, into a short run); with a dispersed base, after each
    run's drawn epoch. ``table`` is the case table (default :data:`CASES`). ``seed_offset`` is added to the
    seeds ``SEED_OFFSET + 0 … seeds − 1`` (a run set of its own seeds, e.g. a tuning set).
    """
    from anomalies.registry import geometric, size_parameter
    from testbed.dispersions import disperse
    from testbed.environment import n_steps, start_time
    from testbed.runner import Cell
    from testbed.scenario import AnomalySpec, Scenario

    table = CASES if table is None else table
    base = base or Scenario()
    start_jd = base.time.start_jd
    dispersed_base = base.dispersions is not None and base.dispersions.enabled
    if start_s and not dispersed_base:
        jd, fr = start_time(base)
        start_jd = jd + fr + start_s / 86400.0
    base = base.replace(time=dataclasses.replace(base.time, n_orbits=orbits, duration_s=None, start_jd=start_jd))
    length_s = n_steps(base) * base.time.dt_s
    cells = []
    for case in cases:
        if case in table:
            specs, windowed = table[case][:2]
        elif case in SCENARIO_CASES:
            specs, windowed = SCENARIO_CASES[case][:2]
        else:
            raise KeyError(f"case {case!r}: not in the case table nor in SCENARIO_CASES")
        tables = []
        for spec in specs:
            spec = dict(spec)
            if windowed:
                spec.setdefault("onset_s", round(length_s / 3.0))
                spec.setdefault("duration_s", round(length_s / 3.0))
            tables.append(AnomalySpec.from_mapping(spec))
        sc = base.replace(anomalies=tuple(tables))
        if case in SCENARIO_CASES:
            sc = with_overrides(sc, SCENARIO_CASES[case][2])
        for s in range(seeds):
            seed = SEED_OFFSET + seed_offset + s
            if sc.dispersions is not None and sc.dispersions.enabled:
                # the run's draw (testbed.dispersions): the same geometry for every case of a seed, so cases and
                # pipelines compare on paired runs; the drawn values travel with the cell into its result rows
                concrete, record = disperse(sc.replace(seed=seed), size_parameter, geometric)
                if start_s:  # relative to the run's drawn epoch, not the preset's (which would undo the draw)
                    jd, fr = start_time(concrete)
                    concrete = concrete.replace(time=dataclasses.replace(
                        concrete.time, start_jd=jd + fr + start_s / 86400.0))
                cells.append(Cell(case, concrete, seed, extra=tuple(sorted(record.items()))))
            else:
                cells.append(Cell(case, sc, seed))
    return cells


def simulate_cell(cell: Cell) -> Telemetry:
    """Reference-loop telemetry of a cell (anomalies built by the registry from the scenario's tables)."""
    import anomalies
    from testbed.simulator import simulate

    sc = cell.scenario.replace(seed=cell.seed)
    return simulate(sc, anomalies=anomalies.from_scenario(sc))


def window(cell: Cell) -> tuple[float, float] | None:
    """(start, end) in s of a windowed anomaly of the cell, None when its anomalies act from the first step."""
    for a in cell.scenario.anomalies:
        d = a.as_dict()
        if "duration_s" in d:
            return float(d.get("onset_s", 0.0)), float(d.get("onset_s", 0.0)) + float(d["duration_s"])
    return None


def estimator_params(name: str) -> dict[str, Any]:
    """The full configuration of registered estimator ``name``: name, class and every constructor parameter."""
    import estimators

    est = estimators.make(name)
    cls = type(est)
    return {"estimator": name, "class": f"{cls.__module__}.{cls.__qualname__}", **est.get_params()}


# ---------------------------------------------------------------------------------------------- series
def save_series(series_dir: Path, cell: Cell, pipeline: PipelineSpec, t_s: np.ndarray, err_deg: np.ndarray,
                eclipse: np.ndarray, active: np.ndarray) -> None:
    """Write one run's error history (read back by :func:`figures`) as ``<cell key>__<pipeline>.npz``."""
    import numpy as np

    series_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(series_dir / f"{cell.key}__{pipeline.name}.npz", t_s=t_s, err_deg=err_deg.astype(np.float32),
                        eclipse=eclipse, active=active)


# ---------------------------------------------------------------------------------------------- tables
def fmt(x: pd.Series, digits: int) -> str:
    """Median [95 % CI of the median] of a sample (``–`` when empty; the value alone for one run).

    The interval is the distribution-free order-statistic interval (:func:`testbed.statistics.median_ci`);
    ``*`` marks an interval below 95 % coverage (fewer than 6 runs: the sample range).
    """
    from testbed.statistics import format_cell

    x = x.dropna()
    if x.empty:
        return "–"
    if len(x) == 1:
        return f"{float(x.iloc[0]):.{digits}f}"
    return format_cell(x.to_numpy(dtype=float), digits)


def table(df: pd.DataFrame, column: str, cases: list[str], pipelines: list[str], digits: int = 2) -> pd.DataFrame:
    """Case × pipeline table of ``column``: median [95 % CI] over runs (failed runs shown as 'error'); the
    last column ``n`` is the number of finished runs per cell (a range where cells differ)."""
    import pandas as pd

    out = pd.DataFrame(index=cases, columns=pipelines, dtype=object)
    for case in cases:
        for p in pipelines:
            sel = df[(df["case"] == case) & (df["pipeline"] == p)]
            if sel.empty:
                out.loc[case, p] = "–"
            elif (sel["status"] != "ok").all():
                out.loc[case, p] = "error"
            else:
                out.loc[case, p] = fmt(sel.loc[sel["status"] == "ok", column].astype(float), digits)
    ns = []
    for case in cases:
        k = [int(((df["case"] == case) & (df["pipeline"] == p) & (df["status"] == "ok")
                  & df[column].notna()).sum()) for p in pipelines] if column in df else [0]
        ns.append(str(min(k)) if min(k) == max(k) else f"{min(k)}–{max(k)}")
    out["n"] = ns
    return out


def rate_table(df: pd.DataFrame, column: str, cases: list[str], pipelines: list[str], share: bool = False,
               drop_empty: bool = True) -> pd.DataFrame:
    """Case × pipeline ``k/n`` of a 0/1 (or boolean) per-run ``column`` over the finished runs where it is defined
    (``"–"`` where none is); ``share`` appends ``(k/n)`` to two decimals; ``drop_empty`` drops the cases without
    any judged run."""
    import pandas as pd

    ok = df[df["status"] == "ok"]
    out = pd.DataFrame(index=cases, columns=pipelines, dtype=object)
    for c in cases:
        for p in pipelines:
            x = (ok.loc[(ok["case"] == c) & (ok["pipeline"] == p), column].dropna().astype(float) if column in ok
                 else pd.Series([], dtype=float))
            out.loc[c, p] = "–" if x.empty else f"{int(x.sum())}/{len(x)}" + (f" ({x.mean():.2f})" if share else "")
    return out.loc[[c for c in cases if (out.loc[c] != "–").any()]] if drop_empty else out


def to_markdown(df: pd.DataFrame, index: bool = True) -> str:
    """A DataFrame as a GitHub Markdown table (no extra dependency)."""
    cols = ([df.index.name or ""] if index else []) + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        cells = ([str(idx)] if index else []) + [str(v) for v in row.tolist()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def sections(df: pd.DataFrame, cases: list[str], pipes: list[str], spec: Sequence[tuple[str, str, int]]) -> str:
    """Markdown sections, one case × pipeline table (median [95 % CI] over runs, n per row) per metric present,
    then the failed runs."""
    parts = []
    for col, title, digits in spec:
        if col not in df.columns or df[col].isna().all():
            continue
        parts.append(f"\n### {title}\n\n" + to_markdown(table(df, col, cases, pipes, digits)))
    errors = df[df["status"] != "ok"]
    if not errors.empty:
        parts.append("\n### Failed runs\n\n" + to_markdown(errors[["case", "seed", "pipeline", "error"]],
                                                            index=False))
    return "\n".join(parts) + "\n"


def paired_section(df: pd.DataFrame, column: str, cases: list[str], pairs: Sequence[tuple[str, str]],
                   title: str, seed: int = 0) -> str:
    """A Markdown table of paired verdicts "A lower than B (CI …, p = …)" per case and pipeline pair.

    The two pipelines of a pair are matched on the seed (every pipeline of a case replays the same run of that
    seed); the difference is ``A − B`` of ``column``; Holm's correction runs over every comparison of the table
    (:func:`testbed.statistics.paired_verdicts`). Pairs with a pipeline absent from ``df`` are skipped.
    """
    import numpy as np

    from testbed.statistics import paired_verdicts

    ok = df[df["status"] == "ok"]
    have = set(ok["pipeline"])
    pairs = [(a, b) for a, b in pairs if a in have and b in have]
    if not pairs or column not in ok:
        return ""
    v = paired_verdicts(ok, column, "case", "pipeline", "seed", pairs, np.random.default_rng(seed),
                        row_order=cases)
    if v.empty:
        return ""
    rows = [f"| {r.row} | {r.a} − {r.b} | {r.n} | {r.verdict} |" for r in v.itertuples()]
    return (f"\n### {title}\n\nMedian paired difference with a 95 % bootstrap CI and the two-sided Wilcoxon "
            f"signed-rank p-value, Holm-corrected over the {len(v)} comparisons of this table; a verdict needs both "
            "the corrected p < 0.05 and a CI that excludes 0.\n\n"
            "| case | pair | n | verdict |\n|---|---|---|---|\n" + "\n".join(rows) + "\n")


def write_outputs(df: pd.DataFrame, out: Path, text: str) -> None:
    """``runs.csv``, ``runs.parquet`` and ``tables.md`` of a study."""
    df.to_csv(out / "runs.csv", index=False)
    df.astype({c: str for c in df.columns if df[c].dtype == object}).to_parquet(out / "runs.parquet")
    (out / "tables.md").write_text(text)


def run_time(df: pd.DataFrame, jobs: int) -> str:
    """The compute of the runs behind a table (summed from their rows, so a resumed rerun states it too)."""
    wall = float(df["wall_s"].sum()) if "wall_s" in df and len(df) else 0.0
    cpu = float(df["cpu_s"].sum()) if "cpu_s" in df and len(df) else float("nan")
    cpu_text = f", {cpu:.0f} CPU-s" if math.isfinite(cpu) else ""
    return f"{wall:.0f} s of run time{cpu_text} (summed over the runs; {jobs} worker(s) in this invocation)"


def versions_line(df: pd.DataFrame | None = None) -> str:
    """Versions of Python, the testbed, every number-changing dependency and the project commit."""
    import json

    from testbed.runner import provenance

    v: dict[str, Any] = dict(provenance())
    if df is not None and "versions" in df and len(df):
        try:
            v = json.loads(str(df["versions"].iloc[0]))
        except (TypeError, ValueError):
            pass
    commit = str(v.pop("commit", "unknown"))[:12]
    dirty = v.pop("dirty", None)
    return ", ".join(f"{k} {val}" for k, val in v.items()) + f"; commit {commit}{' (dirty)' if dirty else ''}"


# ---------------------------------------------------------------------------------------------- figures
def figures(df: pd.DataFrame, cases: list[str], pipelines: list[str], out: Path) -> None:
    """Per case, error versus time of every pipeline (median over seeds and band, :func:`studies.plotting.
    error_band_figure`; burn-in, anomaly window and eclipses shaded); a heat map of the median RMS."""
    import numpy as np

    from studies.plotting import error_band_figure, heatmap

    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    ok = df[df["status"] == "ok"]
    for case in cases:
        runs: dict[str, np.ndarray] = {}
        t = eclipse = active = None
        seeds: list[int] = []
        for p in pipelines:
            sel = ok[(ok["case"] == case) & (ok["pipeline"] == p)].sort_values("seed")
            files = [out / "series" / f"{key}__{p}.npz" for key in sel["cell_key"]]
            series = [np.load(f) for f in files if f.exists()]
            if not series or any(len(d["t_s"]) != len(series[0]["t_s"]) for d in series):
                continue
            runs[p] = np.stack([d["err_deg"] for d in series])
            if t is None:
                t, eclipse = series[0]["t_s"], series[0]["eclipse"]
                active = np.any([d["active"] for d in series], axis=0)
                seeds = [int(s) for s in sel["seed"]]
        if t is None:
            continue
        error_band_figure(t, runs, eclipse=eclipse, active=active, burn_in_s=BURN_IN_S,
                          title=f"{case}: attitude error, {len(seeds)} seed(s) ({min(seeds)}–{max(seeds)})",
                          path=fig_dir / f"error_{case}.png")
    med = np.full((len(cases), len(pipelines)), np.nan)
    for i, c in enumerate(cases):
        for j, p in enumerate(pipelines):
            sel = ok[(ok["case"] == c) & (ok["pipeline"] == p)]
            if not sel.empty:
                med[i, j] = np.median(sel["rms_deg"].astype(float))
    heatmap(med, cases, pipelines, title="Attitude error RMS after the burn-in, median over seeds",
            colorbar="median RMS error (deg)", path=fig_dir / "heatmap_rms.png")


# ---------------------------------------------------------------------------------------------- command line
class StudyUsageError(ValueError):
    """A command-line value is wrong (the message names the option); ends in ``parser.error``."""


def positive_int(text: str) -> int:
    """``argparse`` type: an integer ≥ 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def _finite_float(text: str, strict: bool) -> float:
    word = "> 0" if strict else ">= 0"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number {word}, got {text!r}") from None
    if not (math.isfinite(value) and (value > 0.0 if strict else value >= 0.0)):
        raise argparse.ArgumentTypeError(f"must be a finite number {word}, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """``argparse`` type: a finite number > 0 (``inf``, ``nan``, 0 and negatives refused)."""
    return _finite_float(text, strict=True)


def finite_nonnegative_float(text: str) -> float:
    """``argparse`` type: a finite number ≥ 0."""
    return _finite_float(text, strict=False)


def existing_file(text: str) -> Path:
    """``argparse`` type: a path to a file that exists."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return path


def parse_list(text: str | None, known: Sequence[str], what: str) -> list[str]:
    """A comma-separated selection from ``known`` (all of them when ``text`` is None).

    Raises
    ------
    StudyUsageError
        Naming ``--what`` for an empty list, an unknown name (listing the known ones) or a name given twice.
    """
    known = list(known)
    if text is None:
        return known
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise StudyUsageError(f"--{what}: empty list")
    unknown = [x for x in items if x not in known]
    if unknown:
        raise StudyUsageError(f"--{what}: unknown {what} {unknown} (known: {', '.join(known)})")
    dup = sorted({x for x in items if items.count(x) > 1})
    if dup:
        raise StudyUsageError(f"--{what}: named twice: {', '.join(dup)}")
    return items


def names_help(names: Sequence[str], plugins: bool = True) -> str:
    """Help text listing valid names."""
    return "one or more of: " + ", ".join(names) + (" (and any registered by --plugin or an installed entry point)"
                                                    if plugins else "")


def estimator_names() -> list[str]:
    """The estimator names, cheaply (no estimator module imported): for ``--help``."""
    import estimators

    return estimators.names()


def add_runner_args(ap: argparse.ArgumentParser, jobs: int = 2) -> None:
    """The runner options every Monte-Carlo study shares."""
    ap.add_argument("--jobs", type=positive_int, default=jobs, help=f"local worker processes (default {jobs})")
    ap.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786")
    ap.add_argument("--plugin", action="append", default=None, metavar="MODULE[,MODULE]",
                    help="import these modules (which register estimators, anomalies, detectors …) here and in "
                         "every worker; repeatable")
    ap.add_argument("--reuse-stale", action="store_true",
                    help="keep stored results computed with another configuration or code (default: recompute)")
    ap.add_argument("--keep-failed", action="store_true", help="do not retry stored failed runs")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_size_args(ap: argparse.ArgumentParser, default_seeds: int, default_orbits: float) -> None:
    """``--orbits``, ``--seeds`` and ``--full`` (thesis scale: 30 orbits, 20 seeds)."""
    ap.add_argument("--orbits", type=positive_float, default=None,
                    help=f"run length in orbits (finite, > 0; default {default_orbits:g}; --full: 30)")
    ap.add_argument("--seeds", type=positive_int, default=None,
                    help=f"Monte-Carlo seeds per cell (default {default_seeds}; --full: 20)")
    ap.add_argument("--full", action="store_true", help="thesis scale: 30 orbits, 20 seeds")


def sizes(args: argparse.Namespace, default_seeds: int, default_orbits: float) -> tuple[int, float]:
    """(seeds, orbits) from the options and ``--full``."""
    orbits = args.orbits if args.orbits is not None else (30.0 if args.full else default_orbits)
    seeds = args.seeds if args.seeds is not None else (20 if args.full else default_seeds)
    return seeds, orbits


PRESETS = ("thesis", "dispersed")


def add_scenario_arg(ap: argparse.ArgumentParser, default: str) -> None:
    """``--scenario``: a preset name (``thesis``: the thesis scenario, dispersions off; ``dispersed``: with the
    ``[dispersions]`` of ``scenarios/dispersed.toml``) or a scenario TOML file."""
    ap.add_argument("--scenario", default=default,
                    help=f"preset ({', '.join(PRESETS)}) or a scenario TOML file (default {default}); a "
                         "[dispersions] table makes every seed a different run (docs/dispersions.md)")


def load_scenario(ap: argparse.ArgumentParser, args: argparse.Namespace) -> Scenario:
    """The ``--scenario`` as a validated :class:`~testbed.scenario.Scenario` (usage error naming the field)."""
    import anomalies  # noqa: F401 - installs the validator of [[anomalies]] entries
    from testbed.scenario import Scenario, ScenarioError, load

    if args.scenario == "thesis":
        return Scenario()
    if args.scenario == "dispersed":
        from testbed.dispersions import dispersed

        return dispersed()
    path = Path(args.scenario)
    if not path.is_file():
        ap.error(f"--scenario: not a preset ({', '.join(PRESETS)}) and no such file: {args.scenario}")
    try:
        return load(path)
    except (ScenarioError, ValueError) as exc:
        ap.error(f"--scenario: {path}: {str(exc).splitlines()[0]}")
    raise AssertionError  # pragma: no cover - ap.error exits


def load_plugins(ap: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[str, ...]:
    """Import the ``--plugin`` modules (usage error naming the module if one fails); stores them in
    ``args.plugins``."""
    from testbed.plugins import PluginError, import_plugins, parse_plugins

    try:
        mods = parse_plugins(args.plugin)
        import_plugins(mods)
    except PluginError as exc:
        ap.error(str(exc).splitlines()[0])
    args.plugins = mods
    return mods


def check_out(ap: argparse.ArgumentParser, out: Path) -> None:
    """``--out`` must be a folder or not exist yet."""
    if out.exists() and not out.is_dir():
        ap.error(f"--out: {out} exists and is not a directory")


def runner_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of :func:`testbed.runner.run_study` from the runner options."""
    return {"jobs": args.jobs, "scheduler": args.scheduler, "progress": not args.no_progress,
            "plugins": getattr(args, "plugins", ()), "reuse_stale": args.reuse_stale,
            "keep_failed": args.keep_failed, "code": CODE}


def report_failures(df: pd.DataFrame) -> None:
    """Print the summary of the failed runs (count and names) to stderr, if any failed."""
    from testbed.runner import failure_summary

    text = failure_summary(df)
    if text is not None:
        print(f"FAILED: {text}", file=sys.stderr)


def exit_code(df: pd.DataFrame) -> int:
    """The study's exit status: 1 when any run failed, else 0."""
    return int(bool(len(df)) and bool((df["status"] != "ok").any()))


def warm_up(cells: Sequence[Cell], pipelines: Sequence[PipelineSpec], simulate: Callable[[Cell], Any],
            evaluate: Callable[[Cell, PipelineSpec, Any], Any], steps_after_burn_in: int = 30) -> Callable[[], None]:
    """A warm-up for :func:`testbed.runner.run_study`: simulate a short copy of one cell per case and evaluate every
    pipeline on the first, in this process, so numba's on-disk cache holds every kernel before the workers start.

    The copies last the burn-in plus ``steps_after_burn_in`` steps (the evaluation's statistics need steps after
    it). A warm-up error is ignored here: the real run records it.
    """

    def warm() -> None:
        import warnings

        from testbed.runner import Cell

        seen: dict[str, Cell] = {}
        for c in cells:
            seen.setdefault(c.case, c)
        tels = []
        for c in seen.values():
            sc = c.scenario
            dur = BURN_IN_S + steps_after_burn_in * sc.time.dt_s
            short = Cell(c.case, sc.replace(time=dataclasses.replace(sc.time, n_orbits=None, duration_s=dur)), c.seed)
            try:
                tels.append((short, simulate(short)))
            except Exception:  # recorded by the real run
                continue
        if not tels:
            return
        cell, tel = tels[0]
        # the workers replay telemetry read back from the Parquet cache (read-only, possibly non-contiguous
        # arrays: other numba signatures than freshly simulated arrays), so warm both forms
        from testbed.telemetry import Telemetry

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "warm.parquet"
            tel.to_parquet(path)
            forms = [tel, Telemetry.from_parquet(path)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for p in pipelines:
                for form in forms:
                    try:
                        evaluate(cell, p, form)
                    except Exception:  # recorded by the real run
                        break

    return warm
