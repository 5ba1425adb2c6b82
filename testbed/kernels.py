"""numba-compiled single-step forms of a few formulas, for the per-step loops.

The vectorised functions of :mod:`testbed.attitude` and :mod:`testbed.disturbances` are the reference
implementations; these compiled forms exist only because a numpy call on a 3-vector costs 1–30 µs
(DESIGN.md, "Hot per-step code"). ``tests/test_kernels.py`` checks each against its reference. testbed owns
these physics kernels; the estimators' kernels (:mod:`estimators._kernels`) import them (their pure-Python
backend takes each one's ``py_func``, so every kernel here calls no other compiled function).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "aero_torque",
    "dcm_from_quat",
    "gravity_gradient",
    "hermite_position",
    "quat_from_dcm",
    "quat_normalize",
    "quat_product",
    "quat_propagate",
    "quat_to_rotvec",
    "rotvec_to_quat",
    "skew",
]


@njit(cache=True)
def dcm_from_quat(q):
    """Thesis Eq 3.10 attitude matrix of a (4,) scalar-last quaternion (see ``attitude.quat_to_dcm``)."""
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    A = np.empty((3, 3))
    A[0, 0] = q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4
    A[0, 1] = 2.0 * (q1 * q2 + q3 * q4)
    A[0, 2] = 2.0 * (q1 * q3 - q2 * q4)
    A[1, 0] = 2.0 * (q1 * q2 - q3 * q4)
    A[1, 1] = -q1 * q1 + q2 * q2 - q3 * q3 + q4 * q4
    A[1, 2] = 2.0 * (q2 * q3 + q1 * q4)
    A[2, 0] = 2.0 * (q1 * q3 + q2 * q4)
    A[2, 1] = 2.0 * (q2 * q3 - q1 * q4)
    A[2, 2] = -q1 * q1 - q2 * q2 + q3 * q3 + q4 * q4
    return A


@njit(cache=True)
def quat_product(p, q):
    """``p ⊗ q`` with ``A(p ⊗ q) = A(p) A(q)`` (see ``attitude.quat_mul``), shape (4,)."""
    out = np.empty(4)
    out[0] = p[3] * q[0] + q[3] * p[0] - (p[1] * q[2] - p[2] * q[1])
    out[1] = p[3] * q[1] + q[3] * p[1] - (p[2] * q[0] - p[0] * q[2])
    out[2] = p[3] * q[2] + q[3] * p[2] - (p[0] * q[1] - p[1] * q[0])
    out[3] = p[3] * q[3] - (p[0] * q[0] + p[1] * q[1] + p[2] * q[2])
    return out


@njit(cache=True)
def quat_from_dcm(A):
    """Shepperd's method (see ``attitude.dcm_to_quat``): unit (4,) quaternion with ``q4 >= 0``."""
    tr = A[0, 0] + A[1, 1] + A[2, 2]
    q = np.empty(4)
    i = 3
    best = tr
    for j in range(3):
        if A[j, j] > best:
            best = A[j, j]
            i = j
    if i == 0:
        q[0], q[1], q[2], q[3] = 1 + 2 * A[0, 0] - tr, A[0, 1] + A[1, 0], A[0, 2] + A[2, 0], A[1, 2] - A[2, 1]
    elif i == 1:
        q[0], q[1], q[2], q[3] = A[1, 0] + A[0, 1], 1 + 2 * A[1, 1] - tr, A[1, 2] + A[2, 1], A[2, 0] - A[0, 2]
    elif i == 2:
        q[0], q[1], q[2], q[3] = A[2, 0] + A[0, 2], A[2, 1] + A[1, 2], 1 + 2 * A[2, 2] - tr, A[0, 1] - A[1, 0]
    else:
        q[0], q[1], q[2], q[3] = A[1, 2] - A[2, 1], A[2, 0] - A[0, 2], A[0, 1] - A[1, 0], 1 + tr
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    s = 1.0 / n if q[3] >= 0.0 else -1.0 / n
    for j in range(4):
        q[j] *= s
    return q


@njit(cache=True)
def aero_torque(v_b, rho, area, normal, centre, sigma_t, sigma_n, s_ratio):
    """Thesis Eq 3.20 over flat surfaces (see ``disturbances.aerodynamic_torque``), shape (3,)."""
    out = np.zeros(3)
    v2 = v_b[0] * v_b[0] + v_b[1] * v_b[1] + v_b[2] * v_b[2]
    if v2 == 0.0 or rho == 0.0:
        return out
    sp = math.sqrt(v2)
    vx, vy, vz = v_b[0] / sp, v_b[1] / sp, v_b[2] / sp
    for i in range(area.shape[0]):
        nx, ny, nz = -normal[i, 0], -normal[i, 1], -normal[i, 2]  # inward normal
        c = nx * vx + ny * vy + nz * vz
        if c <= 0.0:
            continue
        w = rho * v2 * area[i] * c
        cn = sigma_n * s_ratio + (2.0 - sigma_n - sigma_t) * c
        rx, ry, rz = centre[i, 0], centre[i, 1], centre[i, 2]
        out[0] += w * (sigma_t * (ry * vz - rz * vy) + cn * (ry * nz - rz * ny))
        out[1] += w * (sigma_t * (rz * vx - rx * vz) + cn * (rz * nx - rx * nz))
        out[2] += w * (sigma_t * (rx * vy - ry * vx) + cn * (rx * ny - ry * nx))
    return out


@njit(cache=True)
def hermite_position(r0, v0, r1, v1, dt, tau, out):
    """Cubic Hermite position at ``tau`` in [0, 1] of a step (see ``environment.orbit.hermite_interpolate``)."""
    t2 = tau * tau
    t3 = t2 * tau
    h00 = 2 * t3 - 3 * t2 + 1
    h10 = t3 - 2 * t2 + tau
    h01 = -2 * t3 + 3 * t2
    h11 = t3 - t2
    for j in range(3):
        out[j] = h00 * r0[j] + h10 * dt * v0[j] + h01 * r1[j] + h11 * dt * v1[j]


@njit(cache=True)
def cross(a, b):
    """Cross product ``a × b`` of two 3-vectors, shape (3,) (``np.cross`` costs ~20 µs a call on 3-vectors)."""
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def skew(v):
    """``[v×]`` with ``[v×] u = v × u``, shape (3, 3) (see ``attitude.skew``)."""
    S = np.zeros((3, 3))
    S[0, 1] = -v[2]
    S[0, 2] = v[1]
    S[1, 0] = v[2]
    S[1, 2] = -v[0]
    S[2, 0] = -v[1]
    S[2, 1] = v[0]
    return S


@njit(cache=True)
def rotvec_to_quat(t):
    """Quaternion of a rotation vector (rad), shape (4,) (see ``attitude.rotvec_to_quat``)."""
    phi = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
    half = 0.5 * phi
    s = math.sin(half) / phi if phi > 1e-6 else 0.5 - phi * phi / 48.0
    q = np.empty(4)
    q[0] = s * t[0]
    q[1] = s * t[1]
    q[2] = s * t[2]
    q[3] = math.cos(half)
    return q


@njit(cache=True)
def quat_to_rotvec(q):
    """Rotation vector (rad, angle in [0, π]) of a quaternion, shape (3,) (see ``attitude.quat_to_rotvec``)."""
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


@njit(cache=True)
def quat_propagate(q, w, dt):
    """Closed form of thesis Eq 4.5 (rate held over ``dt``), shape (4,) (see ``attitude.quat_propagate``)."""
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
    return quat_normalize(out)


@njit(cache=True)
def quat_normalize(q):
    """Unit quaternion with ``q4 >= 0``, in place and returned (see ``attitude.quat_normalize``)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sg = -1.0 if q[3] < 0.0 else 1.0
    for j in range(4):
        q[j] = sg * q[j] / n
    return q


@njit(cache=True)
def gravity_gradient_xyz(nx, ny, nz, J, k):
    """Components (N·m, body) of the gravity-gradient torque ``k (n̂ × J n̂)``, ``k = 3μ/r³ = 3 n_gg²``.

    Scalars in and out (no allocation): the form the RK4 stages evaluate 40 times a step
    (:mod:`testbed.dynamics`); :func:`gravity_gradient` is the array form. ``n̂ = (nx, ny, nz)`` the unit nadir
    (or zenith: the term is quadratic) in body, ``J`` (3, 3) the inertia.
    """
    jx = J[0, 0] * nx + J[0, 1] * ny + J[0, 2] * nz
    jy = J[1, 0] * nx + J[1, 1] * ny + J[1, 2] * nz
    jz = J[2, 0] * nx + J[2, 1] * ny + J[2, 2] * nz
    return k * (ny * jz - nz * jy), k * (nz * jx - nx * jz), k * (nx * jy - ny * jx)


@njit(cache=True)
def gravity_gradient(n, J, n_gg):
    """Gravity-gradient torque ``3 n_gg² (n̂ × J n̂)`` (N·m, body), shape (3,).

    Thesis Eq 3.18–3.19; the compiled form of ``disturbances.gravity_gradient_torque`` with
    ``n_gg = sqrt(μ/r³)`` (rad/s, ``disturbances.gravity_gradient_rate``; the thesis writes ``ω_o``). ``n`` is
    the unit nadir (or zenith: the term is quadratic) in body, ``J`` (3, 3) the inertia.
    """
    t = np.empty(3)
    t[0], t[1], t[2] = gravity_gradient_xyz(n[0], n[1], n[2], J, 3.0 * n_gg * n_gg)
    return t
