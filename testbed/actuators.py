"""Actuators: reaction wheels with torque and momentum limits, magnetorquers with dipole limits.

Wheel torques are the motor torques ``N_w`` on the wheels (``ḣ_w = N_w``; the body receives ``−N_w``,
thesis Eq 3.11). A wheel at its momentum limit accepts no torque that would push it further.
Magnetorquer dipoles are clipped per coil; the torque on the body is ``m × B`` (Eq 5.15 form).

Truth-only errors (``WheelsConfig``/``MagnetorquerConfig`` fields, none in the thesis preset): a wheel's applied
torque is ``sat(s_i N_w,i)`` with its scale factor ``s_i`` (the limits act on the torque the motor really gives),
about its true spin axis ``R(θ_i) a_i``; a coil's dipole is ``c_i clip(m_i)`` along its true axis ``R(θ_i) a_i``.
The onboard software (controller, estimators, telemetry's ``wheel_axes_b``) keeps the nominal axes.

The per-step formulas are numba kernels (:func:`saturate_wheel_torques`, :func:`coil_dipole`), used by both
simulator paths (:mod:`testbed.truth_loop`) and by the classes here.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from testbed.scenario import MagnetorquerConfig, WheelsConfig
from testbed.sensors import rotation_matrix
from testbed.vec3 import cross

__all__ = ["Magnetorquers", "ReactionWheels", "coil_dipole", "saturate_wheel_torques"]


def _true_axes(axes_b: np.ndarray, misalignment: tuple[tuple[float, float, float], ...] | None) -> np.ndarray:
    """Truth spin/coil axes (n, 3): each nominal unit axis turned by its misalignment rotation vector."""
    if misalignment is None:
        return axes_b.copy()
    return np.array([rotation_matrix(m) @ a for a, m in zip(axes_b, misalignment, strict=True)])


@njit(cache=True)
def saturate_wheel_torques(torque_cmd, h_w, scale, torque_max, h_max, dt_s, out):
    """Applied motor torques (n_w,) into ``out``: ``scale · cmd`` after the torque limit and the momentum limit
    over one step (a wheel at its momentum limit accepts no torque that pushes it further)."""
    for i in range(torque_cmd.shape[0]):
        x = scale[i] * torque_cmd[i]
        if math.isnan(x):  # a NaN command stays NaN (the simulator then stops on a non-finite state)
            out[i] = x
            continue
        tau = min(max(x, -torque_max), torque_max)
        hi = (h_max - h_w[i]) / dt_s
        lo = (-h_max - h_w[i]) / dt_s
        out[i] = min(max(tau, min(lo, 0.0)), max(hi, 0.0))


@njit(cache=True)
def coil_dipole(dipole_cmd_b, pinv, m_max, scale, axes_b, out):
    """Body dipole (A·m², (3,)) into ``out``: per-coil ``scale · clip(pinv @ cmd, ±m_max)`` along ``axes_b``.

    ``pinv`` (n_c, 3) maps a body dipole to the nominal per-coil dipoles; ``axes_b`` (n_c, 3) are the axes the
    coils really have (nominal axes and unit scales: the dipole the onboard software believes it commanded).
    """
    for j in range(3):
        out[j] = 0.0
    for i in range(pinv.shape[0]):
        c = pinv[i, 0] * dipole_cmd_b[0] + pinv[i, 1] * dipole_cmd_b[1] + pinv[i, 2] * dipole_cmd_b[2]
        if not math.isnan(c):  # a NaN command stays NaN
            c = scale[i] * min(max(c, -m_max), m_max)
        for j in range(3):
            out[j] += c * axes_b[i, j]


class ReactionWheels:
    """Reaction-wheel assembly: distribution and saturation of commanded motor torques.

    Parameters
    ----------
    config : WheelsConfig
    dt_s : float
        Step over which a torque is held (s), for the momentum limit.

    Attributes
    ----------
    axes_b : ndarray (n_w, 3)
        Nominal unit spin axes (what the onboard software uses).
    true_axes_b : ndarray (n_w, 3)
        Truth spin axes (nominal turned by ``axis_misalignment_rad``).
    torque_scale : ndarray (n_w,)
        Truth scale factors on the applied torque.
    """

    def __init__(self, config: WheelsConfig, dt_s: float) -> None:
        self.axes_b = np.asarray(config.axes_b, dtype=float)
        self.axes_b = self.axes_b / np.linalg.norm(self.axes_b, axis=1, keepdims=True)
        self.axes_pinv = np.linalg.pinv(self.axes_b.T)  # body torque -> per-wheel torques
        self.true_axes_b = _true_axes(self.axes_b, config.axis_misalignment_rad)
        n = self.axes_b.shape[0]
        self.torque_scale = np.ones(n) if config.torque_scale is None else np.asarray(config.torque_scale, float)
        self.torque_max = config.torque_max_Nm
        self.h_max = config.h_max_Nms
        self.dt_s = dt_s

    @property
    def n(self) -> int:
        """Number of wheels."""
        return self.axes_b.shape[0]

    def distribute(self, torque_b: np.ndarray) -> np.ndarray:
        """Per-wheel motor torques (n_w,) realising a body-frame wheel torque vector (least squares)."""
        return self.axes_pinv @ torque_b

    def to_body(self, per_wheel: np.ndarray) -> np.ndarray:
        """Body-frame vector (3,) of per-wheel quantities (torques or momenta) along the nominal spin axes."""
        return per_wheel @ self.axes_b

    def saturate(self, torque_cmd: np.ndarray, h_w: np.ndarray) -> np.ndarray:
        """Applied motor torques (n_w,) after the scale factor, the torque limit and the momentum limit."""
        out = np.empty(self.n)
        saturate_wheel_torques(np.asarray(torque_cmd, dtype=float), np.asarray(h_w, dtype=float),
                               self.torque_scale, self.torque_max, self.h_max, self.dt_s, out)
        return out


class Magnetorquers:
    """Magnetorquer coils along ``axes_b`` with a per-coil dipole limit.

    Parameters
    ----------
    config : MagnetorquerConfig
    """

    def __init__(self, config: MagnetorquerConfig) -> None:
        axes = np.asarray(config.axes_b, dtype=float)
        self.axes_b = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        self.axes_pinv = np.ascontiguousarray(np.linalg.pinv(self.axes_b.T))
        self.true_axes_b = _true_axes(self.axes_b, config.axis_misalignment_rad)
        n = self.axes_b.shape[0]
        self.unit_scale = np.ones(n)
        self.dipole_scale = self.unit_scale if config.dipole_scale is None else np.asarray(config.dipole_scale, float)
        self.m_max = config.m_max_Am2

    def saturate(self, dipole_cmd_b: np.ndarray) -> np.ndarray:
        """Body dipole (A·m², (3,)) the coils produce for a commanded body dipole, each coil clipped — as the
        onboard software believes it (nominal axes and scales)."""
        out = np.empty(3)
        coil_dipole(np.asarray(dipole_cmd_b, dtype=float), self.axes_pinv, self.m_max, self.unit_scale,
                    self.axes_b, out)
        return out

    def produce(self, dipole_cmd_b: np.ndarray) -> np.ndarray:
        """Body dipole (A·m², (3,)) the coils really produce (true axes and scale factors)."""
        out = np.empty(3)
        coil_dipole(np.asarray(dipole_cmd_b, dtype=float), self.axes_pinv, self.m_max, self.dipole_scale,
                    self.true_axes_b, out)
        return out

    @staticmethod
    def torque(dipole_b: np.ndarray, field_b_T: np.ndarray) -> np.ndarray:
        """Torque ``m × B`` (N·m) of a body dipole (A·m²) in a body field (T)."""
        return cross(dipole_b, field_b_T)
