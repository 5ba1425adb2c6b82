"""Benchmark the Earth albedo and the coil coupling in the truth simulation.

``python -m benchmarks.albedo [--orbits 1] [--repeats 3] [--write]``

Prints (one JSON line) the per-step cost of the albedo kernel (:func:`testbed.environment.albedo.albedo_irradiance`
over one orbit, four diodes, the default 24 × 36 grid) and the compiled reference loop's wall time over
``--orbits`` orbits of the thesis preset with the albedo and the coil coupling off, with the albedo on, and with
both on (medians of ``--repeats`` alternating runs, the environment precomputed once). ``--write`` replaces the
"Albedo and coil coupling" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import numpy as np

from benchmarks.docs_section import write_section
from testbed.environment import precompute
from testbed.environment.albedo import albedo_irradiance
from testbed.scenario import Scenario
from testbed.simulator import simulate

HEADING = "## Albedo and coil coupling"


def variants(n_orbits: float) -> dict[str, Scenario]:
    """The thesis preset ``n_orbits`` long: effects off, albedo on, albedo and coil coupling on."""
    s = Scenario()
    s = s.replace(time=dataclasses.replace(s.time, n_orbits=n_orbits))
    alb = s.replace(environment=dataclasses.replace(s.environment, albedo=dataclasses.replace(
        s.environment.albedo, enabled=True)))
    mtq = dataclasses.replace(alb.actuators.magnetorquers, field_at_magnetometer=True)
    both = alb.replace(actuators=dataclasses.replace(alb.actuators, magnetorquers=mtq))
    return {"off": s, "albedo": alb, "albedo+coupling": both}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbits", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args(argv)
    sc = variants(args.orbits)
    env = precompute(sc["off"])
    N = env.t_s.shape[0]
    # kernel alone: one orbit of positions, a fixed sun, four diodes turning with the step
    rng = np.random.default_rng(0)
    r = env.r_i_m
    sun = np.tile([1.0, 0.3, 0.1], (N, 1))
    normals = rng.standard_normal((N, 4, 3))
    albedo_irradiance(r[:10], sun[:10], normals[:10])  # compile
    t0 = time.perf_counter()
    albedo_irradiance(r, sun, normals)
    kernel_us = (time.perf_counter() - t0) / N * 1e6
    for s in sc.values():  # compile every path once
        simulate(s.replace(time=dataclasses.replace(s.time, n_orbits=None, duration_s=10.0)))
    times: dict[str, list[float]] = {k: [] for k in sc}
    for _ in range(args.repeats):
        for k, s in sc.items():
            t0 = time.perf_counter()
            simulate(s, env=env)
            times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    res = {"steps": N, "albedo_kernel_us_per_step": kernel_us,
           **{f"simulate_s_{k}": v for k, v in med.items()},
           "albedo_overhead_us_per_step": (med["albedo"] - med["off"]) / N * 1e6,
           "coupling_overhead_us_per_step": (med["albedo+coupling"] - med["albedo"]) / N * 1e6,
           "load_1min": os.getloadavg()[0]}
    print(json.dumps(res))
    if args.write:
        body = (
            f"`python -m benchmarks.albedo --orbits {args.orbits:g} --repeats {args.repeats}` on "
            f"{platform.machine()} ({os.cpu_count()} cores, 1-min load {res['load_1min']:.1f} during the run; "
            "other jobs shared the machine).\n\n"
            "| measurement | value |\n|---|---|\n"
            f"| albedo kernel, 4 diodes, 24 × 36 grid | {kernel_us:.1f} µs per step |\n"
            f"| compiled reference loop, {N} steps, albedo and coupling off | {med['off']:.3f} s |\n"
            f"| … albedo on | {med['albedo']:.3f} s ({res['albedo_overhead_us_per_step']:+.1f} µs per step) |\n"
            f"| … albedo and coil coupling on | {med['albedo+coupling']:.3f} s "
            f"({res['coupling_overhead_us_per_step']:+.1f} µs per step for the coupling) |\n\n"
            "The albedo is evaluated only on the coarse sensor's valid steps (sunlit, sun in view), so its share of "
            "a run depends on the attitude history; the coupling is a 3 × 3 product per step."
        )
        write_section(HEADING, body)


if __name__ == "__main__":
    main()
