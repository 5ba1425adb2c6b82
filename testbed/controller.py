"""Attitude controller (thesis Ch. 4.3 with the SCENARIO.md fixes): quaternion feedback and momentum dumping.

Wheel torque (Eq 4.13–4.14, rate reference per mode)::

    N_w = Kp J q_err,vec + Kd J (ω − ω_ref) − ω × (J ω + h_w),   Kp = 2 ωn²,  Kd = 2 ζ ωn

with ``q_err = q ⊗ q_c⁻¹`` (Eq 4.15 with the erratum fixed; Markley–Crassidis product) taken on the short
way round. The body receives ``−N_w`` (Eq 3.11). Modes:

* **nadir** (eclipse): ``q_c = [0, 0, 0, 1]`` (SBC = ORC) and ``ω_ref = A_bo [0, −ω_o, 0]`` so that the body
  tracks the rotating orbit frame (ω_bo → 0).
* **sun following** (sunlight): body ``sun_axis_b`` (+z, the panels' active face) at the sun and body
  ``normal_axis_b`` (+y) along the orbit anti-normal projected perpendicular to the sun: an inertially fixed
  attitude, ``ω_ref = 0``. (Eq 4.16–4.17's smallest rotation from ORC is not inertially fixed and is singular
  at β = 0; SCENARIO.md.) If the sun is within 1e-6 rad of the anti-normal, the orbit-frame x axis is used
  for the second direction.

Attitude profiles (``controller.attitude_profile``):

* ``"thesis"`` (default): nadir in eclipse, sun following in sunlight, as above;
* ``"nadir_yaw_steering"``: nadir pointing with yaw steering over the whole orbit (mode
  ``MODE_YAW_STEERING``, modelled sun also in eclipse). Body ``sun_axis_b`` (+z, the panels' active face) at
  the zenith ``−z_o`` and body ``normal_axis_b`` (+y) along ``ẑen × ŝ``, the normal of the plane holding the
  zenith and the sun, so the sun stays in the body x–z plane on the +x side (``sun_b = (sin θ, 0, cos θ)``,
  θ the sun's zenith angle). That is the standard yaw-steering law: yaw about the local vertical by
  ``ψ = atan2(s_y, s_x)`` (``s`` the sun in ORC) — Bar-Sever (1996), "A new model for GPS yaw attitude",
  J. Geodesy 70:714–723, Eq 1 (``ψ = atan2(−tan β, sin μ)`` in orbit-angle form). With the sun moving in ORC as
  ``ṡ = ω_o (s_z, 0, −s_x)`` the yaw rate is ``ψ̇ = −ω_o s_y s_z / (s_x² + s_y²)`` (``ω_o/tan β`` at orbit noon:
  the "noon turn", singular only for β = 0), and ``ω_ref = A_bo ([0, −ω_o, 0] + ψ̇ ẑ_o)``, with the yaw
  acceleration ``ψ̈ = ω_o² s_x s_y (ρ² + 2 s_z²)/ρ⁴`` (``ρ² = s_x² + s_y²``) fed forward as ``−J A_bo ψ̈ ẑ_o`` in
  ``N_w`` (the PD alone lags the noon turn by tens of degrees at β = −8°). Momentum dumping runs
  from ``dump_delay_s`` after the first step, its torque ``m × B`` fed forward into ``N_w`` so the wheels
  absorb it (otherwise it is a disturbance the weak PD turns into ~10° of yaw error during the noon turn).
  Thesis preset (β = −8°): pointing error 0.15° median, 3.6° peak in the noon turn. The sun's zenith angle
  sweeps the whole range each orbit, so the
  panels' reflection windows (tilt 30–38° toward +x for the fine sensor, ``docs/sun_sensors.md``) are crossed
  twice an orbit (morning and afternoon) when |β| < 38°.

Momentum dumping (Eq 4.18–4.19 with the sign fixed): in nadir mode, ``dump_delay_s`` after entering it,
``e = −K_w (h_w − h_ref)`` and ``m = (B × e)/|B|²`` so that ``m × B = e⊥``.

Magnetometer blanking (``controller.mag_blanking``, off in the thesis preset): the onboard software switches the
magnetorquers off for the fraction ``controller.blanking_duty`` of each step and samples the magnetometer in that
window, so the samples carry none of the coils' own field; the coils' mean dipole over the step is then
``(1 − duty)`` of the command. The simulator applies both where the coil drive and the sample happen
(``testbed.truth_loop.saturate`` and ``sense``), for the reference loop and every onboard pipeline alike.

The law is one numba kernel, :func:`control_law`, with the mode history in a small state array; the compiled truth
loop (:mod:`testbed.truth_loop`) calls it directly and :class:`Controller` wraps it for Python callers (the
simulator's hook path and the closed-loop onboard pipelines).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from testbed.kernels import cross, dcm_from_quat, quat_from_dcm, quat_product
from testbed.scenario import ControllerConfig

__all__ = ["ATTITUDE_PROFILES", "MODE_NADIR", "MODE_OFF", "MODE_SUN", "MODE_YAW_STEERING", "ControlOutput",
           "Controller", "control_law", "sun_following_dcm", "yaw_steering_dcm"]

MODE_NADIR = 0
MODE_SUN = 1
MODE_YAW_STEERING = 2
#: ``controller.attitude_profile`` -> the code :func:`control_law` takes
ATTITUDE_PROFILES = {"thesis": 0, "nadir_yaw_steering": 1}
MODE_OFF = -1  # the controller switched off (``simulate(..., control=False)``): zero commands


@njit(cache=True)
def _triad(a1, a2):
    """Orthonormal triad (rows) from a primary and a secondary direction (3,)."""
    t1 = a1 / math.sqrt(a1[0] * a1[0] + a1[1] * a1[1] + a1[2] * a1[2])
    t2 = cross(t1, a2)
    t2 = t2 / math.sqrt(t2[0] * t2[0] + t2[1] * t2[1] + t2[2] * t2[2])
    t3 = cross(t1, t2)
    T = np.empty((3, 3))
    for j in range(3):
        T[0, j] = t1[j]
        T[1, j] = t2[j]
        T[2, j] = t3[j]
    return T


@njit(cache=True)
def _triads_dcm(body_triad, T_o):
    """The DCM ``T_bᵀ T_o`` (3, 3) that takes the orbit-frame triad ``T_o`` (rows) onto the body triad (rows)."""
    A = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            A[i, j] = body_triad[0, i] * T_o[0, j] + body_triad[1, i] * T_o[1, j] + body_triad[2, i] * T_o[2, j]
    return A


@njit(cache=True)
def _sun_following_dcm(sun_o, body_triad):
    y_o = np.array([0.0, 1.0, 0.0])
    c = cross(sun_o, y_o)
    if math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) < 1e-6:
        y_o = np.array([1.0, 0.0, 0.0])
    T_o = _triad(sun_o, y_o)  # rows: triad in ORC
    return _triads_dcm(body_triad, T_o)


@njit(cache=True)
def _yaw_steering_dcm(sun_o, body_triad):
    zen = np.array([0.0, 0.0, -1.0])
    a2 = cross(zen, sun_o)
    if math.sqrt(a2[0] * a2[0] + a2[1] * a2[1] + a2[2] * a2[2]) < 1e-9:  # sun at the zenith or nadir: yaw free
        a2 = np.array([0.0, 1.0, 0.0])
    T_o = _triad(zen, a2)
    return _triads_dcm(body_triad, T_o)


@njit(cache=True)
def _yaw_rate(sun_o, omega_o_rad_s):
    """Yaw rate ψ̇ and acceleration ψ̈ of the yaw-steering law (module notes), rad/s and rad/s²."""
    rho2 = sun_o[0] * sun_o[0] + sun_o[1] * sun_o[1]
    if rho2 < 1e-12:
        return 0.0, 0.0
    sx, sy, sz = sun_o[0], sun_o[1], sun_o[2]
    w = omega_o_rad_s
    return -w * sy * sz / rho2, w * w * sx * sy * (rho2 + 2.0 * sz * sz) / (rho2 * rho2)


def yaw_steering_dcm(sun_o: np.ndarray, sun_axis_b: np.ndarray, normal_axis_b: np.ndarray) -> np.ndarray:
    """Commanded ``A_bo`` of nadir pointing with yaw steering (module notes).

    Parameters
    ----------
    sun_o : ndarray (3,)
        Unit sun direction in ORC.
    sun_axis_b, normal_axis_b : ndarray (3,)
        Body axes (unit, perpendicular): the first goes to the zenith ``−z_o``, the second along ``ẑen × ŝ``.

    Returns
    -------
    ndarray (3, 3)
        ``A_bo`` with ``A_bo @ [0, 0, −1] = sun_axis_b`` and the sun in the plane of ``sun_axis_b`` and
        ``normal_axis_b × sun_axis_b``, on that axis's positive side.
    """
    f = np.asarray
    T_b = _triad(f(sun_axis_b, dtype=float), f(normal_axis_b, dtype=float))
    return _yaw_steering_dcm(f(sun_o, dtype=float), T_b)


def sun_following_dcm(sun_o: np.ndarray, sun_axis_b: np.ndarray, normal_axis_b: np.ndarray,
                      body_triad: np.ndarray | None = None) -> np.ndarray:
    """Commanded ``A_bo`` that puts ``sun_axis_b`` on the sun and ``normal_axis_b`` near the anti-normal.

    Parameters
    ----------
    sun_o : ndarray (3,)
        Unit sun direction in ORC.
    sun_axis_b, normal_axis_b : ndarray (3,)
        Body axes (unit, perpendicular).
    body_triad : ndarray (3, 3) or None
        The body triad of the two axes, if already computed (it is constant).

    Returns
    -------
    ndarray (3, 3)
        ``A_bo`` with ``A_bo @ sun_o = sun_axis_b`` and ``A_bo @ y_o`` as close to ``normal_axis_b`` as the
        first condition allows (TRIAD).
    """
    f = np.asarray
    T_b = _triad(f(sun_axis_b, dtype=float), f(normal_axis_b, dtype=float)) if body_triad is None else body_triad
    return _sun_following_dcm(f(sun_o, dtype=float), f(T_b, dtype=float))


@njit(cache=True)
def control_law(k, q_bo, omega_bi_b, h_w_b, eclipse, sun_o, omega_o_rad_s, mag_o_T, J, kp, kd, k_w, h_ref,
                dump_delay_steps, body_triad, state, n_w_out, dipole_out, q_c_out, profile=0):
    """Wheel torque and dipole commands of step ``k`` (module docstring), written to the ``*_out`` arrays.

    Parameters
    ----------
    k : int
        Step index.
    q_bo : ndarray (4,)
        Attitude used for control (estimate, or truth in the reference loop).
    omega_bi_b : ndarray (3,)
        Body rate used for control (rad/s).
    h_w_b : ndarray (3,)
        Measured wheel momentum as a body vector (N·m·s).
    eclipse : bool
        Modelled eclipse flag: nadir pointing in eclipse, sun following in sunlight.
    sun_o : ndarray (3,)
        Modelled unit sun direction in ORC (used in sunlight).
    omega_o_rad_s : float
        Orbit rate.
    mag_o_T : ndarray (3,)
        Modelled field in ORC (T), rotated to body with ``q_bo`` for the dumping law.
    J : ndarray (3, 3)
        Onboard inertia (kg·m²). ``kp``, ``kd``, ``k_w``: gains; ``h_ref`` (3,) the dumping target (N·m·s).
    dump_delay_steps : int
        Steps in nadir mode before dumping starts.
    body_triad : ndarray (3, 3)
        TRIAD of the sun axis and the normal axis in body (rows).
    state : ndarray (2,) of int64
        Mode history ``[mode, step of the last mode change]``, updated in place (``[-2, 0]`` before the first
        step).
    n_w_out, dipole_out : ndarray (3,)
        Commanded wheel motor torque ``N_w`` as a body vector (N·m) and dipole (A·m², before coil saturation).
    q_c_out : ndarray (4,)
        Commanded ``q_bo``.
    profile : int
        Attitude profile (:data:`ATTITUDE_PROFILES`): 0 the thesis's, 1 nadir pointing with yaw steering.

    Returns
    -------
    int
        The mode (``MODE_NADIR``, ``MODE_SUN`` or ``MODE_YAW_STEERING``).
    """
    mode = 2 if profile == 1 else (0 if eclipse else 1)
    if mode != state[0]:
        state[0] = mode
        state[1] = k
    A_bo = dcm_from_quat(q_bo)
    w_ref = np.zeros(3)
    dw_ref = np.zeros(3)  # reference angular acceleration (yaw steering's feedforward)
    if mode == 0:
        q_c = np.array([0.0, 0.0, 0.0, 1.0])
        for j in range(3):
            w_ref[j] = A_bo[j, 1] * (-omega_o_rad_s)  # A_bo @ [0, -ω_o, 0]
    elif mode == 2:
        q_c = quat_from_dcm(_yaw_steering_dcm(sun_o, body_triad))
        psi_dot, psi_ddot = _yaw_rate(sun_o, omega_o_rad_s)
        for j in range(3):
            w_ref[j] = A_bo[j, 1] * (-omega_o_rad_s) + A_bo[j, 2] * psi_dot  # A_bo @ ([0, -ω_o, 0] + ψ̇ ẑ_o)
            dw_ref[j] = A_bo[j, 2] * psi_ddot
    else:
        q_c = quat_from_dcm(_sun_following_dcm(sun_o, body_triad))
    # q_err = q ⊗ q_c⁻¹, short way round
    q_err = quat_product(q_bo, np.array([-q_c[0], -q_c[1], -q_c[2], q_c[3]]))
    sgn = 1.0 if q_err[3] >= 0.0 else -1.0
    e = sgn * q_err[:3]
    dw = omega_bi_b - w_ref
    H = np.empty(3)
    for i in range(3):
        H[i] = J[i, 0] * omega_bi_b[0] + J[i, 1] * omega_bi_b[1] + J[i, 2] * omega_bi_b[2] + h_w_b[i]
    gyro = cross(omega_bi_b, H)
    for i in range(3):
        n_w_out[i] = (kp * (J[i, 0] * e[0] + J[i, 1] * e[1] + J[i, 2] * e[2])
                      + kd * (J[i, 0] * dw[0] + J[i, 1] * dw[1] + J[i, 2] * dw[2]) - gyro[i]
                      - (J[i, 0] * dw_ref[0] + J[i, 1] * dw_ref[1] + J[i, 2] * dw_ref[2]))
        dipole_out[i] = 0.0
    if mode != 1 and k - state[1] >= dump_delay_steps:
        B_b = np.empty(3)
        for i in range(3):
            B_b[i] = A_bo[i, 0] * mag_o_T[0] + A_bo[i, 1] * mag_o_T[1] + A_bo[i, 2] * mag_o_T[2]
        b2 = B_b[0] * B_b[0] + B_b[1] * B_b[1] + B_b[2] * B_b[2]
        if b2 > 0.0:
            err = -k_w * (h_w_b - h_ref)
            m = cross(B_b, err)
            for i in range(3):
                dipole_out[i] = m[i] / b2
            if mode == 2:  # the wheels absorb the dumping torque m × B = e⊥ (feedforward)
                e_perp = cross(m, B_b)
                for i in range(3):
                    n_w_out[i] += e_perp[i] / b2
    for j in range(4):
        q_c_out[j] = q_c[j]
    return mode


@dataclass(slots=True)
class ControlOutput:
    """Controller output of one step."""

    wheel_torque_b: np.ndarray  # commanded wheel motor torque N_w as a body vector (N·m)
    dipole_b: np.ndarray  # commanded magnetorquer dipole (A·m²), before coil saturation
    q_c: np.ndarray  # commanded q_bo
    mode: int


class Controller:
    """Quaternion-feedback wheel controller with magnetorquer momentum dumping (:func:`control_law`).

    Parameters
    ----------
    config : ControllerConfig
    inertia : ndarray (3, 3)
        The onboard inertia model (kg·m²).
    dt_s : float
        Step (s); the controller keeps the step index of its last mode change.
    """

    def __init__(self, config: ControllerConfig, inertia: np.ndarray, dt_s: float) -> None:
        self.config = config
        self.J = np.ascontiguousarray(inertia, dtype=float)
        self.kp = 2.0 * config.omega_n_rad_s**2
        self.kd = 2.0 * config.zeta * config.omega_n_rad_s
        self.dt_s = dt_s
        self.sun_axis_b = np.asarray(config.sun_axis_b, dtype=float) / np.linalg.norm(config.sun_axis_b)
        self.normal_axis_b = np.asarray(config.normal_axis_b, dtype=float)
        self.body_triad = _triad(self.sun_axis_b, self.normal_axis_b)
        self.h_ref = np.asarray(config.h_ref_Nms, dtype=float)
        self.dump_delay_steps = int(math.ceil(config.dump_delay_s / dt_s - 1e-9))
        self.profile = ATTITUDE_PROFILES[config.attitude_profile]
        self.reset()

    def reset(self) -> None:
        """Forget the mode history (a new run)."""
        self.state_ = np.array([-2, 0], dtype=np.int64)

    @property
    def mode_(self) -> int | None:
        """Current mode (``None`` before the first command)."""
        return None if self.state_[0] == -2 else int(self.state_[0])

    @property
    def mode_since_k_(self) -> int:
        """Step index of the last mode change."""
        return int(self.state_[1])

    def command(self, k: int, q_bo: np.ndarray, omega_bi_b: np.ndarray, h_w_b: np.ndarray, eclipse: bool,
                sun_o: np.ndarray, omega_o_rad_s: float, mag_o_T: np.ndarray) -> ControlOutput:
        """Wheel torque and dipole commands for step ``k`` (arguments as :func:`control_law`)."""
        n_w, dipole, q_c = np.empty(3), np.empty(3), np.empty(4)
        f = np.asarray
        mode = control_law(k, f(q_bo, dtype=float), f(omega_bi_b, dtype=float), f(h_w_b, dtype=float),
                           bool(eclipse), f(sun_o, dtype=float), float(omega_o_rad_s), f(mag_o_T, dtype=float),
                           self.J, self.kp, self.kd, self.config.k_w, self.h_ref, self.dump_delay_steps,
                           self.body_triad, self.state_, n_w, dipole, q_c, self.profile)
        return ControlOutput(n_w, dipole, q_c, int(mode))
