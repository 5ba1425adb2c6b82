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

Momentum dumping (Eq 4.18–4.19 with the sign fixed): in nadir mode, ``dump_delay_s`` after entering it,
``e = −K_w (h_w − h_ref)`` and ``m = (B × e)/|B|²`` so that ``m × B = e⊥``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from testbed.kernels import dcm_from_quat, quat_from_dcm, quat_product
from testbed.scenario import ControllerConfig
from testbed.vec3 import cross, dot, norm

__all__ = ["MODE_NADIR", "MODE_SUN", "ControlOutput", "Controller", "sun_following_dcm"]

MODE_NADIR = 0
MODE_SUN = 1


def _triad(a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Orthonormal triad (rows) from a primary and a secondary direction (3,)."""
    t1 = a1 / norm(a1)
    t2 = cross(t1, a2)
    n2 = norm(t2)
    t2 = t2 / n2
    t3 = cross(t1, t2)
    return np.array([t1, t2, t3])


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
    y_o = np.array([0.0, 1.0, 0.0])
    if norm(cross(sun_o, y_o)) < 1e-6:
        y_o = np.array([1.0, 0.0, 0.0])
    T_o = _triad(sun_o, y_o)  # rows: triad in ORC
    T_b = _triad(sun_axis_b, normal_axis_b) if body_triad is None else body_triad  # rows: same triad in body
    return T_b.T @ T_o


@dataclass(slots=True)
class ControlOutput:
    """Controller output of one step."""

    wheel_torque_b: np.ndarray  # commanded wheel motor torque N_w as a body vector (N·m)
    dipole_b: np.ndarray  # commanded magnetorquer dipole (A·m²), before coil saturation
    q_c: np.ndarray  # commanded q_bo
    mode: int


class Controller:
    """Quaternion-feedback wheel controller with magnetorquer momentum dumping.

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
        self.J = np.asarray(inertia, dtype=float)
        self.kp = 2.0 * config.omega_n_rad_s**2
        self.kd = 2.0 * config.zeta * config.omega_n_rad_s
        self.dt_s = dt_s
        self.sun_axis_b = np.asarray(config.sun_axis_b, dtype=float) / np.linalg.norm(config.sun_axis_b)
        self.normal_axis_b = np.asarray(config.normal_axis_b, dtype=float)
        self.body_triad = _triad(self.sun_axis_b, self.normal_axis_b)
        self.h_ref = np.asarray(config.h_ref_Nms, dtype=float)
        self.dump_delay_steps = int(math.ceil(config.dump_delay_s / dt_s - 1e-9))
        self.reset()

    def reset(self) -> None:
        """Forget the mode history (a new run)."""
        self.mode_: int | None = None
        self.mode_since_k_: int = 0
        self.q_c_sun_: np.ndarray | None = None

    def command(self, k: int, q_bo: np.ndarray, omega_bi_b: np.ndarray, h_w_b: np.ndarray, eclipse: bool,
                sun_o: np.ndarray, omega_o_rad_s: float, mag_o_T: np.ndarray) -> ControlOutput:
        """Wheel torque and dipole commands for step ``k``.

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
        """
        mode = MODE_NADIR if eclipse else MODE_SUN
        if mode != self.mode_:
            self.mode_ = mode
            self.mode_since_k_ = k
        A_bo = dcm_from_quat(q_bo)
        if mode == MODE_NADIR:
            q_c = np.array([0.0, 0.0, 0.0, 1.0])
            w_ref = A_bo[:, 1] * (-omega_o_rad_s)  # A_bo @ [0, -ω_o, 0]
        else:
            q_c = quat_from_dcm(sun_following_dcm(sun_o, self.sun_axis_b, self.normal_axis_b, self.body_triad))
            w_ref = np.zeros(3)
        # q_err = q ⊗ q_c⁻¹, short way round
        q_err = quat_product(q_bo, np.array([-q_c[0], -q_c[1], -q_c[2], q_c[3]]))
        e = q_err[:3] if q_err[3] >= 0.0 else -q_err[:3]
        J = self.J
        Jw = J @ omega_bi_b
        n_w = self.kp * (J @ e) + self.kd * (J @ (omega_bi_b - w_ref)) - cross(omega_bi_b, Jw + h_w_b)
        dipole = np.zeros(3)
        if mode == MODE_NADIR and k - self.mode_since_k_ >= self.dump_delay_steps:
            B_b = A_bo @ mag_o_T
            b2 = dot(B_b, B_b)
            if b2 > 0.0:
                err = -self.config.k_w * (h_w_b - self.h_ref)
                dipole = cross(B_b, err) / b2
        return ControlOutput(n_w, dipole, q_c, mode)
