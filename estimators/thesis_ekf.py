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

__all__ = ["THESIS_Q_DIAG", "THESIS_R_VAR", "TUNINGS", "ThesisEKF", "covariance_map"]

THESIS_Q_DIAG = (7.4e-7,) * 4 + (8.89e-8,) * 3  # SCENARIO.md, mapped to the state order [q, ω]
THESIS_R_VAR = 0.5  # R = 0.5 I3 per vector sensor
TUNINGS = ("thesis", "matched")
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
                 backend: str = "numba") -> None:
        self.tuning = tuning
        self.inertia_kg_m2 = inertia_kg_m2
        self.substeps = substeps
        self.torque_psd_Nm2s = torque_psd_Nm2s
        self.tachometer_sigma_Nms = tachometer_sigma_Nms
        self.backend = backend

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
            R = _EYE3 * (THESIS_R_VAR if self.tuning == "thesis" else sigma * sigma)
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



def _const(value: np.ndarray) -> Any:
    """A filterpy-style callback (``HJacobian`` / ``Hx``) returning a value computed beforehand."""
    return lambda _x, *_a: value

