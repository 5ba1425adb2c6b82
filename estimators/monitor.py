"""Lock-out and divergence monitor around any estimator, with re-initialisation from a Wahba snapshot.

``Monitored(estimator)`` steps the wrapped estimator and watches what it publishes (docs/estimators.md,
"Monitor"). Detections, each a name in ``Estimate.extra["monitor"]["detect"]``:

``"weights"`` (a) lock-out
    every direction sensor used this step has a robust weight below ``weight_floor`` for ``lockout_s``
    seconds in a row (measurements valid, all treated as outliers: a robust estimator that has diverged).
``"nis"`` (b) persistent NIS
    for every direction sensor seen in the last ``nis_window_s`` (at least two), the sum of its published NIS
    exceeds the ``1 − nis_alpha`` quantile of χ² with its summed dof (2 per step): a wrong estimate offends
    every sensor, a single faulty sensor (the robust cost's or FDIR's business) does not.
``"momentum"`` (c) implausible rate
    the magnitude of the system angular momentum ``|J ω̂ + h_w|`` (``h_w`` the measured wheel momentum) changes
    over ``momentum_window_s`` by more than the external torques allow, ``τ_ext · Δt`` + 3σ of the estimate
    (``τ_ext = √3 m_max B_max + τ_d``: coil authority in the strongest field plus the disturbance budget).
    Wheel torques are internal: they move momentum between wheels and body but cannot change ``|H|``. An
    absolute rate bound from the same budget, ``(√3 h_max + |h_w|)/J_min``, is ~20°/s for the thesis
    spacecraft (a seized wheel may legitimately spin the body at its full momentum), too loose to see the
    5–7°/s of a diverged filter; the momentum balance sees it at once.
``"covariance"`` (d) covariance out of bounds
    a published attitude σ (square root of a diagonal entry of ``P_θθ``) above ``sigma_max_deg`` (growth) or
    below ``sigma_min_deg`` (collapse).
``"failure"``
    the estimator raised ``RuntimeError`` / ``FloatingPointError`` (a non-finite state, GTSAM's indeterminate
    system after a divergence): re-initialised from the snapshot at once (re-raised if there is none).
    ``ValueError`` (bad input) always propagates.

Recovery (at most once every ``holdoff_s``): the snapshot attitude of the step's valid vectors (Markley's
SVD solution, :mod:`estimators.wahba`; with ≥ 3 vectors the largest consistent subset, the χ² of the
snapshot's own residual below its 99.9 % quantile), its rate from the last ``snapshot_steps`` snapshots
(:func:`estimators.wahba.rate_fit`; the ORC rate if fewer than three exist). The estimator is re-initialised
(``reset`` at this step's time) with the snapshot and the covariance inflated by ``inflate²`` only if the
snapshot and the estimate disagree (attitude or rate outside the 99.9 % χ²₃ gate of their summed
covariances) and more than half of the buffered snapshots disagree in attitude too: a detection caused by a
sensor fault while the estimate is right, or an intermittent fault (spikes) in one snapshot, changes nothing.

Published each step in ``Estimate.extra["monitor"]``: ``detect`` (tuple of names), ``reinit`` (bool),
``locked_out`` (bool: all weights below the floor this step, measurements valid), ``n_detect`` and
``n_reinit`` (counts since ``reset``). A re-initialised step publishes the snapshot state.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from typing import Any

import numpy as np
from scipy import stats

from estimators._base import EstimatorBase, inertia_of, usable_directions
from estimators.wahba import rate_fit, solve_wahba
from testbed.attitude import attitude_error, dcm_to_quat, quat_mul
from testbed.interfaces import DIRECTION_SENSORS, Controls, Estimate, Measurements

__all__ = ["Monitored"]

_GATE3 = float(stats.chi2.ppf(0.999, 3))  # 16.27: attitude or rate disagreement (3 dof)


class Monitored(EstimatorBase):
    """Lock-out / divergence monitor around ``estimator`` (module docstring).

    Parameters
    ----------
    estimator : Estimator
        The wrapped estimator (unreset; cloned with the wrapper). Unknown parameters given to
        :meth:`set_params` are passed on to it.
    weight_floor : float
        Robust weight below which a measurement counts as rejected.
    lockout_s : float
        Time (s) with every weight below the floor that is a lock-out.
    nis_window_s, nis_alpha : float
        Window (s) of the summed NIS and the false-alarm probability of its χ² gate.
    momentum_window_s : float
        Window (s) of the momentum balance.
    dipole_max_Am2, field_max_T, disturbance_Nm : float
        Coil dipole limit per axis, the strongest geomagnetic field of the orbit and the disturbance torque
        budget (thesis preset: 0.2 A·m², 6e-5 T at 500 km, 1e-6 N·m ≳ gravity gradient 5e-7 + aerodynamic
        2e-7 N·m).
    inertia_kg_m2 : array_like (3, 3) or None
        Onboard inertia (``None``: the thesis spacecraft's); also handed to the estimator if it has none.
    sigma_max_deg, sigma_min_deg : float
        Bounds on a published attitude σ (deg).
    holdoff_s : float
        Least time between two re-initialisations.
    snapshot_steps : int
        Snapshots kept for the rate fit.
    inflate : float
        Factor on the snapshot's σ in the covariance after a re-initialisation.
    rate_sigma_rad_s : float
        Floor of the rate σ after a re-initialisation (and the σ when no rate fit exists).
    """

    def __init__(self, estimator: Any, weight_floor: float = 0.1, lockout_s: float = 30.0,
                 nis_window_s: float = 60.0, nis_alpha: float = 1e-4, momentum_window_s: float = 60.0,
                 dipole_max_Am2: float = 0.2, field_max_T: float = 6e-5, disturbance_Nm: float = 1e-6,
                 inertia_kg_m2: Any = None, sigma_max_deg: float = 30.0, sigma_min_deg: float = 1e-4,
                 holdoff_s: float = 120.0, snapshot_steps: int = 10, inflate: float = 3.0,
                 rate_sigma_rad_s: float = 2e-4) -> None:
        self.estimator = estimator
        self.weight_floor = weight_floor
        self.lockout_s = lockout_s
        self.nis_window_s = nis_window_s
        self.nis_alpha = nis_alpha
        self.momentum_window_s = momentum_window_s
        self.dipole_max_Am2 = dipole_max_Am2
        self.field_max_T = field_max_T
        self.disturbance_Nm = disturbance_Nm
        self.inertia_kg_m2 = inertia_kg_m2
        self.sigma_max_deg = sigma_max_deg
        self.sigma_min_deg = sigma_min_deg
        self.holdoff_s = holdoff_s
        self.snapshot_steps = snapshot_steps
        self.inflate = inflate
        self.rate_sigma_rad_s = rate_sigma_rad_s

    # ------------------------------------------------------------------------------------------ config
    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The monitor's configuration; with ``deep`` also the wrapped estimator's (its names, where they do not
        clash with the monitor's — what a results table records, e.g. ``loss``)."""
        own = super().get_params(deep=False)
        if not deep or not hasattr(self.estimator, "get_params"):
            return own
        return {**self.estimator.get_params(), **own}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params(deep=False).items())
        return f"{type(self).__name__}({args})"

    def set_params(self, **params: Any) -> Monitored:
        own = set(self._param_names())
        inner = {k: v for k, v in params.items() if k not in own}
        super().set_params(**{k: v for k, v in params.items() if k in own})
        if inner:
            self.estimator.set_params(**inner)
        return self

    def _validate(self) -> None:
        if not (hasattr(self.estimator, "reset") and hasattr(self.estimator, "step")):
            raise ValueError(f"estimator: must be an Estimator (reset/step), got {self.estimator!r}")
        for name in ("weight_floor", "lockout_s", "nis_window_s", "nis_alpha", "momentum_window_s",
                     "dipole_max_Am2", "field_max_T", "disturbance_Nm", "sigma_max_deg", "sigma_min_deg",
                     "holdoff_s", "inflate", "rate_sigma_rad_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if not 0.0 < self.nis_alpha < 1.0:
            raise ValueError(f"nis_alpha: must be in (0, 1), got {self.nis_alpha!r}")
        if not self.sigma_min_deg < self.sigma_max_deg:
            raise ValueError("sigma_min_deg: must be below sigma_max_deg")
        if not (isinstance(self.snapshot_steps, int) and self.snapshot_steps >= 3):
            raise ValueError(f"snapshot_steps: must be an integer >= 3, got {self.snapshot_steps!r}")
        if self.inflate < 1.0:
            raise ValueError(f"inflate: must be >= 1, got {self.inflate!r}")
        self.J_ = inertia_of(self.inertia_kg_m2)
        self.JtJ_ = self.J_.T @ self.J_
        self.tau_ext_ = math.sqrt(3.0) * self.dipole_max_Am2 * self.field_max_T + self.disturbance_Nm
        self.sig_max_ = math.radians(self.sigma_max_deg)
        self.sig_min_ = math.radians(self.sigma_min_deg)

    # ------------------------------------------------------------------------------------------ protocol
    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        """Reset the wrapped estimator and the monitor's counters (arguments as the estimator's)."""
        self._validate()
        inner = self.estimator
        self.inner_ = copy.deepcopy(inner)  # the running copy: the configured one stays unreset
        if self.inertia_kg_m2 is not None and hasattr(self.inner_, "get_params") \
                and "inertia_kg_m2" in self.inner_.get_params() and self.inner_.get_params()["inertia_kg_m2"] is None:
            self.inner_.set_params(inertia_kg_m2=self.inertia_kg_m2)
        self.inner_.reset(t_s, q_bo, omega_bi_b, P0)
        self.n_detect_ = 0
        self.n_reinit_ = 0
        self.t_prev_: float | None = None
        self.t_reinit_ = -math.inf
        self._clear()
        self.gates_: dict[int, float] = {}

    def _clear(self) -> None:
        self.lock_s_ = 0.0
        self.nis_buf_: deque[tuple[float, list[float], list[int]]] = deque()
        self.nis_sum_ = [0.0] * len(DIRECTION_SENSORS)  # per sensor (DIRECTION_SENSORS order): NIS, dof summed
        self.dof_sum_ = [0] * len(DIRECTION_SENSORS)
        self.h_buf_: deque[tuple[float, float, float]] = deque()
        self.snaps_: deque[tuple[float, Measurements]] = deque(maxlen=self.snapshot_steps)

    def _gate(self, dof: int) -> float:
        g = self.gates_.get(dof)
        if g is None:
            g = float(stats.chi2.isf(self.nis_alpha, dof))
            self.gates_[dof] = g
        return g

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """Step the wrapped estimator, run the detections, re-initialise if needed (module docstring)."""
        if not hasattr(self, "inner_"):
            raise RuntimeError("Monitored.step: call reset() first")
        t = float(meas.t_s)
        try:
            e = self.inner_.step(k, meas, ctrl)
        except (RuntimeError, FloatingPointError):
            # a numerical failure of the estimator (non-finite state, GTSAM's indeterminate system after a
            # divergence): re-initialise from this step's snapshot, or give up if there is none
            self.snaps_.append((t, meas))
            snap = self._snapshot(meas)
            if snap is None:
                raise
            return self._reinit(t, snap, None, ("failure",), False)

        dt = 0.0 if self.t_prev_ is None else t - self.t_prev_
        self.t_prev_ = t
        self.snaps_.append((t, meas))  # solved only when a detection asks for a snapshot
        detect: list[str] = []
        # (a) lock-out: every direction sensor used this step (those with a NIS) has a weight below the floor.
        # Python floats and lists here (the same IEEE operations as the former numpy arrays of 4, ~10x cheaper)
        nis, wts = e.nis, e.weights
        wmax = -1.0
        n_used = 0
        nis_now = [0.0, 0.0, 0.0, 0.0]
        dof_now = [0, 0, 0, 0]
        for i, nm in enumerate(DIRECTION_SENSORS):
            if nm in nis:
                n_used += 1
                v = float(nis[nm])
                nis_now[i] = v
                if v > 0.0 or v == 0.0:  # 2 dof per direction sensor (a NaN NIS counts none)
                    dof_now[i] = 2
                w = wts.get(nm)
                wmax = 2.0 if w is None else max(wmax, w)
        locked = n_used > 0 and wmax < self.weight_floor
        self.lock_s_ = self.lock_s_ + dt if locked else 0.0
        if locked and self.lock_s_ >= self.lockout_s:
            detect.append("weights")
        # (b) persistent NIS over the window, per sensor: every sensor seen in the window above its gate (a wrong
        # estimate offends every sensor; one faulty sensor, which FDIR or the robust cost handles, does not)
        buf, ns, ds = self.nis_buf_, self.nis_sum_, self.dof_sum_
        buf.append((t, nis_now, dof_now))
        for i in range(4):
            ns[i] += nis_now[i]
            ds[i] += dof_now[i]
        t_old = t - self.nis_window_s
        while buf and buf[0][0] <= t_old:
            _, a, b = buf.popleft()
            for i in range(4):
                ns[i] -= a[i]
                ds[i] -= b[i]
        if buf and buf[0][0] <= t_old + 1.5 * max(dt, 1e-9):  # the window is full
            n_seen = 0
            above = True
            for i in range(4):
                d = ds[i]
                if d > 0:  # a sensor seen in the window
                    n_seen += 1
                    if above and not ns[i] > self._gate(d):
                        above = False
            if n_seen >= 2 and above:
                detect.append("nis")
        # (c) momentum balance |J ω̂ + h_w|
        Hv = self.J_ @ e.omega_bi_b + ctrl.wheel_h_b
        H = math.sqrt(float(Hv @ Hv))
        # σ of |H| ≤ √(trace(J P_ωω Jᵀ)) (the largest eigenvalue is below the trace: conservative)
        sH = math.sqrt(max(float(np.vdot(self.JtJ_, e.P[3:, 3:])), 0.0))  # trace(JᵀJ P_ωω)
        hb = self.h_buf_
        hb.append((t, H, sH))
        t_h = t - self.momentum_window_s
        while len(hb) > 1 and hb[1][0] <= t_h:
            hb.popleft()
        t0, H0, s0 = hb[0]
        if t - t0 >= self.momentum_window_s and abs(H - H0) > self.tau_ext_ * (t - t0) + 3.0 * math.hypot(sH, s0):
            detect.append("momentum")
        # (d) covariance out of bounds
        P = e.P
        p0, p1, p2 = P[0, 0], P[1, 1], P[2, 2]
        dmax = max(p0, p1, p2)
        dmin = min(p0, p1, p2)
        if not (self.sig_min_**2 <= dmin and dmax <= self.sig_max_**2):
            detect.append("covariance")
        reinit = False
        if detect:
            self.n_detect_ += 1
            if t - self.t_reinit_ >= self.holdoff_s:
                snap = self._snapshot(meas)
                if snap is not None and self._disagrees(e, *snap) and self._most_disagree(e):
                    self.n_detect_ -= 1  # counted again in _reinit
                    return self._reinit(t, snap, e, tuple(detect), locked)
        extra = dict(e.extra)
        extra["monitor"] = {"detect": tuple(detect), "reinit": reinit, "locked_out": locked,
                            "n_detect": self.n_detect_, "n_reinit": self.n_reinit_}
        e.extra = extra
        return e

    # ------------------------------------------------------------------------------------------ recovery
    def _reinit(self, t: float, snap: tuple[np.ndarray, np.ndarray, np.ndarray], e: Estimate | None,
                detect: tuple[str, ...], locked: bool) -> Estimate:
        """Reset the estimator to the snapshot at ``t`` and publish the snapshot state (``e``: the estimate it
        replaces, whose innovations and NIS are kept; ``None`` after a failure)."""
        q_s, w_s, P_s = snap
        self.inner_.reset(t, q_s, w_s, P_s)
        self.n_detect_ += 1
        self.n_reinit_ += 1
        self.t_reinit_ = t
        self._clear()
        self.t_prev_ = t
        extra = {} if e is None else dict(e.extra)
        extra["monitor"] = {"detect": detect, "reinit": True, "locked_out": locked, "n_detect": self.n_detect_,
                            "n_reinit": self.n_reinit_}
        if e is None:
            return Estimate(q_s.copy(), w_s.copy(), P_s.copy(), extra=extra)
        return Estimate(q_s.copy(), w_s.copy(), P_s.copy(), e.innovations, e.S, e.nis, e.weights, extra)

    @staticmethod
    def _solve(used: list) -> Any:
        """Wahba solution of the largest consistent subset of ``used`` (all of them first; with ≥ 3 vectors
        and an inconsistent snapshot, the leave-one-out subset of least χ² that passes)."""
        sol = solve_wahba([u[1] for u in used], [u[2] for u in used], [u[3] for u in used])
        if sol is None:
            return None
        if sol.dof <= 0 or sol.chi2 <= stats.chi2.isf(1e-3, sol.dof):
            return sol
        best = None
        if len(used) >= 3:
            for i in range(len(used)):
                sub = used[:i] + used[i + 1:]
                s = solve_wahba([u[1] for u in sub], [u[2] for u in sub], [u[3] for u in sub])
                if s is not None and (s.dof <= 0 or s.chi2 <= stats.chi2.isf(1e-3, s.dof)) \
                        and (best is None or s.chi2 < best.chi2):
                    best = s
        return best

    def _snapshot(self, meas: Measurements) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(q_bo, ω_bi_b, P0)`` from the snapshots, or ``None`` if this step's vectors fix no attitude."""
        now = self._solve(usable_directions(self.snaps_[-1][1])[0])
        if now is None:
            return None
        ts, qs, sig = [], [], 0.0
        for t, m in self.snaps_:
            s = now if t == self.snaps_[-1][0] else self._solve(usable_directions(m)[0])
            if s is None:
                continue
            ts.append(t)
            qs.append(quat_mul(s.q, dcm_to_quat(np.asarray(m.A_oi, dtype=float))))  # q_bi = q_bo ⊗ q_oi
            sig = max(sig, math.sqrt(float(np.max(np.linalg.eigvalsh(s.P_tt)))))
        fit = rate_fit(ts, qs, sig)
        if fit is None:  # the ORC rate in body: ω_bi = A_bo [0, −ω_o, 0]
            omega = -float(meas.omega_o_rad_s) * now.A[:, 1]
            var_w = max(self.rate_sigma_rad_s**2, (1e-2) ** 2)
        else:
            omega, var_w = fit
            var_w = max(var_w, self.rate_sigma_rad_s**2 / self.inflate**2)
        P = np.zeros((6, 6))
        P[:3, :3] = self.inflate**2 * now.P_tt
        P[3:, 3:] = self.inflate**2 * var_w * np.eye(3)
        return now.q, np.asarray(omega, dtype=float), P

    def _most_disagree(self, e: Estimate) -> bool:
        """More than half of the buffered snapshots disagree in attitude with the estimate (propagated back
        by neither: over ``snapshot_steps`` s the attitude moves < 0.01 rad at the rates that matter, far less
        than a disagreement): an intermittent fault (spikes) cannot trigger a re-initialisation."""
        n = 0
        bad = 0
        for _, m in self.snaps_:
            s = self._solve(usable_directions(m)[0])
            if s is None:
                continue
            n += 1
            d = attitude_error(s.q, e.q_bo)
            if float(d @ np.linalg.solve(e.P[:3, :3] + self.inflate**2 * s.P_tt, d)) > _GATE3:
                bad += 1
        return n > 0 and 2 * bad > n

    @staticmethod
    def _disagrees(e: Estimate, q_s: np.ndarray, w_s: np.ndarray, P_s: np.ndarray) -> bool:
        """Attitude or rate of the estimate outside the 99.9 % χ²₃ gate of the snapshot's (summed covariances)."""
        d = attitude_error(q_s, e.q_bo)
        Pa = e.P[:3, :3] + P_s[:3, :3]
        if float(d @ np.linalg.solve(Pa, d)) > _GATE3:
            return True
        dw = np.asarray(e.omega_bi_b) - w_s
        Pw = e.P[3:, 3:] + P_s[3:, 3:]
        return float(dw @ np.linalg.solve(Pw, dw)) > _GATE3

