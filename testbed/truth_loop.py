"""The truth side's per-step stages, and the reference loop compiled over all steps.

One step of the closed loop is five named stages, each a numba function on plain arrays:

``true_vectors``  truth ``q_bi`` → ``A_bo`` and the noise-free body vectors (sun, nadir, field);
``sense``         body vectors → direction-sensor outputs and validity (:mod:`testbed.sensors`);
``decide``        the reference onboard software: :func:`testbed.controller.control_law` on the true state
                  (or zero commands with the controller off) → per-wheel torques and a dipole;
``saturate``      wheel torque and momentum limits, coil limits and the actuators' truth errors
                  (:mod:`testbed.actuators`) → applied wheel torques and the produced dipole;
``actuate``       the magnetic and aerodynamic torques (:mod:`testbed.disturbances`) → the external torque held
                  over the step;
``integrate``     :func:`testbed.dynamics.rk4_step` to ``k + 1``.

:func:`run` is the reference loop (no anomaly hooks, controller on the true state) as one compiled loop over all
steps writing into preallocated telemetry arrays. :func:`testbed.simulator.simulate` uses it whenever it applies
and otherwise runs the same stage functions from a readable Python loop with the anomaly hooks and the onboard
pipeline in between; ``tests/test_simulation.py`` checks that both paths give the same telemetry.

Parameter groups are tuples of arrays (built by :func:`testbed.simulator.build_plan`):

* ``sens``: ``(enabled (4,), R (4, 3, 3), boresight (4, 3), cos_fov (4,), fov_limited (4,), face (4, 3),
  has_face (4,), bias (4, 3), sigma (4,), bits (4,), saturation (4,), residual_field_b_T (3,), albedo_on,
  albedo, diode_normals (K, 3), diode_solve (3, K), earth_radius_m, n_rings, n_azimuth, coupling_on,
  coil_coupling (3, 3))``, sensors in the order of :data:`testbed.interfaces.DIRECTION_SENSORS` (albedo on the
  coarse sun sensor and coil coupling on the magnetometer, :mod:`testbed.sensors`);
* ``ctrl``: ``(J, kp, kd, k_w, h_ref, dump_delay_steps, body_triad, control_on, wheel_pinv (n_w, 3),
  wheel_axes_nominal (n_w, 3), attitude_profile code (testbed.controller.ATTITUDE_PROFILES))``;
* ``act``: ``(torque_scale (n_w,), torque_max, h_max, dt_s, coil_pinv (n_c, 3), m_max, coil_scale (n_c,),
  coil_axes_nominal (n_c, 3), coil_unit_scale (n_c,), coil_axes_true (n_c, 3), aero_on, area, normal, centre,
  sigma_t, sigma_n, exit_velocity_ratio, coil_duty)``, ``coil_duty`` the coils' on-fraction of a step (1, or
  ``1 − controller.blanking_duty`` with magnetometer blanking);
* ``dyn``: ``(dt_s, substeps, J, Jinv, wheel_axes_true, mu, gg_on, gyro_on, imb_on, wheel_inertia, us, ud,
  wheel_pos, e1, e2)``, the arguments of :func:`testbed.dynamics.rk4_step` after the state.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from testbed.actuators import coil_dipole, saturate_wheel_torques
from testbed.controller import MODE_OFF, control_law
from testbed.dynamics import rk4_step
from testbed.kernels import aero_torque, cross, dcm_from_quat, quat_product
from testbed.sensors import albedo_offset, direction_measurement, sees

__all__ = ["actuate", "decide", "integrate", "run", "saturate", "sense", "true_vectors"]

SUN_FINE, SUN_COARSE, NADIR, MAG = 0, 1, 2, 3


@njit(cache=True)
def true_vectors(q_bi, A_oi, sun_o, mag_o_T, A_bi, A_bo, truth):
    """Stage 1: ``A_bi = A(q_bi)``, ``A_bo = A_bi A_oiᵀ`` (3, 3) and the true body vectors ``truth`` (4, 3), all
    written in place. Rows of ``truth``: sun (both sun sensors), nadir ``A_bo[:, 2]``, Earth field (T).
    ``A_oi`` (3, 3) is read transposed (``A_io[m, j] = A_oi[j, m]``), so no transposed copy of the (N, 3, 3)
    environment array is needed.
    """
    A = dcm_from_quat(q_bi)
    for i in range(3):
        for j in range(3):
            A_bi[i, j] = A[i, j]
    for i in range(3):
        for j in range(3):
            A_bo[i, j] = A_bi[i, 0] * A_oi[j, 0] + A_bi[i, 1] * A_oi[j, 1] + A_bi[i, 2] * A_oi[j, 2]
    for i in range(3):
        s = A_bo[i, 0] * sun_o[0] + A_bo[i, 1] * sun_o[1] + A_bo[i, 2] * sun_o[2]
        truth[SUN_FINE, i] = s
        truth[SUN_COARSE, i] = s
        truth[NADIR, i] = A_bo[i, 2]
        truth[MAG, i] = A_bo[i, 0] * mag_o_T[0] + A_bo[i, 1] * mag_o_T[1] + A_bo[i, 2] * mag_o_T[2]


@njit(cache=True)
def sense(k, truth, sun_b, eclipse, sens, noise, meas, valid, nadir_b, r_i, dipole_prev):
    """Stage 2: direction-sensor outputs of step ``k`` into ``meas[:, k]`` (4, N, 3) and ``valid[:, k]`` (4, N).

    ``truth`` (4, 3) the (possibly anomaly-changed) true vectors, ``sun_b`` and ``nadir_b`` the true sun (blinds
    the nadir sensor) and nadir, ``noise`` (4, N, 3) the pre-drawn standard-normal draws, ``r_i`` (3,) the
    position (m, for the albedo), ``dipole_prev`` (3,) the coils' body dipole of step ``k − 1`` (A·m², for the
    coil coupling). Invalid outputs stay NaN.
    """
    (enabled, R, bore, cos_fov, limited, face, has_face, bias, sigma, bits, sat, resid, alb_on, albedo, normals,
     solve, radius, n_rings, n_az, coupling_on, K) = sens
    out = np.empty(3)
    v = np.empty(3)
    for s in range(4):
        if not enabled[s]:
            continue
        for j in range(3):
            v[j] = truth[s, j]
        if s == MAG:
            for j in range(3):
                v[j] += resid[j]
            if coupling_on:
                for j in range(3):
                    v[j] += K[j, 0] * dipole_prev[0] + K[j, 1] * dipole_prev[1] + K[j, 2] * dipole_prev[2]
            ok = True
        elif s == NADIR:
            ok = (sees(v, R[s], bore[s], cos_fov[s], limited[s], face[s], has_face[s])
                  and (eclipse or not sees(sun_b, R[s], bore[s], cos_fov[s], limited[s], face[s], has_face[s])))
        else:
            ok = (not eclipse) and sees(v, R[s], bore[s], cos_fov[s], limited[s], face[s], has_face[s])
            if ok and s == SUN_COARSE and alb_on:
                r_m = math.sqrt(r_i[0] * r_i[0] + r_i[1] * r_i[1] + r_i[2] * r_i[2])
                currents = np.empty(normals.shape[0])
                dv = np.empty(3)
                albedo_offset(nadir_b, sun_b, r_m, normals, solve, face[s], has_face[s], albedo, radius, n_rings,
                              n_az, currents, dv)
                for j in range(3):
                    v[j] += dv[j]
        if ok and direction_measurement(v, R[s], bias[s], sigma[s], noise[s, k], bits[s], sat[s], out):
            for j in range(3):
                meas[s, k, j] = out[j]
            valid[s, k] = True


@njit(cache=True)
def decide(k, q_bi, q_io, omega_bi_b, h_meas, eclipse_ref, sun_ref_o, omega_o_ref, mag_ref_o_T, ctrl, state,
           q_bo, torque_cmd, dipole_cmd, q_c):
    """Stage 3: the reference onboard software on the true state (or zero commands with the controller off).

    Writes ``q_bo = q_bi ⊗ q_io`` (4,), the per-wheel commanded torques ``torque_cmd`` (n_w,), the commanded body
    dipole ``dipole_cmd`` (3, before coil saturation) and ``q_c`` (4,); returns the mode.
    """
    J, kp, kd, k_w, h_ref, dump_delay, body_triad, control_on, pinv, axes_nom, profile = ctrl
    qb = quat_product(q_bi, q_io)
    for j in range(4):
        q_bo[j] = qb[j]
    if not control_on:
        torque_cmd[:] = 0.0
        dipole_cmd[:] = 0.0
        q_c[:] = np.nan
        return MODE_OFF
    h_b = np.zeros(3)
    for i in range(h_meas.shape[0]):
        for j in range(3):
            h_b[j] += h_meas[i] * axes_nom[i, j]
    n_w_b = np.empty(3)
    mode = control_law(k, qb, omega_bi_b, h_b, eclipse_ref, sun_ref_o, omega_o_ref, mag_ref_o_T, J, kp, kd, k_w,
                       h_ref, dump_delay, body_triad, state, n_w_b, dipole_cmd, q_c, profile)
    for i in range(pinv.shape[0]):
        torque_cmd[i] = pinv[i, 0] * n_w_b[0] + pinv[i, 1] * n_w_b[1] + pinv[i, 2] * n_w_b[2]
    return mode


@njit(cache=True)
def saturate(torque_cmd, dipole_cmd, h_w, act, torque_w, dipole_nominal, dipole_true):
    """Stage 4a: the actuators' response — applied wheel torques (n_w,), the coil dipole as commanded (nominal axes
    and scales, what the onboard software believes) and as produced (true axes and scale factors), (3,) each; both
    times the coils' on-fraction ``coil_duty`` (magnetometer blanking)."""
    (scale, torque_max, h_max, dt_s, coil_pinv, m_max, coil_scale, coil_axes_nom, unit_scale, coil_axes_true,
     _, _, _, _, _, _, _, duty) = act
    saturate_wheel_torques(torque_cmd, h_w, scale, torque_max, h_max, dt_s, torque_w)
    coil_dipole(dipole_cmd, coil_pinv, m_max, unit_scale, coil_axes_nom, dipole_nominal)
    coil_dipole(dipole_cmd, coil_pinv, m_max, coil_scale, coil_axes_true, dipole_true)
    if duty != 1.0:  # magnetometer blanking: the coils are on for the fraction ``duty`` of the step
        for j in range(3):
            dipole_nominal[j] *= duty
            dipole_true[j] *= duty


@njit(cache=True)
def actuate(dipole_b, extra_dipole_b, extra_torque_b, mag_b_T, A_bi, v_rel_i, density, act, n_mag, n_aero):
    """Stage 4b: external torques held over the step (N·m, (3,)): magnetic ``(m + m_extra) × B`` into ``n_mag``,
    aerodynamic (thesis Eq 3.20, flow ``A_bi v_rel_i``) into ``n_aero``; returns their sum with ``extra_torque_b``."""
    _, _, _, _, _, _, _, _, _, _, aero_on, area, normal, centre, sigma_t, sigma_n, s_ratio, _ = act
    m = dipole_b + extra_dipole_b
    nm = cross(m, mag_b_T)
    n_ext = np.empty(3)
    for j in range(3):
        n_mag[j] = nm[j]
        n_ext[j] = nm[j] + extra_torque_b[j]
    if aero_on:
        v_b = np.empty(3)
        for i in range(3):
            v_b[i] = A_bi[i, 0] * v_rel_i[0] + A_bi[i, 1] * v_rel_i[1] + A_bi[i, 2] * v_rel_i[2]
        na = aero_torque(v_b, density, area, normal, centre, sigma_t, sigma_n, s_ratio)
        for j in range(3):
            n_aero[j] = na[j]
            n_ext[j] += na[j]
    return n_ext


@njit(cache=True)
def integrate(q_bi, omega_bi_b, h_w, theta_w, torque_w, n_ext, r0, v0, r1, v1, dyn):
    """Stage 5: RK4 (:func:`testbed.dynamics.rk4_step`) over one step, in place; False if the state is not finite."""
    dt, substeps, J, Jinv, axes, mu, gg_on, gyro_on, imb_on, Iw, us, ud, wheel_pos, e1, e2 = dyn
    rk4_step(q_bi, omega_bi_b, h_w, theta_w, dt, substeps, J, Jinv, axes, torque_w, n_ext, r0, v0, r1, v1, mu,
             gg_on, gyro_on, imb_on, Iw, us, ud, wheel_pos, e1, e2)
    ok = True
    for j in range(4):
        ok = ok and math.isfinite(q_bi[j])
    for j in range(3):
        ok = ok and math.isfinite(omega_bi_b[j])
    for i in range(h_w.shape[0]):
        ok = ok and math.isfinite(h_w[i])
    return ok


@njit(cache=True)
def run(q_bi, omega_bi_b, h_w, theta_w, env, sens, ctrl, act, dyn, noise, tacho, out):
    """The reference loop over all N steps, compiled; fills the telemetry arrays ``out`` in place.

    Parameters
    ----------
    q_bi, omega_bi_b, h_w, theta_w : ndarray
        Initial truth state (4,), (3,), (n_w,), (n_w,); advanced in place.
    env : tuple
        Per-step inputs ``(A_oi (N, 3, 3), q_io (N, 4), sun_o (N, 3), mag_o_T (N, 3),
        eclipse (N,), eclipse_ref (N,), sun_ref_o (N, 3), omega_o_ref (N,), mag_ref_o_T (N, 3),
        v_rel_i (N, 3), density (N,), r_i_m (N, 3), rdot_i_m_s (N, 3))``.
    sens, ctrl, act, dyn : tuple
        Parameter groups (module docstring).
    noise : ndarray (4, N, 3)
        Direction-sensor standard-normal draws. ``tacho`` (N, n_w): tachometer noise (N·m·s).
    out : tuple
        Telemetry arrays ``(q_bi, q_bo, omega_bi_b, h_w, sun_true_b, nadir_true_b, mag_true_b_T, meas (4, N, 3),
        valid (4, N), wheel_h_meas, wheel_torque_cmd, wheel_torque_applied, dipole_cmd_b, dipole_applied_b,
        magnetic_torque_b, aero_torque_b, mode, q_c)``.

    Returns
    -------
    int
        −1, or the first step whose state is not finite.
    """
    A_oi, q_io, sun_o, mag_o, ecl, ecl_ref, sun_ref, w_o_ref, mag_ref, v_rel, rho, r, rdot = env
    (o_q_bi, o_q_bo, o_w, o_h, o_sun, o_nadir, o_mag, meas, valid, o_hmeas, o_tcmd, o_tapp, o_dcmd, o_dapp,
     o_nmag, o_naero, o_mode, o_qc) = out
    N = A_oi.shape[0]
    A_bi = np.empty((3, 3))
    A_bo = np.empty((3, 3))
    truth = np.empty((4, 3))
    dip_raw = np.empty(3)
    state = np.array([-2, 0], dtype=np.int64)
    zero3 = np.zeros(3)
    dip_true = np.empty(3)
    for k in range(N):
        o_q_bi[k] = q_bi
        o_w[k] = omega_bi_b
        o_h[k] = h_w
        true_vectors(q_bi, A_oi[k], sun_o[k], mag_o[k], A_bi, A_bo, truth)
        o_sun[k] = truth[SUN_FINE]
        o_nadir[k] = truth[NADIR]
        o_mag[k] = truth[MAG]
        sense(k, truth, truth[SUN_FINE], ecl[k], sens, noise, meas, valid, truth[NADIR], r[k],
              o_dapp[k - 1] if k > 0 else zero3)
        for i in range(h_w.shape[0]):
            o_hmeas[k, i] = h_w[i] + tacho[k, i]
        o_mode[k] = decide(k, q_bi, q_io[k], omega_bi_b, o_hmeas[k], ecl_ref[k], sun_ref[k], w_o_ref[k],
                           mag_ref[k], ctrl, state, o_q_bo[k], o_tcmd[k], dip_raw, o_qc[k])
        saturate(o_tcmd[k], dip_raw, h_w, act, o_tapp[k], o_dcmd[k], dip_true)
        o_dapp[k] = dip_true
        n_ext = actuate(dip_true, zero3, zero3, truth[MAG], A_bi, v_rel[k], rho[k], act, o_nmag[k], o_naero[k])
        if k + 1 < N and not integrate(q_bi, omega_bi_b, h_w, theta_w, o_tapp[k], n_ext, r[k], rdot[k], r[k + 1],
                                       rdot[k + 1], dyn):
            return k + 1
    return -1
