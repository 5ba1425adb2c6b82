"""Estimator consistency against the number of seeds: the per-step NEES band test of DESIGN.md at several M.

``python -m studies.nees_vs_seeds [--seeds 16] [--orbits 1] [--from-s 600] [--out out/nees_vs_seeds]``

DESIGN.md's criterion averages the NEES of the ``[δθ, δω]`` error over M seeds at every step and counts the steps
inside the two-sided 95% χ² band of M·6 degrees of freedom. The seeds move only the sensor noise; an error the
onboard model makes the same way in every seed (a truth-only torque, a field-model error) adds a term
``bᵀ P⁻¹ b`` to the seed average that does not shrink with M, while the band narrows as ``1/√M`` around 6.
So a filter with such an error leaves the band more often the more seeds are averaged, and one without it does not.

Two scenarios, each over the same seeds:

* ``thesis``: the preset (aerodynamic torque and IGRF truncation in the truth only), the registered filters.
* ``matched``: aerodynamics off, onboard IGRF of the truth's degree 13 (the gravity gradient stays, with the
  thesis inertia): the filters with their torque-noise PSD set to 0 (the honest value here; the tachometer
  term of their Q stays).

For each M the seeds are split into disjoint groups of M; the table gives the band fraction of each group
(judged after ``--from-s``) and the ANEES of the first group. Written: ``nees_vs_seeds.csv`` (one row per
scenario, estimator, M and group, appended as each estimator finishes) and ``nees_vs_seeds.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import pandas as pd

from testbed.scenario import Scenario

SCENARIOS = ("thesis", "matched")
DEFAULT_ESTIMATORS = ("mekf", "mekf-gm")


def scenario_of(name: str, n_orbits: float) -> Scenario:
    """The ``thesis`` preset or its model-matched variant (module docstring), over ``n_orbits``."""
    if name not in SCENARIOS:
        raise ValueError(f"scenario: must be one of {SCENARIOS}, got {name!r}")
    s = Scenario()
    s = s.replace(time=dataclasses.replace(s.time, n_orbits=float(n_orbits)))
    if name == "matched":
        s = s.replace(disturbances=dataclasses.replace(s.disturbances, aerodynamic=False),
                      environment=dataclasses.replace(s.environment, igrf_onboard_max_degree=13))
    return s


def group_sizes(n_seeds: int) -> list[int]:
    """M = 1, 2, 4, … up to ``n_seeds``."""
    out = [1]
    while out[-1] * 2 <= n_seeds:
        out.append(out[-1] * 2)
    return out


def nees_table(nees: np.ndarray, mask: np.ndarray) -> list[dict]:
    """Band fraction of every disjoint group of M seeds, for each M of :func:`group_sizes`.

    ``nees`` (S, N) per seed and step; ``mask`` (N,) the steps judged. One dict per (M, group).
    """
    from testbed import metrics as M

    rows = []
    n_seeds = nees.shape[0]
    for m in group_sizes(n_seeds):
        for g, j in enumerate(range(0, n_seeds - m + 1, m)):
            b = M.nees_band_fraction(nees[j:j + m], dof=6, mask=mask)
            rows.append({"M": m, "group": g, "in_band": b["fraction"], "below": b["below"], "above": b["above"],
                         "anees": M.anees(nees[j:j + m][:, mask])})
    return rows


def main(argv: list[str] | None = None) -> pd.DataFrame:
    import estimators
    from studies import _common as sc

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=sc.positive_int, default=16)
    p.add_argument("--orbits", type=sc.positive_float, default=1.0)
    p.add_argument("--duration-s", type=sc.positive_float, default=None, help="run length (s); overrides --orbits")
    p.add_argument("--from-s", type=sc.finite_nonnegative_float, default=600.0,
                   help="judge the NEES after this time (s)")
    p.add_argument("--estimators", default=",".join(DEFAULT_ESTIMATORS),
                   help="comma-separated; " + sc.names_help(sc.estimator_names()))
    p.add_argument("--scenarios", default=",".join(SCENARIOS), help=sc.names_help(SCENARIOS, plugins=False))
    p.add_argument("--plugin", action="append", default=None, metavar="MODULE[,MODULE]",
                   help="import these modules (which register estimators) first; repeatable")
    p.add_argument("--out", type=Path, default=Path("out/nees_vs_seeds"))
    a = p.parse_args(argv)
    sc.check_out(p, a.out)
    sc.load_plugins(p, a)
    try:
        names = sc.parse_list(a.estimators, list(estimators.ESTIMATORS), "estimators")
        scenarios = sc.parse_list(a.scenarios, SCENARIOS, "scenarios")
    except sc.StudyUsageError as exc:
        p.error(str(exc))
    from estimators import make, run
    from testbed import metrics as M
    from testbed.environment import precompute
    from testbed.simulator import simulate

    a.out.mkdir(parents=True, exist_ok=True)
    csv = a.out / "nees_vs_seeds.csv"
    csv.unlink(missing_ok=True)
    t0 = time.perf_counter()
    frames = []
    for sc_name in scenarios:
        s = scenario_of(sc_name, a.orbits)
        if a.duration_s is not None:
            s = s.replace(time=dataclasses.replace(s.time, n_orbits=None, duration_s=float(a.duration_s)))
        env = precompute(s)  # the seed moves only the sensor noise here: one environment for all seeds
        tels = [simulate(s.replace(seed=i), env=env) for i in range(a.seeds)]
        t = tels[0]["t_s"] - tels[0]["t_s"][0]
        mask = t >= a.from_s
        if not mask.any():
            p.error(f"--from-s: {a.from_s} s leaves no step of a {t[-1] + tels[0].dt_s:.0f}-s run to judge")
        overrides = {"torque_psd_Nm2s": 0.0} if sc_name == "matched" else {}
        for name in names:
            hs = [run(tel, make(name, **overrides), rng=np.random.default_rng(100 + i))
                  for i, tel in enumerate(tels)]
            nees = np.array([M.nees(tel["q_bo"], tel["omega_bi_b"], h.q_bo, h.omega_bi_b, h.P)
                             for tel, h in zip(tels, hs, strict=True)])
            df = pd.DataFrame(nees_table(nees, mask))
            df.insert(0, "estimator", name + (" (torque PSD 0)" if overrides else ""))
            df.insert(0, "scenario", sc_name)
            df.to_csv(csv, mode="a", header=not csv.exists(), index=False)  # row by row: nothing lost on failure
            frames.append(df)
    out = pd.concat(frames, ignore_index=True)
    md = markdown(out, a)
    (a.out / "nees_vs_seeds.md").write_text(md)
    print(md)
    print(f"wall time {time.perf_counter() - t0:.0f} s; written to {a.out}")
    return out


def markdown(df: pd.DataFrame, a: argparse.Namespace) -> str:
    """One table: rows (scenario, estimator), columns M; cells the band fraction of each group."""
    lines = [f"# NEES band fraction against the number of seeds M ({a.seeds} seeds, judged after {a.from_s:.0f} s)",
             "", "Fraction of steps whose seed-averaged NEES lies in the two-sided 95% χ² band of M·6 dof, for "
             "each disjoint group of M seeds; ANEES of the first group in brackets.", ""]
    ms = sorted(df["M"].unique())
    lines.append("| scenario | estimator | " + " | ".join(f"M = {m}" for m in ms) + " |")
    lines.append("|---|---|" + "---|" * len(ms))
    for (sc, est), g in df.groupby(["scenario", "estimator"], sort=False):
        cells = []
        for m in ms:
            gm = g[g["M"] == m]
            fr = " ".join(f"{x:.2f}" for x in gm["in_band"].head(8))
            cells.append(f"{fr} [{gm['anees'].iloc[0]:.2f}]" if len(gm) else "–")
        lines.append(f"| {sc} | {est} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
