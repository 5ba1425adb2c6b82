"""Per-step numerical kernels of the estimators: the onboard dynamics model, its Jacobians, MEKF updates.

One source, two backends. Imported normally, every function is compiled with numba (``njit(cache=True)``);
:func:`pure_python` executes this same file a second time with the decorator replaced by the identity and the
compiled :mod:`testbed.kernels` helpers replaced by their ``py_func``, giving a pure-Python namespace whose
results the tests compare bit for bit with the compiled one. Matrix products are written as explicit loops
(``_mm``, ``_mv``) so that both backends do the same floating-point operations in the same order.

Conventions (DESIGN.md): quaternions scalar last, ``A(p ⊗ q) = A(p) A(q)``, ``v_b = A(q_bo) v_o``; error
state ``[δθ, δx₂]`` with ``q_true = δq(δθ) ⊗ q̂`` (body-frame small angle, :func:`testbed.attitude.attitude_error`)
and ``δx₂`` the rate error ``δω`` (dynamics form) or the gyro bias error ``δβ`` (gyro form). ORC rotates
relative to EIC at ``c = [0, −ω_o, 0]`` (in ORC).

Onboard dynamics model (thesis Eq 3.11 with N_c = N_m − N_w, SCENARIO.md "Thesis EKF")::

    J ω̇ = m × (A B_o) − N_w + 3 ω_o² (n̂ × J n̂) − ω × (J ω + h(t)),   n̂ = A e₃,   h(t) = h₀ + N_w t

with the commanded dipole ``m``, motor torque ``N_w``, the onboard field ``B_o`` and ω_o of the step start
held over the step (and the attitude in the held torques too: it moves < 0.1° in a 1 s step).
Compiled single-step twins of a :mod:`testbed` formula (gravity gradient, quaternion propagation, rotation
vector) are checked against it in ``tests/test_estimators_kernels.py``.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from types import ModuleType

import numpy as np
from numba import njit

from testbed import kernels as _tk

_PURE = bool(globals().get("_PURE_PYTHON", False))


def _jit(fn):
    return fn if _PURE else njit(cache=True)(fn)


_dcm = _tk.dcm_from_quat.py_func if _PURE else _tk.dcm_from_quat
_qmul = _tk.quat_product.py_func if _PURE else _tk.quat_product
_q_from_dcm = _tk.quat_from_dcm.py_func if _PURE else _tk.quat_from_dcm

LOSS_NONE = 0
LOSS_HUBER = 1
LOSS_CAUCHY = 2
LOSS_TUKEY = 3

# IRLS stops when the robust weight changes by less than this between two iterations
IRLS_TOL = 1e-6
# a robust weight below this is treated as "measurement rejected" (no update): R/w would overflow
W_MIN = 1e-12


# --------------------------------------------------------------------------------- small linear algebra
@_jit
def _mm(A, B):
    """``A @ B`` (explicit loops: the same operation order in both backends)."""
    n, m = A.shape
    p = B.shape[1]
    C = np.zeros((n, p))
    for i in range(n):
        for j in range(p):
            s = 0.0
            for k in range(m):
                s += A[i, k] * B[k, j]
            C[i, j] = s
    return C


@_jit
def _mv(A, x):
    """``A @ x``."""
    n, m = A.shape
    y = np.zeros(n)
    for i in range(n):
        s = 0.0
        for k in range(m):
            s += A[i, k] * x[k]
        y[i] = s
    return y


@_jit
def _cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@_jit
def skew(v):
    """``[v×]`` with ``[v×] u = v × u``, shape (3, 3) (see ``testbed.attitude.skew``)."""
    S = np.zeros((3, 3))
    S[0, 1] = -v[2]
    S[0, 2] = v[1]
    S[1, 0] = v[2]
    S[1, 2] = -v[0]
    S[2, 0] = -v[1]
    S[2, 1] = v[0]
    return S


@_jit
def _symmetrize(P):
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s


@_jit
def chol_solve(S, B):
    """``S⁻¹ B`` for a symmetric positive definite ``S`` (n, n) by Cholesky, ``B`` (n, m).

    Returns an array of NaN if ``S`` is not positive definite (the caller checks).
    """
    n = S.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return np.full(B.shape, np.nan)
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = S[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    m = B.shape[1]
    X = np.zeros((n, m))
    for c in range(m):
        y = np.zeros(n)
        for i in range(n):
            t = B[i, c]
            for k in range(i):
                t -= L[i, k] * y[k]
            y[i] = t / L[i, i]
        for i in range(n - 1, -1, -1):
            t = y[i]
            for k in range(i + 1, n):
                t -= L[k, i] * X[k, c]
            X[i, c] = t / L[i, i]
    return X


# --------------------------------------------------------------------------------- attitude (compiled twins)
@_jit
def rotvec_to_quat(t):
    """Quaternion of a rotation vector (rad), see ``testbed.attitude.rotvec_to_quat``; shape (4,)."""
    phi = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
    half = 0.5 * phi
    s = math.sin(half) / phi if phi > 1e-6 else 0.5 - phi * phi / 48.0
    q = np.empty(4)
    q[0] = s * t[0]
    q[1] = s * t[1]
    q[2] = s * t[2]
    q[3] = math.cos(half)
    return q


@_jit
def quat_to_rotvec(q):
    """Rotation vector (rad, angle in [0, π]) of a quaternion, see ``testbed.attitude.quat_to_rotvec``."""
    sg = -1.0 if q[3] < 0.0 else 1.0
    v0, v1, v2, w = sg * q[0], sg * q[1], sg * q[2], sg * q[3]
    s = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    phi = 2.0 * math.atan2(s, w)
    scale = phi / s if s > 1e-12 else 2.0
    out = np.empty(3)
    out[0] = scale * v0
    out[1] = scale * v1
    out[2] = scale * v2
    return out


@_jit
def quat_propagate(q, w, dt):
    """Closed form of thesis Eq 4.5 (rate held over ``dt``), see ``testbed.attitude.quat_propagate``."""
    n = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    k = 0.5 * dt * n
    s = math.sin(k) / n if n > 1e-12 else 0.5 * dt
    c = math.cos(k)
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    wx, wy, wz = w[0], w[1], w[2]
    out = np.empty(4)
    out[0] = c * q1 + s * (wz * q2 - wy * q3 + wx * q4)
    out[1] = c * q2 + s * (-wz * q1 + wx * q3 + wy * q4)
    out[2] = c * q3 + s * (wy * q1 - wx * q2 + wz * q4)
    out[3] = c * q4 + s * (-wx * q1 - wy * q2 - wz * q3)
    nq = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3])
    sg = -1.0 if out[3] < 0.0 else 1.0
    for j in range(4):
        out[j] = sg * out[j] / nq
    return out


@_jit
def quat_normalize(q):
    """Unit quaternion with ``q4 >= 0`` (in place and returned)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sg = -1.0 if q[3] < 0.0 else 1.0
    for j in range(4):
        q[j] = sg * q[j] / n
    return q


@_jit
def xi(q):
    """Ξ(q) (4, 3) of Markley & Crassidis Eq 2.88b: ``Ω(ω) q = Ξ(q) ω`` and ``δθ = 2 Ξ(q̂)ᵀ δq``."""
    X = np.empty((4, 3))
    X[0, 0] = q[3]
    X[0, 1] = -q[2]
    X[0, 2] = q[1]
    X[1, 0] = q[2]
    X[1, 1] = q[3]
    X[1, 2] = -q[0]
    X[2, 0] = -q[1]
    X[2, 1] = q[0]
    X[2, 2] = q[3]
    X[3, 0] = -q[0]
    X[3, 1] = -q[1]
    X[3, 2] = -q[2]
    return X


@_jit
def dAv_dq(q, v):
    """Jacobian (3, 4) of ``A(q) v`` with respect to the four (unconstrained) components of ``q``.

    From ``A(q) v = (q4² − |e|²) v + 2 e (eᵀv) − 2 q4 (e × v)`` (thesis Eq 3.10):
    ``∂/∂e = 2[(eᵀv) I + e vᵀ − v eᵀ + q4 [v×]]``, ``∂/∂q4 = 2 (q4 v − e × v)``.
    """
    e0, e1, e2, q4 = q[0], q[1], q[2], q[3]
    ev = e0 * v[0] + e1 * v[1] + e2 * v[2]
    D = np.empty((3, 4))
    e = (e0, e1, e2)
    V = skew(v)
    for i in range(3):
        for j in range(3):
            D[i, j] = 2.0 * ((ev if i == j else 0.0) + e[i] * v[j] - v[i] * e[j] + q4 * V[i, j])
    exv = (e1 * v[2] - e2 * v[1], e2 * v[0] - e0 * v[2], e0 * v[1] - e1 * v[0])
    for i in range(3):
        D[i, 3] = 2.0 * (q4 * v[i] - exv[i])
    return D


@_jit
def tangent_basis(b):
    """Orthonormal basis ``U = [u₁, u₂]`` (3, 2) of the plane perpendicular to the unit vector ``b``.

    ``u₁ = unit(b × a)`` with ``a`` the coordinate axis least aligned with ``b``, ``u₂ = b × u₁``: a
    deterministic choice (the NIS does not depend on it).
    """
    ax = 0
    if abs(b[1]) < abs(b[ax]):
        ax = 1
    if abs(b[2]) < abs(b[ax]):
        ax = 2
    a = np.zeros(3)
    a[ax] = 1.0
    u1 = _cross(b, a)
    n1 = math.sqrt(u1[0] * u1[0] + u1[1] * u1[1] + u1[2] * u1[2])
    for j in range(3):
        u1[j] /= n1
    u2 = _cross(b, u1)
    U = np.empty((3, 2))
    for j in range(3):
        U[j, 0] = u1[j]
        U[j, 1] = u2[j]
    return U


@_jit
def tangent_nis(y, S, b):
    """Normalised innovation squared of a direction measurement, 2 degrees of freedom.

    The innovation ``y = v_meas − b`` (3,) and its covariance ``S`` (3, 3) are projected on the plane
    perpendicular to the predicted unit vector ``b`` (where a unit-vector error lies, DESIGN.md):
    ``NIS = (Uᵀy)ᵀ (Uᵀ S U)⁻¹ (Uᵀ y)`` with ``U`` from :func:`tangent_basis`. This is the one NIS formula of
    every estimator.
    """
    U = tangent_basis(b)
    Ut = U.T.copy()
    y2 = _mv(Ut, y)
    S2 = _mm(_mm(Ut, S), U)
    x = chol_solve(S2, y2.reshape((2, 1)))
    return y2[0] * x[0, 0] + y2[1] * x[1, 0]


# --------------------------------------------------------------------------------- dynamics model
@_jit
def gravity_gradient(n, J, omega_o):
    """Gravity-gradient torque ``3 ω_o² (n̂ × J n̂)`` (N·m), compiled twin of
    ``testbed.disturbances.gravity_gradient_torque`` (with ``μ/r³ = ω_o²``, thesis Eq 3.18–3.19)."""
    Jn = _mv(J, n)
    t = _cross(n, Jn)
    k = 3.0 * omega_o * omega_o
    for j in range(3):
        t[j] *= k
    return t


@_jit
def held_torque(A, dipole_b, B_o, N_w, omega_o, J):
    """Torque held over the step (N·m, body): ``m × (A B_o) − N_w + 3 ω_o² (n̂ × J n̂)``, ``n̂ = A e₃``."""
    B_b = _mv(A, B_o)
    n = np.empty(3)
    for j in range(3):
        n[j] = A[j, 2]
    t = _cross(dipole_b, B_b)
    g = gravity_gradient(n, J, omega_o)
    for j in range(3):
        t[j] += g[j] - N_w[j]
    return t


@_jit
def omega_dot(w, h, tau, J, Jinv):
    """Euler equation ``ω̇ = J⁻¹ (τ − ω × (J ω + h))`` (rad/s²)."""
    H = _mv(J, w)
    for j in range(3):
        H[j] += h[j]
    g = _cross(w, H)
    r = np.empty(3)
    for j in range(3):
        r[j] = tau[j] - g[j]
    return _mv(Jinv, r)


@_jit
def rk4_omega(w0, h0, N_w, tau, J, Jinv, dt, substeps):
    """ω after ``dt`` by RK4 (``substeps`` steps) of :func:`omega_dot` with ``h(t) = h₀ + N_w t``."""
    hs = dt / substeps
    w = w0.copy()
    h = np.empty(3)
    wt = np.empty(3)
    for s in range(substeps):
        t0 = s * hs
        for j in range(3):
            h[j] = h0[j] + N_w[j] * t0
        k1 = omega_dot(w, h, tau, J, Jinv)
        for j in range(3):
            wt[j] = w[j] + 0.5 * hs * k1[j]
            h[j] = h0[j] + N_w[j] * (t0 + 0.5 * hs)
        k2 = omega_dot(wt, h, tau, J, Jinv)
        for j in range(3):
            wt[j] = w[j] + 0.5 * hs * k2[j]
        k3 = omega_dot(wt, h, tau, J, Jinv)
        for j in range(3):
            wt[j] = w[j] + hs * k3[j]
            h[j] = h0[j] + N_w[j] * (t0 + hs)
        k4 = omega_dot(wt, h, tau, J, Jinv)
        for j in range(3):
            w[j] += hs / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    return w


@_jit
def orbit_rate_b(A, omega_o):
    """ORC rate relative to EIC in body, ``A [0, −ω_o, 0]`` (rad/s), shape (3,)."""
    c = np.empty(3)
    for j in range(3):
        c[j] = -omega_o * A[j, 1]
    return c


@_jit
def propagate_state(q, w, dt, J, Jinv, dipole_b, B_o, N_w, h0, omega_o, substeps, kin_end):
    """Mean propagation of ``(q_bo, ω_bi)`` over ``dt``: RK4 for ω, then Eq 4.5 for q.

    ``kin_end`` selects the rate of the closed-form quaternion step: the end-of-step rate ``ω⁻_k`` (thesis
    Eq 4.5 as printed) or, when false, the mean of the start and end rates (second order in dt).
    ``ω_bo = ω_bi − A(q̂) [0, −ω_o, 0]`` with ``A`` of the step start. Returns ``(q, ω)``.
    """
    A = _dcm(q)
    tau = held_torque(A, dipole_b, B_o, N_w, omega_o, J)
    w1 = rk4_omega(w, h0, N_w, tau, J, Jinv, dt, substeps)
    c = orbit_rate_b(A, omega_o)
    wk = np.empty(3)
    for j in range(3):
        wk[j] = (w1[j] if kin_end else 0.5 * (w[j] + w1[j])) - c[j]
    return quat_propagate(q, wk, dt), w1


@_jit
def torque_jacobians(A, w, h, dipole_b, B_o, omega_o, J):
    """Jacobians of the body torque ``τ(δθ, δω) − ω × (Jω + h)`` (before ``J⁻¹``).

    Returns ``(T_b, T_n, T_w)``: ``∂τ/∂b = [m×]`` for the field in body ``b = A B_o``, ``∂τ_gg/∂n̂ =
    3ω_o²([n̂×]J − [(Jn̂)×])`` for the nadir in body, and ``∂/∂ω = [(Jω + h)×] − [ω×] J``.
    """
    n = np.empty(3)
    for j in range(3):
        n[j] = A[j, 2]
    Jn = _mv(J, n)
    k = 3.0 * omega_o * omega_o
    T_n = _mm(skew(n), J)
    SJn = skew(Jn)
    for i in range(3):
        for j in range(3):
            T_n[i, j] = k * (T_n[i, j] - SJn[i, j])
    H = _mv(J, w)
    for j in range(3):
        H[j] += h[j]
    T_w = skew(H)
    WJ = _mm(skew(w), J)
    for i in range(3):
        for j in range(3):
            T_w[i, j] -= WJ[i, j]
    return skew(dipole_b), T_n, T_w


@_jit
def mekf_F(q, w, h, dipole_b, B_o, omega_o, J, Jinv):
    """Error-state matrix F (6, 6) of ``[δθ, δω]`` (body-frame small angle, rate error).

    ``δθ̇ = −[ω̂×] δθ + δω`` (the ORC rotation cancels: ``q_bi = q_bo ⊗ q_oi`` with ``q_oi`` known, so δθ is
    also the error of ``q_bi``); ``δω̇ = J⁻¹ ([m×][b×] + ∂τ_gg/∂n̂ [n̂×]) δθ + J⁻¹([(Jω̂+h)×] − [ω̂×]J) δω``
    using ``∂(A_true v)/∂δθ = [(A v)×]`` (from ``A_true ≈ (I − [δθ×]) Â``).
    """
    A = _dcm(q)
    T_b, T_n, T_w = torque_jacobians(A, w, h, dipole_b, B_o, omega_o, J)
    b = _mv(A, B_o)
    n = np.empty(3)
    for j in range(3):
        n[j] = A[j, 2]
    Tt = _mm(T_b, skew(b))
    Tn = _mm(T_n, skew(n))
    for i in range(3):
        for j in range(3):
            Tt[i, j] += Tn[i, j]
    F = np.zeros((6, 6))
    Wx = skew(w)
    Ftw = _mm(Jinv, Tt)
    Fww = _mm(Jinv, T_w)
    for i in range(3):
        F[i, i + 3] = 1.0
        for j in range(3):
            F[i, j] = -Wx[i, j]
            F[i + 3, j] = Ftw[i, j]
            F[i + 3, j + 3] = Fww[i, j]
    return F


@_jit
def thesis_F(q, w, h, dipole_b, B_o, omega_o, J, Jinv):
    """Matrix F = ∂f/∂x (7, 7) of the thesis EKF's state ``x = [q (4), ω_bi (3)]`` (Eq 4.3).

    ``q̇ = ½ Ω(ω_bo) q`` with ``ω_bo = ω − A(q) c``: ``∂q̇/∂q = ½ Ω(ω_bo) − ½ Ξ(q) ∂(A(q) c)/∂q``,
    ``∂q̇/∂ω = ½ Ξ(q)``; ``∂ω̇/∂q = J⁻¹([m×] ∂(A B_o)/∂q + ∂τ_gg/∂n̂ ∂(A e₃)/∂q)``,
    ``∂ω̇/∂ω = J⁻¹([(Jω+h)×] − [ω×]J)``. All with respect to the raw (additive) quaternion components.
    """
    A = _dcm(q)
    T_b, T_n, T_w = torque_jacobians(A, w, h, dipole_b, B_o, omega_o, J)
    c_o = np.zeros(3)
    c_o[1] = -omega_o
    e3 = np.zeros(3)
    e3[2] = 1.0
    c = orbit_rate_b(A, omega_o)
    w_bo = np.empty(3)
    for j in range(3):
        w_bo[j] = w[j] - c[j]
    X = xi(q)
    Dc = dAv_dq(q, c_o)
    XDc = _mm(X, Dc)
    F = np.zeros((7, 7))
    wx, wy, wz = w_bo[0], w_bo[1], w_bo[2]
    Om = np.zeros((4, 4))
    Om[0, 1], Om[0, 2], Om[0, 3] = wz, -wy, wx
    Om[1, 0], Om[1, 2], Om[1, 3] = -wz, wx, wy
    Om[2, 0], Om[2, 1], Om[2, 3] = wy, -wx, wz
    Om[3, 0], Om[3, 1], Om[3, 2] = -wx, -wy, -wz
    for i in range(4):
        for j in range(4):
            F[i, j] = 0.5 * (Om[i, j] - XDc[i, j])
        for j in range(3):
            F[i, 4 + j] = 0.5 * X[i, j]
    Tq = _mm(T_b, dAv_dq(q, B_o))
    Tn = _mm(T_n, dAv_dq(q, e3))
    for i in range(3):
        for j in range(4):
            Tq[i, j] += Tn[i, j]
    Fwq = _mm(Jinv, Tq)
    Fww = _mm(Jinv, T_w)
    for i in range(3):
        for j in range(4):
            F[4 + i, j] = Fwq[i, j]
        for j in range(3):
            F[4 + i, 4 + j] = Fww[i, j]
    return F


@_jit
def taylor_phi(F, dt):
    """Transition matrix ``Φ ≈ I + F dt + F² dt²/2`` (thesis Eq 4.12)."""
    n = F.shape[0]
    F2 = _mm(F, F)
    Phi = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            Phi[i, j] = (1.0 if i == j else 0.0) + F[i, j] * dt + 0.5 * F2[i, j] * dt * dt
    return Phi


@_jit
def discrete_q(F, Qc, dt):
    """Discrete process noise ``Q_d ≈ Qc dt + (F Qc + Qc Fᵀ) dt²/2 + F Qc Fᵀ dt³/3``.

    The second-order expansion of ``∫₀^dt Φ(s) Qc Φ(s)ᵀ ds`` with ``Φ(s) ≈ I + F s``: for white torque noise
    on δω̇ it gives the kinematic coupling (``dt²/2`` cross terms, ``dt³/3`` on δθ) that a plain ``Qc dt``
    would miss.
    """
    n = F.shape[0]
    FQ = _mm(F, Qc)
    FQF = _mm(FQ, F.T.copy())
    Qd = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            Qd[i, j] = Qc[i, j] * dt + 0.5 * (FQ[i, j] + FQ[j, i]) * dt * dt + FQF[i, j] * dt * dt * dt / 3.0
    return Qd


@_jit
def propagate_cov(P, Phi, Qd):
    """``Φ P Φᵀ + Q_d`` (symmetrised)."""
    Pn = _mm(_mm(Phi, P), Phi.T.copy())
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            Pn[i, j] += Qd[i, j]
    _symmetrize(Pn)
    return Pn


@_jit
def torque_qc(Jinv, torque_psd, attitude_psd):
    """Continuous process noise Qc (6, 6) of ``[δθ, δω]``: ``attitude_psd I`` (rad²/s) on δθ̇ and
    ``J⁻¹ (torque_psd I) J⁻ᵀ`` on δω̇ (white torque noise of PSD ``torque_psd`` N²·m²·s per axis)."""
    Qc = np.zeros((6, 6))
    for i in range(3):
        Qc[i, i] = attitude_psd
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += Jinv[i, k] * Jinv[j, k]
            Qc[3 + i, 3 + j] = torque_psd * s
    return Qc


# --------------------------------------------------------------------------------- MEKF
@_jit
def mekf_propagate_dynamics(q, x2, P, dt, J, Jinv, dipole_b, B_o, N_w, h0, omega_o, substeps,
                            torque_psd, attitude_psd, tau_c, tau_sigma):
    """Dynamics-form MEKF time update over ``dt``: returns ``(q, x2, P)``.

    ``x2 = ω̂`` (P 6×6) or ``x2 = [ω̂, τ̂_d]`` (P 9×9) with an unmodelled body torque ``τ_d`` (N·m) modelled
    as a first-order Gauss–Markov process of time constant ``tau_c`` (s) and stationary σ ``tau_sigma`` per
    axis: ``τ̇_d = −τ_d/τ_c + w``, PSD of w ``2 σ²/τ_c``; its mean decays by ``exp(−dt/τ_c)``.
    F is evaluated at the step start; ``Φ = I + F dt + F² dt²/2`` (its truncation error, ``‖F dt‖³/6``, is
    below 2e-3 even at the wheels' momentum limit, where ``‖J⁻¹[h×]‖`` ≈ 0.2 rad/s; ~1e-7 at the few
    mN·m·s of the thesis runs); ``Q_d`` from :func:`discrete_q`.
    """
    n = P.shape[0]
    w = x2[:3].copy()
    B_held = dipole_b
    Nw = N_w.copy()
    if n == 9:
        for j in range(3):
            Nw[j] -= x2[3 + j]  # the estimated disturbance acts like a negative wheel torque on the body
    F6 = mekf_F(q, w, h0, dipole_b, B_o, omega_o, J, Jinv)
    q1, w1 = propagate_state(q, w, dt, J, Jinv, B_held, B_o, Nw, h0, omega_o, substeps, False)
    Qc6 = torque_qc(Jinv, torque_psd, attitude_psd)
    if n == 6:
        F = F6
        Qc = Qc6
    else:
        F = np.zeros((9, 9))
        Qc = np.zeros((9, 9))
        for i in range(6):
            for j in range(6):
                F[i, j] = F6[i, j]
                Qc[i, j] = Qc6[i, j]
        for i in range(3):
            for j in range(3):
                F[3 + i, 6 + j] = Jinv[i, j]
            F[6 + i, 6 + i] = -1.0 / tau_c
            Qc[6 + i, 6 + i] = 2.0 * tau_sigma * tau_sigma / tau_c
    Phi = taylor_phi(F, dt)
    Qd = discrete_q(F, Qc, dt)
    x2n = x2.copy()
    for j in range(3):
        x2n[j] = w1[j]
    if n == 9:
        decay = math.exp(-dt / tau_c)
        for j in range(3):
            x2n[3 + j] = x2[3 + j] * decay
    return q1, x2n, propagate_cov(P, Phi, Qd)


@_jit
def mekf_propagate_gyro(q, beta, P, dt, g_prev, g_now, omega_o, sigma_v, sigma_u):
    """Gyro-form MEKF time update (Markley & Crassidis §6.2.2) of ``q̂``, the bias ``β̂`` and ``P`` of
    ``[δθ, δβ]``.

    ``ω̂ = ½(g_{k−1} + g_k) − β̂`` (trapezoid: the truth rate changes within the step), ``q̂`` by Eq 4.5
    with ``ω̂_bo = ω̂ − A(q̂)[0, −ω_o, 0]``; ``F = [[−[ω̂×], −I], [0, 0]]``, ``Φ = I + F dt + F² dt²/2``;
    ``Q_d = [[(σ_v² dt + σ_u² dt³/3) I, −σ_u² dt²/2 I], [−σ_u² dt²/2 I, σ_u² dt I]]`` (Farrenkopf) with
    ``σ_v² = σ_sample² dt`` for a gyro of white noise ``σ_sample`` (rad/s per sample), bias walk
    ``σ_u`` (rad/s/√s).
    """
    A = _dcm(q)
    c = orbit_rate_b(A, omega_o)
    w = np.empty(3)
    wbo = np.empty(3)
    for j in range(3):
        w[j] = 0.5 * (g_prev[j] + g_now[j]) - beta[j]
        wbo[j] = w[j] - c[j]
    q1 = quat_propagate(q, wbo, dt)
    F = np.zeros((6, 6))
    Wx = skew(w)
    for i in range(3):
        F[i, i + 3] = -1.0
        for j in range(3):
            F[i, j] = -Wx[i, j]
    Phi = taylor_phi(F, dt)
    sv2 = sigma_v * sigma_v * dt
    su2 = sigma_u * sigma_u
    Qd = np.zeros((6, 6))
    for i in range(3):
        Qd[i, i] = sv2 * dt + su2 * dt * dt * dt / 3.0
        Qd[i, i + 3] = -0.5 * su2 * dt * dt
        Qd[i + 3, i] = -0.5 * su2 * dt * dt
        Qd[i + 3, i + 3] = su2 * dt
    return q1, propagate_cov(P, Phi, Qd)


@_jit
def robust_weight(r, loss, gamma):
    """IRLS weight ``ψ(r)/r`` of the M-estimator ``loss`` at a whitened residual ``r >= 0``.

    Huber: ``min(1, γ/r)``; Cauchy: ``1/(1 + (r/γ)²)``; Tukey biweight: ``(1 − (r/γ)²)²`` for ``r < γ``, else 0.
    """
    if loss == LOSS_HUBER:
        return 1.0 if r <= gamma else gamma / r
    if loss == LOSS_CAUCHY:
        u = r / gamma
        return 1.0 / (1.0 + u * u)
    if loss == LOSS_TUKEY:
        if r >= gamma:
            return 0.0
        u = r / gamma
        return (1.0 - u * u) * (1.0 - u * u)
    return 1.0


@_jit
def _joseph_reset(q, x2, P, K, H, y, r_var):
    """Joseph update ``P⁺ = (I − KH) P (I − KH)ᵀ + r_var K Kᵀ``, state ``δx = K y`` and the
    multiplicative reset ``q ← δq(δθ) ⊗ q``, ``x₂ ← x₂ + δx₂``. Returns ``(q, x2, P)``."""
    n = P.shape[0]
    dx = _mv(K, y)
    IKH = _mm(K, H)
    for i in range(n):
        for j in range(n):
            IKH[i, j] = (1.0 if i == j else 0.0) - IKH[i, j]
    Pn = _mm(_mm(IKH, P), IKH.T.copy())
    KKt = _mm(K, K.T.copy())
    for i in range(n):
        for j in range(n):
            Pn[i, j] += r_var * KKt[i, j]
    _symmetrize(Pn)
    dth = dx[:3].copy()
    qn = quat_normalize(_qmul(rotvec_to_quat(dth), q))
    x2n = x2.copy()
    for j in range(n - 3):
        x2n[j] += dx[3 + j]
    return qn, x2n, Pn


@_jit
def _irls_gain(P, H, y, r_var, m, loss, gamma, max_iter):
    """Kalman gain of a robust (IRLS) update with the measurement covariance ``r_var I_m / w``.

    The update minimises ``½‖δx‖²_{P⁻¹} + Σ ρ(ζ)`` over the whitened posterior residual
    ``ζ = (y − H δx)/√r_var`` (Karlgaard & Schaub 2007, regression form; the prior rows are left quadratic);
    ``r = ‖ζ‖/√m`` is the residual per degree of freedom, so the weight is rotation invariant and reduces to
    the scalar case for m = 1. Returns ``(K, w, iterations)``; ``loss = LOSS_NONE`` gives the Kalman gain.
    """
    PHt = _mm(P, H.T.copy())
    HPHt = _mm(H, PHt)
    w = 1.0
    it = 0
    K = np.zeros((P.shape[0], m))
    while True:
        it += 1
        if w < W_MIN:
            K = np.zeros((P.shape[0], m))
            w = 0.0
            break
        S = HPHt.copy()
        for i in range(m):
            S[i, i] += r_var / w
        K = chol_solve(S, PHt.T.copy()).T.copy()
        if loss == LOSS_NONE or it >= max_iter:
            break
        dx = _mv(K, y)
        res = y - _mv(H, dx)
        ss = 0.0
        for i in range(m):
            ss += res[i] * res[i]
        r = math.sqrt(ss / r_var / m)
        w_new = robust_weight(r, loss, gamma)
        if abs(w_new - w) < IRLS_TOL:
            break
        w = w_new
    return K, w, it


@_jit
def direction_update(q, x2, P, v_b, v_o, sigma, loss, gamma, max_iter, innov, S3):
    """One direction-sensor update of the MEKF (any second state block), in the tangent plane.

    Prediction ``b = A(q̂) v_o``; the error of the measured unit vector lies in the plane perpendicular to b,
    so the 3-vector model ``v_b = b + [b×] δθ + noise`` (``H₃ = [[b×], 0]``, R = σ² I₃; sign from
    ``A_true ≈ (I − [δθ×]) Â``) is projected on the basis U of :func:`tangent_basis`: ``y = Uᵀ v_b``,
    ``H = Uᵀ [[b×], 0]``, ``R = σ² I₂`` — exactly the information the 3-D form carries, with a 2×2 S.
    Writes the innovation ``v_b − b`` to ``innov`` (3,) and ``S₃ = H₃ P H₃ᵀ + σ² I₃`` to ``S3`` (3, 3).
    Returns ``(q, x2, P, nis, weight, iterations)`` (NIS of the prior innovation, 2 dof).
    """
    A = _dcm(q)
    b = _mv(A, v_o)
    for j in range(3):
        innov[j] = v_b[j] - b[j]
    Bx = skew(b)
    Ptt = P[:3, :3].copy()
    S = _mm(_mm(Bx, Ptt), Bx.T.copy())
    s2 = sigma * sigma
    for i in range(3):
        for j in range(3):
            S3[i, j] = S[i, j] + (s2 if i == j else 0.0)
    nis = tangent_nis(innov, S3, b)
    U = tangent_basis(b)
    Ut = U.T.copy()
    G = _mm(Ut, Bx)
    n = P.shape[0]
    H = np.zeros((2, n))
    for i in range(2):
        for j in range(3):
            H[i, j] = G[i, j]
    y = _mv(Ut, innov)
    K, w, it = _irls_gain(P, H, y, s2, 2, loss, gamma, max_iter)
    if w == 0.0:
        return q, x2, P, nis, w, it
    qn, x2n, Pn = _joseph_reset(q, x2, P, K, H, y, s2 / w)
    return qn, x2n, Pn, nis, w, it


@_jit
def attitude_update(q, x2, P, q_meas, sigma, loss, gamma, max_iter, innov, S3):
    """Full-attitude (star tracker) update: ``y = δθ_meas`` of ``q_meas = δq ⊗ q̂``, ``H = [I₃, 0]``,
    ``R = σ² I₃``. Writes ``y`` and ``S₃ = P_θθ + σ² I₃``; returns ``(q, x2, P, nis (3 dof), w, it)``."""
    dq = _qmul(q_meas, np.array([-q[0], -q[1], -q[2], q[3]]))
    y = quat_to_rotvec(dq)
    n = P.shape[0]
    H = np.zeros((3, n))
    s2 = sigma * sigma
    for i in range(3):
        H[i, i] = 1.0
        innov[i] = y[i]
        for j in range(3):
            S3[i, j] = P[i, j] + (s2 if i == j else 0.0)
    x = chol_solve(S3, y.reshape((3, 1)))
    nis = y[0] * x[0, 0] + y[1] * x[1, 0] + y[2] * x[2, 0]
    K, w, it = _irls_gain(P, H, y, s2, 3, loss, gamma, max_iter)
    if w == 0.0:
        return q, x2, P, nis, w, it
    qn, x2n, Pn = _joseph_reset(q, x2, P, K, H, y, s2 / w)
    return qn, x2n, Pn, nis, w, it


@_jit
def star_to_q_bo(q_bi, A_oi):
    """``q_bo = q_bi ⊗ q_oi⁻¹`` with ``q_oi`` of the onboard ``A_oi`` (Shepperd)."""
    q_oi = _q_from_dcm(A_oi)
    return quat_normalize(_qmul(q_bi, np.array([-q_oi[0], -q_oi[1], -q_oi[2], q_oi[3]])))


@_jit
def mekf_step(q, x2, P, mode, dt, J, Jinv, dipole_b, B_o, N_w, h0, omega_o, substeps, torque_psd,
              attitude_psd, tau_c, tau_sigma, g_prev, g_now, sigma_v, sigma_u, n_dir, V_b, V_o, sig, star_on, q_star,
              A_oi, star_sigma, loss, gamma, max_iter, innov, S3, nis, wts, iters):
    """One whole MEKF step (time update, then sequential updates): returns ``(q, x2, P)``.

    ``mode`` 0: dynamics form (``x2 = ω̂``); 1: gyro form (``x2 = β̂``). Direction measurements are the first
    ``n_dir`` rows of ``V_b``, ``V_o`` (unit vectors) and ``sig``, already in the update order; the star
    tracker (``star_on``) comes last in row ``n_dir`` of the outputs ``innov`` (·, 3), ``S3`` (·, 3, 3),
    ``nis``, ``wts``, ``iters``.
    """
    if dt > 0.0:
        if mode == 0:
            q, x2, P = mekf_propagate_dynamics(q, x2, P, dt, J, Jinv, dipole_b, B_o, N_w, h0, omega_o,
                                               substeps, torque_psd, attitude_psd, tau_c, tau_sigma)
        else:
            q, P = mekf_propagate_gyro(q, x2, P, dt, g_prev, g_now, omega_o, sigma_v, sigma_u)
    for i in range(n_dir):
        q, x2, P, nis[i], wts[i], iters[i] = direction_update(q, x2, P, V_b[i], V_o[i], sig[i], loss, gamma,
                                                              max_iter, innov[i], S3[i])
    if star_on:
        qm = star_to_q_bo(q_star, A_oi)
        q, x2, P, nis[n_dir], wts[n_dir], iters[n_dir] = attitude_update(q, x2, P, qm, star_sigma, loss, gamma,
                                                                         max_iter, innov[n_dir], S3[n_dir])
    return q, x2, P


# --------------------------------------------------------------------------------- the pure-Python twin
_PURE_MODULE: ModuleType | None = None


def pure_python() -> ModuleType:
    """This module executed without numba (same source; for readability, debugging and the equality test)."""
    global _PURE_MODULE
    if _PURE:
        return sys.modules[__name__]
    if _PURE_MODULE is None:
        spec = importlib.util.spec_from_file_location(__name__ + "_pure", __file__)
        mod = importlib.util.module_from_spec(spec)
        mod.__dict__["_PURE_PYTHON"] = True
        spec.loader.exec_module(mod)
        _PURE_MODULE = mod
    return _PURE_MODULE


def backend(name: str) -> ModuleType:
    """The kernel namespace of a backend: ``"numba"`` (compiled) or ``"python"``."""
    if name == "numba":
        return sys.modules[__name__]
    if name == "python":
        return pure_python()
    raise ValueError(f"backend: must be 'numba' or 'python', got {name!r}")
