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
The single-step forms of :mod:`testbed` formulas (gravity gradient, quaternion propagation and normalisation,
rotation vectors, skew) are testbed's own kernels (:mod:`testbed.kernels`), imported here.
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
# formulas of testbed (one implementation each, testbed.kernels), re-exported under the names used here
skew = _tk.skew.py_func if _PURE else _tk.skew
rotvec_to_quat = _tk.rotvec_to_quat.py_func if _PURE else _tk.rotvec_to_quat
quat_to_rotvec = _tk.quat_to_rotvec.py_func if _PURE else _tk.quat_to_rotvec
quat_propagate = _tk.quat_propagate.py_func if _PURE else _tk.quat_propagate
quat_normalize = _tk.quat_normalize.py_func if _PURE else _tk.quat_normalize
gravity_gradient = _tk.gravity_gradient.py_func if _PURE else _tk.gravity_gradient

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


_cross = _tk.cross.py_func if _PURE else _tk.cross


@_jit
def _symmetrize(P):
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s


@_jit
def _cholesky(S):
    """Lower Cholesky factor of a symmetric positive definite (m, m) ``S``; NaN-filled if it is not."""
    n = S.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            L[:, :] = np.nan
            return L
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = S[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    return L


@_jit
def _gain(PHt, S):
    """``K = PHt S⁻¹`` (n, m) for a symmetric positive definite ``S`` (m, m), by Cholesky (no inverse)."""
    L = _cholesky(S)
    n, m = PHt.shape
    K = np.empty((n, m))
    y = np.empty(m)
    for r in range(n):
        for i in range(m):
            t = PHt[r, i]
            for k in range(i):
                t -= L[i, k] * y[k]
            y[i] = t / L[i, i]
        for i in range(m - 1, -1, -1):
            t = y[i]
            for k in range(i + 1, m):
                t -= L[k, i] * K[r, k]
            K[r, i] = t / L[i, i]
    return K


@_jit
def chol_solve(S, B):
    """``S⁻¹ B`` for a symmetric positive definite ``S`` (n, n) by Cholesky, ``B`` (n, m).

    Returns NaN entries if ``S`` is not positive definite (the caller checks).
    """
    return _gain(B.T.copy(), S).T.copy()


@_jit
def _mmT(A, B):
    """``A @ B.T``."""
    n, m = A.shape
    p = B.shape[0]
    C = np.zeros((n, p))
    for i in range(n):
        for j in range(p):
            s = 0.0
            for k in range(m):
                s += A[i, k] * B[j, k]
            C[i, j] = s
    return C


# --------------------------------------------------------------------------------- attitude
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
def sphere_residual(z1, z2, c):
    """Full-sphere direction residual (2,) from the tangent coordinates of the measured vector.

    ``(z1, z2) = Uᵀ v`` are the coordinates of the measured unit vector ``v`` in the tangent plane of the
    predicted unit vector ``b`` (``‖(z1, z2)‖ = sin θ``) and ``c = bᵀv = cos θ``. Returns
    ``θ (z1, z2)/‖(z1, z2)‖`` with ``θ = atan2(sin θ, cos θ) ∈ [0, π]``: the tangent-plane residual rescaled
    from the chord-like ``sin θ`` (which returns to zero at the antipode) to the angle θ itself, so its norm
    grows monotonically up to 180°. It is the rotation-vector residual ``θ · unit(v × b)`` (the rotation that
    turns ``v`` onto ``b``) in the tangent basis ``−[b×] U``; to first order it equals ``Uᵀ(v − b)``
    (``θ/sin θ = 1 + θ²/6 + …``). At the exact antipode (``sin θ = 0``, ``c < 0``) the direction is
    undefined and ``(π, 0)`` (along ``u₁``) is returned: a deterministic choice, the norm is what matters.
    """
    s = math.sqrt(z1 * z1 + z2 * z2)
    th = math.atan2(s, c)
    r = np.empty(2)
    if s == 0.0:
        r[0] = th
        r[1] = 0.0
        return r
    k = th / s
    r[0] = k * z1
    r[1] = k * z2
    return r


@_jit
def direction_residual(v, b, U):
    """Full-sphere residual (2,) of the measured unit vector ``v`` (3,) against the predicted unit vector
    ``b`` (3,), in the tangent basis ``U`` (3, 2) of :func:`tangent_basis` (``b``): :func:`sphere_residual`
    of ``Uᵀv`` and ``bᵀv``. The linear model of the MEKF is ``r = Uᵀ[b×] δθ + noise`` (``R = σ² I₂``)."""
    z1 = U[0, 0] * v[0] + U[1, 0] * v[1] + U[2, 0] * v[2]
    z2 = U[0, 1] * v[0] + U[1, 1] * v[1] + U[2, 1] * v[2]
    c = b[0] * v[0] + b[1] * v[1] + b[2] * v[2]
    return sphere_residual(z1, z2, c)


@_jit
def direction_nis(v, S, b):
    """Normalised innovation squared of a direction measurement, 2 degrees of freedom, full sphere.

    ``v`` (3,) the measured unit vector, ``b`` (3,) the predicted unit vector, ``S`` (3, 3) the covariance of
    the innovation ``v − b`` (``[b×] P_θθ [b×]ᵀ + R``). With the basis ``U`` of :func:`tangent_basis` and the
    full-sphere residual ``r`` of :func:`direction_residual`: ``NIS = rᵀ (Uᵀ S U)⁻¹ r``. It equals the
    tangent-plane NIS ``(Uᵀy)ᵀ(UᵀSU)⁻¹(Uᵀy)`` times ``(θ/sin θ)²``, so it is the same statistic to first
    order, but grows as ``θ²`` up to 180° (the tangent form is blind at the antipode). This is the one NIS
    formula of every estimator and gate.
    """
    U = tangent_basis(b)
    r = direction_residual(v, b, U)
    Ut = U.T.copy()
    S2 = _mm(_mm(Ut, S), U)
    x = chol_solve(S2, r.reshape((2, 1)))
    return r[0] * x[0, 0] + r[1] * x[1, 0]


@_jit
def direction_rotvec(b, v):
    """Rotation-vector residual (3,) ``θ · unit(v × b)`` of the measured unit ``v`` against the predicted
    unit ``b``: the rotation (rad, angle θ ∈ [0, π]) that turns ``v`` onto ``b``; perpendicular to ``b``.
    For ``v = exp(−[δθ×]) b`` (the measurement model of the body-frame error ``δθ``) it is ``(I − bbᵀ) δθ``
    to first order. ``θ = π`` exactly: ``π u₁`` of :func:`tangent_basis` (direction undefined)."""
    c = _cross(v, b)
    s = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    th = math.atan2(s, b[0] * v[0] + b[1] * v[1] + b[2] * v[2])
    if s == 0.0:
        U = tangent_basis(b)
        for j in range(3):
            c[j] = th * U[j, 0]
        return c
    k = th / s
    for j in range(3):
        c[j] *= k
    return c


@_jit
def direction_rotvec_jacobian(b, v):
    """Jacobian (3, 3) of :func:`direction_rotvec` ``(b(δθ), v)`` with respect to the body-frame right
    perturbation of the predicted attitude, ``b(δθ) = exp(−[δθ×]) b`` (``q = δq(δθ) ⊗ q̂``), at ``δθ = 0``.

    With ``c = v × b``, ``sin θ = ‖c‖``, ``cos θ = vᵀb``, ``f = θ/sin θ`` and
    ``g = (sin θ − θ cos θ)/sin³ θ`` (→ 1/3 + 2θ²/15 as θ → 0): ``J = −g c cᵀ + f [v×][b×]``, which is
    ``−(I − bbᵀ)`` at ``v = b``. Singular as θ → π (the residual's direction is undefined there); the filters
    use the measurement-model Jacobian at the estimate, ``Uᵀ[b×]`` (module docs).
    """
    c = _cross(v, b)
    s = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    cth = b[0] * v[0] + b[1] * v[1] + b[2] * v[2]
    th = math.atan2(s, cth)
    if s < 1e-4 and cth > 0.0:
        f = 1.0 + th * th / 6.0
        g = 1.0 / 3.0 + 2.0 * th * th / 15.0
    else:
        f = th / s
        g = (s - th * cth) / (s * s * s)
    M = _mm(skew(v), skew(b))
    J = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            J[i, j] = f * M[i, j] - g * c[i] * c[j]
    return J


# --------------------------------------------------------------------------------- dynamics model
@_jit
def held_torque(A, dipole_b, B_o, N_w, n_gg, J):
    """Torque held over the step (N·m, body): ``m × (A B_o) − N_w + 3 n_gg² (n̂ × J n̂)``, ``n̂ = A e₃``
    (``n_gg`` as in :func:`gravity_gradient`)."""
    B_b = _mv(A, B_o)
    n = np.empty(3)
    for j in range(3):
        n[j] = A[j, 2]
    t = _cross(dipole_b, B_b)
    g = gravity_gradient(n, J, n_gg)
    for j in range(3):
        t[j] += g[j] - N_w[j]
    return t


@_jit
def omega_dot(w, h, tau, J, Jinv):
    """Euler equation ``ω̇ = J⁻¹ (τ − ω × (J ω + h))`` (rad/s²), shape (3,)."""
    a0, a1, a2 = _omega_dot3(w[0], w[1], w[2], h[0], h[1], h[2], tau, J, Jinv)
    out = np.empty(3)
    out[0], out[1], out[2] = a0, a1, a2
    return out


@_jit
def _omega_dot3(w0, w1, w2, h0, h1, h2, tau, J, Jinv):
    # scalar form of omega_dot (no allocation: it runs 4× per RK4 step)
    H0 = J[0, 0] * w0 + J[0, 1] * w1 + J[0, 2] * w2 + h0
    H1 = J[1, 0] * w0 + J[1, 1] * w1 + J[1, 2] * w2 + h1
    H2 = J[2, 0] * w0 + J[2, 1] * w1 + J[2, 2] * w2 + h2
    r0 = tau[0] - (w1 * H2 - w2 * H1)
    r1 = tau[1] - (w2 * H0 - w0 * H2)
    r2 = tau[2] - (w0 * H1 - w1 * H0)
    return (Jinv[0, 0] * r0 + Jinv[0, 1] * r1 + Jinv[0, 2] * r2,
            Jinv[1, 0] * r0 + Jinv[1, 1] * r1 + Jinv[1, 2] * r2,
            Jinv[2, 0] * r0 + Jinv[2, 1] * r1 + Jinv[2, 2] * r2)


@_jit
def rk4_omega(w0, h0, N_w, tau, J, Jinv, dt, substeps):
    """ω after ``dt`` by RK4 (``substeps`` steps) of :func:`omega_dot` with ``h(t) = h₀ + N_w t``."""
    hs = dt / substeps
    x0, x1, x2 = w0[0], w0[1], w0[2]
    for s in range(substeps):
        t0 = s * hs
        tm = t0 + 0.5 * hs
        te = t0 + hs
        a0, a1, a2 = _omega_dot3(x0, x1, x2, h0[0] + N_w[0] * t0, h0[1] + N_w[1] * t0, h0[2] + N_w[2] * t0,
                                 tau, J, Jinv)
        hm0, hm1, hm2 = h0[0] + N_w[0] * tm, h0[1] + N_w[1] * tm, h0[2] + N_w[2] * tm
        b0, b1, b2 = _omega_dot3(x0 + 0.5 * hs * a0, x1 + 0.5 * hs * a1, x2 + 0.5 * hs * a2, hm0, hm1, hm2,
                                 tau, J, Jinv)
        c0, c1, c2 = _omega_dot3(x0 + 0.5 * hs * b0, x1 + 0.5 * hs * b1, x2 + 0.5 * hs * b2, hm0, hm1, hm2,
                                 tau, J, Jinv)
        d0, d1, d2 = _omega_dot3(x0 + hs * c0, x1 + hs * c1, x2 + hs * c2, h0[0] + N_w[0] * te,
                                 h0[1] + N_w[1] * te, h0[2] + N_w[2] * te, tau, J, Jinv)
        x0 += hs / 6.0 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
        x1 += hs / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        x2 += hs / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    w = np.empty(3)
    w[0], w[1], w[2] = x0, x1, x2
    return w


@_jit
def orbit_rate_b(A, omega_o):
    """ORC rate relative to EIC in body, ``A [0, −ω_o, 0]`` (rad/s), shape (3,)."""
    c = np.empty(3)
    for j in range(3):
        c[j] = -omega_o * A[j, 1]
    return c


KIN_END = 0  # Eq 4.5 with the end-of-step rate (the thesis as printed)
KIN_MEAN = 1  # Eq 4.5 with the mean of the start and end rates
KIN_INERTIAL = 2  # q_bi = q_bo ⊗ q_oi propagated with the mean ω_bi, then q_bo = q_bi ⊗ q_oi⁻¹ (onboard A_oi)
KIN_INERTIAL_GG_MEAN = 3  # KIN_INERTIAL with the gravity-gradient torque averaged over the step (the MEKF's)


@_jit
def _inertial_step(q, w, w1, dt, A_oi0, A_oi1):
    """``q_bo`` after ``dt``: ``q_bi = q_bo ⊗ q_oi`` (``A_oi0``) turned by Eq 4.5 with the mean of ``w`` and
    ``w1``, then ``q_bo = q_bi ⊗ q_oi⁻¹`` with ``A_oi1`` (:data:`KIN_INERTIAL`)."""
    wk = np.empty(3)
    for j in range(3):
        wk[j] = 0.5 * (w[j] + w1[j])
    q0 = _q_from_dcm(A_oi0)
    q1 = _q_from_dcm(A_oi1)
    q_bi = quat_propagate(_qmul(q, q0), wk, dt)
    return quat_normalize(_qmul(q_bi, np.array([-q1[0], -q1[1], -q1[2], q1[3]])))


@_jit
def propagate_state(q, w, dt, J, Jinv, dipole_b, B_o, N_w, h0, omega_o, tau_d, substeps, kin, A_oi0, A_oi1):
    """Mean propagation of ``(q_bo, ω_bi)`` over ``dt``: RK4 for ω, then a closed-form quaternion step.

    ``kin`` selects the quaternion step: :data:`KIN_END` (thesis Eq 4.5 as printed: ``ω_bo`` from the
    end-of-step rate ``ω⁻_k``), :data:`KIN_MEAN` (Eq 4.5 with the mean of the start and end rates), both with
    ``ω_bo = ω_bi − A(q̂) [0, −ω_o, 0]`` and ``A`` of the step start; or :data:`KIN_INERTIAL`: the inertial
    attitude ``q_bi = q_bo ⊗ q_oi`` (``q_oi`` of the onboard ``A_oi0`` of the step start) is propagated by
    Eq 4.5 with the mean ``ω_bi`` and turned back with ``A_oi1`` of the step end — this removes the error
    of holding the ORC rate's body components over the step (≈ ω_o²dt²/2 ≈ 6e-7 rad per step when
    inertially pointing). :data:`KIN_INERTIAL_GG_MEAN` (the MEKF's) is :data:`KIN_INERTIAL` with the
    gravity-gradient torque of the step taken as the mean of its values at the step-start attitude and at the
    predicted step-end attitude (trapezoid; a second RK4 pass), instead of held at the step start: nadir
    turns in body at the ORC rate when inertially pointing, and the held value is off by half the torque's
    change over the step (measured ≈ 1e-9 rad/s per step in the thesis run's sun-following, 4e-10 N·m, of
    one sign for minutes; with the mean, the one-step prediction from the true state matches the truth's
    RK4 to 2e-11 rad/s at most, given μ/r³ for ω_o²). The magnetic torque
    stays held: the truth holds it too (dipole and field of the step start). ``tau_d`` (3,) is an extra
    body torque (N·m) held over the step (an estimated disturbance; zeros otherwise). Returns ``(q, ω)``.

    ``omega_o`` (rad/s) is the gravity-gradient rate of :func:`gravity_gradient` in every mode and also the
    orbit rate of the ORC in :data:`KIN_END` / :data:`KIN_MEAN` (the thesis EKF, which takes ``μ/r³ = ω_o²``
    as the thesis does); the inertial modes need no orbit rate, and the MEKF passes ``sqrt(μ/r³)`` of the
    onboard orbit radius.
    """
    A = _dcm(q)
    tau = held_torque(A, dipole_b, B_o, N_w, omega_o, J)
    for j in range(3):
        tau[j] += tau_d[j]
    w1 = rk4_omega(w, h0, N_w, tau, J, Jinv, dt, substeps)
    if kin == KIN_INERTIAL:
        return _inertial_step(q, w, w1, dt, A_oi0, A_oi1), w1
    if kin == KIN_INERTIAL_GG_MEAN:
        A1 = _dcm(_inertial_step(q, w, w1, dt, A_oi0, A_oi1))
        n0 = np.empty(3)
        n1 = np.empty(3)
        for j in range(3):
            n0[j] = A[j, 2]
            n1[j] = A1[j, 2]
        g0 = gravity_gradient(n0, J, omega_o)
        g1 = gravity_gradient(n1, J, omega_o)
        for j in range(3):
            tau[j] += 0.5 * (g1[j] - g0[j])
        w1 = rk4_omega(w, h0, N_w, tau, J, Jinv, dt, substeps)
        return _inertial_step(q, w, w1, dt, A_oi0, A_oi1), w1
    wk = np.empty(3)
    c = orbit_rate_b(A, omega_o)
    for j in range(3):
        wk[j] = (w1[j] if kin == KIN_END else 0.5 * (w[j] + w1[j])) - c[j]
    return quat_propagate(q, wk, dt), w1


@_jit
def torque_jacobians(A, w, h, dipole_b, B_o, n_gg, J):
    """Jacobians of the body torque ``τ(δθ, δω) − ω × (Jω + h)`` (before ``J⁻¹``).

    Returns ``(T_b, T_n, T_w)``: ``∂τ/∂b = [m×]`` for the field in body ``b = A B_o``, ``∂τ_gg/∂n̂ =
    3n_gg²([n̂×]J − [(Jn̂)×])`` for the nadir in body (``n_gg`` as in :func:`gravity_gradient`), and
    ``∂/∂ω = [(Jω + h)×] − [ω×] J``.
    """
    n = np.empty(3)
    for j in range(3):
        n[j] = A[j, 2]
    Jn = _mv(J, n)
    k = 3.0 * n_gg * n_gg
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
def mekf_F(q, w, h, dipole_b, B_o, n_gg, J, Jinv):
    """Error-state matrix F (6, 6) of ``[δθ, δω]`` (body-frame small angle, rate error).

    ``δθ̇ = −[ω̂×] δθ + δω`` (the ORC rotation cancels: ``q_bi = q_bo ⊗ q_oi`` with ``q_oi`` known, so δθ is
    also the error of ``q_bi``); ``δω̇ = J⁻¹ ([m×][b×] + ∂τ_gg/∂n̂ [n̂×]) δθ + J⁻¹([(Jω̂+h)×] − [ω̂×]J) δω``
    using ``∂(A_true v)/∂δθ = [(A v)×]`` (from ``A_true ≈ (I − [δθ×]) Â``).
    """
    A = _dcm(q)
    T_b, T_n, T_w = torque_jacobians(A, w, h, dipole_b, B_o, n_gg, J)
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
    Om = omega4(w_bo)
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
    FQF = _mmT(FQ, F)
    Qd = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            Qd[i, j] = Qc[i, j] * dt + 0.5 * (FQ[i, j] + FQ[j, i]) * dt * dt + FQF[i, j] * dt * dt * dt / 3.0
    return Qd


@_jit
def propagate_cov(P, Phi, Qd):
    """``Φ P Φᵀ + Q_d`` (symmetrised)."""
    Pn = _mmT(_mm(Phi, P), Phi)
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
def add_tachometer_noise(Qd, Jinv, w, dt, tach_sigma):
    """Add to ``Q_d`` (its leading 6×6 block, in place) the tachometer term of :func:`mekf_propagate_dynamics`:
    ``σ_h² G Gᵀ`` with ``G = [−J⁻¹[ω̂×] dt²/2; −J⁻¹[ω̂×] dt]`` (nothing when ``tach_sigma`` is 0)."""
    if tach_sigma > 0.0:
        JW = _mm(Jinv, skew(w))
        G = np.zeros((6, 3))
        for i in range(3):
            for j in range(3):
                G[i, j] = -JW[i, j] * 0.5 * dt * dt
                G[3 + i, j] = -JW[i, j] * dt
        Qh = _mmT(G, G)
        s2 = tach_sigma * tach_sigma
        for i in range(6):
            for j in range(6):
                Qd[i, j] += s2 * Qh[i, j]


@_jit
def mekf_propagate_dynamics(q, x2, P, dt, J, Jinv, dipole_b, B_o, N_w, h0, n_gg, substeps,
                            torque_psd, attitude_psd, tau_c, tau_sigma, tach_sigma, A_oi0, A_oi1):
    """Dynamics-form MEKF time update over ``dt``: returns ``(q, x2, P)``.

    ``n_gg`` is the gravity-gradient rate ``sqrt(μ/r³)`` (rad/s, :func:`gravity_gradient`).
    ``x2 = ω̂`` (P 6×6) or ``x2 = [ω̂, τ̂_d]`` (P 9×9) with an unmodelled body torque ``τ_d`` (N·m) modelled
    as a first-order Gauss–Markov process of time constant ``tau_c`` (s) and stationary σ ``tau_sigma`` per
    axis: ``τ̇_d = −τ_d/τ_c + w``, PSD of w ``2 σ²/τ_c``; its mean decays by ``exp(−dt/τ_c)``.
    The mean by :func:`propagate_state` with :data:`KIN_INERTIAL_GG_MEAN`. F is evaluated at the step start;
    ``Φ = I + F dt + F² dt²/2`` (its truncation error, ``‖F dt‖³/6``, is below 2e-3 even at the wheels'
    momentum limit, where ``‖J⁻¹[h×]‖`` ≈ 0.2 rad/s; ~1e-7 at the few mN·m·s of the thesis runs); ``Q_d``
    from :func:`discrete_q`, plus the effect of the tachometer noise on the modelled gyroscopic torque: the
    measured wheel momentum is off by ``δh`` (σ ``tach_sigma`` per body axis, white from step to step), so
    ``δω = −J⁻¹ (ω̂ × δh) dt`` and ``δθ ≈ δω dt/2`` each step:
    ``Q_h = G (σ_h² I) Gᵀ`` with ``G = [−J⁻¹[ω̂×] dt²/2; −J⁻¹[ω̂×] dt]``.
    """
    n = P.shape[0]
    w = x2[:3].copy()
    tau_d = np.zeros(3)
    if n == 9:
        for j in range(3):
            tau_d[j] = x2[3 + j]
    F6 = mekf_F(q, w, h0, dipole_b, B_o, n_gg, J, Jinv)
    q1, w1 = propagate_state(q, w, dt, J, Jinv, dipole_b, B_o, N_w, h0, n_gg, tau_d, substeps,
                             KIN_INERTIAL_GG_MEAN, A_oi0, A_oi1)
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
    add_tachometer_noise(Qd, Jinv, w, dt, tach_sigma)
    x2n = x2.copy()
    for j in range(3):
        x2n[j] = w1[j]
    if n == 9:
        decay = math.exp(-dt / tau_c)
        for j in range(3):
            x2n[3 + j] = x2[3 + j] * decay
    return q1, x2n, propagate_cov(P, Phi, Qd)


@_jit
def mekf_propagate_gyro(q, beta, P, dt, g_prev, g_now, sigma_v, sigma_u, A_oi0, A_oi1):
    """Gyro-form MEKF time update (Markley & Crassidis §6.2.2) of ``q̂``, the bias ``β̂`` and ``P`` of
    ``[δθ, δβ]``.

    ``ω̂ = ½(g_{k−1} + g_k) − β̂`` (trapezoid: the truth rate changes within the step), ``q̂`` through the
    inertial attitude as in :func:`propagate_state` (:data:`KIN_INERTIAL`); ``F = [[−[ω̂×], −I], [0, 0]]``,
    ``Φ = I + F dt + F² dt²/2``;
    ``Q_d = [[(σ_v² dt + σ_u² dt³/3) I, −σ_u² dt²/2 I], [−σ_u² dt²/2 I, σ_u² dt I]]`` (Farrenkopf) with
    ``σ_v² = σ_sample² dt`` for a gyro of white noise ``σ_sample`` (rad/s per sample), bias walk
    ``σ_u`` (rad/s/√s).
    """
    w = np.empty(3)
    for j in range(3):
        w[j] = 0.5 * (g_prev[j] + g_now[j]) - beta[j]
    q0 = _q_from_dcm(A_oi0)
    qe = _q_from_dcm(A_oi1)
    q_bi = quat_propagate(_qmul(q, q0), w, dt)
    q1 = quat_normalize(_qmul(q_bi, np.array([-qe[0], -qe[1], -qe[2], qe[3]])))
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
    m = H.shape[0]
    M = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = 1.0 if i == j else 0.0
            for k in range(m):
                s -= K[i, k] * H[k, j]
            M[i, j] = s
    T = _mm(M, P)
    Pn = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for k in range(n):
                s += T[i, k] * M[j, k]
            t = 0.0
            for k in range(m):
                t += K[i, k] * K[j, k]
            Pn[i, j] = s + r_var * t
    for i in range(n):
        for j in range(i):
            Pn[i, j] = Pn[j, i]
    dx = _mv(K, y)
    qn = quat_normalize(_qmul(rotvec_to_quat(dx[:3]), q))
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
    PHt = _mmT(P, H)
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
        K = _gain(PHt, S)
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
    ``A_true ≈ (I − [δθ×]) Â``) is projected on the basis U of :func:`tangent_basis`: ``H = Uᵀ [[b×], 0]``,
    ``R = σ² I₂`` — exactly the information the 3-D form carries, with a 2×2 S. The innovation is the
    full-sphere residual ``y = θ · unit(Uᵀ v_b)`` of :func:`direction_residual` (equal to ``Uᵀ v_b`` to first
    order, but of norm θ up to 180°), so NIS, gate and robust weight all see a reversed vector.
    Writes the innovation ``v_b − b`` to ``innov`` (3,) and ``S₃ = H₃ P H₃ᵀ + σ² I₃`` to ``S3`` (3, 3).
    Returns ``(q, x2, P, nis, weight, iterations)`` (NIS of the prior innovation, 2 dof).
    """
    A = _dcm(q)
    b = _mv(A, v_o)
    for j in range(3):
        innov[j] = v_b[j] - b[j]
    Bx = skew(b)
    T = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                T[i, j] += Bx[i, k] * P[k, j]
    s2 = sigma * sigma
    for i in range(3):
        for j in range(3):
            t = s2 if i == j else 0.0
            for k in range(3):
                t += T[i, k] * Bx[j, k]
            S3[i, j] = t
    nis = direction_nis(v_b, S3, b)
    U = tangent_basis(b)
    y = direction_residual(v_b, b, U)
    n = P.shape[0]
    H = np.zeros((2, n))
    for i in range(2):
        for j in range(3):
            for k in range(3):
                H[i, j] += U[k, i] * Bx[k, j]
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
def joseph_update(x, P, z, H, hx, R):
    """Additive EKF update in Joseph form (thesis Eq 4.9–4.11): returns ``(x⁺, P⁺, y, S, K)``.

    ``y = z − h(x)``, ``S = H P Hᵀ + R``, ``K = P Hᵀ S⁻¹`` (Cholesky solve), ``x⁺ = x + K y``,
    ``P⁺ = (I − KH) P (I − KH)ᵀ + K R Kᵀ`` (symmetrised).
    """
    n = P.shape[0]
    m = H.shape[0]
    PHt = _mmT(P, H)
    S = _mm(H, PHt)
    for i in range(m):
        for j in range(m):
            S[i, j] += R[i, j]
    K = _gain(PHt, S)
    y = np.empty(m)
    for i in range(m):
        y[i] = z[i] - hx[i]
    xn = x + _mv(K, y)
    M = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            t = 1.0 if i == j else 0.0
            for k in range(m):
                t -= K[i, k] * H[k, j]
            M[i, j] = t
    KR = _mm(K, R)
    Pn = _mmT(_mm(M, P), M)
    KRK = _mmT(KR, K)
    for i in range(n):
        for j in range(n):
            Pn[i, j] += KRK[i, j]
    _symmetrize(Pn)
    return xn, Pn, y, S, K


@_jit
def thesis_measurement(x, v_o):
    """Thesis EKF measurement model of a direction sensor: ``(A(q) v_o (3,), H (3, 7))`` with
    ``H = [∂(A(q) v_o)/∂q, 0]`` for the state ``x = [q, ω]``."""
    q = x[:4].copy()
    hx = _mv(_dcm(q), v_o)
    D = dAv_dq(q, v_o)
    H = np.zeros((3, 7))
    for i in range(3):
        for j in range(4):
            H[i, j] = D[i, j]
    return hx, H


@_jit
def thesis_error_map(q):
    """``T`` (6, 7) mapping the thesis EKF's ``[δq, δω]`` to the common ``[δθ, δω]``.

    ``T = blockdiag(2 Ξ(q̂)ᵀ, I₃)``: for ``q_true = q̂ + δq``, ``δq(δθ) = q_true ⊗ q̂⁻¹`` has the vector part
    ``[q̂₄ I − [q̂_v×], −q̂_v] δq = Ξ(q̂)ᵀ δq`` (product of ``testbed.attitude.quat_mul``) and ``δθ ≈ 2 (·)_v``;
    ``Ξ(q̂)ᵀ q̂ = 0``, so a change of the norm does not move the attitude.
    """
    X = xi(q)
    T = np.zeros((6, 7))
    for i in range(3):
        for j in range(4):
            T[i, j] = 2.0 * X[j, i]
        T[3 + i, 4 + i] = 1.0
    return T


@_jit
def thesis_covariance_6(q, P7):
    """``T P₇ Tᵀ`` (6, 6) with ``T`` of :func:`thesis_error_map`."""
    T = thesis_error_map(q)
    P6 = _mmT(_mm(T, P7), T)
    _symmetrize(P6)
    return P6


@_jit
def star_to_q_bo(q_bi, A_oi):
    """``q_bo = q_bi ⊗ q_oi⁻¹`` with ``q_oi`` of the onboard ``A_oi`` (Shepperd)."""
    q_oi = _q_from_dcm(A_oi)
    return quat_normalize(_qmul(q_bi, np.array([-q_oi[0], -q_oi[1], -q_oi[2], q_oi[3]])))


# status of a measurement row after :func:`mekf_step`
ROW_UNUSED = 0  # not valid (or not present)
ROW_USED = 1
ROW_REJECTED = 2  # flagged valid but non-finite or of a length outside estimators._base.DIRECTION_LENGTH_RANGE
# (zero, subnormal, overflowing): left out and counted (estimators._base policy); the range as squared lengths
# (no overflow inside it: a sum of squares that overflows or underflows lies outside it and is rejected)
DIR_LEN_SQ_MIN = 1e-12
DIR_LEN_SQ_MAX = 1e12
ROW_BAD_REFERENCE = 3  # the onboard reference vector is non-finite or zero (an onboard model error)
ROW_BAD_SIGMA = 4  # σ not finite and positive

# bad onboard model inputs (the step is refused before anything changes)
INPUT_OK = 0
INPUT_NAMES = ("", "meas.orbit_radius_m", "meas.mag_ref_o_T", "ctrl.wheel_torque_b", "ctrl.dipole_b",
               "ctrl.wheel_h_b", "meas.A_oi", "meas.star_sigma")


@_jit
def _finite_sq(v, n):
    """Sum of squares of the first n entries (NaN/Inf if any entry is)."""
    s = 0.0
    for j in range(n):
        s += v[j] * v[j]
    return s


@_jit
def _ok_sq(s):
    return s > 0.0 and s < math.inf


@_jit
def _check_inputs(n_gg, mag_ref_o, N_w, dipole_b, h0, A_oi, star_on, star_sigma):
    if not math.isfinite(n_gg):
        return 1
    if not math.isfinite(_finite_sq(mag_ref_o, 3)):
        return 2
    if not math.isfinite(_finite_sq(N_w, 3)):
        return 3
    if not math.isfinite(_finite_sq(dipole_b, 3)):
        return 4
    if not math.isfinite(_finite_sq(h0, 3)):
        return 5
    s = 0.0
    for i in range(3):
        for j in range(3):
            s += A_oi[i, j] * A_oi[i, j]
    if not math.isfinite(s):
        return 6
    if star_on and not (star_sigma > 0.0 and math.isfinite(star_sigma)):
        return 7
    return INPUT_OK


@_jit
def direction_row_status(valid, v_b, v_o, sigma):
    """Row status of one direction measurement (the policy of ``estimators._base.usable_directions``)."""
    if not valid:
        return ROW_UNUSED
    s = _finite_sq(v_b, 3)
    if not (s >= DIR_LEN_SQ_MIN and s <= DIR_LEN_SQ_MAX):  # NaN fails both
        return ROW_REJECTED
    if not _ok_sq(_finite_sq(v_o, 3)):
        return ROW_BAD_REFERENCE
    if not (sigma > 0.0 and math.isfinite(sigma)):
        return ROW_BAD_SIGMA
    return ROW_USED


@_jit
def _unit(v):
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    u = np.empty(3)
    for j in range(3):
        u[j] = v[j] / n
    return u


@_jit
def mekf_step(q, x2, P, iprm, prm, J, Jinv, dt, dipole_b, B_o, N_w, h0, n_gg, A_oi0, A_oi1, g_prev, g_now,
              mag_ref_now, n_gg_now, ok_mag, vb_mag, vo_mag, s_mag, ok_nad, vb_nad, vo_nad, s_nad,
              ok_sf, vb_sf, vo_sf, s_sf, ok_sc, vb_sc, vo_sc, s_sc, star_on, q_star, star_sigma):
    """One whole MEKF step: input checks, time update, sequential updates.

    Configuration: ``iprm = [mode, substeps, loss, max_iter]`` (int) and ``prm = [torque_psd, attitude_psd,
    tau_c, tau_sigma, tach_sigma, sigma_v, sigma_u, gamma]`` (float; see :func:`mekf_propagate_dynamics`,
    :func:`mekf_propagate_gyro`, :func:`robust_weight`) — packed to keep the call cheap.

    ``mode`` 0: dynamics form (``x2 = ω̂`` or ``[ω̂, τ̂_d]``); 1: gyro form (``x2 = β̂``). ``B_o``, ``n_gg``
    and ``A_oi0`` are the previous step's onboard field, gravity-gradient rate ``sqrt(μ/r³)`` (rad/s) and
    EIC → ORC matrix (held over the step), ``A_oi1``, ``mag_ref_now`` and ``n_gg_now`` the current step's
    (checked here for the next step). Direction sensors come in the update order mag, nadir, sun_fine,
    sun_coarse (``ok_*`` the valid flag, ``vb_*`` measured, ``vo_*`` reference, ``s_*`` σ); the star tracker
    (``star_on``, ``q_star`` = the measured ``q_bi``) last.

    Returns
    -------
    q, x2, P : the new state
    bad_input : int
        Index into :data:`INPUT_NAMES` of the first non-finite onboard input (0: none; the state is then
        returned unchanged and nothing else is meaningful).
    status : ndarray (5,) of int
        ``ROW_*`` per row (mag, nadir, sun_fine, sun_coarse, star); a ``ROW_BAD_*`` row stops the step
        before the update (state unchanged).
    innov (5, 3), S3 (5, 3, 3), nis (5,), wts (5,), iters (5,)
        Per row; meaningful where ``status == ROW_USED``.
    """
    mode, substeps, loss, max_iter = iprm[0], iprm[1], iprm[2], iprm[3]
    torque_psd, attitude_psd, tau_c, tau_sigma = prm[0], prm[1], prm[2], prm[3]
    tach_sigma, sigma_v, sigma_u, gamma = prm[4], prm[5], prm[6], prm[7]
    innov = np.zeros((5, 3))
    S3 = np.zeros((5, 3, 3))
    nis = np.zeros(5)
    wts = np.zeros(5)
    iters = np.zeros(5, dtype=np.int64)
    status = np.zeros(5, dtype=np.int64)
    bad = _check_inputs(n_gg_now, mag_ref_now, N_w, dipole_b, h0, A_oi1, star_on, star_sigma)
    if bad != INPUT_OK:
        return q, x2, P, bad, status, innov, S3, nis, wts, iters
    status[0] = direction_row_status(ok_mag, vb_mag, vo_mag, s_mag)
    status[1] = direction_row_status(ok_nad, vb_nad, vo_nad, s_nad)
    status[2] = direction_row_status(ok_sf, vb_sf, vo_sf, s_sf)
    status[3] = direction_row_status(ok_sc, vb_sc, vo_sc, s_sc)
    if star_on:
        status[4] = ROW_USED if _ok_sq(_finite_sq(q_star, 4)) else ROW_REJECTED
    for i in range(5):
        if status[i] >= ROW_BAD_REFERENCE:
            return q, x2, P, bad, status, innov, S3, nis, wts, iters
    if dt > 0.0:
        if mode == 0:
            q, x2, P = mekf_propagate_dynamics(q, x2, P, dt, J, Jinv, dipole_b, B_o, N_w, h0, n_gg,
                                               substeps, torque_psd, attitude_psd, tau_c, tau_sigma,
                                               tach_sigma, A_oi0, A_oi1)
        else:
            q, P = mekf_propagate_gyro(q, x2, P, dt, g_prev, g_now, sigma_v, sigma_u, A_oi0, A_oi1)
    Vb = np.empty((4, 3))
    Vo = np.empty((4, 3))
    sig = np.empty(4)
    for j in range(3):
        Vb[0, j], Vo[0, j] = vb_mag[j], vo_mag[j]
        Vb[1, j], Vo[1, j] = vb_nad[j], vo_nad[j]
        Vb[2, j], Vo[2, j] = vb_sf[j], vo_sf[j]
        Vb[3, j], Vo[3, j] = vb_sc[j], vo_sc[j]
    sig[0], sig[1], sig[2], sig[3] = s_mag, s_nad, s_sf, s_sc
    for i in range(4):
        if status[i] != ROW_USED:
            continue
        q, x2, P, nis[i], wts[i], iters[i] = direction_update(q, x2, P, _unit(Vb[i]), _unit(Vo[i]), sig[i], loss,
                                                              gamma, max_iter, innov[i], S3[i])
    if status[4] == ROW_USED:
        nq = math.sqrt(_finite_sq(q_star, 4))
        qs = np.empty(4)
        for j in range(4):
            qs[j] = q_star[j] / nq
        qm = star_to_q_bo(qs, A_oi1)
        q, x2, P, nis[4], wts[4], iters[4] = attitude_update(q, x2, P, qm, star_sigma, loss, gamma, max_iter,
                                                             innov[4], S3[4])
    return q, x2, P, bad, status, innov, S3, nis, wts, iters


@_jit
def _finite_state(q, P):
    """The MEKF's divergence check (``MEKF.step``): attitude and three covariance diagonals finite."""
    return math.isfinite(q[0] + q[1] + q[2] + q[3] + P[0, 0] + P[2, 2] + P[4, 4])


@_jit
def mekf_replay(q, x2, P, iprm, prm, J, Jinv, t_prev, B_o, n_gg, A_oi0, g_prev, sig4, star_sigma, gyro_s2,
                t, n_gg_all, mag_ref, A_oi, tau_w, dipole, h_w, ok, vb_mag, vo_mag, vb_nad, vo_nad, vb_sf, vo_sf,
                vb_sc, vo_sc, gyro, star_on, star_q, star_ok, out_q, out_w, out_P, status, innov, S3, nis, wts,
                gyro_rejected):
    """:func:`mekf_step` over the ``m`` steps of a block of a replay (``MEKF.replay_batch``), writing the
    published outputs into preallocated arrays; the same operations in the same order as ``m`` calls of
    ``MEKF.step`` (bit-identical state, covariance and per-row outputs).

    Parameters
    ----------
    q, x2, P, iprm, prm, J, Jinv
        State and configuration as :func:`mekf_step` (not modified: new arrays are returned).
    t_prev, B_o (3,), n_gg, A_oi0 (3, 3), g_prev (3,)
        The previous step's time (s), onboard field (T, ORC), gravity-gradient rate (rad/s), EIC → ORC matrix
        and gyro reading (rad/s; the held one in the gyro form). ``B_o``, ``A_oi0`` and ``g_prev`` are
        overwritten with those of the last step done.
    sig4 (4,), star_sigma, gyro_s2
        σ of the direction sensors in the update order (mag, nadir, sun_fine, sun_coarse), of the star tracker
        (rad) and the squared gyro white noise (rad²/s², gyro form's published rate covariance).
    t (m,), n_gg_all (m,), mag_ref (m, 3), A_oi (m, 3, 3)
        Per step: time (s), gravity-gradient rate (NaN where the orbit radius is not a finite positive
        number), onboard field, EIC → ORC matrix.
    tau_w, dipole, h_w : (m, 3)
        The controls each step receives (those of the previous step), body frame.
    ok (m, 4) bool; vb_*, vo_* (m, 3)
        Valid flags (update order), measured and reference vectors per direction sensor.
    gyro (m, 3); star_on : bool; star_q (m, 4); star_ok (m,) bool
        Gyro readings (read in the gyro form only), whether the telemetry has a star tracker, its ``q_bi``
        and flag.
    out_q (m, 4), out_w (m, 3), out_P (m, 6, 6), status (m, 5), innov (m, 5, 3), S3 (m, 5, 3, 3), nis (m, 5),
    wts (m, 5), gyro_rejected (m,) bool
        Written for the steps done: the published ``q_bo``, ``ω_bi_b``, 6×6 covariance (``MEKF._estimate``)
        and the rows of :func:`mekf_step`; ``gyro_rejected`` where a gyro-form step held the last good reading.

    Returns
    -------
    n_done : int
        Steps done. Fewer than ``m`` where ``MEKF.step`` would raise at step ``n_done`` (time going back, a
        bad orbit radius or onboard input, a bad reference or σ, a non-finite state); that step is not done
        (the caller repeats it with ``MEKF.step``, which raises the error naming the field).
    q, x2, P, t_prev, n_gg
        The state after the steps done, the last step's time and gravity-gradient rate.
    """
    mode = iprm[0]
    m = t.shape[0]
    g_now = np.empty(3)
    qs = np.zeros(4)
    for i in range(m):
        dt = t[i] - t_prev
        if not dt >= 0.0:
            return i, q, x2, P, t_prev, n_gg
        ngg = n_gg_all[i]
        if not math.isfinite(ngg):
            return i, q, x2, P, t_prev, n_gg
        gyro_rejected[i] = False
        for j in range(3):
            g_now[j] = g_prev[j]
        if mode == 1:
            if math.isfinite(gyro[i, 0]) and math.isfinite(gyro[i, 1]) and math.isfinite(gyro[i, 2]):
                for j in range(3):
                    g_now[j] = gyro[i, j]
            else:
                gyro_rejected[i] = True  # propagate with the last good reading
        s_on = star_on and star_ok[i]
        if s_on:
            for j in range(4):
                qs[j] = star_q[i, j]
        else:
            qs[0], qs[1], qs[2], qs[3] = 0.0, 0.0, 0.0, 1.0
        (q1, x21, P1, bad, st, inn, S, ni, w, _) = mekf_step(
            q, x2, P, iprm, prm, J, Jinv, dt, dipole[i], B_o, tau_w[i], h_w[i], n_gg, A_oi0, A_oi[i], g_prev,
            g_now, mag_ref[i], ngg, ok[i, 0], vb_mag[i], vo_mag[i], sig4[0], ok[i, 1], vb_nad[i], vo_nad[i],
            sig4[1], ok[i, 2], vb_sf[i], vo_sf[i], sig4[2], ok[i, 3], vb_sc[i], vo_sc[i], sig4[3], s_on, qs,
            star_sigma)
        if bad != INPUT_OK:
            return i, q, x2, P, t_prev, n_gg
        for r in range(5):
            if st[r] >= ROW_BAD_REFERENCE:
                return i, q, x2, P, t_prev, n_gg
        if not _finite_state(q1, P1):
            return i, q, x2, P, t_prev, n_gg
        q, x2, P = q1, x21, P1
        t_prev = t[i]
        n_gg = ngg
        for j in range(3):
            B_o[j] = mag_ref[i, j]
            g_prev[j] = g_now[j]
            for c in range(3):
                A_oi0[j, c] = A_oi[i, j, c]
        for j in range(4):
            out_q[i, j] = q[j]
        for a in range(6):
            for b in range(6):
                out_P[i, a, b] = P[a, b]
        if mode == 1:  # published [δθ, δω] of [δθ, δβ]: δω = −δβ − η_v (MEKF._estimate)
            for a in range(3):
                out_w[i, a] = g_prev[a] - x2[a]
                for b in range(3):
                    out_P[i, a, 3 + b] = -P[a, 3 + b]
                    out_P[i, 3 + a, b] = -P[3 + a, b]
                out_P[i, 3 + a, 3 + a] = P[3 + a, 3 + a] + gyro_s2
        else:
            for a in range(3):
                out_w[i, a] = x2[a]
        for r in range(5):
            status[i, r] = st[r]
            nis[i, r] = ni[r]
            wts[i, r] = w[r]
            for a in range(3):
                innov[i, r, a] = inn[r, a]
                for b in range(3):
                    S3[i, r, a, b] = S[r, a, b]
    return m, q, x2, P, t_prev, n_gg


# --------------------------------------------------------------------------------- the pure-Python twin
_PURE_MODULE: ModuleType | None = None


def exec_without_numba(name: str, path: str) -> ModuleType:
    """A fresh copy of the kernel module ``name`` (source file ``path``) executed with ``_PURE_PYTHON`` set, so
    its ``_jit`` leaves every function as plain Python (the ``"python"`` backend of this module and of
    ``estimators.factor_graph._kernels``)."""
    spec = importlib.util.spec_from_file_location(name + "_pure", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__dict__["_PURE_PYTHON"] = True
    spec.loader.exec_module(mod)
    return mod


def pure_python() -> ModuleType:
    """This module executed without numba (same source; for readability, debugging and the equality test)."""
    global _PURE_MODULE
    if _PURE:
        return sys.modules[__name__]
    if _PURE_MODULE is None:
        _PURE_MODULE = exec_without_numba(__name__, __file__)
    return _PURE_MODULE


def backend(name: str) -> ModuleType:
    """The kernel namespace of a backend: ``"numba"`` (compiled) or ``"python"``."""
    if name == "numba":
        return sys.modules[__name__]
    if name == "python":
        return pure_python()
    raise ValueError(f"backend: must be 'numba' or 'python', got {name!r}")


# --------------------------------------------------------------------------------- the thesis EKF
# (estimators.thesis_ekf: the model functions filterpy's ExtendedKalmanFilter is given, and the author's code)
THESIS_PROP_RK4 = 0  # true RK4 of ω + the closed form of Eq 4.5 (propagate_state, KIN_END)
THESIS_PROP_AUTHOR = 1  # the author's code (author_propagate)
# thesis_model's packed configuration (kept in arrays: fewer arguments make the call from Python cheaper)
THESIS_I_SUBSTEPS, THESIS_I_PROPAGATION, THESIS_I_PHI3, THESIS_I_MATCHED, THESIS_I_TRUE_RK4 = 0, 1, 2, 3, 4
THESIS_P_TORQUE_PSD, THESIS_P_TACH_SIGMA, THESIS_P_H_MAX, THESIS_P_RATE_MAX, THESIS_P_NORM_VAR = 0, 1, 2, 3, 4


@_jit
def omega4(w):
    """Ω(ω) (4, 4) of ``q̇ = ½ Ω(ω) q`` for scalar-last q (thesis Eq 4.5; ``Ω(ω) q = Ξ(q) ω``)."""
    wx, wy, wz = w[0], w[1], w[2]
    Om = np.zeros((4, 4))
    Om[0, 1], Om[0, 2], Om[0, 3] = wz, -wy, wx
    Om[1, 0], Om[1, 2], Om[1, 3] = -wz, wx, wy
    Om[2, 0], Om[2, 1], Om[2, 3] = wy, -wx, wz
    Om[3, 0], Om[3, 1], Om[3, 2] = -wx, -wy, -wz
    return Om


@_jit
def thesis_map_in(q, P6, norm_var):
    """The thesis EKF's ``[δq, δω]`` covariance (7, 7) of a ``[δθ, δω]`` one ``P6`` (6, 6):
    ``T' P₆ T'ᵀ + norm_var q̂ q̂ᵀ`` (symmetrised), ``T' = blockdiag(½ Ξ(q̂), I₃)`` from ``δq = ½ Ξ(q̂) δθ``;
    ``norm_var`` is the variance along ``q̂`` (the norm direction, which the renormalisation removes) that
    keeps the 7×7 positive definite."""
    X = xi(q)
    Tp = np.zeros((7, 6))
    for i in range(4):
        for j in range(3):
            Tp[i, j] = 0.5 * X[i, j]
    for i in range(3):
        Tp[4 + i, 3 + i] = 1.0
    P7 = _mmT(_mm(Tp, P6), Tp)
    for i in range(4):
        for j in range(4):
            P7[i, j] += norm_var * (q[i] * q[j])
    _symmetrize(P7)
    return P7


@_jit
def thesis_matched_q(q, w, F7, dt, Jinv, torque_psd, tach_sigma, norm_var):
    """Discrete Q (7, 7) of the thesis EKF's ``matched`` tuning: the MEKF's noise model in this filter's state.

    White torque noise of PSD ``torque_psd`` (N²·m²·s) on ω̇ (``Qc = J⁻¹ (torque_psd I) J⁻ᵀ``,
    :func:`torque_qc`) discretised with this filter's own F (:func:`discrete_q`), plus the tachometer term
    of :func:`add_tachometer_noise` (σ ``tach_sigma``, N·m·s) mapped to ``[δq, δω]`` with its ``norm_var``
    along ``q̂`` by :func:`thesis_map_in`; symmetrised."""
    Qc6 = torque_qc(Jinv, torque_psd, 0.0)
    Qc = np.zeros((7, 7))
    for i in range(3):
        for j in range(3):
            Qc[4 + i, 4 + j] = Qc6[3 + i, 3 + j]
    Qd = discrete_q(F7, Qc, dt)
    Qh6 = np.zeros((6, 6))
    add_tachometer_noise(Qh6, Jinv, w, dt, tach_sigma)
    Qh = thesis_map_in(q, Qh6, norm_var)
    for i in range(7):
        for j in range(7):
            Qd[i, j] += Qh[i, j]
    _symmetrize(Qd)
    return Qd


@_jit
def author_propagate(q, w, h, dt, J, Jinv, N_w, N_m, omega_o, substeps, h_max, rate_max, true_rk4):
    """The model update of the thesis author's code (SCENARIO.md, "The author's EKF as its code runs").

    1. q by ``substeps`` RK4 steps of ``q̇ = ½ Ω(ω_bo) q`` (:func:`omega4`) holding ``ω_bo = ω − A(q)[0, −ω_o,
       0]`` of the previous posterior, then normalised (no sign flip): ``q⁻``.
    2. gravity gradient once from ``q⁻``, ``N_gg = 3ω_o² z × (J z)``, ``z = A(q⁻)[:, 2]`` (third column).
    3. per substep ``hs``: ``F₀ = J⁻¹(N_m − N_w − ω × (Jω + h) + N_gg)`` evaluated once (:func:`_omega_dot3`),
       ``k₁ = hs F₀``, ``k₂ = hs (F₀ + k₁/2)``, ``k₃ = hs (F₀ + k₂/2)``, ``k₄ = hs (F₀ + k₃)``,
       ``ω += (k₁ + 2k₂ + 2k₃ + k₄)/6`` (Algorithm 4.2 as printed: each k is added to the fixed derivative, so
       this is a first-order step with the weight 1 + 1/2·… of a Taylor series, not RK4); then
       ``h += N_w hs`` clipped to ``±h_max``.
    4. ω clipped to ``±rate_max``.

    ``true_rk4``: step 3 by true RK4 instead (the derivative at each stage's ω and ``h(t) = h + N_w t``; the
    ablation's switch, docs/results.md).

    Shapes: ``q`` (4,) scalar last, ``w``, ``h``, ``N_w``, ``N_m`` (3,) body (rad/s, N·m·s, N·m); ``dt`` (s).
    Returns ``(q⁻ (4,), ω⁻ (3,), h⁻ (3,))``. The products are numpy's (BLAS, in numba too) in the order of the
    author's code as first transcribed here, so that the outputs are those of that transcription bit for bit:
    the author's covariance recursion amplifies round-off by ~1e4 while P is large (the first ~100 s).
    """
    hs = dt / substeps
    Om = omega4(w - orbit_rate_b(_dcm(q), omega_o))
    qn = q.copy()
    for _ in range(substeps):
        a1 = 0.5 * (Om @ qn)
        a2 = 0.5 * (Om @ (qn + 0.5 * hs * a1))
        a3 = 0.5 * (Om @ (qn + 0.5 * hs * a2))
        a4 = 0.5 * (Om @ (qn + hs * a3))
        qn = qn + hs / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    qn = _unit_blas(qn)
    A1 = _dcm(qn)
    z = np.empty(3)
    for j in range(3):
        z[j] = A1[j, 2]
    N_gg = gravity_gradient(z, J, omega_o)
    tau = np.empty(3)
    for i in range(3):
        tau[i] = N_m[i] - N_w[i] + N_gg[i]
    x0, x1, x2 = w[0], w[1], w[2]
    h0, h1, h2 = h[0], h[1], h[2]
    for _ in range(substeps):
        if true_rk4:
            hm0, hm1, hm2 = h0 + 0.5 * hs * N_w[0], h1 + 0.5 * hs * N_w[1], h2 + 0.5 * hs * N_w[2]
            he0, he1, he2 = h0 + hs * N_w[0], h1 + hs * N_w[1], h2 + hs * N_w[2]
            a0, a1_, a2_ = _omega_dot3(x0, x1, x2, h0, h1, h2, tau, J, Jinv)
            b0, b1, b2 = _omega_dot3(x0 + 0.5 * hs * a0, x1 + 0.5 * hs * a1_, x2 + 0.5 * hs * a2_, hm0, hm1, hm2,
                                     tau, J, Jinv)
            c0, c1, c2 = _omega_dot3(x0 + 0.5 * hs * b0, x1 + 0.5 * hs * b1, x2 + 0.5 * hs * b2, hm0, hm1, hm2,
                                     tau, J, Jinv)
            d0, d1, d2 = _omega_dot3(x0 + hs * c0, x1 + hs * c1, x2 + hs * c2, he0, he1, he2, tau, J, Jinv)
            x0 = x0 + hs / 6.0 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            x1 = x1 + hs / 6.0 * (a1_ + 2.0 * b1 + 2.0 * c1 + d1)
            x2 = x2 + hs / 6.0 * (a2_ + 2.0 * b2 + 2.0 * c2 + d2)
        else:
            f0, f1, f2 = _omega_dot3(x0, x1, x2, h0, h1, h2, tau, J, Jinv)
            x0 = _author_stage(x0, f0, hs)
            x1 = _author_stage(x1, f1, hs)
            x2 = _author_stage(x2, f2, hs)
        h0 = min(max(h0 + N_w[0] * hs, -h_max), h_max)
        h1 = min(max(h1 + N_w[1] * hs, -h_max), h_max)
        h2 = min(max(h2 + N_w[2] * hs, -h_max), h_max)
    wn = np.empty(3)
    hn = np.empty(3)
    wn[0], wn[1], wn[2] = x0, x1, x2
    hn[0], hn[1], hn[2] = h0, h1, h2
    for j in range(3):
        wn[j] = min(max(wn[j], -rate_max), rate_max)
    return qn, wn, hn


@_jit
def _author_stage(x, f, hs):
    """One substep of Algorithm 4.2 as printed for one ω component (see :func:`author_propagate`)."""
    k1 = hs * f
    k2 = hs * (f + 0.5 * k1)
    k3 = hs * (f + 0.5 * k2)
    k4 = hs * (f + k3)
    return x + (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0


@_jit
def thesis_model(x, dt, J, Jinv, dipole_b, B_o, N_w, h0, omega_o, tau_m, tau_given, h_a, iprm, prm, Q):
    """The thesis EKF's model update over ``dt`` (s): ``(x⁻ (7,), Φ (7, 7), Q_d (7, 7), h⁻ (3,))``.

    ``x = [q, ω]`` (7,). ``iprm`` (int): ``[substeps, propagation, phi3, matched, true_rk4]``; ``prm`` (float):
    ``[torque_psd, tach_sigma, h_max, rate_max, norm_var]`` (indices ``THESIS_I_*``, ``THESIS_P_*``).

    * propagation :data:`THESIS_PROP_RK4`: ``F`` at the step start (:func:`thesis_F` with the wheel momentum
      ``h0``), the mean by :func:`propagate_state` (:data:`KIN_END`; ``tau_m`` (3,) an extra held body torque,
      zeros for none);
    * :data:`THESIS_PROP_AUTHOR`: the mean by :func:`author_propagate` from the filter's own wheel momentum
      ``h_a``, ``F`` at the predicted state and ``h⁻``; the magnetic torque held over the step is ``tau_m``
      if ``tau_given``, else the dipole's ``m × (A(q̂) B_o)`` at the step start (as the truth holds it);
    * ``Φ = I + F dt + F² dt²/2`` (:func:`taylor_phi`, Eq 4.12), plus ``F³ dt³/3`` if ``phi3`` (the author's);
    * ``Q_d``: :func:`thesis_matched_q` (at the step-start state) if ``matched``, else ``Q`` as given.

    ``dipole_b`` enters the model's ``F`` and the held torque ``m × (A B_o)``; the caller passes zeros when
    the magnetic torque comes as ``tau_m`` instead (under RK4 ``tau_m`` is always added: zeros for none).
    ``h⁻`` is ``h_a`` under RK4.
    """
    substeps = iprm[THESIS_I_SUBSTEPS]
    q = x[:4].copy()
    w = x[4:].copy()
    if iprm[THESIS_I_PROPAGATION] == THESIS_PROP_RK4:
        F7 = thesis_F(q, w, h0, dipole_b, B_o, omega_o, J, Jinv)
        I3 = np.eye(3)
        q1, w1 = propagate_state(q, w, dt, J, Jinv, dipole_b, B_o, N_w, h0, omega_o, tau_m, substeps, KIN_END,
                                 I3, I3)
        h1 = h_a.copy()
    else:
        tau = tau_m if tau_given else _cross(dipole_b, _dcm(q) @ B_o)
        q1, w1, h1 = author_propagate(q, w, h_a, dt, J, Jinv, N_w, tau, omega_o, substeps,
                                      prm[THESIS_P_H_MAX], prm[THESIS_P_RATE_MAX], iprm[THESIS_I_TRUE_RK4] != 0)
        F7 = thesis_F(q1, w1, h1, dipole_b, B_o, omega_o, J, Jinv)
    Phi = taylor_phi(F7, dt)
    if iprm[THESIS_I_PHI3] != 0:  # the author's code: + Ts³F³/3 (a third, not a sixth)
        Phi = Phi + (F7 @ F7 @ F7) * (math.pow(dt, 3.0) / 3.0)
    if iprm[THESIS_I_MATCHED] != 0:
        Qd = thesis_matched_q(q, w, F7, dt, Jinv, prm[THESIS_P_TORQUE_PSD], prm[THESIS_P_TACH_SIGMA],
                              prm[THESIS_P_NORM_VAR])
    else:
        Qd = Q.copy()
    x1 = np.empty(7)
    for j in range(4):
        x1[j] = q1[j]
    for j in range(3):
        x1[4 + j] = w1[j]
    return x1, Phi, Qd, h1


@_jit
def _unit_blas(v):
    """``v / sqrt(v·v)`` with the dot product of BLAS (numpy's ``v @ v``; numba calls the same BLAS routine)."""
    return v / math.sqrt(np.dot(v, v))


@_jit
def thesis_update(x, P, v_b, v_o, r_var, unit_v):
    """One direction update of the thesis EKF (Eq 4.8–4.11): ``(x⁺ (7,), P⁺ (7, 7), y (3,), S (3, 3), K (7, 3),
    NIS)``.

    ``h(x) = A(q) v_o``, ``H = [∂(A(q) v_o)/∂q, 0]`` (:func:`thesis_measurement`), ``R = r_var I₃``;
    :func:`joseph_update` (``K = P Hᵀ S⁻¹`` by Cholesky), then ``q⁺`` renormalised (no sign flip). NIS:
    :func:`direction_nis` of ``v_b`` (normalised first unless ``unit_v``) against ``h(x)/|h(x)|`` (the update
    itself keeps the thesis's additive ``y = v_b − h(x)``).
    """
    hx, H = thesis_measurement(x, v_o)
    R = np.zeros((3, 3))
    for i in range(3):
        R[i, i] = r_var
    xn, Pn, y, S, K = joseph_update(x, P, v_b, H, hx, R)
    xn[:4] = _unit_blas(xn[:4].copy())
    v = v_b.copy() if unit_v else _unit_blas(v_b)
    return xn, Pn, y, S, K, direction_nis(v, S, _unit_blas(hx))


@_jit
def author_update(x, P, v_b, v_o, r_var):
    """One direction update as the thesis author's code makes it: ``(x⁺ (7,), P⁺ (7, 7), y (3,), S (3, 3), NIS)``.

    ``S = H P Hᵀ + R``, ``K = P Hᵀ S⁻¹`` (LU solve), ``x⁺ = x + K y``; the Joseph form
    ``(I − K H₂) P (I − K H₂)ᵀ + K R Kᵀ`` (symmetrised) with ``H₂`` re-evaluated at the updated, not yet
    normalised ``x⁺``; then ``q⁺`` renormalised (no sign flip). ``R = r_var I₃``; ``v_b`` may be a raw
    (non-unit) vector, normalised for the NIS only (:func:`direction_nis`). numpy's products and solve (BLAS and
    LAPACK, in numba too) in the order of the first transcription, as :func:`author_propagate`.
    """
    hx, H = thesis_measurement(x, v_o)
    R = np.zeros((3, 3))
    for i in range(3):
        R[i, i] = r_var
    S = H @ P @ H.T + R
    K = np.ascontiguousarray(np.linalg.solve(S, H @ P)).T  # P Hᵀ S⁻¹ (S and P symmetric)
    y = v_b - hx
    xn = x + K @ y
    _, H2 = thesis_measurement(xn, v_o)
    M = np.eye(7) - K @ H2
    Pn = M @ P @ M.T + K @ R @ K.T
    Pn = 0.5 * (Pn + Pn.T)
    xn[:4] = _unit_blas(xn[:4].copy())
    return xn, Pn, y, S, direction_nis(_unit_blas(v_b), S, _unit_blas(hx))


@_jit
def thesis_finite(x, P):
    """The thesis EKF's divergence check: every entry of ``x`` and the trace of ``P`` finite."""
    s = 0.0
    for j in range(x.shape[0]):
        s += x[j]
    for j in range(P.shape[0]):
        s += P[j, j]
    return math.isfinite(s)


@_jit
def thesis_publish(x, P7):
    """What a step of the thesis EKF publishes: ``(q (4,), ω (3,), P₆ (6, 6), finite)`` with ``P₆`` from
    :func:`thesis_covariance_6` and ``finite`` of :func:`thesis_finite`."""
    q = x[:4].copy()
    return q, x[4:].copy(), thesis_covariance_6(q, P7), thesis_finite(x, P7)
