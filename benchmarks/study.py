"""Benchmark the estimator-versus-anomaly study: per-run costs, the ``--full`` projection, memory, efficiency.

``python -m benchmarks.study [--orbits 0.2] [--seeds 1] [--jobs 2] [--anomalies a,b] [--estimators a,b]
[--cores 64] [--dask] [--compare-jobs] [--write-docs]``

Runs the study (cases and estimators: those of ``studies.estimator_vs_anomaly``; the size given here) from an empty
output folder with ``--jobs`` workers, then prints

* the measured CPU per run and per orbit of each estimator (the rows' ``cpu_s``: telemetry read + replay +
  metrics, in the worker) and of the truth simulation (one cell, in this process);
* the projection of the ``--full`` study (30 orbits × 20 seeds × every case of ``CASES`` × the estimators) in
  CPU-hours, scaling
  each measured cost linearly with the number of steps (every per-step loop is O(N)), and its wall time on an
  N-core Dask cluster (``--cores``): CPU-hours / N at the parallel efficiency measured here (and at 1), never
  below the critical path (one cell's simulation, then its costliest run);
* with ``--dask``: the measured study runs on a loopback Dask ``LocalCluster`` of ``--jobs`` single-threaded
  worker processes (the runner's Dask path, as on a cluster) instead of loky;
* the peak resident memory of the worker processes (each row records its process's ``ru_maxrss``) and of this one;
* with ``--compare-jobs``: the same study with 1 worker, runs per minute and the parallel efficiency (T1/T2)/2;
* with ``--cold-warm``: the study's command line run twice from empty output folders, first after deleting numba's
  on-disk cache (``*.nbi``, ``*.nbc`` under the repository: a fresh install), then again (warm), and the ratio
  (issue target ≤ 1.5×).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from studies import _common as sc
from studies import estimator_vs_anomaly as study
from testbed.runner import PipelineSpec, run_study

FULL = {"orbits": 30.0, "seeds": 20, "cases": len(sc.CASES)}


class _MemoryProbe:
    """Evaluate wrapper: puts the worker's peak RSS into each row (so the worker processes report theirs)."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def __call__(self, cell, pipeline, tel):
        row = self.inner(cell, pipeline, tel)
        row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return row


def _run(cells, pipelines, jobs: int, dask: bool = False) -> tuple[float, object]:
    """Wall time and rows of the study on ``jobs`` loky workers, or (``dask``) on a loopback Dask
    ``LocalCluster`` of ``jobs`` single-threaded worker processes (the runner's Dask path)."""
    with tempfile.TemporaryDirectory() as tmp:
        ev = _MemoryProbe(study._Evaluate(Path(tmp) / "series"))
        warm = sc.warm_up(cells, pipelines, sc.simulate_cell, study.evaluate)
        warm()  # compile outside the timed region (the study does the same before its workers start)
        if dask:
            from dask.distributed import Client, LocalCluster

            with LocalCluster(host="127.0.0.1", n_workers=jobs, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster, Client(cluster) as client:
                client.run(lambda: None)  # workers up before the clock starts
                t0 = time.perf_counter()
                df = run_study(cells, pipelines, sc.simulate_cell, ev, tmp, client=client, progress=False,
                               code=sc.CODE)
                wall = time.perf_counter() - t0
        else:
            t0 = time.perf_counter()
            df = run_study(cells, pipelines, sc.simulate_cell, ev, tmp, jobs=jobs, progress=False, code=sc.CODE)
            wall = time.perf_counter() - t0
    if not (df["status"] == "ok").all():
        raise RuntimeError(f"failed runs: {df[df['status'] != 'ok'][['pipeline', 'error']]}")
    return wall, df


def cold_warm(orbits: float, seeds: int, jobs: int, extra: list[str]) -> tuple[float, float]:
    """Wall time of ``python -m studies.estimator_vs_anomaly`` after clearing numba's cache, then warm."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    for pattern in ("*.nbi", "*.nbc"):
        for f in root.rglob(pattern):
            f.unlink()
    walls = []
    for _ in range(2):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "studies.estimator_vs_anomaly", "--orbits", f"{orbits:g}", "--seeds",
                            str(seeds), "--jobs", str(jobs), "--no-progress", "--out", tmp, *extra], cwd=root,
                           check=True, capture_output=True)
            walls.append(time.perf_counter() - t0)
    return walls[0], walls[1]


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbits", type=sc.positive_float, default=0.2)
    ap.add_argument("--seeds", type=sc.positive_int, default=1)
    ap.add_argument("--jobs", type=sc.positive_int, default=2)
    ap.add_argument("--cores", type=sc.positive_int, default=64, help="cores of the projected Dask cluster")
    ap.add_argument("--anomalies", default=None)
    ap.add_argument("--estimators", default=None)
    ap.add_argument("--compare-jobs", action="store_true", help="also run with 1 worker (parallel efficiency)")
    ap.add_argument("--dask", action="store_true",
                    help="measure on a loopback Dask LocalCluster of --jobs worker processes (the runner's Dask path)")
    ap.add_argument("--cold-warm", action="store_true",
                    help="only measure the study's cold (numba cache cleared) and warm wall time")
    ap.add_argument("--write-docs", action="store_true", help="write the section of docs/benchmarks.md")
    args = ap.parse_args(argv)
    import estimators

    try:
        cases = sc.parse_list(args.anomalies, list(sc.CASES), "anomalies")
        default_est = [e for e in study.DEFAULT_ESTIMATORS if e in estimators.ESTIMATORS]
        pipes = sc.parse_list(args.estimators, list(estimators.ESTIMATORS), "estimators") if args.estimators \
            else default_est
    except sc.StudyUsageError as exc:
        ap.error(str(exc))
    if args.cold_warm:
        extra = [*(["--anomalies", args.anomalies] if args.anomalies else []),
                 *(["--estimators", args.estimators] if args.estimators else [])]
        cold, warm = cold_warm(args.orbits, args.seeds, args.jobs, extra)
        print(f"study CLI ({args.orbits:g} orbits, {args.seeds} seeds, {args.jobs} workers): cold {cold:.1f} s "
              f"(numba cache cleared), warm {warm:.1f} s, ratio {cold / warm:.2f} (target <= 1.5)")
        return {"cold_s": cold, "warm_s": warm}
    cells = sc.build_cells(cases, args.seeds, args.orbits)
    pipelines = [PipelineSpec(p, sc.estimator_params(p)) for p in pipes]
    n_runs = len(cells) * len(pipelines)
    from testbed.environment import n_steps

    steps = n_steps(cells[0].scenario)
    print(f"study: {len(cases)} cases × {args.seeds} seeds × {len(pipes)} estimators = {n_runs} runs, "
          f"{args.orbits:g} orbit(s) ({steps} steps) each, {args.jobs} worker(s)")

    # truth simulation, CPU per orbit (one cell per case, in this process, after a warm-up run)
    sim_cpu = []
    sc.simulate_cell(cells[0])
    for c in {c.case: c for c in cells}.values():
        c0 = time.process_time()
        sc.simulate_cell(c)
        sim_cpu.append(time.process_time() - c0)
    sim_cpu_per_orbit = float(np.median(sim_cpu)) / args.orbits

    wall, df = _run(cells, pipelines, args.jobs, dask=args.dask)
    per_orbit = (df.groupby("pipeline")["cpu_s"].median() / args.orbits).reindex(pipes)
    run_cpu = float(df["cpu_s"].sum()) + sim_cpu_per_orbit * args.orbits * len(cells)
    efficiency = run_cpu / (wall * args.jobs)
    full_cells = FULL["cases"] * FULL["seeds"]
    full_cpu_h = (full_cells * FULL["orbits"] * (sim_cpu_per_orbit + float(per_orbit.sum()))) / 3600.0
    # wall time on N cores: the CPU spread over the cores at the measured efficiency, but never below the critical
    # path (one cell's truth simulation, then its most expensive run: the runner simulates every cell first)
    critical_s = FULL["orbits"] * (sim_cpu_per_orbit + float(per_orbit.max()))
    n_tasks = full_cells * (1 + len(pipes))
    wall_n_min = max(full_cpu_h * 3600 / args.cores / max(efficiency, 1e-9), critical_s) / 60
    wall_n1_min = max(full_cpu_h * 3600 / args.cores, critical_s) / 60
    peak_workers = float(df["peak_rss_mb"].max())
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    lines = ["| estimator | CPU per run at this size [s] | CPU per orbit [s] | `--full` CPU-hours |",
             "|---|---:|---:|---:|"]
    for p in pipes:
        lines.append(f"| {p} | {per_orbit[p] * args.orbits:.2f} | {per_orbit[p]:.2f} | "
                     f"{full_cells * FULL['orbits'] * per_orbit[p] / 3600:.2f} |")
    lines.append(f"| (truth simulation, per cell) | {sim_cpu_per_orbit * args.orbits:.2f} | {sim_cpu_per_orbit:.2f} | "
                 f"{full_cells * FULL['orbits'] * sim_cpu_per_orbit / 3600:.2f} |")
    table = "\n".join(lines)
    print(table)
    print(f"measured: {wall:.1f} s wall for {n_runs} runs on {args.jobs} worker(s) "
          f"({60 * n_runs / wall:.1f} runs/min), {run_cpu:.1f} CPU-s; "
          f"parallel efficiency CPU/(wall·workers) = {efficiency:.2f}")
    print(f"--full projection ({FULL['orbits']:g} orbits × {FULL['seeds']} seeds × {FULL['cases']} cases × "
          f"{len(pipes)} estimators): {full_cpu_h:.1f} CPU-hours (target ≤ 10 for the default set); on a "
          f"{args.cores}-core Dask cluster ({n_tasks:,} tasks) {wall_n1_min:.0f} min at efficiency 1, "
          f"{wall_n_min:.0f} min at the {efficiency:.2f} measured here "
          f"({'loopback Dask LocalCluster' if args.dask else 'loky'}); critical path (one cell's simulation + its "
          f"costliest run) {critical_s / 60:.1f} min")
    print(f"peak RSS: workers {peak_workers:.0f} MB (at {steps} steps per run), this process {peak_self:.0f} MB")
    out = {"wall_s": wall, "cpu_s": run_cpu, "full_cpu_h": full_cpu_h, "peak_worker_mb": peak_workers,
           "efficiency": efficiency, "wall_cores_min": wall_n_min, "wall_cores_eff1_min": wall_n1_min,
           "critical_path_s": critical_s}
    t1 = None
    if args.compare_jobs and args.jobs != 1:
        t1, _ = _run(cells, pipelines, 1)
        print(f"1 worker: {t1:.1f} s wall ({60 * n_runs / t1:.1f} runs/min); (T1/T{args.jobs})/{args.jobs} = "
              f"{t1 / wall / args.jobs:.2f}")
        out["wall_1_s"] = t1
    if args.write_docs:
        import os

        from benchmarks.docs_section import write_section

        load = os.getloadavg()[0]
        flags = " --dask" if args.dask else ""
        body = (f"`python -m benchmarks.study --orbits {args.orbits:g} --seeds {args.seeds} --jobs {args.jobs}"
                f"{flags} --write-docs` — the "
                f"estimator-versus-anomaly study ({len(cases)} cases × {args.seeds} seed(s) × {len(pipes)} estimators, "
                f"{steps} steps per run), measured {time.strftime('%Y-%m-%d')} on this 2-core machine, 1-min load "
                f"average {load:.1f} at the end (other jobs running: wall times are upper bounds, CPU times hold).\n\n"
                f"{table}\n\n"
                f"- Measured: {wall:.1f} s wall for {n_runs} runs on {args.jobs} worker(s) "
                f"({'a loopback Dask `LocalCluster`, the runner' + chr(39) + 's Dask path' if args.dask else 'loky'}), "
                f"{run_cpu:.1f} CPU-s; parallel efficiency CPU/(wall·workers) = {efficiency:.2f} (other jobs on "
                f"the machine lower it).\n"
                f"- `--full` projection ({FULL['orbits']:g} orbits × {FULL['seeds']} seeds × {FULL['cases']} cases × "
                f"{len(pipes)} estimators, per-run CPU "
                f"costs measured here and scaled linearly in steps): **{full_cpu_h:.1f} CPU-hours** (issue target "
                f"≤ 10 for the default set). Wall time on a {args.cores}-core Dask cluster ({n_tasks:,} tasks: the "
                f"{full_cells} cell simulations, then the runs): ≈ {wall_n1_min:.0f} min at efficiency 1, "
                f"{wall_n_min:.0f} min at the {efficiency:.2f} measured here; never below the critical path "
                f"(one cell's 30-orbit simulation + its costliest run) of {critical_s / 60:.1f} min.\n"
                f"- Peak resident memory of a worker: {peak_workers:.0f} MB at {steps} steps per run; this process "
                f"{peak_self:.0f} MB.\n"
                + (f"- 1 worker: {t1:.1f} s wall; (T1/T{args.jobs})/{args.jobs} = {t1 / wall / args.jobs:.2f}.\n"
                   if t1 else ""))
        write_section("## Study", body)
    return out


if __name__ == "__main__":
    main()
