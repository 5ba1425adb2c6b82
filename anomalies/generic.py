"""Generic faults (the set the thesis contrasts with its practical anomalies), on any direction sensor.

They act on the noisy measurement (``measurement_side``), in the body frame, on unit vectors:

=================  =========================================================================================
name               effect on the measured unit vector ``m`` (renormalised afterwards)
=================  =========================================================================================
``bias``           ``m + b`` with a constant body vector ``b`` (``magnitude``, ``direction_b`` or seeded)
``drift``          ``m + r (t − t_onset + dt) d``: a bias growing at ``rate_per_s``
``noise``          extra white noise so that the total σ is ``factor``·σ
``stuck``          the last valid value before the onset, repeated while the sensor would be valid
``dropout``        no measurement (valid = False)
``scale``          ``diag(scale) m`` (per-axis scale-factor error)
``spikes``         on a seeded fraction ``event_probability`` of steps, ``m`` rotated by ``angle_deg``
``bit_flip``       data link: one random bit of one component's 16-bit word flipped (``event_probability``)
``sign_flip``      data link: one random component negated (``event_probability``)
``zero_bit``       data link: a zero bit inserted at a random position of one component's 16-bit word
=================  =========================================================================================

The data-link faults quantise each component to a signed 16-bit word (full scale ±1) as a telemetry
frame would, corrupt it, and decode it. ``inverted_polarity`` (magnetorquer coils) acts on the plant.

Labels (:mod:`anomalies.base`): the target sensor's channel is active on the steps where the corrupted
measurement is more than ``label_fraction`` σ from the one the sensor gave (a lost measurement always
counts), so a bias in eclipse, a flipped low-order bit or the first step of ``stuck`` is not labelled, and
``noise`` is labelled where its extra deviation of that step exceeds the threshold. ``inverted_polarity``
labels ``magnetorquers`` where the coil torque error ``|2 m × B|`` exceeds ``label_fraction`` τ_ref.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from anomalies.base import Anomaly, AnomalyError
from testbed.interfaces import DIRECTION_SENSORS

__all__ = ["Bias", "BitFlip", "Drift", "Dropout", "InvertedPolarity", "NoiseIncrease", "Scale", "SignFlip",
           "Spikes", "Stuck", "ZeroBitInsertion"]

WORD_SCALE = 32767.0


def _unit(v: np.ndarray) -> np.ndarray:
    return v / math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


@dataclass
class SensorFault(Anomaly, abc.ABC):
    """A fault on one direction sensor's measurement (subclasses implement :meth:`corrupt`)."""

    kind: ClassVar[str] = "generic"
    targets: ClassVar[tuple[str, ...]] = DIRECTION_SENSORS
    default_target: ClassVar[str] = "mag"

    def measurement_side(self, k: int, meas: Any) -> None:
        if not self.scheduled_[k]:
            self.observe(k, meas)
            return
        if not meas.valid[self.target]:
            return
        out = self.corrupt(k, np.array(meas.vectors_b[self.target], dtype=float), meas)
        if out is None:
            return
        vec, valid = out
        meas.vectors_b[self.target] = vec
        meas.valid[self.target] = valid

    def observe(self, k: int, meas: Any) -> None:
        """Called on the steps outside the schedule (a fault with memory records what it needs)."""

    @abc.abstractmethod
    def corrupt(self, k: int, m: np.ndarray, meas: Any) -> tuple[np.ndarray, bool] | None:
        """The corrupted (vector, valid) of step ``k``, or ``None`` where this step is left alone."""


@dataclass
class Bias(SensorFault):
    """Constant additive bias ``b`` in body (unit-vector units: 0.05 ≈ 2.9°)."""

    name: ClassVar[str] = "bias"
    size_parameter: ClassVar[str | None] = "magnitude"
    magnitude: float = 0.05
    direction_b: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("magnitude", self.magnitude)
        if self.direction_b is not None:
            self._check_vec3("direction_b", self.direction_b, nonzero=True)

    def setup(self, context: Any) -> None:
        d = _random_unit(self.rng_) if self.direction_b is None else _unit(np.asarray(self.direction_b, float))
        self._state["b"] = self.magnitude * d

    def corrupt(self, k, m, meas):
        return _unit(m + self._state["b"]), True


@dataclass
class Drift(SensorFault):
    """Bias growing linearly from the onset at ``rate_per_s`` (unit-vector units per second)."""

    name: ClassVar[str] = "drift"
    size_parameter: ClassVar[str | None] = "rate_per_s"
    rate_per_s: float = 5e-5
    direction_b: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("rate_per_s", self.rate_per_s)
        if self.direction_b is not None:
            self._check_vec3("direction_b", self.direction_b, nonzero=True)

    def setup(self, context: Any) -> None:
        d = _random_unit(self.rng_) if self.direction_b is None else _unit(np.asarray(self.direction_b, float))
        self._state["d"] = d

    def corrupt(self, k, m, meas):
        t = k * self.dt_s_ - self.onset_s + self.dt_s_  # one step's growth on the first active step
        return _unit(m + self.rate_per_s * t * self._state["d"]), True


@dataclass
class NoiseIncrease(SensorFault):
    """White noise raised to ``factor`` times the sensor's σ (thesis author: ×3–10)."""

    name: ClassVar[str] = "noise"
    size_parameter: ClassVar[str | None] = "factor"
    factor: float = 5.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_finite("factor", self.factor)
        if self.factor <= 1.0:
            raise AnomalyError(f"{self.name}.factor: must be > 1, got {self.factor!r}")

    def setup(self, context: Any) -> None:
        self._state["n"] = self.rng_.standard_normal((self.n_steps_, 3))

    def corrupt(self, k, m, meas):
        extra = meas.sigma[self.target] * math.sqrt(self.factor**2 - 1.0)
        return _unit(m + extra * self._state["n"][k]), True


@dataclass
class Stuck(SensorFault):
    """The sensor repeats its last valid value from before the onset (or its first active value)."""

    name: ClassVar[str] = "stuck"

    def observe(self, k, meas):
        if meas.valid[self.target]:
            self._state["last"] = np.array(meas.vectors_b[self.target], dtype=float)

    def corrupt(self, k, m, meas):
        if "last" not in self._state:  # nothing seen before the onset: freeze the first active value
            self._state["last"] = m.copy()
        return self._state["last"].copy(), True


@dataclass
class Dropout(SensorFault):
    """No measurement while active (flagged invalid)."""

    name: ClassVar[str] = "dropout"

    def corrupt(self, k, m, meas):
        return m, False


@dataclass
class Scale(SensorFault):
    """Per-axis scale-factor error ``diag(scale)`` before renormalisation."""

    name: ClassVar[str] = "scale"
    scale: tuple[float, float, float] = (1.2, 1.0, 1.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_vec3("scale", self.scale, nonzero=True)

    def corrupt(self, k, m, meas):
        return _unit(m * np.asarray(self.scale, dtype=float)), True


@dataclass
class _EventFault(SensorFault, abc.ABC):
    """A fault that strikes single steps with a seeded probability inside the schedule."""

    event_probability: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_probability("event_probability", self.event_probability)

    def setup(self, context: Any) -> None:
        self._state["hit"] = self.rng_.random(self.n_steps_) < self.event_probability
        self._state["u"] = self.rng_.random((self.n_steps_, 3))

    def corrupt(self, k, m, meas):
        if not self._state["hit"][k]:
            return None
        return self.strike(m, self._state["u"][k]), True

    @abc.abstractmethod
    def strike(self, m: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The corrupted unit vector for the step's uniform draws ``u`` (3,)."""


@dataclass
class Spikes(_EventFault):
    """Outliers: on a fraction of steps the vector is rotated by ``angle_deg`` about a random perpendicular axis."""

    name: ClassVar[str] = "spikes"
    size_parameter: ClassVar[str | None] = "angle_deg"
    angle_deg: float = 30.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive("angle_deg", self.angle_deg)

    def strike(self, m, u):
        # a random unit vector perpendicular to m from the step's uniform draws
        a = np.array([u[0] - 0.5, u[1] - 0.5, u[2] - 0.5])
        p = a - (a @ m) * m
        if np.linalg.norm(p) < 1e-9:
            p = np.array([1.0, 0.0, 0.0]) - m[0] * m
        p = _unit(p)
        ang = math.radians(self.angle_deg)
        return _unit(math.cos(ang) * m + math.sin(ang) * p)


def _encode(x: float) -> int:
    return int(round(max(-1.0, min(1.0, x)) * WORD_SCALE)) & 0xFFFF


def _decode(w: int) -> float:
    w &= 0xFFFF
    return (w - 0x10000 if w & 0x8000 else w) / WORD_SCALE


@dataclass
class BitFlip(_EventFault):
    """One random bit of one component's 16-bit telemetry word flipped."""

    name: ClassVar[str] = "bit_flip"

    def strike(self, m, u):
        i = min(2, int(u[0] * 3))
        bit = min(15, int(u[1] * 16))
        out = m.copy()
        out[i] = _decode(_encode(m[i]) ^ (1 << bit))
        return _unit(out) if np.linalg.norm(out) > 0 else m


@dataclass
class SignFlip(_EventFault):
    """One random component's sign flipped on the data link."""

    name: ClassVar[str] = "sign_flip"

    def strike(self, m, u):
        i = min(2, int(u[0] * 3))
        out = m.copy()
        out[i] = -out[i]
        return out


@dataclass
class ZeroBitInsertion(_EventFault):
    """A zero bit inserted at a random position of one component's 16-bit word (higher bits shift up)."""

    name: ClassVar[str] = "zero_bit"

    def strike(self, m, u):
        i = min(2, int(u[0] * 3))
        pos = min(15, int(u[1] * 16))
        w = _encode(m[i])
        low = w & ((1 << pos) - 1)
        w2 = ((w >> pos) << (pos + 1)) | low
        out = m.copy()
        out[i] = _decode(w2)
        return _unit(out) if np.linalg.norm(out) > 0 else m


@dataclass
class InvertedPolarity(Anomaly):
    """Magnetorquer coils wired the wrong way round: the listed coils' dipoles are negated (plant side)."""

    name: ClassVar[str] = "inverted_polarity"
    kind: ClassVar[str] = "generic"
    targets: ClassVar[tuple[str, ...]] = ("magnetorquers",)
    default_target: ClassVar[str] = "magnetorquers"
    coils: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self) -> None:
        super().__post_init__()
        for c in self.coils:
            if not isinstance(c, int) or not 0 <= c <= 2:
                raise AnomalyError(f"{self.name}.coils: coil indices must be 0, 1 or 2, got {self.coils!r}")

    def plant_side(self, k: int, state: Any, plant: Any) -> None:
        if not self.scheduled_[k]:
            return
        d = np.array(plant.coil_dipole_b_Am2, dtype=float)
        if not np.any(d[list(self.coils)]):
            return
        d[list(self.coils)] *= -1.0
        plant.coil_dipole_b_Am2 = d
