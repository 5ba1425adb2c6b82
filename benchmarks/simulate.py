"""Benchmark the truth simulation: closed loop (reference onboard), all disturbances on.

``python -m benchmarks.simulate [--orbits 1 30] [--basilisk-python /opt/bsk-venv/bin/python]``

Prints simulated seconds per wall second for the environment precompute plus the per-step loop. When a
separate Basilisk environment is given (``--basilisk-python`` or the ``BSK_PYTHON`` variable; Basilisk must not
live in the project's own environment, see DESIGN.md), it also runs Basilisk's rigid body + gravity gradient
+ three wheels case of the same length in the same run and prints the ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from testbed.environment import precompute
from testbed.scenario import Scenario
from testbed.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]


def bench(n_orbits: float) -> dict[str, float]:
    s = Scenario()
    s = s.replace(time=dataclasses.replace(s.time, n_orbits=n_orbits),
                  disturbances=dataclasses.replace(s.disturbances, wheel_imbalance=True))
    t0 = time.perf_counter()
    env = precompute(s)
    t1 = time.perf_counter()
    tel = simulate(s, env=env)
    t2 = time.perf_counter()
    sim_s = tel.n_steps * tel.dt_s
    return {"orbits": n_orbits, "steps": tel.n_steps, "precompute_s": t1 - t0, "loop_s": t2 - t1,
            "us_per_step": (t2 - t1) / tel.n_steps * 1e6, "sim_s_per_wall_s": sim_s / (t2 - t0)}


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
    ap.add_argument("--basilisk-python", default=os.environ.get("BSK_PYTHON"))
    args = ap.parse_args(argv)
    simulate(Scenario().replace(time=dataclasses.replace(Scenario().time, duration_s=10.0)))  # JIT warm-up
    print(f"{'orbits':>7} {'steps':>8} {'precompute s':>13} {'loop s':>8} {'µs/step':>8} {'sim s / wall s':>15}")
    results = []
    for n in args.orbits:
        r = bench(n)
        results.append(r)
        print(f"{r['orbits']:7.1f} {r['steps']:8d} {r['precompute_s']:13.3f} {r['loop_s']:8.2f} "
              f"{r['us_per_step']:8.1f} {r['sim_s_per_wall_s']:15.0f}")
    if args.basilisk_python:
        b = basilisk(args.basilisk_python, results[0]["steps"])
        if b is not None:
            ratio = results[0]["sim_s_per_wall_s"] / b["sim_s_per_wall_s"]
            print(f"Basilisk rigid body + gravity gradient + 3 wheels, {b['sim_seconds']:.0f} s: "
                  f"{b['sim_s_per_wall_s']:.0f} sim s / wall s; testbed full closed loop / Basilisk = {ratio:.2f}")
    else:
        print("(no Basilisk environment given: --basilisk-python or BSK_PYTHON to compare)")


if __name__ == "__main__":
    main()
