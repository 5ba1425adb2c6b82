#!/usr/bin/env python3
"""Reference outputs of the factor-graph estimator, for the regression test of its restructuring.

``python tools/fg_reference.py [--out tests/data/fg_reference.npz] [--steps 300]`` (from the repository root)

Replays the thesis preset (``Scenario()``, seed 0, ``--steps`` 1 s steps from the epoch, reference loop)
through ``fg-l2`` and ``fg-huber`` (``estimators.factor_graph.FACTOR_GRAPH_CONFIGS``) with
``estimators.run(..., np.random.default_rng(0))``, and the gyro + star-tracker variant (``loss="huber"``,
``--gyro-steps`` steps) with ``np.random.default_rng(9)``, and stores per configuration ``<name>_q_bo``
(N, 4), ``<name>_omega`` (N, 3), ``<name>_P`` (N, 6, 6), ``<name>_nis_<sensor>`` (N,) and
``<name>_weight_<sensor>`` (N,) (NaN where the sensor was not used), plus ``meta`` (a JSON string: git
commit, versions, the command). ``tests/test_factor_graph.py::test_outputs_match_the_stored_reference``
compares the current code against it.

Re-run it whenever the estimator's *model* changes on purpose (e.g. a new direction factor): the test guards a
restructuring for speed, which must leave the outputs unchanged; a model change moves them (say by how much in
the commit that regenerates the file).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from estimators.factor_graph import FACTOR_GRAPH_CONFIGS, FactorGraphEstimator  # noqa: E402
from estimators.run import run  # noqa: E402
from testbed.scenario import Scenario  # noqa: E402
from testbed.simulator import simulate  # noqa: E402

CONFIGS = ("fg-l2", "fg-huber")


def thesis(steps: float, **sensor_changes: object) -> Scenario:
    """The thesis preset, seed 0, ``steps`` seconds; ``sensor_changes`` replace sensor sections."""
    s = Scenario(seed=0)
    s = s.replace(time=dataclasses.replace(s.time, duration_s=float(steps)))
    if sensor_changes:
        s = s.replace(sensors=dataclasses.replace(s.sensors, **sensor_changes))
    return s


def gyro_star_scenario(steps: float) -> Scenario:
    """The thesis preset with the rate gyro and the star tracker enabled (the gyro-form graph)."""
    s = Scenario()
    return thesis(steps, star_tracker=dataclasses.replace(s.sensors.star_tracker, enabled=True),
                  gyro=dataclasses.replace(s.sensors.gyro, enabled=True))


def record(out: dict[str, np.ndarray], name: str, hist: object) -> None:
    out[f"{name}_q_bo"] = hist.q_bo
    out[f"{name}_omega"] = hist.omega_bi_b
    out[f"{name}_P"] = hist.P
    for s, v in hist.nis.items():
        out[f"{name}_nis_{s}"] = v
        out[f"{name}_weight_{s}"] = hist.weights[s]


def make(steps: int, gyro_steps: int) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    tel = simulate(thesis(steps))
    for name in CONFIGS:
        cls, kw = FACTOR_GRAPH_CONFIGS[name]
        record(out, name, run(tel, cls(**kw), np.random.default_rng(0)))
    tel_g = simulate(gyro_star_scenario(gyro_steps))
    record(out, "gyro-star-huber", run(tel_g, FactorGraphEstimator(loss="huber"), np.random.default_rng(9)))
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "tests" / "data" / "fg_reference.npz")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--gyro-steps", type=int, default=150)
    a = p.parse_args(argv)
    out = make(a.steps, a.gyro_steps)
    from reference_file import write_reference  # tools/reference_file.py (this script's folder)

    command = "python tools/fg_reference.py " + " ".join(argv if argv is not None else sys.argv[1:])
    write_reference(a.out, out, ROOT, command, steps=a.steps, gyro_steps=a.gyro_steps,
                    gtsam=importlib.metadata.version("gtsam"))


if __name__ == "__main__":
    main()
