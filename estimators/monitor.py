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

Implementation: detections (a)–(d) are one compiled function, :func:`monitor_step`, over the monitor's state
in preallocated arrays (the NIS and momentum windows as ring buffers, doubled when a window outgrows them; the
χ² gate of every dof computed once per buffer size). :meth:`Monitored.step` calls it once per step;
:meth:`Monitored.replay_batch` (``estimators.run``'s fast path, when the wrapped estimator has a block path:
the MEKF family) lets the wrapped estimator replay in compiled blocks and runs :func:`monitor_block` — the
same function in a loop — over each block's published outputs, stopping at the first step where the monitor
acts (a detection with the hold-off elapsed). There the snapshot decides as in ``step``: no re-initialisation,
the block goes on; a re-initialisation cuts the block (that step recorded with the snapshot state, the wrapped
estimator reset, the block replay resumed at the next step). Same history bit for bit as step by step
(tests/test_estimators_monitor.py). The Wahba snapshots are solved only at such steps, each buffered snapshot
at most once.
"""

from __future__ import annotations

import copy
import functools
import math
import time
from collections import deque
from typing import Any

import numpy as np
from numba import njit
from scipy import stats

from estimators._base import EstimatorBase, inertia_of, usable_directions
from estimators.wahba import rate_fit, solve_wahba
from testbed.attitude import attitude_error, dcm_to_quat, quat_mul
from testbed.interfaces import DIRECTION_SENSORS, Controls, Estimate, Measurements
from testbed.replay import ReplayInputs
from testbed.telemetry import Telemetry

__all__ = ["Monitored", "monitor_block", "monitor_step"]

_GATE3 = float(stats.chi2.ppf(0.999, 3))  # 16.27: attitude or rate disagreement (3 dof)

# detection bits of :func:`monitor_step` (``_LOCKED``: all weights below the floor this step, not a detection)
_WEIGHTS, _NIS, _MOMENTUM, _COVARIANCE, _LOCKED = 1, 2, 4, 8, 16
_DETECT = _WEIGHTS | _NIS | _MOMENTUM | _COVARIANCE
_NAMES = ((_WEIGHTS, "weights"), (_NIS, "nis"), (_MOMENTUM, "momentum"), (_COVARIANCE, "covariance"))
_DETECT_NAMES = tuple(tuple(nm for bit, nm in _NAMES if mask & bit) for mask in range(_DETECT + 1))
_FULL = -1  # a ring buffer is full: grow it and call again (nothing was changed)
# per direction sensor (DIRECTION_SENSORS order) of a step: not used / used with a robust weight / used, no weight
_UNUSED, _WEIGHTED, _UNWEIGHTED = 0, 1, 2
_CAPACITY = 128  # initial ring-buffer rows (a 60 s window at 1 s steps holds 61)


@njit(cache=True)
def monitor_step(fs: np.ndarray, ist: np.ndarray, fbuf: np.ndarray, ibuf: np.ndarray, gates: np.ndarray,
                 prm: np.ndarray, t: float, code: int, vals: np.ndarray, omega: np.ndarray, h_w: np.ndarray,
                 P: np.ndarray) -> int:
    """The monitor's detections (a)–(d) at one step (module docstring): the ONE implementation, called per step
    by :meth:`Monitored.step` and over a block by :func:`monitor_block`.

    Parameters
    ----------
    fs : ndarray (6,)
        Float state, updated: previous step time (s; NaN before the first step), lock-out time (s), and the
        summed NIS per direction sensor (DIRECTION_SENSORS order) over the NIS window.
    ist : ndarray (8,) of int64
        Integer state, updated: NIS ring head and count, momentum ring head and count, summed dof per direction
        sensor over the NIS window.
    fbuf : ndarray (C, 8)
        Ring rows: NIS window (column 0 time, 1–4 NIS per sensor) and momentum window (5 time, 6 ``|H|``,
        7 its σ), each ring with its own head; ``ibuf`` (C, 4) of int64: the NIS ring's dof per sensor.
    gates : ndarray (2C + 1,)
        ``χ²`` quantile ``isf(nis_alpha, d)`` of each dof ``d`` (computed once).
    prm : ndarray (25,)
        ``weight_floor, lockout_s, nis_window_s, momentum_window_s, τ_ext (N·m), σ_min² (rad²), σ_max² (rad²)``,
        then the onboard inertia J (kg·m², row-major) and JᵀJ.
    t : float
        Step time (s).
    code : int
        Per direction sensor ``i``, bits ``2i, 2i + 1``: ``_UNUSED`` / ``_WEIGHTED`` / ``_UNWEIGHTED``.
    vals : ndarray (8,)
        Published NIS per sensor, then its robust weight (read where used / weighted).
    omega : ndarray (3,)
        Published body rate (rad/s); ``h_w`` (3,): measured wheel momentum in body (N·m·s).
    P : ndarray (6, 6)
        Published covariance of ``[δθ, δω]``.

    Returns
    -------
    int
        Detection bits (``_WEIGHTS | _NIS | _MOMENTUM | _COVARIANCE``, plus ``_LOCKED``), or ``_FULL`` (a ring
        has no free row: nothing changed, grow the buffers and call again).
    """
    cap = fbuf.shape[0]
    if ist[1] >= cap or ist[3] >= cap:
        return _FULL
    tp = fs[0]
    dt = 0.0 if math.isnan(tp) else t - tp
    fs[0] = t
    # (a) lock-out: every direction sensor used this step has a weight below the floor (Python's max: a NaN
    # weight is skipped; a sensor without a weight counts as 2)
    wmax = -1.0
    n_used = 0
    nis_now = np.zeros(4)
    dof_now = np.zeros(4, dtype=np.int64)
    for i in range(4):
        c = (code >> (2 * i)) & 3
        if c != _UNUSED:
            n_used += 1
            v = vals[i]
            nis_now[i] = v
            if v > 0.0 or v == 0.0:  # 2 dof per direction sensor (a NaN NIS counts none)
                dof_now[i] = 2
            if c == _UNWEIGHTED:
                wmax = 2.0
            elif vals[4 + i] > wmax:
                wmax = vals[4 + i]
    locked = n_used > 0 and wmax < prm[0]
    fs[1] = fs[1] + dt if locked else 0.0
    mask = _LOCKED if locked else 0
    if locked and fs[1] >= prm[1]:
        mask |= _WEIGHTS
    # (b) persistent NIS over the window, per sensor: every sensor seen in the window above its gate
    head, cnt = ist[0], ist[1]
    j = (head + cnt) % cap
    fbuf[j, 0] = t
    for i in range(4):
        fbuf[j, 1 + i] = nis_now[i]
        ibuf[j, i] = dof_now[i]
        fs[2 + i] += nis_now[i]
        ist[4 + i] += dof_now[i]
    cnt += 1
    t_old = t - prm[2]
    while cnt > 0 and fbuf[head, 0] <= t_old:
        for i in range(4):
            fs[2 + i] -= fbuf[head, 1 + i]
            ist[4 + i] -= ibuf[head, i]
        head = (head + 1) % cap
        cnt -= 1
    ist[0], ist[1] = head, cnt
    if cnt > 0 and fbuf[head, 0] <= t_old + 1.5 * (1e-9 if 1e-9 > dt else dt):  # the window is full
        n_seen = 0
        above = True
        for i in range(4):
            d = ist[4 + i]
            if d > 0:  # a sensor seen in the window
                n_seen += 1
                if above and not fs[2 + i] > gates[d]:
                    above = False
        if n_seen >= 2 and above:
            mask |= _NIS
    # (c) momentum balance |J ω̂ + h_w|; σ of |H| ≤ √(trace(J P_ωω Jᵀ)) (the largest eigenvalue is below the
    # trace: conservative)
    h0 = prm[7] * omega[0] + prm[8] * omega[1] + prm[9] * omega[2] + h_w[0]
    h1 = prm[10] * omega[0] + prm[11] * omega[1] + prm[12] * omega[2] + h_w[1]
    h2 = prm[13] * omega[0] + prm[14] * omega[1] + prm[15] * omega[2] + h_w[2]
    H = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
    tr = 0.0
    for a in range(3):
        for b in range(3):
            tr += prm[16 + 3 * a + b] * P[3 + a, 3 + b]  # trace(JᵀJ P_ωω)
    sH = math.sqrt(0.0 if 0.0 > tr else tr)
    head, cnt = ist[2], ist[3]
    j = (head + cnt) % cap
    fbuf[j, 5], fbuf[j, 6], fbuf[j, 7] = t, H, sH
    cnt += 1
    t_h = t - prm[3]
    while cnt > 1 and fbuf[(head + 1) % cap, 5] <= t_h:
        head = (head + 1) % cap
        cnt -= 1
    ist[2], ist[3] = head, cnt
    t0, H0, s0 = fbuf[head, 5], fbuf[head, 6], fbuf[head, 7]
    if t - t0 >= prm[3] and abs(H - H0) > prm[4] * (t - t0) + 3.0 * math.hypot(sH, s0):
        mask |= _MOMENTUM
    # (d) covariance out of bounds (Python's max/min of the three: a NaN is kept only as the first)
    dmax = P[0, 0]
    dmin = P[0, 0]
    for i in (1, 2):
        p = P[i, i]
        if p > dmax:
            dmax = p
        if p < dmin:
            dmin = p
    if not (prm[5] <= dmin and dmax <= prm[6]):
        mask |= _COVARIANCE
    return mask


@njit(cache=True)
def monitor_block(fs: np.ndarray, ist: np.ndarray, fbuf: np.ndarray, ibuf: np.ndarray, gates: np.ndarray,
                  prm: np.ndarray, t: np.ndarray, code: np.ndarray, vals: np.ndarray, omega: np.ndarray,
                  h_w: np.ndarray, P: np.ndarray, i0: int, t_reinit: float, holdoff_s: float
                  ) -> tuple[int, int, int]:
    """:func:`monitor_step` over rows ``i0 …`` of a block (arguments as it, one row per step: ``t`` (m,),
    ``code`` (m,), ``vals`` (m, 8), ``omega`` (m, 3), ``h_w`` (m, 3), ``P`` (m, 6, 6)), up to the first step at
    which the monitor acts (a detection with the hold-off elapsed: a snapshot decides on a re-initialisation).

    Returns
    -------
    (i1, n_detect, status)
        Rows ``i0 … i1 − 1`` done; the steps among them with a detection; ``status`` 0 (all rows done, no
        action), 1 (the monitor acts at row ``i1 − 1``) or ``_FULL`` (row ``i1`` needs larger buffers).
    """
    n_det = 0
    for i in range(i0, t.shape[0]):
        m = monitor_step(fs, ist, fbuf, ibuf, gates, prm, t[i], code[i], vals[i], omega[i], h_w[i], P[i])
        if m == _FULL:
            return i, n_det, _FULL
        if m & _DETECT:
            n_det += 1
            if t[i] - t_reinit >= holdoff_s:
                return i + 1, n_det, 1
    return t.shape[0], n_det, 0


class _Cut(Exception):
    """Raised by the block recorder to end the wrapped estimator's block replay after a re-initialisation."""

    def __init__(self, k_next: int) -> None:
        super().__init__(k_next)
        self.k_next = k_next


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
        self.prm_ = np.concatenate([[self.weight_floor, self.lockout_s, self.nis_window_s, self.momentum_window_s,
                                     self.tau_ext_, self.sig_min_**2, self.sig_max_**2], self.J_.ravel(),
                                    self.JtJ_.ravel()]).astype(float)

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
        self.t_reinit_ = -math.inf
        self._allocate(_CAPACITY)
        self._clear()
        self.fs_[0] = math.nan  # no previous step
        self.vals_ = np.zeros(8)  # this step's NIS and weights per sensor for monitor_step, reused

    def _allocate(self, cap: int) -> None:
        """Ring buffers of ``cap`` rows and the χ² gate of every dof they can sum (2 per sensor per row)."""
        self.fbuf_ = np.zeros((cap, 8))
        self.ibuf_ = np.zeros((cap, 4), dtype=np.int64)
        gates = np.full(2 * cap + 1, np.nan)
        gates[1:] = stats.chi2.isf(self.nis_alpha, np.arange(1, 2 * cap + 1))
        self.gates_ = gates

    def _grow(self) -> None:
        """Double the ring buffers, keeping each ring's rows in order (its head at row 0)."""
        cap = self.fbuf_.shape[0]
        fbuf, ibuf, ist = self.fbuf_, self.ibuf_, self.ist_
        self._allocate(2 * cap)
        rows = (ist[0] + np.arange(ist[1])) % cap  # the NIS ring
        self.fbuf_[:ist[1], :5] = fbuf[rows, :5]
        self.ibuf_[:ist[1]] = ibuf[rows]
        rows = (ist[2] + np.arange(ist[3])) % cap  # the momentum ring
        self.fbuf_[:ist[3], 5:] = fbuf[rows, 5:]
        ist[0] = 0
        ist[2] = 0

    def _clear(self) -> None:
        """Empty the windows (``fs_[0]``, the previous step's time, is kept: set by the caller)."""
        t_prev = self.fs_[0] if hasattr(self, "fs_") else math.nan
        # float state: previous time, lock-out time, NIS summed per sensor; int: ring heads/counts, dof summed
        self.fs_ = np.zeros(6)
        self.fs_[0] = t_prev
        self.ist_ = np.zeros(8, dtype=np.int64)
        # snapshots [t, Measurements, Wahba solution (solved once, when a detection asks for it)]
        self.snaps_: deque[list[Any]] = deque(maxlen=self.snapshot_steps)

    @property
    def lock_s_(self) -> float:
        """Time (s) every weight has been below the floor."""
        return float(self.fs_[1])

    @property
    def t_prev_(self) -> float | None:
        """Time (s) of the previous step (``None`` before the first)."""
        t = float(self.fs_[0])
        return None if math.isnan(t) else t

    def _detect(self, t: float, code: int, vals: np.ndarray, omega: np.ndarray, h_w: np.ndarray,
                P: np.ndarray) -> int:
        """:func:`monitor_step` on the monitor's state (growing the buffers when full)."""
        while True:
            m = monitor_step(self.fs_, self.ist_, self.fbuf_, self.ibuf_, self.gates_, self.prm_, t, code, vals,
                             omega, h_w, P)
            if m != _FULL:
                return m
            self._grow()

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
            self.snaps_.append([t, meas, None])
            snap = self._snapshot(meas)
            if snap is None:
                raise
            return self._published(self._reinit(t, snap, ("failure",), False), None)
        return self._observe(t, meas, ctrl, e)

    def _observe(self, t: float, meas: Measurements, ctrl: Controls, e: Estimate) -> Estimate:
        """The monitor's part of :meth:`step` after the wrapped estimator returned ``e``."""
        self.snaps_.append([t, meas, None])  # solved only when a detection asks for a snapshot
        vals = [0.0] * 8
        code = 0
        nis, wts = e.nis, e.weights
        for i, nm in enumerate(DIRECTION_SENSORS):
            v = nis.get(nm)
            if v is None:
                continue
            vals[i] = v
            wi = wts.get(nm)
            if wi is None:
                code |= _UNWEIGHTED << (2 * i)
            else:
                code |= _WEIGHTED << (2 * i)
                vals[4 + i] = wi
        v8 = self.vals_
        v8[:] = vals
        mask = self._detect(t, code, v8, np.asarray(e.omega_bi_b, dtype=float), np.asarray(ctrl.wheel_h_b, dtype=float),
                            np.asarray(e.P, dtype=float))
        locked = bool(mask & _LOCKED)
        detect = _DETECT_NAMES[mask & _DETECT]
        if detect:
            self.n_detect_ += 1
            if t - self.t_reinit_ >= self.holdoff_s:
                snap = self._act(meas, e.q_bo, e.omega_bi_b, e.P)
                if snap is not None:
                    self.n_detect_ -= 1  # counted again in _reinit
                    return self._published(self._reinit(t, snap, detect, locked), e)
        extra = dict(e.extra)
        extra["monitor"] = {"detect": detect, "reinit": False, "locked_out": locked,
                            "n_detect": self.n_detect_, "n_reinit": self.n_reinit_}
        e.extra = extra
        return e

    # ------------------------------------------------------------------------------------------ block replay
    def replay_batch(self, telemetry: Telemetry, start: int, stop: int, record: Any) -> np.ndarray | None:
        """Replay steps ``start … stop − 1`` in compiled blocks when the wrapped estimator can (``estimators.run``'s
        fast path; :meth:`estimators.mekf.MEKF.replay_batch`), with the same history as :meth:`step` on every
        step, bit for bit (tested).

        The wrapped estimator replays its blocks into a recorder that runs :func:`monitor_block` (the detections
        of :meth:`step`, the same compiled function) over each block's published outputs. The monitor acts
        only at a detection with the hold-off elapsed: there the snapshot decides (:meth:`_act`, as in
        :meth:`step`); without a re-initialisation the block goes on (the wrapped estimator's state does not
        depend on the monitor), with one the block is cut at that step, its outputs up to the step before are
        recorded, the step is recorded with the snapshot state (its innovations, NIS and weights kept, as
        :meth:`step` publishes it), the estimator is reset there (every later output of the block is dropped)
        and the block replay resumes at the next step. A numerical failure (the wrapped ``replay_batch`` raising
        at the step its ``step`` would) is handled by :meth:`step` at that step.

        Parameters
        ----------
        telemetry : Telemetry
        start, stop : int
            Step range (``stop`` exclusive); ``reset`` at step ``start``.
        record : HistoryRecorder

        Returns
        -------
        cpu_s : ndarray (stop − start,) or None
            Process CPU time per step (each block's time spread evenly over its steps); ``None`` if the wrapped
            estimator has no block path (the caller then replays step by step).
        """
        if not hasattr(self, "inner_"):
            raise RuntimeError("Monitored.step: call reset() first")
        batch = getattr(self.inner_, "replay_batch", None)
        if batch is None or batch(telemetry, start, start, record) is None:  # 0 steps: only asks whether it can
            return None
        n = max(stop - start, 0)
        cpu = np.zeros(n)
        inputs = ReplayInputs(telemetry, start, stop)
        rec = _BlockMonitor(self, telemetry, inputs, start, record, cpu)
        k = start
        while k < stop:
            rec.begin(k)
            try:
                batch(telemetry, k, stop, rec)
                k = stop
            except _Cut as cut:
                k = cut.k_next
            except (RuntimeError, FloatingPointError):
                # the wrapped step fails at rec.k (a numerical failure): the step-by-step path handles it
                k = rec.k
                rec.sync_snapshots(k - 1)
                t0 = time.process_time()
                e = self.step(k, inputs.measurements(k), rec.controls(k))
                cpu[k - start] = time.process_time() - t0
                record(k - start, e)
                rec.snap_next = k + 1
                k += 1
        rec.sync_snapshots(stop - 1)
        return cpu

    # ------------------------------------------------------------------------------------------ recovery
    def _reinit(self, t: float, snap: tuple[np.ndarray, np.ndarray, np.ndarray], detect: tuple[str, ...],
                locked: bool) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], dict[str, Any]]:
        """Reset the estimator to the snapshot at ``t``; the snapshot and the step's ``extra["monitor"]``."""
        q_s, w_s, P_s = snap
        self.inner_.reset(t, q_s, w_s, P_s)
        self.n_detect_ += 1
        self.n_reinit_ += 1
        self.t_reinit_ = t
        self._clear()
        self.fs_[0] = t
        return snap, {"detect": detect, "reinit": True, "locked_out": locked, "n_detect": self.n_detect_,
                      "n_reinit": self.n_reinit_}

    @staticmethod
    def _published(reinit: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], dict[str, Any]],
                   e: Estimate | None) -> Estimate:
        """The estimate a re-initialised step publishes: the snapshot state (``e``: the estimate it replaces,
        whose innovations, NIS, weights and extras are kept; ``None`` after a failure)."""
        (q_s, w_s, P_s), mon = reinit
        extra = {} if e is None else dict(e.extra)
        extra["monitor"] = mon
        if e is None:
            return Estimate(q_s.copy(), w_s.copy(), P_s.copy(), extra=extra)
        return Estimate(q_s.copy(), w_s.copy(), P_s.copy(), e.innovations, e.S, e.nis, e.weights, extra)

    def _act(self, meas: Measurements, q_bo: np.ndarray, omega_bi_b: np.ndarray, P: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """At a detection with the hold-off elapsed: the snapshot to re-initialise with, or ``None`` (no snapshot,
        or the estimate ``(q_bo, ω_bi_b, P)`` agrees with it, or most buffered snapshots agree with the
        estimate). ``snaps_`` ends with this step's ``meas``."""
        snap = self._snapshot(meas)
        if snap is not None and self._disagrees(q_bo, omega_bi_b, P, *snap) and self._most_disagree(q_bo, P):
            return snap
        return None

    @staticmethod
    def _solve(used: list) -> Any:
        """Wahba solution of the largest consistent subset of ``used`` (all of them first; with ≥ 3 vectors
        and an inconsistent snapshot, the leave-one-out subset of least χ² that passes)."""
        sol = solve_wahba([u[1] for u in used], [u[2] for u in used], [u[3] for u in used])
        if sol is None:
            return None
        if sol.dof <= 0 or sol.chi2 <= _snap_gate(sol.dof):
            return sol
        best = None
        if len(used) >= 3:
            for i in range(len(used)):
                sub = used[:i] + used[i + 1:]
                s = solve_wahba([u[1] for u in sub], [u[2] for u in sub], [u[3] for u in sub])
                if s is not None and (s.dof <= 0 or s.chi2 <= _snap_gate(s.dof)) \
                        and (best is None or s.chi2 < best.chi2):
                    best = s
        return best

    def _solved(self, entry: list[Any]) -> Any:
        """The Wahba solution of a buffered snapshot ``[t, meas, solution]`` (solved at its first use)."""
        if entry[2] is None:
            entry[2] = (self._solve(usable_directions(entry[1])[0]),)
        return entry[2][0]

    def _snapshot(self, meas: Measurements) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(q_bo, ω_bi_b, P0)`` from the snapshots, or ``None`` if this step's vectors fix no attitude."""
        last = self.snaps_[-1]
        now = self._solved(last)
        if now is None:
            return None
        ts, qs, sig = [], [], 0.0
        for entry in self.snaps_:
            t, m = entry[0], entry[1]
            s = now if t == last[0] else self._solved(entry)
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

    def _most_disagree(self, q_bo: np.ndarray, P: np.ndarray) -> bool:
        """More than half of the buffered snapshots disagree in attitude with the estimate ``(q_bo, P)``
        (propagated back by neither: over ``snapshot_steps`` s the attitude moves < 0.01 rad at the rates that
        matter, far less than a disagreement): an intermittent fault (spikes) cannot trigger a re-initialisation."""
        n = 0
        bad = 0
        for entry in self.snaps_:
            s = self._solved(entry)
            if s is None:
                continue
            n += 1
            d = attitude_error(s.q, q_bo)
            if float(d @ np.linalg.solve(P[:3, :3] + self.inflate**2 * s.P_tt, d)) > _GATE3:
                bad += 1
        return n > 0 and 2 * bad > n

    @staticmethod
    def _disagrees(q_bo: np.ndarray, omega_bi_b: np.ndarray, P: np.ndarray, q_s: np.ndarray, w_s: np.ndarray,
                   P_s: np.ndarray) -> bool:
        """Attitude or rate of the estimate ``(q_bo, ω_bi_b, P)`` outside the 99.9 % χ²₃ gate of the snapshot's
        (summed covariances)."""
        d = attitude_error(q_s, q_bo)
        Pa = P[:3, :3] + P_s[:3, :3]
        if float(d @ np.linalg.solve(Pa, d)) > _GATE3:
            return True
        dw = np.asarray(omega_bi_b) - w_s
        Pw = P[3:, 3:] + P_s[3:, 3:]
        return float(dw @ np.linalg.solve(Pw, dw)) > _GATE3


@functools.lru_cache(maxsize=64)
def _snap_gate(dof: int) -> float:
    """The 99.9 % χ² quantile of a snapshot's own residual with ``dof`` degrees of freedom (computed once)."""
    return float(stats.chi2.isf(1e-3, dof))


class _BlockMonitor:
    """The recorder :meth:`Monitored.replay_batch` hands to the wrapped estimator's ``replay_batch``: each block
    of published outputs goes through :func:`monitor_block` before it reaches the history's recorder."""

    def __init__(self, mon: Monitored, telemetry: Telemetry, inputs: ReplayInputs, start: int, record: Any,
                 cpu: np.ndarray) -> None:
        self.mon = mon
        self.inputs = inputs
        self.t_s = np.asarray(telemetry["t_s"], dtype=float)
        self.start = start
        self.record = record
        self.cpu = cpu
        self.snap_next = start  # first step not yet in mon.snaps_
        self.k0 = start  # first step of the wrapped replay_batch call
        self.k = start  # next step to record
        self.tick = 0.0

    def begin(self, k: int) -> None:
        self.k0 = self.k = k
        self.tick = time.process_time()

    def controls(self, k: int) -> Controls:
        """The controls step ``k`` receives (those of step ``k − 1``; zeros at step 0)."""
        return self.inputs.initial_controls() if k == self.start else self.inputs.controls(k - 1)

    def _wheel_h(self, k: int, m: int) -> np.ndarray:
        """(m, 3) measured wheel momentum in body that steps ``k … k + m − 1`` receive (that of the step before;
        the rows of :meth:`testbed.replay.ReplayInputs.controls`)."""
        out = np.empty((m, 3))
        j = 0
        if k == self.start and m:
            out[0] = self.inputs.initial_controls().wheel_h_b
            j = 1
        while j < m:
            src = k + j - 1
            b = self.inputs.block(src)
            n = min(m - j, b.c1 - src)
            out[j:j + n] = b.wheel_h_b[src - b.c0:src - b.c0 + n]
            j += n
        return out

    def sync_snapshots(self, k: int) -> None:
        """Put steps up to ``k`` into the snapshot buffer (only the last ``snapshot_steps`` are kept)."""
        mon = self.mon
        for j in range(max(self.snap_next, k - mon.snapshot_steps + 1), k + 1):
            mon.snaps_.append([float(self.t_s[j]), self.inputs.measurements(j), None])
        self.snap_next = max(self.snap_next, k + 1)

    def _spent(self, i: int, m: int) -> None:
        now = time.process_time()
        self.cpu[i - self.start:i - self.start + m] = (now - self.tick) / max(m, 1)
        self.tick = now

    def __call__(self, i: int, e: Estimate) -> None:
        """One step the wrapped block replay did step by step (``i`` relative to its start)."""
        k = self.k0 + i
        mon = self.mon
        self.sync_snapshots(k - 1)
        self.snap_next = k + 1
        out = mon._observe(float(self.t_s[k]), self.inputs.measurements(k), self.controls(k), e)
        self.record(k - self.start, out)
        self._spent(k, 1)
        self.k = k + 1
        if out.extra["monitor"]["reinit"]:
            raise _Cut(k + 1)

    def block(self, i0: int, q: np.ndarray, omega: np.ndarray, P: np.ndarray, names: tuple[str, ...],
              used: np.ndarray, rejected: np.ndarray, nis: np.ndarray, innov: np.ndarray, S: np.ndarray,
              weights: np.ndarray | None, rejected_other: dict[str, np.ndarray]) -> None:
        """Steps ``k0 + i0 …`` of the wrapped replay (arguments of ``HistoryRecorder.block``)."""
        mon = self.mon
        k_b = self.k0 + i0
        m = q.shape[0]
        t = self.t_s[k_b:k_b + m]
        code = np.zeros(m, dtype=np.int64)
        vals = np.zeros((m, 8))
        for i, nm in enumerate(DIRECTION_SENSORS):
            if nm in names:
                r = names.index(nm)
                code[used[:, r]] |= (_UNWEIGHTED if weights is None else _WEIGHTED) << (2 * i)
                vals[:, i] = nis[:, r]
                if weights is not None:
                    vals[:, 4 + i] = weights[:, r]
        h_w = self._wheel_h(k_b, m)
        omega = np.ascontiguousarray(omega, dtype=float)
        P = np.ascontiguousarray(P, dtype=float)
        r0 = 0
        while True:
            i1, n_det, status = monitor_block(mon.fs_, mon.ist_, mon.fbuf_, mon.ibuf_, mon.gates_, mon.prm_, t,
                                              code, vals, omega, h_w, P, r0, mon.t_reinit_, mon.holdoff_s)
            mon.n_detect_ += n_det
            r0 = i1
            if status == _FULL:
                mon._grow()
                continue
            if status == 0:
                break
            j = i1 - 1  # the monitor acts at row j
            k = k_b + j
            self.sync_snapshots(k)
            snap = mon._act(mon.snaps_[-1][1], q[j], omega[j], P[j])
            if snap is None:
                continue
            # re-initialised at row j: rows before it as published, row j with the snapshot state
            self._record(k_b, q[:j], omega[:j], P[:j], names, used[:j], rejected[:j], nis[:j], innov[:j], S[:j],
                         None if weights is None else weights[:j], {nm: v[:j] for nm, v in rejected_other.items()})
            mon.n_detect_ -= 1  # counted again in _reinit
            (q_s, w_s, P_s), _ = mon._reinit(float(t[j]), snap, (), False)
            sl = slice(j, j + 1)
            self._record(k, q_s[None].copy(), w_s[None].copy(), P_s[None].copy(), names, used[sl], rejected[sl],
                         nis[sl], innov[sl], S[sl], None if weights is None else weights[sl],
                         {nm: v[sl] for nm, v in rejected_other.items()})
            self.record.reinit[k - self.start] = True
            self.snap_next = k + 1  # the re-initialisation emptied the buffer
            self._spent(k_b, j + 1)
            raise _Cut(k + 1)
        self._record(k_b, q, omega, P, names, used, rejected, nis, innov, S, weights, rejected_other)
        self._spent(k_b, m)

    def _record(self, k: int, *arrays: Any) -> None:
        if arrays[0].shape[0]:
            self.record.block(k - self.start, *arrays)
        self.k = k + arrays[0].shape[0]
