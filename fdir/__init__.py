"""FDIR: features, detectors, isolators, recovery policies, the online pipeline, training data and metrics.

* :mod:`fdir.features` — raw vectors, the thesis's DMD residual, innovations / NIS, LOF score; batch and online.
* :mod:`fdir.detectors`, :mod:`fdir.isolators` — scikit-learn-style detectors (χ² gate; the meta-detectors
  ``OutlierDetector`` and ``ClassifierDetector`` around any outlier model or classifier: isolation forests, LOF,
  one-class SVM, trees, forests, SVM presets; simulated and perfect references) and isolators (the meta-isolator
  ``ClassifierIsolator``, largest NIS, leave-one-out solution separation, references).
* :mod:`fdir.recovery` — none, ignore, combination, reset, top-2, inflate (the ``torque`` channel: a fallback filter).
* :mod:`fdir.labels` — effect-based ground truth: per-step channel sets and their class names.
* :mod:`fdir.pipeline` — :class:`Pipeline` (an Estimator-like wrapper) and :func:`run`.
* :mod:`fdir.onboard` — :class:`~fdir.onboard.OnboardPipeline`: FDIR + estimator + controller for the closed loop.
* :mod:`fdir.dataset`, :mod:`fdir.train`, :mod:`fdir.persistence` — the labelled training database
  (``python -m fdir.build_dataset``), model fitting (``python -m fdir.train``), saving and checked loading.
* :mod:`fdir.metrics` — point-wise, event-wise (ESA-corrected) and isolation metrics.

See ``docs/fdir.md``.
"""

import testbed  # noqa: F401  (first: it points numba's compile cache at this source version)
from fdir.features import FeatureExtractor, FeatureMismatchError, RunData, StepInputs
from fdir.labels import step_labels
from fdir.pipeline import FdirHistory, Pipeline, run
from fdir.registry import DETECTORS, FEATURE_BLOCKS, ISOLATORS, RECOVERY_POLICIES, REFERENCE, make

__all__ = [
    "DETECTORS",
    "FEATURE_BLOCKS",
    "ISOLATORS",
    "RECOVERY_POLICIES",
    "REFERENCE",
    "FdirHistory",
    "FeatureExtractor",
    "FeatureMismatchError",
    "Pipeline",
    "RunData",
    "StepInputs",
    "make",
    "run",
    "step_labels",
]
