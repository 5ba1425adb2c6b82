"""Benchmark the factor-graph estimator: CPU time per step by lag, solver, loss and marginalisation scheme.

``python -m benchmarks.factor_graph [--steps 1500] [--no-batch] [--no-write] [--profile] [--only LABEL ...]``

Replays the same telemetry (the thesis preset from its epoch, ``--steps`` seconds, reference loop) through
:class:`estimators.factor_graph.FactorGraphEstimator`: iSAM2 with lags of 10, 20 and 30 s, L2 and Huber
factors, marginalising every step and in groups of 5 steps (``marginalize_every=5``), the batch
(Levenberg–Marquardt) smoother at 20 s (unless ``--no-batch``), keyframed windows of 5 and 10 s
(``keyframe_s``, L2 and Huber), and the other registered configurations at the default lag. The MEKF runs
right before every configuration on the same telemetry, so each figure has its own MEKF reference measured
under the same machine load. Per configuration: median, mean (the throughput figure of a keyframed window, whose
steps differ in cost) and 99th percentile of the process CPU time of ``step`` over the steps after the first
100 (the initial convergence from the 5° error), the real-time factor ``dt / mean``, the ratio of the median to
the MEKF's, the attitude RMS after 100 s and, for the keyframed rows, the RMS of their attitude's difference to
the per-step graph's. A grouped cProfile of ``step`` (iSAM2, L2, lag 20 s) is summarised under the table.
Writes the table into ``docs/benchmarks.md`` under the heading "## Factor graph" (every other section
untouched). Target (issue 16): iSAM2, lag 20 s, L2 and Huber, median ≤ 250 µs per step.

``--profile`` prints a cProfile of the default configuration (iSAM2, L2, lag 20 s) sorted by internal time
instead of the table. ``--only LABEL`` (repeatable) runs only the configurations of these labels (the two
target rows: ``--only "isam2 L2, lag 20 s" --only "isam2 huber, lag 20 s"``) and prints them without writing the
docs (the section needs every row).
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import os
import platform
import pstats
import time
from pathlib import Path

import numpy as np

from benchmarks.docs_section import write_section
from estimators.factor_graph import FACTOR_GRAPH_CONFIGS, FactorGraphEstimator
from estimators.mekf import MEKF
from estimators.run import run
from testbed.metrics import attitude_error_deg
from testbed.scenario import Scenario
from testbed.simulator import simulate
from testbed.telemetry import Telemetry

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
HEADING = "## Factor graph"
SKIP = 100  # steps of the initial convergence left out of the statistics
LAGS = (10.0, 20.0, 30.0)
TARGET_US = 250.0  # issue 16: iSAM2, lag 20 s, L2 and Huber
KEYFRAMES = (5.0, 10.0)  # keyframed windows compared with the per-step graph (keyframe_s)


def configurations(batch: bool = True, only: tuple[str, ...] = ()) -> list[tuple[str, object]]:
    """(label, estimator) of every benchmarked configuration (``only``: just those labels)."""
    out: list[tuple[str, object]] = []
    for loss in ("none", "huber"):
        name = "L2" if loss == "none" else loss
        for lag in LAGS:
            out.append((f"isam2 {name}, lag {lag:.0f} s", FactorGraphEstimator(loss=loss, lag_s=lag)))
        out.append((f"isam2 {name}, lag 20 s, marginalise every 5 steps",
                    FactorGraphEstimator(loss=loss, marginalize_every=5)))
    out.append(("isam2 L2, lag 20 s, iSAM2 marginal every step", FactorGraphEstimator(covariance="isam2")))
    for loss in ("none", "huber"):
        for kf in KEYFRAMES:
            out.append((f"isam2 {'L2' if loss == 'none' else loss}, lag 20 s, keyframe {kf:.0f} s",
                        FactorGraphEstimator(loss=loss, keyframe_s=kf)))
    if batch:
        for loss in ("none", "huber"):
            out.append((f"batch {'L2' if loss == 'none' else loss}, lag 20 s",
                        FactorGraphEstimator(solver="batch", loss=loss)))
    for name in ("fg-cauchy", "fg-gnc"):
        cls, kw = FACTOR_GRAPH_CONFIGS[name]
        out.append((f"{name} (isam2, lag 20 s)", cls(**kw)))
    return [(label, est) for label, est in out if not only or label in only]


def telemetry(steps: int) -> Telemetry:
    s = Scenario()
    return simulate(s.replace(time=dataclasses.replace(s.time, duration_s=float(steps))))


def bench(steps: int, batch: bool = True, only: tuple[str, ...] = ()
          ) -> tuple[list[dict[str, object]], int, tuple[float, float]]:
    tel = telemetry(steps)
    load0 = os.getloadavg()[0]
    for est in (FactorGraphEstimator(loss="gnc"), FactorGraphEstimator(loss="huber", marginalize_every=5), MEKF()):
        run(tel, est, np.random.default_rng(0), stop=30)  # numba / first-call warm-up
    rows = []
    per_step: dict[str, np.ndarray] = {}  # per-step graph's q_bo by loss, for the keyframed rows
    for label, est in configurations(batch, only):
        mekf = float(np.median(run(tel, MEKF(), np.random.default_rng(1)).cpu_s[SKIP:]))
        h = run(tel, est, np.random.default_rng(1))
        cpu = h.cpu_s[SKIP:]
        err = attitude_error_deg(tel["q_bo"], h.q_bo)[SKIP:]
        med = float(np.median(cpu))
        if label in ("isam2 L2, lag 20 s", "isam2 huber, lag 20 s"):
            per_step[label.split(",")[0]] = h.q_bo
        vs = float("nan")
        if "keyframe" in label and label.split(",")[0] in per_step:
            d = attitude_error_deg(per_step[label.split(",")[0]], h.q_bo)[SKIP:]
            vs = float(np.sqrt(np.mean(d**2)))
        rows.append({"config": label, "median_us": med * 1e6, "mean_us": float(np.mean(cpu)) * 1e6,
                     "p99_us": float(np.percentile(cpu, 99)) * 1e6, "realtime": tel.dt_s / float(np.mean(cpu)),
                     "mekf_us": mekf * 1e6, "ratio": med / mekf, "rms_deg": float(np.sqrt(np.mean(err**2))),
                     "vs_step_deg": vs})
        r = rows[-1]
        print(f"{label:50s} median {r['median_us']:7.1f} µs  mean {r['mean_us']:7.1f} µs  p99 {r['p99_us']:7.1f} µs"
              f"  ×{r['realtime']:6.0f} real time  {r['ratio']:5.1f}× MEKF ({r['mekf_us']:.1f} µs)  "
              f"RMS {r['rms_deg']:.4f}°  vs per-step {r['vs_step_deg']:.4f}°", flush=True)
    return rows, tel.n_steps, (load0, os.getloadavg()[0])


def table(rows: list[dict[str, object]], n_steps: int, load: tuple[float, float], profile: str) -> str:
    lines = [
        f"`python -m benchmarks.factor_graph --steps {n_steps}` — thesis preset, {n_steps} steps (1 s) from the "
        f"epoch (all in sunlight: the eclipse begins at 2882 s), reference loop; process CPU time of "
        f"each `step` over steps {SKIP}–{n_steps - 1}, one run each, on {platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}. 1-min load average {load[0]:.1f} at the "
        f"start and {load[1]:.1f} at the end: other jobs share the machine, so absolute times move with the "
        "load; the MEKF runs right before each configuration, and the ratio to it is the figure to compare "
        "between runs.",
        "",
        "| configuration | median [µs/step] | mean [µs/step] | p99 [µs/step] | real-time factor (mean) | "
        "× MEKF (median; MEKF's median) | RMS after 100 s [deg] | RMS vs per-step graph [deg] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        vs = "—" if np.isnan(r["vs_step_deg"]) else f"{r['vs_step_deg']:.4f}"
        lines.append(f"| {r['config']} | {r['median_us']:.0f} | {r['mean_us']:.0f} | {r['p99_us']:.0f} | "
                     f"{r['realtime']:.0f} | {r['ratio']:.1f} ({r['mekf_us']:.0f} µs) | {r['rms_deg']:.4f} | {vs} |")
    l2 = next(r for r in rows if r["config"] == "isam2 L2, lag 20 s")
    hu = next(r for r in rows if r["config"] == "isam2 huber, lag 20 s")
    verdict = "met" if max(l2["median_us"], hu["median_us"]) <= TARGET_US else "NOT met"
    kf = [r for r in rows if "keyframe" in r["config"]]
    kf_l2 = next(r for r in kf if r["config"] == "isam2 L2, lag 20 s, keyframe 10 s")
    kf_met = [r["config"].replace("isam2 ", "").replace(", lag 20 s", "") for r in kf if r["mean_us"] <= TARGET_US]
    kf_text = "; ".join(f"{r['config'].replace('isam2 ', '').replace(', lag 20 s', '')}: mean {r['mean_us']:.0f} µs "
                        f"({r['mean_us'] / r['mekf_us']:.1f}× the MEKF's median), RMS {r['rms_deg']:.4f}°, "
                        f"{r['vs_step_deg']:.4f}° RMS from the per-step graph" for r in kf)
    lines += [
        "",
        f"Target (issue 16): iSAM2, lag 20 s, L2 and Huber, median ≤ {TARGET_US:.0f} µs per step — {verdict} "
        f"for the per-step graph in this run (L2 {l2['median_us']:.0f} µs = {l2['ratio']:.1f}× the MEKF, Huber "
        f"{hu['median_us']:.0f} µs = {hu['ratio']:.1f}×). Each step is one iSAM2 update (the new state's "
        "factors; the states older than the lag are then marginalised with `marginalizeLeaves`), the estimate "
        "is read once per key, and the newest state's 6×6 marginal is carried from step to step through the "
        "linearised factors (equal to iSAM2's to round-off; iSAM2's own `jointMarginalCovariance` only after a "
        "possible relinearisation) — see docs/factor_graph.md. The row \"iSAM2 marginal every step\" is the "
        "same graph asking iSAM2 for the marginal every step.",
        "",
        f"Keyframed window (`keyframe_s`, docs/factor_graph.md \"Keyframed window\"): {kf_text}. Its median is an "
        "in-between step (prediction, innovations, the step's factors built and buffered); a keyframe step costs "
        "one iSAM2 update with the buffered factors. The mean is the throughput figure; the RMS against the "
        "per-step graph is that of the published attitudes over the same steps.",
        "",
        f"Where the time goes: {profile}. `python -m benchmarks.factor_graph --profile` prints the full cProfile. "
        f"Without the profiler: an in-between step of a keyframed run does everything of a step except the iSAM2 "
        f"update, the estimate reads, the marginal and the marginalisation, and costs {kf_l2['median_us']:.0f} µs "
        f"(L2, keyframe 10 s, median), so those cost ≈ {l2['median_us'] - kf_l2['median_us']:.0f} µs of the "
        f"per-step graph's {l2['median_us']:.0f} µs. The process factor's first linearisation is computed with "
        "the prediction in the same compiled call and handed to iSAM2 by the factor's callback; the breakdown of a "
        "step measured with timing marks, and what remains against the target, are in docs/factor_graph.md "
        "(\"Cost of a step\"). "
        f"The keyframed window reaches ≤ {TARGET_US:.0f} µs per step in mean CPU now in {len(kf_met)} of its "
        f"{len(kf)} rows ({', '.join(kf_met) if kf_met else 'none'}).",
    ]
    return "\n".join(lines)


ISAM2_CALLS = ("update", "calculateEstimateRot3", "calculateEstimateVector", "marginalizeLeaves",
               "jointMarginalCovariance", "getDelta", "getNewFactorsIndices")


def _profiled_run(tel: Telemetry, est: FactorGraphEstimator) -> tuple[pstats.Stats, int]:
    """cProfile of ``est.step`` alone (the replay harness left out) over a run of ``tel``, on the process CPU
    clock (cProfile's default wall clock counts the time other jobs hold the CPU)."""
    pr = cProfile.Profile(time.process_time)
    orig = FactorGraphEstimator.step

    def step(self: FactorGraphEstimator, k: int, meas: object, ctrl: object) -> object:
        pr.enable()
        try:
            return orig(self, k, meas, ctrl)
        finally:
            pr.disable()

    FactorGraphEstimator.step = step  # a class attribute: estimators.run steps a clone
    try:
        run(tel, est, np.random.default_rng(1))
    finally:
        FactorGraphEstimator.step = orig
    return pstats.Stats(pr), tel.n_steps


def breakdown(stats: pstats.Stats, n_steps: int) -> dict[str, float]:
    """Internal time (µs per step, under the profiler) by group: iSAM2's own calls, the numba kernels, the
    other GTSAM calls (factor, noise-model and value construction, the Jacobian hand-over of the process
    factor's callback), and the Python of the estimator and its input checks."""
    out = {"iSAM2": 0.0, "numba kernels": 0.0, "other GTSAM calls": 0.0, "Python": 0.0}
    for (fname, _, func), (_, _, tt, _, _) in stats.stats.items():
        if "gtsam" in func:
            name = func.rsplit(".", 1)[-1].rstrip(">").split("'")[0].split(" ")[0]
            group = "iSAM2" if name in ISAM2_CALLS else "other GTSAM calls"
        elif fname.endswith("_kernels.py") or "numba" in fname or "dispatcher" in func:
            group = "numba kernels"
        else:
            group = "Python"
        out[group] += tt / n_steps * 1e6
    return out


def profile_text(steps: int) -> str:
    """The measured profile of the per-step graph (iSAM2, L2, lag 20 s) as a sentence for the docs."""
    tel = telemetry(min(steps, 600))
    run(tel, FactorGraphEstimator(), np.random.default_rng(0), stop=30)
    b = breakdown(*_profiled_run(tel, FactorGraphEstimator()))
    total = sum(b.values())
    parts = ", ".join(f"{k} {v:.0f} µs ({100.0 * v / total:.0f} %)" for k, v in b.items())
    return (f"cProfile of `step` (iSAM2, L2, lag 20 s, {tel.n_steps} steps; internal time per step under the "
            f"profiler's process-time clock, which inflates the Python share by its per-call overhead): {parts}, "
            f"total {total:.0f} µs")


def profile(steps: int) -> None:
    tel = telemetry(steps)
    run(tel, FactorGraphEstimator(), np.random.default_rng(0), stop=30)
    stats, n = _profiled_run(tel, FactorGraphEstimator())
    print("iSAM2 L2 lag 20 s, cProfile of step by internal time (without the profiler's overhead: see the "
          "table); groups (µs/step):", {k: round(v, 1) for k, v in breakdown(stats, n).items()})
    stats.sort_stats("tottime").print_stats(30)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500, help="steps (seconds) of telemetry")
    parser.add_argument("--no-batch", action="store_true", help="leave out the (slow) batch smoother")
    parser.add_argument("--no-write", action="store_true", help="print only, do not touch docs/benchmarks.md")
    parser.add_argument("--profile", action="store_true", help="cProfile of the default configuration only")
    parser.add_argument("--only", action="append", default=[], metavar="LABEL",
                        help="run only this configuration (repeatable; prints, does not write the docs)")
    args = parser.parse_args(argv)
    if args.profile:
        profile(args.steps)
        return
    only = tuple(args.only)
    unknown = set(only) - {label for label, _ in configurations()}
    if unknown:
        parser.error(f"--only: no configuration labelled {sorted(unknown)}")
    rows, n, load = bench(args.steps, batch=not args.no_batch, only=only)
    if only:
        return
    body = table(rows, n, load, profile_text(args.steps))
    print()
    print(body)
    if not args.no_write:
        write_section(HEADING, body, DOC)


if __name__ == "__main__":
    main()
