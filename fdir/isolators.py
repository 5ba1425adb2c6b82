"""Isolators: which channels are faulty (scikit-learn API; classes are channel sets' names).

Every isolator has ``fit(X, y)``, ``predict(X)`` -> array of class names, ``predict_channels(X)`` -> the
same as a multi-label indicator (n, C) over :data:`fdir.labels.CHANNELS`, and the online
``update(x, k) -> str | None``. A class is a channel set (:mod:`fdir.labels`: ``"mag"``, ``"torque"``,
``"mag+torque"``; ``y`` of :func:`fdir.labels.step_labels`), so the single-target API carries multi-label
targets as their label powerset; a learned isolator also takes ``y`` as an indicator (n, C) (a DataFrame of
``chan_<channel>`` columns, or an array over :data:`fdir.labels.CHANNELS`). A pipeline asks an isolator only on
the steps its detector flags. Learned isolators train on the anomalous rows only (a detector decides whether
something is wrong; the isolator, which).

==========================  ===========================================================================
isolator                    method
==========================  ===========================================================================
``ClassifierIsolator``      any scikit-learn classifier (meta-estimator: ``estimator=``, cloned in ``fit``,
                            fitted one in ``estimator_``); presets ``dt`` (CART, thesis ch. 9), ``rf``
                            (random forest, Breiman 2001), ``svm`` (RBF SVC on standardised features,
                            one-vs-one)
``LargestNIS``              model-based: the direction sensor with the most significant windowed NIS
                            (smallest ``P(χ²_dof > NIS_w)``)
``SolutionSeparation``      model-based, RAIM-style (Brown 1992; Blanch et al. 2012 for solution separation):
                            per step, the one-step attitude solution from the prior and all used sensors
                            versus the solutions with each sensor left out; the isolated sensor is the one
                            whose exclusion leaves the most consistent set (smallest joint NIS of the
                            rest, χ² with 2(m−1) dof; :func:`fdir._kernels.subset_nis_kernel`)
``SimulatedIsolator``       reads the true target and reports it with probability ``accuracy``
``PerfectIsolator``         reads the true target (oracle; reference cases only)
==========================  ===========================================================================

The model-based isolators see direction sensors only; an actuator fault (a failed wheel) or an unmodelled
torque (the ``torque`` channel) is isolated by the learned or reference isolators.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from fdir._base import FdirComponent, SupervisedMeta, compiled_forest, final_step
from fdir._chi2 import chi2_logsf, chi2_logsf_scalar
from fdir.detectors import ReferenceMixin, WindowedNIS, _subsample, check_accuracy
from fdir.features import FeatureMismatchError
from fdir.labels import CHANNELS, NOMINAL, channel_indicator, set_name
from testbed.interfaces import DIRECTION_SENSORS

__all__ = [
    "ClassifierIsolator",
    "Isolator",
    "LargestNIS",
    "PerfectIsolator",
    "SimulatedIsolator",
    "SolutionSeparation",
]


class Isolator(FdirComponent):
    """Base class of the isolators."""

    kind: ClassVar[str] = "isolator"

    @abc.abstractmethod
    def predict(self, X: Any) -> np.ndarray:
        """Class name (a channel set's) per row, shape (n,) of object."""

    def predict_channels(self, X: Any) -> np.ndarray:
        """The predicted channel sets as a multi-label indicator (n, C) bool over :data:`fdir.labels.CHANNELS`."""
        return channel_indicator(list(self.predict(X)), CHANNELS)

    def update(self, x: np.ndarray, k: int) -> str | None:
        t = self.predict(np.asarray(x, dtype=float)[None])[0]
        return None if t == NOMINAL else str(t)


# ============================================================================================== learned
class ClassifierIsolator(SupervisedMeta, Isolator):
    """Any scikit-learn classifier as a multi-class isolator, trained on the anomalous rows only.

    ``fit`` drops the nominal rows, clones ``estimator`` and fits the clone on a class-stratified seeded
    subsample of at most ``max_train`` rows (with a single target class there is nothing to learn: that class is
    returned). A bare decision tree, random forest or extra-trees classifier is compiled for the per-step
    ``update`` (:mod:`fdir._trees`).

    Parameters
    ----------
    estimator : classifier
        The unfitted model (never modified), e.g. ``DecisionTreeClassifier(max_depth=10)`` (thesis ch. 9),
        ``RandomForestClassifier()``, ``make_pipeline(StandardScaler(), SVC())`` (one-vs-one).
    max_train : int
        Anomalous rows used at most.
    random_state, columns : as :class:`fdir.detectors.ClassifierDetector`.

    Attributes
    ----------
    estimator_ : classifier
        The fitted clone (left unfitted when ``single_class_`` is set).
    classes_ : ndarray of object
        The target classes seen in training.
    """

    def fit(self, X: Any, y: Any = None) -> ClassifierIsolator:
        """Fit on the anomalous rows; ``y`` (n,) class names, or a multi-label indicator (n, C) (a DataFrame of
        ``chan_<channel>`` columns, or an array over :data:`fdir.labels.CHANNELS`) turned into class names."""
        who = type(self).__name__
        y = _as_classes(y, who)
        model, Z, yy = self._fit_inputs(X, y, str, "needs target classes y")
        keep = yy != NOMINAL
        if not keep.any():
            raise ValueError(f"{who}.fit: no anomalous rows (every y is 'nominal')")
        Z, yy = Z[keep], yy[keep]
        idx = _subsample(yy, self.max_train, np.random.default_rng(self.random_state))
        self.estimator_ = model
        self.compiled_ = None
        if len(np.unique(yy[idx])) == 1:
            self.single_class_: str | None = str(yy[idx][0])  # one target only: nothing to learn
        else:
            self.single_class_ = None
            model.fit(Z[idx], yy[idx])
            self.compiled_ = compiled_forest(model)
        self.classes_ = np.unique(yy[idx]).astype(object)
        return self

    def predict(self, X: Any) -> np.ndarray:
        Z = self._select(X)
        if self.single_class_ is not None:
            return np.full(len(Z), self.single_class_, dtype=object)
        return np.asarray(self.estimator_.predict(Z), dtype=object)

    def predict_proba(self, X: Any) -> np.ndarray:
        """Class probabilities (n, n_classes) in the order of ``classes_`` (AttributeError if the model has
        none, e.g. an SVC without probability calibration)."""
        Z = self._select(X)
        if self.single_class_ is not None:
            return np.ones((len(Z), 1))
        if not callable(getattr(self.estimator_, "predict_proba", None)):
            raise AttributeError(f"{type(self).__name__}: {type(final_step(self.estimator_)).__name__} has no "
                                 "predict_proba")
        return self.estimator_.predict_proba(Z)

    def update(self, x: np.ndarray, k: int) -> str | None:
        if self.single_class_ is not None:
            return self.single_class_
        if self.compiled_ is not None:
            p = self.compiled_.proba(np.asarray(x, dtype=float)[self.columns_idx_])
            return str(self.compiled_.classes[int(np.argmax(p))])
        return super().update(x, k)


def _as_classes(y: Any, who: str) -> Any:
    """Class names (n,) of ``y``: unchanged if one-dimensional, else a multi-label indicator's set names."""
    if y is None:
        return None
    import pandas as pd

    if isinstance(y, pd.DataFrame):
        names = [str(c)[5:] if str(c).startswith("chan_") else str(c) for c in y.columns]
        Y = y.to_numpy(dtype=bool)
    else:
        Y = np.asarray(y)
        if Y.ndim < 2:
            return y
        if Y.shape[1] != len(CHANNELS):
            raise ValueError(f"{who}.fit: an indicator y needs {len(CHANNELS)} columns ({', '.join(CHANNELS)}), "
                             f"got {Y.shape[1]}")
        names = list(CHANNELS)
        Y = Y.astype(bool)
    unknown = [n for n in names if n not in CHANNELS]
    if unknown:
        raise ValueError(f"{who}.fit: unknown channel columns {unknown}")
    return np.array([set_name(n for n, on in zip(names, row, strict=True) if on) for row in Y], dtype=object)


# ============================================================================================== model-based
class LargestNIS(WindowedNIS, Isolator):
    """The direction sensor whose windowed NIS is most significant (smallest χ² tail probability).

    Parameters
    ----------
    window : int
        Window of the NIS sums (features ``nis_wN_*``, ``dof_wN_*``; 1: the instantaneous NIS).
    sensors : tuple of str or None
        Candidate sensors (default all direction sensors).
    """

    def __init__(self, window: int = 20, sensors: tuple[str, ...] | None = None, columns: Any = None) -> None:
        self.window = window
        self.sensors = sensors
        self.columns = columns

    def fit(self, X: Any, y: Any = None) -> LargestNIS:
        self._resolve_nis(X)
        self.classes_ = np.asarray(self._sensor_list(), dtype=object)
        return self

    def scores(self, X: Any) -> np.ndarray:
        """Per sensor significance ``−ln P(χ²_dof > NIS)`` (n, n_sensors); 0 where a sensor has no data."""
        Z = self._select(X)
        m = len(self._sensor_list())
        nis = Z[:, :m]
        dof = Z[:, m:] * (2.0 if self.window == 1 else 1.0)
        return -chi2_logsf(nis, dof)

    def predict(self, X: Any) -> np.ndarray:
        sc = self.scores(X)
        best = np.argmax(sc, axis=1)
        names = np.asarray(self._sensor_list(), dtype=object)
        return np.where(sc.max(axis=1) > 0, names[best], NOMINAL).astype(object)

    def update(self, x: np.ndarray, k: int) -> str | None:
        m = len(self._sensor_list())
        z = np.asarray(x, dtype=float)[self.columns_idx_]
        f = 2.0 if self.window == 1 else 1.0
        best, best_s = None, 0.0
        for i, name in enumerate(self._sensor_list()):
            dof = int(round(z[m + i] * f))
            if dof <= 0:
                continue
            s = -chi2_logsf_scalar(float(z[i]), dof)
            if s > best_s:
                best, best_s = name, s
        return best



class SolutionSeparation(Isolator):
    """RAIM-style leave-one-sensor-out consistency test on the prior innovations.

    Uses the ``pred_*``, ``innov_*``, ``sigma_*``, ``used_*`` and ``Ptt_*`` columns of
    :class:`fdir.features.Innovations`. Per step: the joint NIS of every leave-one-out subset; the isolated
    sensor is the one whose exclusion gives the smallest (equal dof for every subset). With one sensor used,
    that sensor is isolated (it disagrees with the propagated prior).

    Parameters
    ----------
    sensors : tuple of str or None
        Candidate sensors (default all direction sensors).
    """

    def __init__(self, sensors: tuple[str, ...] | None = None, columns: Any = None) -> None:
        self.sensors = sensors
        self.columns = columns

    def _sens(self) -> tuple[str, ...]:
        return tuple(self.sensors) if self.sensors is not None else DIRECTION_SENSORS

    def _default_columns(self) -> Sequence[str]:
        cols: list[str] = []
        for s in self._sens():
            cols += [f"pred_{s}_{j}" for j in range(3)] + [f"innov_{s}_{j}" for j in range(3)]
            cols += [f"sigma_{s}", f"used_{s}"]
        return cols + [f"Ptt_{i}{j}" for i in range(3) for j in range(i, 3)]

    def fit(self, X: Any, y: Any = None) -> SolutionSeparation:
        self._resolve_columns(X)
        if len(self.columns_in_) != 8 * len(self._sens()) + 6:
            raise FeatureMismatchError("SolutionSeparation: expected pred/innov/sigma/used per sensor and Ptt")
        self.classes_ = np.asarray(self._sens(), dtype=object)
        return self

    def subset_nis(self, X: Any) -> tuple[np.ndarray, np.ndarray]:
        """Joint NIS with each sensor left out (n, S) (NaN: sensor not used) and of all used sensors (n,)."""
        from fdir._kernels import subset_nis_kernel

        Z = self._select(X)
        n = len(Z)
        S = len(self._sens())
        per = Z[:, : 8 * S].reshape(n, S, 8)
        pred = np.ascontiguousarray(per[:, :, 0:3])
        innov = np.ascontiguousarray(per[:, :, 3:6])
        sig = np.ascontiguousarray(per[:, :, 6])
        used = np.ascontiguousarray(per[:, :, 7] > 0.5)
        p6 = Z[:, 8 * S:]
        Ptt = np.empty((n, 3, 3))
        for c, (i, j) in enumerate([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]):
            Ptt[:, i, j] = p6[:, c]
            Ptt[:, j, i] = p6[:, c]
        out = np.empty((n, S + 1))
        subset_nis_kernel(pred, innov, sig, used, Ptt, out)
        return out[:, :S], out[:, S]

    def predict(self, X: Any) -> np.ndarray:
        loo, _ = self.subset_nis(X)
        names = np.asarray(self._sens(), dtype=object)
        ok = np.isfinite(loo)
        filled = np.where(ok, loo, np.inf)
        best = np.argmin(filled, axis=1)
        return np.where(ok.any(axis=1), names[best], NOMINAL).astype(object)


# ============================================================================================== references
class _ReferenceIsolator(ReferenceMixin, Isolator):
    truth_field: ClassVar[str] = "targets"

    def _prepare(self) -> None:
        self.decisions_ = self._truth().astype(object)

    def predict(self, X: Any) -> np.ndarray:
        return self._decisions_at(X)

    def update(self, x: np.ndarray, k: int) -> str | None:
        t = self._decision(k)
        return None if t == NOMINAL else str(t)


class PerfectIsolator(_ReferenceIsolator):
    """The perfect oracle: the true target of each step.

    Parameters
    ----------
    targets : array_like (N,) of str
        The run's per-step target classes (:func:`fdir.labels.step_labels`); required.
    """

    def __init__(self, targets: Any) -> None:
        self.targets = targets


class SimulatedIsolator(_ReferenceIsolator):
    """An isolator of given accuracy: the true target with probability ``accuracy``, else a uniformly drawn
    other candidate (seeded; independent per step). Nominal steps stay nominal.

    Parameters
    ----------
    targets : array_like (N,) of str
        The run's per-step target classes (required).
    accuracy : float
    candidates : tuple of str
        What a wrong answer is drawn from.
    random_state : int
    """

    def __init__(self, targets: Any, accuracy: float = 0.9,
                 candidates: tuple[str, ...] = (*DIRECTION_SENSORS, "torque", "wheel_x", "wheel_y", "wheel_z"),
                 random_state: int = 0) -> None:
        self.targets = targets
        self.accuracy = accuracy
        self.candidates = candidates
        self.random_state = random_state

    def _prepare(self) -> None:
        a = check_accuracy("SimulatedIsolator", self.accuracy)
        t = self._truth().astype(object)
        rng = np.random.default_rng(self.random_state)
        wrong = rng.random(len(t)) >= a
        pick = rng.random(len(t))
        out = t.copy()
        for i in np.flatnonzero(wrong & (t != NOMINAL)):
            others = [c for c in self.candidates if c != t[i]]
            out[i] = others[int(pick[i] * len(others))]
        self.decisions_ = out
