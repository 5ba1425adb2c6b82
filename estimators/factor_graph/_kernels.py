"""Numba kernels of the factor graph: process factors with analytic Jacobians, innovations, the GNC solve.

One source, two backends, as :mod:`estimators._kernels`: imported normally every function is compiled
(``njit(cache=True)``); :func:`backend` ``("python")`` executes this file again without numba and on the
pure-Python twin of :mod:`estimators._kernels`, for readability, debugging and the equality tests.

The discrete process model is the MEKF's (:func:`estimators._kernels.propagate_state`, ``KIN_INERTIAL``):
with ``A = R₁ᵀ`` the attitude matrix of the step start,

* torque held over the step ``τ = m × (A B_o) − N_w + 3 ω_o² (n̂ × J n̂)``, ``n̂ = A e₃``
  (:func:`estimators._kernels.held_torque`);
* ``ω⁻ = RK4(ω₁; τ, h(t) = h₀ + N_w t)`` of ``J ω̇ = τ − ω × (J ω + h)`` (:func:`estimators._kernels.rk4_omega`);
* the MEKF's inertial kinematics (``KIN_INERTIAL``): the inertial attitude ``q_bi = q_bo ⊗ q_oi`` turns by
  the closed form of thesis Eq 4.5 with the mean rate, ``φ = dt ½(ω₁ + ω⁻)``, and is referred back to ORC
  with the onboard ``A_oi`` of the step end. On ``R_ob = A_boᵀ`` (``q⁺ = δq(φ) ⊗ q ⇔ A⁺ = Exp(φ)ᵀ A``):
  ``R⁻ = C R₁ Exp(φ)`` with the known ORC change ``C = A_oi,₁ A_oi,₀ᵀ``.

Gyro form: ``R⁻ = C R₁ Exp(dt (ḡ − β₁))`` with the mean gyro reading ``ḡ`` of the step
(:func:`estimators._kernels.mekf_propagate_gyro`).

Residual of the factor between step 1 and step 2: ``e = [Log(R⁻ᵀ R₂), x₂ − x⁻]`` (6,), where ``x`` is the
rate (dynamics form) or the gyro bias (gyro form, ``x⁻ = β₁``). Rot3 variables are perturbed on the right,
``R ← R Exp(δ)`` (GTSAM's tangent space, equal to the project's body-frame δθ, see
:mod:`estimators.rot3`), vectors additively. The Jacobians are exact derivatives of this discrete map: the
RK4 is differentiated stage by stage (tangent-linear model), and

* ``∂e_θ/∂δ₂ = J_r⁻¹(e_θ)``, ``∂e_θ/∂δ⁻ = −J_l⁻¹(e_θ) = −J_r⁻¹(e_θ) Exp(e_θ)ᵀ``;
* ``δ⁻ = Exp(φ)ᵀ δ₁ + J_r(φ) δφ`` (right perturbation of ``R⁻``);
* ``δφ = dt ½(δω₁ + δω⁻)`` (dynamics form), ``δφ = −dt δβ₁`` (gyro form); the left factor ``C`` is a constant;
* ``δω⁻ = D_ω δω₁ + D_τ T_θ δ₁``, ``T_θ = [m×][b×] + ∂τ_gg/∂n̂ [n̂×]`` (as in :func:`estimators._kernels.mekf_F`;
  ``A' = (I − [δ₁×]) A`` moves the body field ``b = A B_o`` and nadir ``n̂ = A e₃``).

``tests/test_factor_graph.py`` checks every Jacobian against central differences on the manifold.
"""

from __future__ import annotations

import math
import sys
from types import ModuleType

import numpy as np
from numba import njit

from estimators import _kernels as _ek

_PURE = bool(globals().get("_PURE_PYTHON", False))
_K = _ek.pure_python() if _PURE else _ek


def _jit(fn):
    return fn if _PURE else njit(cache=True)(fn)


_mm = _K._mm
_mv = _K._mv
skew = _K.skew
rotvec_to_quat = _K.rotvec_to_quat
quat_to_rotvec = _K.quat_to_rotvec
held_torque = _K.held_torque
gravity_gradient = _K.gravity_gradient
omega_dot = _K.omega_dot
_omega_dot3 = _K._omega_dot3
rk4_omega = _K.rk4_omega
tangent_basis = _K.tangent_basis
direction_nis = _K.direction_nis
direction_residual = _K.direction_residual
chol_solve = _K.chol_solve
propagate_cov = _K.propagate_cov
mekf_propagate_dynamics = _K.mekf_propagate_dynamics
mekf_F = _K.mekf_F
discrete_q = _K.discrete_q
torque_qc = _K.torque_qc
add_tachometer_noise = _K.add_tachometer_noise
_symmetrize = _K._symmetrize
mekf_propagate_gyro = _K.mekf_propagate_gyro
torque_jacobians = _K.torque_jacobians
_dcm = _K._dcm
_q_from_dcm = _K._q_from_dcm
robust_weight = _K.robust_weight
LOSS_NONE = _K.LOSS_NONE

# Below this rotation angle (rad) the SO(3) Jacobians use their Taylor series (the closed forms lose
# ~ε/θ² relative accuracy; at 1e-4 rad the series' first neglected term is ~1e-17).
_SMALL_ANGLE = 1e-4


# --------------------------------------------------------------------------------- SO(3) on R_ob
@_jit
def so3_exp(phi):
    """``Exp(φ)`` (3, 3), the active rotation by the rotation vector ``φ`` (rad).

    Written with the project's kernels: ``Exp(φ) = A(δq(φ))ᵀ`` (``A(δq(φ)) ≈ I − [φ×]``).
    """
    return _dcm(rotvec_to_quat(phi)).T.copy()


@_jit
def so3_log(M):
    """``Log(M)`` (3,), rotation vector (rad, angle in [0, π]) of an active rotation matrix ``M``."""
    return quat_to_rotvec(_q_from_dcm(M.T.copy()))


@_jit
def right_jacobian(phi):
    """Right Jacobian of SO(3), ``Exp(φ + δ) ≈ Exp(φ) Exp(J_r(φ) δ)``, shape (3, 3).

    ``J_r = I − (1 − cos θ)/θ² [φ×] + (θ − sin θ)/θ³ [φ×]²``.
    """
    t2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    t = math.sqrt(t2)
    if t < _SMALL_ANGLE:
        a = 0.5 - t2 / 24.0
        b = 1.0 / 6.0 - t2 / 120.0
    else:
        a = (1.0 - math.cos(t)) / t2
        b = (t - math.sin(t)) / (t2 * t)
    S = skew(phi)
    S2 = _mm(S, S)
    Jr = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Jr[i, j] = (1.0 if i == j else 0.0) - a * S[i, j] + b * S2[i, j]
    return Jr


@_jit
def right_jacobian_inv(phi):
    """Inverse right Jacobian of SO(3), ``Log(Exp(φ) Exp(δ)) ≈ φ + J_r⁻¹(φ) δ``, shape (3, 3).

    ``J_r⁻¹ = I + ½[φ×] + (1/θ² − (1 + cos θ)/(2 θ sin θ)) [φ×]²``.
    """
    t2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    t = math.sqrt(t2)
    if t < _SMALL_ANGLE:
        b = 1.0 / 12.0 + t2 / 720.0
    else:
        b = 1.0 / t2 - (1.0 + math.cos(t)) / (2.0 * t * math.sin(t))
    S = skew(phi)
    S2 = _mm(S, S)
    Ji = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Ji[i, j] = (1.0 if i == j else 0.0) + 0.5 * S[i, j] + b * S2[i, j]
    return Ji


# --------------------------------------------------------------------------------- RK4 tangent-linear model
@_jit
def _rate_jacobian_into(w, h, J, Jinv, M):
    """``M = ∂ω̇/∂ω = J⁻¹([(Jω + h)×] − [ω×] J)`` (3, 3) in place (the ``T_w`` of
    :func:`estimators._kernels.torque_jacobians` times ``J⁻¹``, without its allocations)."""
    H0 = J[0, 0] * w[0] + J[0, 1] * w[1] + J[0, 2] * w[2] + h[0]
    H1 = J[1, 0] * w[0] + J[1, 1] * w[1] + J[1, 2] * w[2] + h[1]
    H2 = J[2, 0] * w[0] + J[2, 1] * w[1] + J[2, 2] * w[2] + h[2]
    T00 = -(-w[2] * J[1, 0] + w[1] * J[2, 0])
    T01 = -H2 - (-w[2] * J[1, 1] + w[1] * J[2, 1])
    T02 = H1 - (-w[2] * J[1, 2] + w[1] * J[2, 2])
    T10 = H2 - (w[2] * J[0, 0] - w[0] * J[2, 0])
    T11 = -(w[2] * J[0, 1] - w[0] * J[2, 1])
    T12 = -H0 - (w[2] * J[0, 2] - w[0] * J[2, 2])
    T20 = -H1 - (-w[1] * J[0, 0] + w[0] * J[1, 0])
    T21 = H0 - (-w[1] * J[0, 1] + w[0] * J[1, 1])
    T22 = -(-w[1] * J[0, 2] + w[0] * J[1, 2])
    for i in range(3):
        a, b, c = Jinv[i, 0], Jinv[i, 1], Jinv[i, 2]
        M[i, 0] = a * T00 + b * T10 + c * T20
        M[i, 1] = a * T01 + b * T11 + c * T21
        M[i, 2] = a * T02 + b * T12 + c * T22


@_jit
def _tlm_stage(M, Dw, Dt, dkw_prev, dkt_prev, a, Jinv, dkw, dkt):
    """One RK4 stage of the tangent-linear model in place: ``dkw = M (D_ω + a dkw_prev)``,
    ``dkt = M (D_τ + a dkt_prev) + J⁻¹``."""
    for i in range(3):
        for j in range(3):
            sw = 0.0
            st = 0.0
            for k in range(3):
                sw += M[i, k] * (Dw[k, j] + a * dkw_prev[k, j])
                st += M[i, k] * (Dt[k, j] + a * dkt_prev[k, j])
            dkw[i, j] = sw
            dkt[i, j] = st + Jinv[i, j]


@_jit
def rk4_omega_tlm(w0, h0, N_w, tau, J, Jinv, dt, substeps):
    """:func:`estimators._kernels.rk4_omega` and its derivatives.

    Returns ``(ω, D_ω, D_τ)``: the rate after ``dt`` (3,), ``∂ω/∂ω₀`` (3, 3) and ``∂ω/∂τ`` (3, 3) for the
    held torque ``τ``; stage by stage, ``∂ω̇/∂ω = J⁻¹([(Jω + h)×] − [ω×] J)`` and ``∂ω̇/∂τ = J⁻¹``. The
    rate stages are :func:`estimators._kernels.omega_dot`'s scalar form (the same values as ``rk4_omega``); the
    derivatives are written into one preallocated buffer of 3×3 blocks (six allocations per call instead of
    ~70: this runs twice per prediction and per linearisation).
    """
    hs = dt / substeps
    w = w0.copy()
    Dw = np.eye(3)
    Dt = np.zeros((3, 3))
    h = np.empty(3)
    wt = np.empty(3)
    buf = np.zeros((10, 3, 3))  # M, Z (zero), dk1w, dk1t, …, dk4w, dk4t
    M = buf[0]
    Z = buf[1]
    for s in range(substeps):
        t0 = s * hs
        # stage 1
        for j in range(3):
            h[j] = h0[j] + N_w[j] * t0
        a0, a1, a2 = _omega_dot3(w[0], w[1], w[2], h[0], h[1], h[2], tau, J, Jinv)
        _rate_jacobian_into(w, h, J, Jinv, M)
        _tlm_stage(M, Dw, Dt, Z, Z, 0.0, Jinv, buf[2], buf[3])
        # stage 2
        wt[0] = w[0] + 0.5 * hs * a0
        wt[1] = w[1] + 0.5 * hs * a1
        wt[2] = w[2] + 0.5 * hs * a2
        for j in range(3):
            h[j] = h0[j] + N_w[j] * (t0 + 0.5 * hs)
        b0, b1, b2 = _omega_dot3(wt[0], wt[1], wt[2], h[0], h[1], h[2], tau, J, Jinv)
        _rate_jacobian_into(wt, h, J, Jinv, M)
        _tlm_stage(M, Dw, Dt, buf[2], buf[3], 0.5 * hs, Jinv, buf[4], buf[5])
        # stage 3
        wt[0] = w[0] + 0.5 * hs * b0
        wt[1] = w[1] + 0.5 * hs * b1
        wt[2] = w[2] + 0.5 * hs * b2
        c0, c1, c2 = _omega_dot3(wt[0], wt[1], wt[2], h[0], h[1], h[2], tau, J, Jinv)
        _rate_jacobian_into(wt, h, J, Jinv, M)
        _tlm_stage(M, Dw, Dt, buf[4], buf[5], 0.5 * hs, Jinv, buf[6], buf[7])
        # stage 4
        wt[0] = w[0] + hs * c0
        wt[1] = w[1] + hs * c1
        wt[2] = w[2] + hs * c2
        for j in range(3):
            h[j] = h0[j] + N_w[j] * (t0 + hs)
        d0, d1, d2 = _omega_dot3(wt[0], wt[1], wt[2], h[0], h[1], h[2], tau, J, Jinv)
        _rate_jacobian_into(wt, h, J, Jinv, M)
        _tlm_stage(M, Dw, Dt, buf[6], buf[7], hs, Jinv, buf[8], buf[9])
        w[0] += hs / 6.0 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
        w[1] += hs / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        w[2] += hs / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
        for i in range(3):
            for j in range(3):
                Dw[i, j] += hs / 6.0 * (buf[2, i, j] + 2.0 * buf[4, i, j] + 2.0 * buf[6, i, j] + buf[8, i, j])
                Dt[i, j] += hs / 6.0 * (buf[3, i, j] + 2.0 * buf[5, i, j] + 2.0 * buf[7, i, j] + buf[9, i, j])
    return w, Dw, Dt


# --------------------------------------------------------------------------------- dynamics form
# Layout of the per-step constants array of the dynamics form (shape (24,)):
#   [dt, ω_o, m (3), B_o (3), N_w (3), h₀ (3), substeps, C (9, row-major)]
N_DYN_CONST = 24


@_jit
def dyn_constants(dt, n_gg, dipole_b, B_o, N_w, h0, substeps, A_oi0, A_oi1):
    """Pack the constants of a dynamics-form process factor, shape (24,).

    ``dt`` (s), the gravity-gradient rate ``n_gg = sqrt(μ/r³)`` (rad/s), commanded dipole ``dipole_b``
    (A·m²), onboard field ``B_o`` (T, ORC), commanded wheel torque ``N_w`` (N·m, body), measured wheel
    momentum ``h0`` (N·m·s, body), RK4 ``substeps``, and the onboard EIC→ORC matrices of the step start and end
    (for ``C = A_oi1 A_oi0ᵀ``).
    """
    c = np.empty(N_DYN_CONST)
    c[0] = dt
    c[1] = n_gg
    for j in range(3):
        c[2 + j] = dipole_b[j]
        c[5 + j] = B_o[j]
        c[8 + j] = N_w[j]
        c[11 + j] = h0[j]
    c[14] = substeps
    C = _mm(A_oi1, A_oi0.T.copy())
    for i in range(3):
        for j in range(3):
            c[15 + 3 * i + j] = C[i, j]
    return c


@_jit
def _orc_change(c, off):
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = c[off + 3 * i + j]
    return C


@_jit
def _rate_step_phi(phi, dt, E, dwe_dth, dwe_dw):
    """Jacobian (6, 6) of the step map ``(R₁, ω₁) → (C R₁ Exp(φ), ω_end)``, ``φ = dt (ω₁ + ω_end)/2`` and
    ``E = Exp(φ)`` (of :func:`_attitude_step`), from the end rate's sensitivities ``∂ω_end/∂δθ`` and
    ``∂ω_end/∂ω₁`` (right perturbations)."""
    Jr = right_jacobian(phi)
    JT = _mm(Jr, dwe_dth)
    dphi_dw = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            dphi_dw[i, j] = dt * 0.5 * ((1.0 if i == j else 0.0) + dwe_dw[i, j])
    dp_dw = _mm(Jr, dphi_dw)
    Phi = np.empty((6, 6))
    for i in range(3):
        for j in range(3):
            Phi[i, j] = E[j, i] + 0.5 * dt * JT[i, j]
            Phi[i, 3 + j] = dp_dw[i, j]
            Phi[3 + i, j] = dwe_dth[i, j]
            Phi[3 + i, 3 + j] = dwe_dw[i, j]
    return Phi


@_jit
def _attitude_step(R1, w1, w_end, dt, C):
    """``(R⁻, E, φ)``: ``R⁻ = C R₁ E``, ``E = Exp(φ)``, ``φ = dt (ω₁ + ω_end)/2`` (Eq 4.5 on the inertial
    attitude)."""
    phi = np.empty(3)
    for j in range(3):
        phi[j] = dt * 0.5 * (w1[j] + w_end[j])
    E = so3_exp(phi)
    return _mm(_mm(C, R1), E), E, phi


@_jit
def dyn_predict(R1, w1, c, J, Jinv):
    """Mean prediction of the dynamics form and its Jacobian: the MEKF's time update
    (:data:`estimators._kernels.KIN_INERTIAL_GG_MEAN`).

    Two passes, as the MEKF: RK4 with the torque held at the step start gives a first end attitude ``R¹``;
    the gravity-gradient torque is then the mean of its values at the start (``n̂₀``) and at ``R¹`` (``n̂₁``),
    and a second RK4 pass gives ``ω⁻`` and ``R⁻``. The Jacobian is that of this two-pass map: the torque's
    sensitivity ``∂τ/∂x = [[m×][b×] + ½ T_n(n̂₀)[n̂₀×], 0] + ½ T_n(n̂₁)[n̂₁×] Φ¹[:3, :]`` with ``Φ¹`` the
    first pass's Jacobian and ``T_n`` the gravity-gradient Jacobian of
    :func:`estimators._kernels.torque_jacobians`.

    Parameters
    ----------
    R1 : ndarray (3, 3)
        ``R_ob`` of the step start.
    w1 : ndarray (3,)
        ``ω_bi_b`` of the step start (rad/s).
    c : ndarray (24,)
        Constants of :func:`dyn_constants`.
    J, Jinv : ndarray (3, 3)
        Inertia (kg·m²) and its inverse.

    Returns
    -------
    R_pred : ndarray (3, 3)
    w_pred : ndarray (3,)
    Phi : ndarray (6, 6)
        ``∂[δ⁻, δω⁻]/∂[δ₁, δω₁]`` (right perturbation on the attitudes).
    """
    dt = c[0]
    n_gg = c[1]
    m = c[2:5].copy()
    B_o = c[5:8].copy()
    N_w = c[8:11].copy()
    h0 = c[11:14].copy()
    substeps = int(c[14])
    C = _orc_change(c, 15)
    A = R1.T.copy()
    # first pass: torque held at the step start
    tau = held_torque(A, m, B_o, N_w, n_gg, J)
    w_e1, Dw1, Dt1 = rk4_omega_tlm(w1, h0, N_w, tau, J, Jinv, dt, substeps)
    R_p1, E1, phi1 = _attitude_step(R1, w1, w_e1, dt, C)
    T_b, T_n0, _ = torque_jacobians(A, w1, h0, m, B_o, n_gg, J)
    b = _mv(A, B_o)
    n0 = np.empty(3)
    for j in range(3):
        n0[j] = A[j, 2]
    Tb = _mm(T_b, skew(b))
    Tg0 = _mm(T_n0, skew(n0))
    Phi1 = _rate_step_phi(phi1, dt, E1, _mm(Dt1, Tb + Tg0), Dw1)
    # second pass: gravity gradient as the mean of the start and first-pass end values
    A1 = R_p1.T.copy()
    n1 = np.empty(3)
    for j in range(3):
        n1[j] = A1[j, 2]
    g0 = gravity_gradient(n0, J, n_gg)
    g1 = gravity_gradient(n1, J, n_gg)
    for j in range(3):
        tau[j] += 0.5 * (g1[j] - g0[j])
    w_end, Dw, Dt = rk4_omega_tlm(w1, h0, N_w, tau, J, Jinv, dt, substeps)
    R_pred, E, phi = _attitude_step(R1, w1, w_end, dt, C)
    _, T_n1, _ = torque_jacobians(A1, w1, h0, m, B_o, n_gg, J)
    G1 = _mm(_mm(T_n1, skew(n1)), Phi1[:3, :].copy())  # ∂g(n̂₁)/∂[δθ, δω], (3, 6)
    dtau_dth = np.empty((3, 3))
    dtau_dw = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            dtau_dth[i, j] = Tb[i, j] + 0.5 * (Tg0[i, j] + G1[i, j])
            dtau_dw[i, j] = 0.5 * G1[i, 3 + j]
    dwe_dw = Dw + _mm(Dt, dtau_dw)
    return R_pred, w_end, _rate_step_phi(phi, dt, E, _mm(Dt, dtau_dth), dwe_dw)


@_jit
def between_residual(R_pred, x_pred, R2, x2, Phi):
    """Residual ``[Log(R⁻ᵀ R₂), x₂ − x⁻]`` (6,) and its Jacobians for a prediction with Jacobian ``Phi``.

    Returns ``(e, H_R1, H_x1, H_R2, H_x2)``, each H of shape (6, 3).
    """
    D = _mm(R_pred.T.copy(), R2)
    e_th = so3_log(D)
    Jri = right_jacobian_inv(e_th)
    Jli = _mm(Jri, so3_exp(e_th).T.copy())
    e = np.empty(6)
    H1 = np.zeros((6, 3))
    H2 = np.zeros((6, 3))
    H3 = np.zeros((6, 3))
    H4 = np.zeros((6, 3))
    for j in range(3):
        e[j] = e_th[j]
        e[3 + j] = x2[j] - x_pred[j]
    A1 = _mm(Jli, Phi[:3, :3].copy())
    A2 = _mm(Jli, Phi[:3, 3:].copy())
    for i in range(3):
        for j in range(3):
            H1[i, j] = -A1[i, j]
            H2[i, j] = -A2[i, j]
            H1[3 + i, j] = -Phi[3 + i, j]
            H2[3 + i, j] = -Phi[3 + i, 3 + j]
            H3[i, j] = Jri[i, j]
        H4[3 + i, i] = 1.0
    return e, H1, H2, H3, H4


@_jit
def dyn_factor(R1, w1, R2, w2, c, J, Jinv):
    """Dynamics-form process residual (6,) and Jacobians (four (6, 3)) w.r.t. ``(R₁, ω₁, R₂, ω₂)``."""
    R_pred, w_pred, Phi = dyn_predict(R1, w1, c, J, Jinv)
    return between_residual(R_pred, w_pred, R2, w2, Phi)


# --------------------------------------------------------------------------------- gyro form
# Layout of the constants of the gyro form (shape (13,)): [dt, ḡ (3), C (9, row-major)]
N_GYRO_CONST = 13


@_jit
def gyro_constants(dt, g_prev, g_now, A_oi0, A_oi1):
    """Pack the constants of a gyro-form process factor, shape (13,): ``dt``, the mean gyro reading
    ``ḡ = ½(g_prev + g_now)`` (rad/s) and ``C = A_oi1 A_oi0ᵀ``."""
    c = np.empty(N_GYRO_CONST)
    c[0] = dt
    for j in range(3):
        c[1 + j] = 0.5 * (g_prev[j] + g_now[j])
    C = _mm(A_oi1, A_oi0.T.copy())
    for i in range(3):
        for j in range(3):
            c[4 + 3 * i + j] = C[i, j]
    return c


@_jit
def gyro_predict(R1, beta1, c):
    """Gyro-form prediction ``R⁻ = C R₁ Exp(dt (ḡ − β₁))``, ``β⁻ = β₁``, and its Jacobian.

    Returns ``(R_pred (3, 3), beta_pred (3,), Phi (6, 6))`` with ``Phi = ∂[δ⁻, δβ⁻]/∂[δ₁, δβ₁]``
    ``= [[Exp(φ)ᵀ, −dt J_r(φ)], [0, I]]``.
    """
    dt = c[0]
    C = _orc_change(c, 4)
    phi = np.empty(3)
    for j in range(3):
        phi[j] = dt * (c[1 + j] - beta1[j])
    E = so3_exp(phi)
    R_pred = _mm(_mm(C, R1), E)
    Jr = right_jacobian(phi)
    Phi = np.zeros((6, 6))
    for i in range(3):
        for j in range(3):
            Phi[i, j] = E[j, i]
            Phi[i, 3 + j] = -dt * Jr[i, j]
        Phi[3 + i, 3 + i] = 1.0
    return R_pred, beta1.copy(), Phi


@_jit
def gyro_factor(R1, b1, R2, b2, c):
    """Gyro-form process residual (6,) and Jacobians (four (6, 3)) w.r.t. ``(R₁, β₁, R₂, β₂)``."""
    R_pred, b_pred, Phi = gyro_predict(R1, b1, c)
    return between_residual(R_pred, b_pred, R2, b2, Phi)


# --------------------------------------------------------------------------------- time update of a step
@_jit
def dynamics_qd(q, w, dt, J, Jinv, dipole_b, B_o, h0, n_gg, torque_psd, attitude_psd, tach_sigma):
    """The MEKF's discrete process noise ``Q_d`` (6, 6) of the dynamics form over ``dt``, without its mean
    propagation: :func:`estimators._kernels.mekf_propagate_dynamics` on a zero covariance computes exactly
    ``sym(discrete_q(F, Q_c, dt) + Q_h)`` with ``F`` (:func:`estimators._kernels.mekf_F`) at the step start,
    ``Q_c`` of :func:`estimators._kernels.torque_qc` and the tachometer term
    (:func:`estimators._kernels.add_tachometer_noise`) — the same operations here (bit-identical; the mean
    propagation it skips, two RK4 passes, is the factor's own :func:`dyn_predict`)."""
    Qd = discrete_q(mekf_F(q, w, h0, dipole_b, B_o, n_gg, J, Jinv), torque_qc(Jinv, torque_psd, attitude_psd), dt)
    add_tachometer_noise(Qd, Jinv, w, dt, tach_sigma)
    _symmetrize(Qd)
    return Qd


@_jit
def dyn_time_update(q, w, P, dt, J, Jinv, dipole_b, B_o, N_w, h0, n_gg, substeps, torque_psd, attitude_psd,
                    tach_sigma, A_oi0, A_oi1):
    """Everything the dynamics form needs to add a step: ``(q⁻, ω⁻, P⁻, Q_d, c, Φ)``.

    The prediction and its Jacobian Φ from :func:`dyn_predict`; the process noise ``Q_d`` (6, 6) is the MEKF's
    (:func:`dynamics_qd`: white torque noise, white attitude noise and the tachometer term);
    ``P⁻ = Φ P Φᵀ + Q_d`` for the predicted innovations; ``c`` the factor constants of :func:`dyn_constants`.
    """
    c = dyn_constants(dt, n_gg, dipole_b, B_o, N_w, h0, substeps, A_oi0, A_oi1)
    R_pred, w_pred, Phi = dyn_predict(_dcm(q).T.copy(), w, c, J, Jinv)
    Qd = dynamics_qd(q, w, dt, J, Jinv, dipole_b, B_o, h0, n_gg, torque_psd, attitude_psd, tach_sigma)
    return _q_from_dcm(R_pred.T.copy()), w_pred, propagate_cov(P, Phi, Qd), Qd, c, Phi


@_jit
def gyro_time_update(q, beta, P, dt, g_prev, g_now, sigma_v, sigma_u, A_oi0, A_oi1):
    """The gyro form's ``(q⁻, β⁻, P⁻, Q_d, c, Φ)``: prediction and Φ of :func:`gyro_predict`, Farrenkopf's ``Q_d``
    of :func:`estimators._kernels.mekf_propagate_gyro` (applied to a zero covariance)."""
    c = gyro_constants(dt, g_prev, g_now, A_oi0, A_oi1)
    R_pred, b_pred, Phi = gyro_predict(_dcm(q).T.copy(), beta, c)
    Qd = mekf_propagate_gyro(q, beta, np.zeros((6, 6)), dt, g_prev, g_now, sigma_v, sigma_u, A_oi0, A_oi1)[1]
    return _q_from_dcm(R_pred.T.copy()), b_pred, propagate_cov(P, Phi, Qd), Qd, c, Phi


# --------------------------------------------------------------------------------- one call per step
# Layout of the output buffer of :func:`dyn_step_predict` / :func:`gyro_step_predict` (shape (STEP_OUT,)):
#   [q⁻ (4), x⁻ (3), P⁻ (36), Q_d (36), c (24; the gyro form uses the first 13), W (36), ok (1), Φ (36),
#    R⁻ (9, row-major: the R_ob = A(q⁻)ᵀ the new state is inserted with)]
# (one preallocated buffer instead of returned arrays: numba boxes each returned array at ~1 µs)
STEP_Q, STEP_X, STEP_P, STEP_QD, STEP_C, STEP_W, STEP_OK = 0, 4, 7, 43, 79, 103, 139
STEP_PHI = 140
STEP_R = 176
STEP_OUT = 185


@_jit
def _write_step(out, q_pred, x_pred, P_pred, Qd, c, Phi):
    """Write a step's prediction into ``out`` (layout ``STEP_*``); returns ``(R⁻ (3, 3), W (6, 6), ok)``."""
    for j in range(4):
        out[STEP_Q + j] = q_pred[j]
    for j in range(3):
        out[STEP_X + j] = x_pred[j]
    for i in range(6):
        for j in range(6):
            out[STEP_P + 6 * i + j] = P_pred[i, j]
            out[STEP_QD + 6 * i + j] = Qd[i, j]
            out[STEP_PHI + 6 * i + j] = Phi[i, j]
    for j in range(c.shape[0]):
        out[STEP_C + j] = c[j]
    W, _, ok = process_whitening(Qd)
    for i in range(6):
        for j in range(6):
            out[STEP_W + 6 * i + j] = W[i, j]
    out[STEP_OK] = 1.0 if ok else 0.0
    R_pred = _dcm(q_pred).T.copy()
    for i in range(3):
        for j in range(3):
            out[STEP_R + 3 * i + j] = R_pred[i, j]
    return R_pred, W, ok


@_jit
def dyn_step_predict(q, w, P, dt, J, Jinv, dipole_b, B_o, N_w, h0, n_gg, substeps, torque_psd, attitude_psd,
                     tach_sigma, A_oi0, A_oi1, Vb, Vo, sig, n, innov, S3, nis, Y, H, out, lin, R_lin, x_lin, e_lin,
                     H_lin):
    """:func:`dyn_time_update`, the whitening of its ``Q_d`` (:func:`process_whitening`) and
    :func:`predicted_innovations` of the step's ``n`` direction measurements against that prediction, in one
    compiled call (the estimator's per-step path). Writes ``(q⁻, ω⁻, P⁻, Q_d, c, W, ok, Φ, R⁻)`` into ``out``
    (layout ``STEP_*``) and the innovations into ``innov, S3, nis, Y, H`` as :func:`predicted_innovations` does.

    With ``lin`` true, also the whitened process factor at the point iSAM2 will linearise it at, the previous
    state's linearisation point ``(R_lin, x_lin)`` and the new state's inserted values ``(R⁻, ω⁻)``
    (:func:`dyn_factor_whitened` into ``e_lin`` (6,), ``H_lin`` (4, 6, 3)), so that the factor's first
    linearisation needs no second kernel call."""
    q_pred, w_pred, P_pred, Qd, c, Phi = dyn_time_update(q, w, P, dt, J, Jinv, dipole_b, B_o, N_w, h0, n_gg, substeps,
                                                    torque_psd, attitude_psd, tach_sigma, A_oi0, A_oi1)
    predicted_innovations(_dcm(q_pred), P_pred[:3, :3].copy(), Vb, Vo, sig, n, innov, S3, nis, Y, H)
    R_pred, W, ok = _write_step(out, q_pred, w_pred, P_pred, Qd, c, Phi)
    if lin and ok:
        dyn_factor_whitened(R_lin, x_lin, R_pred, w_pred, c, J, Jinv, W, e_lin, H_lin)


@_jit
def gyro_step_predict(q, beta, P, dt, g_prev, g_now, sigma_v, sigma_u, A_oi0, A_oi1, Vb, Vo, sig, n, innov, S3,
                      nis, Y, H, out, lin, R_lin, x_lin, e_lin, H_lin):
    """:func:`gyro_time_update`, the whitening and :func:`predicted_innovations` in one compiled call, and with
    ``lin`` the whitened factor at its first linearisation point (as :func:`dyn_step_predict`)."""
    q_pred, b_pred, P_pred, Qd, c, Phi = gyro_time_update(q, beta, P, dt, g_prev, g_now, sigma_v, sigma_u, A_oi0, A_oi1)
    predicted_innovations(_dcm(q_pred), P_pred[:3, :3].copy(), Vb, Vo, sig, n, innov, S3, nis, Y, H)
    R_pred, W, ok = _write_step(out, q_pred, b_pred, P_pred, Qd, c, Phi)
    if lin and ok:
        gyro_factor_whitened(R_lin, x_lin, R_pred, b_pred, c, W, e_lin, H_lin)


@_jit
def _solve_into(B, X):
    """``B⁻¹ X`` for a general square ``B`` (n, n), ``X`` (n, m), by Gaussian elimination with partial
    pivoting (small dense systems without LAPACK's call overhead)."""
    n = B.shape[0]
    m = X.shape[1]
    A = B.copy()
    Y = X.copy()
    for c in range(n):
        p = c
        big = abs(A[c, c])
        for r in range(c + 1, n):
            if abs(A[r, c]) > big:
                big = abs(A[r, c])
                p = r
        if p != c:
            for j in range(n):
                t = A[c, j]
                A[c, j] = A[p, j]
                A[p, j] = t
            for j in range(m):
                t = Y[c, j]
                Y[c, j] = Y[p, j]
                Y[p, j] = t
        piv = A[c, c]
        for r in range(c + 1, n):
            f = A[r, c] / piv
            if f != 0.0:
                for j in range(c, n):
                    A[r, j] -= f * A[c, j]
                for j in range(m):
                    Y[r, j] -= f * Y[c, j]
    for c in range(n - 1, -1, -1):
        for j in range(m):
            s = Y[c, j]
            for k in range(c + 1, n):
                s -= A[c, k] * Y[k, j]
            Y[c, j] = s / A[c, c]
    return Y


@_jit
def newest_marginal(P_prev, H1, H2, H3, H4, Qd, Lam):
    """Joint marginal (6, 6) of the newest state of a chain from that of the previous one, in the linear system
    iSAM2 solves (factors linearised at their linearisation points).

    The factor between the two states, linearised, ``e ≈ e₀ + A δ₁ + B δ₂`` with ``A = [H1 H2]`` and
    ``B = [H3 H4]`` (6, 6 each, the Jacobians iSAM2 linearised it with) and Gaussian noise ``Q_d``; the previous
    state's marginal ``P_prev``; the information ``Lam`` (6, 6) of the new state's measurement factors at its
    linearisation point (robust weights included). Eliminating ``δ₁``: ``P⁻ = B⁻¹ (A P_prev Aᵀ + Q_d) B⁻ᵀ``,
    then ``P = (P⁻⁻¹ + Λ)⁻¹``, computed on the correlation matrix of ``P⁻`` (``P⁻ = D C D``,
    ``P = D (C⁻¹ + D Λ D)⁻¹ D``) so that attitude (rad²) and rate ((rad/s)²) blocks of very different size do
    not cost accuracy. Also a prior (``H1 = H2 = 0``, ``Q_d`` its covariance, ``B`` its Jacobian) and a second
    measurement epoch on the same state (``A = B = I``, ``Q_d = 0``).
    """
    A = np.empty((6, 6))
    B = np.empty((6, 6))
    for i in range(6):
        for j in range(3):
            A[i, j] = H1[i, j]
            A[i, 3 + j] = H2[i, j]
            B[i, j] = H3[i, j]
            B[i, 3 + j] = H4[i, j]
    M = propagate_cov(P_prev, A, Qd)
    Y = _solve_into(B, M)
    Pm = _solve_into(B, Y.T.copy()).T.copy()
    d = np.empty(6)
    for i in range(6):
        d[i] = math.sqrt(Pm[i, i])
    C = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            C[i, j] = 0.5 * (Pm[i, j] + Pm[j, i]) / (d[i] * d[j])
    info = chol_solve(C, np.eye(6))
    for i in range(6):
        for j in range(6):
            info[i, j] += d[i] * Lam[i, j] * d[j]
    Pc = chol_solve(info, np.eye(6))
    P = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            P[i, j] = 0.5 * (Pc[i, j] + Pc[j, i]) * d[i] * d[j]
    return P


# GTSAM's ``noiseModel.Gaussian.Covariance(Q)`` (smart=True) returns a diagonal model when every off-diagonal
# entry of Q is at most this in absolute value (gtsam/linear/NoiseModel.cpp).
GTSAM_SMART_DIAGONAL_TOL = 1e-9


@_jit
def process_whitening(Q):
    """Whitening ``W`` (6, 6) (``e_w = W e``, ``WᵀW = Q_used⁻¹``) of a process factor of covariance ``Q`` as
    GTSAM would whiten it, and ``Q_used``: the diagonal of ``Q`` when every off-diagonal entry is within
    :data:`GTSAM_SMART_DIAGONAL_TOL` (GTSAM's ``Gaussian.Covariance`` with smart=True, what the graph used
    before the whitening moved here), else ``Q`` itself (``W = L⁻¹``, ``Q = L Lᵀ``). ``ok`` is False when a
    variance is not > 0 (GTSAM would make a constrained model: the caller keeps GTSAM's model then).

    Returns ``(W, Q_used, ok)``.
    """
    n = Q.shape[0]
    diagonal = True
    for i in range(n):
        for j in range(n):
            if i != j and abs(Q[i, j]) > GTSAM_SMART_DIAGONAL_TOL:
                diagonal = False
    W = np.zeros((n, n))
    Qu = np.zeros((n, n))
    for i in range(n):
        if not Q[i, i] > 0.0:
            return W, Qu, False
    if diagonal:
        for i in range(n):
            Qu[i, i] = Q[i, i]
            W[i, i] = 1.0 / math.sqrt(Q[i, i])
        return W, Qu, True
    for i in range(n):
        for j in range(n):
            Qu[i, j] = 0.5 * (Q[i, j] + Q[j, i])
    L = np.linalg.cholesky(Qu)
    W = _solve_into(L, np.eye(n))
    return W, Qu, True


@_jit
def _whiten_into(W, e, H1, H2, H3, H4, e_out, H_out):
    """``e_out`` (6,) = ``W e`` and ``H_out`` (4, 6, 3) = ``W H1 … W H4``."""
    for i in range(6):
        s = 0.0
        for k in range(6):
            s += W[i, k] * e[k]
        e_out[i] = s
        for j in range(3):
            a1 = 0.0
            a2 = 0.0
            a3 = 0.0
            a4 = 0.0
            for k in range(6):
                a1 += W[i, k] * H1[k, j]
                a2 += W[i, k] * H2[k, j]
                a3 += W[i, k] * H3[k, j]
                a4 += W[i, k] * H4[k, j]
            H_out[0, i, j] = a1
            H_out[1, i, j] = a2
            H_out[2, i, j] = a3
            H_out[3, i, j] = a4


@_jit
def dyn_factor_whitened(R1, w1, R2, w2, c, J, Jinv, W, e_out, H_out):
    """:func:`dyn_factor` whitened by ``W`` (:func:`process_whitening`), written into ``e_out`` (6,) and
    ``H_out`` (4, 6, 3) (``W e`` and ``W H1 … W H4``; buffers instead of returned arrays)."""
    e, H1, H2, H3, H4 = dyn_factor(R1, w1, R2, w2, c, J, Jinv)
    _whiten_into(W, e, H1, H2, H3, H4, e_out, H_out)


@_jit
def gyro_factor_whitened(R1, b1, R2, b2, c, W, e_out, H_out):
    """:func:`gyro_factor` whitened by ``W``, written into ``e_out`` and ``H_out`` (as
    :func:`dyn_factor_whitened`)."""
    e, H1, H2, H3, H4 = gyro_factor(R1, b1, R2, b2, c)
    _whiten_into(W, e, H1, H2, H3, H4, e_out, H_out)


# --------------------------------------------------------------------------------- joint prior
@_jit
def chain_predict(mode, R1, x1, cs, n, J, Jinv):
    """The prediction over ``n`` consecutive steps and its Jacobian (keyframed window): the one-step map of
    the form ``mode`` (0: :func:`dyn_predict`, 1: :func:`gyro_predict`) applied with the constants ``cs[i]``
    of each step (``cs`` (≥ n, 24), row i the :func:`dyn_constants` / :func:`gyro_constants` of step i), and
    ``Φ = Φ_n ⋯ Φ_1``. Returns ``(R_pred (3, 3), x_pred (3,), Phi (6, 6))``."""
    R = R1.copy()
    x = x1.copy()
    Phi = np.eye(6)
    for i in range(n):
        if mode == 0:
            R, x, Ph = dyn_predict(R, x, cs[i], J, Jinv)
        else:
            R, x, Ph = gyro_predict(R, x, cs[i])
        Phi = _mm(Ph, Phi)
    return R, x, Phi


@_jit
def chain_factor_whitened(mode, R1, x1, R2, x2, cs, n, J, Jinv, W, e_out, H_out):
    """Whitened process residual across ``n`` steps (:func:`chain_predict`, then :func:`between_residual`),
    into ``e_out`` (6,) and ``H_out`` (4, 6, 3), as :func:`dyn_factor_whitened`."""
    R_pred, x_pred, Phi = chain_predict(mode, R1, x1, cs, n, J, Jinv)
    e, H1, H2, H3, H4 = between_residual(R_pred, x_pred, R2, x2, Phi)
    _whiten_into(W, e, H1, H2, H3, H4, e_out, H_out)


@_jit
def prior_factor(R, x, R0, x0):
    """Joint prior residual ``[Log(R₀ᵀ R), x − x₀]`` (6,) and Jacobians (two (6, 3)) w.r.t. ``(R, x)``."""
    e_th = so3_log(_mm(R0.T.copy(), R))
    Jri = right_jacobian_inv(e_th)
    e = np.empty(6)
    H1 = np.zeros((6, 3))
    H2 = np.zeros((6, 3))
    for i in range(3):
        e[i] = e_th[i]
        e[3 + i] = x[i] - x0[i]
        for j in range(3):
            H1[i, j] = Jri[i, j]
        H2[3 + i, i] = 1.0
    return e, H1, H2


# --------------------------------------------------------------------------------- measurements
@_jit
def predicted_innovations(A, Ptt, Vb, Vo, sig, n, innov, S3, nis, Y, H):
    """Innovations of ``n`` direction measurements against a prediction, before they are added.

    For each row ``i``: ``b = A v_o``, innovation ``v_b − b`` (3,), ``S₃ = [b×] P_θθ [b×]ᵀ + σ² I₃`` and the
    full-sphere NIS (2 dof, :func:`estimators._kernels.direction_nis`) — the quantities the MEKF publishes
    for its first update. Also the linearised model of the GNC solve, the full-sphere residual ``y`` (2,) of
    :func:`estimators._kernels.direction_residual` and ``H = Uᵀ [b×]`` (2, 3) (``v_b ≈ b + [b×] δθ``), written
    to rows ``2i, 2i+1`` of ``Y`` and ``H``.

    Parameters
    ----------
    A : ndarray (3, 3)
        Predicted attitude matrix ``A_bo``.
    Ptt : ndarray (3, 3)
        Predicted attitude covariance (rad²).
    Vb, Vo : ndarray (m, 3)
        Measured unit vectors (body) and reference unit vectors (ORC), first ``n`` rows used.
    sig : ndarray (m,)
        Noise σ per row.
    innov, S3, nis, Y, H : ndarray (m, 3), (m, 3, 3), (m,), (2m,), (2m, 3)
        Outputs, written in place; ``Y`` of length 0 (``H`` (0, 3)): no GNC model (only the GNC solve uses it).
    """
    T = np.empty((3, 3))  # [b×] P_θθ (the products below in _mm's order: the same floating-point operations)
    for i in range(n):
        b = _mv(A, Vo[i])
        for j in range(3):
            innov[i, j] = Vb[i, j] - b[j]
        Bx = skew(b)
        for r in range(3):
            for q in range(3):
                t = 0.0
                for k in range(3):
                    t += Bx[r, k] * Ptt[k, q]
                T[r, q] = t
        s2 = sig[i] * sig[i]
        for r in range(3):
            for q in range(3):
                t = 0.0
                for k in range(3):
                    t += T[r, k] * Bx[q, k]
                S3[i, r, q] = t + (s2 if r == q else 0.0)
        v = Vb[i]
        nis[i] = direction_nis(v, S3[i], b)
        if Y.shape[0] == 0:  # no GNC model wanted
            continue
        U = tangent_basis(b)
        r2 = direction_residual(v, b, U)
        for r in range(2):
            for j in range(3):
                t = 0.0
                for k in range(3):
                    t += U[k, r] * Bx[k, j]
                H[2 * i + r, j] = t
            Y[2 * i + r] = r2[r]


@_jit
def row_error(R, dof, vb, vo, Rm):
    """The error of one measurement factor at the attitude ``R`` (``R_ob``) of its state: ``(e, a)`` (3,), (3,).

    Direction row (``dof`` 2, ``gtsam.MagFactor1`` with scale 1, bias 0): ``a = Rᵀ v_o`` (``Rot3.unrotate``) and
    the chordal error ``e = a − v_b`` (unit ``v_b`` body, unit ``v_o`` ORC); star row (``dof`` 3,
    ``PriorFactorRot3`` of the measured ``R_ob`` ``Rm``): ``e = Log(Rmᵀ R)`` and ``a = e``. The one place the
    rows' errors are formed (:func:`residual_norms`, :func:`measurement_information`)."""
    if dof == 2:
        a = np.empty(3)
        for r in range(3):
            a[r] = R[0, r] * vo[0] + R[1, r] * vo[1] + R[2, r] * vo[2]
        e = np.empty(3)
        e[0] = a[0] - vb[0]
        e[1] = a[1] - vb[1]
        e[2] = a[2] - vb[2]
        return e, a
    e = so3_log(_mm(Rm.T.copy(), R))
    return e, e


@_jit
def residual_norms(R_win, k_win, row_k, dof, vb, vo, Rm, sig, head, tail, out):
    """Whitened residual norm ``‖ζ‖`` of the measurement factors in rows ``head … tail−1`` at the attitude of
    their state.

    Direction factor (``dof`` 2): ``‖ζ‖ = ‖A v_o − v_b‖/σ = 2 sin(θ/2)/σ`` with ``A = Rᵀ`` — the norm of the
    chordal error of ``gtsam.MagFactor1`` (scale 1, bias 0) over σ; monotonic in the angle θ up to 180°.
    Star-tracker prior (``dof`` 3): ``‖Log(R_measᵀ R)‖/σ`` (``PriorFactorRot3``).

    Parameters
    ----------
    R_win : ndarray (n, 3, 3)
        ``R_ob`` of the window states, in the order of ``k_win``.
    k_win : ndarray (n,) of int
        Step index of each window state (increasing).
    row_k, dof : ndarray (m,) of int
        Step index of the row's state (non-decreasing over the rows), rows of the factor (2 or 3).
    vb, vo : ndarray (m, 3)
        Measured (body) and reference (ORC) unit vectors (direction rows).
    Rm : ndarray (m, 3, 3)
        Measured ``R_ob`` (star rows).
    sig : ndarray (m,)
        Noise σ of the row.
    out : ndarray (m,)
        Written in rows ``head … tail−1``.
    """
    j = 0
    for i in range(head, tail):
        while k_win[j] != row_k[i]:
            j += 1
        e, _ = row_error(R_win[j], dof[i], vb[i], vo[i], Rm[i])
        out[i] = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) / sig[i]


@_jit
def residual_weights(R_win, k_win, row_k, dof, vb, vo, Rm, sig, head, tail, loss, k2, k3, r, w_out):
    """:func:`residual_norms` into ``r`` and the robust weight of each row at it into ``w_out`` (rows
    ``head … tail−1``): :func:`estimators._kernels.robust_weight` of ``loss`` with GTSAM's threshold ``k2``
    (direction rows) or ``k3`` (star rows), the weight ``ρ'(‖ζ‖)/‖ζ‖`` of GTSAM's M-estimator."""
    residual_norms(R_win, k_win, row_k, dof, vb, vo, Rm, sig, head, tail, r)
    for i in range(head, tail):
        w_out[i] = robust_weight(r[i], loss, k2 if dof[i] == 2 else k3)


@_jit
def measurement_information(R, dof, vb, vo, Rm, sig, w, head, tail, w_min, loss, k2, k3, Lam):
    """Information ``Λ`` (3, 3) on ``δθ`` of the measurement factors in rows ``head … tail−1`` (those with a
    weight ``w ≥ w_min``, the rows in the graph) of one state, linearised at its attitude ``R`` (``R_ob``) as
    GTSAM linearises them: ``Λ = Σ ρ_w AᵀA/σ²`` with GTSAM's whitening.

    Direction row (``gtsam.MagFactor1``, scale 1, bias 0): error ``e = Rᵀ v_o − v_b``, Jacobian ``[(Rᵀ v_o)×]``
    (``Rot3.unrotate``); star row (``PriorFactorRot3`` of ``R_m``): ``e = Log(R_mᵀ R)``, Jacobian
    ``J_r⁻¹(e)``. Noise ``σ/√w`` (``w`` = 1 unless GNC); robust loss ``loss`` (:data:`estimators._kernels.LOSS_*`)
    with GTSAM's threshold ``k2`` (2-dof rows) or ``k3`` (3 rows) on the whitened norm ``‖e‖/σ``: the weight
    ``ρ_w`` = :func:`estimators._kernels.robust_weight` at that norm (``noiseModel.Robust``'s block
    reweighting of the whitened system, ``√ρ_w`` on rows and right-hand side).

    ``Lam`` (6, 6) is overwritten: ``Λ`` in its attitude block, zeros elsewhere (the information on
    ``[δθ, δx]`` that :func:`newest_marginal` takes).
    """
    for i in range(6):
        for j in range(6):
            Lam[i, j] = 0.0
    for i in range(head, tail):
        if w[i] < w_min:
            continue
        inv = 1.0 / (sig[i] / math.sqrt(w[i]))
        e, a = row_error(R, dof[i], vb[i], vo[i], Rm[i])
        x = e[0] * inv
        y = e[1] * inv
        z = e[2] * inv
        rw = 1.0 if loss == LOSS_NONE else robust_weight(math.sqrt(x * x + y * y + z * z), loss,
                                                         k2 if dof[i] == 2 else k3)
        H = skew(a) if dof[i] == 2 else right_jacobian_inv(e)
        c = rw * inv * inv
        for p in range(3):
            for q in range(3):
                Lam[p, q] += c * (H[0, p] * H[0, q] + H[1, p] * H[1, q] + H[2, p] * H[2, q])


# --------------------------------------------------------------------------------- GNC
GNC_GM = 0
GNC_TLS = 1


@_jit
def gnc_weight(r2, mu, cbar2, surrogate):
    """Weight of one residual under the GNC surrogate at control parameter ``μ``.

    Geman–McClure (Yang et al. 2020, Eq 16): ``w = (μ c̄² / (r² + μ c̄²))²``, ``μ`` from large (convex) down
    to 1 (the Geman–McClure cost). Truncated least squares (Eq 13): ``w = 1`` for
    ``r² ≤ μ/(μ+1) c̄²``, ``0`` for ``r² ≥ (μ+1)/μ c̄²``, else ``c̄ √(μ(μ+1))/r − μ``, ``μ`` from small
    (convex) upwards (TLS as μ → ∞). ``r²`` is the squared whitened residual norm, ``c̄²`` the squared
    inlier threshold on it.
    """
    if surrogate == GNC_GM:
        d = r2 + mu * cbar2
        return (mu * cbar2 / d) ** 2
    if r2 <= mu / (mu + 1.0) * cbar2:
        return 1.0
    if r2 >= (mu + 1.0) / mu * cbar2:
        return 0.0
    return math.sqrt(cbar2 * mu * (mu + 1.0) / r2) - mu


@_jit
def _weighted_solve(Pinv, Y, H, grp, sig2, w, n_rows):
    """``δ = (P⁻¹ + Σ w Hᵀ H/σ²)⁻¹ Σ w Hᵀ y/σ²`` (3,) over ``n_rows`` rows (row ``r`` in group ``grp[r]``)."""
    info = Pinv.copy()
    rhs = np.zeros(3)
    for r in range(n_rows):
        g = grp[r]
        s = w[g] / sig2[g]
        for i in range(3):
            rhs[i] += s * H[r, i] * Y[r]
            for j in range(3):
                info[i, j] += s * H[r, i] * H[r, j]
    return chol_solve(info, rhs.reshape((3, 1)))[:, 0].copy()


@_jit
def _group_r2(Y, H, grp, sig2, d, n_rows, n_grp):
    r2 = np.zeros(n_grp)
    for r in range(n_rows):
        e = Y[r] - (H[r, 0] * d[0] + H[r, 1] * d[1] + H[r, 2] * d[2])
        r2[grp[r]] += e * e / sig2[grp[r]]
    return r2


@_jit
def gnc_solve(Pinv, Y, H, grp, sig2, cbar2, n_rows, n_grp, surrogate, mu_step, max_iter, w_tol):
    """Graduated non-convexity on one state: the prediction prior plus the step's measurements.

    Minimises ``½ δᵀ P⁻¹ δ + Σ_g ρ(r_g(δ))`` over the attitude correction ``δ`` (3,) of the prediction, with
    the linearised measurement rows ``r_g² = Σ_{rows of g} (y − H δ)²/σ_g²`` and the robust ρ of
    :func:`gnc_weight` (the prior is a known inlier). Black–Rangarajan alternation: a weighted least-squares
    solve, then the weights, then ``μ`` moves one step (GM: ``μ ← μ/mu_step`` from ``μ₀ = 2 max r²/c̄²``
    down to 1; TLS: ``μ ← μ·mu_step`` from ``μ₀ = c̄²/(2 max r² − c̄²)`` until the weights are binary).
    ``μ₀`` uses the residuals of the least-squares solution (Yang et al. 2020, §V).

    Returns ``(w (n_grp,), δ (3,), iterations)``.
    """
    w = np.ones(n_grp)
    d = _weighted_solve(Pinv, Y, H, grp, sig2, w, n_rows)
    r2 = _group_r2(Y, H, grp, sig2, d, n_rows, n_grp)
    x_max = 0.0
    for g in range(n_grp):
        x = r2[g] / cbar2[g]
        if x > x_max:
            x_max = x
    if x_max <= 1.0:
        return w, d, 0
    if surrogate == GNC_GM:
        mu = 2.0 * x_max
    else:
        mu = 1.0 / (2.0 * x_max - 1.0)
    it = 0
    while it < max_iter:
        it += 1
        w_old = w.copy()
        for g in range(n_grp):
            w[g] = gnc_weight(r2[g], mu, cbar2[g], surrogate)
        d = _weighted_solve(Pinv, Y, H, grp, sig2, w, n_rows)
        r2 = _group_r2(Y, H, grp, sig2, d, n_rows, n_grp)
        change = 0.0
        for g in range(n_grp):
            change = max(change, abs(w[g] - w_old[g]))
        if surrogate == GNC_GM:
            if mu <= 1.0 and change < w_tol:
                break
            mu = max(1.0, mu / mu_step)
        else:
            binary = 0.0
            for g in range(n_grp):
                binary += w[g] * (1.0 - w[g])
            if binary < w_tol and change < w_tol:
                break
            mu *= mu_step
    return w, d, it


@_jit
def gnc_final_weight(r2, cbar2, surrogate):
    """Weight at the end of the GNC schedule: Geman–McClure at μ = 1, or TLS as μ → ∞ (1 if r² ≤ c̄², else 0)."""
    if surrogate == GNC_GM:
        return gnc_weight(r2, 1.0, cbar2, GNC_GM)
    return 1.0 if r2 <= cbar2 else 0.0


@_jit
def gnc_reweight(r, dof, w, head, tail, gamma2, surrogate, tol, w_new):
    """Final-cost weights of rows ``head … tail−1`` from their residual norms ``r``; returns the number of rows
    whose weight moved by more than ``tol`` from ``w`` (``w_new`` holds every new weight). ``c̄² = γ² m``."""
    n = 0
    for i in range(head, tail):
        w_new[i] = gnc_final_weight(r[i] * r[i], gamma2 * dof[i], surrogate)
        if abs(w_new[i] - w[i]) > tol:
            n += 1
    return n


# --------------------------------------------------------------------------------- the pure-Python twin
_PURE_MODULE: ModuleType | None = None


def backend(name: str) -> ModuleType:
    """The kernel namespace of a backend: ``"numba"`` (compiled) or ``"python"`` (same source, no numba)."""
    global _PURE_MODULE
    if name == "numba":
        return sys.modules[__name__]
    if name != "python":
        raise ValueError(f"backend: must be 'numba' or 'python', got {name!r}")
    if _PURE:
        return sys.modules[__name__]
    if _PURE_MODULE is None:
        _PURE_MODULE = _ek.exec_without_numba(__name__, __file__)
    return _PURE_MODULE


# --------------------------------------------------------------------------------- GNC: one call per pass
@_jit
def gnc_step_weights(P, Y_dir, H_dir, sig, n, star, y_star, star_sig2, gamma2, surrogate, mu_step, max_iter,
                     w_tol):
    """GNC weights of one step's measurements on the newest state (:func:`gnc_solve` on the problem assembled
    here, one compiled call for ``FactorGraphEstimator._gnc_step``).

    Parameters
    ----------
    P : ndarray (≥ 3, ≥ 3)
        Predicted covariance; its attitude block ``P⁻_θθ`` (rad²) is inverted here by :func:`chol_solve` and
        symmetrised, ``½(P⁻¹ + P⁻ᵀ)``.
    Y_dir, H_dir : ndarray (≥ 2n,), (≥ 2n, 3)
        Tangent-plane innovations and their Jacobians of the ``n`` direction rows, two rows per sensor
        (:func:`predicted_innovations`).
    sig : ndarray (≥ n,)
        σ of each direction sensor (rad).
    n : int
        Number of direction sensors.
    star : bool
        Whether the star tracker's row group (3 rows, ``y = y_star``, ``H = I``) follows.
    y_star : ndarray (3,)
        Star-tracker innovation (rad; not read without ``star``).
    star_sig2 : float
        σ² of the star tracker (rad²).
    gamma2 : float
        Squared per-dof threshold γ²; a group of ``m`` dof has ``c̄² = γ² m``.
    surrogate, mu_step, max_iter, w_tol
        As :func:`gnc_solve`.

    Returns
    -------
    w : ndarray (n + star,)
        The weights, direction sensors first.
    ok : bool
        False if ``P⁻_θθ`` is not positive definite (then ``w`` is not computed).
    """
    Ptt = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Ptt[i, j] = P[i, j]
    Pinv = chol_solve(Ptt, np.eye(3))
    for i in range(3):
        for j in range(3):
            if not math.isfinite(Pinv[i, j]):
                return np.ones(0), False
    n_grp = n + (1 if star else 0)
    rows = 2 * n + (3 if star else 0)
    Y = np.empty(rows)
    H = np.zeros((rows, 3))
    grp = np.empty(rows, dtype=np.int64)
    sig2 = np.empty(n_grp)
    cbar2 = np.empty(n_grp)
    for i in range(2 * n):
        Y[i] = Y_dir[i]
        H[i, 0] = H_dir[i, 0]
        H[i, 1] = H_dir[i, 1]
        H[i, 2] = H_dir[i, 2]
        grp[i] = i // 2
    for g in range(n):
        sig2[g] = sig[g] * sig[g]
        cbar2[g] = gamma2 * 2.0
    if star:
        for j in range(3):
            Y[2 * n + j] = y_star[j]
            H[2 * n + j, j] = 1.0
            grp[2 * n + j] = n
        sig2[n] = star_sig2
        cbar2[n] = gamma2 * 3.0
    w, _, _ = gnc_solve(0.5 * (Pinv + Pinv.T), Y, H, grp, sig2, cbar2, rows, n_grp, surrogate, mu_step, max_iter,
                        w_tol)
    return w, True


@_jit
def gnc_window_weights(R_lin, k_lin, off, n_win, delta, row_k, dof, vb, vo, Rm, sig, w, head, tail, gamma2, surrogate,
                       tol, R_win, r, w_new):
    """The GNC window pass in one call: the smoothed attitude of every window state from iSAM2's linearisation
    point and delta, ``R = R_lin Exp(δ)`` (GTSAM's ``Rot3`` retraction, what ``calculateEstimate`` returns, with
    :func:`so3_exp`), then :func:`residual_norms` and :func:`gnc_reweight` of rows ``head … tail−1``.

    Parameters
    ----------
    R_lin : ndarray (≥ off + n_win, 3, 3)
        Linearisation point ``R_ob`` of each window state, oldest first, from index ``off``.
    k_lin : ndarray (≥ off + n_win,) of int
        Step index of each window state (increasing), from index ``off``.
    delta : ndarray (3 n_win,)
        iSAM2's attitude delta of each window state (rad, right perturbation), in the same order.
    row_k, dof, vb, vo, Rm, sig, w
        The rows (as :func:`residual_norms` and :func:`gnc_reweight`).
    gamma2, surrogate, tol
        As :func:`gnc_reweight`.
    R_win : ndarray (≥ n_win, 3, 3)
        Written: the smoothed ``R_ob`` of each state (from index 0).
    r, w_new : ndarray (m,)
        Written in rows ``head … tail−1``: residual norms and final-cost weights.

    Returns
    -------
    int
        Number of rows whose weight moved by more than ``tol``.
    """
    for i in range(n_win):
        E = so3_exp(delta[3 * i:3 * i + 3].copy())
        R_win[i] = _mm(R_lin[off + i], E)
    residual_norms(R_win, k_lin[off:off + n_win], row_k, dof, vb, vo, Rm, sig, head, tail, r)
    return gnc_reweight(r, dof, w, head, tail, gamma2, surrogate, tol, w_new)
