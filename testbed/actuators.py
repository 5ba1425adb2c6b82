"""Actuators: reaction wheels with torque and momentum limits, magnetorquers with dipole limits.

Wheel torques are the motor torques ``N_w`` on the wheels (``ḣ_w = N_w``; the body receives ``−N_w``,
thesis Eq 3.11). A wheel at its momentum limit accepts no torque that would push it further.
Magnetorquer dipoles are clipped per coil; the torque on the body is ``m × B`` (Eq 5.15 form).
"""

from __future__ import annotations

import numpy as np

from testbed.scenario import MagnetorquerConfig, WheelsConfig
from testbed.vec3 import cross

__all__ = ["Magnetorquers", "ReactionWheels"]


class ReactionWheels:
    """Reaction-wheel assembly: saturation of commanded motor torques.

    Parameters
    ----------
    config : WheelsConfig
    dt_s : float
        Step over which a torque is held (s), for the momentum limit.
    """

    def __init__(self, config: WheelsConfig, dt_s: float) -> None:
        self.axes_b = np.asarray(config.axes_b, dtype=float)
        self.axes_b = self.axes_b / np.linalg.norm(self.axes_b, axis=1, keepdims=True)
        self.axes_pinv = np.linalg.pinv(self.axes_b.T)  # body torque -> per-wheel torques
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
        """Body-frame vector (3,) of per-wheel quantities (torques or momenta) along the spin axes."""
        return per_wheel @ self.axes_b

    def saturate(self, torque_cmd: np.ndarray, h_w: np.ndarray) -> np.ndarray:
        """Applied motor torques (n_w,) after the torque limit and the momentum limit over one step."""
        tm = self.torque_max
        tau = np.minimum(np.maximum(torque_cmd, -tm), tm)  # np.clip costs ~5 µs a call on 3 elements
        hi = (self.h_max - h_w) / self.dt_s
        lo = (-self.h_max - h_w) / self.dt_s
        return np.minimum(np.maximum(tau, np.minimum(lo, 0.0)), np.maximum(hi, 0.0))


class Magnetorquers:
    """Magnetorquer coils along ``axes_b`` with a per-coil dipole limit.

    Parameters
    ----------
    config : MagnetorquerConfig
    """

    def __init__(self, config: MagnetorquerConfig) -> None:
        axes = np.asarray(config.axes_b, dtype=float)
        self.axes_b = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        self.axes_pinv = np.linalg.pinv(self.axes_b.T)
        self.m_max = config.m_max_Am2

    def saturate(self, dipole_cmd_b: np.ndarray) -> np.ndarray:
        """Body dipole (A·m², (3,)) the coils produce for a commanded body dipole, each coil clipped."""
        per_coil = np.minimum(np.maximum(self.axes_pinv @ dipole_cmd_b, -self.m_max), self.m_max)
        return per_coil @ self.axes_b

    @staticmethod
    def torque(dipole_b: np.ndarray, field_b_T: np.ndarray) -> np.ndarray:
        """Torque ``m × B`` (N·m) of a body dipole (A·m²) in a body field (T)."""
        return cross(dipole_b, field_b_T)
