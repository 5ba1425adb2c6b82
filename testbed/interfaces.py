"""Plug-in interfaces: what the simulator, estimators, anomalies and FDIR exchange each step.

Everything an onboard pipeline may see is in :class:`Measurements` and :class:`Controls`: sensor outputs
with validity flags, the onboard reference vectors (modelled, in ORC) and the commanded actuation —
never the truth. Estimators answer with an :class:`Estimate` whose covariance uses the common error
convention (6×6, body-frame small angle δθ then δω; :func:`testbed.attitude.attitude_error`).

Direction sensors are named ``"sun_fine"``, ``"sun_coarse"``, ``"nadir"`` and ``"mag"``; each gives a unit
vector in body, a validity flag, its noise σ and the onboard reference unit vector in ORC it is compared
with (``v_b ≈ A(q_bo) v_o``). A direction measurement has 2 degrees of freedom in every χ² test.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "DIRECTION_SENSORS",
    "Commands",
    "Controls",
    "Estimate",
    "Estimator",
    "Measurements",
    "Onboard",
    "read_only",
]

DIRECTION_SENSORS: tuple[str, ...] = ("sun_fine", "sun_coarse", "nadir", "mag")


@dataclass(slots=True)
class Measurements:
    """One step's sensor outputs and onboard references (what the onboard software knows).

    **Read-only for estimators.** In a replay (:mod:`testbed.replay`) every array is a read-only view
    (``flags.writeable`` False) and every mapping a ``types.MappingProxyType``, so no pipeline can change
    what the next one sees; the object itself is built per step and pipeline (rebinding an attribute, as a
    recovery policy's ``dataclasses.replace`` does, changes that object only). An estimator that needs to
    edit a vector works on a copy. :func:`read_only` makes such a view of a ``Measurements`` built with
    plain dicts (the simulator's anomaly hooks edit those before the onboard software sees them).

    Attributes
    ----------
    k : int
        Step index; ``t_s = k * dt_s``.
    t_s : float
        Time since the scenario epoch (s).
    vectors_b : Mapping[str, ndarray (3,)]
        Measured unit vectors in body, per direction sensor (meaningless where not valid).
    valid : Mapping[str, bool]
        Validity flag per direction sensor (invalid is a flag, never a zero vector).
    refs_o : Mapping[str, ndarray (3,)]
        Onboard reference unit vector in ORC per direction sensor (modelled sun, IGRF field, nadir).
    sigma : Mapping[str, float]
        Noise standard deviation per direction sensor (unit-vector components), > 0 (also for a sensor the
        scenario simulates ``noise_free``).
    mag_ref_o_T : ndarray (3,)
        Onboard model field (tesla, ORC), for the magnitude the momentum dumping needs.
    omega_o_rad_s : float
        Onboard orbit rate; ORC rotates at ``[0, −ω_o, 0]`` relative to inertial.
    orbit_radius_m : float
        Onboard orbit radius ``|r|`` (m, from the onboard orbit propagation), for the gravity-gradient
        coefficient ``μ/r³`` (:func:`testbed.disturbances.gravity_gradient_rate`).
    eclipse : bool
        Modelled eclipse flag (onboard orbit and sun model).
    wheel_h_Nms : ndarray (n_w,)
        Tachometer: measured wheel momenta.
    star_q_bi : ndarray (4,) or None
        Star-tracker inertial attitude (scalar last) when the scenario has one; ``star_valid`` its flag.
    A_oi : ndarray (3, 3)
        Onboard EIC → ORC matrix (to convert the star tracker's ``q_bi`` to ``q_bo``).
    gyro_rad_s : ndarray (3,) or None
        Rate-gyro output when the scenario has one.
    """

    k: int
    t_s: float
    vectors_b: Mapping[str, np.ndarray]
    valid: Mapping[str, bool]
    refs_o: Mapping[str, np.ndarray]
    sigma: Mapping[str, float]
    mag_ref_o_T: np.ndarray
    omega_o_rad_s: float
    orbit_radius_m: float
    eclipse: bool
    wheel_h_Nms: np.ndarray
    A_oi: np.ndarray
    star_q_bi: np.ndarray | None = None
    star_valid: bool = False
    star_sigma: float = 0.0
    gyro_rad_s: np.ndarray | None = None

    def valid_directions(self) -> list[str]:
        """Names of the direction sensors valid at this step, in the fixed order of ``DIRECTION_SENSORS``."""
        return [n for n in DIRECTION_SENSORS if self.valid.get(n, False)]


def _ro(a: Any) -> Any:
    # a view of a read-only copy: numpy refuses to make it writeable again while its base is read-only
    if a is None:
        return None
    base = np.array(np.asarray(a, dtype=float)[np.newaxis], copy=True)  # owns its data
    base.flags.writeable = False
    return base[0]


def read_only(meas: Measurements) -> Measurements:
    """A copy of ``meas`` whose arrays are read-only copies and whose mappings are ``MappingProxyType``:
    what a pipeline may be given when ``meas`` holds plain dicts or views of arrays that must not change."""
    return Measurements(
        meas.k, meas.t_s, MappingProxyType({s: _ro(v) for s, v in meas.vectors_b.items()}),
        MappingProxyType({s: bool(v) for s, v in meas.valid.items()}),
        MappingProxyType({s: _ro(v) for s, v in meas.refs_o.items()}),
        MappingProxyType({s: float(v) for s, v in meas.sigma.items()}), _ro(meas.mag_ref_o_T),
        meas.omega_o_rad_s, meas.orbit_radius_m, meas.eclipse, _ro(meas.wheel_h_Nms), _ro(meas.A_oi),
        _ro(meas.star_q_bi), meas.star_valid, meas.star_sigma, _ro(meas.gyro_rad_s))


@dataclass(slots=True)
class Controls:
    """Commanded actuation of the step, as the onboard dynamics model uses it (body frame, N·m / A·m²).

    ``wheel_torque_b`` is the commanded wheel motor torque ``N_w`` as a body vector (the body receives
    ``−N_w``); ``dipole_b`` the commanded magnetorquer dipole after coil saturation (an estimator forms the
    torque ``m × B`` with its own attitude and the onboard field model ``Measurements.mag_ref_o_T``);
    ``wheel_h_b`` the measured wheel momentum as a body vector. ``magnetic_torque_b`` (optional, N·m, body) is a
    commanded magnetic *torque* for telemetry whose actuator model is a torque rather than a dipole (the thesis
    author's simulator, :mod:`testbed.telemetry_import`); ``None`` for the testbed's own telemetry. Read-only
    arrays in a replay.
    """

    wheel_torque_b: np.ndarray
    dipole_b: np.ndarray
    wheel_h_b: np.ndarray
    magnetic_torque_b: np.ndarray | None = None


@dataclass(slots=True)
class Commands:
    """What an onboard pipeline sends to the actuators: per-wheel motor torques (N·m) and a body dipole (A·m²)."""

    wheel_torque_Nm: np.ndarray
    dipole_b_Am2: np.ndarray
    mode: int = 0
    q_c: np.ndarray | None = None


@dataclass(slots=True)
class Estimate:
    """An estimator's output for one step.

    Attributes
    ----------
    q_bo : ndarray (4,)
        Estimated attitude, unit, scalar last.
    omega_bi_b : ndarray (3,)
        Estimated body rate relative to inertial (rad/s).
    P : ndarray (6, 6)
        Covariance of ``[δθ, δω]`` (body-frame small angle, rad; rate error, rad/s).
    innovations : dict[str, ndarray]
        Per sensor innovation (measured − predicted, body frame) of the sensors used this step.
    S : dict[str, ndarray]
        Per sensor innovation covariance.
    nis : dict[str, float]
        Per sensor normalised innovation squared, 2 dof per direction sensor.
    weights : dict[str, float]
        Per sensor robust weight in [0, 1] (1 = fully used), for robust-cost estimators.
    extra : dict[str, Any]
        Anything else worth recording (e.g. bias estimate, iteration count).
    """

    q_bo: np.ndarray
    omega_bi_b: np.ndarray
    P: np.ndarray
    innovations: dict[str, np.ndarray] = field(default_factory=dict)
    S: dict[str, np.ndarray] = field(default_factory=dict)
    nis: dict[str, float] = field(default_factory=dict)
    weights: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Estimator(Protocol):
    """An attitude estimator (sklearn style: ``__init__`` stores keyword config, ``reset`` validates)."""

    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        """Initialise the state and its 6×6 covariance (common convention)."""
        ...

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """Propagate from step ``k − 1`` to ``k`` with the previous step's controls, then update."""
        ...


@runtime_checkable
class Onboard(Protocol):
    """Onboard software in the closed loop: FDIR + estimator + controller, seeing measurements only."""

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Commands:
        """Commands for step ``k`` from its measurements and the previous step's controls."""
        ...


@dataclass(slots=True)
class StepState:
    """The truth of one step as the anomaly hooks see it (body frame unless stated).

    ``sun_b``/``moon_b`` are unit directions from the spacecraft, ``nadir_b`` the unit nadir, ``mag_b_T`` the
    Earth field (T); ``earth_angular_radius_rad`` = asin(R_E/|r|), ``moon_angular_radius_rad`` likewise.
    """

    k: int
    A_bo: np.ndarray
    q_bi: np.ndarray
    omega_bi_b: np.ndarray
    h_w: np.ndarray
    sun_b: np.ndarray
    nadir_b: np.ndarray
    moon_b: np.ndarray
    mag_b_T: np.ndarray
    eclipse: bool
    sunlit_fraction: float
    earth_angular_radius_rad: float
    moon_angular_radius_rad: float


@dataclass(slots=True)
class PlantInput:
    """What reaches the plant in one step, for the plant-side anomaly hooks to change in place.

    ``wheel_torque_Nm`` (n_w,) applied motor torques; ``coil_dipole_b_Am2`` (3,) the magnetorquers' dipole after
    saturation; ``extra_dipole_b_Am2`` (3,) a dipole added to it (e.g. the solar panels'); ``extra_torque_b_Nm``
    (3,) any other torque on the body.
    """

    wheel_torque_Nm: np.ndarray
    coil_dipole_b_Am2: np.ndarray
    extra_dipole_b_Am2: np.ndarray
    extra_torque_b_Nm: np.ndarray


@runtime_checkable
class AnomalyHook(Protocol):
    """What the simulator calls on an injected anomaly (the ``anomalies`` package implements it).

    ``bind`` is called once before the run. Of the three hooks, each anomaly implements the ones it needs
    (the simulator calls only those present): ``truth_side(k, state, truth_b)`` changes the noise-free
    body vectors ``truth_b`` (``{"sun_fine", "sun_coarse", "nadir", "mag"}``; physical anomalies such as a
    reflection or a dipole field), ``measurement_side(k, meas)`` the noisy measurements (generic faults),
    ``plant_side(k, state, plant)`` the actuation. ``active(k)`` is the ground-truth label of step ``k``,
    read after the hooks ran.
    """

    name: str
    target: str

    def bind(self, context: Any) -> None: ...

    def active(self, k: int) -> bool: ...
