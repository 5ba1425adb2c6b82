"""Reaction-wheel anomalies (thesis Ch. 5.4 and the author's wheel variants), on the plant side.

The commands continue unchanged — the onboard dynamics model keeps using the commanded torque — while
the wheel does something else:

* ``wheel_failure``: the wheel stops responding: applied motor torque 0 (``mode = "zero"``) or held at
  ``stuck_torque_Nm`` (``mode = "stuck"``). The thesis author failed the y wheel.
* ``wheel_ramp``: a spurious constant motor torque ``torque_Nm`` on top of the command: the wheel momentum
  increases (``> 0``) or decreases (``< 0``) against the controller.
* ``wheel_oscillation``: a spurious sinusoidal torque of ``amplitude_Nm`` and ``period_s``.

Targets are ``wheel_x``, ``wheel_y``, ``wheel_z`` (wheel index 0, 1, 2 of the scenario's assembly). The label
is the wheel's channel (:mod:`anomalies.base`), active where the applied motor torque differs from what the
wheel was given by more than ``label_fraction`` of the modelled disturbance torque τ_ref (a failed wheel that is
commanded ~0 changes nothing and is not labelled there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from anomalies.base import Anomaly, AnomalyError

__all__ = ["WheelFailure", "WheelOscillation", "WheelRamp"]

WHEELS = ("wheel_x", "wheel_y", "wheel_z")


@dataclass
class _WheelAnomaly(Anomaly):
    kind: ClassVar[str] = "physical"
    targets: ClassVar[tuple[str, ...]] = WHEELS
    default_target: ClassVar[str] = "wheel_y"

    @property
    def index(self) -> int:
        """Wheel index in the assembly."""
        return WHEELS.index(self.target)

    def setup(self, context: Any) -> None:
        if self.index >= len(context.wheel_axes_b):
            raise AnomalyError(f"{self.name}.target: the scenario has only {len(context.wheel_axes_b)} wheels")


@dataclass
class WheelFailure(_WheelAnomaly):
    """The wheel no longer follows its command (applied torque 0, or stuck at a value)."""

    name: ClassVar[str] = "wheel_failure"
    mode: Literal["zero", "stuck"] = "zero"
    stuck_torque_Nm: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.mode not in ("zero", "stuck"):
            raise AnomalyError(f"{self.name}.mode: must be 'zero' or 'stuck', got {self.mode!r}")
        self._check_finite("stuck_torque_Nm", self.stuck_torque_Nm)

    def plant_side(self, k: int, state: Any, plant: Any) -> None:
        if not self.scheduled_[k]:
            return
        plant.wheel_torque_Nm[self.index] = 0.0 if self.mode == "zero" else self.stuck_torque_Nm


@dataclass
class WheelRamp(_WheelAnomaly):
    """A spurious constant torque: momentum increasing (> 0) or decreasing (< 0)."""

    name: ClassVar[str] = "wheel_ramp"
    torque_Nm: float = 2e-4

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_finite("torque_Nm", self.torque_Nm)
        if self.torque_Nm == 0.0:
            raise AnomalyError(f"{self.name}.torque_Nm: must be non-zero")

    def plant_side(self, k: int, state: Any, plant: Any) -> None:
        if not self.scheduled_[k]:
            return
        plant.wheel_torque_Nm[self.index] += self.torque_Nm


@dataclass
class WheelOscillation(_WheelAnomaly):
    """A spurious sinusoidal torque ``amplitude_Nm · sin(2π (t − onset)/period_s)``."""

    name: ClassVar[str] = "wheel_oscillation"
    amplitude_Nm: float = 5e-4
    period_s: float = 120.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("amplitude_Nm", self.amplitude_Nm)
        self._check_positive("period_s", self.period_s)

    def plant_side(self, k: int, state: Any, plant: Any) -> None:
        if not self.scheduled_[k]:
            return
        t = k * self.dt_s_ - self.onset_s
        plant.wheel_torque_Nm[self.index] += self.amplitude_Nm * math.sin(2.0 * math.pi * t / self.period_s)


