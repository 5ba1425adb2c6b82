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
_EYE3 = np.eye(3)


def covariance_map(q: np.ndarray) -> np.ndarray:
    """``T`` (6, 7) mapping ``[δq, δω]`` to ``[δθ, δω]``: ``δθ = 2 Ξ(q̂)ᵀ δq`` for ``q_true = q̂ + δq``
    (:func:`estimators._kernels.thesis_error_map`); the published covariance is ``T P₇ Tᵀ``."""
    return _kernels.thesis_error_map(np.ascontiguousarray(q, dtype=float))


class _JosephEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the model update of the thesis and a Joseph update that solves with S.

    ``predict_x(u)`` propagates the mean with ``u = (kernels, J, Jinv, dt, dipole_b, B_o, N_w, h0, ω_o,
    substeps)``; ``update`` matches filterpy's signature and attributes (``y``, ``S``, ``K``, ``x_post``,
    ``P_post``) but computes ``K = P Hᵀ S⁻¹`` by a Cholesky solve (:func:`estimators._kernels.joseph_update`;
    ``SI`` is not formed). ``kern`` selects the backend of that kernel.
    """

    kern: Any = _kernels

    def predict_x(self, u: Any = 0) -> None:
        kern, J, Jinv, dt, dipole, B_o, N_w, h0, omega_o, substeps = u
        q1, w1 = kern.propagate_state(self.x[:4].copy(), self.x[4:].copy(), dt, J, Jinv, dipole, B_o, N_w, h0,
                                      omega_o, _ZERO3, substeps, _kernels.KIN_END, _EYE3, _EYE3)
        self.x = np.concatenate([q1, w1])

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



def _nis(kern: Any, v_b: np.ndarray, S: np.ndarray, hx: np.ndarray) -> float:
    """The full-sphere NIS (:func:`estimators._kernels.direction_nis`) of a measured vector ``v_b`` (normalised
    here: the author's path keeps raw vectors in its update) against the prediction ``hx``."""
    v = np.asarray(v_b, dtype=float)
    return float(kern.direction_nis(v / math.sqrt(float(v @ v)), S, hx / math.sqrt(float(hx @ hx))))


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

    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        """Initialise at ``t_s`` with ``q_bo`` (4,), ``omega_bi_b`` (3,) and the common 6×6 ``P0`` (used by the
        ``matched`` tuning only; the ``thesis`` tuning starts from ``P0 = I₇``)."""
        self._validate()
        t, q, w, P6 = check_reset(t_s, q_bo, omega_bi_b, P0)
        kf = _JosephEKF(dim_x=7, dim_z=3)
        kf.kern = self.kern_
        kf.x = np.concatenate([q, w])
        if self.tuning == "thesis":
            kf.P = np.eye(7)
            kf.Q = np.diag(THESIS_Q_DIAG)
        else:
            kf.P = self._map_in(q, P6)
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

    def _map_in(self, q: np.ndarray, P6: np.ndarray) -> np.ndarray:
        """``[δθ, δω]`` covariance (6, 6) → ``[δq, δω]`` (7, 7) with ``δq = ½ Ξ(q̂) δθ``, plus NORM_VAR q̂q̂ᵀ."""
        Tp = np.zeros((7, 6))
        Tp[:4, :3] = 0.5 * self.kern_.xi(q)
        Tp[4:, 3:] = np.eye(3)
        P7 = Tp @ P6 @ Tp.T
        P7[:4, :4] += NORM_VAR * np.outer(q, q)
        return 0.5 * (P7 + P7.T)

    def _matched_q(self, q: np.ndarray, w: np.ndarray, F7: np.ndarray, dt: float) -> np.ndarray:
        """Discrete Q (7, 7) of the ``matched`` tuning: white torque noise and tachometer noise (see MEKF)."""
        Qc = np.zeros((7, 7))
        Qc[4:, 4:] = self.torque_psd_Nm2s * (self.Jinv_ @ self.Jinv_.T)
        Qd = self.kern_.discrete_q(F7, Qc, dt)
        G = np.zeros((7, 3))
        JW = self.Jinv_ @ self.kern_.skew(w)
        G[:4, :] = 0.5 * self.kern_.xi(q) @ (-JW * 0.5 * dt * dt)
        G[4:, :] = -JW * dt
        Qd += self.tachometer_sigma_Nms**2 * (G @ G.T)
        Qd[:4, :4] += NORM_VAR * np.outer(q, q)
        return 0.5 * (Qd + Qd.T)

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """Model update from the previous step to ``meas.t_s`` (controls held), then sequential updates."""
        if not hasattr(self, "kf_"):
            raise RuntimeError("ThesisEKF.step: call reset() first")
        check_controls(meas, ctrl)
        if (self.propagation, self.phi, self.updates, self.output, self.normalise_measurements) != \
                ("rk4", "taylor2", "chained", "posterior", True) or ctrl.magnetic_torque_b is not None:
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
        if dt > 0.0:
            q, w = kf.x[:4].copy(), kf.x[4:].copy()
            dip = np.asarray(ctrl.dipole_b, dtype=float)
            Nw = np.asarray(ctrl.wheel_torque_b, dtype=float)
            h0 = np.asarray(ctrl.wheel_h_b, dtype=float)
            F7 = kern.thesis_F(q, w, h0, dip, self.B_o_, self.omega_o_, self.J_, self.Jinv_)
            kf.F = kern.taylor_phi(F7, dt)
            if self.tuning == "matched":
                kf.Q = self._matched_q(q, w, F7, dt)
            kf.predict(u=(kern, self.J_, self.Jinv_, dt, dip, self.B_o_, Nw, h0, self.omega_o_, self.substeps))
        innovations, S, nis = {}, {}, {}
        for name, v_b, v_o, sigma in used:
            R = self._r(sigma)
            hx, H = kern.thesis_measurement(kf.x, v_o)
            kf.update(v_b, _const(H), _const(hx), R=R)
            innovations[name] = kf.y
            S[name] = kf.S
            nis[name] = float(kern.direction_nis(v_b, kf.S, hx / math.sqrt(float(hx @ hx))))
            kf.x[:4] = kf.x[:4] / math.sqrt(float(kf.x[:4] @ kf.x[:4]))  # renormalise after each update
            kf.x_post = kf.x.copy()
        if not math.isfinite(float(kf.x.sum()) + float(kf.P.trace())):
            raise FloatingPointError(f"ThesisEKF: non-finite state after step {k} (diverged or bad input)")
        self.t_ = meas.t_s
        self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
        self.omega_o_ = float(meas.omega_o_rad_s)
        q = kf.x[:4].copy()
        return Estimate(q, kf.x[4:].copy(), kern.thesis_covariance_6(q, kf.P), innovations, S, nis, {},
                        {"rejected": tuple(rejected), "P7": kf.P.copy()})


    # ------------------------------------------------------------------------ the author-behaviour options
    def _r(self, sigma: float) -> np.ndarray:
        """R (3, 3) of a direction sensor: 0.5 I (thesis tuning) or σ² I (matched tuning or ``r_from_sigma``)."""
        if self.tuning == "matched" or self.r_from_sigma:
            return _EYE3 * (sigma * sigma)
        return _EYE3 * THESIS_R_VAR

    def _propagate(self, x: np.ndarray, P: np.ndarray, dt: float, ctrl: Controls) -> tuple[np.ndarray, np.ndarray]:
        """Model update of ``x = [q, ω]`` and ``P`` over ``dt`` under the ``propagation`` and ``phi`` options."""
        kern = self.kern_
        q, w = x[:4].copy(), x[4:].copy()
        Nw = np.asarray(ctrl.wheel_torque_b, dtype=float)
        tau_m = None if ctrl.magnetic_torque_b is None else np.asarray(ctrl.magnetic_torque_b, dtype=float)
        dip = np.zeros(3) if tau_m is not None else np.asarray(ctrl.dipole_b, dtype=float)
        if self.propagation == "rk4":
            h0 = np.asarray(ctrl.wheel_h_b, dtype=float)
            F7 = kern.thesis_F(q, w, h0, dip, self.B_o_, self.omega_o_, self.J_, self.Jinv_)
            q1, w1 = kern.propagate_state(q, w, dt, self.J_, self.Jinv_, dip, self.B_o_, Nw, h0, self.omega_o_,
                                          _ZERO3 if tau_m is None else tau_m, self.substeps, _kernels.KIN_END,
                                          _EYE3, _EYE3)
        else:
            if tau_m is None:  # a dipole: its torque m × (A(q̂) B_o) at the step start, held (as the truth holds it)
                tau_m = np.cross(dip, kern._dcm(np.ascontiguousarray(q)) @ self.B_o_)
            if self.wheel_momentum == "measured":
                self.h_ = np.asarray(ctrl.wheel_h_b, dtype=float)
            q1, w1, self.h_ = author_propagate(q, w, self.h_, dt, self.J_, self.Jinv_, Nw, tau_m, self.omega_o_,
                                               self.substeps, self.wheel_h_max_Nms, self.rate_max_rad_s,
                                               self.omega_integrator == "rk4")
            F7 = kern.thesis_F(q1, w1, self.h_, dip, self.B_o_, self.omega_o_, self.J_, self.Jinv_)
        Phi = kern.taylor_phi(F7, dt)
        if self.phi == "author3":  # the author's code: + Ts³F³/3 (a third, not a sixth)
            Phi = Phi + (F7 @ F7 @ F7) * (dt**3 / 3.0)
        Q = self._matched_q(q, w, F7, dt) if self.tuning == "matched" else self.kf_.Q
        return np.concatenate([q1, w1]), Phi @ P @ Phi.T + Q

    def _update(self, x: np.ndarray, P: np.ndarray, v_b: np.ndarray, v_o: np.ndarray, R: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One direction update (Eq 4.9–4.11): ``(x⁺, P⁺, y, S, hx)``; q renormalised without a sign flip.

        Under ``propagation="author"`` the Joseph form uses H re-evaluated at the updated, not yet normalised q
        (the author's code); otherwise H of the prior (:func:`estimators._kernels.joseph_update`)."""
        kern = self.kern_
        hx, H = kern.thesis_measurement(x, v_o)
        if self.propagation == "author":
            S = H @ P @ H.T + R
            K = np.linalg.solve(S, H @ P).T  # P Hᵀ S⁻¹ (S and P symmetric)
            y = v_b - hx
            xn = x + K @ y
            _, H2 = kern.thesis_measurement(xn, v_o)
            M = np.eye(7) - K @ H2
            Pn = M @ P @ M.T + K @ R @ K.T
            Pn = 0.5 * (Pn + Pn.T)
        else:
            xn, Pn, y, S, _ = kern.joseph_update(x, P, v_b, H, hx, R)
        xn = xn.copy()
        xn[:4] = xn[:4] / math.sqrt(float(xn[:4] @ xn[:4]))
        return xn, Pn, y, S, hx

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
            used = [(n, np.asarray(meas.vectors_b[n], dtype=float), v_o, s) for n, _v, v_o, s in used]
        x, P = kf.x.copy(), kf.P.copy()
        first = self.first_
        self.first_ = False
        innovations, S, nis = {}, {}, {}
        if first and self.updates == "last-valid" and dt > 0.0 and used:
            # the author's step 1: every valid sensor propagates dt from the current state, updates chain
            for name, v_b, v_o, sigma in used:
                x_prior, P_prior = self._propagate(x, P, dt, ctrl)
                R = self._r(sigma)
                x, P, y, S_s, hx = self._update(x_prior, P_prior, v_b, v_o, R)
                innovations[name], S[name] = y, S_s
                nis[name] = _nis(kern, v_b, S_s, hx)
        else:
            if dt > 0.0:
                x_prior, P_prior = self._propagate(x, P, dt, ctrl)
            else:
                x_prior, P_prior = x, P
            x, P = x_prior, P_prior
            for name, v_b, v_o, sigma in used:
                R = self._r(sigma)
                base_x, base_P = (x_prior, P_prior) if self.updates == "last-valid" else (x, P)
                x, P, y, S_s, hx = self._update(base_x, base_P, v_b, v_o, R)
                innovations[name], S[name] = y, S_s
                nis[name] = _nis(kern, v_b, S_s, hx)
        if not math.isfinite(float(x.sum()) + float(P.trace())):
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
    """The model update of the thesis author's code (SCENARIO.md, "The author's EKF as its code runs").

    1. q by ``substeps`` RK4 steps of ``q̇ = ½ Ω(ω_bo) q`` holding ``ω_bo = ω − A(q)[0, −ω_o, 0]`` of the
       previous posterior, then normalised (no sign flip): ``q⁻``.
    2. gravity gradient once from ``q⁻``, ``N_gg = 3ω_o² z × (J z)``, ``z = A(q⁻)[:, 2]`` (third column).
    3. per substep ``hs``: ``F₀ = J⁻¹(N_m − N_w − ω × (Jω + h) + N_gg)`` evaluated once, ``k₁ = hs F₀``,
       ``k₂ = hs (F₀ + k₁/2)``, ``k₃ = hs (F₀ + k₂/2)``, ``k₄ = hs (F₀ + k₃)``, ``ω += (k₁ + 2k₂ + 2k₃ + k₄)/6``
       (Algorithm 4.2 as printed: each k is added to the fixed derivative, so this is a first-order step with
       the weight 1 + 1/2·… of a Taylor series, not RK4); then ``h += N_w hs`` clipped to ``±h_max``.
    4. ω clipped to ``±rate_max``.

    ``true_rk4``: step 3 by true RK4 instead (the derivative at each stage's ω and ``h(t) = h + N_w t``; the
    ablation's switch, docs/results.md).

    Shapes: ``q`` (4,) scalar last, ``w``, ``h``, ``N_w``, ``N_m`` (3,) body (rad/s, N·m·s, N·m). Returns
    ``(q⁻, ω⁻, h⁻)``.
    """
    hs = dt / substeps
    w_bo = w - _kernels.orbit_rate_b(_kernels._dcm(np.ascontiguousarray(q)), omega_o)
    Om = _omega4(w_bo)
    qn = np.array(q, dtype=float)
    for _ in range(substeps):
        a1 = 0.5 * (Om @ qn)
        a2 = 0.5 * (Om @ (qn + 0.5 * hs * a1))
        a3 = 0.5 * (Om @ (qn + 0.5 * hs * a2))
        a4 = 0.5 * (Om @ (qn + hs * a3))
        qn = qn + hs / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    qn = qn / math.sqrt(float(qn @ qn))
    z = _kernels._dcm(qn)[:, 2].copy()
    N_gg = _kernels.gravity_gradient(z, J, omega_o)
    tau = [float(N_m[i] - N_w[i] + N_gg[i]) for i in range(3)]
    Jl = J.tolist()
    Jil = Jinv.tolist()
    nw = [float(N_w[i]) for i in range(3)]

    def wdot(x: list[float], hx: list[float]) -> list[float]:
        # J⁻¹(τ − ω × (Jω + h)), plain floats (np.cross on 3-vectors costs ~25 µs, DESIGN.md)
        H = [Jl[i][0] * x[0] + Jl[i][1] * x[1] + Jl[i][2] * x[2] + hx[i] for i in range(3)]
        r = (tau[0] - (x[1] * H[2] - x[2] * H[1]), tau[1] - (x[2] * H[0] - x[0] * H[2]),
             tau[2] - (x[0] * H[1] - x[1] * H[0]))
        return [Jil[i][0] * r[0] + Jil[i][1] * r[1] + Jil[i][2] * r[2] for i in range(3)]

    wl = [float(v) for v in w]
    hl = [float(v) for v in h]
    for _ in range(substeps):
        if true_rk4:
            hm = [hl[i] + 0.5 * hs * nw[i] for i in range(3)]
            he = [hl[i] + hs * nw[i] for i in range(3)]
            a1 = wdot(wl, hl)
            a2 = wdot([wl[i] + 0.5 * hs * a1[i] for i in range(3)], hm)
            a3 = wdot([wl[i] + 0.5 * hs * a2[i] for i in range(3)], hm)
            a4 = wdot([wl[i] + hs * a3[i] for i in range(3)], he)
            wl = [wl[i] + hs / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i]) for i in range(3)]
        else:
            F0 = wdot(wl, hl)
            new = []
            for i in range(3):
                k1 = hs * F0[i]
                k2 = hs * (F0[i] + 0.5 * k1)
                k3 = hs * (F0[i] + 0.5 * k2)
                k4 = hs * (F0[i] + k3)
                new.append(wl[i] + (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0)
            wl = new
        hl = [min(max(hl[i] + nw[i] * hs, -h_max), h_max) for i in range(3)]
    wn = np.array(wl)
    hn = np.array(hl)
    return qn, np.clip(wn, -rate_max, rate_max), hn


def _omega4(w: np.ndarray) -> np.ndarray:
    """Ω(ω) (4, 4) of ``q̇ = ½ Ω(ω) q`` for scalar-last q (thesis Eq 4.5)."""
    wx, wy, wz = w
    return np.array([[0.0, wz, -wy, wx], [-wz, 0.0, wx, wy], [wy, -wx, 0.0, wz], [-wx, -wy, -wz, 0.0]])


def _finite_vec(v: Any) -> bool:
    return bool(np.all(np.isfinite(np.asarray(v, dtype=float))))


def _const(value: np.ndarray) -> Any:
    """A filterpy-style callback (``HJacobian`` / ``Hx``) returning a value computed beforehand."""
    return lambda _x, *_a: value

