"""Strong Earth albedo on the coarse sun sensor: a bright cloud or ice scene under a low orbit (anomaly ``albedo``).

The nominal albedo (``environment.albedo``, mean 0.30, :mod:`testbed.environment.albedo`) is a scenario effect;
this anomaly raises the Earth's albedo seen by the coarse sun sensor's photodiodes to ``albedo`` (default 0.6:
deep convective cloud, sea ice and snow reach 0.6–0.8, against the 0.30 global mean; CERES, Stephens et al.
2015) over its schedule. It adds the extra diode currents through the same head model as the sensor
(:func:`testbed.sensors.albedo_offset`, linear in the albedo): with the scenario's albedo ``a₀`` on, the hook
adds the part ``albedo − a₀`` so the sensor sees ``albedo`` in total; with it off, the whole of ``albedo``.

Label (effect-based, recorded by the hook wrapper of :mod:`anomalies.base`): the sensor sees the sun (sunlit,
inside its field of view) and the anomaly turns its
sensed direction by more than the sensor's 1σ noise (``sensors.coarse_sun.sigma``, rad).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from anomalies.base import Anomaly, AnomalyError
from testbed.environment.albedo import R_EARTH_M
from testbed.sensors import DirectionSensor, albedo_offset, mount_face_normal, photodiode_head

__all__ = ["BrightAlbedo"]


@dataclass
class BrightAlbedo(Anomaly):
    """A bright Earth (high albedo) on the coarse sun sensor's photodiodes."""

    name: ClassVar[str] = "albedo"
    geometric: ClassVar[bool] = True
    kind: ClassVar[str] = "physical"
    size_parameter: ClassVar[str | None] = "albedo"
    targets: ClassVar[tuple[str, ...]] = ("sun_coarse",)
    default_target: ClassVar[str] = "sun_coarse"
    albedo: float = 0.6

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_finite("albedo", self.albedo)
        if not 0.0 < self.albedo <= 1.0:
            raise AnomalyError(f"{self.name}.albedo: must be in (0, 1], got {self.albedo!r}")

    def setup(self, context: Any) -> None:
        s = context.scenario
        cs, head, alb = s.sensors.coarse_sun, s.sensors.coarse_sun_head, s.environment.albedo
        normals, solve = photodiode_head(cs.boresight_b, head)
        face = mount_face_normal(cs.position_m, s.spacecraft.body_size_m)
        self._state.update(
            normals=normals, solve=solve, face=face, sensor=DirectionSensor("sun_coarse", cs, face),
            extra=max(0.0, self.albedo - (alb.albedo if alb.enabled else 0.0)), n_rings=int(alb.n_rings),
            n_azimuth=int(alb.n_azimuth), r=np.linalg.norm(np.asarray(context.env.r_i_m), axis=1),
            currents=np.empty(len(normals)), dv=np.empty(3))

    def truth_side(self, k: int, state: Any, truth_b: dict[str, np.ndarray]) -> None:
        st = self._state
        if state.eclipse or not self.scheduled_[k] or st["extra"] <= 0.0:
            return
        if not st["sensor"].in_fov(state.sun_b):
            return
        albedo_offset(np.asarray(state.nadir_b, dtype=float), np.asarray(state.sun_b, dtype=float), float(st["r"][k]),
                      st["normals"], st["solve"], st["face"], True, st["extra"], R_EARTH_M, st["n_rings"],
                      st["n_azimuth"], st["currents"], st["dv"])
        v = np.asarray(truth_b["sun_coarse"], dtype=float)
        w = v + st["dv"]
        truth_b["sun_coarse"] = w  # the label: effect-based, by the hook wrapper (anomalies.base)
