"""The anomaly registry and the scenario-file form (``[[anomalies]]`` tables: ``name`` + parameters)."""

from __future__ import annotations

import types
import typing
from typing import Any

from anomalies.albedo import BrightAlbedo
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
from testbed.scenario import AnomalySpec, Scenario, ScenarioError, register_anomaly_validator

__all__ = ["ANOMALIES", "check_params", "from_scenario", "from_spec", "geometric", "make", "size_parameter",
           "validate_spec"]

ANOMALIES: dict[str, type[Anomaly]] = {
    cls.name: cls
    for cls in (
        Reflection, MoonOnHorizon, PanelDipole, WheelFailure, WheelRamp, WheelOscillation,
        Bias, Drift, NoiseIncrease, Stuck, Dropout, Scale, Spikes, BitFlip, SignFlip, ZeroBitInsertion,
        InvertedPolarity, BrightAlbedo,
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


def _type_error(hint: Any, value: Any) -> str | None:
    """Why ``value`` does not fit the field type ``hint`` (``None`` if it does). TOML gives int, float, bool,
    str and lists; ints are accepted for floats, bools never for numbers."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return None
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        reasons = [_type_error(a, value) for a in args if a is not type(None)]
        return None if any(r is None for r in reasons) else " or ".join(r for r in reasons if r)
    if origin is typing.Literal:
        return None if value in args else f"must be one of {list(args)}, got {value!r}"
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return f"must be an array, got {value!r}"
        if len(args) == 2 and args[1] is Ellipsis:
            elems = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                return f"must have {len(args)} elements, got {len(value)}"
            elems = list(args)
        for i, (a, v) in enumerate(zip(elems, value, strict=True)):
            r = _type_error(a, v)
            if r:
                return f"element {i} {r}"
        return None
    if hint is float:
        return None if isinstance(value, int | float) and not isinstance(value, bool) else \
            f"must be a number, got {value!r}"
    if hint is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else \
            f"must be an integer, got {value!r}"
    if hint is bool:
        return None if isinstance(value, bool) else f"must be true or false, got {value!r}"
    if hint is str:
        return None if isinstance(value, str) else f"must be a string, got {value!r}"
    return None


def check_params(name: str, params: dict[str, Any]) -> None:
    """:class:`AnomalyError` naming the field (``bias.magnitude``) if ``name`` is not registered, a parameter
    is unknown, or a value has the wrong type (ranges are checked by the anomaly's own ``__post_init__``)."""
    if name not in ANOMALIES:
        raise AnomalyError(f"anomalies.name: unknown anomaly {name!r} (known: {', '.join(sorted(ANOMALIES))})")
    cls = ANOMALIES[name]
    known = cls.parameter_names()
    hints = typing.get_type_hints(cls)
    for key, value in params.items():
        if key not in known:
            raise AnomalyError(f"{name}.{key}: unknown parameter (known: {', '.join(known)})")
        why = _type_error(hints[key], value)
        if why:
            raise AnomalyError(f"{name}.{key}: {why}")


def make(name: str, **params: Any) -> Anomaly:
    """An anomaly of registry ``name`` with ``params``; unknown names or parameters raise :class:`AnomalyError`."""
    check_params(name, params)
    cls = ANOMALIES[name]
    return cls(**{k: _coerce(cls, k, v) for k, v in params.items()})


def from_spec(spec: AnomalySpec) -> Anomaly:
    """The anomaly a scenario's ``[[anomalies]]`` table describes."""
    return make(spec.name, **spec.as_dict())


def validate_spec(spec: AnomalySpec, where: str = "anomalies") -> None:
    """The scenario-load check of one ``[[anomalies]]`` entry: builds the anomaly (name, parameter names,
    types and ranges checked); the :class:`~testbed.scenario.ScenarioError` names ``where`` and the field.
    Installed into :mod:`testbed.scenario` on import of this package."""
    try:
        from_spec(spec)
    except (AnomalyError, ValueError, TypeError) as exc:
        raise ScenarioError(f"{where}: {exc}") from exc


register_anomaly_validator("anomalies.registry", validate_spec)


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




def geometric(name: str) -> bool:
    """Is anomaly ``name`` active where its physical geometry holds (class attribute ``geometric``), so that
    :func:`testbed.dispersions.disperse` leaves its schedule alone?"""
    if name not in ANOMALIES:
        raise AnomalyError(f"anomalies.name: unknown anomaly {name!r} (known: {', '.join(sorted(ANOMALIES))})")
    return bool(getattr(ANOMALIES[name], "geometric", False))


def size_parameter(name: str) -> tuple[str, float] | None:
    """The size parameter of anomaly ``name`` and its default, for ``dispersions.anomaly_size_scale``
    (:func:`testbed.dispersions.disperse`); ``None`` for an anomaly without one (e.g. stuck, dropout)."""
    if name not in ANOMALIES:
        raise AnomalyError(f"anomalies.name: unknown anomaly {name!r} (known: {', '.join(sorted(ANOMALIES))})")
    cls = ANOMALIES[name]
    key = cls.size_parameter
    if key is None:
        return None
    import dataclasses

    default = {f.name: f.default for f in dataclasses.fields(cls)}[key]
    return key, float(default)
