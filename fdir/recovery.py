"""Recovery policies: per step, which measurements the estimator gets and whether it is re-initialised.

A policy never touches the telemetry: it returns a *copy* of the step's :class:`~testbed.interfaces.Measurements`
with the excluded sensors' ``valid`` flags cleared (an estimator then simply does not use them; for a factor
graph the factor is not added), and a copy of the :class:`~testbed.interfaces.Controls` with an isolated
actuator's contribution removed. The methods follow the thesis author's implementation (SCENARIO.md
"Recovery methods"), generalised to every estimator of the registry:

===============  ===========================================================================================
policy           per step, after detection (``detected``) and isolation (``target``)
===============  ===========================================================================================
``none``         pass everything through (no FDIR action)
``ignore``       exclude the isolated direction sensor (``sun_both``: both sun sensors) from this step; an
                 isolated wheel is modelled as giving no torque (its component of ``ctrl.wheel_torque_b`` is
                 zeroed); isolated magnetorquers likewise (``ctrl.dipole_b`` zeroed)
``combination``  ignore, and re-initialise the estimator at every ``every``-th change (20) of the isolated
                 target
``reset``        ignore, and re-initialise the estimator whenever the isolated target changes
``top2``         on detection, score each valid direction sensor by ``mean((A_est v_o − v_meas)⁴)`` with the
                 previous estimate's attitude and drop the worst until ``keep`` (2) remain
``inflate``      the ``torque`` channel's recovery: while ``torque`` is in the isolated channel set (and for
                 ``hold_s`` after), publish a *fallback* estimator's estimate — by default a clone of the
                 pipeline's estimator with its white torque-noise PSD ×``scale`` (process-noise inflation),
                 or a given one (e.g. the disturbance-state ``mekf-gm`` or the adaptive ``mekf-adaptive``);
                 every other channel of the set is ignored as by ``ignore``
===============  ===========================================================================================

*Channel sets.* The isolated target is a channel set's class name (:mod:`fdir.labels`: ``"mag"``,
``"torque"``, ``"mag+torque"``, legacy ``"sun_both"``). A policy excludes every sensor channel of the set and
models every actuator channel as dead; the ``torque`` channel is never an exclusion (no sensor is to blame for
an unmodelled torque): only ``inflate`` acts on it.

*Process-noise inflation* (``inflate``). An unmodelled torque τ_u that the filter's white torque noise (PSD q,
per axis) does not cover biases the rate and then the attitude; covering a torque of RMS σ_u per axis over
the filter memory T_f needs q ≈ σ_u² T_f (:func:`estimators.mekf.torque_psd_for`), so a torque c times the
modelled level needs the PSD scaled by ≈ c². The default ``scale = 100`` covers up to 10× the modelled
disturbance (2e-6 N·m per axis for the thesis tuning; the panel dipole of the thesis preset: median 4.7 τ_ref,
at most 11 τ_ref over an orbit).
The fallback runs on the same (policy-edited) measurements every step, so it is converged when it is switched
in (a bank of two filters: Maybeck, *Stochastic models, estimation and control* vol. 2, 1982, §10.8, multiple
model adaptive estimation with hard switching); when the torque mode ends, the main estimator is
re-initialised from the fallback's estimate and covariance (``resync``), so the unmodelled torque it
integrated meanwhile does not come back.

*Change of the isolated target*: the isolated target of a step (``None`` when nothing is detected or isolated)
differs from the previous step's, so an isolation episode starts and ends with a change. *Re-initialise*: the
estimator is reset to the previous step's estimate (``q_bo``, ``ω``) with covariance ``P_reset`` — the
pipeline's initial ``P0`` by default (thesis: ``P = I``; ``P0="identity"`` gives the thesis's ``I``).
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from sklearn.base import BaseEstimator

from fdir.labels import TORQUE, channel_set
from testbed.interfaces import DIRECTION_SENSORS, Controls, Estimate, Measurements

__all__ = [
    "WHEELS",
    "Combination",
    "Ignore",
    "Inflate",
    "NoRecovery",
    "RecoveryAction",
    "RecoveryPolicy",
    "Reset",
    "Top2",
    "exclude_sensors",
    "exclusion_of",
    "remove_wheel",
]

WHEELS: tuple[str, ...] = ("wheel_x", "wheel_y", "wheel_z")


@dataclass(slots=True)
class RecoveryAction:
    """What a policy decided for one step.

    Attributes
    ----------
    meas : Measurements
        What the estimator gets (the original object when nothing is excluded, else an edited copy).
    ctrl : Controls
        The controls the estimator models (original or an edited copy).
    reset : bool
        Re-initialise the estimator before this step.
    excluded : tuple of str
        Sensors and actuators removed this step.
    fallback : bool
        Publish the policy's fallback estimator (:meth:`RecoveryPolicy.make_fallback`) this step.
    """

    meas: Measurements
    ctrl: Controls
    reset: bool = False
    excluded: tuple[str, ...] = ()
    fallback: bool = False


def exclusion_of(target: str | None) -> tuple[str, ...]:
    """Sensors/actuators an isolated channel set removes (``"mag+torque"`` → ``("mag",)``, ``sun_both`` → both
    sun sensors); the ``torque`` channel removes nothing."""
    return tuple(c for c in channel_set(target) if c != TORQUE)


def exclude_sensors(meas: Measurements, names: tuple[str, ...]) -> Measurements:
    """A copy of ``meas`` whose ``valid`` flags of ``names`` are False (vectors and everything else shared)."""
    valid = dict(meas.valid)
    for n in names:
        if n in valid:
            valid[n] = False
    return dataclasses.replace(meas, valid=valid)


def remove_wheel(ctrl: Controls, index: int, wheel_axes_b: np.ndarray) -> Controls:
    """A copy of ``ctrl`` without wheel ``index``'s torque: per-wheel torques ``τ = pinv(Wᵀ) N_w`` (W the
    (n_w, 3) spin axes), that wheel's set to 0, back to body ``N_w' = Wᵀ τ``."""
    W = np.asarray(wheel_axes_b, dtype=float)
    if not 0 <= index < len(W):
        raise ValueError(f"remove_wheel: wheel {index} of {len(W)}")
    tau = np.linalg.pinv(W.T) @ np.asarray(ctrl.wheel_torque_b, dtype=float)
    tau[index] = 0.0
    return Controls(W.T @ tau, ctrl.dipole_b, ctrl.wheel_h_b)


class RecoveryPolicy(BaseEstimator, abc.ABC):
    """Base class: ``reset(P0, wheel_axes_b)`` before a run, ``apply(...)`` every step."""

    name: ClassVar[str] = "policy"

    def reset(self, P0: np.ndarray | None = None, wheel_axes_b: np.ndarray | None = None) -> None:
        """Start a run. ``P0`` (6, 6): the estimator's initial covariance; ``wheel_axes_b`` (n_w, 3)."""
        self.P0_ = None if P0 is None else np.asarray(P0, dtype=float)
        self.wheel_axes_b_ = np.eye(3) if wheel_axes_b is None else np.asarray(wheel_axes_b, dtype=float)
        self.prev_target_: str | None = None
        self.changes_ = 0

    def reset_covariance(self) -> np.ndarray:
        """``P_reset`` (6, 6) of a re-initialisation (see the module docstring)."""
        p = getattr(self, "P0", "initial")
        if isinstance(p, str):
            if p == "identity":
                return np.eye(6)
            if p == "initial":
                if self.P0_ is None:
                    raise RuntimeError(f"{type(self).__name__}: no initial P0 was given to reset()")
                return self.P0_
            raise ValueError(f"{type(self).__name__}.P0: 'initial', 'identity' or a 6x6 array, got {p!r}")
        P = np.asarray(p, dtype=float)
        if P.shape != (6, 6):
            raise ValueError(f"{type(self).__name__}.P0: must have shape (6, 6), got {P.shape}")
        return P

    def make_fallback(self, estimator: Any) -> Any:
        """The estimator the pipeline runs beside ``estimator`` for this policy (None: none), built at reset."""
        return None

    def _ignore(self, meas: Measurements, ctrl: Controls, target: str | None) -> RecoveryAction:
        names = exclusion_of(target)
        if not names:
            return RecoveryAction(meas, ctrl)
        sensors = tuple(n for n in names if n in DIRECTION_SENSORS)
        m = exclude_sensors(meas, sensors) if sensors else meas
        c = ctrl
        for n in names:
            if n in WHEELS:
                i = WHEELS.index(n)
                if i < len(self.wheel_axes_b_):
                    c = remove_wheel(c, i, self.wheel_axes_b_)
            elif n == "magnetorquers":
                c = Controls(c.wheel_torque_b, np.zeros(3), c.wheel_h_b)
        return RecoveryAction(m, c, False, names)

    def _changed(self, target: str | None) -> bool:
        ch = target != self.prev_target_
        self.prev_target_ = target
        if ch:
            self.changes_ += 1
        return ch

    @abc.abstractmethod
    def apply(self, k: int, meas: Measurements, ctrl: Controls, detected: bool, target: str | None,
              prev: Estimate | None) -> RecoveryAction:
        """The action of step ``k`` (``target`` None when nothing is isolated)."""


class NoRecovery(RecoveryPolicy):
    """Pass everything through."""

    name: ClassVar[str] = "none"

    def apply(self, k: int, meas: Measurements, ctrl: Controls, detected: bool, target: str | None,
              prev: Estimate | None) -> RecoveryAction:
        return RecoveryAction(meas, ctrl)


class Ignore(RecoveryPolicy):
    """Exclude the isolated sensor (or model the isolated actuator as dead) for the step."""

    name: ClassVar[str] = "ignore"

    def apply(self, k: int, meas: Measurements, ctrl: Controls, detected: bool, target: str | None,
              prev: Estimate | None) -> RecoveryAction:
        return self._ignore(meas, ctrl, target if detected else None)


class Reset(RecoveryPolicy):
    """Ignore, and re-initialise whenever the isolated target changes.

    Parameters
    ----------
    P0 : {"initial", "identity"} or array (6, 6)
        Covariance of the re-initialisation (default the pipeline's initial P0).
    """

    name: ClassVar[str] = "reset"

    def __init__(self, P0: Any = "initial") -> None:
        self.P0 = P0

    def apply(self, k: int, meas: Measurements, ctrl: Controls, detected: bool, target: str | None,
              prev: Estimate | None) -> RecoveryAction:
        t = target if detected else None
        act = self._ignore(meas, ctrl, t)
        act.reset = self._changed(t) and prev is not None
        return act


class Combination(RecoveryPolicy):
    """Ignore, and re-initialise at every ``every``-th change of the isolated target.

    Parameters
    ----------
    every : int
        Changes between re-initialisations (author: 20).
    P0 : as :class:`Reset`.
    """

    name: ClassVar[str] = "combination"

    def __init__(self, every: int = 20, P0: Any = "initial") -> None:
        self.every = every
        self.P0 = P0

    def apply(self, k: int, meas: Measurements, ctrl: Controls, detected: bool, target: str | None,
              prev: Estimate | None) -> RecoveryAction:
        if not (isinstance(self.every, int) and self.every >= 1):
            raise ValueError(f"Combination.every: must be an integer >= 1, got {self.every!r}")
        t = target if detected else None
        act = self._ignore(meas, ctrl, t)
        act.reset = self._changed(t) and self.changes_ % self.every == 0 and prev is not None
        return act


class Top2(RecoveryPolicy):
    """On detection, drop the direction sensors with the largest ``mean((A_est v_o − v_meas)⁴)`` until ``keep``
    remain (needs no isolation).

    Parameters
    ----------
    keep : int
        Sensors kept (author: 2).
    on_detection : bool
        Only on detected steps (False: every step).
    """

    name: ClassVar[str] = "top2"

    def __init__(self, keep: int = 2, on_detection: bool = True) -> None:
        self.keep = keep
        self.on_detection = on_detection

    def scores(self, meas: Measurements, prev: Estimate) -> dict[str, float]:
        """Fourth-power residual score of each valid direction sensor against ``prev``'s attitude."""
        from testbed.kernels import dcm_from_quat

        A = dcm_from_quat(np.asarray(prev.q_bo, dtype=float))
        out = {}
        for s in meas.valid_directions():
            v = np.asarray(meas.vectors_b[s], dtype=float)
            if not np.all(np.isfinite(v)):
                continue
            d = A @ np.asarray(meas.refs_o[s], dtype=float) - v
            out[s] = float(np.mean(d**4))
        return out

    def apply(self, k: int, meas: Measurements, ctrl: Controls, detected: bool, target: str | None,
              prev: Estimate | None) -> RecoveryAction:
        if prev is None or (self.on_detection and not detected):
            return RecoveryAction(meas, ctrl)
        sc = self.scores(meas, prev)
        n_drop = len(sc) - int(self.keep)
        if n_drop <= 0:
            return RecoveryAction(meas, ctrl)
        worst = tuple(sorted(sc, key=lambda s: (-sc[s], s))[:n_drop])
        return RecoveryAction(exclude_sensors(meas, worst), ctrl, False, worst)


class Inflate(RecoveryPolicy):
    """The ``torque`` channel's recovery: a process-noise-inflated (or given) fallback estimator while ``torque``
    is isolated; other channels ignored (module docstring, "Process-noise inflation").

    Parameters
    ----------
    scale : float
        Factor (> 1) on the main estimator's ``torque_psd_Nm2s`` for the default fallback.
    hold_s : float
        The torque mode lasts this long (s) after the last step with ``torque`` isolated (bridges a detector's
        gaps; 0: only the flagged steps).
    fallback : Estimator or None
        The fallback estimator (unfitted, cloned at each reset; an ``inertia_kg_m2`` of None takes the main
        estimator's). None: the main estimator with ``torque_psd_Nm2s × scale``.
    resync : bool
        Re-initialise the main estimator from the fallback's estimate when the torque mode ends.
    """

    name: ClassVar[str] = "inflate"

    def __init__(self, scale: float = 100.0, hold_s: float = 30.0, fallback: Any = None,
                 resync: bool = True) -> None:
        self.scale = scale
        self.hold_s = hold_s
        self.fallback = fallback
        self.resync = resync

    def reset(self, P0: np.ndarray | None = None, wheel_axes_b: np.ndarray | None = None) -> None:
        super().reset(P0, wheel_axes_b)
        if not (isinstance(self.scale, int | float) and np.isfinite(self.scale) and self.scale > 1.0):
            raise ValueError(f"Inflate.scale: must be a finite number > 1, got {self.scale!r}")
        if not (isinstance(self.hold_s, int | float) and np.isfinite(self.hold_s) and self.hold_s >= 0.0):
            raise ValueError(f"Inflate.hold_s: must be a finite number >= 0, got {self.hold_s!r}")
        self.until_t_ = -np.inf

    def make_fallback(self, estimator: Any) -> Any:
        """A clone of ``fallback`` (its inertia filled from ``estimator``), or ``estimator`` with the torque PSD
        × ``scale``; ``ValueError`` if neither applies."""
        from estimators._base import clone

        if self.fallback is not None:
            fb = clone(self.fallback)
            p = fb.get_params() if hasattr(fb, "get_params") else {}
            main = estimator.get_params() if hasattr(estimator, "get_params") else {}
            if "inertia_kg_m2" in p and p["inertia_kg_m2"] is None and main.get("inertia_kg_m2") is not None:
                fb.set_params(inertia_kg_m2=main["inertia_kg_m2"])
            return fb
        params = estimator.get_params() if hasattr(estimator, "get_params") else {}
        if "torque_psd_Nm2s" not in params:
            raise ValueError(f"Inflate.fallback: {type(estimator).__name__} has no torque_psd_Nm2s to inflate; "
                             "give a fallback estimator (e.g. estimators.make('mekf-gm'))")
        fb = clone(estimator)
        fb.set_params(torque_psd_Nm2s=float(params["torque_psd_Nm2s"]) * float(self.scale))
        return fb

    def apply(self, k: int, meas: Measurements, ctrl: Controls, detected: bool, target: str | None,
              prev: Estimate | None) -> RecoveryAction:
        t = target if detected else None
        act = self._ignore(meas, ctrl, t)
        if TORQUE in channel_set(t):
            self.until_t_ = meas.t_s + float(self.hold_s)
        act.fallback = bool(meas.t_s <= self.until_t_)
        return act
