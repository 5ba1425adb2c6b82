"""Benchmark the factor-graph estimator: CPU time per step by lag, solver and loss.

``python -m benchmarks.factor_graph [--steps 1500] [--no-write]``

Replays the same telemetry (the thesis preset from its epoch, ``--steps`` seconds, reference loop) through
:class:`estimators.factor_graph.FactorGraphEstimator` with lags of 10, 20 and 30 s, the incremental (iSAM2)
and the batch (Levenberg–Marquardt) smoother, L2 and Huber factors, plus the other registered configurations at
the default lag and the MEKF for reference. Per configuration: median and 99th percentile of the process CPU
time of ``step`` over the steps after the first 100 (the initial convergence from the 5° error), the real-time
factor ``dt / median``, and the attitude RMS after 100 s. Writes the table into ``docs/benchmarks.md`` under the
heading "## Factor graph" (every other section untouched). Target (DESIGN.md): incremental, lag 20 s, median
below 1 ms per step (≥ 1,000× real time).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
from pathlib import Path

import numpy as np

from benchmarks.docs_section import write_section
from estimators.factor_graph import FACTOR_GRAPH_CONFIGS, FactorGraphEstimator
from estimators.mekf import MEKF
from estimators.run import run
from testbed.metrics import attitude_error_deg
from testbed.scenario import Scenario
from testbed.simulator import simulate

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
HEADING = "## Factor graph"
SKIP = 100  # steps of the initial convergence left out of the statistics
LAGS = (10.0, 20.0, 30.0)


def configurations() -> list[tuple[str, object]]:
    """(label, estimator) of every benchmarked configuration."""
    out: list[tuple[str, object]] = []
    for solver in ("isam2", "batch"):
        for loss in ("none", "huber"):
            for lag in LAGS:
                label = f"{solver} {'L2' if loss == 'none' else loss}, lag {lag:.0f} s"
                out.append((label, FactorGraphEstimator(solver=solver, loss=loss, lag_s=lag)))
    for name in ("fg-cauchy", "fg-gnc"):
        cls, kw = FACTOR_GRAPH_CONFIGS[name]
        out.append((f"{name} (isam2, lag 20 s)", cls(**kw)))
    out.append(("MEKF (reference)", MEKF()))
    return out


def bench(steps: int) -> tuple[list[dict[str, object]], int]:
    s = Scenario()
    tel = simulate(s.replace(time=dataclasses.replace(s.time, duration_s=float(steps))))
    run(tel, FactorGraphEstimator(loss="gnc"), np.random.default_rng(0), stop=30)  # numba / first-call warm-up
    rows = []
    for label, est in configurations():
        h = run(tel, est, np.random.default_rng(1))
        cpu = h.cpu_s[SKIP:]
        err = attitude_error_deg(tel["q_bo"], h.q_bo)[SKIP:]
        med = float(np.median(cpu))
        rows.append({"config": label, "median_us": med * 1e6, "p99_us": float(np.percentile(cpu, 99)) * 1e6,
                     "realtime": tel.dt_s / med, "rms_deg": float(np.sqrt(np.mean(err**2)))})
        print(f"{label:34s} median {med * 1e6:9.1f} µs  p99 {rows[-1]['p99_us']:9.1f} µs  "
              f"×{rows[-1]['realtime']:8.0f} real time  RMS {rows[-1]['rms_deg']:.4f}°", flush=True)
    return rows, tel.n_steps


def table(rows: list[dict[str, object]], n_steps: int) -> str:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        f"`python -m benchmarks.factor_graph --steps {n_steps}` — thesis preset, {n_steps} steps (1 s) from the "
        f"epoch (all in sunlight: the eclipse begins at 2882 s), reference loop; process CPU time of "
        f"each `step` over steps {SKIP}–{n_steps - 1}, one run each, on {platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()} (1-min load average {load:.1f} at the end: "
        "other jobs share the machine, so treat differences below ~20% as noise).",
        "",
        "| configuration | median [µs/step] | p99 [µs/step] | real-time factor | RMS after 100 s [deg] |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['config']} | {r['median_us']:.0f} | {r['p99_us']:.0f} | {r['realtime']:.0f} | "
                     f"{r['rms_deg']:.4f} |")
    inc20 = next(r for r in rows if r["config"] == "isam2 L2, lag 20 s")
    verdict = "met" if inc20["median_us"] < 1000.0 else "NOT met"
    lines += [
        "",
        f"Target: incremental, lag 20 s, median < 1 ms per step — {verdict} ({inc20['median_us']:.0f} µs, "
        f"{inc20['realtime']:.0f}× real time). Where the time goes (incremental, L2, lag 20 s; process time "
        "around each call, measured once): the two iSAM2 updates of a step (adding it, then marginalising) ≈ 35% "
        "— of which the one linearisation of the Python process factor (numba kernel plus the CustomFactor "
        "call) ≈ 8% —, the joint marginal of the newest state ≈ 15%, reading the estimate back ≈ 5%, the "
        "prediction, innovations and Python bookkeeping the rest. Adding a step with the marginalisation "
        "deferred (iSAM2 then puts the newest state in the root clique) cut the update from ~390 to ~100 µs and "
        "the marginal from ~200 to ~60 µs; a relinearisation threshold of 0.01 rad instead of 1e-3 cut the "
        "process-factor linearisations from ~4 to 1 per step. The batch smoother relinearises every factor of "
        "the window (the Python process factors included) at every Levenberg–Marquardt iteration, so its cost "
        "grows with the lag; it is the reference, not the default. GNC adds its step solve and the re-weighting "
        "pass over the window.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500, help="steps (seconds) of telemetry")
    parser.add_argument("--no-write", action="store_true", help="print only, do not touch docs/benchmarks.md")
    args = parser.parse_args(argv)
    rows, n = bench(args.steps)
    body = table(rows, n)
    print()
    print(body)
    if not args.no_write:
        write_section(HEADING, body, DOC)


if __name__ == "__main__":
    main()
