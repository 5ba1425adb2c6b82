"""Registries of the FDIR plug-ins: ``DETECTORS``, ``ISOLATORS``, ``RECOVERY_POLICIES``, ``FEATURE_BLOCKS``.

Each maps a name to a factory (a class or a ``functools.partial`` of one) called with keyword overrides:
``DETECTORS["dt-10"]()`` or ``DETECTORS["rf"](n_estimators=50)``. Reference entries (``perfect``,
``simulated``) need the run's ground truth as their first argument (``labels=`` / ``targets=``); they are
listed in ``REFERENCE``. The common tests (``tests/test_fdir_contract.py``) run over every entry.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

from fdir.detectors import (
    Chi2Gate,
    DecisionTreeDetector,
    ExtendedIsolationForestDetector,
    IsolationForestDetector,
    LOFDetector,
    OneClassSVMDetector,
    PerfectDetector,
    RandomForestDetector,
    SimulatedDetector,
    SVMDetector,
)
from fdir.features import FEATURE_BLOCKS
from fdir.isolators import (
    DecisionTreeIsolator,
    LargestNIS,
    PerfectIsolator,
    RandomForestIsolator,
    SimulatedIsolator,
    SolutionSeparation,
    SVMIsolator,
)
from fdir.recovery import Combination, Ignore, NoRecovery, Reset, Top2
from testbed.plugins import GROUPS, Registry, load_entry_points

__all__ = ["DETECTORS", "FEATURE_BLOCKS", "ISOLATORS", "RECOVERY_POLICIES", "REFERENCE", "make"]

DETECTORS: dict[str, Callable[..., Any]] = {
    "chi2": partial(Chi2Gate, window=1),
    "chi2-window": partial(Chi2Gate, window=20),
    "iforest": IsolationForestDetector,
    "eif": ExtendedIsolationForestDetector,
    "lof": LOFDetector,
    "ocsvm": OneClassSVMDetector,
    "dt-5": partial(DecisionTreeDetector, max_depth=5),
    "dt-10": partial(DecisionTreeDetector, max_depth=10),
    "dt-20": partial(DecisionTreeDetector, max_depth=20),
    "dt-100": partial(DecisionTreeDetector, max_depth=100),
    "rf": RandomForestDetector,
    "svm": SVMDetector,
    "simulated": SimulatedDetector,
    "perfect": PerfectDetector,
}

ISOLATORS: dict[str, Callable[..., Any]] = {
    "dt": DecisionTreeIsolator,
    "rf": RandomForestIsolator,
    "svm": SVMIsolator,
    "largest-nis": LargestNIS,
    "solution-separation": SolutionSeparation,
    "simulated": SimulatedIsolator,
    "perfect": PerfectIsolator,
}

# installed packages add detectors and isolators through entry points (testbed.plugins), loaded on first use
DETECTORS = Registry(DETECTORS, loader=partial(load_entry_points, GROUPS["detectors"]), group=GROUPS["detectors"])
ISOLATORS = Registry(ISOLATORS, loader=partial(load_entry_points, GROUPS["isolators"]), group=GROUPS["isolators"])

RECOVERY_POLICIES: dict[str, Callable[..., Any]] = {
    "none": NoRecovery,
    "ignore": Ignore,
    "combination": Combination,
    "reset": Reset,
    "top2": Top2,
}

#: Entries that read ground truth (need ``labels=`` or ``targets=``; a pipeline needs ``reference=True``).
REFERENCE: frozenset[str] = frozenset({"simulated", "perfect"})

_KINDS = {"detector": DETECTORS, "isolator": ISOLATORS, "recovery": RECOVERY_POLICIES}


def make(kind: str, name: str, **params: Any) -> Any:
    """A new ``kind`` ("detector", "isolator", "recovery") of registry ``name`` with ``params``."""
    if kind not in _KINDS:
        raise ValueError(f"kind: one of {sorted(_KINDS)}, got {kind!r}")
    reg = _KINDS[kind]
    if name not in reg:
        raise ValueError(f"{kind} {name!r}: unknown (known: {', '.join(reg)})")
    return reg[name](**params)
