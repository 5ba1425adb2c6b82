"""The one replay loop: feed recorded telemetry to an onboard pipeline step by step.

Every pipeline compared in a study sees the same measurements: they come from
:meth:`testbed.telemetry.Telemetry.measurements`, and the controls from the *previous* step's commands
(:meth:`~testbed.telemetry.Telemetry.controls`), exactly as in the closed loop. Helpers such as
``estimators.run`` are thin wrappers over :func:`replay`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from testbed.attitude import quat_mul, rotvec_to_quat
from testbed.interfaces import Controls
from testbed.telemetry import Telemetry

__all__ = ["initial_estimate", "replay"]


def replay(telemetry: Telemetry, step: Callable[[int, Any, Controls], Any], start: int = 0,
           stop: int | None = None) -> tuple[list[Any], np.ndarray]:
    """Call ``step(k, meas_k, ctrl_{k−1})`` for every step and collect its outputs.

    Parameters
    ----------
    telemetry : Telemetry
    step : callable
        ``step(k, Measurements, Controls) -> output`` (e.g. an estimator's or FDIR pipeline's ``step``).
        At the first step the controls are zeros (nothing was commanded before).
    start, stop : int
        Step range (``stop`` exclusive; default the whole run).

    Returns
    -------
    outputs : list
        One output per step.
    cpu_s : ndarray of shape (n,)
        Process CPU time spent in each ``step`` call (s).
    """
    stop = telemetry.n_steps if stop is None else stop
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3)) if start == 0 else telemetry.controls(start - 1)
    outputs: list[Any] = []
    cpu = np.empty(stop - start)
    clock = time.process_time
    for i, k in enumerate(range(start, stop)):
        meas = telemetry.measurements(k)
        t0 = clock()
        outputs.append(step(k, meas, ctrl))
        cpu[i] = clock() - t0
        ctrl = telemetry.controls(k)
    return outputs, cpu


def initial_estimate(telemetry: Telemetry, rng: np.random.Generator, attitude_error_deg: float,
                     rate_error_deg_s: float, k: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The truth at step ``k`` perturbed by a seeded rotation and rate error, with a matching covariance.

    The rotation has a uniformly random axis and exactly ``attitude_error_deg``; the rate error a random
    direction and ``rate_error_deg_s``. ``P0`` (6×6, common convention) is diagonal with per-axis standard
    deviations ``err/√3``, so that the expected squared error magnitude equals the drawn one (floored at
    1e-6 rad and 1e-8 rad/s to stay positive definite).

    Returns
    -------
    q_bo0 : ndarray (4,), omega0 : ndarray (3,), P0 : ndarray (6, 6)
    """
    q_true = telemetry["q_bo"][k]
    w_true = telemetry["omega_bi_b"][k]
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    dtheta = np.radians(attitude_error_deg) * axis
    q0 = quat_mul(rotvec_to_quat(dtheta), q_true)
    wdir = rng.standard_normal(3)
    wdir /= np.linalg.norm(wdir)
    w0 = w_true + np.radians(rate_error_deg_s) * wdir
    s_att = max(np.radians(attitude_error_deg) / np.sqrt(3.0), 1e-6)
    s_rate = max(np.radians(rate_error_deg_s) / np.sqrt(3.0), 1e-8)
    P0 = np.diag([s_att**2] * 3 + [s_rate**2] * 3)
    return q0, w0, P0
