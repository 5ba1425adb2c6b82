"""The anomaly base class, its schedule and its effect-based ground-truth labels.

An anomaly is a dataclass: its fields are its parameters (validated in ``__post_init__``, each error naming
the field), plus a target and a schedule. The simulator calls its hooks (see
:class:`testbed.interfaces.AnomalyHook`) and reads ``active(k)``, the ground-truth label of each step.

**Labels are effect-based, per channel.** A *channel* is one thing the onboard software sees or models
(:data:`CHANNELS`): a sensor output (``sun_fine``, ``sun_coarse``, ``nadir``, ``mag``, ``star``, ``gyro``), the
``torque`` channel (an unmodelled torque on the body: the estimators' dynamics model has control torque and
gravity gradient only), or an actuator the estimators model (``wheel_x/y/z``, ``magnetorquers``). Every hook
of a subclass is wrapped (:meth:`Anomaly.__init_subclass__`) so that the anomaly itself measures, per step,
what it changed — the fault-free output before the hook against the faulty output after it — as an *effect
ratio* in units of that channel's reference level:

=================  ==========================================================================================
channel            effect ratio of step ``k``
=================  ==========================================================================================
direction sensor   angle between the vector before and after the hook ÷ the sensor's σ (rad; per-axis noise
                   of ``normalise(v + N(0, σ² I₃))``, whose per-step angle has RMS √2 σ); a measurement the
                   hook invalidates (dropout) counts as ∞
``star``           rotation angle between the star-tracker attitudes before and after ÷ its σ (rad per axis)
``gyro``           ``|Δω|`` ÷ the gyro's σ (rad/s per sample)
``torque``         ``|Δm × B + Δτ_extra|`` ÷ τ_ref (an added dipole in the true Earth field, or a torque)
``wheel_i``        ``|Δτ_wheel i|`` ÷ τ_ref (applied motor torque against what the wheel was given)
``magnetorquers``  ``|Δm_coils × B|`` ÷ τ_ref
=================  ==========================================================================================

with ``τ_ref = √3 · label_torque_sigma_Nm``, the RMS magnitude of the unmodelled torque the onboard filters'
process noise stands for (default 2e-7 N·m per axis, :data:`MODELLED_DISTURBANCE_NM` — the value of
``estimators.mekf.THESIS_DISTURBANCE_RMS_NM``, from which the MEKF's and the factor graph's torque PSD is
set). A channel is **active** at step ``k`` where its ratio exceeds ``label_fraction`` (default 1:
:data:`LABEL_FRACTION`), and ``active(k)`` is True where any channel is. One σ is the size at which a
persistent effect becomes visible to the project's windowed consistency tests: an offset of ``f σ`` held over
the 20-step NIS window adds a non-centrality ``λ = 20 f²`` to its χ²(40) statistic — at ``f = 1`` the mean
rises from 40 to 60, 2.2 standard deviations (√80 = 8.9) of the nominal statistic; at ``f = 0.5`` by 0.56, lost in
its noise. Below 1σ an effect is not a fault any detector of the project can be scored on; the same
fraction of the modelled disturbance is where an unmodelled torque stops being covered by the filters'
process noise. The ratios are kept (``effects_``, and ``effect_<label>__<channel>`` in the telemetry), so a
study can re-threshold them (:func:`fdir.labels.step_channels`).

So a physical condition alone labels nothing: the panel dipole's ``mag`` channel is active only where its
field at the magnetometer turns the measured direction by more than ``label_fraction`` σ, its ``torque``
channel where ``|m × B|`` exceeds ``label_fraction`` τ_ref; a sun-sensor bias in eclipse (no valid
measurement) and a failed wheel that is commanded zero torque change nothing and are not labelled.

Schedule (fields of every anomaly): ``onset_s`` (default 0: from the first step, as the thesis), ``duration_s``
(``None``: to the end of the run), intermittency either as an on/off cycle (``on_s``, ``off_s``, starting
*on* at the onset) or as a seeded per-step probability ``duty_probability``. Several anomalies may share a
run; each writes its own label column ``label_<label>`` (``label`` defaults to the registry name).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from testbed.interfaces import DIRECTION_SENSORS

__all__ = ["ACTUATOR_CHANNELS", "CHANNELS", "LABEL_FRACTION", "MODELLED_DISTURBANCE_NM", "SENSOR_CHANNELS",
           "TORQUE", "Anomaly", "AnomalyError", "torque_reference_Nm"]

#: Sensor-output channels: the direction sensors, the star tracker and the rate gyro.
SENSOR_CHANNELS: tuple[str, ...] = (*DIRECTION_SENSORS, "star", "gyro")
#: The unmodelled-torque channel.
TORQUE = "torque"
#: Actuator channels the onboard dynamics model uses (wheel index 0, 1, 2; the coils).
ACTUATOR_CHANNELS: tuple[str, ...] = ("wheel_x", "wheel_y", "wheel_z", "magnetorquers")
#: Every channel a label may name, in the canonical order of a channel set.
CHANNELS: tuple[str, ...] = (*SENSOR_CHANNELS, TORQUE, *ACTUATOR_CHANNELS)
#: Default ``label_fraction``: a channel is active where its effect exceeds 1 × its reference level.
LABEL_FRACTION = 1.0
#: Default ``label_torque_sigma_Nm``: the per-axis RMS of the unmodelled torque the onboard filters' process
#: noise stands for (= ``estimators.mekf.THESIS_DISTURBANCE_RMS_NM``; a test checks they agree).
MODELLED_DISTURBANCE_NM = 2e-7


def torque_reference_Nm(sigma_per_axis_Nm: float) -> float:
    """τ_ref = √3 σ: the RMS magnitude of a torque with RMS ``sigma_per_axis_Nm`` per body axis (N·m)."""
    return math.sqrt(3.0) * float(sigma_per_axis_Nm)


def _angle(a: Any, b: Any) -> float:
    """Angle (rad) between two non-zero 3-vectors, ``atan2(|a × b|, a·b)`` (exact near 0 and π); ∞ if either
    is not finite or zero."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    s = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    c = a0 * b0 + a1 * b1 + a2 * b2
    na = a0 * a0 + a1 * a1 + a2 * a2
    nb = b0 * b0 + b1 * b1 + b2 * b2
    if not (math.isfinite(s) and math.isfinite(c)) or na == 0.0 or nb == 0.0:
        return math.inf
    return math.atan2(s, c)


def _norm3(v: np.ndarray) -> float:
    return math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2)


def _cross_norm(d: Any, B: Any, t: Any = None) -> float:
    """``|d × B + t|`` (N·m for a dipole A·m², a field T and a torque N·m)."""
    x = d[1] * B[2] - d[2] * B[1]
    y = d[2] * B[0] - d[0] * B[2]
    z = d[0] * B[1] - d[1] * B[0]
    if t is not None:
        x, y, z = x + t[0], y + t[1], z + t[2]
    return math.sqrt(float(x) ** 2 + float(y) ** 2 + float(z) ** 2)


def _quat_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """Rotation angle (rad) between two unit quaternions (scalar last): ``2 acos |q0·q1|``, by atan2."""
    d = abs(float(np.dot(q0, q1)))
    n0 = math.sqrt(float(np.dot(q0, q0)))
    n1 = math.sqrt(float(np.dot(q1, q1)))
    if not (math.isfinite(d) and n0 > 0 and n1 > 0):
        return math.inf
    c = min(1.0, d / (n0 * n1))
    return 2.0 * math.atan2(math.sqrt(max(0.0, 1.0 - c * c)), c)


class AnomalyError(ValueError):
    """An anomaly's name, parameter or target is unknown or out of range; the message names it."""


@dataclass
class Anomaly:
    """Base class: target, schedule, label; subclasses add parameters and implement hooks.

    Class attributes ``name`` (registry name), ``kind`` ("physical" or "generic") and ``targets`` (the
    allowed targets; empty means any) describe the anomaly type.
    """

    name: ClassVar[str] = "anomaly"
    kind: ClassVar[str] = "generic"
    targets: ClassVar[tuple[str, ...]] = ()
    default_target: ClassVar[str] = ""
    #: The parameter that sets the anomaly's size (scaled by ``dispersions.anomaly_size_scale``), or None.
    size_parameter: ClassVar[str | None] = None
    #: active where a physical geometry holds (the dispersions then leave its schedule alone)
    geometric: ClassVar[bool] = False

    target: str = ""
    onset_s: float = 0.0
    duration_s: float | None = None
    on_s: float | None = None
    off_s: float | None = None
    duty_probability: float | None = None
    label: str = ""
    label_fraction: float = LABEL_FRACTION
    label_torque_sigma_Nm: float = MODELLED_DISTURBANCE_NM
    _state: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.target:
            self.target = self.default_target
        if self.targets and self.target not in self.targets:
            raise AnomalyError(f"{self.name}.target: must be one of {list(self.targets)}, got {self.target!r}")
        if not self.label:
            self.label = self.name
        self._check_nonneg("onset_s", self.onset_s)
        for f in ("duration_s", "on_s", "off_s"):
            v = getattr(self, f)
            if v is not None:
                self._check_positive(f, v)
        if (self.on_s is None) != (self.off_s is None):
            raise AnomalyError(f"{self.name}.on_s/off_s: give both or neither")
        if self.duty_probability is not None:
            self._check_probability("duty_probability", self.duty_probability)
            if self.on_s is not None:
                raise AnomalyError(f"{self.name}.duty_probability: not together with on_s/off_s")
        self._check_nonneg("label_fraction", self.label_fraction)
        self._check_positive("label_torque_sigma_Nm", self.label_torque_sigma_Nm)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Wrap the hooks a subclass defines so that each records its effect per channel (module docstring)."""
        super().__init_subclass__(**kwargs)
        for hook, wrap in (("truth_side", _wrap_truth), ("measurement_side", _wrap_measurement),
                           ("plant_side", _wrap_plant)):
            fn = cls.__dict__.get(hook)
            if fn is not None and not getattr(fn, "_records_effects", False):
                setattr(cls, hook, wrap(fn))

    # ---------------------------------------------------------------- parameter checks
    def _check_finite(self, f: str, v: Any) -> None:
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise AnomalyError(f"{self.name}.{f}: must be finite, got {v!r}")

    def _check_positive(self, f: str, v: float) -> None:
        self._check_finite(f, v)
        if v <= 0:
            raise AnomalyError(f"{self.name}.{f}: must be > 0, got {v!r}")

    def _check_nonneg(self, f: str, v: float) -> None:
        self._check_finite(f, v)
        if v < 0:
            raise AnomalyError(f"{self.name}.{f}: must be >= 0, got {v!r}")

    def _check_probability(self, f: str, v: float) -> None:
        self._check_finite(f, v)
        if not 0.0 <= v <= 1.0:
            raise AnomalyError(f"{self.name}.{f}: must be in [0, 1], got {v!r}")

    def _check_vec3(self, f: str, v: Any, nonzero: bool = False) -> None:
        a = np.asarray(v, dtype=float)
        if a.shape != (3,):
            raise AnomalyError(f"{self.name}.{f}: must have 3 components, got {v!r}")
        self._check_finite(f, a)
        if nonzero and np.linalg.norm(a) == 0:
            raise AnomalyError(f"{self.name}.{f}: must be non-zero")

    # ---------------------------------------------------------------- schedule
    def schedule_mask(self, n_steps: int, dt_s: float, rng: np.random.Generator) -> np.ndarray:
        """Boolean (N,) of the steps the schedule switches the anomaly on (before its physical condition)."""
        t = np.arange(n_steps) * dt_s
        on = t >= self.onset_s - 1e-9
        if self.duration_s is not None:
            on &= t < self.onset_s + self.duration_s - 1e-9
        if self.on_s is not None:
            period = self.on_s + self.off_s
            phase = np.mod(t - self.onset_s, period)
            on &= phase < self.on_s - 1e-9
        if self.duty_probability is not None:
            on &= rng.random(n_steps) < self.duty_probability
        return on

    def bind(self, context: Any) -> None:
        """Prepare a run: schedule mask, label array, the anomaly's own random generator."""
        self.rng_ = context.rng
        self.dt_s_ = context.dt_s
        self.n_steps_ = context.n_steps
        self.scheduled_ = self.schedule_mask(context.n_steps, context.dt_s, context.rng)
        self.labels_ = np.zeros(context.n_steps, dtype=bool)
        self.effects_: dict[str, np.ndarray] = {}
        sens = context.scenario.sensors
        from testbed.sensors import DIRECTION_CONFIG

        self.sigma_: dict[str, float] = {s: float(getattr(sens, DIRECTION_CONFIG[s]).sigma) for s in DIRECTION_SENSORS}
        self.sigma_["star"] = float(sens.star_tracker.sigma)
        self.sigma_["gyro"] = float(sens.gyro.sigma_rad_s)
        self.torque_ref_Nm_ = torque_reference_Nm(self.label_torque_sigma_Nm)
        self._state = {}
        self.setup(context)

    def setup(self, context: Any) -> None:
        """Subclass hook called at the end of :meth:`bind` (precompute what the run needs)."""

    def active(self, k: int) -> bool:
        """Ground-truth label of step ``k``: some channel's effect exceeds ``label_fraction``."""
        return bool(self.labels_[k])

    # ---------------------------------------------------------------- effects and channel labels
    def record_effect(self, k: int, channel: str, ratio: float) -> None:
        """Record the effect ratio of ``channel`` at step ``k`` (the largest if recorded twice) and relabel."""
        arr = self.effects_.get(channel)
        if arr is None:
            if channel not in CHANNELS:
                raise AnomalyError(f"{self.name}: unknown channel {channel!r} (known: {', '.join(CHANNELS)})")
            arr = self.effects_[channel] = np.zeros(self.n_steps_)
        if ratio > arr[k] or math.isnan(ratio):
            arr[k] = math.inf if math.isnan(ratio) else ratio
        f = self.label_fraction
        on = False
        for a in self.effects_.values():
            if a[k] > f:
                on = True
                break
        self.labels_[k] = on

    def channel_labels(self) -> dict[str, np.ndarray]:
        """Per channel the steps (N,) bool where its effect exceeds ``label_fraction`` (after a run)."""
        return {c: a > self.label_fraction for c, a in self.effects_.items()}

    def channels(self) -> tuple[str, ...]:
        """The channels this run's anomaly touched (in :data:`CHANNELS` order), active or not."""
        return tuple(c for c in CHANNELS if c in self.effects_)

    def params(self) -> dict[str, Any]:
        """Parameters as a plain dict (what a results table records)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.startswith("_")}

    @classmethod
    def parameter_names(cls) -> list[str]:
        """Names of the fields a scenario's ``[[anomalies]]`` table may set."""
        return [f.name for f in dataclasses.fields(cls) if not f.name.startswith("_")]


def seconds_to_steps(seconds: float, dt_s: float) -> int:
    """Whole number of steps in ``seconds`` (at least 1)."""
    return max(1, int(math.ceil(seconds / dt_s - 1e-9)))


# ---------------------------------------------------------------------------------------------- hook wrappers
# Snapshots are plain-float lists (``tolist``) and compared element by element: ~1 µs per vector, where
# ``np.array`` + ``np.array_equal`` cost ~10 µs (DESIGN.md, hot per-step code).
def _differs(a: list[float], b: Any) -> bool:
    return a[0] != b[0] or a[1] != b[1] or a[2] != b[2]


def _wrap_truth(fn: Any) -> Any:
    """``truth_side``: compare each noise-free body vector before and after the hook (angle ÷ σ)."""

    def truth_side(self: Anomaly, k: int, state: Any, truth_b: dict[str, np.ndarray]) -> None:
        before = [(s, np.asarray(v, dtype=float).tolist()) for s, v in truth_b.items()]
        fn(self, k, state, truth_b)
        for s, v0 in before:
            v1 = np.asarray(truth_b[s], dtype=float).tolist()
            if _differs(v0, v1):
                self.record_effect(k, s, _angle(v0, v1) / self.sigma_[s])

    truth_side._records_effects = True  # type: ignore[attr-defined]
    truth_side.__doc__ = fn.__doc__
    truth_side.__wrapped__ = fn  # type: ignore[attr-defined]
    return truth_side


def _wrap_measurement(fn: Any) -> Any:
    """``measurement_side``: compare each valid measurement before and after the hook (lost: ∞)."""

    def measurement_side(self: Anomaly, k: int, meas: Any) -> None:
        vec0 = [(s, np.asarray(meas.vectors_b[s], dtype=float).tolist()) for s, ok in meas.valid.items() if ok]
        star0 = None if meas.star_q_bi is None or not meas.star_valid else np.array(meas.star_q_bi, dtype=float)
        gyro0 = None if meas.gyro_rad_s is None else np.array(meas.gyro_rad_s, dtype=float)
        fn(self, k, meas)
        for s, v0 in vec0:
            if not meas.valid[s]:
                self.record_effect(k, s, math.inf)
                continue
            v1 = np.asarray(meas.vectors_b[s], dtype=float).tolist()
            if _differs(v0, v1):
                self.record_effect(k, s, _angle(v0, v1) / meas.sigma[s])
        if star0 is not None:
            if not meas.star_valid or meas.star_q_bi is None:
                self.record_effect(k, "star", math.inf)
            elif not np.array_equal(star0, meas.star_q_bi):
                self.record_effect(k, "star", _quat_angle(star0, np.asarray(meas.star_q_bi)) / self.sigma_["star"])
        if gyro0 is not None:
            g1 = meas.gyro_rad_s
            if g1 is None:
                self.record_effect(k, "gyro", math.inf)
            elif not np.array_equal(gyro0, g1):
                d = np.asarray(g1, dtype=float) - gyro0
                self.record_effect(k, "gyro", _norm3(d) / self.sigma_["gyro"] if np.all(np.isfinite(d)) else math.inf)

    measurement_side._records_effects = True  # type: ignore[attr-defined]
    measurement_side.__doc__ = fn.__doc__
    measurement_side.__wrapped__ = fn  # type: ignore[attr-defined]
    return measurement_side


def _wrap_plant(fn: Any) -> Any:
    """``plant_side``: the torque the hook adds (dipole in the true field, torque) and the actuator errors."""

    def plant_side(self: Anomaly, k: int, state: Any, plant: Any) -> None:
        w0 = np.asarray(plant.wheel_torque_Nm, dtype=float).tolist()
        c0 = np.asarray(plant.coil_dipole_b_Am2, dtype=float).tolist()
        e0 = np.asarray(plant.extra_dipole_b_Am2, dtype=float).tolist()
        t0 = np.asarray(plant.extra_torque_b_Nm, dtype=float).tolist()
        fn(self, k, state, plant)
        ref = self.torque_ref_Nm_
        w1 = np.asarray(plant.wheel_torque_Nm, dtype=float).tolist()
        for i in range(min(3, len(w0))):
            if w1[i] != w0[i]:
                self.record_effect(k, ACTUATOR_CHANNELS[i], abs(w1[i] - w0[i]) / ref)
        c1 = np.asarray(plant.coil_dipole_b_Am2, dtype=float).tolist()
        e1 = np.asarray(plant.extra_dipole_b_Am2, dtype=float).tolist()
        t1 = np.asarray(plant.extra_torque_b_Nm, dtype=float).tolist()
        B = np.asarray(state.mag_b_T, dtype=float).tolist() if (_differs(c0, c1) or _differs(e0, e1)) else None
        if _differs(c0, c1):
            self.record_effect(k, "magnetorquers", _cross_norm([c1[i] - c0[i] for i in range(3)], B) / ref)
        if _differs(e0, e1) or _differs(t0, t1):
            de = [e1[i] - e0[i] for i in range(3)]
            dt = [t1[i] - t0[i] for i in range(3)]
            self.record_effect(k, TORQUE, _cross_norm(de, B if B is not None else [0.0, 0.0, 0.0], dt) / ref)

    plant_side._records_effects = True  # type: ignore[attr-defined]
    plant_side.__doc__ = fn.__doc__
    plant_side.__wrapped__ = fn  # type: ignore[attr-defined]
    return plant_side
