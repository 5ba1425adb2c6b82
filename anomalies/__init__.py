"""Fault models: the thesis's physical anomalies and generic faults, with schedules and ground-truth labels.

``ANOMALIES`` maps each registry name to its class; :func:`make`, :func:`from_spec` and :func:`from_scenario`
build them from keyword parameters or a scenario's ``[[anomalies]]`` tables (unknown names or parameters are
rejected by name). See ``docs/anomalies.md``.
"""

import testbed  # noqa: F401  (first: it points numba's compile cache at this source version)
from anomalies.base import Anomaly, AnomalyError
from anomalies.registry import ANOMALIES, from_scenario, from_spec, make

__all__ = ["ANOMALIES", "Anomaly", "AnomalyError", "from_scenario", "from_spec", "make"]
