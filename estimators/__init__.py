"""Attitude estimators behind one interface (:class:`testbed.interfaces.Estimator`), and their registry.

``ESTIMATORS`` maps a name to a zero-argument factory or a ``(class, kwargs)`` pair; :func:`make` builds a
fresh instance (sklearn style: ``__init__`` stores the configuration, ``reset`` validates it, running state
ends in ``_``; ``get_params()`` / :func:`clone`). The registry fills on first use from the built-ins below and
the ``attitude_fdir_testbed.estimators`` entry points of installed packages; modules named with a study's
``--plugin`` call :func:`register`. ``import estimators`` imports no estimator module (the classes load on first
attribute access), so :data:`BUILTIN_NAMES` / :func:`names` are cheap; filling the registry imports the MEKF family
only, and the thesis EKF (filterpy) and the factor graphs (gtsam) are imported by their first :func:`make`, so a
worker replaying the MEKF never loads them (~58 MB resident, issue 16). ``tests/test_common.py`` (through
:mod:`estimators.check`, also ``python -m estimators.check module:Class``) runs the contract checks on every
entry; ``docs/plugging-in.md`` shows how to add one.

========================  ============================================================================
name                      what it is
========================  ============================================================================
``ekf-thesis``            the thesis's 7-state additive EKF on filterpy, thesis tuning (P0 = I, R = 0.5 I)
``ekf-matched``           the same filter with R from the sensors' σ and Q from the MEKF's noise model
``ekf-author``            the thesis EKF with its author's documented behaviour (reproduces the thesis's figures)
``mekf``                  multiplicative EKF, error state [δθ, δω] (dynamics form; gyro form with a gyro)
``mekf-gm``               the MEKF with a Gauss–Markov disturbance-torque state ([δθ, δω, δτ])
``mekf-huber``            the MEKF with Huber IRLS measurement updates (robust weights published)
``mekf-cauchy``           the MEKF with Cauchy IRLS measurement updates
``mekf-adaptive``         the MEKF with innovation-based covariance matching of the torque noise (Mehra; Sage–Husa)
``<name>+mon``            a monitored twin (:class:`estimators.monitor.Monitored`) of ekf-thesis, ekf-matched, mekf,
                          mekf-gm and mekf-adaptive
``fg-l2``                 GTSAM sliding-window factor graph (iSAM2, lag 20 s), L2 measurement factors
``fg-huber``              the factor graph with Huber measurement factors
``fg-cauchy``             the factor graph with Cauchy measurement factors
``fg-gnc``                the factor graph with graduated non-convexity (TLS surrogate) on the window
``fg-batch-huber``        the factor graph on GTSAM's batch fixed-lag smoother (LM, full reweighting), Huber
========================  ============================================================================

The robust estimators and every factor graph (:data:`MONITORED`) run inside the lock-out / divergence monitor
by default (docs/estimators.md, "Monitor"); ``make(name).estimator`` is the unmonitored estimator.

``run(telemetry, estimator)`` (:mod:`estimators.run`) replays telemetry through one and returns an
:class:`EstimateHistory`. The GTSAM ``Rot3`` conversion lives in :mod:`estimators.rot3` (not imported here).
"""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Callable
from typing import Any

import testbed  # noqa: F401  (first: it points numba's compile cache at this source version)
from testbed.plugins import GROUPS, Registry, load_entry_points

__all__ = [
    "BUILTIN_NAMES",
    "ENTRY_POINT_GROUP",
    "ESTIMATORS",
    "FACTOR_GRAPH_NAMES",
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
    "names",
    "register",
    "run",
    "usable_directions",
]

Factory = Callable[[], Any] | tuple[type, dict[str, Any]]

#: Entry-point group through which installed packages register estimators (``testbed.plugins``).
ENTRY_POINT_GROUP = GROUPS["estimators"]

#: The built-in names, known without importing any estimator module (numba, filterpy, gtsam): ``--help`` lists
#: them. ``tests/test_common.py`` checks that they are exactly the built-in entries of :data:`ESTIMATORS`.
BUILTIN_NAMES = ("ekf-thesis", "ekf-matched", "ekf-author", "mekf", "mekf-gm", "mekf-huber", "mekf-cauchy",
                 "mekf-adaptive", "fg-l2", "fg-huber", "fg-cauchy", "fg-gnc", "fg-batch-huber", "ekf-thesis+mon",
                 "ekf-matched+mon", "mekf+mon", "mekf-gm+mon", "mekf-adaptive+mon")

#: Run inside the lock-out / divergence monitor by default (docs/estimators.md, "Monitor"): a robust cost that has
#: diverged rejects every correct measurement, and an L2 sliding window caught in the wrong basin spins up until
#: GTSAM fails; only a snapshot re-initialisation brings them back.
MONITORED: tuple[str, ...] = ("mekf-huber", "mekf-cauchy", "fg-l2", "fg-huber", "fg-cauchy", "fg-gnc",
                              "fg-batch-huber")
#: Monitored twins ``<name>+mon`` of the L2 estimators; the bare names stay the unmonitored references (the thesis
#: reproduction, the FDIR feature estimator ``mekf``).
MONITORED_TWINS: tuple[str, ...] = ("ekf-thesis", "ekf-matched", "mekf", "mekf-gm", "mekf-adaptive")

# The public classes and functions, imported on first use (so that ``import estimators`` stays cheap).
_LAZY = {
    "UPDATE_ORDER": "estimators._base", "EstimatorBase": "estimators._base", "clone": "estimators._base",
    "usable_directions": "estimators._base", "direction_nis": "estimators._kernels", "MEKF": "estimators.mekf",
    "RobustMEKF": "estimators.robust_mekf", "EstimateHistory": "estimators.run", "run": "estimators.run",
    "ThesisEKF": "estimators.thesis_ekf", "AdaptiveMEKF": "estimators.adaptive_mekf",
    "Monitored": "estimators.monitor",
}


def _monitored(factory: Factory) -> Callable[[], Any]:
    def make_monitored() -> Any:
        from estimators.monitor import Monitored

        if isinstance(factory, tuple):
            return Monitored(factory[0](**factory[1]))
        return Monitored(factory())
    return make_monitored


def _thesis_ekf(options: str | None = None, **kwargs: Any) -> Callable[[], Any]:
    """A factory of the thesis EKF that imports it (filterpy, scipy.stats: ~18 MB) when first called; ``options``
    names a dict of :mod:`estimators.thesis_ekf` giving the configuration."""
    def make_thesis_ekf() -> Any:
        module = importlib.import_module("estimators.thesis_ekf")
        return module.ThesisEKF(**(getattr(module, options) if options else kwargs))
    return make_thesis_ekf


def _factor_graph(name: str) -> Callable[[], Any]:
    """A factory of the factor-graph configuration ``name`` (:data:`estimators.factor_graph.FACTOR_GRAPH_CONFIGS`)
    that imports it (gtsam: ~40 MB) when first called."""
    def make_factor_graph() -> Any:
        from estimators.factor_graph import FACTOR_GRAPH_CONFIGS

        cls, kwargs = FACTOR_GRAPH_CONFIGS[name]
        return cls(**kwargs)
    return make_factor_graph


#: The factor-graph configurations, named without importing gtsam (``tests/test_common.py`` checks that they are
#: exactly the keys of ``estimators.factor_graph.FACTOR_GRAPH_CONFIGS``).
FACTOR_GRAPH_NAMES: tuple[str, ...] = tuple(n for n in BUILTIN_NAMES if n.startswith("fg-"))


def _builtins() -> dict[str, Factory]:
    # the thesis EKF and the factor graphs are imported by their first ``make``: a worker replaying only the MEKF
    # family never loads filterpy or gtsam (issue 16: a 30-orbit worker's memory)
    from estimators.adaptive_mekf import AdaptiveMEKF
    from estimators.mekf import MEKF
    from estimators.robust_mekf import RobustMEKF

    out: dict[str, Factory] = {
        "ekf-thesis": _thesis_ekf(tuning="thesis"),
        "ekf-matched": _thesis_ekf(tuning="matched"),
        # the author's documented EKF behaviour (last-valid update, Φ with T³F³/3, Algorithm 4.2 as printed, prior
        # published): reproduces the thesis's orbit-1 figures on the author's own telemetry (docs/results.md)
        "ekf-author": _thesis_ekf("AUTHOR_OPTIONS"),
        "mekf": (MEKF, {}),
        # Gauss–Markov disturbance torque: σ = 2e-7 N·m per axis, τ_c = 500 s (the aerodynamic torque's RMS and
        # 1/e correlation time over the thesis orbit), white floor 1e-17 N²·m²·s (docs/estimators.md)
        "mekf-gm": (MEKF, {"disturbance_tau_s": 500.0, "disturbance_sigma_Nm": 2e-7, "torque_psd_Nm2s": 1e-17}),
        "mekf-huber": (RobustMEKF, {"loss": "huber"}),
        "mekf-cauchy": (RobustMEKF, {"loss": "cauchy"}),
        # innovation-based covariance matching of the torque-noise PSD (Mehra 1970; Sage–Husa forgetting factor)
        "mekf-adaptive": (AdaptiveMEKF, {}),
        **{name: _factor_graph(name) for name in FACTOR_GRAPH_NAMES},
    }
    for name in MONITORED:
        out[name] = _monitored(out[name])
    for name in MONITORED_TWINS:
        out[name + "+mon"] = _monitored(out[name])
    return out


def _load() -> None:
    """First use of the registry: the built-in entries (not replacing a plug-in's), then the entry points."""
    for name, factory in _builtins().items():
        dict.setdefault(ESTIMATORS, name, factory)
    load_entry_points(ENTRY_POINT_GROUP)


#: name -> factory (a zero-argument callable or a ``(class, kwargs)`` pair); filled on first use.
ESTIMATORS: Registry = Registry(loader=_load, group=ENTRY_POINT_GROUP)


def names() -> list[str]:
    """The registered names without loading anything new: built-ins, then whatever is registered already."""
    return [*BUILTIN_NAMES, *(n for n in ESTIMATORS.builtin_names() if n not in BUILTIN_NAMES)]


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


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        setattr(sys.modules[__name__], name, value)
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


class _Package(types.ModuleType):
    """Keeps ``estimators.run`` the replay function when the submodule ``estimators.run`` gets imported."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "run" and isinstance(value, types.ModuleType):
            value = value.run
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
