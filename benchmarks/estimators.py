"""Benchmark the registered estimators on one orbit of the thesis scenario.

``python -m benchmarks.estimators [--orbits 1] [--estimators mekf,ekf-thesis] [--memory-orbits 30] [--no-write]``
``python -m benchmarks.estimators --memory-only [--memory-orbits 30] [--memory-cold] [--no-write]``

Simulates the telemetry once, replays it through every estimator of ``estimators.ESTIMATORS`` (after a short
warm-up run that loads or compiles the numba kernels) and prints, per estimator, the CPU time of ``step``
(median and 99th percentile, µs), the simulated seconds per second of ``step`` time, the same for the
whole replay (process CPU time of ``estimators.run``: the replay loop building each step's read-only
``Measurements``/``Controls``, the estimator's ``step`` and the writing of the history into preallocated
arrays; CPU rather than wall time, so that other load on a shared machine does not enter), and the harness
cost per step (whole replay − step). ``--memory-orbits N`` also measures the peak resident memory of a fresh
process that simulates N orbits and replays them through the MEKF (a study worker's life: telemetry + one
history), with the peak and resident memory of each stage of the simulation and of the replay (Linux ``VmHWM``,
restarted before each stage through ``/proc/self/clear_refs``; elsewhere only the whole peak, ``ru_maxrss``).
``--memory-only`` measures only that (after loading the kernels into numba's cache) and rewrites only the memory
paragraph; ``--memory-cold`` adds the same worker from an empty numba cache. The figures go into
``docs/benchmarks.md`` under the heading ``## Estimators`` (other sections are left alone).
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


def _status_mb(field: str) -> float:
    """``VmRSS`` (resident now) or ``VmHWM`` (resident high-water mark) of ``/proc/self/status``, MB (NaN where
    there is none)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return math.nan


def _reset_peak() -> bool:
    """Restart the ``VmHWM`` high-water mark at the current resident size (Linux ``/proc/self/clear_refs``), so
    each stage's peak is its own; False where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


#: The stages of :func:`testbed.simulator.simulate` whose peaks the memory child reports (module, function, label).
SIM_STAGES = (("testbed.simulator", "precompute", "environment precompute"),
              ("testbed.simulator", "build_plan", "plan (per-step loop inputs, sensor noise)"),
              ("testbed.simulator", "_allocate", "telemetry arrays allocated"),
              ("testbed.truth_loop", "run", "compiled truth loop"),
              ("testbed.simulator", "_telemetry", "telemetry finished"),
              ("testbed.simulator", "release_freed_heap", "freed heap returned (malloc_trim)"))


def _memory_child(n_orbits: float) -> None:
    """Run in a fresh process: simulate ``n_orbits`` and replay them through the MEKF, as a study worker does
    (telemetry + one history); print the resident memory after the imports, the peak (``VmHWM``) and resident
    memory after each stage of the simulation (:data:`SIM_STAGES`, the functions wrapped to read
    ``/proc/self/status`` around them) and of the replay, as one JSON line."""
    import functools
    import importlib
    import json
    import resource

    s = Scenario()
    stages: list[dict] = []
    rss_import = _status_mb("VmRSS")  # current: a child's high-water mark may start at its parent's
    resettable = _reset_peak()

    def stage(label: str) -> None:
        stages.append({"stage": label, "peak_mb": _status_mb("VmHWM"), "now_mb": _status_mb("VmRSS")})
        _reset_peak()

    def wrapped(f: Any, label: str) -> Any:
        @functools.wraps(f)
        def g(*a: Any, **k: Any) -> Any:
            stage("(between stages)")
            out = f(*a, **k)
            stage(label)
            return out
        return g

    for module, name, label in SIM_STAGES:
        mod = importlib.import_module(module)
        setattr(mod, name, wrapped(getattr(mod, name), label))
    t0 = time.perf_counter()
    tel = simulate(s.replace(time=dataclasses.replace(s.time, n_orbits=n_orbits)))
    t_sim = time.perf_counter() - t0
    stage("simulate returned")
    tel_mb = sum(a.nbytes for a in tel.arrays.values()) / 2**20
    t0 = time.process_time()
    h = run(tel, make("mekf"), rng=np.random.default_rng(0))
    cpu = time.process_time() - t0
    stage("MEKF replay (estimators.run)")
    hist_mb = sum(v.nbytes for v in (h.q_bo, h.omega_bi_b, h.P, h.cpu_s)) / 2**20 + sum(
        v.nbytes for d in (h.nis, h.weights, h.innovations, h.S, h.rejected) for v in d.values()) / 2**20
    peak = max(x["peak_mb"] for x in stages) if resettable else resource.getrusage(
        resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print("MEMORY " + json.dumps({
        "orbits": n_orbits, "steps": tel.n_steps, "sim_wall_s": t_sim, "rss_import_mb": rss_import,
        "rss_peak_mb": peak, "x_replay": tel.n_steps * tel.dt_s / cpu, "telemetry_mb": tel_mb, "history_mb": hist_mb,
        "stages": [x for x in stages if x["stage"] != "(between stages)"] if resettable else []}))


def memory(n_orbits: float, cold: bool = False) -> dict:
    """Peak resident memory (MB) of a fresh process simulating ``n_orbits`` and replaying them (MEKF), with the
    peak and resident memory after each stage (``_memory_child``). ``cold``: from an empty numba cache (a
    temporary ``TESTBED_NUMBA_CACHE``), so the worker compiles its kernels itself."""
    import json
    import subprocess
    import tempfile

    cmd = [sys.executable, "-m", "benchmarks.estimators", "--_memory-child", str(n_orbits)]
    with tempfile.TemporaryDirectory(prefix="numba-cold-") as tmp:
        env = dict(os.environ)
        if cold:
            env.pop("NUMBA_CACHE_DIR", None)
            env["TESTBED_NUMBA_CACHE"] = tmp
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT, env=env).stdout
    return json.loads(next(ln for ln in out.splitlines() if ln.startswith("MEMORY "))[len("MEMORY "):])


MEMORY_PARAGRAPH = "Peak memory of a "  # how the memory paragraph of the section starts


def warm_cache() -> None:
    """Load or compile the truth loop's and the MEKF's kernels into numba's on-disk cache (a short run), so the
    memory child measures a worker whose kernels come from the cache, as a study's workers do (issue 16 item 4)."""
    s = Scenario()
    run(simulate(s.replace(time=dataclasses.replace(s.time, duration_s=60.0))), make("mekf"),
        rng=np.random.default_rng(0))


def memory_text(mem: dict, cmd: str, cold: dict | None = None) -> str:
    """The memory paragraph of ``docs/benchmarks.md`` "Estimators" from :func:`memory`'s figures; ``cmd`` the
    command that measured them, ``cold`` the same worker from an empty numba cache (``--memory-cold``)."""
    met = "met" if mem["rss_peak_mb"] <= MEMORY_TARGET_MB else "NOT met"
    st = {x["stage"]: x for x in mem["stages"]}
    text = (f"{MEMORY_PARAGRAPH}{mem['orbits']:g}-orbit MEKF worker (`{cmd}`, measured "
            f"{time.strftime('%Y-%m-%d %H:%M')} with a 1-min load average of {os.getloadavg()[0]:.1f}; "
            f"{mem['steps']:,} steps; a fresh process that simulates the orbits, {mem['sim_wall_s']:.0f} s wall, "
            f"and replays them, its kernels loaded from numba's cache): **{mem['rss_peak_mb']:.0f} MB** resident "
            f"at its peak. Target ≤ {MEMORY_TARGET_MB:.0f} MB: {met}. After the imports "
            f"{mem['rss_import_mb']:.0f} MB; telemetry arrays {mem['telemetry_mb']:.0f} MB, the MEKF history "
            f"{mem['history_mb']:.0f} MB; its whole replay ran at {mem['x_replay']:,.0f}× real time.")
    if st:
        rows = "; ".join(f"{x['stage']} {x['peak_mb']:.0f} / {x['now_mb']:.0f}" for x in mem["stages"])
        replay = st.get("MEKF replay (estimators.run)")
        after = st.get("simulate returned")
        text += (f" By stage (peak during the stage / resident after it, MB; `VmHWM` restarted before each): {rows}."
                 + (f" The replay adds {replay['peak_mb'] - after['now_mb']:.0f} MB to what the simulation leaves "
                    f"(the history and the MEKF kernels loaded from numba's cache)." if replay and after else ""))
    if cold is not None:
        cst = {x["stage"]: x for x in cold["stages"]}
        loop, rep = cst.get("compiled truth loop"), cst.get("MEKF replay (estimators.run)")
        text += (f" From an empty numba cache (the worker compiles its kernels itself, {cold['sim_wall_s']:.0f} s "
                 f"of simulation wall time): **{cold['rss_peak_mb']:.0f} MB**"
                 + (f" (truth loop {loop['peak_mb']:.0f}, replay {rep['peak_mb']:.0f})" if loop and rep else "")
                 + "; compiling once in the parent before the workers start (issue 16 item 4) keeps workers at the "
                   "warm figure.")
    return text


def write_memory_paragraph(text: str, path: Path = DOC) -> None:
    """Replace the memory paragraph (the one starting :data:`MEMORY_PARAGRAPH`) of the ``## Estimators`` section
    with ``text``, or append it to the section; the rest of the section is left as it is."""
    doc = path.read_text() if path.exists() else ""
    lines = doc.splitlines()
    start = next((i for i, ln in enumerate(lines) if ln.rstrip() == HEADING), None)
    if start is None:
        write_section(HEADING, text, path)
        return
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    paragraphs = "\n".join(lines[start + 1:end]).strip().split("\n\n")
    at = next((i for i, x in enumerate(paragraphs) if x.startswith(MEMORY_PARAGRAPH)), len(paragraphs))
    kept = [x for x in paragraphs if not x.startswith(MEMORY_PARAGRAPH)]
    kept.insert(min(at, len(kept)), text.strip())
    write_section(HEADING, "\n\n".join(x for x in kept if x), path)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbits", type=float, default=1.0)
    ap.add_argument("--estimators", default=",".join(ESTIMATORS),
                    help="comma-separated registry names (default: all)")
    ap.add_argument("--memory-orbits", type=float, default=0.0,
                    help="also measure the peak memory of an N-orbit MEKF worker (0: skip)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    ap.add_argument("--memory-only", action="store_true",
                    help="measure only the memory of an N-orbit worker (--memory-orbits, default 30) and rewrite "
                         "only the memory paragraph of the section")
    ap.add_argument("--memory-cold", action="store_true",
                    help="also measure the memory worker from an empty numba cache (compiling its kernels)")
    ap.add_argument("--_memory-child", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._memory_child is not None:
        _memory_child(args._memory_child)
        return
    cmd = " ".join(["python -m benchmarks.estimators", *(sys.argv[1:] if argv is None else argv)])
    if args.memory_only:
        warm_cache()
        orbits = args.memory_orbits if args.memory_orbits > 0 else 30.0
        mem_text = memory_text(memory(orbits), cmd, memory(orbits, cold=True) if args.memory_cold else None)
        print(mem_text)
        if not args.no_write:
            write_memory_paragraph(mem_text)
            print(f"written to {DOC.relative_to(ROOT)}")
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
        mem_text = memory_text(mem, cmd, memory(args.memory_orbits, cold=True) if args.memory_cold else None)
        print(mem_text)
    if not args.no_write:
        host = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                f"Python {platform.python_version()}")
        load = os.getloadavg()[0]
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
