"""GTSAM sliding-window factor-graph estimator with robust measurement factors (``docs/factor_graph.md``).

:class:`FactorGraphEstimator` is the one class; :data:`FACTOR_GRAPH_CONFIGS` names the configurations the
estimator registry lists (``name -> (class, keyword config)``).
"""

from __future__ import annotations

from typing import Any

from estimators.factor_graph.estimator import SOLVERS, W_MIN, FactorGraphEstimator
from estimators.factor_graph.robust import DEFAULT_GNC_THRESHOLD, DEFAULT_THRESHOLD, LOSSES

__all__ = ["DEFAULT_GNC_THRESHOLD", "DEFAULT_THRESHOLD", "FACTOR_GRAPH_CONFIGS", "LOSSES", "SOLVERS", "W_MIN",
           "FactorGraphEstimator"]

FACTOR_GRAPH_CONFIGS: dict[str, tuple[type, dict[str, Any]]] = {
    "fg-l2": (FactorGraphEstimator, {"loss": "none"}),
    "fg-huber": (FactorGraphEstimator, {"loss": "huber"}),
    "fg-cauchy": (FactorGraphEstimator, {"loss": "cauchy"}),
    "fg-gnc": (FactorGraphEstimator, {"loss": "gnc", "gnc_surrogate": "tls"}),
    "fg-batch-huber": (FactorGraphEstimator, {"solver": "batch", "loss": "huber"}),
}
