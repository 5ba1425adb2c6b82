"""Multiplicative extended Kalman filter (Markley & Crassidis 2014, ch. 6) for ``q_bo`` and the body rate.

Two forms, one class:

* **dynamics form** (no gyro, the thesis preset): reference state ``(q̂_bo, ω̂_bi_b)``, error state
  ``[δθ, δω]`` (body-frame small angle ``q_true = δq(δθ) ⊗ q̂``, then the rate error). The time update uses
  the onboard dynamics model of :mod:`estimators._kernels` (commanded wheel torque, magnetorquer torque with
  the onboard field, gravity gradient, gyroscopic coupling; RK4 for ω; the quaternion by the closed form of
  Eq 4.5 applied to the inertial attitude ``q_bi = q_bo ⊗ q_oi`` with the mean rate of the step and the
  onboard ``A_oi`` of both ends; the gravity-gradient torque as the mean of its step-start and predicted
  step-end values, :data:`estimators._kernels.KIN_INERTIAL_GG_MEAN`) and the analytic F
  (gravity-gradient, magnetic and gyroscopic Jacobians), ``Φ = I + F dt + F² dt²/2``, ``Q_d`` from white
  torque noise (:func:`estimators._kernels.discrete_q`). With ``disturbance_tau_s`` set, the error state is
  ``[δθ, δω, δτ]`` with a first-order Gauss–Markov body torque τ_d (registry name ``mekf-gm``); the published
  covariance is still the 6×6 marginal.
* **gyro form** (when the telemetry has a rate gyro): error state ``[δθ, δβ]`` with the gyro bias β;
  the gyro replaces the dynamics model (Markley & Crassidis §6.2.2, Farrenkopf's Q).

Measurement updates, sequential in the thesis order (mag, nadir, sun_fine, sun_coarse), each followed by
the multiplicative reset ``q̂ ← δq(δθ) ⊗ q̂`` (Joseph form): per direction sensor ``b = A(q̂) v_o``,
``H = [[b×], 0]`` projected on the tangent plane of ``b`` (2 dof, R = σ² I₂ with σ from ``meas.sigma``);
then the star tracker when present and valid (``q_bo = q_bi ⊗ q_oi⁻¹``, ``q_oi`` of ``meas.A_oi``;
``H = [I₃, 0]``, R = σ_st² I₃, 3 dof). The reset leaves P unchanged (the ``(I − [δθ/2 ×])`` factor is
second order at the per-update corrections seen here, < 0.1°).

The published covariance is the common 6×6 ``[δθ, δω]``. In the gyro form ``δω = −δβ − η_v``, so
``P₆ = [[P_θθ, −P_θβ], [−P_βθ, P_ββ + σ_g² I]]`` and ``ω̂ = g_k − β̂``.

Robust variants (:mod:`estimators.robust_mekf`) reweight each update by IRLS (``loss``).

Replay: ``step`` runs one compiled :func:`estimators._kernels.mekf_step`; ``estimators.run`` uses
:meth:`MEKF.replay_batch` instead, which runs the same kernel over chunks of steps inside one compiled loop
(:func:`estimators._kernels.mekf_replay`) with the same outputs bit for bit (``tests/test_replay.py``).

Tuning (the defaults; ``docs/estimators.md``): R from the sensors' σ; torque-noise PSD
:data:`TORQUE_PSD_NM2S` = :func:`torque_psd_for` (:data:`THESIS_DISTURBANCE_RMS_NM`) for the unmodelled torques
(aerodynamic, truth only), plus the tachometer noise's effect on the gyroscopic torque (exact, state
dependent); optionally a Gauss–Markov disturbance-torque state (``disturbance_tau_s``); gyro noise from the
preset.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from estimators import _kernels
from estimators._base import UPDATE_ORDER, EstimatorBase, check_reset, gravity_gradient_rate_of, inertia_of
from testbed.disturbances import gravity_gradient_rate
from testbed.interfaces import DIRECTION_SENSORS, Controls, Estimate, Measurements
from testbed.replay import ReplayInputs, read_only_copy
from testbed.telemetry import Telemetry

__all__ = ["FILTER_MEMORY_S", "LOSSES", "MEKF", "THESIS_DISTURBANCE_RMS_NM", "TORQUE_PSD_NM2S", "torque_psd_for"]

# Filter memory used to turn a slowly varying unmodelled torque into an equivalent white torque noise: a torque
# bias σ_N held for T_f changes the rate by σ_N T_f / J, as white noise of PSD σ_N² T_f does over T_f.
FILTER_MEMORY_S = 100.0
# RMS per body axis of the torque the onboard model lacks in the thesis orbit: the aerodynamic torque
# (≈ 2e-7 N·m: 1.1e-7 about x, 3.4e-7 about y, ~0 about z over the nominal orbit; a flat-plate estimate
# ρ v² A l at 500 km gives the same order). The field-model (IGRF-10 vs 13) and gravity-gradient-coefficient
# (ω_o² vs μ/r³) torque errors are ≲ 1e-9 N·m.
THESIS_DISTURBANCE_RMS_NM = 2e-7


def torque_psd_for(disturbance_rms_Nm: float, memory_s: float = FILTER_MEMORY_S) -> float:
    """White torque-noise PSD (N²·m²·s) standing for an unmodelled torque of RMS ``disturbance_rms_Nm`` per axis
    that varies slowly compared with the filter memory ``memory_s``: ``σ_N² T_f``."""
    return float(disturbance_rms_Nm) ** 2 * float(memory_s)


# default white torque-noise PSD of the dynamics form: 4e-12 N²·m²·s (docs/estimators.md, "Tuning")
TORQUE_PSD_NM2S = torque_psd_for(THESIS_DISTURBANCE_RMS_NM)

LOSSES = {"none": _kernels.LOSS_NONE, "huber": _kernels.LOSS_HUBER, "cauchy": _kernels.LOSS_CAUCHY,
          "tukey": _kernels.LOSS_TUKEY}
# Default thresholds on the whitened residual (95% efficiency at the Gaussian; Huber 1964, Holland & Welsch
# 1977), the values Karlgaard & Schaub use for Huber.
DEFAULT_GAMMA = {"none": 0.0, "huber": 1.345, "cauchy": 2.3849, "tukey": 4.685}
MODES = ("auto", "dynamics", "gyro")
_ROW_NAMES = (*UPDATE_ORDER, "star")  # kernel rows: the update order (mag, nadir, sun_fine, sun_coarse), then star
_NAN3 = np.full(3, np.nan)
_Q_ID = np.array([0.0, 0.0, 0.0, 1.0])
# stand-ins for a telemetry without gyro or star tracker (read-only like the replay's arrays: one compiled type)
_NO_ROWS3 = read_only_copy(np.zeros((0, 3)))
_NO_ROWS4 = read_only_copy(np.zeros((0, 4)))


def _n_gg(r: float) -> float:
    """The gravity-gradient rate of a finite orbit radius > 0 (:func:`testbed.disturbances.gravity_gradient_rate`,
    the scalar path ``MEKF.step`` takes), else NaN (``MEKF.step`` raises naming ``meas.orbit_radius_m``)."""
    if not (math.isfinite(r) and r > 0.0):
        return math.nan
    try:
        return float(gravity_gradient_rate(r))
    except (ZeroDivisionError, OverflowError, ValueError):
        return math.nan


def _finite3(v: Any) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


class MEKF(EstimatorBase):
    """Multiplicative EKF, dynamics form or gyro form (see the module docstring).

    Parameters
    ----------
    inertia_kg_m2 : array_like (3, 3) or None
        Onboard inertia (kg·m²); ``None``: the thesis spacecraft (``estimators.run`` fills in the
        telemetry's spacecraft).
    torque_psd_Nm2s : float
        White torque-noise PSD per body axis (N²·m²·s), dynamics form.
    attitude_psd_rad2_s : float
        Extra white noise on δθ̇ (rad²/s), dynamics form (0: the torque noise alone).
    substeps : int
        RK4 steps per time step for ω (1 suffices: the gyroscopic time scale is ≫ 1 s).
    model : {"auto", "dynamics", "gyro"}
        ``"auto"``: the gyro form when the first measurement carries a gyro reading, else the dynamics form.
    gyro_sigma_rad_s, gyro_bias_walk_rad_s_sqrt_s, gyro_bias_sigma0_rad_s : float
        Gyro white noise per sample (rad/s), bias random walk (rad/s/√s), initial bias σ per axis (rad/s);
        defaults: the preset gyro (bias uniform in ±1e-3 rad/s → σ = 1e-3/√3).
    loss : {"none", "huber", "cauchy", "tukey"}
        M-estimator of the measurement updates (IRLS); ``"none"``: the Kalman update.
    gamma : float or None
        Threshold of ``loss`` on the whitened residual per degree of freedom (``None``: 1.345 / 2.3849 / 4.685).
    max_iter : int
        IRLS iterations at most.
    backend : {"numba", "python"}
        Compiled kernels or the same source in pure Python (identical results, ~50× slower).
    """

    def __init__(self, inertia_kg_m2: Any = None, torque_psd_Nm2s: float = TORQUE_PSD_NM2S,
                 attitude_psd_rad2_s: float = 0.0, substeps: int = 1, model: str = "auto",
                 gyro_sigma_rad_s: float = 1e-4, gyro_bias_walk_rad_s_sqrt_s: float = 1e-6,
                 gyro_bias_sigma0_rad_s: float = 1e-3 / math.sqrt(3.0), loss: str = "none",
                 gamma: float | None = None, max_iter: int = 10, disturbance_tau_s: float | None = None,
                 disturbance_sigma_Nm: float = 1.5e-7, tachometer_sigma_Nms: float = 1e-6,
                 backend: str = "numba") -> None:
        self.inertia_kg_m2 = inertia_kg_m2
        self.torque_psd_Nm2s = torque_psd_Nm2s
        self.attitude_psd_rad2_s = attitude_psd_rad2_s
        self.substeps = substeps
        self.model = model
        self.gyro_sigma_rad_s = gyro_sigma_rad_s
        self.gyro_bias_walk_rad_s_sqrt_s = gyro_bias_walk_rad_s_sqrt_s
        self.gyro_bias_sigma0_rad_s = gyro_bias_sigma0_rad_s
        self.loss = loss
        self.gamma = gamma
        self.max_iter = max_iter
        self.disturbance_tau_s = disturbance_tau_s
        self.disturbance_sigma_Nm = disturbance_sigma_Nm
        self.tachometer_sigma_Nms = tachometer_sigma_Nms
        self.backend = backend

    # ------------------------------------------------------------------------------------------ config
    def _validate(self) -> None:
        self.J_ = inertia_of(self.inertia_kg_m2)
        self.Jinv_ = np.linalg.inv(self.J_)
        for name in ("torque_psd_Nm2s", "attitude_psd_rad2_s", "gyro_sigma_rad_s",
                     "gyro_bias_walk_rad_s_sqrt_s", "gyro_bias_sigma0_rad_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if self.gyro_bias_sigma0_rad_s <= 0.0:
            raise ValueError("gyro_bias_sigma0_rad_s: must be > 0")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps: must be an integer >= 1, got {self.substeps!r}")
        if self.model not in MODES:
            raise ValueError(f"model: must be one of {MODES}, got {self.model!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss: must be one of {tuple(LOSSES)}, got {self.loss!r}")
        g = DEFAULT_GAMMA[self.loss] if self.gamma is None else self.gamma
        if self.loss != "none" and not (isinstance(g, int | float) and math.isfinite(g) and g > 0.0):
            raise ValueError(f"gamma: must be a finite number > 0, got {self.gamma!r}")
        self.gamma_ = float(g)
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"max_iter: must be an integer >= 1, got {self.max_iter!r}")
        if self.disturbance_tau_s is not None and not (
                isinstance(self.disturbance_tau_s, int | float) and math.isfinite(self.disturbance_tau_s)
                and self.disturbance_tau_s > 0.0):
            raise ValueError(f"disturbance_tau_s: must be None or a finite number > 0, got {self.disturbance_tau_s!r}")
        for name in ("disturbance_sigma_Nm", "tachometer_sigma_Nms"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if self.disturbance_tau_s is not None and self.disturbance_sigma_Nm <= 0.0:
            raise ValueError("disturbance_sigma_Nm: must be > 0 with a disturbance state")
        if self.backend not in ("numba", "python"):
            raise ValueError(f"backend: must be 'numba' or 'python', got {self.backend!r}")
        self.kern_ = _kernels.backend(self.backend)
        self.loss_id_ = LOSSES[self.loss]
        self.torque_psd_ = float(self.torque_psd_Nm2s)
        self.attitude_psd_ = float(self.attitude_psd_rad2_s)
        self.tau_c_ = float(self.disturbance_tau_s or 1.0)
        self.tau_sigma_ = float(self.disturbance_sigma_Nm)
        self.tach_sigma_ = float(self.tachometer_sigma_Nms)
        self.gyro_sigma_ = float(self.gyro_sigma_rad_s)
        self.gyro_walk_ = float(self.gyro_bias_walk_rad_s_sqrt_s)
        self.prm_ = np.array([self.torque_psd_, self.attitude_psd_, self.tau_c_, self.tau_sigma_, self.tach_sigma_,
                              self.gyro_sigma_, self.gyro_walk_, self.gamma_])

    # ------------------------------------------------------------------------------------------ protocol
    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        """Initialise at time ``t_s`` (s) with ``q_bo`` (4,), ``omega_bi_b`` (3,, rad/s) and the common
        6×6 covariance ``P0`` of ``[δθ, δω]`` (rad², rad²/s²). The form (dynamics or gyro) is chosen at the
        first step; in the gyro form ``omega_bi_b`` is not used and the bias starts at 0 with σ
        ``gyro_bias_sigma0_rad_s``."""
        self._validate()
        self.t_, self.q_, self.omega0_, self.P0_ = check_reset(t_s, q_bo, omega_bi_b, P0)
        self.mode_: int | None = None
        self.x2_ = self.omega0_.copy()
        self.P_ = self.P0_.copy()
        self.n_dist_ = 0 if self.disturbance_tau_s is None else 3
        if self.n_dist_:
            P = np.zeros((9, 9))
            P[:6, :6] = self.P0_
            P[6:, 6:] = np.eye(3) * self.disturbance_sigma_Nm**2
            self.P_ = P
            self.x2_ = np.concatenate([self.omega0_, np.zeros(3)])
        self.B_o_ = np.zeros(3)
        self.n_gg_ = 0.0  # gravity-gradient rate sqrt(μ/r³) of the previous step (rad/s)
        self.g_prev_ = np.zeros(3)
        self.A_oi_ = np.eye(3)  # onboard EIC -> ORC of the previous step

    def _start(self, meas: Measurements) -> None:
        has_gyro = meas.gyro_rad_s is not None
        if self.model == "gyro" and not has_gyro:
            raise ValueError("model: 'gyro' needs a rate gyro (meas.gyro_rad_s is None)")
        self.mode_ = 1 if (self.model == "gyro" or (self.model == "auto" and has_gyro)) else 0
        self.iprm_ = np.array([self.mode_, self.substeps, self.loss_id_, self.max_iter], dtype=np.int64)
        if self.mode_ == 1:
            P = np.zeros((6, 6))
            P[:3, :3] = self.P0_[:3, :3]
            P[3:, 3:] = np.eye(3) * self.gyro_bias_sigma0_rad_s**2
            self.P_ = P
            self.x2_ = np.zeros(3)
            g = meas.gyro_rad_s
            if math.isfinite(g[0]) and math.isfinite(g[1]) and math.isfinite(g[2]):
                self.g_prev_ = np.array(g, dtype=float)
        self.B_o_ = meas.mag_ref_o_T
        self.n_gg_ = gravity_gradient_rate_of(meas)
        self.A_oi_ = meas.A_oi

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """Propagate from the previous step to ``meas.t_s`` with ``ctrl`` (held), then update.

        Bad input (``estimators._base``): a valid-flagged non-finite or zero measurement is left out and named
        in ``extra["rejected"]``; a non-finite onboard model input raises ``ValueError`` naming it.
        """
        if not hasattr(self, "q_"):
            raise RuntimeError("MEKF.step: call reset() first")
        if self.mode_ is None:
            self._start(meas)
        t = meas.t_s
        dt = t - self.t_
        if not dt >= 0.0:
            raise ValueError(f"meas.t_s: {t!r} is not finite or earlier than the previous step's {self.t_}")
        rejected = []
        g_now = self.g_prev_
        if self.mode_ == 1:
            g = meas.gyro_rad_s
            if g is not None and _finite3(g):
                g_now = g
            else:
                rejected.append("gyro")  # propagate with the last good reading
        vb, vo, ok, sg = meas.vectors_b, meas.refs_o, meas.valid, meas.sigma
        star_on = meas.star_q_bi is not None and bool(meas.star_valid)
        q_star = meas.star_q_bi if star_on else _Q_ID
        n_gg = gravity_gradient_rate_of(meas)
        (q, x2, P, bad, status, innov, S3, nis, wts, iters) = self.kern_.mekf_step(
            self.q_, self.x2_, self.P_, self.iprm_, self.prm_, self.J_, self.Jinv_, dt, ctrl.dipole_b, self.B_o_,
            ctrl.wheel_torque_b, ctrl.wheel_h_b, self.n_gg_, self.A_oi_, meas.A_oi, self.g_prev_, g_now,
            meas.mag_ref_o_T, n_gg,
            ok.get("mag", False), vb.get("mag", _NAN3), vo.get("mag", _NAN3), float(sg.get("mag", 0.0)),
            ok.get("nadir", False), vb.get("nadir", _NAN3), vo.get("nadir", _NAN3), float(sg.get("nadir", 0.0)),
            ok.get("sun_fine", False), vb.get("sun_fine", _NAN3), vo.get("sun_fine", _NAN3),
            float(sg.get("sun_fine", 0.0)), ok.get("sun_coarse", False), vb.get("sun_coarse", _NAN3),
            vo.get("sun_coarse", _NAN3), float(sg.get("sun_coarse", 0.0)), star_on, q_star,
            float(meas.star_sigma))
        if bad:
            raise ValueError(f"{_kernels.INPUT_NAMES[bad]}: must be finite (and > 0 for a σ)")
        names = []
        rows = []
        for i in range(5):
            st = status[i]
            if st == _kernels.ROW_USED:
                names.append(_ROW_NAMES[i])
                rows.append(i)
            elif st == _kernels.ROW_REJECTED:
                rejected.append(_ROW_NAMES[i])
            elif st == _kernels.ROW_BAD_REFERENCE:
                raise ValueError(f"meas.refs_o[{_ROW_NAMES[i]!r}]: reference vector must be finite and non-zero")
            elif st == _kernels.ROW_BAD_SIGMA:
                raise ValueError(f"meas.sigma[{_ROW_NAMES[i]!r}]: must be finite and > 0")
        if not math.isfinite(q[0] + q[1] + q[2] + q[3] + P[0, 0] + P[2, 2] + P[4, 4]):
            raise FloatingPointError(f"MEKF: non-finite state after step {k} (diverged or bad input)")
        self.q_, self.x2_, self.P_ = q, x2, P
        self.t_ = t
        self.B_o_ = meas.mag_ref_o_T
        self.n_gg_ = n_gg
        self.A_oi_ = meas.A_oi
        self.g_prev_ = g_now
        return self._estimate(names, rows, innov, S3, nis, wts, iters, rejected)

    # ------------------------------------------------------------------------------------------ batch replay
    def replay_batch(self, telemetry: Telemetry, start: int, stop: int, record: Any) -> np.ndarray | None:
        """Replay steps ``start … stop − 1`` of ``telemetry`` in compiled blocks (``estimators.run``'s fast path).

        The same as calling :meth:`step` on every step of :func:`testbed.replay.replay` (the same kernel,
        :func:`estimators._kernels.mekf_step`, with the same inputs: bit-identical outputs, tested), but one
        call of :func:`estimators._kernels.mekf_replay` per chunk of :class:`testbed.replay.ReplayInputs`
        writes the published outputs into preallocated arrays, and ``record.block`` (the
        :class:`estimators.run.HistoryRecorder`) copies them: no per-step ``Measurements``, ``Estimate`` or
        dict. A step at which :meth:`step` would raise (bad input, divergence) is repeated with :meth:`step`,
        which raises the error naming the field.

        Parameters
        ----------
        telemetry : Telemetry
        start, stop : int
            Step range (``stop`` exclusive); the estimator has been ``reset`` at step ``start``.
        record : HistoryRecorder
            ``record(i, Estimate)`` and ``record.block(i0, …)`` (``i = k − start``).

        Returns
        -------
        cpu_s : ndarray (stop − start,) or None
            Process CPU time per step (each block's kernel time spread evenly over its steps); ``None`` if
            this instance cannot replay in blocks (a subclass with its own ``step`` or ``_estimate``, e.g.
            the adaptive MEKF): the caller then replays step by step.
        """
        cls = type(self)
        if cls.step is not MEKF.step or cls._estimate is not MEKF._estimate or cls._start is not MEKF._start:
            return None
        if not hasattr(self, "q_"):
            raise RuntimeError("MEKF.step: call reset() first")
        n = max(stop - start, 0)
        cpu = np.zeros(n)
        if n == 0:
            return cpu
        inputs = ReplayInputs(telemetry, start, stop, chunk=ReplayInputs.CHUNK)
        if self.mode_ is None:
            self._start(inputs.measurements(start))
        ctrl = inputs.initial_controls()
        prev = (np.array(ctrl.wheel_torque_b, dtype=float), np.array(ctrl.dipole_b, dtype=float),
                np.array(ctrl.wheel_h_b, dtype=float))
        sig = inputs.sigma
        sig4 = np.array([float(sig.get(nm, 0.0)) for nm in UPDATE_ORDER])
        star_sigma = float(inputs.star_sigma)
        gyro_s2 = self.gyro_sigma_**2
        B_o = np.array(self.B_o_, dtype=float)
        A_oi0 = np.array(self.A_oi_, dtype=float)
        g_prev = np.array(self.g_prev_, dtype=float)
        robust = self.loss_id_ != _kernels.LOSS_NONE
        clock = time.process_time
        k = start
        cols = [DIRECTION_SENSORS.index(nm) for nm in UPDATE_ORDER]
        while k < stop:
            b = inputs.block(k)
            i0, i1 = k - b.c0, min(b.c1, stop) - b.c0
            m = i1 - i0
            ctrl3 = []
            for c, arr in zip(prev, (b.wheel_torque_b, b.dipole_b, b.wheel_h_b), strict=True):
                x = np.empty((m, 3))  # step k receives the commands of step k − 1
                x[0] = c
                x[1:] = arr[i0:i1 - 1]
                ctrl3.append(x)
            sl = slice(i0, i1)
            ngg = np.array([_n_gg(r) for r in b.orbit_radius_m[sl].tolist()])
            vecs = []
            for nm in UPDATE_ORDER:
                vecs += [b.vectors_b[nm][sl], b.refs_o[nm][sl]]
            out = (np.empty((m, 4)), np.empty((m, 3)), np.empty((m, 6, 6)), np.zeros((m, 5), dtype=np.int64),
                   np.empty((m, 5, 3)), np.empty((m, 5, 3, 3)), np.empty((m, 5)), np.empty((m, 5)),
                   np.zeros(m, dtype=bool))
            star_on = b.star_q_bi is not None
            t0 = clock()
            done, q, x2, P, t_prev, n_gg = self.kern_.mekf_replay(
                self.q_, self.x2_, self.P_, self.iprm_, self.prm_, self.J_, self.Jinv_, float(self.t_), B_o,
                float(self.n_gg_), A_oi0, g_prev, sig4, star_sigma, gyro_s2, b.t_s[sl], ngg, b.mag_ref_o_T[sl],
                b.A_oi[sl], *ctrl3, np.ascontiguousarray(b.valid[sl][:, cols]), *vecs,
                b.gyro_rad_s[sl] if b.gyro_rad_s is not None else _NO_ROWS3, star_on,
                b.star_q_bi[sl] if star_on else _NO_ROWS4, b.star_valid[sl], *out)
            dt_cpu = clock() - t0
            if done:
                self.q_, self.x2_, self.P_, self.t_, self.n_gg_ = q, x2, P, t_prev, n_gg
                last = i0 + done - 1
                self.B_o_ = b.mag_ref_o_T[last]
                self.A_oi_ = b.A_oi[last]
                self.g_prev_ = g_prev.copy()
                cpu[k - start:k - start + done] = dt_cpu / done
                record.block(k - start, out[0][:done], out[1][:done], out[2][:done], _ROW_NAMES,
                             out[3][:done] == _kernels.ROW_USED, out[3][:done] == _kernels.ROW_REJECTED,
                             out[6][:done], out[4][:done], out[5][:done], out[7][:done] if robust else None,
                             {"gyro": out[8][:done]} if self.mode_ == 1 else {})
            k += done
            if done < m:  # MEKF.step raises here (if not, this one step is recorded and the blocks resume)
                i = i0 + done
                t0 = clock()
                e = self.step(k, inputs.measurements(k), Controls(ctrl3[0][done], ctrl3[1][done], ctrl3[2][done]))
                cpu[k - start] = clock() - t0
                record(k - start, e)
                B_o = np.array(self.B_o_, dtype=float)
                A_oi0 = np.array(self.A_oi_, dtype=float)
                g_prev = np.array(self.g_prev_, dtype=float)
                k += 1
            else:
                i = i1 - 1
            prev = (b.wheel_torque_b[i], b.dipole_b[i], b.wheel_h_b[i])  # the commands step k receives
        return cpu

    # ------------------------------------------------------------------------------------------ output
    def _estimate(self, names: list[str], rows: list[int], innov: np.ndarray, S3: np.ndarray, nis: np.ndarray,
                  wts: np.ndarray, iters: np.ndarray, rejected: list[str]) -> Estimate:
        robust = self.loss_id_ != _kernels.LOSS_NONE
        extra: dict[str, Any] = {"rejected": tuple(rejected), "model": "gyro" if self.mode_ == 1 else "dynamics"}
        if robust:
            extra["iterations"] = {nm: int(iters[i]) for nm, i in zip(names, rows, strict=True)}
        if self.mode_ == 1:
            P6 = self.P_.copy()
            P6[:3, 3:] *= -1.0
            P6[3:, :3] *= -1.0
            P6[3:, 3:] += np.eye(3) * self.gyro_sigma_**2
            omega = self.g_prev_ - self.x2_
            extra["gyro_bias_rad_s"] = self.x2_.copy()
        else:
            P6 = self.P_[:6, :6].copy()
            omega = self.x2_[:3].copy()
            if self.n_dist_:
                extra["disturbance_torque_Nm"] = self.x2_[3:].copy()
        inn, S, ni, w = {}, {}, {}, {}
        for nm, i in zip(names, rows, strict=True):
            inn[nm] = innov[i]
            S[nm] = S3[i]
            ni[nm] = float(nis[i])
            if robust:
                w[nm] = float(wts[i])
        return Estimate(self.q_.copy(), omega, P6, inn, S, ni, w, extra)
