"""Wall time of the environment precompute, per component, for 1 and 30 orbits of the thesis scenario.

``python -m benchmarks.environment [--repeats N] [--no-write]`` prints a table and writes it into
``docs/benchmarks.md`` under the heading "## Environment precompute" (creating the file if needed and
leaving every other section untouched). Target (DESIGN.md): one orbit in < 0.5 s, linear in N.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from benchmarks.docs_section import write_section
from testbed.environment import precompute
from testbed.scenario import thesis

COMPONENTS = ("sgp4", "frames", "sun", "moon", "eclipse", "igrf_truth", "igrf_onboard", "density")
HEADING = "## Environment precompute"
DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"


def measure(n_orbits: float, repeats: int) -> tuple[int, dict[str, float], float]:
    """Median per-component and total wall time (s) of ``precompute`` over ``repeats`` runs."""
    scenario = thesis(n_orbits=n_orbits)
    per: dict[str, list[float]] = {k: [] for k in COMPONENTS}
    totals = []
    n = 0
    for _ in range(repeats):
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        env = precompute(scenario, timings=timings)
        totals.append(time.perf_counter() - t0)
        n = env.n
        for k in COMPONENTS:
            per[k].append(timings.get(k, 0.0))
    return n, {k: statistics.median(v) for k, v in per.items()}, statistics.median(totals)


def table(results: list[tuple[float, int, dict[str, float], float]]) -> str:
    cols = [f"{o:g} orbit{'s' if o != 1 else ''} ({n} steps) [s]" for o, n, _, _ in results]
    head = "| component | " + " | ".join(cols)
    lines = [head + " |", "|---|" + "---:|" * len(results)]
    for k in COMPONENTS:
        lines.append(f"| {k} | " + " | ".join(f"{r[2][k]:.4f}" for r in results) + " |")
    lines.append("| **total** (wall) | " + " | ".join(f"**{r[3]:.3f}**" for r in results) + " |")
    lines.append("| per step [µs] | " + " | ".join(f"{r[3] / r[1] * 1e6:.1f}" for r in results) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="runs of the 1-orbit case (median)")
    parser.add_argument("--no-write", action="store_true", help="print only, do not touch docs/benchmarks.md")
    args = parser.parse_args(argv)
    precompute(thesis(duration_s=60.0))  # warm-up: imports, ppigrf's first read
    results = []
    for n_orbits, repeats in ((1.0, args.repeats), (30.0, 1)):
        n, per, total = measure(n_orbits, repeats)
        results.append((n_orbits, n, per, total))
    tab = table(results)
    ratio = results[1][3] / results[0][3]
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, numpy {np.__version__}"
    )
    body = (
        "`python -m benchmarks.environment` — `testbed.environment.precompute(thesis(n_orbits=...))`, wall "
        f"time per component (median of {args.repeats} runs for 1 orbit, 1 run for 30 orbits) on {machine}.\n\n"
        f"{tab}\n\n"
        f"30 orbits / 1 orbit = {ratio:.1f} (30 if linear in N). Target: one orbit < 0.5 s "
        f"({'met' if results[0][3] < 0.5 else 'NOT met'}). `sgp4` includes the two extra SGP4 calls of the "
        "position derivative used by `Environment.orbit_at`; the IGRF rows are one `ppigrf.igrf_gc` call each "
        "(chunks of 20,000 positions for long runs, to bound memory), and dominate."
    )
    print(tab)
    print(f"\n30/1 ratio {ratio:.1f}; one orbit {results[0][3]:.3f} s (target < 0.5 s)")
    if not args.no_write:
        write_section(HEADING, body, DOC)
        print(f"written to {DOC}")


if __name__ == "__main__":
    main()
