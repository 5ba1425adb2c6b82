"""Scenario configuration: frozen dataclasses, TOML in and out, a stable content hash.

A :class:`Scenario` says everything the truth side needs: orbit (TLE), time grid, environment model
choices, spacecraft geometry and mass properties, sensors, actuators, controller gains, which
disturbances act, the initial state, the random seed and an opaque list of anomalies (validated by
the ``anomalies`` package, carried here uninterpreted).

Units are SI and radians inside; fields that hold degrees end in ``_deg`` (or ``_deg_s``). Vectors in
the body frame (SBC) end in ``_b`` where the frame is not obvious from the section.

Bad input raises :class:`ScenarioError` naming the field (``sensors.fine_sun.sigma``), both for
unknown keys in a TOML file and for out-of-range values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

Vec3 = tuple[float, float, float]

__all__ = [
    "ActuatorsConfig",
    "AlbedoConfig",
    "AnomalySpec",
    "ControllerConfig",
    "DirectionSensorConfig",
    "DispersionsConfig",
    "DisturbancesConfig",
    "EnvironmentConfig",
    "GyroConfig",
    "InitialConfig",
    "MagnetorquerConfig",
    "OrbitConfig",
    "PanelConfig",
    "PhotodiodeHeadConfig",
    "Scenario",
    "ScenarioError",
    "SensorDispersion",
    "SensorsConfig",
    "SensorsDispersion",
    "SpacecraftConfig",
    "StarTrackerConfig",
    "TimeConfig",
    "WheelsConfig",
    "anomaly_validators",
    "check_inertia",
    "dump",
    "dumps",
    "from_dict",
    "load",
    "loads",
    "register_anomaly_validator",
    "thesis",
]


class ScenarioError(ValueError):
    """A scenario field is unknown, malformed or out of range; the message names the field."""


# --------------------------------------------------------------------------------------------- checks
def _finite(name: str, value: Any) -> None:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{name}: must be finite, got {value!r}")


def _positive(name: str, value: float, strict: bool = True) -> None:
    _finite(name, value)
    if (value <= 0.0) if strict else (value < 0.0):
        raise ScenarioError(f"{name}: must be {'> 0' if strict else '>= 0'}, got {value!r}")


def _bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ScenarioError(f"{name}: must be true or false, got {value!r}")


def _unit_direction(name: str, value: Vec3) -> None:
    _finite(name, value)
    if len(value) != 3:
        raise ScenarioError(f"{name}: must have 3 components, got {len(value)}")
    if math.sqrt(sum(c * c for c in value)) < 1e-9:
        raise ScenarioError(f"{name}: direction must be non-zero, got {value!r}")


def _vec3(name: str, value: Vec3) -> None:
    _finite(name, value)
    if len(value) != 3:
        raise ScenarioError(f"{name}: must have 3 components, got {len(value)}")


# Tolerances of the physical-inertia check, relative to the largest entry / principal moment: round-off of an
# inertia written with ~10 significant digits or built by products (a symmetric matrix typed from a CAD report
# agrees to far better than 1e-9), and the exact equality of a flat plate (J_z = J_x + J_y) passes.
INERTIA_SYMMETRY_RTOL = 1e-9
INERTIA_TRIANGLE_RTOL = 1e-9


def check_inertia(value: Any, name: str = "spacecraft.inertia_kg_m2") -> np.ndarray:
    """A physical inertia matrix (kg·m², shape (3, 3)), or :class:`ScenarioError` naming ``name``.

    Physical means: finite, symmetric (to :data:`INERTIA_SYMMETRY_RTOL` of the largest entry), positive
    definite, and with principal moments that satisfy the triangle inequality ``J_i ≤ J_j + J_k`` (to
    :data:`INERTIA_TRIANGLE_RTOL` of the largest moment): ``J_x = ∫(y² + z²) dm`` and its two siblings
    imply it for any mass distribution, with equality for a flat plate. The one check of the project
    (the scenario and every estimator's onboard inertia use it).

    Returns
    -------
    ndarray (3, 3)
        The matrix as floats (as given, not symmetrised).
    """
    try:
        J = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(f"{name}: must be a 3x3 matrix of numbers, got {value!r}") from None
    if J.shape != (3, 3):
        raise ScenarioError(f"{name}: must be 3x3, got shape {J.shape}")
    if not np.all(np.isfinite(J)):
        raise ScenarioError(f"{name}: must be finite, got {value!r}")
    scale = float(np.abs(J).max())
    if not np.all(np.abs(J - J.T) <= INERTIA_SYMMETRY_RTOL * scale):
        raise ScenarioError(f"{name}: must be symmetric (to {INERTIA_SYMMETRY_RTOL:g} of its largest entry)")
    moments = np.linalg.eigvalsh(0.5 * (J + J.T))
    if not moments[0] > 0.0:
        raise ScenarioError(f"{name}: must be positive definite (principal moments {moments.tolist()})")
    if moments[2] > (moments[0] + moments[1]) + INERTIA_TRIANGLE_RTOL * moments[2]:
        raise ScenarioError(f"{name}: principal moments {moments.tolist()} violate the triangle inequality "
                            "(each must be <= the sum of the other two): not a physical mass distribution")
    return J


# --------------------------------------------------------------------------------------------- sections
_TLE_SCENARIO_ERROR: list[type] = []


def _tle_scenario_error(tle_error: type) -> type:
    # a TLE refused at scenario load is both a ScenarioError and the orbit module's TLEError (built on first use:
    # testbed.environment imports this module, so the class cannot be defined here at import time)
    if not _TLE_SCENARIO_ERROR:
        _TLE_SCENARIO_ERROR.append(type("TLEScenarioError", (ScenarioError, tle_error),
                                        {"__doc__": "A malformed TLE in a scenario (names the line and field).",
                                         "__module__": __name__}))
    return _TLE_SCENARIO_ERROR[0]


@dataclass(frozen=True)
class OrbitConfig:
    """Orbit as a two-line element set (SGP4, WGS-72). The onboard TLE defaults to the truth TLE."""

    tle_line1: str
    tle_line2: str
    onboard_tle_line1: str | None = None
    onboard_tle_line2: str | None = None

    def __post_init__(self) -> None:
        if (self.onboard_tle_line1 is None) != (self.onboard_tle_line2 is None):
            raise ScenarioError("orbit.onboard_tle_line1/onboard_tle_line2: give both or neither")
        # the TLE checks at load (format, checksum, field ranges; the message names the line and the field);
        # an orbit that decays is only found when propagated (testbed.environment.orbit.OrbitError)
        from testbed.environment.orbit import TLEError, parse_tle

        pairs = [("orbit.tle", self.tle_line1, self.tle_line2)]
        if self.onboard_tle_line1 is not None:
            pairs.append(("orbit.onboard_tle", self.onboard_tle_line1, self.onboard_tle_line2))
        for name, l1, l2 in pairs:
            try:
                parse_tle(l1, l2, name=name)
            except TLEError as exc:
                raise _tle_scenario_error(TLEError)(str(exc)) from exc


@dataclass(frozen=True)
class TimeConfig:
    """Time grid: step ``dt_s``, RK4 ``substeps`` per step, length in orbits or seconds.

    ``start_jd`` (UTC Julian date) defaults to the TLE epoch. At most one of ``n_orbits`` and
    ``duration_s`` sets the length (neither: one orbit); one orbit is the TLE's mean-motion period
    rounded to whole steps (5,671 steps for the thesis preset).
    """

    dt_s: float = 1.0
    substeps: int = 10
    n_orbits: float | None = None
    duration_s: float | None = None
    start_jd: float | None = None

    def __post_init__(self) -> None:
        _positive("time.dt_s", self.dt_s)
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ScenarioError(f"time.substeps: must be an integer >= 1, got {self.substeps!r}")
        if self.n_orbits is not None and self.duration_s is not None:
            raise ScenarioError("time.n_orbits/time.duration_s: give at most one of them")
        if self.n_orbits is not None:
            _positive("time.n_orbits", self.n_orbits)
        if self.duration_s is not None:
            _positive("time.duration_s", self.duration_s)
        if self.start_jd is not None:
            _finite("time.start_jd", self.start_jd)


@dataclass(frozen=True)
class AlbedoConfig:
    """Earth albedo on the coarse sun sensor (:mod:`testbed.environment.albedo`; off in the thesis preset).

    ``albedo`` is the uniform Lambertian albedo of the Earth (mean 0.30, CERES/ERBE; the dispersed preset draws it
    over 0.25–0.40); ``n_rings`` × ``n_azimuth`` is the integration grid over the visible cap (docs/sun_sensors.md
    "Earth albedo" gives its accuracy).
    """

    enabled: bool = False
    albedo: float = 0.30
    n_rings: int = 24
    n_azimuth: int = 36

    def __post_init__(self) -> None:
        _bool("environment.albedo.enabled", self.enabled)
        _finite("environment.albedo.albedo", self.albedo)
        if not 0.0 <= self.albedo <= 1.0:
            raise ScenarioError(f"environment.albedo.albedo: must be in [0, 1], got {self.albedo!r}")
        for name in ("n_rings", "n_azimuth"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 10000:
                raise ScenarioError(f"environment.albedo.{name}: must be an integer in 1..10000, got {v!r}")


@dataclass(frozen=True)
class EnvironmentConfig:
    """Environment model choices (truth versus onboard; DESIGN.md "Truth and onboard models").

    ``igrf_truth_max_degree`` ``None`` means the full IGRF degree (13). ``external_field_nT`` is the
    amplitude of a seeded, slowly varying external field added to the truth only. ``field_model`` chooses
    the geomagnetic model for the run's date: ``"igrf"`` (default) raises outside the IGRF model's validity
    (1900–2030 for IGRF-14); ``"igrf-extrapolated"`` extrapolates the last model's secular variation
    linearly past its end, with a warning naming the years (``docs/environment.md``).
    """

    igrf_truth_max_degree: int | None = None
    igrf_onboard_max_degree: int = 10
    external_field_nT: float = 0.0
    eclipse_model: Literal["cylindrical", "conical"] = "cylindrical"
    halve_density_in_eclipse: bool = True
    field_model: Literal["igrf", "igrf-extrapolated"] = "igrf"
    density_scale: float = 1.0
    albedo: AlbedoConfig = field(default_factory=AlbedoConfig)

    def __post_init__(self) -> None:
        _positive("environment.density_scale", self.density_scale)
        for name in ("igrf_truth_max_degree", "igrf_onboard_max_degree"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or not 1 <= v <= 13):
                raise ScenarioError(f"environment.{name}: must be an integer in 1..13, got {v!r}")
        _positive("environment.external_field_nT", self.external_field_nT, strict=False)
        if self.eclipse_model not in ("cylindrical", "conical"):
            raise ScenarioError(
                f"environment.eclipse_model: must be 'cylindrical' or 'conical', got {self.eclipse_model!r}"
            )
        if self.field_model not in ("igrf", "igrf-extrapolated"):
            raise ScenarioError(
                f"environment.field_model: must be 'igrf' or 'igrf-extrapolated', got {self.field_model!r}"
            )


@dataclass(frozen=True)
class PanelConfig:
    """A flat deployed solar panel: a rectangle in the body frame.

    ``center_m`` is its centre, ``normal_b`` the outward normal of its active (cell) face, ``u_axis_b`` the
    in-plane direction of its first side ``size_m[0]``; the second side is along ``normal × u``.
    ``current_max_A`` is the loop current at full normal illumination (thesis Eq 5.14, I_max).
    """

    name: str
    center_m: Vec3
    normal_b: Vec3
    u_axis_b: Vec3
    size_m: tuple[float, float] = (0.3, 0.3)
    current_max_A: float = 0.45

    def __post_init__(self) -> None:
        p = f"spacecraft.panels[{self.name}]"
        _vec3(f"{p}.center_m", self.center_m)
        _unit_direction(f"{p}.normal_b", self.normal_b)
        _unit_direction(f"{p}.u_axis_b", self.u_axis_b)
        n = np.asarray(self.normal_b) / np.linalg.norm(self.normal_b)
        u = np.asarray(self.u_axis_b) / np.linalg.norm(self.u_axis_b)
        if abs(float(n @ u)) > 1e-6:
            raise ScenarioError(f"{p}.u_axis_b: must be perpendicular to normal_b")
        if len(self.size_m) != 2:
            raise ScenarioError(f"{p}.size_m: must have 2 components")
        for s in self.size_m:
            _positive(f"{p}.size_m", s)
        _positive(f"{p}.current_max_A", self.current_max_A, strict=False)


def _thesis_panels() -> tuple[PanelConfig, ...]:
    return (
        PanelConfig("panel_px", (0.30, 0.0, -0.2), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),
        PanelConfig("panel_mx", (-0.30, 0.0, -0.2), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),
    )


@dataclass(frozen=True)
class SpacecraftConfig:
    """Mass properties and geometry: a box body centred on the centre of mass plus flat panels."""

    mass_kg: float = 20.0
    inertia_kg_m2: tuple[Vec3, Vec3, Vec3] = ((0.4, 0.0, 0.0), (0.0, 0.45, 0.0), (0.0, 0.0, 0.3))
    body_size_m: Vec3 = (0.3, 0.3, 0.4)
    panels: tuple[PanelConfig, ...] = field(default_factory=_thesis_panels)
    onboard_inertia_kg_m2: tuple[Vec3, Vec3, Vec3] | None = None

    def __post_init__(self) -> None:
        _positive("spacecraft.mass_kg", self.mass_kg)
        check_inertia(self.inertia_kg_m2, "spacecraft.inertia_kg_m2")
        if self.onboard_inertia_kg_m2 is not None:
            check_inertia(self.onboard_inertia_kg_m2, "spacecraft.onboard_inertia_kg_m2")
        _vec3("spacecraft.body_size_m", self.body_size_m)
        for s in self.body_size_m:
            _positive("spacecraft.body_size_m", s)
        names = [p.name for p in self.panels]
        if len(set(names)) != len(names):
            raise ScenarioError(f"spacecraft.panels: names must be unique, got {names}")

    @property
    def inertia(self) -> np.ndarray:
        """Inertia matrix J (kg·m²) about the centre of mass in SBC, shape (3, 3)."""
        return np.asarray(self.inertia_kg_m2, dtype=float)

    @property
    def onboard_inertia(self) -> np.ndarray:
        """The inertia the onboard software knows (kg·m², (3, 3)): ``onboard_inertia_kg_m2``, or the truth's
        when that is not set (a run's dispersion can make them differ, :mod:`testbed.dispersions`)."""
        J = self.inertia_kg_m2 if self.onboard_inertia_kg_m2 is None else self.onboard_inertia_kg_m2
        return np.asarray(J, dtype=float)


@dataclass(frozen=True)
class DirectionSensorConfig:
    """A unit-vector sensor: measured = normalise(true + N(0, σ² I₃)).

    ``boresight_b`` and ``fov_half_deg`` define its field of view (``fov_half_deg = 180`` means
    unlimited); ``active_size_m`` is the size of its active area (sun sensors: for the reflection model),
    perpendicular to the boresight.

    Realism (fixed per run; all off by default, so the thesis preset is unchanged; the model is in
    :mod:`testbed.sensors`): ``misalignment_rad`` a body-frame rotation vector ``θ`` — the sensor measures
    ``R(θ) v_true`` (``R`` the active rotation, Rodrigues); ``bias`` added to the unit vector before noise and
    normalisation; ``quantisation_bits`` per axis over [−1, 1] (magnetometer: over ±``saturation``; 0 = off);
    ``saturation`` the magnetometer's per-axis field limit (T, 0 = none); ``residual_field_b_T`` the
    spacecraft's own field at the magnetometer (T, body), added to the Earth field before normalisation.

    ``sigma`` (> 0) is also the σ the estimators are told. ``noise_free = true`` makes the simulator draw no
    noise for this sensor (measured = the true unit vector, as the thesis author's fine sun sensor) while the
    estimators still receive the positive ``sigma``.
    """

    enabled: bool = True
    sigma: float = 1e-3
    position_m: Vec3 = (0.0, 0.0, 0.0)
    boresight_b: Vec3 = (0.0, 0.0, 1.0)
    fov_half_deg: float = 180.0
    active_size_m: tuple[float, float] = (0.0, 0.0)
    misalignment_rad: Vec3 = (0.0, 0.0, 0.0)
    bias: Vec3 = (0.0, 0.0, 0.0)
    quantisation_bits: int = 0
    saturation: float = 0.0
    residual_field_b_T: Vec3 = (0.0, 0.0, 0.0)
    noise_free: bool = False

    def _check(self, prefix: str) -> None:
        _positive(f"{prefix}.sigma", self.sigma)
        _bool(f"{prefix}.noise_free", self.noise_free)
        _vec3(f"{prefix}.position_m", self.position_m)
        _unit_direction(f"{prefix}.boresight_b", self.boresight_b)
        _finite(f"{prefix}.fov_half_deg", self.fov_half_deg)
        if not 0.0 < self.fov_half_deg <= 180.0:
            raise ScenarioError(f"{prefix}.fov_half_deg: must be in (0, 180], got {self.fov_half_deg!r}")
        for s in self.active_size_m:
            _positive(f"{prefix}.active_size_m", s, strict=False)
        self._check_realism(prefix)

    def _check_realism(self, prefix: str) -> None:
        """The realism fields (docs/scenario.md "Sensor realism"); all off in the thesis preset."""
        _vec3(f"{prefix}.misalignment_rad", self.misalignment_rad)
        if math.sqrt(sum(c * c for c in self.misalignment_rad)) >= math.pi:
            raise ScenarioError(f"{prefix}.misalignment_rad: rotation angle must be < π rad, "
                                f"got {self.misalignment_rad!r}")
        _vec3(f"{prefix}.bias", self.bias)
        if math.sqrt(sum(c * c for c in self.bias)) >= 1.0:
            raise ScenarioError(f"{prefix}.bias: must be shorter than the unit vector it is added to "
                                f"(|bias| < 1), got {self.bias!r}")
        bits = self.quantisation_bits
        if isinstance(bits, bool) or not isinstance(bits, int) or not 0 <= bits <= 52:
            raise ScenarioError(f"{prefix}.quantisation_bits: must be an integer in 0..52 (0 = off), got {bits!r}")
        _positive(f"{prefix}.saturation", self.saturation, strict=False)
        _vec3(f"{prefix}.residual_field_b_T", self.residual_field_b_T)
        is_mag = prefix.endswith("magnetometer")
        if not is_mag and self.saturation != 0.0:
            raise ScenarioError(f"{prefix}.saturation: only the magnetometer has a field limit (tesla); "
                                f"must be 0 here, got {self.saturation!r}")
        if not is_mag and any(c != 0.0 for c in self.residual_field_b_T):
            raise ScenarioError(f"{prefix}.residual_field_b_T: only the magnetometer sees a residual field; "
                                f"must be (0, 0, 0) here, got {self.residual_field_b_T!r}")
        if is_mag and bits > 0 and self.saturation <= 0.0:
            raise ScenarioError(f"{prefix}.quantisation_bits: the magnetometer quantises over ±saturation; "
                                f"set {prefix}.saturation > 0 (tesla) too")


@dataclass(frozen=True)
class StarTrackerConfig:
    """Star tracker: a full-attitude sensor with a small rotation-vector noise σ (rad, per axis).

    ``sigma`` > 0 is what the estimators are told; ``noise_free = true`` draws no noise (measured = true q_bi).
    """

    enabled: bool = False
    sigma: float = 1e-4
    boresight_b: Vec3 = (0.0, 1.0, 0.0)
    fov_half_deg: float = 10.0
    sun_exclusion_deg: float = 40.0
    earth_exclusion_deg: float = 20.0
    noise_free: bool = False

    def _check(self, prefix: str) -> None:
        _positive(f"{prefix}.sigma", self.sigma)
        _bool(f"{prefix}.noise_free", self.noise_free)
        _unit_direction(f"{prefix}.boresight_b", self.boresight_b)
        for name in ("fov_half_deg", "sun_exclusion_deg", "earth_exclusion_deg"):
            v = getattr(self, name)
            _finite(f"{prefix}.{name}", v)
            if not 0.0 <= v <= 180.0:
                raise ScenarioError(f"{prefix}.{name}: must be in [0, 180], got {v!r}")


@dataclass(frozen=True)
class GyroConfig:
    """Rate gyro: white noise (rad/s per sample), bias random walk (rad/s/√s), initial bias bound (rad/s).

    ``sigma_rad_s`` > 0; ``noise_free = true`` draws neither white noise nor bias (measured = true ω_bi).
    """

    enabled: bool = False
    sigma_rad_s: float = 1e-4
    bias_walk_rad_s_sqrt_s: float = 1e-6
    initial_bias_max_rad_s: float = 1e-3
    noise_free: bool = False

    def _check(self, prefix: str) -> None:
        _positive(f"{prefix}.sigma_rad_s", self.sigma_rad_s)
        for name in ("bias_walk_rad_s_sqrt_s", "initial_bias_max_rad_s"):
            _positive(f"{prefix}.{name}", getattr(self, name), strict=False)
        _bool(f"{prefix}.noise_free", self.noise_free)


def _fine_sun() -> DirectionSensorConfig:
    return DirectionSensorConfig(True, 1e-3, (0.15, 0.0, 0.186), (0.940, 0.0, 0.342), 80.0, (0.028, 0.023))


def _coarse_sun() -> DirectionSensorConfig:
    return DirectionSensorConfig(True, 3e-3, (-0.15, 0.0, 0.186), (-0.940, 0.0, 0.342), 80.0, (0.028, 0.023))


def _nadir() -> DirectionSensorConfig:
    return DirectionSensorConfig(True, 7e-3, (0.0, 0.0, 0.2), (0.0, 0.0, 1.0), 75.0)


def _magnetometer() -> DirectionSensorConfig:
    return DirectionSensorConfig(True, 1e-2, (0.1, 0.1, 0.133), (0.0, 0.0, 1.0), 180.0)


@dataclass(frozen=True)
class PhotodiodeHeadConfig:
    """The coarse sun sensor as a head of cosine photodiodes (docs/sun_sensors.md "Earth albedo").

    ``n_diodes`` ring diodes tilted ``tilt_deg`` from the sensor's boresight, evenly spaced in azimuth about it,
    plus one on the boresight when ``boresight_diode`` (the classic pyramid; Wertz, *Spacecraft Attitude
    Determination and Control*, §6.2). One head per sensor, used by every model that sends light into it: the
    Earth albedo (:func:`testbed.sensors.albedo_offset`, the linear solve ``N⁺ I``) and the graded panel
    reflection (:func:`testbed.sensors.coarse_diode_estimate`, least squares over the lit diodes).
    """

    n_diodes: int = 4
    tilt_deg: float = 45.0
    boresight_diode: bool = True

    def __post_init__(self) -> None:
        n = self.n_diodes
        if isinstance(n, bool) or not isinstance(n, int) or not 3 <= n <= 64:
            raise ScenarioError(f"sensors.coarse_sun_head.n_diodes: must be an integer in 3..64, got {n!r}")
        _finite("sensors.coarse_sun_head.tilt_deg", self.tilt_deg)
        _bool("sensors.coarse_sun_head.boresight_diode", self.boresight_diode)
        if not 5.0 <= self.tilt_deg <= 85.0:
            raise ScenarioError("sensors.coarse_sun_head.tilt_deg: must be in [5, 85] (the diode normals must span "
                                f"3-D), got {self.tilt_deg!r}")


@dataclass(frozen=True)
class SensorsConfig:
    """The sensor suite (SCENARIO.md "Sensors"); the thesis preset has no star tracker and no gyro."""

    fine_sun: DirectionSensorConfig = field(default_factory=_fine_sun)
    coarse_sun: DirectionSensorConfig = field(default_factory=_coarse_sun)
    nadir: DirectionSensorConfig = field(default_factory=_nadir)
    magnetometer: DirectionSensorConfig = field(default_factory=_magnetometer)
    star_tracker: StarTrackerConfig = field(default_factory=StarTrackerConfig)
    gyro: GyroConfig = field(default_factory=GyroConfig)
    tachometer_sigma_Nms: float = 1e-6
    coarse_sun_head: PhotodiodeHeadConfig = field(default_factory=PhotodiodeHeadConfig)

    def __post_init__(self) -> None:
        for name in ("fine_sun", "coarse_sun", "nadir", "magnetometer", "star_tracker", "gyro"):
            getattr(self, name)._check(f"sensors.{name}")
        _positive("sensors.tachometer_sigma_Nms", self.tachometer_sigma_Nms, strict=False)


@dataclass(frozen=True)
class WheelsConfig:
    """Reaction wheels (Sinclair RW-0.06 in the preset): one row of ``axes_b``/``positions_m`` per wheel.

    Truth-only errors (fixed per run; ``None`` = none, the preset): ``torque_scale`` a per-wheel scale factor on
    the applied motor torque (1 = exact), ``axis_misalignment_rad`` a body rotation vector per wheel that turns
    its true spin axis away from ``axes_b`` (the onboard software keeps the nominal ``axes_b``).
    """

    axes_b: tuple[Vec3, ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    positions_m: tuple[Vec3, ...] = ((0.05, 0.0, 0.0), (0.0, 0.05, 0.0), (0.0, 0.0, 0.05))
    inertia_kg_m2: float = 88.1e-6
    h_max_Nms: float = 0.06
    torque_max_Nm: float = 0.005
    static_imbalance_kg_m: float = 2.08e-7
    dynamic_imbalance_kg_m2: float = 2.08e-9
    torque_scale: tuple[float, ...] | None = None
    axis_misalignment_rad: tuple[Vec3, ...] | None = None

    def __post_init__(self) -> None:
        if len(self.axes_b) != len(self.positions_m):
            raise ScenarioError("actuators.wheels.positions_m: need one position per axis in axes_b")
        for i, a in enumerate(self.axes_b):
            _unit_direction(f"actuators.wheels.axes_b[{i}]", a)
        for i, p in enumerate(self.positions_m):
            _vec3(f"actuators.wheels.positions_m[{i}]", p)
        for name in ("inertia_kg_m2", "h_max_Nms", "torque_max_Nm"):
            _positive(f"actuators.wheels.{name}", getattr(self, name))
        for name in ("static_imbalance_kg_m", "dynamic_imbalance_kg_m2"):
            _positive(f"actuators.wheels.{name}", getattr(self, name), strict=False)
        _check_actuator_errors("actuators.wheels", len(self.axes_b), self.torque_scale, "torque_scale",
                               self.axis_misalignment_rad)


@dataclass(frozen=True)
class MagnetorquerConfig:
    """Magnetorquers along ``axes_b`` with a dipole limit (A·m²) each.

    Truth-only errors (fixed per run; ``None`` = none, the preset): ``dipole_scale`` a per-coil scale factor on
    the produced dipole, ``axis_misalignment_rad`` a body rotation vector per coil turning its true axis away
    from ``axes_b`` (the onboard software keeps the nominal axes).

    Coil coupling (off in the thesis preset): with ``field_at_magnetometer`` the coils' own dipole field at the
    magnetometer (:func:`testbed.magnetic_dipole.coil_coupling_matrix`, coil ``i`` centred at ``positions_m[i]``,
    body frame, m; ``None``: every coil at the body centre) is added to the field the magnetometer measures,
    unless the controller blanks the magnetometer during actuation (``controller.mag_blanking``).
    """

    axes_b: tuple[Vec3, ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    m_max_Am2: float = 0.2
    dipole_scale: Vec3 | None = None
    axis_misalignment_rad: tuple[Vec3, ...] | None = None
    field_at_magnetometer: bool = False
    positions_m: tuple[Vec3, ...] | None = None

    def __post_init__(self) -> None:
        for i, a in enumerate(self.axes_b):
            _unit_direction(f"actuators.magnetorquers.axes_b[{i}]", a)
        _bool("actuators.magnetorquers.field_at_magnetometer", self.field_at_magnetometer)
        if self.positions_m is not None:
            if len(self.positions_m) != len(self.axes_b):
                raise ScenarioError(f"actuators.magnetorquers.positions_m: need one position per axis in axes_b "
                                    f"({len(self.axes_b)}), got {len(self.positions_m)}")
            for i, p in enumerate(self.positions_m):
                _vec3(f"actuators.magnetorquers.positions_m[{i}]", p)
        _positive("actuators.magnetorquers.m_max_Am2", self.m_max_Am2)
        _check_actuator_errors("actuators.magnetorquers", len(self.axes_b), self.dipole_scale, "dipole_scale",
                               self.axis_misalignment_rad)


def _check_actuator_errors(prefix: str, n: int, scale: tuple[float, ...] | None, scale_name: str,
                           misalignment: tuple[Vec3, ...] | None) -> None:
    """Scale factors (one per unit, finite, > 0) and axis misalignments (one rotation vector per unit, < π)."""
    if scale is not None:
        if len(scale) != n:
            raise ScenarioError(f"{prefix}.{scale_name}: need one value per axis in axes_b ({n}), got {len(scale)}")
        for i, c in enumerate(scale):
            _positive(f"{prefix}.{scale_name}[{i}]", c)
    if misalignment is not None:
        if len(misalignment) != n:
            raise ScenarioError(f"{prefix}.axis_misalignment_rad: need one rotation vector per axis in axes_b "
                                f"({n}), got {len(misalignment)}")
        for i, m in enumerate(misalignment):
            _vec3(f"{prefix}.axis_misalignment_rad[{i}]", m)
            if math.sqrt(sum(c * c for c in m)) >= math.pi:
                raise ScenarioError(f"{prefix}.axis_misalignment_rad[{i}]: rotation angle must be < π rad, got {m!r}")


@dataclass(frozen=True)
class ActuatorsConfig:
    """Reaction wheels and magnetorquers."""

    wheels: WheelsConfig = field(default_factory=WheelsConfig)
    magnetorquers: MagnetorquerConfig = field(default_factory=MagnetorquerConfig)


@dataclass(frozen=True)
class ControllerConfig:
    """Quaternion-feedback gains (thesis Eq 4.13–4.14) and momentum dumping (Eq 4.18–4.19).

    ``Kp = 2 ωn²``, ``Kd = 2 ζ ωn``; the preset ``ωn = 1/(150·0.707)`` rad/s. Dumping starts
    ``dump_delay_s`` after the switch to nadir pointing. ``sun_axis_b`` is the body axis pointed at the sun
    (the panels' active face, +z).

    Magnetometer blanking (off in the thesis preset): with ``mag_blanking`` the onboard software switches the
    magnetorquers off for the fraction ``blanking_duty`` of every step and samples the magnetometer inside that
    window, so the samples carry no coil field and the coils' mean dipole over the step is ``(1 − duty)`` of the
    command (docs/anomalies.md "Coil coupling").
    """

    omega_n_rad_s: float = 1.0 / (150.0 * 0.707)
    zeta: float = 0.707
    k_w: float = 2e-3
    h_ref_Nms: Vec3 = (0.0, 0.0, 0.0)
    dump_delay_s: float = 200.0
    sun_axis_b: Vec3 = (0.0, 0.0, 1.0)
    normal_axis_b: Vec3 = (0.0, 1.0, 0.0)
    #: "thesis" (nadir in eclipse, sun following in sunlight) or "nadir_yaw_steering" (testbed.controller)
    attitude_profile: str = "thesis"
    mag_blanking: bool = False
    blanking_duty: float = 0.2

    def __post_init__(self) -> None:
        if self.attitude_profile not in ("thesis", "nadir_yaw_steering"):
            raise ScenarioError("controller.attitude_profile: must be 'thesis' or 'nadir_yaw_steering', "
                                f"got {self.attitude_profile!r}")
        _bool("controller.mag_blanking", self.mag_blanking)
        _finite("controller.blanking_duty", self.blanking_duty)
        if not 0.0 < self.blanking_duty < 1.0:
            raise ScenarioError(f"controller.blanking_duty: the fraction of each step the coils are off for the "
                                f"magnetometer sample, must be in (0, 1), got {self.blanking_duty!r}")
        _positive("controller.omega_n_rad_s", self.omega_n_rad_s)
        _positive("controller.zeta", self.zeta)
        _positive("controller.k_w", self.k_w, strict=False)
        _vec3("controller.h_ref_Nms", self.h_ref_Nms)
        _positive("controller.dump_delay_s", self.dump_delay_s, strict=False)
        _unit_direction("controller.sun_axis_b", self.sun_axis_b)
        _unit_direction("controller.normal_axis_b", self.normal_axis_b)
        a = np.asarray(self.sun_axis_b) / np.linalg.norm(self.sun_axis_b)
        b = np.asarray(self.normal_axis_b) / np.linalg.norm(self.normal_axis_b)
        if abs(float(a @ b)) > 1e-6:
            raise ScenarioError("controller.normal_axis_b: must be perpendicular to controller.sun_axis_b")


@dataclass(frozen=True)
class DisturbancesConfig:
    """Which disturbance torques act on the truth (thesis Ch. 3.3), and the aerodynamic coefficients."""

    gravity_gradient: bool = True
    gyroscopic: bool = True
    aerodynamic: bool = True
    wheel_imbalance: bool = False
    sigma_t: float = 0.8
    sigma_n: float = 0.8
    exit_velocity_ratio: float = 0.8
    cp_offset_m: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _vec3("disturbances.cp_offset_m", self.cp_offset_m)
        for name in ("sigma_t", "sigma_n"):
            v = getattr(self, name)
            _finite(f"disturbances.{name}", v)
            if not 0.0 <= v <= 1.0:
                raise ScenarioError(f"disturbances.{name}: must be in [0, 1], got {v!r}")
        _positive("disturbances.exit_velocity_ratio", self.exit_velocity_ratio, strict=False)


@dataclass(frozen=True)
class InitialConfig:
    """Initial truth state and the seeded initial estimation error (SCENARIO.md)."""

    q_bo: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0)
    omega_bo_b_rad_s: Vec3 = (0.0, 0.0, 0.0)
    wheel_momentum_Nms: tuple[float, ...] = (0.0, 0.0, 0.0)
    estimate_attitude_error_deg: float = 5.0
    estimate_rate_error_deg_s: float = 0.01

    def __post_init__(self) -> None:
        _finite("initial.q_bo", self.q_bo)
        if len(self.q_bo) != 4 or abs(math.sqrt(sum(c * c for c in self.q_bo)) - 1.0) > 1e-6:
            raise ScenarioError(f"initial.q_bo: must be a unit quaternion [q1, q2, q3, q4], got {self.q_bo!r}")
        _vec3("initial.omega_bo_b_rad_s", self.omega_bo_b_rad_s)
        _finite("initial.wheel_momentum_Nms", self.wheel_momentum_Nms)
        _positive("initial.estimate_attitude_error_deg", self.estimate_attitude_error_deg, strict=False)
        _positive("initial.estimate_rate_error_deg_s", self.estimate_rate_error_deg_s, strict=False)


@dataclass(frozen=True)
class SensorDispersion:
    """Per-run fixed errors of one direction sensor, drawn by :mod:`testbed.dispersions` (1σ values).

    ``misalignment_deg``: σ of each component of the mounting rotation vector; ``bias``: σ of each component
    of the additive bias on the unit vector (dimensionless, ≈ rad for small values).
    """

    misalignment_deg: float = 0.0
    bias: float = 0.0

    def __post_init__(self) -> None:
        _positive("dispersions.sensors.*.misalignment_deg", self.misalignment_deg, strict=False)
        _positive("dispersions.sensors.*.bias", self.bias, strict=False)


@dataclass(frozen=True)
class SensorsDispersion:
    """:class:`SensorDispersion` of each direction sensor, plus the magnetometer's residual spacecraft field."""

    fine_sun: SensorDispersion = field(default_factory=SensorDispersion)
    coarse_sun: SensorDispersion = field(default_factory=SensorDispersion)
    nadir: SensorDispersion = field(default_factory=SensorDispersion)
    magnetometer: SensorDispersion = field(default_factory=SensorDispersion)
    residual_field_nT: float = 0.0

    def __post_init__(self) -> None:
        _positive("dispersions.sensors.residual_field_nT", self.residual_field_nT, strict=False)


def _range(name: str, value: tuple[float, float], lo: float = 0.0) -> None:
    _finite(name, value)
    if len(value) != 2 or not lo <= value[0] <= value[1]:
        raise ScenarioError(f"{name}: must be [min, max] with {lo} <= min <= max, got {value!r}")


@dataclass(frozen=True)
class DispersionsConfig:
    """What a run varies beyond the sensor noise (DESIGN.md "Version 2: what a run varies").

    Every quantity is drawn per run from the run's seed by :func:`testbed.dispersions.disperse` and applied
    before the simulation; a zero width leaves it at the scenario's value. Distributions (documented with
    their sources in docs/studies.md, "Dispersions"):

    - ``epoch_span_days``: the TLE epoch moved by U(0, span) days (the orbit elements kept, so β and the moon
      geometry change); ``raan_span_deg``: RAAN + U(−span/2, span/2); ``arg_latitude``: mean anomaly
      U(0°, 360°) (the initial argument of latitude of a near-circular orbit);
    - ``initial_attitude``: the truth q_bo uniform on SO(3); ``initial_rate_deg_s``: σ per axis of ω_bo;
    - ``estimate_attitude_error_deg`` / ``estimate_rate_error_deg_s``: [min, max] of the initial estimation
      error magnitude, U(min, max) (the estimators' P0 follows the drawn value);
    - ``density_scale_ln_sigma``: σ of ln(density scale) (``environment.density_scale``);
      ``cp_offset_m``: σ per axis of the centre-of-pressure offset (``disturbances.cp_offset_m``);
      ``accommodation``: [min, max] of U for σt and σn each;
    - ``inertia_principal_frac``: σ of the relative error of each truth principal moment against the onboard
      model; ``inertia_axes_deg``: σ per component of the rotation of the truth principal axes (the onboard
      software keeps the nominal inertia, ``spacecraft.onboard_inertia_kg_m2``);
    - ``sensors``: per-sensor misalignment and bias, magnetometer residual field (:class:`SensorsDispersion`);
    - ``wheel_torque_scale`` / ``coil_dipole_scale``: σ of the relative scale-factor error per actuator;
      ``wheel_misalignment_deg`` / ``coil_misalignment_deg``: σ per component of each axis' rotation;
    - ``anomaly_onset``: onset U over the run (sunlit, eclipse and transitions all occur);
      ``anomaly_duration_frac``: duration U(min, max) × run length; ``anomaly_size_scale``: the anomaly's size
      parameter × U(min, max) (onset and duration only for anomalies scheduled in time: geometric ones —
      reflection, moon on the horizon, panel dipole, bright albedo — keep their schedule, since the drawn orbit,
      epoch and attitude decide when they act; ``anomalies.registry.geometric``);
    - ``albedo``: [min, max] of U for the Earth's albedo (``environment.albedo.albedo``; drawn only when the
      scenario's albedo is on).

    ``stream`` separates the run sets (DESIGN.md: training, tuning and evaluation by generator stream): the
    same seed in two streams gives independent draws.
    """

    enabled: bool = True
    stream: Literal["evaluation", "tuning", "training"] = "evaluation"
    epoch_span_days: float = 0.0
    raan_span_deg: float = 0.0
    arg_latitude: bool = False
    initial_attitude: bool = False
    initial_rate_deg_s: float = 0.0
    estimate_attitude_error_deg: tuple[float, float] | None = None
    estimate_rate_error_deg_s: tuple[float, float] | None = None
    density_scale_ln_sigma: float = 0.0
    cp_offset_m: float = 0.0
    accommodation: tuple[float, float] | None = None
    inertia_principal_frac: float = 0.0
    inertia_axes_deg: float = 0.0
    sensors: SensorsDispersion = field(default_factory=SensorsDispersion)
    wheel_torque_scale: float = 0.0
    wheel_misalignment_deg: float = 0.0
    coil_dipole_scale: float = 0.0
    coil_misalignment_deg: float = 0.0
    anomaly_onset: bool = False
    anomaly_duration_frac: tuple[float, float] | None = None
    anomaly_size_scale: tuple[float, float] | None = None
    albedo: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.albedo is not None:
            _range("dispersions.albedo", self.albedo)
            if self.albedo[1] > 1.0:
                raise ScenarioError(f"dispersions.albedo: an albedo lies in [0, 1], got {self.albedo!r}")
        if self.stream not in ("evaluation", "tuning", "training"):
            raise ScenarioError(
                f"dispersions.stream: must be 'evaluation', 'tuning' or 'training', got {self.stream!r}")
        for name in ("epoch_span_days", "raan_span_deg", "initial_rate_deg_s", "density_scale_ln_sigma",
                     "cp_offset_m", "inertia_principal_frac", "inertia_axes_deg", "wheel_torque_scale",
                     "wheel_misalignment_deg", "coil_dipole_scale", "coil_misalignment_deg"):
            _positive(f"dispersions.{name}", getattr(self, name), strict=False)
        if self.raan_span_deg > 360.0:
            raise ScenarioError(f"dispersions.raan_span_deg: at most 360, got {self.raan_span_deg!r}")
        if self.inertia_principal_frac >= 0.3:
            raise ScenarioError("dispersions.inertia_principal_frac: must be < 0.3 (a 1σ error of 30 % is no "
                                f"longer a dispersion of one design), got {self.inertia_principal_frac!r}")
        for name in ("estimate_attitude_error_deg", "estimate_rate_error_deg_s"):
            v = getattr(self, name)
            if v is not None:
                _range(f"dispersions.{name}", v)
        if self.accommodation is not None:
            _range("dispersions.accommodation", self.accommodation)
            if self.accommodation[1] > 1.0:
                raise ScenarioError(
                    f"dispersions.accommodation: coefficients lie in [0, 1], got {self.accommodation!r}")
        if self.anomaly_duration_frac is not None:
            _range("dispersions.anomaly_duration_frac", self.anomaly_duration_frac)
            if self.anomaly_duration_frac[1] > 1.0:
                raise ScenarioError("dispersions.anomaly_duration_frac: a fraction of the run, at most 1, got "
                                    f"{self.anomaly_duration_frac!r}")
        if self.anomaly_size_scale is not None:
            _range("dispersions.anomaly_size_scale", self.anomaly_size_scale)


@dataclass(frozen=True)
class AnomalySpec:
    """One ``[[anomalies]]`` table: a registry name and its parameters, carried uninterpreted.

    ``params`` is a sorted tuple of ``(key, value)`` pairs (lists frozen to tuples) so the spec is hashable.
    """

    name: str
    params: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def from_mapping(cls, mapping: dict[str, Any], where: str = "anomalies") -> AnomalySpec:
        if "name" not in mapping or not isinstance(mapping["name"], str):
            raise ScenarioError(f"{where}.name: every anomaly needs a string 'name'")
        params = tuple(sorted((k, _freeze(v)) for k, v in mapping.items() if k != "name"))
        return cls(mapping["name"], params)

    def as_dict(self) -> dict[str, Any]:
        """Parameters as a plain dict (without the name)."""
        return {k: _thaw(v) for k, v in self.params}


# Validators of ``[[anomalies]]`` entries: ``fn(spec, where)`` raises ``ValueError`` naming the field. testbed
# carries the entries uninterpreted (it may not import ``anomalies``, DESIGN.md "Layout"); the ``anomalies``
# package installs its registry's validator on import, so every scenario built after that (``load``,
# ``loads``, ``from_dict``, ``Scenario(...)``, ``replace``) is checked at construction.
AnomalyValidator = Callable[[AnomalySpec, str], None]
_ANOMALY_VALIDATORS: dict[str, AnomalyValidator] = {}


def register_anomaly_validator(key: str, fn: AnomalyValidator) -> None:
    """Install ``fn(spec, where)`` (under ``key``; registering a key again replaces it) to check every
    ``[[anomalies]]`` entry of every :class:`Scenario` built from now on."""
    if not callable(fn):
        raise TypeError(f"register_anomaly_validator: {fn!r} is not callable")
    _ANOMALY_VALIDATORS[key] = fn


def anomaly_validators() -> tuple[AnomalyValidator, ...]:
    """The installed ``[[anomalies]]`` validators (empty until the ``anomalies`` package is imported)."""
    return tuple(_ANOMALY_VALIDATORS.values())


def _freeze(v: Any) -> Any:
    if isinstance(v, list | tuple):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _freeze(x)) for k, x in v.items()))
    return v


def _thaw(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_thaw(x) for x in v]
    return v


THESIS_TLE = (
    "1 99999U 17001A   17171.64600000  .00000000  00000-0  19400-4 0  9995",
    "2 99999  97.4000 275.0000 0000920  57.4000  29.3000 15.23550000    14",
)


@dataclass(frozen=True)
class Scenario:
    """The whole truth-side configuration. ``Scenario()`` is the thesis preset (SCENARIO.md)."""

    name: str = "thesis"
    seed: int = 0
    orbit: OrbitConfig = field(default_factory=lambda: OrbitConfig(*THESIS_TLE))
    time: TimeConfig = field(default_factory=TimeConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    spacecraft: SpacecraftConfig = field(default_factory=SpacecraftConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    actuators: ActuatorsConfig = field(default_factory=ActuatorsConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    disturbances: DisturbancesConfig = field(default_factory=DisturbancesConfig)
    initial: InitialConfig = field(default_factory=InitialConfig)
    anomalies: tuple[AnomalySpec, ...] = ()
    dispersions: DispersionsConfig | None = None

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ScenarioError(f"seed: must be a non-negative integer, got {self.seed!r}")
        for i, spec in enumerate(self.anomalies):
            where = f"anomalies[{i}]"
            if not isinstance(spec, AnomalySpec):
                raise ScenarioError(f"{where}: must be an AnomalySpec (a table with a 'name'), got {spec!r}")
            for check in _ANOMALY_VALIDATORS.values():
                try:
                    check(spec, where)
                except ScenarioError:
                    raise
                except (ValueError, TypeError) as exc:
                    raise ScenarioError(f"{where} ({spec.name}): {exc}") from exc
        n_w = len(self.actuators.wheels.axes_b)
        if len(self.initial.wheel_momentum_Nms) != n_w:
            raise ScenarioError(
                f"initial.wheel_momentum_Nms: need {n_w} values (one per wheel), "
                f"got {len(self.initial.wheel_momentum_Nms)}"
            )

    def replace(self, **changes: Any) -> Scenario:
        """A copy with top-level fields replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (TOML-ready: no ``None`` values, tuples as lists)."""
        return _to_plain(self)

    def content_hash(self) -> str:
        """Stable SHA-256 (hex, 16 chars) of the canonical JSON of :meth:`to_dict`."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _to_plain(obj: Any) -> Any:
    if isinstance(obj, AnomalySpec):
        return {"name": obj.name, **obj.as_dict()}
    if dataclasses.is_dataclass(obj):
        out = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v is None:
                continue
            out[f.name] = _to_plain(v)
        return out
    if isinstance(obj, tuple | list):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# --------------------------------------------------------------------------------------------- TOML
def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        last: Exception | None = None
        for a in non_none:
            try:
                return _convert(a, value, where)
            except ScenarioError as exc:
                last = exc
        raise last if last else ScenarioError(f"{where}: bad value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ScenarioError(f"{where}: must be one of {list(args)}, got {value!r}")
        return value
    if tp is AnomalySpec:
        if not isinstance(value, dict):
            raise ScenarioError(f"{where}: must be a table")
        return AnomalySpec.from_mapping(value, where)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ScenarioError(f"{where}: must be a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ScenarioError(f"{where}: must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ScenarioError(f"{where}: must have {len(args)} elements, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ScenarioError(f"{where}: must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{where}: must be a string, got {value!r}")
        return value
    raise ScenarioError(f"{where}: unsupported field type {tp!r}")


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ScenarioError(f"{prefix}{unknown[0]}: unknown field (known: {', '.join(sorted(names))})")
    kwargs = {}
    for key, value in data.items():
        sub = f"{where}.{key}" if where else key
        kwargs[key] = _convert(hints[key], value, sub)
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a required field is missing
        raise ScenarioError(f"{where or 'scenario'}: {exc}") from exc


def from_dict(data: dict[str, Any]) -> Scenario:
    """Build a :class:`Scenario` from a nested dict; missing sections or fields take the preset values."""
    return _build(Scenario, data, "")


def loads(text: str) -> Scenario:
    """Parse a scenario from TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario TOML: {exc}") from exc
    return from_dict(data)


def load(path: str | Path) -> Scenario:
    """Read a scenario TOML file (unknown or out-of-range fields raise :class:`ScenarioError`)."""
    return loads(Path(path).read_text())


def dumps(scenario: Scenario) -> str:
    """TOML text of a scenario (round-trips through :func:`loads`); arrays of numbers on one line each."""
    import tomli_w

    return _inline_arrays(tomli_w.dumps(scenario.to_dict()))


def _inline_arrays(text: str, width: int = 110) -> str:
    """Join tomli_w's one-item-per-line arrays of scalars (and of such arrays) onto one line up to ``width``."""
    lines = text.split("\n")
    changed = True
    while changed:
        changed = False
        out: list[str] = []
        i = 0
        while i < len(lines):
            ln = lines[i]
            j = i + 1
            while (ln.endswith("[") and j < len(lines) and lines[j].endswith(",")
                   and not lines[j].lstrip().startswith("]")):  # items complete on their own line
                j += 1
            closing = lines[j].strip() if j < len(lines) else ""
            items = [x.strip().rstrip(",") for x in lines[i + 1:j]]
            if ln.endswith("[") and j > i + 1 and closing in ("]", "],"):
                joined = ln + ", ".join(items) + closing
                if len(joined) <= width:
                    out.append(joined)
                    i = j + 1
                    changed = True
                    continue
            out.append(ln)
            i += 1
        lines = out
    return "\n".join(lines)


def dump(scenario: Scenario, path: str | Path) -> None:
    """Write a scenario to a TOML file."""
    Path(path).write_text(dumps(scenario))


def thesis(**time_changes: Any) -> Scenario:
    """The thesis preset; keyword arguments replace :class:`TimeConfig` fields (e.g. ``n_orbits=0.2``)."""
    s = Scenario()
    if time_changes:
        s = s.replace(time=dataclasses.replace(s.time, **time_changes))
    return s
