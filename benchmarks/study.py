"""Benchmark the default estimator-versus-anomaly study: throughput, parallel efficiency, time shares, memory.

``python -m benchmarks.study [--orbits X] [--seeds N] [--anomalies a,b] [--estimators a,b]``

Runs the study (defaults: those of ``studies.estimator_vs_anomaly``) from an empty output folder with 1 and
with 2 workers and prints runs per minute, the parallel efficiency ``(T1/T2)/2``, the share of time spent in the
truth simulation, in the replay and in telemetry I/O, and the peak resident memory (with the growth of the
in-process run's memory from its first to its last quarter of runs, which must stay flat).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from studies import estimator_vs_anomaly as study
from testbed.runner import PipelineSpec, run_study
from testbed.telemetry import Telemetry


def _rss_bytes() -> int:
    """Current resident set size of this process (Linux /proc)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * resource.getpagesize()


class _MemoryProbe:
    """Evaluate wrapper: records the process RSS after each run (kept here for the in-process run) and puts the
    worker's peak RSS into the row (so the worker processes report theirs too)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.rss: list[int] = []

    def __call__(self, cell, pipeline, tel):
        row = self.inner(cell, pipeline, tel)
        self.rss.append(_rss_bytes())
        row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return row


def main(argv: list[str] | None = None) -> None:
    import estimators

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbits", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--anomalies", default=None)
    ap.add_argument("--estimators", default=None)
    args = ap.parse_args(argv)
    cases = study.parse_list(args.anomalies, list(study.CASES), "anomalies")
    default_est = [e for e in study.DEFAULT_ESTIMATORS if e in estimators.ESTIMATORS]
    pipes = study.parse_list(args.estimators, list(estimators.ESTIMATORS), "estimators") if args.estimators \
        else default_est
    cells = study.build_cells(cases, args.seeds, args.orbits)
    pipelines = [PipelineSpec(p) for p in pipes]
    n_runs = len(cells) * len(pipelines)
    print(f"study: {len(cases)} cases × {args.seeds} seeds × {len(pipes)} pipelines = {n_runs} runs, "
          f"{args.orbits:g} orbit(s) each")

    # time shares, measured in this process on one cell
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        tel = study.simulate_cell(cells[0])
        t_sim = time.perf_counter() - t0
        path = Path(tmp) / "t.parquet"
        t0 = time.perf_counter()
        tel.to_parquet(path)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        Telemetry.from_parquet(path)
        t_read = time.perf_counter() - t0

    walls = {}
    for jobs in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            ev = _MemoryProbe(study._Evaluate(Path(tmp) / "series"))
            t0 = time.perf_counter()
            df = run_study(cells, pipelines, study.simulate_cell, ev, tmp, jobs=jobs, progress=False)
            walls[jobs] = time.perf_counter() - t0
            peak_rows = float(df["peak_rss_mb"].max())
            if jobs == 1:
                replay_s = float(df["wall_s"].sum()) - n_runs * t_read
                rss = np.asarray(ev.rss, dtype=float)
                q = max(1, len(rss) // 4)
                growth_mb = (np.median(rss[-q:]) - np.median(rss[:q])) / 2**20
                if not (df["status"] == "ok").all():
                    raise RuntimeError(f"failed runs: {df[df['status'] != 'ok'][['pipeline', 'error']]}")
    sim_total = t_sim * len(cells)
    io_total = (t_write + t_read) * len(cells) + t_read * n_runs
    total = sim_total + replay_s + io_total
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{'workers':>8} {'wall s':>8} {'runs/min':>9}")
    for jobs, w in walls.items():
        print(f"{jobs:8d} {w:8.1f} {60 * n_runs / w:9.1f}")
    print(f"parallel efficiency (T1/T2)/2: {walls[1] / walls[2] / 2:.2f}")
    print(f"time shares (1 worker): simulation {100 * sim_total / total:.0f} %, replay {100 * replay_s / total:.0f} %, "
          f"telemetry I/O {100 * io_total / total:.0f} %  (simulate {t_sim:.2f} s, write {t_write:.3f} s, "
          f"read {t_read:.3f} s per cell)")
    print(f"peak RSS: main process {peak_self:.0f} MB, largest worker of the 2-worker run {peak_rows:.0f} MB; "
          f"in-process growth from first to last quarter of runs: {growth_mb:+.1f} MB")



if __name__ == "__main__":
    main()
