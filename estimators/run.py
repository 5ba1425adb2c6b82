"""Replay telemetry through an estimator: ``estimators.run(telemetry, estimator) -> EstimateHistory``.

A thin wrapper over :func:`testbed.replay.replay` (the one replay loop): it initialises the estimator from
:func:`testbed.replay.initial_estimate` (the truth at the first step plus a seeded error of the scenario's
``initial.estimate_attitude_error_deg`` / ``estimate_rate_error_deg_s``, drawn from the Generator passed in),
calls ``step`` on every step and stacks the outputs into arrays. It computes nothing from the truth beyond
that initial draw: the metrics (:mod:`testbed.metrics`) compare histories with the truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from estimators._base import clone
from testbed.interfaces import Estimate
from testbed.replay import initial_estimate, replay
from testbed.telemetry import Telemetry

__all__ = ["EstimateHistory", "run"]


@dataclass
class EstimateHistory:
    """An estimator's outputs over the steps of one replay (first axis N = number of steps).

    Attributes
    ----------
    k : ndarray (N,) of int
        Step indices.
    t_s : ndarray (N,)
        Time since the scenario epoch (s).
    q_bo : ndarray (N, 4)
        Estimated attitude (scalar last).
    omega_bi_b : ndarray (N, 3)
        Estimated body rate (rad/s).
    P : ndarray (N, 6, 6)
        Covariance of ``[δθ, δω]`` (common convention).
    nis, weights : dict[str, ndarray (N,)]
        Per sensor NIS and robust weight; NaN where the sensor was not used (weights: also for estimators
        without robust weights).
    innovations : dict[str, ndarray (N, 3)]; S : dict[str, ndarray (N, 3, 3)]
        Per sensor innovation and its covariance (NaN where not used).
    rejected : dict[str, ndarray (N,) of bool]
        Measurements flagged valid but rejected as non-finite (bad-input policy of :mod:`estimators._base`).
    cpu_s : ndarray (N,)
        Process CPU time of each ``step`` call (s).
    params : dict
        The estimator's ``get_params()`` (empty if it has none); ``name`` its class name.
    """

    k: np.ndarray
    t_s: np.ndarray
    q_bo: np.ndarray
    omega_bi_b: np.ndarray
    P: np.ndarray
    nis: dict[str, np.ndarray] = field(default_factory=dict)
    weights: dict[str, np.ndarray] = field(default_factory=dict)
    innovations: dict[str, np.ndarray] = field(default_factory=dict)
    S: dict[str, np.ndarray] = field(default_factory=dict)
    rejected: dict[str, np.ndarray] = field(default_factory=dict)
    cpu_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reinit: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    params: dict[str, Any] = field(default_factory=dict)
    name: str = ""

    @property
    def n_steps(self) -> int:
        return int(self.k.shape[0])

    @classmethod
    def from_estimates(cls, ks: np.ndarray, t_s: np.ndarray, estimates: list[Estimate], cpu_s: np.ndarray,
                       params: dict[str, Any] | None = None, name: str = "") -> EstimateHistory:
        """Stack a list of :class:`~testbed.interfaces.Estimate` (one per step)."""
        N = len(estimates)
        q = np.empty((N, 4))
        w = np.empty((N, 3))
        P = np.empty((N, 6, 6))
        sensors: list[str] = []
        seen: set[str] = set()
        rej_names: set[str] = set()
        for e in estimates:
            for nm in e.nis:
                if nm not in seen:
                    seen.add(nm)
                    sensors.append(nm)
            rej_names.update(e.extra.get("rejected", ()))
        nis = {s: np.full(N, np.nan) for s in sensors}
        wts = {s: np.full(N, np.nan) for s in sensors}
        inn = {s: np.full((N, 3), np.nan) for s in sensors}
        S = {s: np.full((N, 3, 3), np.nan) for s in sensors}
        rej = {s: np.zeros(N, dtype=bool) for s in sorted(rej_names)}
        for i, e in enumerate(estimates):
            q[i] = e.q_bo
            w[i] = e.omega_bi_b
            P[i] = e.P
            for nm, v in e.nis.items():
                nis[nm][i] = v
            for nm, v in e.weights.items():
                wts[nm][i] = v
            for nm, v in e.innovations.items():
                inn[nm][i] = v
            for nm, v in e.S.items():
                S[nm][i] = v
            for nm in e.extra.get("rejected", ()):
                rej[nm][i] = True
        # re-initialisations by a monitor (estimators.monitor: extra["monitor"]["reinit"])
        reinit = np.array([bool(e.extra.get("monitor", {}).get("reinit", False)) for e in estimates], dtype=bool)
        return cls(np.asarray(ks), np.asarray(t_s, dtype=float), q, w, P, nis, wts, inn, S, rej,
                   np.asarray(cpu_s, dtype=float), reinit, dict(params or {}), name)

    def to_dataframe(self) -> pd.DataFrame:
        """One row per step: ``k, t_s, q_bo_0..3, omega_bi_b_0..2, P_i_j``, per sensor ``nis_<s>``,
        ``weight_<s>``, ``innov_<s>_0..2``, ``rejected_<s>``, and ``cpu_s``; ``attrs`` holds name and params."""
        cols: dict[str, np.ndarray] = {"k": self.k, "t_s": self.t_s}
        for j in range(4):
            cols[f"q_bo_{j}"] = self.q_bo[:, j]
        for j in range(3):
            cols[f"omega_bi_b_{j}"] = self.omega_bi_b[:, j]
        for i in range(6):
            for j in range(6):
                cols[f"P_{i}_{j}"] = self.P[:, i, j]
        for s in self.nis:
            cols[f"nis_{s}"] = self.nis[s]
            cols[f"weight_{s}"] = self.weights[s]
            for j in range(3):
                cols[f"innov_{s}_{j}"] = self.innovations[s][:, j]
        for s, v in self.rejected.items():
            cols[f"rejected_{s}"] = v
        cols["cpu_s"] = self.cpu_s
        df = pd.DataFrame(cols)
        df.attrs["estimator"] = {"name": self.name, "params": {k: repr(v) for k, v in self.params.items()}}
        return df


def _fill_spacecraft(estimator: Any, telemetry: Telemetry) -> Any:
    """A clone of ``estimator`` whose ``inertia_kg_m2`` (if it has one and it is ``None``) is the telemetry's
    spacecraft inertia (the onboard software knows its own design inertia)."""
    if not hasattr(estimator, "get_params"):
        return estimator
    est = clone(estimator)
    params = est.get_params()
    if "inertia_kg_m2" in params and params["inertia_kg_m2"] is None:
        try:
            J = telemetry.scenario().spacecraft.inertia_kg_m2
        except (KeyError, ValueError):
            return est
        est.set_params(inertia_kg_m2=J)
    return est


def run(telemetry: Telemetry, estimator: Any, rng: np.random.Generator | None = None,
        q0: np.ndarray | None = None, omega0: np.ndarray | None = None, P0: np.ndarray | None = None,
        start: int = 0, stop: int | None = None, attitude_error_deg: float | None = None,
        rate_error_deg_s: float | None = None) -> EstimateHistory:
    """Replay ``telemetry`` through ``estimator`` and return its history.

    Parameters
    ----------
    telemetry : Telemetry
    estimator : Estimator
        Run as a clone (sklearn ``clone``): the object passed in is not modified. An ``inertia_kg_m2`` of
        ``None`` is set to the telemetry's spacecraft inertia.
    rng : numpy.random.Generator or None
        Source of the seeded initial error; ``None``: ``np.random.default_rng(scenario seed)``.
    q0, omega0, P0 : array_like or None
        Initial estimate ``q_bo`` (4,), ``omega_bi_b`` (3,) and 6×6 covariance; each one not given comes from
        :func:`testbed.replay.initial_estimate` (truth at ``start`` + seeded error, matching P0).
    start, stop : int
        Step range (``stop`` exclusive).
    attitude_error_deg, rate_error_deg_s : float or None
        Size of the seeded initial error; default the scenario's ``initial`` fields.

    Returns
    -------
    EstimateHistory
    """
    if rng is None:
        rng = np.random.default_rng(int(telemetry.meta.get("seed", 0)))
    if attitude_error_deg is None or rate_error_deg_s is None:
        init = telemetry.scenario().initial
        attitude_error_deg = init.estimate_attitude_error_deg if attitude_error_deg is None else attitude_error_deg
        rate_error_deg_s = init.estimate_rate_error_deg_s if rate_error_deg_s is None else rate_error_deg_s
    q_i, w_i, P_i = initial_estimate(telemetry, rng, attitude_error_deg, rate_error_deg_s, k=start)
    q0 = q_i if q0 is None else np.asarray(q0, dtype=float)
    omega0 = w_i if omega0 is None else np.asarray(omega0, dtype=float)
    P0 = P_i if P0 is None else np.asarray(P0, dtype=float)
    est = _fill_spacecraft(estimator, telemetry)
    est.reset(float(telemetry["t_s"][start]), q0, omega0, P0)
    outputs, cpu = replay(telemetry, est.step, start=start, stop=stop)
    stop = telemetry.n_steps if stop is None else stop
    ks = np.arange(start, stop)
    params = est.get_params() if hasattr(est, "get_params") else {}
    return EstimateHistory.from_estimates(ks, telemetry["t_s"][start:stop], outputs, cpu, params,
                                          type(est).__name__)
