"""Wall time of the environment precompute, per component, for 1 and 30 orbits of the thesis scenario.

``python -m benchmarks.environment [--repeats N] [--no-write]`` prints a table and writes it into
``docs/benchmarks.md`` under the heading "## Environment precompute" (creating the file if needed and
leaving every other section untouched). Target (DESIGN.md): one orbit in < 0.5 s, linear in N.

It also times the geomagnetic field of one orbit three ways — ``ppigrf.igrf_gc`` at every step (the former
path: two calls, truth degree 13 and onboard degree 10, each re-reading the coefficient file), the
project's synthesis at every step (coefficients cached, both degrees from one Legendre evaluation), and the
node grid with cubic-spline interpolation that ``precompute`` uses — and prints the interpolation's maximum
error against the dense evaluation (issue 16: ≤ 1 nT).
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
from testbed.environment.magnetic import _spherical, efc_dcm, igrf_eic_degrees, igrf_eic_interpolated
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


def _best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def igrf_paths(repeats: int) -> dict[str, float]:
    """Wall time (s, median) of one orbit's truth + onboard field three ways, and the interpolation error (nT)."""
    import ppigrf

    env = precompute(thesis())
    r, g, t, date = env.r_i_m, env.gmst_rad, env.t_s, env.igrf_date
    r_f = np.einsum("nij,nj->ni", efc_dcm(g), r)
    rn, theta, phi = _spherical(r_f)

    def old() -> None:
        for deg in (13, 10):
            ppigrf.igrf_gc(rn * 1e-3, theta, phi, date, max_degree=deg)

    out = {
        "ppigrf_dense_s": _best_of(old, repeats),
        "synthesis_dense_s": _best_of(lambda: igrf_eic_degrees(r, g, date, (None, 10)), repeats),
        "interpolated_s": _best_of(lambda: igrf_eic_interpolated(r, g, t, date, (None, 10)), repeats),
    }
    dense = igrf_eic_degrees(r, g, date, (None, 10))
    info: dict = {}
    interp = igrf_eic_interpolated(r, g, t, date, (None, 10), info=info)
    out["max_error_truth_nT"] = float(np.linalg.norm(dense[0] - interp[0], axis=1).max() * 1e9)
    out["max_error_onboard_nT"] = float(np.linalg.norm(dense[1] - interp[1], axis=1).max() * 1e9)
    out["stride"] = float(info["stride"])
    out["nodes"] = float(info["nodes"])
    return out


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
    load = os.getloadavg()[0]
    precompute(thesis(duration_s=60.0))  # warm-up: imports, the coefficient file's one read
    results = []
    for n_orbits, repeats in ((1.0, args.repeats), (30.0, 1)):
        n, per, total = measure(n_orbits, repeats)
        results.append((n_orbits, n, per, total))
    tab = table(results)
    ratio = results[1][3] / results[0][3]
    ig = igrf_paths(args.repeats)
    igrf_tab = "\n".join([
        "| one orbit, truth (deg 13) + onboard (deg 10) field | wall [s] |",
        "|---|---:|",
        f"| `ppigrf.igrf_gc` at every step, two calls (the former path) | {ig['ppigrf_dense_s']:.4f} |",
        f"| own synthesis at every step (cached coefficients, one Legendre pass) | {ig['synthesis_dense_s']:.4f} |",
        f"| node grid every {ig['stride']:.0f} steps ({ig['nodes']:.0f} nodes + "
        f"midpoint check), cubic spline (`precompute`) | {ig['interpolated_s']:.4f} |",
    ])
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, numpy {np.__version__}"
    )
    body = (
        "`python -m benchmarks.environment` — `testbed.environment.precompute(thesis(n_orbits=...))`, wall "
        f"time per component (median of {args.repeats} runs for 1 orbit, 1 run for 30 orbits) on {machine}; "
        f"1-min load average {load:.1f} at the start (other jobs share the machine: compare rows of one run, "
        "not runs).\n\n"
        f"{tab}\n\n"
        f"30 orbits / 1 orbit = {ratio:.1f} (30 if linear in N). Target: one orbit < 0.5 s "
        f"({'met' if results[0][3] < 0.5 else 'NOT met'}). `sgp4` includes the two extra SGP4 calls of the "
        "position derivative used by `Environment.orbit_at`. `igrf_truth` holds both fields (truth degree 13 and "
        "onboard degree 10 from one Legendre evaluation on the node grid; `igrf_onboard` is then only the rotation "
        "into ORC).\n\n"
        f"{igrf_tab}\n\n"
        f"Interpolation error against the dense evaluation, every step of the orbit: max "
        f"{ig['max_error_truth_nT']:.3f} nT (truth), {ig['max_error_onboard_nT']:.3f} nT (onboard); bound 1 nT "
        f"(issue 16). Speed-up of the field over the former path: "
        f"{ig['ppigrf_dense_s'] / ig['interpolated_s']:.0f}×."
    )
    print(tab)
    print(igrf_tab)
    print(f"interpolation max error: truth {ig['max_error_truth_nT']:.3f} nT, "
          f"onboard {ig['max_error_onboard_nT']:.3f} nT")
    print(f"\n30/1 ratio {ratio:.1f}; one orbit {results[0][3]:.3f} s (target < 0.5 s)")
    if not args.no_write:
        write_section(HEADING, body, DOC)
        print(f"written to {DOC}")


if __name__ == "__main__":
    main()
