"""numba-compiled single-step forms of a few formulas, for the per-step loops.

The vectorised functions of :mod:`testbed.attitude` and :mod:`testbed.disturbances` are the reference
implementations; these compiled forms exist only because a numpy call on a 3-vector costs 1–30 µs
(DESIGN.md, "Hot per-step code"). ``tests/test_kernels.py`` checks each against its reference.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["aero_torque", "dcm_from_quat", "hermite_position", "quat_from_dcm", "quat_product"]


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
