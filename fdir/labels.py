"""Ground-truth labels of a run, per step and per channel, as detectors and isolators are trained and scored on them.

Labels are **effect-based** (:mod:`anomalies.base`): every injected anomaly records, per step, the effect it
had on each *channel* it touched — a sensor output (``sun_fine``, ``sun_coarse``, ``nadir``, ``mag``,
``star``, ``gyro``), the unmodelled-torque channel ``torque``, or an actuator the onboard model uses
(``wheel_x/y/z``, ``magnetorquers``) — as a ratio to that channel's reference level (the sensor's noise σ, or
the modelled disturbance torque τ_ref). The telemetry carries these ratios as ``effect_<label>__<channel>``;
a channel is active where its ratio exceeds the anomaly's ``label_fraction`` (default 1) or a ``fraction``
given here.

A step's **channel set** is the union over the anomalies of the channels active there; a step is anomalous
when the set is non-empty. Its **target class** (the single-target API of the isolators, the dataset's
``target`` column) is the channel set written as one string in the canonical :data:`CHANNELS` order, joined
by ``+`` (``"torque"``, ``"mag+torque"``, ``"sun_fine+sun_coarse"``), ``"nominal"`` for the empty set — the
label-powerset form of a multi-label target (Tsoumakas & Katakis, "Multi-label classification: an overview",
IJDWM 3(3), 2007). :func:`channel_set` reads such a string back (also the legacy ``"sun_both"``).

Telemetry without effect columns (recorded before effect labels, or from outside) falls back to the label
column and its target: the target's channel where the label is set.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from anomalies.base import CHANNELS, TORQUE
from testbed.telemetry import Telemetry

__all__ = ["CHANNELS", "NOMINAL", "SEPARATOR", "TARGET_CLASSES", "TORQUE", "channel_indicator", "channel_set",
           "set_name", "step_channels", "step_labels"]

NOMINAL = "nominal"
#: Joins the channels of a set into one class name.
SEPARATOR = "+"
#: Every single-channel class an isolator may predict, plus nominal (a class may also be a set of these).
TARGET_CLASSES: tuple[str, ...] = (NOMINAL, *CHANNELS)
#: Legacy targets that name several channels.
_LEGACY = {"sun_both": ("sun_fine", "sun_coarse")}
_ORDER = {c: i for i, c in enumerate(CHANNELS)}


def channel_set(target: str | None) -> tuple[str, ...]:
    """The channels a class name (``"mag+torque"``, ``"sun_both"``, ``"nominal"``, None) names, canonical order.

    Names outside :data:`CHANNELS` are kept (after the known ones), so an external target still names itself.
    """
    if target is None:
        return ()
    t = str(target)
    if t in ("", NOMINAL, "none"):
        return ()
    out: list[str] = []
    for part in t.split(SEPARATOR):
        for c in _LEGACY.get(part, (part,)):
            if c and c not in out:
                out.append(c)
    return tuple(sorted(out, key=lambda c: (_ORDER.get(c, len(_ORDER)), c)))


def set_name(channels: Iterable[str]) -> str:
    """The class name of a channel set (canonical order, ``+``-joined; ``"nominal"`` when empty)."""
    cs = channel_set(SEPARATOR.join(str(c) for c in channels))
    return SEPARATOR.join(cs) if cs else NOMINAL


def channel_indicator(targets: Sequence[str | None], channels: Sequence[str] = CHANNELS) -> np.ndarray:
    """Multi-label indicator (n, C) bool of class names over ``channels`` (default :data:`CHANNELS`)."""
    idx = {c: i for i, c in enumerate(channels)}
    out = np.zeros((len(targets), len(channels)), dtype=bool)
    cache: dict[str | None, tuple[int, ...]] = {}
    for r, t in enumerate(targets):
        if t not in cache:
            cache[t] = tuple(idx[c] for c in channel_set(t) if c in idx)
        out[r, list(cache[t])] = True
    return out


def _anomaly_channels(telemetry: Telemetry, name: str, fraction: float | None) -> dict[str, np.ndarray]:
    """Per channel (N,) bool of one anomaly label: its effect ratios thresholded, or the legacy fallback."""
    info = telemetry.meta.get("labels", {}).get(name, {})
    lab = np.asarray(telemetry[f"label_{name}"], dtype=bool)
    pref = f"effect_{name}__"
    eff = {k[len(pref):]: np.asarray(telemetry[k], dtype=float) for k in telemetry.arrays if k.startswith(pref)}
    if eff:
        f = float(info.get("label_fraction", 1.0)) if fraction is None else float(fraction)
        return {c: r > f for c, r in eff.items()}
    tgt = info.get("target", name)
    cs = channel_set(tgt) or (str(tgt),)  # an empty or unknown target names itself, as before channel labels
    return {c: lab.copy() for c in cs}


def step_channels(telemetry: Telemetry, fraction: float | None = None) -> tuple[np.ndarray, list[str]]:
    """Per step, which channels are active (union over the run's anomalies).

    Parameters
    ----------
    telemetry : Telemetry
    fraction : float or None
        Threshold on the effect ratios (None: each anomaly's own ``label_fraction``).

    Returns
    -------
    active : ndarray (N, C) of bool
    channels : list of str
        The C column names: :data:`CHANNELS`, then any channel outside it a legacy target names.
    """
    per = [_anomaly_channels(telemetry, n, fraction) for n in telemetry.label_names]
    extra = sorted({c for d in per for c in d if c not in _ORDER})
    names = [*CHANNELS, *extra]
    idx = {c: i for i, c in enumerate(names)}
    out = np.zeros((telemetry.n_steps, len(names)), dtype=bool)
    for d in per:
        for c, m in d.items():
            out[:, idx[c]] |= m
    return out, names


def step_labels(telemetry: Telemetry, fraction: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Binary label, target class (the channel set's name) and anomaly name of every step.

    Parameters
    ----------
    telemetry : Telemetry
    fraction : float or None
        As :func:`step_channels`.

    Returns
    -------
    anomalous : ndarray (N,) of bool
        Some channel is active.
    target : ndarray (N,) of object (str)
        The active channel set's class name (``"torque"``, ``"mag+torque"``, …), ``"nominal"`` where none.
    anomaly : ndarray (N,) of object (str)
        Label name of the first anomaly (telemetry label order) active at the step (``"nominal"`` where none).
    """
    N = telemetry.n_steps
    active, names = step_channels(telemetry, fraction)
    anomalous = active.any(axis=1)
    target = np.full(N, NOMINAL, dtype=object)
    rows = np.flatnonzero(anomalous)
    if rows.size:
        # one class name per distinct indicator row
        keys, inv = np.unique(active[rows], axis=0, return_inverse=True)
        cls = np.array([SEPARATOR.join(n for n, on in zip(names, key, strict=True) if on) for key in keys],
                       dtype=object)
        target[rows] = cls[np.asarray(inv).reshape(-1)]
    anomaly = np.full(N, NOMINAL, dtype=object)
    seen = np.zeros(N, dtype=bool)
    for name in telemetry.label_names:
        on = np.zeros(N, dtype=bool)
        for m in _anomaly_channels(telemetry, name, fraction).values():
            on |= m
        new = on & ~seen
        anomaly[new] = name
        seen |= on
    return anomalous, target, anomaly
