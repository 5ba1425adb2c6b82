"""Replay telemetry through an estimator: ``estimators.run(telemetry, estimator) -> EstimateHistory``.

A thin wrapper over :func:`testbed.replay.replay` (the one replay loop): it initialises the estimator from
:func:`testbed.replay.initial_estimate` (the truth at the first step plus a seeded error of the scenario's
``initial.estimate_attitude_error_deg`` / ``estimate_rate_error_deg_s``, drawn from the Generator passed in),
calls ``step`` on every step and writes the outputs into preallocated arrays (:class:`HistoryRecorder`). An
estimator that offers ``replay_batch`` (the MEKF: :meth:`estimators.mekf.MEKF.replay_batch`, compiled blocks of
steps with the same outputs as ``step``) replays through it instead. It computes nothing from the truth beyond
that initial draw: the metrics (:mod:`testbed.metrics`) compare histories with the truth.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from estimators._base import clone
from testbed.interfaces import Estimate
from testbed.replay import initial_estimate, replay
from testbed.scenario import Scenario, loads
from testbed.telemetry import Telemetry

__all__ = ["EstimateHistory", "HistoryRecorder", "run", "scenario_of"]

_NAN3 = np.full(3, np.nan)
_NAN33 = np.full((3, 3), np.nan)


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
        Measurements flagged valid but rejected as bad input (non-finite, zero, subnormal or overflowing;
        policy of :mod:`estimators._base`); :attr:`n_rejected` counts them per sensor.
    cpu_s : ndarray (N,)
        Process CPU time of each ``step`` call (s); for a block replay (``replay_batch``) each block's CPU time
        spread evenly over its steps.
    reinit : ndarray (N,) of bool
        Steps at which a monitor re-initialised the estimator (:mod:`estimators.monitor`,
        ``extra["monitor"]["reinit"]``).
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

    @property
    def n_rejected(self) -> dict[str, int]:
        """Per sensor, the number of steps whose valid-flagged measurement was rejected as bad input."""
        return {s: int(np.count_nonzero(v)) for s, v in self.rejected.items()}

    @classmethod
    def from_estimates(cls, ks: np.ndarray, t_s: np.ndarray, estimates: list[Estimate], cpu_s: np.ndarray,
                       params: dict[str, Any] | None = None, name: str = "") -> EstimateHistory:
        """Stack a list of :class:`~testbed.interfaces.Estimate` (one per step)."""
        rec = HistoryRecorder(len(estimates))
        for i, e in enumerate(estimates):
            rec(i, e)
        return rec.history(ks, t_s, cpu_s, params, name)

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


class HistoryRecorder:
    """Writes each step's :class:`~testbed.interfaces.Estimate` into arrays preallocated for ``n`` steps (the
    ``collect`` of :func:`testbed.replay.replay`), so a replay keeps no per-step objects alive beyond a chunk.

    Steps must come in order (``i = 0, 1, 2, …``). References to a chunk of ``chunk`` estimates' arrays
    are kept and stacked into the preallocated arrays in one vectorised copy per chunk (a per-step numpy
    item assignment costs ~0.5 µs, a list append ~0.03 µs); memory stays bounded by the chunk. Per-sensor
    arrays are allocated (NaN-filled; ``rejected`` False) when a sensor first appears, in the order of first
    appearance in ``Estimate.nis``, as :meth:`EstimateHistory.from_estimates` always stacked them; like it,
    the recorder assumes an estimator does not change the arrays of an estimate it has returned.
    """

    CHUNK = 1024

    __slots__ = ("P", "S", "_P", "_i0", "_q", "_rej", "_sens", "_w", "chunk", "inn", "n", "nis", "q", "reinit",
                 "rej", "w", "wts")

    def __init__(self, n: int, chunk: int = CHUNK) -> None:
        self.n = n
        self.chunk = chunk
        self.q = np.empty((n, 4))
        self.w = np.empty((n, 3))
        self.P = np.empty((n, 6, 6))
        self.nis: dict[str, np.ndarray] = {}
        self.wts: dict[str, np.ndarray] = {}
        self.inn: dict[str, np.ndarray] = {}
        self.S: dict[str, np.ndarray] = {}
        self.rej: dict[str, np.ndarray] = {}
        self.reinit = np.zeros(n, dtype=bool)
        self._i0 = 0
        self._q: list[Any] = []
        self._w: list[Any] = []
        self._P: list[Any] = []
        # per sensor, this chunk's [steps, nis, innovations, S, steps with a weight, weights]
        self._sens: dict[str, tuple[list[Any], ...]] = {}
        self._rej: dict[str, list[int]] = {}

    def _sensor(self, nm: str) -> tuple[list[Any], ...]:
        n = self.n
        self.nis[nm] = np.full(n, np.nan)
        self.wts[nm] = np.full(n, np.nan)
        self.inn[nm] = np.full((n, 3), np.nan)
        self.S[nm] = np.full((n, 3, 3), np.nan)
        c: tuple[list[Any], ...] = ([], [], [], [], [], [])
        self._sens[nm] = c
        return c

    def __call__(self, i: int, e: Estimate) -> None:
        self._q.append(e.q_bo)
        self._w.append(e.omega_bi_b)
        self._P.append(e.P)
        sens = self._sens
        inn, S, wts = e.innovations, e.S, e.weights
        for nm, v in e.nis.items():
            c = sens.get(nm)
            if c is None:
                c = self._sensor(nm)
            c[0].append(i)
            c[1].append(v)
            c[2].append(inn.get(nm, _NAN3))
            c[3].append(S.get(nm, _NAN33))
        if wts:
            for nm, v in wts.items():
                c = sens.get(nm)
                if c is None:
                    c = self._sensor(nm)
                c[4].append(i)
                c[5].append(v)
        extra = e.extra
        if extra:
            mon = extra.get("monitor")
            if mon and mon.get("reinit", False):
                self.reinit[i] = True
        rejected = extra.get("rejected") if extra else None
        if rejected:
            rej = self._rej
            for nm in rejected:
                r = rej.get(nm)
                if r is None:
                    r = rej[nm] = []
                    if nm not in self.rej:
                        self.rej[nm] = np.zeros(self.n, dtype=bool)
                r.append(i)
        if len(self._q) >= self.chunk:
            self.flush()

    def block(self, i0: int, q: np.ndarray, omega: np.ndarray, P: np.ndarray, names: tuple[str, ...],
              used: np.ndarray, rejected: np.ndarray, nis: np.ndarray, innov: np.ndarray, S: np.ndarray,
              weights: np.ndarray | None, rejected_other: dict[str, np.ndarray]) -> None:
        """Record steps ``i0 … i0 + m − 1`` at once from arrays (a pipeline that replays in blocks,
        ``MEKF.replay_batch``): the same history as ``m`` calls with the equivalent estimates.

        Parameters
        ----------
        q (m, 4), omega (m, 3), P (m, 6, 6)
            Published attitude, rate and covariance.
        names : tuple of str (r,)
            Sensor name of each row (the order of ``Estimate.nis`` within a step).
        used, rejected : ndarray (m, r) of bool
            Rows used (their NIS, innovation, S, weight recorded) and valid-flagged rows rejected as bad input.
        nis (m, r), innov (m, r, 3), S (m, r, 3, 3), weights (m, r) or None
            Per row (read where ``used``); ``weights`` ``None`` for an estimator without robust weights.
        rejected_other : dict[str, ndarray (m,) of bool]
            Other inputs rejected (e.g. ``"gyro"``), listed after the rows' as ``Estimate.extra["rejected"]``.
        """
        self.flush()
        m = q.shape[0]
        if i0 != self._i0 or i0 + m > self.n:
            raise ValueError(f"i0: block of {m} steps at {i0} does not follow the {self._i0} steps recorded")
        sl = slice(i0, i0 + m)
        self.q[sl] = q
        self.w[sl] = omega
        self.P[sl] = P
        self._i0 = i0 + m
        # sensors first seen in this block, in the order of their first step (ties: row order), as the
        # per-step recording allocates them
        first = [(int(np.argmax(used[:, r])), r) for r, nm in enumerate(names)
                 if nm not in self.nis and used[:, r].any()]
        for _, r in sorted(first):
            self._sensor(names[r])
        for r, nm in enumerate(names):
            u = used[:, r]
            if nm in self.nis and u.any():
                idx = np.flatnonzero(u) + i0
                self.nis[nm][idx] = nis[u, r]
                self.inn[nm][idx] = innov[u, r]
                self.S[nm][idx] = S[u, r]
                if weights is not None:
                    self.wts[nm][idx] = weights[u, r]
            rej = rejected[:, r]
            if rej.any():
                self._rejected(nm)[i0:i0 + m] |= rej
        for nm, rej in rejected_other.items():
            if rej.any():
                self._rejected(nm)[i0:i0 + m] |= rej

    def _rejected(self, nm: str) -> np.ndarray:
        r = self.rej.get(nm)
        if r is None:
            r = self.rej[nm] = np.zeros(self.n, dtype=bool)
        return r

    def flush(self) -> None:
        """Copy the kept chunk into the arrays (called every ``chunk`` steps and by :meth:`history`)."""
        m = len(self._q)
        if m == 0:
            return
        i0 = self._i0
        self.q[i0:i0 + m] = self._q
        self.w[i0:i0 + m] = self._w
        self.P[i0:i0 + m] = self._P
        self._q, self._w, self._P = [], [], []
        self._i0 = i0 + m
        for nm, (ks, nis, inn, S, kw, wv) in self._sens.items():
            if ks:
                self.nis[nm][ks] = nis
                self.inn[nm][ks] = inn
                self.S[nm][ks] = S
                for lst in (ks, nis, inn, S):
                    lst.clear()
            if kw:
                self.wts[nm][kw] = wv
                kw.clear()
                wv.clear()
        for nm, ks in self._rej.items():
            self.rej[nm][ks] = True
        self._rej = {}

    def history(self, ks: np.ndarray, t_s: np.ndarray, cpu_s: np.ndarray, params: dict[str, Any] | None = None,
                name: str = "") -> EstimateHistory:
        """The :class:`EstimateHistory` of the recorded steps (arrays shared, not copied)."""
        self.flush()
        rej = {s: self.rej[s] for s in sorted(self.rej)}
        return EstimateHistory(np.asarray(ks), np.asarray(t_s, dtype=float), self.q, self.w, self.P, self.nis,
                               self.wts, self.inn, self.S, rej, np.asarray(cpu_s, dtype=float), self.reinit,
                               dict(params or {}), name)


@functools.lru_cache(maxsize=16)
def _parse_scenario(toml_text: str) -> Scenario:
    # a Scenario is frozen, so one parse serves every replay of the same telemetry (and validates it once)
    return loads(toml_text)


def scenario_of(telemetry: Telemetry) -> Scenario | None:
    """The scenario a telemetry was simulated from, parsed once per distinct scenario text (``None`` if the
    metadata has none, e.g. outside telemetry)."""
    text = telemetry.meta.get("scenario_toml")
    return None if text is None else _parse_scenario(text)


def _fill_spacecraft(estimator: Any, scenario: Scenario | None) -> Any:
    """A clone of ``estimator`` whose ``inertia_kg_m2`` (if it has one and it is ``None``) is the scenario's
    spacecraft inertia (the onboard software knows its own design inertia)."""
    if not hasattr(estimator, "get_params"):
        return estimator
    est = clone(estimator)
    params = est.get_params()
    if "inertia_kg_m2" in params and params["inertia_kg_m2"] is None and scenario is not None:
        est.set_params(inertia_kg_m2=scenario.spacecraft.onboard_inertia_kg_m2 or scenario.spacecraft.inertia_kg_m2)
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
    scenario = None
    try:
        scenario = scenario_of(telemetry)
    except ValueError:  # telemetry from elsewhere whose scenario text this testbed does not read
        if attitude_error_deg is None or rate_error_deg_s is None:
            raise
    if attitude_error_deg is None or rate_error_deg_s is None:
        if scenario is None:
            raise ValueError("attitude_error_deg/rate_error_deg_s: give both (the telemetry has no scenario)")
        init = scenario.initial
        attitude_error_deg = init.estimate_attitude_error_deg if attitude_error_deg is None else attitude_error_deg
        rate_error_deg_s = init.estimate_rate_error_deg_s if rate_error_deg_s is None else rate_error_deg_s
    q_i, w_i, P_i = initial_estimate(telemetry, rng, attitude_error_deg, rate_error_deg_s, k=start)
    q0 = q_i if q0 is None else np.asarray(q0, dtype=float)
    omega0 = w_i if omega0 is None else np.asarray(omega0, dtype=float)
    P0 = P_i if P0 is None else np.asarray(P0, dtype=float)
    est = _fill_spacecraft(estimator, scenario)
    est.reset(float(telemetry["t_s"][start]), q0, omega0, P0)
    stop = telemetry.n_steps if stop is None else stop
    rec = HistoryRecorder(max(stop - start, 0))
    batch = getattr(est, "replay_batch", None)  # an estimator that replays in compiled blocks (the MEKF)
    cpu = batch(telemetry, start, stop, rec) if batch is not None else None
    if cpu is None:
        _, cpu = replay(telemetry, est.step, start=start, stop=stop, collect=rec)
    params = est.get_params() if hasattr(est, "get_params") else {}
    return rec.history(np.arange(start, stop), telemetry["t_s"][start:stop], cpu, params, type(est).__name__)
