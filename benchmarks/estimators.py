"""Benchmark the registered estimators on one orbit of the thesis scenario.

``python -m benchmarks.estimators [--orbits 1] [--estimators mekf,ekf-thesis] [--memory-orbits 30] [--no-write]``

Simulates the telemetry once, replays it through every estimator of ``estimators.ESTIMATORS`` (after a short
warm-up run that loads or compiles the numba kernels) and prints, per estimator, the CPU time of ``step``
(median and 99th percentile, µs), the simulated seconds per second of ``step`` time, the same for the
whole replay (process CPU time of ``estimators.run``: the replay loop building each step's read-only
``Measurements``/``Controls``, the estimator's ``step`` and the writing of the history into preallocated
arrays; CPU rather than wall time, so that other load on a shared machine does not enter), and the harness
cost per step (whole replay − step). ``--memory-orbits N`` also measures the peak resident memory of a fresh
process that simulates N orbits and replays them through the MEKF (a study worker's life: telemetry + one
history; ``resource.getrusage`` ``ru_maxrss``). The figures go into ``docs/benchmarks.md`` under the heading
``## Estimators`` (other sections are left alone).
Targets (DESIGN.md "Budget", issue 16): MEKF family ≥ 20,000× real time on *step*, the MEKF's whole replay
≥ 40,000×, thesis EKF ≥ 5,000×; a 30-orbit worker ≤ 600 MB.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.docs_section import write_section
from estimators import ESTIMATORS, make, run
from estimators.run import HistoryRecorder
from testbed.replay import ReplayInputs, initial_estimate, replay
from testbed.scenario import Scenario
from testbed.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
HEADING = "## Estimators"
TARGETS = {"ekf": 5_000.0, "mekf": 20_000.0}  # simulated s per s of step time, by name prefix
REPLAY_TARGETS = {"mekf": 40_000.0}  # simulated s per s of the whole estimators.run (issue 16 item 3)
MEMORY_TARGET_MB = 600.0  # peak of a 30-orbit study worker (issue 16 item 3)


def target_of(name: str) -> float:
    return TARGETS["ekf"] if name.startswith("ekf") else TARGETS["mekf"]


def bench(n_orbits: float, names: list[str], repeats: int = 3) -> tuple[list[dict], int, Any]:
    """Per estimator: step and whole-replay CPU figures (the fastest of ``repeats`` replays, to keep other load
    on the machine out of the figure)."""
    s = Scenario()
    tel = simulate(s.replace(time=dataclasses.replace(s.time, n_orbits=n_orbits)))
    rows = []
    sim_s = tel.n_steps * tel.dt_s
    for name in names:
        run(tel, make(name), rng=np.random.default_rng(0), stop=20)  # warm-up: numba cache load / compile
        best = None
        for _ in range(repeats if not name.startswith("fg-batch") else 1):
            t0 = time.process_time()
            h = run(tel, make(name), rng=np.random.default_rng(0))
            cpu_run = time.process_time() - t0
            if best is None or cpu_run < best[0]:
                best = (cpu_run, h.cpu_s)
        cpu_run, cpu = best
        step_s = float(np.sum(cpu))
        rows.append({"name": name, "us_median": 1e6 * float(np.median(cpu)),
                     "us_p99": 1e6 * float(np.percentile(cpu, 99)), "x_step": sim_s / step_s,
                     "x_replay": sim_s / cpu_run, "us_harness": 1e6 * (cpu_run - step_s) / tel.n_steps,
                     "target": target_of(name), "replay_target": REPLAY_TARGETS.get(name)})
    return rows, tel.n_steps, tel


def table(rows: list[dict]) -> str:
    lines = ["| estimator | µs/step median | µs/step p99 | × real time (step) | × real time (whole replay) | "
             "harness µs/step | target (step) | met | target (replay) | met |",
             "|---|---:|---:|---:|---:|---:|---:|:---:|---:|:---:|"]
    for r in rows:
        met = "yes" if r["x_step"] >= r["target"] else "no"
        rt = r["replay_target"]
        rt_s, rmet = ("–", "") if rt is None else (f"{rt:,.0f}", "yes" if r["x_replay"] >= rt else "no")
        lines.append(f"| `{r['name']}` | {r['us_median']:.1f} | {r['us_p99']:.1f} | {r['x_step']:,.0f} | "
                     f"{r['x_replay']:,.0f} | {r['us_harness']:.1f} | {r['target']:,.0f} | {met} | {rt_s} | {rmet} |")
    return "\n".join(lines)


def mekf_breakdown(tel: Any, repeats: int = 5) -> str:
    """Where the MEKF's replay time goes (µs per step, fastest of ``repeats``): the whole ``estimators.run``
    (the block path, ``MEKF.replay_batch``) and its compiled kernel blocks; the per-step path (``replay`` calling
    ``MEKF.step``, what the monitor and FDIR pipelines use) with its pieces (measurements, controls, history
    recorder with the sensors of a mid-run step, the two clock reads, the compiled ``mekf_step`` call alone with
    a mid-run step's arguments); and the monitor's own work per step around ``mekf-huber``."""
    n = tel.n_steps

    def best(f: Any) -> float:
        b = math.inf
        for _ in range(repeats):
            t0 = time.process_time()
            f()
            b = min(b, time.process_time() - t0)
        return 1e6 * b / n

    hs: list[Any] = []
    t_run = best(lambda: hs.append(run(tel, make("mekf"), rng=np.random.default_rng(0))))
    t_blocks = min(1e6 * float(np.sum(h.cpu_s)) / n for h in hs)
    sc = tel.scenario()
    q, w, P = initial_estimate(tel, np.random.default_rng(0), 5.0, 0.01)

    def stepwise() -> None:
        e = make("mekf", inertia_kg_m2=sc.spacecraft.inertia_kg_m2)
        e.reset(0.0, q, w, P)
        rec = HistoryRecorder(n)
        _, cpu = replay(tel, e.step, collect=rec)
        rec.history(np.arange(n), tel["t_s"], cpu)
        steps.append(float(np.sum(cpu)))

    steps: list[float] = []
    t_sw = best(stepwise)
    t_step = 1e6 * min(steps) / n
    inp = ReplayInputs(tel)
    t_meas = best(lambda: [inp.measurements(k) for k in range(n)])
    t_ctrl = best(lambda: [inp.controls(k) for k in range(n)])
    est = make("mekf", inertia_kg_m2=sc.spacecraft.inertia_kg_m2)
    est.reset(0.0, q, w, P)
    kernel = est.kern_.mekf_step  # record one mid-run step's kernel arguments, then time the bare call
    calls: list[tuple] = []

    class _Spy:
        @staticmethod
        def mekf_step(*a: Any) -> Any:
            calls.append(a)
            return kernel(*a)

    est.step(0, inp.measurements(0), inp.initial_controls())
    est.kern_ = _Spy
    outs = [est.step(k, inp.measurements(k), inp.controls(k - 1)) for k in range(1, n)]
    args = calls[len(calls) // 2]
    t_kern = best(lambda: [kernel(*args) for _ in range(n)])
    e_mid = outs[len(outs) // 2]

    def record() -> None:
        r = HistoryRecorder(n)
        for i in range(n):
            r(i, e_mid)
        r.flush()

    t_rec = best(record)
    clock = time.process_time
    t_clk = best(lambda: [(clock(), clock()) for _ in range(n)])
    t_mon = monitor_cost(tel, repeats)
    return (f"MEKF whole replay (`estimators.run`, block path) {t_run:.1f} µs/step ({1e6 / t_run:,.0f}× real time), "
            f"of which the compiled blocks (`mekf_replay`) {t_blocks:.1f} µs and the rest (inputs copied chunk by "
            f"chunk, history) {t_run - t_blocks:.1f} µs. The per-step path (`replay` calling `MEKF.step`, what "
            f"the monitor and the FDIR pipelines use; same estimates): {t_sw:.1f} µs/step ({1e6 / t_sw:,.0f}×): "
            f"`step` {t_step:.1f} µs, of which the compiled `mekf_step` call alone {t_kern:.1f} µs (its compute "
            f"≈ the block path's per step, the rest argument unboxing and boxing of the result arrays) and the "
            f"MEKF's Python around it {t_step - t_kern:.1f} µs; the harness {t_sw - t_step:.1f} µs (building "
            f"`Measurements` {t_meas:.1f}, `Controls` {t_ctrl:.1f}, the history recorder {t_rec:.1f} with "
            f"{len(e_mid.nis)} sensors, two CPU-clock reads {t_clk:.1f}, the loop and call overheads the rest). "
            f"The monitor's own work around `mekf-huber` (the wrapped estimator's steps replayed from a "
            f"recording): {t_mon:.1f} µs/step.")


def monitor_cost(tel: Any, repeats: int = 5) -> float:
    """CPU µs per step of :class:`estimators.monitor.Monitored`'s own work around ``mekf-huber`` (the wrapped
    estimator's outputs recorded once, then served back, so only the detections are timed)."""
    sc = tel.scenario()
    est = make("mekf-huber", inertia_kg_m2=sc.spacecraft.inertia_kg_m2)
    q, w, P = initial_estimate(tel, np.random.default_rng(0), 5.0, 0.01)
    est.reset(0.0, q, w, P)
    inp = ReplayInputs(tel)
    rows = []
    ctrl = inp.initial_controls()
    for k in range(tel.n_steps):
        m = inp.measurements(k)
        rows.append((k, m, ctrl, est.inner_.step(k, m, ctrl)))
        ctrl = inp.controls(k)
    outs = {k: e for k, _, _, e in rows}
    b = math.inf
    for _ in range(repeats):
        est.reset(0.0, q, w, P)
        est.inner_.step = lambda k, m, c: outs[k]
        t0 = time.process_time()
        for k, m, c, _ in rows:
            est.step(k, m, c)
        b = min(b, time.process_time() - t0)
    return 1e6 * b / tel.n_steps


def _rss_now_mb() -> float:
    """Current resident memory (MB) from ``/proc/self/statm`` (NaN where there is none)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return math.nan


def _memory_child(n_orbits: float, trim: bool = False) -> None:
    """Run in a fresh process: simulate ``n_orbits`` and replay them through the MEKF; print the peak RSS.
    ``trim``: return the heap the simulation freed to the OS (glibc ``malloc_trim``) before the replay."""
    import resource

    s = Scenario()
    # current, not peak: a child's ru_maxrss starts at its parent's high-water mark on Linux (fork, then exec)
    rss_import = _rss_now_mb()
    t0 = time.perf_counter()
    tel = simulate(s.replace(time=dataclasses.replace(s.time, n_orbits=n_orbits)))
    t_sim = time.perf_counter() - t0
    rss_sim = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    now_sim = _rss_now_mb()
    if trim:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    now_trim = _rss_now_mb()
    tel_mb = sum(a.nbytes for a in tel.arrays.values()) / 2**20
    t0 = time.process_time()
    h = run(tel, make("mekf"), rng=np.random.default_rng(0))
    cpu = time.process_time() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    hist_mb = sum(v.nbytes for v in (h.q_bo, h.omega_bi_b, h.P, h.cpu_s)) / 2**20 + sum(
        v.nbytes for d in (h.nis, h.weights, h.innovations, h.S, h.rejected) for v in d.values()) / 2**20
    print(f"MEMORY {tel.n_steps} {t_sim:.2f} {rss_sim:.1f} {rss:.1f} {tel.n_steps * tel.dt_s / cpu:.1f} "
          f"{rss_import:.1f} {tel_mb:.1f} {hist_mb:.1f} {now_sim:.1f} {now_trim:.1f}")


def memory(n_orbits: float, trim: bool = False) -> dict:
    """Peak resident memory (MB) of a fresh process simulating ``n_orbits`` and replaying them (MEKF)."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "benchmarks.estimators", "--_memory-child", str(n_orbits)]
    out = subprocess.run([*cmd, *(["--_memory-trim"] if trim else [])], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("MEMORY "))
    _, n, t_sim, rss_sim, rss, x, rss_import, tel_mb, hist_mb, now_sim, now_trim = line.split()
    return {"orbits": n_orbits, "steps": int(n), "sim_wall_s": float(t_sim), "rss_after_sim_mb": float(rss_sim),
            "rss_peak_mb": float(rss), "x_replay": float(x), "rss_import_mb": float(rss_import),
            "telemetry_mb": float(tel_mb), "history_mb": float(hist_mb), "rss_now_sim_mb": float(now_sim),
            "rss_now_trim_mb": float(now_trim)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbits", type=float, default=1.0)
    ap.add_argument("--estimators", default=",".join(ESTIMATORS),
                    help="comma-separated registry names (default: all)")
    ap.add_argument("--memory-orbits", type=float, default=0.0,
                    help="also measure the peak memory of an N-orbit MEKF worker (0: skip)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    ap.add_argument("--_memory-child", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_memory-trim", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._memory_child is not None:
        _memory_child(args._memory_child, args._memory_trim)
        return
    names = [n for n in args.estimators.split(",") if n]
    unknown = [n for n in names if n not in ESTIMATORS]
    if unknown or not names:
        ap.error(f"--estimators: unknown {unknown} (known: {', '.join(ESTIMATORS)})")
    if not (args.orbits > 0 and np.isfinite(args.orbits)):
        ap.error("--orbits: must be a finite number > 0")
    rows, n_steps, tel = bench(args.orbits, names)
    tab = table(rows)
    print(tab)
    breakdown = mekf_breakdown(tel) if "mekf" in names else ""
    if breakdown:
        print(breakdown)
    mem = None
    if args.memory_orbits > 0:
        mem = memory(args.memory_orbits)
        mem_t = memory(args.memory_orbits, trim=True)
        met = "met" if mem["rss_peak_mb"] <= MEMORY_TARGET_MB else "NOT met"
        mem_text = (f"Peak memory of a {mem['orbits']:g}-orbit MEKF worker ({mem['steps']:,} steps; a fresh process "
                    f"that simulates the orbits, {mem['sim_wall_s']:.0f} s wall, and replays them): "
                    f"{mem['rss_peak_mb']:.0f} MB (after the imports {mem['rss_import_mb']:.0f} MB resident, "
                    f"peak of the simulation {mem['rss_after_sim_mb']:.0f} MB; telemetry arrays "
                    f"{mem['telemetry_mb']:.0f} MB, "
                    f"the MEKF history {mem['history_mb']:.0f} MB); its "
                    f"whole replay ran at {mem['x_replay']:,.0f}× real time. Target ≤ {MEMORY_TARGET_MB:.0f} MB: "
                    f"{met}. After the simulation the process holds {mem['rss_now_sim_mb']:.0f} MB, of which "
                    f"heap the simulation freed but glibc keeps: the same child returning it to the OS "
                    f"(`malloc_trim(0)`) before the replay holds {mem_t['rss_now_trim_mb']:.0f} MB then and peaks at "
                    f"{mem_t['rss_peak_mb']:.0f} MB (the replay itself adds "
                    f"{mem_t['rss_peak_mb'] - mem_t['rss_now_trim_mb']:.0f} MB: the history and the MEKF kernels "
                    f"loaded from numba's cache).")
        print(mem_text)
    if not args.no_write:
        host = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                f"Python {platform.python_version()}")
        load = os.getloadavg()[0]
        cmd = " ".join(["python -m benchmarks.estimators", *(sys.argv[1:] if argv is None else argv)])
        text = (f"`{cmd}` — {args.orbits:g} orbit(s) of the thesis scenario "
                f"({n_steps} steps of 1 s), simulated once and replayed through each estimator (fastest of 3 "
                f"replays); {host}, measured {time.strftime('%Y-%m-%d %H:%M')} with a 1-min load average of "
                f"{load:.1f} on 2 cores (other jobs share the machine: CPU times still stretch under load).\n\n"
                "*step*: CPU time of `Estimator.step` alone (median, 99th percentile; the × figure from the "
                "total; for the plain MEKF family, which `estimators.run` replays in compiled blocks "
                "(`MEKF.replay_batch`), each block's kernel time spread over its steps, so the median is the "
                "block's mean); *whole replay*: CPU time of the whole `estimators.run`, which adds the replay "
                "harness (*harness µs/step*: building each step's read-only `Measurements`/`Controls` from arrays "
                "prepared chunk by chunk, the two CPU-clock reads and writing the history into preallocated "
                "arrays). Targets: MEKF family ≥ 20,000×, thesis EKF ≥ 5,000× on *step* (DESIGN.md "
                "\"Budget\"); the MEKF's whole replay ≥ 40,000× (issue 16).\n\n" + tab
                + ("\n\n" + breakdown if breakdown else "") + ("\n\n" + mem_text if mem else ""))
        write_section(HEADING, text, DOC)
        print(f"written to {DOC.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
