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
:func:`propagate` is the keyword-argument entry point for propagating the dynamics alone (any orbit, optional
wheels, external torque as a callback or arrays; ``docs/dynamics.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from testbed.environment.orbit_source import MU_EARTH_M3_S2, Orbit, as_orbit
from testbed.kernels import dcm_from_quat, gravity_gradient_xyz, hermite_position

__all__ = ["MU_EARTH_M3_S2", "Propagation", "WheelImbalance", "propagate", "rk4_step", "wheel_radial_axes"]

FloatArray = NDArray[np.float64]
# MU_EARTH_M3_S2 = 3.986004418e14: WGS-84/EGM-96 (Vallado 2013); SGP4 itself uses WGS-72 internally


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
    if gg_on:  # thesis Eq 3.18–3.19 with 3μ/r³ at the stage's orbit position (the one kernel: testbed.kernels)
        gx, gy, gz = gravity_gradient_xyz(nx, ny, nz, J, 3.0 * mu / (rn * rn * rn))
        tx += gx
        ty += gy
        tz += gz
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


class WheelImbalance(NamedTuple):
    """Wheel imbalance (thesis Eq 3.23–3.25): spin inertia (kg·m²), static (kg·m) and dynamic (kg·m²)
    imbalance, and wheel positions (n_w, 3) m in body."""

    wheel_inertia_kg_m2: float
    static_kg_m: float
    dynamic_kg_m2: float
    positions_b_m: ArrayLike


class Propagation(NamedTuple):
    """Result of :func:`propagate`: the state at every output time (row 0 = the initial state)."""

    t_s: FloatArray  #: (N,) s
    q_bi: FloatArray  #: (N, 4) scalar last, unit, ``A(q_bi) v_i = v_b``
    omega_bi_b: FloatArray  #: (N, 3) rad/s
    h_w: FloatArray  #: (N, n_w) N·m·s (n_w = 0 without wheels)


TorqueLike = ArrayLike | Callable[[int, float, FloatArray, FloatArray, FloatArray], ArrayLike] | None


def _held(value: TorqueLike, n_seg: int, width: int, name: str):
    """A per-step source of a held vector: callable, constant (width,), or (n_seg, width) array."""
    if value is None:
        z = np.zeros(width)
        return lambda k, t, q, w, h: z
    if callable(value):
        def call(k, t, q, w, h):
            out = np.asarray(value(k, t, q.copy(), w.copy(), h.copy()), dtype=np.float64).reshape(-1)
            if out.shape != (width,) or not np.all(np.isfinite(out)):
                raise ValueError(f"propagate.{name}: the callback must return {width} finite values, got {out!r}")
            return np.ascontiguousarray(out)
        return call
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (width,):
        arr = np.broadcast_to(arr, (n_seg, width))
    if arr.shape != (n_seg, width) or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"propagate.{name}: expected a callable, shape ({width},) or ({n_seg}, {width}) finite, "
            f"got shape {arr.shape}"
        )
    arr = np.ascontiguousarray(arr)
    return lambda k, t, q, w, h: arr[k]


def propagate(
    *,
    t_s: ArrayLike,
    q0_bi: ArrayLike,
    omega0_bi_b: ArrayLike,
    inertia_kg_m2: ArrayLike,
    orbit: Orbit | tuple | Callable | None = None,
    start_jd: tuple[float, float] | None = None,
    mu_m3_s2: float | None = None,
    torque_b: TorqueLike = None,
    wheel_axes_b: ArrayLike | None = None,
    h0_w: ArrayLike | None = None,
    wheel_torque: TorqueLike = None,
    wheel_imbalance: WheelImbalance | None = None,
    gravity_gradient: bool = True,
    gyroscopic: bool = True,
    max_substep_s: float = 0.1,
) -> Propagation:
    """Propagate the rigid-body attitude dynamics (Eq 3.11, RK4 of :func:`rk4_step`) over a time grid.

    Parameters
    ----------
    t_s : array_like (N,)
        Output times, s from the run start, strictly increasing; the state is returned at each. Each
        interval is integrated with ``ceil(Δt / max_substep_s)`` RK4 substeps; torques are held over it.
    q0_bi : array_like (4,)
        Initial inertial attitude (scalar last; normalised). From Basilisk's MRP ``sigma_BN``:
        :func:`testbed.attitude.mrp_to_quat`.
    omega0_bi_b : array_like (3,)
        Initial body rate relative to inertial, in body, rad/s.
    inertia_kg_m2 : array_like (3, 3)
        Symmetric positive definite inertia about the centre of mass, body axes.
    orbit : Orbit, (t, r, v) tuple, callable, or None
        The orbit (EIC, m and m/s), for the gravity gradient: an :class:`testbed.environment.Orbit`
        (``SGP4Orbit``, ``TwoBodyOrbit``, ``TabulatedOrbit``), arrays ``(t_s, r, v)`` (cubic Hermite between
        their samples), or a function ``t -> (r, v)`` vectorised over times. Between output times the RK4
        stages see the cubic Hermite interpolation of the positions and position derivatives at the
        output times (DESIGN.md "Integration"). ``None`` only with ``gravity_gradient=False``.
    start_jd : (float, float), optional
        Run start as (whole, fraction) Julian date, for an SGP4 orbit (default: its TLE epoch).
    mu_m3_s2 : float, optional
        Gravitational parameter of the gravity gradient; default the orbit's ``mu_m3_s2`` if it has one,
        else WGS-84's Earth.
    torque_b : callable, array_like (3,) or (N−1, 3), optional
        External body torque (N·m) held over each interval; a callable ``f(k, t_k, q_bi, omega_bi_b, h_w)``
        is called at the start of interval k with the state there.
    wheel_axes_b : array_like (n_w, 3), optional
        Reaction-wheel spin axes (body, normalised). None = no wheels.
    h0_w : array_like (n_w,), optional
        Initial wheel momenta (N·m·s), default zero.
    wheel_torque : callable, array_like (n_w,) or (N−1, n_w), optional
        Motor torque on each wheel (N·m) held over each interval (callable as ``torque_b``).
    wheel_imbalance : WheelImbalance, optional
        Static and dynamic wheel imbalance (thesis Eq 3.23–3.25); default none.
    gravity_gradient, gyroscopic : bool
        Switch the gravity-gradient torque and the gyroscopic term ``ω × (Jω + A_w h_w)``.
    max_substep_s : float
        Largest RK4 substep, s.

    Returns
    -------
    Propagation
        ``t_s`` (N,), ``q_bi`` (N, 4), ``omega_bi_b`` (N, 3), ``h_w`` (N, n_w).

    Raises
    ------
    ValueError
        A malformed argument (the message names it).
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if t.size < 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0.0):
        raise ValueError("propagate.t_s: must be a finite, strictly increasing 1-D array")
    q = np.array(q0_bi, dtype=np.float64).reshape(-1)
    nq = float(np.sqrt(q @ q)) if q.shape == (4,) else 0.0
    if q.shape != (4,) or not np.isfinite(nq) or nq < 1e-6:
        raise ValueError(f"propagate.q0_bi: must be 4 finite values of nonzero norm, got {q0_bi!r}")
    q /= nq
    w = np.array(omega0_bi_b, dtype=np.float64).reshape(-1)
    if w.shape != (3,) or not np.all(np.isfinite(w)):
        raise ValueError(f"propagate.omega0_bi_b: must be 3 finite values, got {omega0_bi_b!r}")
    J = np.ascontiguousarray(inertia_kg_m2, dtype=np.float64)
    if J.shape != (3, 3) or not np.all(np.isfinite(J)) or not np.allclose(J, J.T, rtol=0, atol=1e-12 * np.abs(J).max()):
        raise ValueError("propagate.inertia_kg_m2: must be a finite symmetric (3, 3) matrix")
    if not np.all(np.linalg.eigvalsh(J) > 0.0):
        raise ValueError("propagate.inertia_kg_m2: must be positive definite")
    Jinv = np.ascontiguousarray(np.linalg.inv(J))
    if not max_substep_s > 0.0:
        raise ValueError(f"propagate.max_substep_s: must be > 0, got {max_substep_s!r}")
    # orbit at the output times (positions and their time derivatives, for the Hermite stages)
    if orbit is None:
        if gravity_gradient:
            raise ValueError("propagate.orbit: required with gravity_gradient=True")
        r = np.tile([7.0e6, 0.0, 0.0], (t.size, 1))  # unused: only the gravity gradient reads it
        rdot = np.zeros((t.size, 3))
        src_mu = None
    else:
        src = as_orbit(orbit)
        sample = src.sample(t, start_jd)
        r, rdot = np.ascontiguousarray(sample.r), np.ascontiguousarray(sample.rdot)
        src_mu = getattr(src, "mu_m3_s2", None)
    mu = float(mu_m3_s2 if mu_m3_s2 is not None else (src_mu if src_mu is not None else MU_EARTH_M3_S2))
    # wheels
    if wheel_axes_b is None:
        axes = np.zeros((0, 3))
    else:
        axes = np.array(wheel_axes_b, dtype=np.float64)
        if axes.ndim != 2 or axes.shape[1] != 3 or not np.all(np.isfinite(axes)):
            raise ValueError(f"propagate.wheel_axes_b: must be (n_w, 3) finite, got shape {axes.shape}")
        na = np.linalg.norm(axes, axis=1, keepdims=True)
        if np.any(na < 1e-12):
            raise ValueError("propagate.wheel_axes_b: zero axis")
        axes = np.ascontiguousarray(axes / na)
    n_w = axes.shape[0]
    h = np.zeros(n_w) if h0_w is None else np.array(h0_w, dtype=np.float64).reshape(-1)
    if h.shape != (n_w,) or not np.all(np.isfinite(h)):
        raise ValueError(f"propagate.h0_w: must be {n_w} finite values, got {h0_w!r}")
    theta = np.zeros(n_w)
    if wheel_imbalance is not None and n_w > 0:
        e1, e2 = wheel_radial_axes(axes)
        imb = wheel_imbalance
        pos = np.ascontiguousarray(imb.positions_b_m, dtype=np.float64)
        if pos.shape != (n_w, 3):
            raise ValueError(f"propagate.wheel_imbalance.positions_b_m: must be ({n_w}, 3), got {pos.shape}")
        if not imb.wheel_inertia_kg_m2 > 0.0:
            raise ValueError("propagate.wheel_imbalance.wheel_inertia_kg_m2: must be > 0")
        imb_on, i_w, us, ud = True, float(imb.wheel_inertia_kg_m2), float(imb.static_kg_m), float(imb.dynamic_kg_m2)
    else:
        e1 = e2 = pos = np.zeros((n_w, 3))
        imb_on, i_w, us, ud = False, 1.0, 0.0, 0.0
    n_seg = t.size - 1
    ext = _held(torque_b, n_seg, 3, "torque_b")
    wtq = _held(wheel_torque, n_seg, n_w, "wheel_torque")
    out_q = np.empty((t.size, 4))
    out_w = np.empty((t.size, 3))
    out_h = np.empty((t.size, n_w))
    out_q[0], out_w[0], out_h[0] = q, w, h
    for k in range(n_seg):
        dt = float(t[k + 1] - t[k])
        substeps = max(1, math.ceil(dt / max_substep_s - 1e-9))
        n_ext = ext(k, float(t[k]), q, w, h)
        tw = wtq(k, float(t[k]), q, w, h)
        rk4_step(q, w, h, theta, dt, substeps, J, Jinv, axes, tw, n_ext, r[k], rdot[k], r[k + 1], rdot[k + 1],
                 mu, gravity_gradient, gyroscopic, imb_on, i_w, us, ud, pos, e1, e2)
        out_q[k + 1], out_w[k + 1], out_h[k + 1] = q, w, h
    return Propagation(t, out_q, out_w, out_h)
