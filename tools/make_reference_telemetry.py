#!/usr/bin/env python3
"""Write the short reference telemetry that ``tests/test_simulation.py`` holds the simulator to.

Run from the repository root (the project's own environment)::

    python tools/make_reference_telemetry.py [--out tests/data/reference_telemetry.npz]

Three runs of 400 steps, seed 0, each stored with its scenario TOML (anomalies as ``[[anomalies]]`` tables,
rebuilt in the test with ``anomalies.from_scenario``):

* ``preset``: the thesis preset from its epoch (sun following, slewing from ``q_bo = [0, 0, 1, 0]``);
* ``eclipse``: the thesis preset from 2,800 s after the epoch with wheel imbalance on: sunlight, the eclipse
  entry at ≈ 2,882 s (nadir mode) and momentum dumping from ≈ 3,082 s — every controller branch;
* ``hooks``: as ``eclipse`` plus three anomalies that use every hook of the simulator: ``panel_dipole``
  (truth side and plant side), ``bias`` on the magnetometer (measurement side, from 100 s) and
  ``wheel_failure`` of the y wheel (plant side, from 250 s).

Each run also stores its environment's magnetic fields (``B_i_T`` truth, ``mag_o_ref_T`` onboard): the test
runs the simulator on exactly these fields, so a later change of how the field is evaluated (the IGRF time grid,
≤ 1 nT) does not move the comparison, which is about the loop.

The file was first written by the simulator *before* the compiled truth loop replaced the per-step Python
loop (commit 1694f09), so the test shows that the change moved nothing beyond round-off. Regenerate it only
when a change of the simulated physics is intended, and say so in the commit.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import anomalies  # noqa: E402
from testbed.environment import precompute  # noqa: E402
from testbed.scenario import AnomalySpec, Scenario, dumps  # noqa: E402
from testbed.simulator import simulate  # noqa: E402

EPOCH_JD = 2457925.146  # thesis preset TLE epoch (SCENARIO.md)
N_STEPS = 400
# the arrays compared: truth state, measurements and flags, commands, actuation and torques
KEYS = ("q_bi", "q_bo", "omega_bi_b", "h_w", "sun_true_b", "nadir_true_b", "mag_true_b_T",
        "meas_sun_fine", "meas_sun_coarse", "meas_nadir", "meas_mag",
        "valid_sun_fine", "valid_sun_coarse", "valid_nadir", "valid_mag", "wheel_h_meas",
        "wheel_torque_cmd", "wheel_torque_applied", "dipole_cmd_b", "dipole_applied_b", "dipole_extra_b",
        "magnetic_torque_b", "aero_torque_b", "mode", "q_c")
HOOKS = (
    {"name": "panel_dipole"},
    {"name": "bias", "target": "mag", "onset_s": 100.0, "magnitude": 0.05, "direction_b": [0.6, -0.8, 0.0]},
    {"name": "wheel_failure", "target": "wheel_y", "onset_s": 250.0},
)


def cases() -> dict[str, Scenario]:
    """The three reference scenarios (see the module docstring)."""
    base = Scenario()
    preset = base.replace(time=dataclasses.replace(base.time, duration_s=float(N_STEPS)))
    eclipse = base.replace(time=dataclasses.replace(base.time, duration_s=float(N_STEPS),
                                                    start_jd=EPOCH_JD + 2800.0 / 86400.0),
                           disturbances=dataclasses.replace(base.disturbances, wheel_imbalance=True))
    hooks = eclipse.replace(anomalies=tuple(AnomalySpec.from_mapping(dict(h)) for h in HOOKS))
    return {"preset": preset, "eclipse": eclipse, "hooks": hooks}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "tests" / "data" / "reference_telemetry.npz"))
    args = ap.parse_args(argv)
    out: dict[str, np.ndarray] = {}
    for name, sc in cases().items():
        env = precompute(sc)
        tel = simulate(sc, anomalies=anomalies.from_scenario(sc), env=env)
        assert tel.n_steps == N_STEPS, tel.n_steps
        out[f"{name}__scenario_toml"] = np.array(dumps(sc))
        out[f"{name}__env_B_i_T"] = np.asarray(env.B_i_T)
        out[f"{name}__env_mag_o_ref_T"] = np.asarray(env.mag_o_ref_T)
        for k in KEYS:
            out[f"{name}__{k}"] = np.asarray(tel[k])
        for lab in tel.meta["labels"]:
            out[f"{name}__label_{lab}"] = np.asarray(tel[f"label_{lab}"])
    np.savez_compressed(args.out, **out)
    print(f"wrote {args.out}: {len(out)} arrays")


if __name__ == "__main__":
    main()
