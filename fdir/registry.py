"""Registries of the FDIR plug-ins: ``DETECTORS``, ``ISOLATORS``, ``RECOVERY_POLICIES``, ``FEATURE_BLOCKS``.

Each maps a name to a factory (a class, a ``functools.partial`` of one, or a :class:`fdir._base.Preset` of a
meta-detector / meta-isolator around a named scikit-learn model) called with keyword overrides:
``DETECTORS["dt-10"]()`` or ``DETECTORS["rf"](n_estimators=50)``. Any other model plugs in without a
registry entry: ``ClassifierDetector(estimator=ExtraTreesClassifier())``, ``OutlierDetector(estimator=...)``.
Reference entries (``perfect``, ``simulated``) need the run's ground truth as their first argument
(``labels=`` / ``targets=``); they are listed in ``REFERENCE``.
The common tests (``tests/test_fdir_contract.py``) run over every entry.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

from fdir._base import Preset
from fdir.detectors import (
    Chi2Gate,
    ClassifierDetector,
    OutlierDetector,
    PerfectDetector,
    SimulatedDetector,
    extended_isolation_forest,
)
from fdir.features import FEATURE_BLOCKS
from fdir.isolators import (
    ClassifierIsolator,
    LargestNIS,
    PerfectIsolator,
    SimulatedIsolator,
    SolutionSeparation,
)
from fdir.recovery import Combination, Ignore, Inflate, NoRecovery, Reset, Top2
from testbed.plugins import GROUPS, Registry, load_entry_points

__all__ = ["DETECTORS", "FEATURE_BLOCKS", "ISOLATORS", "RECOVERY_POLICIES", "REFERENCE", "make"]

_TREE = "sklearn.tree:DecisionTreeClassifier"
_FOREST = "sklearn.ensemble:RandomForestClassifier"
_SVC = "sklearn.svm:SVC"

# Presets: the meta-detectors / meta-isolator around a named model (``Preset``: keyword overrides go to the meta
# class if they are its parameters, else to the model). ``max_train`` bounds the quadratic fits (SVMs) and the
# neighbour queries (LOF).
DETECTORS: dict[str, Callable[..., Any]] = {
    "chi2": partial(Chi2Gate, window=1),
    "chi2-window": partial(Chi2Gate, window=20),
    "iforest": Preset(OutlierDetector, "sklearn.ensemble:IsolationForest", n_estimators=100),
    "eif": Preset(OutlierDetector, extended_isolation_forest, meta_params={"higher_is_anomalous": True}),
    "lof": Preset(OutlierDetector, "sklearn.neighbors:LocalOutlierFactor", scaled=True,
                  meta_params={"max_train": 10_000}, n_neighbors=20, novelty=True),
    "ocsvm": Preset(OutlierDetector, "sklearn.svm:OneClassSVM", scaled=True, meta_params={"max_train": 5_000},
                    nu=0.01, gamma="scale"),
    "dt-5": Preset(ClassifierDetector, _TREE, max_depth=5),
    "dt-10": Preset(ClassifierDetector, _TREE, max_depth=10),
    "dt-20": Preset(ClassifierDetector, _TREE, max_depth=20),
    "dt-100": Preset(ClassifierDetector, _TREE, max_depth=100),
    "rf": Preset(ClassifierDetector, _FOREST, meta_params={"max_train": 200_000}, n_estimators=100),
    "svm": Preset(ClassifierDetector, _SVC, scaled=True, meta_params={"max_train": 5_000}, C=1.0, gamma="scale"),
    "simulated": SimulatedDetector,
    "perfect": PerfectDetector,
}

ISOLATORS: dict[str, Callable[..., Any]] = {
    "dt": Preset(ClassifierIsolator, _TREE, max_depth=10),
    "rf": Preset(ClassifierIsolator, _FOREST, meta_params={"max_train": 200_000}, n_estimators=100),
    "svm": Preset(ClassifierIsolator, _SVC, scaled=True, meta_params={"max_train": 5_000}, C=1.0, gamma="scale"),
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
    "inflate": Inflate,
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
