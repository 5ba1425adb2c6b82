#!/usr/bin/env python3
"""Reference outputs of the thesis EKF family, for the regression test of its restructuring for speed.

``python tools/thesis_ekf_reference.py [--out tests/data/thesis_ekf_reference.npz] [--steps 150]`` (from the
repository root)

Replays two runs of the thesis preset (``Scenario(seed=0)``, ``--steps`` 1 s steps from the epoch, reference
loop): ``nominal``, and ``mag_bias`` with a 0.1 magnetometer bias (``anomalies.make("bias", target="mag",
magnitude=0.1, onset_s=50)``, ≈ 5.7°), through ``ekf-thesis``, ``ekf-matched`` and ``ekf-author`` with
``estimators.run(..., np.random.default_rng(0))``, and stores per run and configuration
``<run>_<name>_q_bo`` (N, 4), ``_omega`` (N, 3), ``_P`` (N, 6, 6) and per sensor ``_nis_<sensor>`` (N,),
``_innov_<sensor>`` (N, 3), ``_S_<sensor>`` (N, 3, 3) (NaN where the sensor was not used), plus ``meta`` (a
JSON string: git commit, versions, the command). ``tests/test_thesis_ekf_speed.py::
test_outputs_match_the_stored_reference`` compares the current code against it.

Re-run it whenever the filter's *model* changes on purpose: the test guards a restructuring for speed, which
must leave the outputs unchanged; a model change moves them (say by how much in the commit that regenerates the
file).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import anomalies  # noqa: E402
from estimators import make as make_estimator  # noqa: E402
from estimators.run import run  # noqa: E402
from testbed.scenario import Scenario  # noqa: E402
from testbed.simulator import simulate  # noqa: E402

CONFIGS = ("ekf-thesis", "ekf-matched", "ekf-author")
MAG_BIAS = {"target": "mag", "magnitude": 0.1, "onset_s": 50.0}


def telemetries(steps: int) -> dict[str, object]:
    """The two runs: the thesis preset, seed 0, ``steps`` seconds, nominal and with the magnetometer bias."""
    s = Scenario(seed=0)
    s = s.replace(time=dataclasses.replace(s.time, duration_s=float(steps)))
    return {"nominal": simulate(s), "mag_bias": simulate(s, anomalies=[anomalies.make("bias", **MAG_BIAS)])}


def make(steps: int) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for label, tel in telemetries(steps).items():
        for name in CONFIGS:
            h = run(tel, make_estimator(name), np.random.default_rng(0))
            p = f"{label}_{name}"
            out[f"{p}_q_bo"] = h.q_bo
            out[f"{p}_omega"] = h.omega_bi_b
            out[f"{p}_P"] = h.P
            for s in h.nis:
                out[f"{p}_nis_{s}"] = h.nis[s]
                out[f"{p}_innov_{s}"] = h.innovations[s]
                out[f"{p}_S_{s}"] = h.S[s]
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "tests" / "data" / "thesis_ekf_reference.npz")
    p.add_argument("--steps", type=int, default=150)
    a = p.parse_args(argv)
    out = make(a.steps)
    from reference_file import write_reference  # tools/reference_file.py (this script's folder)

    command = "python tools/thesis_ekf_reference.py " + " ".join(argv if argv is not None else sys.argv[1:])
    write_reference(a.out, out, ROOT, command, steps=a.steps, mag_bias=MAG_BIAS)


if __name__ == "__main__":
    main()
