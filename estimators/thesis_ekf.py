"""The thesis EKF (Louw 2022, §4.2.1, Eq 4.2–4.12) on ``filterpy.kalman.ExtendedKalmanFilter``.

**State order** ``x = [q_bo (4, scalar last), ω_bi_b (3, rad/s)]`` (thesis Eq 4.4; the author's code used
``[ω, q]``, so its ``Q = diag(8.89e-8 ×3, 7.4e-7 ×4)`` becomes ``diag(7.4e-7 ×4, 8.89e-8 ×3)`` here). The
quaternion is additive and renormalised after every update (P is left as it is, as in the thesis).

Model update (SCENARIO.md "Thesis EKF", with the errata fixed):

* ω by **true RK4** (``substeps`` = I = 10 of Algorithm 4.2) of the Euler equation
  ``J ω̇ = m × (A(q̂) B_o) − N_w + 3ω_o² (n̂ × J n̂) − ω × (J ω + h_w)``, ``n̂ = A(q̂) e₃``, with the commanded
  dipole and wheel torque of the step (``Controls``), the onboard field ``meas.mag_ref_o_T`` and orbit rate
  of the step start, all held over the step, and ``h_w(t) = h_w + N_w t`` (Algorithm 4.2 as printed adds k
  to a fixed derivative and is not RK4);
* q by the closed form of Eq 4.5 with ``ω_bo = ω⁻_k − A(q̂)[0, −ω_o, 0]`` (the end-of-step rate, as printed);
* ``P⁻ = Φ P Φᵀ + Q`` with ``Φ ≈ I + Ts F + Ts² F²/2`` (Eq 4.12; the author's code added Ts³F³/3) and the
  analytic ``F = ∂f/∂x`` of :func:`estimators._kernels.thesis_F` (Eq 4.7 prints no Q; the tuning has one).

Measurement update: per valid direction sensor, sequentially in the thesis order mag, nadir, sun_fine,
sun_coarse, ``h(x) = A(q) v_o`` (Eq 4.8), ``H = [∂(A(q) v_o)/∂q, 0]``, Joseph form (Eq 4.11). filterpy's own
``update`` forms ``inv(S)``; the subclass :class:`_JosephEKF` keeps its attributes but solves with S instead.
NIS is the full-sphere one with 2 dof (:func:`estimators._kernels.direction_nis`; the update itself keeps the
thesis's additive ``e = v − A(q̂) v_o``).

Tunings (``tuning``):

* ``"thesis"``: ``P0 = I₇`` (the ``P0`` given to ``reset`` is ignored), ``Q = diag(7.4e-7 ×4, 8.89e-8 ×3)``,
  ``R = 0.5 I₃`` per vector sensor (SCENARIO.md).
* ``"matched"``: R = σ² I₃ from ``meas.sigma``; Q from the same physical noise model as the MEKF (white
  torque noise of PSD ``torque_psd_Nm2s`` and the tachometer noise, discretised with this filter's own F),
  mapped to the quaternion with ``δq = ½ Ξ(q̂) δθ``; P0 the given 6×6 mapped the same way. Both add a small
  variance ``NORM_VAR`` along ``q̂`` (the norm direction, which the renormalisation removes) to keep P₇
  positive definite.

Published covariance: the common 6×6 of ``[δθ, δω]`` (body-frame small angle, ``q_true = δq(δθ) ⊗ q̂``)
``P₆ = T P₇ Tᵀ``, ``T = blockdiag(2 Ξ(q̂)ᵀ, I₃)``, from ``δθ ≈ 2 Ξ(q̂)ᵀ δq`` (the vector part of
``δq ⊗ q̂⁻¹``; :func:`covariance_map`).

Where the arithmetic runs: filterpy's ``predict`` forms ``P⁻ = Φ P Φᵀ + Q``; the model functions it is given
are numba kernels of :mod:`estimators._kernels`, one call each per step — :func:`~estimators._kernels.thesis_model`
(the mean, Φ and Q; under ``propagation="author"`` with :func:`~estimators._kernels.author_propagate`),
:func:`~estimators._kernels.thesis_update` / :func:`~estimators._kernels.author_update` (one direction update with
h, H, the renormalisation and the NIS) and :func:`~estimators._kernels.thesis_publish` (q, ω, P₆, the divergence
check). The outputs are bit for bit those of the former numpy implementation (tests/test_thesis_ekf_speed.py).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from estimators import _kernels
from estimators._base import EstimatorBase, check_controls, check_reset, inertia_of, usable_directions
from estimators.mekf import TORQUE_PSD_NM2S
from testbed.interfaces import Controls, Estimate, Measurements

__all__ = ["AUTHOR_OPTIONS", "THESIS_Q_DIAG", "THESIS_R_VAR", "TUNINGS", "ThesisEKF", "author_propagate",
           "covariance_map"]

THESIS_Q_DIAG = (7.4e-7,) * 4 + (8.89e-8,) * 3  # SCENARIO.md, mapped to the state order [q, ω]
THESIS_R_VAR = 0.5  # R = 0.5 I3 per vector sensor
TUNINGS = ("thesis", "matched")
PROPAGATIONS = ("rk4", "author")  # true RK4 + Eq 4.5 closed form | the author's code (author_propagate)
PHIS = ("taylor2", "author3")  # Φ = I + TF + T²F²/2 (Eq 4.12) | + T³F³/3 (the author's code)
UPDATES = ("chained", "last-valid")  # sequential updates chain | restart from the prior (the author's code)
OUTPUTS = ("posterior", "prior")  # what Estimate.q_bo / P publish
# within propagation="author": ω by Algorithm 4.2 as printed or by true RK4; the wheel momentum integrated by the
# filter from the commanded torque and clipped (the author's code) or the tachometer's at each step start
INTEGRATORS = ("algorithm-4.2", "rk4")
WHEEL_MOMENTA = ("internal", "measured")
AUTHOR_WHEEL_H_MAX_NMS = 0.06  # the author's EKF clips its own wheel momentum (propagation="author")
AUTHOR_RATE_MAX_RAD_S = math.radians(2.0)  # the author's angularSatelliteMax
# The author's documented EKF behaviour as options of this filter (registered as "ekf-author")
AUTHOR_OPTIONS: dict[str, Any] = {"tuning": "thesis", "propagation": "author", "phi": "author3",
                                  "updates": "last-valid", "output": "prior", "normalise_measurements": False}
NORM_VAR = 1e-12  # variance along q̂ added in the matched tuning (the norm direction; see the module docstring)
_ZERO3 = np.zeros(3)


def covariance_map(q: np.ndarray) -> np.ndarray:
    """``T`` (6, 7) mapping ``[δq, δω]`` to ``[δθ, δω]``: ``δθ = 2 Ξ(q̂)ᵀ δq`` for ``q_true = q̂ + δq``
    (:func:`estimators._kernels.thesis_error_map`); the published covariance is ``T P₇ Tᵀ``."""
    return _kernels.thesis_error_map(np.ascontiguousarray(q, dtype=float))


class _JosephEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the model update of the thesis and a Joseph update that solves with S.

    ``predict(u)`` is filterpy's (``P⁻ = F P Fᵀ + Q``, ``x_prior``, ``P_prior``) with ``F`` = Φ and ``Q`` set by
    the caller from :func:`estimators._kernels.thesis_model`, whose mean ``x⁻`` (7,) is ``u``: ``predict_x``
    takes it as the new state (filterpy's hook for a model that computes the next state itself).
    ``update`` matches filterpy's signature and attributes (``y``, ``S``, ``K``, ``x_post``, ``P_post``) but
    computes ``K = P Hᵀ S⁻¹`` by a Cholesky solve (:func:`estimators._kernels.joseph_update`; ``SI`` is not
    formed); :meth:`update_direction` is the same update of one direction sensor with ``h(x)``, ``H(x)``, the
    renormalisation and the NIS in one kernel call (:func:`estimators._kernels.thesis_update`). ``kern``
    selects the backend of the kernels.
    """

    kern: Any = _kernels

    def predict_x(self, u: Any = 0) -> None:
        self.x = u

    def update(self, z: np.ndarray, HJacobian: Any, Hx: Any, R: Any = None, args: tuple = (),
               hx_args: tuple = (), residual: Any = np.subtract) -> None:
        if R is None:
            R = self.R
        H = HJacobian(self.x, *args)
        hx = Hx(self.x, *hx_args)
        if residual is not np.subtract:
            z = hx + residual(z, hx)  # the kernel forms z − h(x)
        self.x, self.P, self.y, self.S, self.K = self.kern.joseph_update(self.x, self.P, z, H, hx, R)
        self.z = np.array(z, copy=True)
        self._log_likelihood = None
        self._likelihood = None
        self._mahalanobis = None
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()

    def update_direction(self, v_b: np.ndarray, v_o: np.ndarray, r_var: float) -> float:
        """Update with one direction sensor (unit ``v_b`` measured in body, unit ``v_o`` reference in ORC,
        ``R = r_var I₃``); q renormalised after it. Returns its NIS (the attributes as :meth:`update`)."""
        self.x, self.P, self.y, self.S, self.K, nis = self.kern.thesis_update(self.x, self.P, v_b, v_o, r_var,
                                                                              True)
        # x and P are new arrays at every update and predict (never written in place): no copies needed
        self.z = v_b
        self._log_likelihood = None
        self._likelihood = None
        self._mahalanobis = None
        self.x_post = self.x
        self.P_post = self.P
        return nis


class ThesisEKF(EstimatorBase):
    """The thesis's 7-state additive EKF (see the module docstring).

    Parameters
    ----------
    tuning : {"thesis", "matched"}
    inertia_kg_m2 : array_like (3, 3) or None
        Onboard inertia (kg·m²); ``None``: the thesis spacecraft.
    substeps : int
        RK4 iterations per step (Algorithm 4.2: 10).
    torque_psd_Nm2s, tachometer_sigma_Nms : float
        Noise model of the ``matched`` tuning (see :mod:`estimators.mekf`).
    backend : {"numba", "python"}
        Kernels of the model functions.
    """

    def __init__(self, tuning: str = "thesis", inertia_kg_m2: Any = None, substeps: int = 10,
                 torque_psd_Nm2s: float = TORQUE_PSD_NM2S, tachometer_sigma_Nms: float = 1e-6,
                 backend: str = "numba", propagation: str = "rk4", phi: str = "taylor2",
                 updates: str = "chained", output: str = "posterior", normalise_measurements: bool = True,
                 wheel_h_max_Nms: float = AUTHOR_WHEEL_H_MAX_NMS,
                 rate_max_rad_s: float = AUTHOR_RATE_MAX_RAD_S, r_from_sigma: bool = False,
                 omega_integrator: str = "algorithm-4.2", wheel_momentum: str = "internal") -> None:
        self.tuning = tuning
        self.inertia_kg_m2 = inertia_kg_m2
        self.substeps = substeps
        self.torque_psd_Nm2s = torque_psd_Nm2s
        self.tachometer_sigma_Nms = tachometer_sigma_Nms
        self.backend = backend
        self.propagation = propagation
        self.phi = phi
        self.updates = updates
        self.output = output
        self.normalise_measurements = normalise_measurements
        self.wheel_h_max_Nms = wheel_h_max_Nms
        self.rate_max_rad_s = rate_max_rad_s
        self.r_from_sigma = r_from_sigma
        self.omega_integrator = omega_integrator
        self.wheel_momentum = wheel_momentum

    def _validate(self) -> None:
        if self.tuning not in TUNINGS:
            raise ValueError(f"tuning: must be one of {TUNINGS}, got {self.tuning!r}")
        self.J_ = inertia_of(self.inertia_kg_m2)
        self.Jinv_ = np.linalg.inv(self.J_)
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps: must be an integer >= 1, got {self.substeps!r}")
        for name in ("torque_psd_Nm2s", "tachometer_sigma_Nms"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if self.backend not in ("numba", "python"):
            raise ValueError(f"backend: must be 'numba' or 'python', got {self.backend!r}")
        for name, allowed in (("propagation", PROPAGATIONS), ("phi", PHIS), ("updates", UPDATES),
                              ("output", OUTPUTS), ("omega_integrator", INTEGRATORS),
                              ("wheel_momentum", WHEEL_MOMENTA)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("normalise_measurements", "r_from_sigma"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: must be a bool, got {getattr(self, name)!r}")
        for name in ("wheel_h_max_Nms", "rate_max_rad_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0.0):
                raise ValueError(f"{name}: must be a number > 0, got {v!r}")
        self.kern_ = _kernels.backend(self.backend)
        iprm = np.zeros(5, dtype=np.int64)
        iprm[_kernels.THESIS_I_SUBSTEPS] = self.substeps
        iprm[_kernels.THESIS_I_PROPAGATION] = (_kernels.THESIS_PROP_AUTHOR if self.propagation == "author"
                                               else _kernels.THESIS_PROP_RK4)
        iprm[_kernels.THESIS_I_PHI3] = self.phi == "author3"
        iprm[_kernels.THESIS_I_MATCHED] = self.tuning == "matched"
        iprm[_kernels.THESIS_I_TRUE_RK4] = self.omega_integrator == "rk4"
        prm = np.zeros(5)
        prm[_kernels.THESIS_P_TORQUE_PSD] = self.torque_psd_Nm2s
        prm[_kernels.THESIS_P_TACH_SIGMA] = self.tachometer_sigma_Nms
        prm[_kernels.THESIS_P_H_MAX] = self.wheel_h_max_Nms
        prm[_kernels.THESIS_P_RATE_MAX] = self.rate_max_rad_s
        prm[_kernels.THESIS_P_NORM_VAR] = NORM_VAR
        self.iprm_, self.prm_ = iprm, prm
        self.r_matched_ = self.tuning == "matched" or self.r_from_sigma
        self.default_ = (self.propagation, self.phi, self.updates, self.output, self.normalise_measurements) == \
            ("rk4", "taylor2", "chained", "posterior", True)

    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        """Initialise at ``t_s`` with ``q_bo`` (4,), ``omega_bi_b`` (3,) and the common 6×6 ``P0`` (used by the
        ``matched`` tuning only; the ``thesis`` tuning starts from ``P0 = I₇``)."""
        self._validate()
        t, q, w, P6 = check_reset(t_s, q_bo, omega_bi_b, P0)
        kf = _JosephEKF(dim_x=7, dim_z=3)
        kf.kern = self.kern_
        kf.x = np.concatenate([q, w])
        kf.Q = np.diag(THESIS_Q_DIAG)  # replaced at every step by the matched tuning's
        if self.tuning == "thesis":
            kf.P = np.eye(7)
        else:
            kf.P = self.kern_.thesis_map_in(q, P6, NORM_VAR)
        kf.x_prior = kf.x.copy()
        kf.P_prior = kf.P.copy()
        kf.x_post = kf.x.copy()
        kf.P_post = kf.P.copy()
        self.kf_ = kf
        self.t_ = t
        self.B_o_ = None
        self.omega_o_ = 0.0
        self.h_ = None  # the author propagation's own wheel momentum (set at the first step)
        self.first_ = True

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """Model update from the previous step to ``meas.t_s`` (controls held), then sequential updates."""
        if not hasattr(self, "kf_"):
            raise RuntimeError("ThesisEKF.step: call reset() first")
        check_controls(meas, ctrl)
        if not self.default_ or ctrl.magnetic_torque_b is not None:
            return self._step_options(k, meas, ctrl)
        kern = self.kern_
        kf = self.kf_
        dt = meas.t_s - self.t_
        if not dt >= 0.0:
            raise ValueError(f"meas.t_s: {meas.t_s!r} is not finite or earlier than the previous step's {self.t_}")
        used, rejected = usable_directions(meas)
        if self.B_o_ is None:  # first step after reset: hold this step's onboard field and orbit rate
            self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
            self.omega_o_ = float(meas.omega_o_rad_s)
        if dt > 0.0:  # Φ, Q and the mean x⁻ in one kernel call; P⁻ = Φ P Φᵀ + Q by filterpy's predict
            x1, kf.F, kf.Q, _ = kern.thesis_model(
                kf.x, dt, self.J_, self.Jinv_, _vec3(ctrl.dipole_b), self.B_o_, _vec3(ctrl.wheel_torque_b),
                _vec3(ctrl.wheel_h_b), self.omega_o_, _ZERO3, False, _ZERO3, self.iprm_, self.prm_, kf.Q)
            kf.predict(u=x1)
        innovations, S, nis = {}, {}, {}
        for name, v_b, v_o, sigma in used:
            nis[name] = kf.update_direction(v_b, v_o, self._r_var(sigma))
            innovations[name] = kf.y
            S[name] = kf.S
        q, w, P6, finite = kern.thesis_publish(kf.x, kf.P)
        if not finite:
            raise FloatingPointError(f"ThesisEKF: non-finite state after step {k} (diverged or bad input)")
        self.t_ = meas.t_s
        self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
        self.omega_o_ = float(meas.omega_o_rad_s)
        return Estimate(q, w, P6, innovations, S, nis, {}, {"rejected": tuple(rejected), "P7": kf.P})

    # ------------------------------------------------------------------------ the author-behaviour options
    def _r_var(self, sigma: float) -> float:
        """R/I₃ of a direction sensor: 0.5 (thesis tuning) or σ² (matched tuning or ``r_from_sigma``)."""
        return sigma * sigma if self.r_matched_ else THESIS_R_VAR

    def _propagate(self, x: np.ndarray, P: np.ndarray, dt: float, ctrl: Controls) -> tuple[np.ndarray, np.ndarray]:
        """Model update of ``x = [q, ω]`` and ``P`` over ``dt`` under the ``propagation`` and ``phi`` options."""
        tau_given = ctrl.magnetic_torque_b is not None
        tau_m = _vec3(ctrl.magnetic_torque_b) if tau_given else _ZERO3
        dip = _ZERO3 if tau_given else _vec3(ctrl.dipole_b)
        if self.propagation == "author" and self.wheel_momentum == "measured":
            self.h_ = _vec3(ctrl.wheel_h_b)
        x1, Phi, Q, h1 = self.kern_.thesis_model(
            x, dt, self.J_, self.Jinv_, dip, self.B_o_, _vec3(ctrl.wheel_torque_b), _vec3(ctrl.wheel_h_b),
            self.omega_o_, tau_m, tau_given, self.h_, self.iprm_, self.prm_, self.kf_.Q)
        if self.propagation == "author":
            self.h_ = h1
        return x1, Phi @ P @ Phi.T + Q

    def _update(self, x: np.ndarray, P: np.ndarray, v_b: np.ndarray, v_o: np.ndarray, sigma: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """One direction update (Eq 4.9–4.11): ``(x⁺, P⁺, y, S, NIS)``; q renormalised without a sign flip.

        Under ``propagation="author"`` the author's update (:func:`estimators._kernels.author_update`: the Joseph
        form with H re-evaluated at the updated, not yet normalised q); otherwise the Joseph form with H of the
        prior (:func:`estimators._kernels.thesis_update`). The NIS normalises ``v_b`` (the author's path keeps
        raw vectors in its update)."""
        if self.propagation == "author":
            return self.kern_.author_update(x, P, v_b, v_o, self._r_var(sigma))
        xn, Pn, y, S, _, nis = self.kern_.thesis_update(x, P, v_b, v_o, self._r_var(sigma), False)
        return xn, Pn, y, S, nis

    def _step_options(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """The step under non-default options (see :data:`AUTHOR_OPTIONS` and docs/estimators.md)."""
        kern = self.kern_
        kf = self.kf_
        dt = meas.t_s - self.t_
        if not dt >= 0.0:
            raise ValueError(f"meas.t_s: {meas.t_s!r} is not finite or earlier than the previous step's {self.t_}")
        if self.B_o_ is None:
            self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
            self.omega_o_ = float(meas.omega_o_rad_s)
        if self.h_ is None:
            self.h_ = np.array(ctrl.wheel_h_b, dtype=float)
        if ctrl.magnetic_torque_b is not None and not _finite_vec(ctrl.magnetic_torque_b):
            raise ValueError("ctrl.magnetic_torque_b: must be finite")
        used, rejected = usable_directions(meas)
        if not self.normalise_measurements:  # the author's code compares the raw (non-unit) noisy vector
            used = [(n, _vec3(meas.vectors_b[n]), v_o, s) for n, _v, v_o, s in used]
        x, P = kf.x.copy(), kf.P.copy()
        first = self.first_
        self.first_ = False
        innovations, S, nis = {}, {}, {}
        if first and self.updates == "last-valid" and dt > 0.0 and used:
            # the author's step 1: every valid sensor propagates dt from the current state, updates chain
            for name, v_b, v_o, sigma in used:
                x_prior, P_prior = self._propagate(x, P, dt, ctrl)
                x, P, innovations[name], S[name], nis[name] = self._update(x_prior, P_prior, v_b, v_o, sigma)
        else:
            if dt > 0.0:
                x_prior, P_prior = self._propagate(x, P, dt, ctrl)
            else:
                x_prior, P_prior = x, P
            x, P = x_prior, P_prior
            for name, v_b, v_o, sigma in used:
                base_x, base_P = (x_prior, P_prior) if self.updates == "last-valid" else (x, P)
                x, P, innovations[name], S[name], nis[name] = self._update(base_x, base_P, v_b, v_o, sigma)
        if not kern.thesis_finite(x, P):
            raise FloatingPointError(f"ThesisEKF: non-finite state after step {k} (diverged or bad input)")
        kf.x, kf.P = x, P
        kf.x_prior, kf.P_prior = x_prior.copy(), P_prior.copy()
        kf.x_post, kf.P_post = x.copy(), P.copy()
        self.t_ = meas.t_s
        self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
        self.omega_o_ = float(meas.omega_o_rad_s)
        xo, Po = (x_prior, P_prior) if self.output == "prior" else (x, P)
        q_out = xo[:4] / math.sqrt(float(xo[:4] @ xo[:4]))
        extra = {"rejected": tuple(rejected), "P7": Po.copy(), "q_prior": x_prior[:4].copy(),
                 "q_post": x[:4].copy(), "omega_post": x[4:].copy(), "P7_post": P.copy()}
        return Estimate(q_out, xo[4:].copy(), kern.thesis_covariance_6(q_out, Po), innovations, S, nis, {}, extra)


def author_propagate(q: np.ndarray, w: np.ndarray, h: np.ndarray, dt: float, J: np.ndarray, Jinv: np.ndarray,
                     N_w: np.ndarray, N_m: np.ndarray, omega_o: float, substeps: int, h_max: float,
                     rate_max: float, true_rk4: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model update of the thesis author's code: :func:`estimators._kernels.author_propagate` (its
    docstring gives the steps; SCENARIO.md, "The author's EKF as its code runs").

    Shapes: ``q`` (4,) scalar last, ``w``, ``h``, ``N_w``, ``N_m`` (3,) body (rad/s, N·m·s, N·m); ``J``, ``Jinv``
    (3, 3) kg·m². Returns ``(q⁻, ω⁻, h⁻)``.
    """
    return _kernels.author_propagate(_vec(q, 4), _vec3(w), _vec3(h), float(dt), _mat3(J), _mat3(Jinv),
                                     _vec3(N_w), _vec3(N_m), float(omega_o), int(substeps), float(h_max),
                                     float(rate_max), bool(true_rk4))


def _finite_vec(v: Any) -> bool:
    return bool(np.all(np.isfinite(np.asarray(v, dtype=float))))


def _vec(v: Any, n: int) -> np.ndarray:
    a = np.ascontiguousarray(v, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"expected a vector of shape ({n},), got {a.shape}")
    return a


def _vec3(v: Any) -> np.ndarray:
    """A (3,) float64 C-contiguous array (the kernels' layout: no other numba specialisation is compiled)."""
    return np.ascontiguousarray(v, dtype=float)


def _mat3(m: Any) -> np.ndarray:
    return np.ascontiguousarray(m, dtype=float)
