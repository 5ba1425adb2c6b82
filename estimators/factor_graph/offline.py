"""Offline use of the factor graph: the filtered history and the smoothed track of one replay.

:func:`estimators.run` keeps only what :class:`~estimators.run.EstimateHistory` stacks, not
``Estimate.extra``; :func:`smoothed_run` replays the same way (same initial error from the same Generator,
:func:`testbed.replay.replay`, the estimator run as a clone with the telemetry's inertia) and also collects
``extra["smoothed"]`` of every step plus the states still in the window at the end, so every step gets its
fixed-lag smoothed estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators._base import clone
from estimators.run import EstimateHistory
from testbed.replay import initial_estimate, replay
from testbed.telemetry import Telemetry

__all__ = ["SmoothedTrack", "smoothed_run"]


@dataclass
class SmoothedTrack:
    """Fixed-lag smoothed estimates of one replay (first axis N = number of steps).

    Attributes
    ----------
    k : ndarray (N,) of int
    q_bo : ndarray (N, 4)
    omega_bi_b : ndarray (N, 3), rad/s
    P : ndarray (N, 6, 6)
        Common ``[δθ, δω]`` covariance where the estimator computed it (``smoothed_covariance=True``, not for
        the states still in the window at the end), else NaN.
    """

    k: np.ndarray
    q_bo: np.ndarray
    omega_bi_b: np.ndarray
    P: np.ndarray


def smoothed_run(telemetry: Telemetry, estimator, rng: np.random.Generator | None = None, start: int = 0,
                 stop: int | None = None) -> tuple[EstimateHistory, SmoothedTrack]:
    """Replay ``telemetry`` through a :class:`~estimators.factor_graph.FactorGraphEstimator`.

    Parameters
    ----------
    telemetry : Telemetry
    estimator : FactorGraphEstimator
        Run as a clone (the object passed in is not modified).
    rng : numpy.random.Generator or None
        Source of the seeded initial error (as :func:`estimators.run`; ``None``: the scenario seed).
    start, stop : int
        Step range (``stop`` exclusive).

    Returns
    -------
    history : EstimateHistory
        The filtered (newest-state) estimates, identical to ``estimators.run`` with the same Generator.
    smoothed : SmoothedTrack
        The smoothed estimate of each step (its last estimate before leaving the window).
    """
    if rng is None:
        rng = np.random.default_rng(int(telemetry.meta.get("seed", 0)))
    init = telemetry.scenario().initial
    q0, w0, P0 = initial_estimate(telemetry, rng, init.estimate_attitude_error_deg, init.estimate_rate_error_deg_s,
                                  k=start)
    est = clone(estimator)
    if est.get_params().get("inertia_kg_m2") is None:
        est.set_params(inertia_kg_m2=telemetry.scenario().spacecraft.inertia_kg_m2)
    est.reset(float(telemetry["t_s"][start]), q0, w0, P0)
    outputs, cpu = replay(telemetry, est.step, start=start, stop=stop)
    stop = telemetry.n_steps if stop is None else stop
    ks = np.arange(start, stop)
    hist = EstimateHistory.from_estimates(ks, telemetry["t_s"][start:stop], outputs, cpu, est.get_params(),
                                          type(est).__name__)
    n = stop - start
    q = np.full((n, 4), np.nan)
    w = np.full((n, 3), np.nan)
    P = np.full((n, 6, 6), np.nan)
    for e in outputs:
        for kk, qq, ww, PP in e.extra.get("smoothed_all", [e.extra["smoothed"]] if "smoothed" in e.extra else []):
            q[kk - start] = qq
            w[kk - start] = ww
            if PP is not None:
                P[kk - start] = PP
    for kk, qq, ww in est.window_estimates():
        q[kk - start] = qq
        w[kk - start] = ww
    return hist, SmoothedTrack(ks, q, w, P)
