"""The anomaly base class and its schedule.

An anomaly is a dataclass: its fields are its parameters (validated in ``__post_init__``, each error naming
the field), plus a target and a schedule. The simulator calls its hooks (see
:class:`testbed.interfaces.AnomalyHook`) and reads ``active(k)``, the ground-truth label of each step:

* generic faults are active while scheduled *and* while they change what the onboard software receives
  (a bias on a sun sensor in eclipse changes nothing, so it is not labelled there);
* physical anomalies are active only while their physical condition holds (thesis convention): the
  reflection reaches the sensor, the moon overlaps the limb, the panels are lit, the wheel is commanded.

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

__all__ = ["Anomaly", "AnomalyError"]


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

    target: str = ""
    onset_s: float = 0.0
    duration_s: float | None = None
    on_s: float | None = None
    off_s: float | None = None
    duty_probability: float | None = None
    label: str = ""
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
        self._state = {}
        self.setup(context)

    def setup(self, context: Any) -> None:
        """Subclass hook called at the end of :meth:`bind` (precompute what the run needs)."""

    def active(self, k: int) -> bool:
        """Ground-truth label of step ``k``."""
        return bool(self.labels_[k])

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
