"""Benchmark the registered estimators on one orbit of the thesis scenario.

``python -m benchmarks.estimators [--orbits 1] [--no-write]``

Simulates the telemetry once, replays it through every estimator of ``estimators.ESTIMATORS`` (after a short
warm-up run that loads or compiles the numba kernels) and prints, per estimator, the CPU time of ``step``
(median and 99th percentile, µs), the simulated seconds per second of ``step`` time, and the same for the
whole replay (process CPU time of ``estimators.run``, which adds the replay loop building each step's
``Measurements`` and the stacking of the history; CPU rather than wall time, so that other load on a shared
machine does not enter). The figures go
into ``docs/benchmarks.md`` under the heading ``## Estimators`` (other sections are left alone).
Targets (DESIGN.md "Budget"): MEKF family ≥ 20,000× real time, thesis EKF ≥ 5,000×.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

import numpy as np

from benchmarks.docs_section import write_section
from estimators import ESTIMATORS, make, run
from testbed.scenario import Scenario
from testbed.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
HEADING = "## Estimators"
TARGETS = {"ekf": 5_000.0, "mekf": 20_000.0}  # simulated s per s of step time, by name prefix


def target_of(name: str) -> float:
    return TARGETS["ekf"] if name.startswith("ekf") else TARGETS["mekf"]


def bench(n_orbits: float) -> tuple[list[dict], int]:
    s = Scenario()
    tel = simulate(s.replace(time=dataclasses.replace(s.time, n_orbits=n_orbits)))
    rows = []
    for name in ESTIMATORS:
        run(tel, make(name), rng=np.random.default_rng(0), stop=20)  # warm-up: numba cache load / compile
        t0 = time.process_time()
        h = run(tel, make(name), rng=np.random.default_rng(0))
        cpu_run = time.process_time() - t0
        cpu = h.cpu_s
        sim_s = tel.n_steps * tel.dt_s
        rows.append({"name": name, "us_median": 1e6 * float(np.median(cpu)),
                     "us_p99": 1e6 * float(np.percentile(cpu, 99)), "x_step": sim_s / float(np.sum(cpu)),
                     "x_replay": sim_s / cpu_run, "target": target_of(name)})
    return rows, tel.n_steps


def table(rows: list[dict]) -> str:
    lines = ["| estimator | µs/step median | µs/step p99 | × real time (step) | × real time (replay) | target | met |",
             "|---|---:|---:|---:|---:|---:|:---:|"]
    for r in rows:
        met = "yes" if r["x_step"] >= r["target"] else "no"
        lines.append(f"| `{r['name']}` | {r['us_median']:.1f} | {r['us_p99']:.1f} | {r['x_step']:,.0f} | "
                     f"{r['x_replay']:,.0f} | {r['target']:,.0f} | {met} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbits", type=float, default=1.0)
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    rows, n_steps = bench(args.orbits)
    tab = table(rows)
    print(tab)
    if not args.no_write:
        host = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                f"Python {platform.python_version()}")
        text = (f"`python -m benchmarks.estimators` — {args.orbits:g} orbit(s) of the thesis scenario "
                f"({n_steps} steps of 1 s), simulated once and replayed through every registered estimator; "
                f"{host}, measured {time.strftime('%Y-%m-%d')}.\n\n"
                "*step*: CPU time of `Estimator.step` alone (median, 99th percentile; the × figure from the "
                "total); *replay*: CPU time of the whole `estimators.run` for the orbit, which adds the replay "
                "loop's building of each step's `Measurements`/`Controls` (≈ 11 µs a step) and the stacking of "
                "the history (≈ 4 µs). CPU times, so other load on a shared machine does not enter. Targets "
                "(DESIGN.md \"Budget\"): MEKF family ≥ 20,000×, thesis EKF ≥ 5,000× real time, judged on "
                "*step*.\n\n" + tab)
        write_section(HEADING, text, DOC)
        print(f"written to {DOC.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
