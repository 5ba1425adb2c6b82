"""Print the torque-recovery table of docs/fdir.md: a panel-dipole run of the preset through the bare MEKF and
through oracle FDIR pipelines (perfect detection and isolation) with the legacy ``mag`` label, the channel label
with ``ignore``, and ``inflate`` at several scales and fallbacks.

    python -m tools.torque_recovery --duration 1500 --seed 0
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


def main(argv: list[str] | None = None) -> None:
    import anomalies
    import estimators
    import fdir
    from estimators.run import run as run_estimator
    from fdir.detectors import PerfectDetector
    from fdir.isolators import PerfectIsolator
    from fdir.recovery import Ignore, Inflate
    from testbed.metrics import attitude_error_deg, nees
    from testbed.scenario import Scenario
    from testbed.simulator import simulate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1500.0, help="run length (s)")
    ap.add_argument("--seed", type=int, default=0, help="scenario seed (also the initial-error draw)")
    ap.add_argument("--burn-in", type=float, default=300.0, help="steps left out of the metrics (s)")
    a = ap.parse_args(argv)
    sc = Scenario(seed=a.seed)
    sc = sc.replace(time=dataclasses.replace(sc.time, n_orbits=None, duration_s=a.duration))
    tel = simulate(sc, anomalies=[anomalies.make("panel_dipole")])
    lab, tgt, _ = fdir.step_labels(tel)
    burn = int(a.burn_in / tel.dt_s)
    print(f"panel_dipole, {a.duration:.0f} s, seed {a.seed}: labelled {lab.mean():.3f} of steps, classes "
          f"{sorted(set(tgt))}")
    print(f"{'pipeline':28s} {'RMS deg':>8s} {'p95 deg':>8s} {'ANEES':>7s} {'mag excl':>9s} {'fallback':>9s}")

    def row(name: str, hist, fd=None) -> None:
        e = attitude_error_deg(tel["q_bo"], hist.q_bo)[burn:]
        n = nees(tel["q_bo"], tel["omega_bi_b"], hist.q_bo, hist.omega_bi_b, hist.P)[burn:]
        ex = int(fd.excluded_mask("mag").sum()) if fd is not None else 0
        fb = int(fd.fallback.sum()) if fd is not None else 0
        print(f"{name:28s} {np.sqrt(np.mean(e**2)):8.4f} {np.percentile(e, 95):8.4f} {np.mean(n):7.2f} {ex:9d} "
              f"{fb:9d}")

    def rng() -> np.random.Generator:
        return np.random.default_rng(a.seed)

    for name in ("mekf", "mekf-adaptive", "mekf-gm"):
        row(name, run_estimator(tel, estimators.make(name), rng()))
    legacy = np.where(lab, "mag", "nominal").astype(object)
    cases = [("legacy label mag + ignore", PerfectIsolator(legacy), Ignore()),
             ("torque + ignore", PerfectIsolator(tgt), Ignore()),
             *[(f"torque + inflate x{s:g}", PerfectIsolator(tgt), Inflate(scale=s)) for s in (4.0, 25.0, 100.0, 400.0)],
             ("torque + inflate adaptive", PerfectIsolator(tgt), Inflate(fallback=estimators.make("mekf-adaptive"))),
             ("torque + inflate gm", PerfectIsolator(tgt), Inflate(fallback=estimators.make("mekf-gm")))]
    for name, iso, pol in cases:
        pipe = fdir.Pipeline(PerfectDetector(lab), iso, pol, estimators.make("mekf"), reference=True)
        hist, fd = fdir.run(tel, pipe, rng())
        row(name, hist, fd)


if __name__ == "__main__":
    main()
