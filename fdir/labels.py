"""Ground-truth labels of a run, per step, as detectors and isolators are trained and scored on them.

A step is anomalous when any injected anomaly's label column (``label_<name>``) is set. Its *class* is the
target of that anomaly (``"sun_fine"``, ``"mag"``, ``"wheel_y"``, ``"magnetorquers"``, ``"sun_both"``, …) and
``"nominal"`` otherwise; when two anomalies are active at once, the first in the telemetry's label order wins.
"""

from __future__ import annotations

import numpy as np

from testbed.telemetry import Telemetry

__all__ = ["NOMINAL", "TARGET_CLASSES", "step_labels"]

NOMINAL = "nominal"
#: Every class an isolator may predict (the isolation targets of the anomaly registry, plus nominal).
TARGET_CLASSES: tuple[str, ...] = (NOMINAL, "sun_fine", "sun_coarse", "sun_both", "nadir", "mag", "wheel_x",
                                   "wheel_y", "wheel_z", "magnetorquers")


def step_labels(telemetry: Telemetry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Binary label, target class and anomaly name of every step.

    Returns
    -------
    anomalous : ndarray (N,) of bool
    target : ndarray (N,) of object (str)
        Faulty sensor/actuator, ``"nominal"`` where no anomaly is active.
    anomaly : ndarray (N,) of object (str)
        Label name of the active anomaly (``"nominal"`` where none).
    """
    N = telemetry.n_steps
    anomalous = np.zeros(N, dtype=bool)
    target = np.full(N, NOMINAL, dtype=object)
    anomaly = np.full(N, NOMINAL, dtype=object)
    info = telemetry.meta.get("labels", {})
    for name in telemetry.label_names:
        lab = np.asarray(telemetry[f"label_{name}"], dtype=bool)
        new = lab & ~anomalous
        tgt = info.get(name, {}).get("target", name)
        target[new] = tgt
        anomaly[new] = name
        anomalous |= lab
    return anomalous, target, anomaly
