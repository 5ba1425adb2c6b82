"""The anomaly registry and the scenario-file form (``[[anomalies]]`` tables: ``name`` + parameters)."""

from __future__ import annotations

import typing
from typing import Any

from anomalies.base import Anomaly, AnomalyError
from anomalies.generic import (
    Bias,
    BitFlip,
    Drift,
    Dropout,
    InvertedPolarity,
    NoiseIncrease,
    Scale,
    SignFlip,
    Spikes,
    Stuck,
    ZeroBitInsertion,
)
from anomalies.physical import MoonOnHorizon, PanelDipole, Reflection
from anomalies.wheels import WheelFailure, WheelOscillation, WheelRamp
from testbed.plugins import GROUPS, Registry, load_entry_points
from testbed.scenario import AnomalySpec, Scenario

__all__ = ["ANOMALIES", "from_scenario", "from_spec", "make"]

ANOMALIES: dict[str, type[Anomaly]] = {
    cls.name: cls
    for cls in (
        Reflection, MoonOnHorizon, PanelDipole, WheelFailure, WheelRamp, WheelOscillation,
        Bias, Drift, NoiseIncrease, Stuck, Dropout, Scale, Spikes, BitFlip, SignFlip, ZeroBitInsertion,
        InvertedPolarity,
    )
}
# installed packages add anomalies through entry points (testbed.plugins), loaded on the registry's first use:
# ``ANOMALIES[cls.name] = cls`` in the module (or callable) an entry point of this group names
ENTRY_POINT_GROUP = GROUPS["anomalies"]
ANOMALIES = Registry(ANOMALIES, loader=lambda: load_entry_points(ENTRY_POINT_GROUP), group=ENTRY_POINT_GROUP)


def _coerce(cls: type[Anomaly], key: str, value: Any) -> Any:
    hint = typing.get_type_hints(cls)[key]
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    wants_tuple = origin is tuple or any(typing.get_origin(a) is tuple for a in args)
    if wants_tuple and isinstance(value, list | tuple):
        return tuple(value)
    return value


def make(name: str, **params: Any) -> Anomaly:
    """An anomaly of registry ``name`` with ``params``; unknown names or parameters raise :class:`AnomalyError`."""
    if name not in ANOMALIES:
        raise AnomalyError(f"anomalies.name: unknown anomaly {name!r} (known: {', '.join(sorted(ANOMALIES))})")
    cls = ANOMALIES[name]
    known = cls.parameter_names()
    for key in params:
        if key not in known:
            raise AnomalyError(f"{name}.{key}: unknown parameter (known: {', '.join(known)})")
    return cls(**{k: _coerce(cls, k, v) for k, v in params.items()})


def from_spec(spec: AnomalySpec) -> Anomaly:
    """The anomaly a scenario's ``[[anomalies]]`` table describes."""
    return make(spec.name, **spec.as_dict())


def from_scenario(scenario: Scenario) -> list[Anomaly]:
    """All anomalies of a scenario; label names made unique (``bias``, ``bias_2``, …) if they repeat."""
    out = [from_spec(s) for s in scenario.anomalies]
    seen: dict[str, int] = {}
    for a in out:
        n = seen.get(a.label, 0) + 1
        seen[a.label] = n
        if n > 1:
            a.label = f"{a.label}_{n}"
    return out


