"""Attitude estimators behind one interface (:class:`testbed.interfaces.Estimator`), and their registry.

``ESTIMATORS`` maps a name to a zero-argument factory or a ``(class, kwargs)`` pair; :func:`make` builds a
fresh instance (sklearn style: ``__init__`` stores the configuration, ``reset`` validates it, running state
ends in ``_``; ``get_params()`` / :func:`clone`). ``tests/test_common.py`` runs the contract checks on every
entry; ``docs/plugging-in.md`` shows how to add one.

========================  ============================================================================
name                      what it is
========================  ============================================================================
``ekf-thesis``            the thesis's 7-state additive EKF on filterpy, thesis tuning (P0 = I, R = 0.5 I)
``ekf-matched``           the same filter with R from the sensors' σ and Q from the MEKF's noise model
``mekf``                  multiplicative EKF, error state [δθ, δω] (dynamics form; gyro form with a gyro)
``mekf-gm``               the MEKF with a Gauss–Markov disturbance-torque state ([δθ, δω, δτ])
``mekf-huber``            the MEKF with Huber IRLS measurement updates (robust weights published)
``mekf-cauchy``           the MEKF with Cauchy IRLS measurement updates
``mekf-adaptive``         the MEKF with an adaptive torque-noise PSD (innovation covariance matching)
``fg-l2``                 GTSAM sliding-window factor graph (iSAM2, lag 20 s), L2 measurement factors
``fg-huber``              the factor graph with Huber measurement factors
``fg-cauchy``             the factor graph with Cauchy measurement factors
``fg-gnc``                the factor graph with graduated non-convexity (TLS surrogate) on the window
``fg-batch-huber``        the factor graph on GTSAM's batch fixed-lag smoother (LM, full reweighting), Huber
========================  ============================================================================

The robust ones (``MONITORED``) run inside :class:`~estimators.monitor.Monitored` (lock-out / divergence
monitor with Wahba-snapshot re-initialisation); ``<name>+mon`` is the monitored twin of each L2 estimator
(``MONITORED_TWINS``).

``run(telemetry, estimator)`` (:mod:`estimators.run`) replays telemetry through one and returns an
:class:`EstimateHistory`. The GTSAM ``Rot3`` conversion lives in :mod:`estimators.rot3` (not imported here).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from estimators._base import UPDATE_ORDER, EstimatorBase, clone, usable_directions
from estimators._kernels import direction_nis
from estimators.adaptive_mekf import AdaptiveMEKF
from estimators.mekf import MEKF
from estimators.robust_mekf import RobustMEKF
from estimators.run import EstimateHistory, run
from estimators.thesis_ekf import ThesisEKF

__all__ = [
    "ESTIMATORS",
    "MEKF",
    "MONITORED",
    "MONITORED_TWINS",
    "UPDATE_ORDER",
    "AdaptiveMEKF",
    "EstimateHistory",
    "EstimatorBase",
    "Monitored",
    "RobustMEKF",
    "ThesisEKF",
    "clone",
    "direction_nis",
    "make",
    "register",
    "run",
    "usable_directions",
]

Factory = Callable[[], Any] | tuple[type, dict[str, Any]]

ESTIMATORS: dict[str, Factory] = {
    "ekf-thesis": (ThesisEKF, {"tuning": "thesis"}),
    "ekf-matched": (ThesisEKF, {"tuning": "matched"}),
    "mekf": (MEKF, {}),
    # Gauss–Markov disturbance torque: σ = 2e-7 N·m per axis, τ_c = 500 s (the aerodynamic torque's RMS and
    # 1/e correlation time over the thesis orbit), white floor 1e-17 N²·m²·s (docs/estimators.md)
    "mekf-gm": (MEKF, {"disturbance_tau_s": 500.0, "disturbance_sigma_Nm": 2e-7, "torque_psd_Nm2s": 1e-17}),
    "mekf-huber": (RobustMEKF, {"loss": "huber"}),
    "mekf-cauchy": (RobustMEKF, {"loss": "cauchy"}),
    # innovation-based covariance matching of the torque-noise PSD (Mehra 1970; Sage–Husa forgetting factor)
    "mekf-adaptive": (AdaptiveMEKF, {}),
}

from estimators.factor_graph import FACTOR_GRAPH_CONFIGS  # noqa: E402 - after the filters it builds on

ESTIMATORS.update(FACTOR_GRAPH_CONFIGS)

from estimators.monitor import Monitored  # noqa: E402 - wraps the estimators above

# The robust estimators and every factor graph run inside the lock-out / divergence monitor by default
# (docs/estimators.md, "Monitor"): a robust cost that has diverged rejects every correct measurement, and an L2
# sliding window caught in the wrong basin spins up until GTSAM fails; only a snapshot re-initialisation brings
# them back. ``make(name).estimator`` is the unmonitored estimator.
MONITORED: tuple[str, ...] = ("mekf-huber", "mekf-cauchy", "fg-l2", "fg-huber", "fg-cauchy", "fg-gnc",
                              "fg-batch-huber")


def _monitored(factory: Factory) -> Callable[[], Monitored]:
    def make_monitored() -> Monitored:
        if isinstance(factory, tuple):
            return Monitored(factory[0](**factory[1]))
        return Monitored(factory())
    return make_monitored


for _name in MONITORED:
    ESTIMATORS[_name] = _monitored(ESTIMATORS[_name])

# Monitored twins of the L2 estimators (``<name>+mon``); the bare names stay the unmonitored references (the
# thesis reproduction, the FDIR feature estimator ``mekf``).
MONITORED_TWINS: tuple[str, ...] = ("ekf-thesis", "ekf-matched", "mekf", "mekf-gm", "mekf-adaptive")
for _name in MONITORED_TWINS:
    ESTIMATORS[_name + "+mon"] = _monitored(ESTIMATORS[_name])


def register(name: str, factory: Factory, replace: bool = False) -> None:
    """Add an estimator to :data:`ESTIMATORS` (``ValueError`` if the name is taken and not ``replace``)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"name: must be a non-empty string, got {name!r}")
    if name in ESTIMATORS and not replace:
        raise ValueError(f"{name}: already registered (pass replace=True to change it)")
    if not (callable(factory) or (isinstance(factory, tuple) and len(factory) == 2 and callable(factory[0])
                                  and isinstance(factory[1], dict))):
        raise ValueError(f"{name}: factory must be a callable or a (class, kwargs) pair, got {factory!r}")
    ESTIMATORS[name] = factory


def make(name: str, **overrides: Any) -> Any:
    """A fresh instance of the registered estimator ``name`` (keyword ``overrides`` change its config)."""
    if name not in ESTIMATORS:
        raise ValueError(f"{name}: unknown estimator (known: {', '.join(sorted(ESTIMATORS))})")
    factory = ESTIMATORS[name]
    if isinstance(factory, tuple):
        cls, kwargs = factory
        return cls(**{**kwargs, **overrides})
    est = factory()
    if overrides:
        est.set_params(**overrides)
    return est
