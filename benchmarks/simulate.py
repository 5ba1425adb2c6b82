"""Benchmark the truth simulation: closed loop (reference onboard), all disturbances on.

``python -m benchmarks.simulate [--orbits 1 30] [--repeats 5] [--basilisk-python /opt/bsk-venv/bin/python]
[--write]``

Prints simulated seconds per wall second for the environment precompute plus :func:`testbed.simulator.simulate`
(the compiled reference loop), with the parts: precompute, the run's set-up (models, noise draws, per-step inputs),
the compiled loop alone, and the readable Python loop (the hook path) for comparison. When a separate Basilisk
environment is given (``--basilisk-python`` or the ``BSK_PYTHON`` variable; Basilisk must not live in the
project's own environment, see DESIGN.md), it also runs Basilisk's rigid body + gravity gradient + three wheels
case of the same length, alternating with the testbed runs of the first length, and prints the ratio of the
medians. ``--write`` replaces the "Truth simulation" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.docs_section import write_section
from testbed import truth_loop
from testbed.environment import precompute
from testbed.scenario import Scenario
from testbed.simulator import _allocate, build_plan, simulate

ROOT = Path(__file__).resolve().parents[1]
HEADING = "## Truth simulation"


def scenario(n_orbits: float) -> Scenario:
    """The thesis preset with every disturbance on (wheel imbalance too), ``n_orbits`` long."""
    s = Scenario()
    return s.replace(time=dataclasses.replace(s.time, n_orbits=n_orbits),
                     disturbances=dataclasses.replace(s.disturbances, wheel_imbalance=True))


def bench(n_orbits: float, python_loop: bool = False) -> dict[str, float]:
    """One timed run: precompute + simulate, then the parts (set-up, compiled loop alone, readable loop)."""
    s = scenario(n_orbits)
    c0 = time.process_time()
    t0 = time.perf_counter()
    env = precompute(s)
    t1 = time.perf_counter()
    tel = simulate(s, env=env)
    t2 = time.perf_counter()
    c2 = time.process_time()
    plan = build_plan(s, env)
    t3 = time.perf_counter()
    _, out = _allocate(plan)
    q, w, h, th = (x.copy() for x in plan.state0)
    truth_loop.run(q, w, h, th, plan.env, plan.sens, plan.ctrl, plan.act, plan.dyn, plan.direction_noise,
                   plan.noise.tacho, out)
    t4 = time.perf_counter()
    n = tel.n_steps
    r = {"orbits": n_orbits, "steps": n, "precompute_s": t1 - t0, "simulate_s": t2 - t1, "setup_s": t3 - t2,
         "loop_s": t4 - t3, "us_per_step": (t4 - t3) / n * 1e6, "sim_s_per_wall_s": n * tel.dt_s / (t2 - t0),
         "sim_s_per_cpu_s": n * tel.dt_s / (c2 - c0), "python_us_per_step": float("nan")}
    if python_loop:
        t5 = time.perf_counter()
        simulate(s, env=env, loop="python")
        r["python_us_per_step"] = (time.perf_counter() - t5) / n * 1e6
    return r


def basilisk(python: str, seconds: float) -> dict[str, float] | None:
    cmd = [python, str(ROOT / "tools" / "basilisk_reference.py"), "--benchmark", "--seconds", str(seconds)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=600).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        print(f"Basilisk benchmark failed: {exc}", file=sys.stderr)
        return None
    return json.loads(out.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbits", type=float, nargs="+", default=[1.0, 30.0])
    ap.add_argument("--repeats", type=int, default=5, help="alternating runs of the first length (medians)")
    ap.add_argument("--basilisk-python", default=os.environ.get("BSK_PYTHON"))
    ap.add_argument("--write", action="store_true", help="write the section of docs/benchmarks.md")
    args = ap.parse_args(argv)
    warm = Scenario().replace(time=dataclasses.replace(Scenario().time, duration_s=10.0))
    simulate(warm)  # JIT warm-up (numba's on-disk cache) and ppigrf's first read
    simulate(warm, loop="python")
    runs: list[dict[str, float]] = []
    bsk: list[dict[str, float]] = []
    for i in range(args.repeats):
        runs.append(bench(args.orbits[0], python_loop=(i == 0)))
        if args.basilisk_python:
            b = basilisk(args.basilisk_python, runs[0]["steps"])
            if b is not None:
                bsk.append(b)
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    med["python_us_per_step"] = runs[0]["python_us_per_step"]
    rows = [med] + [bench(n) for n in args.orbits[1:]]
    head = (f"{'orbits':>7} {'steps':>8} {'precompute s':>13} {'simulate s':>11} {'set-up s':>9} {'loop s':>8} "
            f"{'loop µs/step':>13} {'sim s / wall s':>15} {'sim s / CPU s':>14}")
    print(head)
    for r in rows:
        print(f"{r['orbits']:7.1f} {r['steps']:8d} {r['precompute_s']:13.3f} {r['simulate_s']:11.3f} "
              f"{r['setup_s']:9.3f} {r['loop_s']:8.3f} {r['us_per_step']:13.1f} {r['sim_s_per_wall_s']:15.0f} "
              f"{r['sim_s_per_cpu_s']:14.0f}")
    print(f"readable Python loop (hook path), first run: {med['python_us_per_step']:.1f} µs/step")
    loop_only = med["steps"] * 1.0 / (med["simulate_s"])
    print(f"simulate alone (no precompute): {loop_only:.0f} sim s / wall s")
    ratio = None
    if bsk:
        b_med = statistics.median(b["sim_s_per_wall_s"] for b in bsk)
        ratio = med["sim_s_per_wall_s"] / b_med
        print(f"Basilisk rigid body + gravity gradient + 3 wheels, {bsk[0]['sim_seconds']:.0f} s, median of "
              f"{len(bsk)}: {b_med:.0f} sim s / wall s; testbed full closed loop / Basilisk = {ratio:.2f}")
    else:
        print("(no Basilisk environment given: --basilisk-python or BSK_PYTHON to compare)")
    load = os.getloadavg()[0]
    print(f"1-min load average {load:.1f} on {os.cpu_count()} CPUs")
    if args.write:
        write_section(HEADING, _section(rows, med, bsk, ratio, loop_only, load, args), ROOT / "docs" / "benchmarks.md")


def _section(rows: list[dict[str, float]], med: dict[str, float], bsk: list[dict[str, float]], ratio: float | None,
             loop_only: float, load: float, args: argparse.Namespace) -> str:
    machine = (f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
               f"numpy {np.__version__}")
    lines = [
        f"`python -m benchmarks.simulate --orbits {' '.join(f'{o:g}' for o in args.orbits)} --repeats "
        f"{args.repeats}{' --basilisk-python ' + args.basilisk_python if args.basilisk_python else ''} --write` — "
        "thesis preset, reference closed loop (controller on the true state), **all disturbances on** (gravity "
        "gradient and gyroscopic at every RK4 stage, aerodynamic per surface, wheel imbalance stage-averaged), 1 s "
        "steps with 10 RK4 substeps; simulated seconds per wall second counting the environment precompute and "
        "`simulate` (the compiled reference loop, `testbed/truth_loop.py`). Measured "
        f"{time.strftime('%Y-%m-%d', time.gmtime())} on {machine}, 1-min load average {load:.1f} (other jobs "
        f"share the machine: ratios from alternating runs are the figure to trust). First row: median of "
        f"{args.repeats} runs.",
        "",
        "| orbits | steps | precompute [s] | simulate [s] | of which set-up [s] | loop [s] | loop [µs/step] | "
        "sim s / wall s | sim s / CPU s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['orbits']:g} | {r['steps']:,} | {r['precompute_s']:.3f} | {r['simulate_s']:.3f} | "
                     f"{r['setup_s']:.3f} | {r['loop_s']:.3f} | {r['us_per_step']:.1f} | "
                     f"{r['sim_s_per_wall_s']:,.0f} | {r['sim_s_per_cpu_s']:,.0f} |")
    lines += ["", f"`simulate` alone (no precompute): {loop_only:,.0f} sim s / wall s. The readable Python loop "
              f"(the hook path, same stage functions, used with anomalies or an onboard pipeline): "
              f"{med['python_us_per_step']:.0f} µs/step."]
    if bsk and ratio is not None:
        b_med = statistics.median(b["sim_s_per_wall_s"] for b in bsk)
        lines += ["", f"Basilisk ({bsk[0].get('bsk_version', 'bsk')}, its own venv), rigid body + gravity gradient + "
                  f"3 wheels, 0.1 s RK4 task, {bsk[0]['sim_seconds']:,.0f} s, median of {len(bsk)} runs alternating "
                  f"with the testbed's: {b_med:,.0f} sim s / wall s; **testbed full closed loop / Basilisk = "
                  f"{ratio:.2f}** (target ≥ 5)."]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
