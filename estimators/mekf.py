"""Multiplicative extended Kalman filter (Markley & Crassidis 2014, ch. 6) for ``q_bo`` and the body rate.

Two forms, one class:

* **dynamics form** (no gyro, the thesis preset): reference state ``(q̂_bo, ω̂_bi_b)``, error state
  ``[δθ, δω]`` (body-frame small angle ``q_true = δq(δθ) ⊗ q̂``, then the rate error). The time update uses
  the onboard dynamics model of :mod:`estimators._kernels` (commanded wheel torque, magnetorquer torque with
  the onboard field, gravity gradient, gyroscopic coupling; RK4 for ω, Eq 4.5 closed form for q with the mean
  of the start and end rates) and the analytic F (gravity-gradient, magnetic and gyroscopic Jacobians),
  ``Φ = I + F dt + F² dt²/2``, ``Q_d`` from white torque noise (:func:`estimators._kernels.discrete_q`).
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

Tuning (the defaults; ``docs/estimators.md``): R from the sensors' σ; torque-noise PSD
:data:`TORQUE_PSD_NM2S` for the unmodelled torques (aerodynamic, truth only); gyro noise from the preset.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from estimators import _kernels
from estimators._base import EstimatorBase, check_controls, check_reset, inertia_of, usable_directions
from testbed.interfaces import Controls, Estimate, Measurements

__all__ = ["LOSSES", "MEKF", "TORQUE_PSD_NM2S"]

# White torque-noise PSD (N²·m²·s per axis) standing for the torques the onboard model lacks. Rationale
# (docs/estimators.md): the largest is the aerodynamic torque, RMS σ_N ≈ 1.5e-7 N·m per axis in the thesis
# orbit (≈ 3e-7 N·m magnitude, 7e-7 peak; a designer's flat-plate estimate ρv²·A·l gives the same order),
# varying on the attitude-mode / quarter-orbit scale τ_c ≈ 1,000 s. A first-order Gauss–Markov torque of
# variance σ_N² and time constant τ_c has the low-frequency PSD 2 σ_N² τ_c ≈ 4.5e-11.
TORQUE_PSD_NM2S = 4.5e-11

LOSSES = {"none": _kernels.LOSS_NONE, "huber": _kernels.LOSS_HUBER, "cauchy": _kernels.LOSS_CAUCHY,
          "tukey": _kernels.LOSS_TUKEY}
# Default thresholds on the whitened residual (95% efficiency at the Gaussian; Huber 1964, Holland & Welsch
# 1977), the values Karlgaard & Schaub use for Huber.
DEFAULT_GAMMA = {"none": 0.0, "huber": 1.345, "cauchy": 2.3849, "tukey": 4.685}
MODES = ("auto", "dynamics", "gyro")
_MAX_ROWS = 5  # four direction sensors + the star tracker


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
                 disturbance_sigma_Nm: float = 1.5e-7, backend: str = "numba") -> None:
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
        self.kern_ = _kernels.backend(self.backend)
        self.loss_id_ = LOSSES[self.loss]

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
        self.omega_o_ = 0.0
        self.g_prev_ = np.zeros(3)
        self.Vb_ = np.zeros((_MAX_ROWS, 3))
        self.Vo_ = np.zeros((_MAX_ROWS, 3))
        self.sig_ = np.zeros(_MAX_ROWS)
        self.innov_ = np.zeros((_MAX_ROWS, 3))
        self.S3_ = np.zeros((_MAX_ROWS, 3, 3))
        self.nis_ = np.zeros(_MAX_ROWS)
        self.w_ = np.zeros(_MAX_ROWS)
        self.iters_ = np.zeros(_MAX_ROWS, dtype=np.int64)
        self.star_q_ = np.array([0.0, 0.0, 0.0, 1.0])
        self.A_oi_ = np.eye(3)

    def _start(self, meas: Measurements) -> None:
        has_gyro = meas.gyro_rad_s is not None
        if self.model == "gyro" and not has_gyro:
            raise ValueError("model: 'gyro' needs a rate gyro (meas.gyro_rad_s is None)")
        self.mode_ = 1 if (self.model == "gyro" or (self.model == "auto" and has_gyro)) else 0
        if self.mode_ == 1:
            P = np.zeros((6, 6))
            P[:3, :3] = self.P0_[:3, :3]
            P[3:, 3:] = np.eye(3) * self.gyro_bias_sigma0_rad_s**2
            self.P_ = P
            self.x2_ = np.zeros(3)
            g = meas.gyro_rad_s
            if math.isfinite(g[0]) and math.isfinite(g[1]) and math.isfinite(g[2]):
                self.g_prev_ = np.array(g, dtype=float)
        self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
        self.omega_o_ = float(meas.omega_o_rad_s)

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """Propagate from the previous step to ``meas.t_s`` with ``ctrl`` (held), then update."""
        if not hasattr(self, "q_"):
            raise RuntimeError("MEKF.step: call reset() first")
        check_controls(meas, ctrl)
        if self.mode_ is None:
            self._start(meas)
        dt = meas.t_s - self.t_
        if dt < 0.0:
            raise ValueError(f"meas.t_s: {meas.t_s} is earlier than the previous step's {self.t_}")
        used, rejected = usable_directions(meas)
        g_now = self.g_prev_
        if self.mode_ == 1:
            g = meas.gyro_rad_s
            if g is not None and math.isfinite(g[0]) and math.isfinite(g[1]) and math.isfinite(g[2]):
                g_now = np.array(g, dtype=float)
            else:
                rejected.append("gyro")  # propagate with the last good reading
        n = len(used)
        for i, (_, v_b, v_o, s) in enumerate(used):
            self.Vb_[i] = v_b
            self.Vo_[i] = v_o
            self.sig_[i] = s
        star_on = False
        if meas.star_q_bi is not None and meas.star_valid:
            qs = meas.star_q_bi
            if all(math.isfinite(x) for x in qs) and (qs[0] ** 2 + qs[1] ** 2 + qs[2] ** 2 + qs[3] ** 2) > 0.0:
                star_on = True
                self.star_q_ = np.array(qs, dtype=float) / math.sqrt(float(qs @ qs))
                self.A_oi_ = np.ascontiguousarray(meas.A_oi, dtype=float)
                if not (meas.star_sigma > 0.0 and math.isfinite(meas.star_sigma)):
                    raise ValueError(f"meas.star_sigma: must be finite and > 0, got {meas.star_sigma!r}")
            else:
                rejected.append("star")
        K = self.kern_
        self.q_, self.x2_, self.P_ = K.mekf_step(
            self.q_, self.x2_, self.P_, self.mode_, dt, self.J_, self.Jinv_,
            np.asarray(ctrl.dipole_b, dtype=float), self.B_o_, np.asarray(ctrl.wheel_torque_b, dtype=float),
            np.asarray(ctrl.wheel_h_b, dtype=float), self.omega_o_, self.substeps, float(self.torque_psd_Nm2s),
            float(self.attitude_psd_rad2_s), float(self.disturbance_tau_s or 1.0), float(self.disturbance_sigma_Nm),
            self.g_prev_, g_now, float(self.gyro_sigma_rad_s),
            float(self.gyro_bias_walk_rad_s_sqrt_s), n, self.Vb_, self.Vo_, self.sig_, star_on, self.star_q_,
            self.A_oi_, float(meas.star_sigma), self.loss_id_, self.gamma_, self.max_iter, self.innov_,
            self.S3_, self.nis_, self.w_, self.iters_)
        self.t_ = meas.t_s
        self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
        self.omega_o_ = float(meas.omega_o_rad_s)
        self.g_prev_ = g_now
        return self._estimate(used, star_on, rejected)

    # ------------------------------------------------------------------------------------------ output
    def _estimate(self, used: list, star_on: bool, rejected: list[str]) -> Estimate:
        names = [u[0] for u in used] + (["star"] if star_on else [])
        innovations = {nm: self.innov_[i].copy() for i, nm in enumerate(names)}
        S = {nm: self.S3_[i].copy() for i, nm in enumerate(names)}
        nis = {nm: float(self.nis_[i]) for i, nm in enumerate(names)}
        robust = self.loss_id_ != _kernels.LOSS_NONE
        weights = {nm: float(self.w_[i]) for i, nm in enumerate(names)} if robust else {}
        extra: dict[str, Any] = {"rejected": tuple(rejected), "model": "gyro" if self.mode_ == 1 else "dynamics"}
        if robust:
            extra["iterations"] = {nm: int(self.iters_[i]) for i, nm in enumerate(names)}
        if self.mode_ == 1:
            P6 = self.P_.copy()
            P6[:3, 3:] *= -1.0
            P6[3:, :3] *= -1.0
            P6[3:, 3:] += np.eye(3) * self.gyro_sigma_rad_s**2
            omega = self.g_prev_ - self.x2_
            extra["gyro_bias_rad_s"] = self.x2_.copy()
        else:
            P6 = self.P_[:6, :6].copy()
            omega = self.x2_[:3].copy()
            if self.n_dist_:
                extra["disturbance_torque_Nm"] = self.x2_[3:].copy()
        return Estimate(self.q_.copy(), omega, P6, innovations, S, nis, weights, extra)
