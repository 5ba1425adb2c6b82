"""The thesis's physical anomalies (Ch. 5) as simulator hooks; the geometry lives in its own modules.

* ``reflection`` — sun-sensor reflection from the solar panels (:mod:`anomalies.reflection`, Eq 5.1–5.3):
  while the reflected sun reaches the sensor, it measures the irradiance-weighted centroid of the direct sun
  and the reflected spot (``mode = "centroid"``, default: Fresnel cover-glass reflectance, pinhole fine
  sensor, cosine-photodiode coarse sensor; :func:`anomalies.reflection.graded_reflection`), or reports the
  reflected ray (``mode = "reflected_ray"``, the thesis's worst case). Channels ``sun_fine`` and/or
  ``sun_coarse`` (target ``sun_fine`` (default), ``sun_coarse`` or ``sun_both``).
* ``moon_horizon`` — the moon on the IR earth sensor's horizon (:mod:`anomalies.moon_horizon`, §5.2 with the
  tangent-cone limb): the sensor reports the circle-fit centre of the limb it sees. Channel ``nadir``.
* ``panel_dipole`` — the solar panels' current loops (:mod:`anomalies.dipole`, Eq 5.13–5.16): their field is
  added (tesla, SI) to the Earth field at the magnetometer, and their dipole to the magnetorquers' on the
  plant (torque ``m × B``). Channels ``mag`` (the field at the magnetometer) and ``torque``.
  ``current_scale`` scales the loop current for stress studies (1 = the physical I_max of the scenario's panels).

All act on the noise-free truth (``truth_side``), before the sensor's own noise. Their labels are
effect-based (:mod:`anomalies.base`): a channel is active only where the anomaly's effect on it exceeds
``label_fraction`` of the channel's noise σ or of the modelled disturbance torque — not wherever the geometric
condition holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from anomalies.base import Anomaly
from anomalies.dipole import dipole_field_T, panel_dipoles_Am2
from anomalies.moon_horizon import earth_sensor_measurement, moon_near_limb
from anomalies.reflection import graded_reflection, reflection

__all__ = ["REFLECTION_RESPONSE", "MoonOnHorizon", "PanelDipole", "Reflection"]


#: Sensor response model of each sun sensor in the graded reflection (:func:`graded_reflection`).
REFLECTION_RESPONSE = {"sun_fine": "pinhole", "sun_coarse": "diodes"}


@dataclass
class Reflection(Anomaly):
    """Solar-panel reflection on a sun sensor (thesis §5.1), graded (centroid) or worst case (reflected ray).

    Parameters (besides target and schedule): ``mode`` ("centroid" | "reflected_ray"); the reflectance —
    ``specular_reflectance`` (a constant in [0, 1]) or, when None, Fresnel with ``refractive_index`` —
    times ``reflectance_scale`` (the size parameter of the dispersions); the sampling ``area_samples`` (per
    side of the coarse sensor's active area) and
    ``disc_samples`` (of the mirrored sun's disc at the fine sensor's pinhole). The panel layout is the
    scenario's ``[[spacecraft.panels]]``, the sensors' position and active area ``[sensors.*]``, the coarse
    sensor's diode head ``[sensors.coarse_sun_head]``.
    """

    name: ClassVar[str] = "reflection"
    geometric: ClassVar[bool] = True
    kind: ClassVar[str] = "physical"
    targets: ClassVar[tuple[str, ...]] = ("sun_fine", "sun_coarse", "sun_both")
    default_target: ClassVar[str] = "sun_fine"
    size_parameter: ClassVar[str | None] = "reflectance_scale"
    mode: str = "centroid"
    specular_reflectance: float | None = None
    refractive_index: float = 1.5
    reflectance_scale: float = 1.0
    area_samples: int = 8
    disc_samples: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()
        from anomalies.base import AnomalyError

        if self.mode not in ("centroid", "reflected_ray"):
            raise AnomalyError(f"{self.name}.mode: must be 'centroid' or 'reflected_ray', got {self.mode!r}")
        if self.specular_reflectance is not None:
            self._check_probability("specular_reflectance", self.specular_reflectance)
        self._check_finite("refractive_index", self.refractive_index)
        if not 1.0 <= self.refractive_index <= 4.0:
            raise AnomalyError(f"{self.name}.refractive_index: must be in [1, 4], got {self.refractive_index!r}")
        self._check_nonneg("reflectance_scale", self.reflectance_scale)
        for f, hi in (("area_samples", 64), ("disc_samples", 4096)):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= hi:
                raise AnomalyError(f"{self.name}.{f}: must be an integer in [1, {hi}], got {v!r}")

    def measure(self, name: str, sun_b: np.ndarray, sensors: Any, panels: Any, body: Any,
                diode_normals_b: np.ndarray | None = None) -> tuple[bool, np.ndarray]:
        """Is sensor ``name`` (``sun_fine`` or ``sun_coarse``) reached by a reflection at ``sun_b`` (3,), and what
        does it then measure (unit (3,), body frame)? One step of the model the hook applies; ``diode_normals_b``
        (K, 3) is the coarse head (default: the preset head, :func:`testbed.sensors.photodiode_head`)."""
        if self.mode == "reflected_ray":
            r = reflection(sun_b, sensors[name], panels, body)
            return bool(r.active[0]), r.reflected_dir_b[0]
        g = graded_reflection(sun_b, sensors[name], panels, body, response=REFLECTION_RESPONSE[name],
                              refractive_index=self.refractive_index,
                              specular_reflectance=self.specular_reflectance,
                              reflectance_scale=self.reflectance_scale, diode_normals_b=diode_normals_b,
                              area_samples=self.area_samples, disc_samples=self.disc_samples)
        return bool(g.active[0]), g.measured_b[0]

    def setup(self, context: Any) -> None:
        s = context.scenario
        self._state["sensors"] = {
            "sun_fine": s.sensors.fine_sun, "sun_coarse": s.sensors.coarse_sun,
        }
        self._state["names"] = ("sun_fine", "sun_coarse") if self.target == "sun_both" else (self.target,)
        self._state["panels"] = s.spacecraft.panels
        self._state["body"] = s.spacecraft.body_size_m
        from testbed.sensors import photodiode_head

        self._state["diodes"] = photodiode_head(s.sensors.coarse_sun.boresight_b, s.sensors.coarse_sun_head)[0]

    def truth_side(self, k: int, state: Any, truth_b: dict[str, np.ndarray]) -> None:
        if state.eclipse or not self.scheduled_[k]:
            return
        for name in self._state["names"]:
            on, m = self.measure(name, state.sun_b, self._state["sensors"], self._state["panels"],
                                 self._state["body"], self._state["diodes"])
            if on:
                truth_b[name] = m


@dataclass
class MoonOnHorizon(Anomaly):
    """The moon on the IR earth sensor's horizon (thesis §5.2)."""

    name: ClassVar[str] = "moon_horizon"
    geometric: ClassVar[bool] = True
    kind: ClassVar[str] = "physical"
    targets: ClassVar[tuple[str, ...]] = ("nadir",)
    default_target: ClassVar[str] = "nadir"
    n_limb: int = 360

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.n_limb, int) or self.n_limb < 16:
            from anomalies.base import AnomalyError

            raise AnomalyError(f"{self.name}.n_limb: must be an integer >= 16, got {self.n_limb!r}")

    def setup(self, context: Any) -> None:
        env = context.env
        # the nadir–moon angle does not depend on the attitude: prefilter the whole run in EIC
        moon_rel = env.moon_i_m - env.r_i_m
        dist = np.linalg.norm(moon_rel, axis=1)
        r = np.linalg.norm(env.r_i_m, axis=1)
        nadir_i = -env.r_i_m / r[:, None]
        from testbed.simulator import R_EARTH_M, R_MOON_M

        rho = np.arcsin(np.minimum(R_EARTH_M / r, 1.0))
        alpha = np.arcsin(R_MOON_M / dist)
        self._state["near"] = moon_near_limb(nadir_i, moon_rel / dist[:, None], rho, alpha, margin=1e-3)
        nadir = context.scenario.sensors.nadir
        self._state["boresight"] = np.asarray(nadir.boresight_b, dtype=float)
        self._state["fov"] = nadir.fov_half_deg

    def truth_side(self, k: int, state: Any, truth_b: dict[str, np.ndarray]) -> None:
        if not (self.scheduled_[k] and self._state["near"][k]):
            return
        res = earth_sensor_measurement(state.nadir_b, state.moon_b, state.moon_angular_radius_rad,
                                       state.earth_angular_radius_rad, self._state["boresight"],
                                       self._state["fov"], n_limb=self.n_limb)
        if bool(res.active) and bool(res.valid):
            truth_b["nadir"] = np.asarray(res.nadir_b, dtype=float).reshape(3)


@dataclass
class PanelDipole(Anomaly):
    """The solar panels' current loops as a magnetic dipole (thesis §5.3): field at the magnetometer and torque."""

    name: ClassVar[str] = "panel_dipole"
    geometric: ClassVar[bool] = True
    size_parameter: ClassVar[str | None] = "current_scale"
    kind: ClassVar[str] = "physical"
    targets: ClassVar[tuple[str, ...]] = ("mag",)
    default_target: ClassVar[str] = "mag"
    current_scale: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("current_scale", self.current_scale)

    def setup(self, context: Any) -> None:
        s = context.scenario
        self._state["panels"] = s.spacecraft.panels
        self._state["body"] = s.spacecraft.body_size_m
        self._state["r"] = np.array([np.asarray(s.sensors.magnetometer.position_m) - np.asarray(p.center_m)
                                     for p in s.spacecraft.panels])
        self._state["m"] = np.zeros(3)

    def _dipoles(self, k: int, state: Any) -> tuple[np.ndarray, bool]:
        """Per-panel dipoles (P, 3) of step ``k`` (A·m²), computed once per step, and whether any is non-zero."""
        if self._state.get("k") != k:
            if state.eclipse or not self.scheduled_[k]:
                m = np.zeros((len(self._state["panels"]), 3))
            else:
                m = self.current_scale * panel_dipoles_Am2(state.sun_b, self._state["panels"], self._state["body"],
                                                           sun_fraction=state.sunlit_fraction)[0]
            self._state["k"] = k
            self._state["m"] = m
            self._state["on"] = bool(np.any(m != 0.0))
        return self._state["m"], self._state["on"]

    def truth_side(self, k: int, state: Any, truth_b: dict[str, np.ndarray]) -> None:
        m, on = self._dipoles(k, state)
        if on:
            truth_b["mag"] = truth_b["mag"] + dipole_field_T(self._state["r"], m).sum(axis=0)

    def plant_side(self, k: int, state: Any, plant: Any) -> None:
        m, on = self._dipoles(k, state)
        if on:
            plant.extra_dipole_b_Am2 = plant.extra_dipole_b_Am2 + m.sum(axis=0)
