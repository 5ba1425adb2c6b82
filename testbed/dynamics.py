"""Rigid-body attitude dynamics with reaction wheels, integrated by RK4 (thesis Eq 3.11, Algorithm 3.1).

State (inertial attitude, DESIGN.md "Integration"): ``q_bi`` (4, scalar last), ``omega_bi_b`` (3, rad/s),
wheel momenta ``h_w`` (n_w, N·m·s, about each wheel's spin axis) and wheel angles ``theta_w`` (n_w, rad,
only for the imbalance torques).

Equations, body frame::

    J ω̇ = N_ext + N_gg − ω × (J ω + A_w h_w) − A_w N_w + N_imb      (Eq 3.11 with N_c = N_m − N_w)
    ḣ_w = N_w          θ̇_w = h_w / I_w          q̇_bi = ½ Ω(ω) q_bi     (Eq 4.5)

``A_w`` (3, n_w) holds the spin axes as columns, ``N_w`` is the motor torque on each wheel, ``N_ext``
every torque held over the step (magnetorquers, aerodynamics, dipole anomaly), ``N_gg`` the gravity
gradient ``3 μ/|r|³ (n̂ × J n̂)`` (Eq 3.18 with ``ω_o² → μ/|r|³``, exact for any orbit; ``n̂`` the nadir in
body) evaluated at every RK4 stage with the orbit position from cubic Hermite interpolation of the step's
end points (sub-millimetre at 1 s steps). The gyroscopic term is Eq 3.17 with the erratum fixed
(``ω × (Jω + h)``, not ``ω̇``).

Wheel imbalance (Eq 3.23–3.25): the static and dynamic imbalance torques spin at the wheel rate (up to
~108 Hz), far above the 10 Hz substep rate, so sampling them at RK4 stages would alias them into fake
low-frequency torques. Each substep instead uses their exact time average over the substep (the wheel
rate held over the substep): the angular impulse is right and nothing aliases; the unresolved jitter
it leaves out has an attitude amplitude below ~U Ω²/(J Ω²) ≈ 1e-9 rad. ``h_w/I_w`` is used as the wheel
speed (the body-rate part of the wheel's momentum, < 1e-5 relative, is neglected there only).

The kernel is compiled with numba (``cache=True``); ``rk4_step.py_func`` is the same code in pure Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from testbed.kernels import dcm_from_quat, hermite_position

__all__ = ["MU_EARTH_M3_S2", "rk4_step", "wheel_radial_axes"]

MU_EARTH_M3_S2 = 3.986004418e14  # WGS-84/EGM-96 (Vallado 2013); SGP4 itself uses WGS-72 internally


def wheel_radial_axes(axes_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit radial axes ``e1, e2`` (n_w, 3) perpendicular to each spin axis, ``e1 × e2 = a``.

    The imbalance mass sits along ``cos θ e1 + sin θ e2`` at wheel angle θ (the thesis's arbitrary phase is
    zero).
    """
    a = np.asarray(axes_b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    helper = np.where(np.abs(a[:, [0]]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(a, e1)
    return e1, e2


@njit(cache=True)
def _omega_dot(w0, w1, w2, q, h_w, J, Jinv, axes, torque_w, n_ext, r, mu, gg_on, gyro_on, n_imb):
    # nadir in body: A(q_bi) @ (-r/|r|); the sign is irrelevant for the quadratic gravity-gradient term
    A = dcm_from_quat(q)
    rn = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    x, y, z = r[0] / rn, r[1] / rn, r[2] / rn
    nx = A[0, 0] * x + A[0, 1] * y + A[0, 2] * z
    ny = A[1, 0] * x + A[1, 1] * y + A[1, 2] * z
    nz = A[2, 0] * x + A[2, 1] * y + A[2, 2] * z
    tx = n_ext[0] + n_imb[0]
    ty = n_ext[1] + n_imb[1]
    tz = n_ext[2] + n_imb[2]
    if gg_on:
        k = 3.0 * mu / (rn * rn * rn)
        jx = J[0, 0] * nx + J[0, 1] * ny + J[0, 2] * nz
        jy = J[1, 0] * nx + J[1, 1] * ny + J[1, 2] * nz
        jz = J[2, 0] * nx + J[2, 1] * ny + J[2, 2] * nz
        tx += k * (ny * jz - nz * jy)
        ty += k * (nz * jx - nx * jz)
        tz += k * (nx * jy - ny * jx)
    # wheel momentum and reaction torque in body
    hx = 0.0
    hy = 0.0
    hz = 0.0
    for i in range(h_w.shape[0]):
        hx += axes[i, 0] * h_w[i]
        hy += axes[i, 1] * h_w[i]
        hz += axes[i, 2] * h_w[i]
        tx -= axes[i, 0] * torque_w[i]
        ty -= axes[i, 1] * torque_w[i]
        tz -= axes[i, 2] * torque_w[i]
    if gyro_on:
        Hx = J[0, 0] * w0 + J[0, 1] * w1 + J[0, 2] * w2 + hx
        Hy = J[1, 0] * w0 + J[1, 1] * w1 + J[1, 2] * w2 + hy
        Hz = J[2, 0] * w0 + J[2, 1] * w1 + J[2, 2] * w2 + hz
        tx -= w1 * Hz - w2 * Hy
        ty -= w2 * Hx - w0 * Hz
        tz -= w0 * Hy - w1 * Hx
    return (Jinv[0, 0] * tx + Jinv[0, 1] * ty + Jinv[0, 2] * tz,
            Jinv[1, 0] * tx + Jinv[1, 1] * ty + Jinv[1, 2] * tz,
            Jinv[2, 0] * tx + Jinv[2, 1] * ty + Jinv[2, 2] * tz)


@njit(cache=True)
def _q_dot(q, w0, w1, w2, out):
    # q̇ = ½ Ω(ω) q, Ω of thesis Eq 4.5
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    out[0] = 0.5 * (w2 * q2 - w1 * q3 + w0 * q4)
    out[1] = 0.5 * (-w2 * q1 + w0 * q3 + w1 * q4)
    out[2] = 0.5 * (w1 * q1 - w0 * q2 + w2 * q4)
    out[3] = 0.5 * (-w0 * q1 - w1 * q2 - w2 * q3)


@njit(cache=True)
def rk4_step(q, w, h_w, theta_w, dt, substeps, J, Jinv, axes, torque_w, n_ext, r0, v0, r1, v1, mu,
             gg_on, gyro_on, imb_on, wheel_inertia, us, ud, wheel_pos, e1, e2):
    """Advance the state over one step ``dt`` with ``substeps`` RK4 substeps (Algorithm 3.1), in place.

    Parameters
    ----------
    q : ndarray (4,)
        ``q_bi``, scalar last; renormalised after the step.
    w : ndarray (3,)
        ``omega_bi_b`` (rad/s).
    h_w, theta_w : ndarray (n_w,)
        Wheel momenta (N·m·s) and angles (rad).
    dt : float
        Step (s). ``substeps`` : int.
    J, Jinv : ndarray (3, 3)
        Inertia (kg·m²) and its inverse.
    axes : ndarray (n_w, 3)
        Wheel spin axes (rows, unit, body).
    torque_w : ndarray (n_w,)
        Applied motor torque on each wheel (N·m), held over the step.
    n_ext : ndarray (3,)
        External body torque held over the step (N·m).
    r0, v0, r1, v1 : ndarray (3,)
        Orbit position (m) and velocity (m/s), EIC, at the start and end of the step.
    mu : float
        Gravitational parameter (m³/s²).
    gg_on, gyro_on, imb_on : bool
        Gravity gradient, gyroscopic coupling and wheel imbalance switches.
    wheel_inertia, us, ud : float
        Wheel spin inertia (kg·m²), static (kg·m) and dynamic (kg·m²) imbalance.
    wheel_pos, e1, e2 : ndarray (n_w, 3)
        Wheel positions (m) and radial axes (:func:`wheel_radial_axes`).
    """
    h = dt / substeps
    n_w = h_w.shape[0]
    r = np.empty(3)
    kq = np.empty((4, 4))
    kw = np.empty((4, 3))
    qs = np.empty(4)
    hs = np.empty(n_w)
    n_imb = np.zeros(3)
    for s in range(substeps):
        # imbalance torque averaged over the substep (no aliasing; see module docstring)
        n_imb[0] = 0.0
        n_imb[1] = 0.0
        n_imb[2] = 0.0
        if imb_on:
            for i in range(n_w):
                om = h_w[i] / wheel_inertia
                a0 = theta_w[i]
                da = om * h
                if abs(da) > 1e-6:
                    c = (math.sin(a0 + da) - math.sin(a0)) / da
                    sn = (math.cos(a0) - math.cos(a0 + da)) / da
                else:
                    c = math.cos(a0 + 0.5 * da)
                    sn = math.sin(a0 + 0.5 * da)
                om2 = om * om
                ux = c * e1[i, 0] + sn * e2[i, 0]
                uy = c * e1[i, 1] + sn * e2[i, 1]
                uz = c * e1[i, 2] + sn * e2[i, 2]
                # static: force U_s Ω² u at the wheel position (Eq 3.23–3.24); dynamic: U_d Ω² u (Eq 3.25)
                fx, fy, fz = us * om2 * ux, us * om2 * uy, us * om2 * uz
                p = wheel_pos[i]
                n_imb[0] += p[1] * fz - p[2] * fy + ud * om2 * ux
                n_imb[1] += p[2] * fx - p[0] * fz + ud * om2 * uy
                n_imb[2] += p[0] * fy - p[1] * fx + ud * om2 * uz
        for stage in range(4):
            if stage == 0:
                cq = 0.0
                frac = 0.0
            elif stage == 3:
                cq = 1.0
                frac = 1.0
            else:
                cq = 0.5
                frac = 0.5
            for j in range(4):
                qs[j] = q[j] + (cq * h * kq[stage - 1, j] if stage > 0 else 0.0)
            ws0 = w[0] + (cq * h * kw[stage - 1, 0] if stage > 0 else 0.0)
            ws1 = w[1] + (cq * h * kw[stage - 1, 1] if stage > 0 else 0.0)
            ws2 = w[2] + (cq * h * kw[stage - 1, 2] if stage > 0 else 0.0)
            tau = (s + frac) / substeps
            hermite_position(r0, v0, r1, v1, dt, tau, r)
            # wheel momentum at the stage: torque held, so h(t) is linear
            for i in range(n_w):
                hs[i] = h_w[i] + torque_w[i] * frac * h
            a0, a1, a2 = _omega_dot(ws0, ws1, ws2, qs, hs, J, Jinv, axes, torque_w, n_ext, r, mu,
                                    gg_on, gyro_on, n_imb)
            kw[stage, 0] = a0
            kw[stage, 1] = a1
            kw[stage, 2] = a2
            _q_dot(qs, ws0, ws1, ws2, kq[stage])
        for j in range(4):
            q[j] += h / 6.0 * (kq[0, j] + 2.0 * kq[1, j] + 2.0 * kq[2, j] + kq[3, j])
        for j in range(3):
            w[j] += h / 6.0 * (kw[0, j] + 2.0 * kw[1, j] + 2.0 * kw[2, j] + kw[3, j])
        for i in range(n_w):
            # θ̇ = h/I_w with h linear in time over the substep: exact integral
            theta_w[i] = np.fmod(theta_w[i] + (h_w[i] * h + 0.5 * torque_w[i] * h * h) / wheel_inertia,
                                   2.0 * math.pi)
            h_w[i] += torque_w[i] * h
    nq = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for j in range(4):
        q[j] /= nq
