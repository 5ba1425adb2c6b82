"""Binary anomaly detectors (scikit-learn API; 1 = anomalous step, 0 = nominal).

Every detector has ``fit(X, y=None)``, ``score_samples(X)`` (anomaly score, **higher = more anomalous**, the
opposite sign of sklearn's outlier detectors), ``decision_function(X) = score_samples(X) − threshold_``
(> 0 flags), ``predict(X)`` (0/1) and the online ``update(x, k) -> bool`` (see :mod:`fdir._base`).

Two meta-detectors take any model (scikit-learn's meta-estimator convention, as ``sklearn.multiclass``: the
model is a parameter, cloned in ``fit``, the fitted one exposed as ``estimator_``); the registry
(:mod:`fdir.registry`) holds the named presets of the thesis and the literature built from them.

========================  ================================================================================
detector                  method
========================  ================================================================================
``Chi2Gate``              model-based baseline: the sum of the per-sensor NIS (2 dof per direction sensor) of
                          one step, or its sum over the last N steps, against the χ² quantile
                          ``χ²_{1−α}(dof)`` at the design false-alarm rate α (``scipy.stats.chi2``); score
                          ``−ln P(χ²_dof > NIS)`` (closed form for even dof, :mod:`fdir._chi2`)
``OutlierDetector``       any novelty detector with ``fit`` and ``score_samples`` or ``decision_function``,
                          fitted on nominal rows: presets ``iforest`` (Liu, Ting & Zhou 2008, thesis
                          Eq 8.2–8.4), ``eif`` (Hariri, Kind & Brunner 2021, isotree), ``lof`` (Breunig et
                          al. 2000, thesis Eq 6.1–6.3, ``novelty=True``), ``ocsvm`` (Schölkopf et al. 2001)
``ClassifierDetector``    any scikit-learn classifier, supervised: presets ``dt-5/10/20/100`` (CART with the
                          Gini index, thesis Eq 8.1, the thesis's depths), ``rf`` (Breiman 2001), ``svm``
                          (RBF SVC, Cortes & Vapnik 1995, on standardised features)
``SimulatedDetector``     reads the label and reports it correctly with probability ``accuracy`` (seeded)
``PerfectDetector``       reads the label (oracle; reference cases only)
========================  ================================================================================

The outlier detectors fit on nominal rows only (``y == 0`` when ``y`` is given), with one model per phase
(eclipse / sunlit, thesis §6.1) when ``split_phase``; their threshold is the ``1 − false_alarm_rate`` quantile
of the scores of a held-out calibration part of the nominal rows, so every detector is tuned to the same
design false-alarm rate as the χ² gate. The distance- and kernel-based presets (LOF, one-class SVM, SVM)
standardise their inputs first (``make_pipeline(StandardScaler(), model)``). Online, a bare decision tree /
random forest / extra-trees classifier, isolation forest or (scaled) LOF is scored by a compiled per-sample
form (:mod:`fdir._trees`, :mod:`fdir._neighbours`); any other model by its batch method on one row.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import pandas as pd
from scipy import stats

from fdir._base import FdirComponent, SupervisedMeta, clone_seeded, compiled_forest, final_step
from fdir._chi2 import chi2_logsf
from fdir.features import FeatureMismatchError
from testbed.interfaces import DIRECTION_SENSORS

__all__ = [
    "Chi2Gate",
    "ClassifierDetector",
    "Detector",
    "OutlierDetector",
    "PerfectDetector",
    "SimulatedDetector",
    "import_isotree",
]


#: Fewest nominal rows a per-phase model is fitted on; a phase with fewer uses the model of all rows.
MIN_PHASE_ROWS = 200


def import_isotree() -> Any:
    """The optional ``isotree`` package, or an ImportError saying how to install it (the ``eif`` preset)."""
    try:
        import isotree
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the eif detector (Extended Isolation Forest) needs the optional package 'isotree': "
            "pip install 'attitude-fdir-testbed[fdir]' or pip install isotree (it builds from source, "
            "~10 min on 2 cores)") from exc
    return isotree


def _check_rate(name: str, v: float) -> float:
    if not (isinstance(v, int | float) and math.isfinite(v) and 0.0 < v < 1.0):
        raise ValueError(f"{name}: must be in (0, 1), got {v!r}")
    return float(v)


class Detector(FdirComponent):
    """Base class of the binary detectors."""

    kind: ClassVar[str] = "detector"

    @abc.abstractmethod
    def score_samples(self, X: Any) -> np.ndarray:
        """Anomaly score per row (higher = more anomalous), shape (n,)."""

    def decision_function(self, X: Any) -> np.ndarray:
        """``score_samples(X) − threshold_``: positive flags an anomaly, shape (n,)."""
        return self.score_samples(X) - self.threshold_

    def predict(self, X: Any) -> np.ndarray:
        """0/1 decision per row, shape (n,)."""
        return (self.decision_function(X) > 0.0).astype(np.int64)

    def fit_predict(self, X: Any, y: Any = None) -> np.ndarray:
        return self.fit(X, y).predict(X)

    def update(self, x: np.ndarray, k: int) -> bool:
        return bool(self.predict(np.asarray(x, dtype=float)[None])[0])


# ============================================================================================== χ² gate
class WindowedNIS:
    """Column choice of the components that read the per-sensor NIS of a window (:class:`Chi2Gate`,
    :class:`fdir.isolators.LargestNIS`): ``nis_<s>``/``used_<s>`` for ``window == 1``, else
    ``nis_w<N>_<s>``/``dof_w<N>_<s>`` (:class:`fdir.features.Innovations`). Needs ``window`` and ``sensors``."""

    window: int
    sensors: tuple[str, ...] | None

    def _sensor_list(self) -> tuple[str, ...]:
        return tuple(self.sensors) if self.sensors is not None else DIRECTION_SENSORS

    def _default_columns(self) -> Sequence[str]:
        sens = self._sensor_list()
        if self.window == 1:
            return [f"nis_{s}" for s in sens] + [f"used_{s}" for s in sens]
        return [f"nis_w{self.window}_{s}" for s in sens] + [f"dof_w{self.window}_{s}" for s in sens]

    def _resolve_nis(self, X: Any) -> None:
        """Check ``window`` and record the NIS and dof/used columns (one each per sensor)."""
        who = type(self).__name__
        if not (isinstance(self.window, int) and self.window >= 1):
            raise ValueError(f"{who}.window: must be an integer >= 1, got {self.window!r}")
        self._resolve_columns(X)  # type: ignore[attr-defined]
        if len(self.columns_in_) != 2 * len(self._sensor_list()):  # type: ignore[attr-defined]
            raise FeatureMismatchError(f"{who}: expected one NIS and one dof/used column per sensor")


class Chi2Gate(WindowedNIS, Detector):
    """χ² gate on the NIS of the direction sensors (model-based baseline).

    Parameters
    ----------
    window : int
        1: the NIS of the step; N > 1: the sum over the last N steps (features ``nis_wN_*``, ``dof_wN_*`` of
        :class:`fdir.features.Innovations` with that window).
    false_alarm_rate : float
        Design probability α of flagging a nominal step.
    sensors : tuple of str or None
        Sensors whose NIS is summed (default all direction sensors).
    columns : ignored unless given (the gate picks its own NIS columns).
    """

    def __init__(self, window: int = 1, false_alarm_rate: float = 0.01, sensors: tuple[str, ...] | None = None,
                 columns: Any = None) -> None:
        self.window = window
        self.false_alarm_rate = false_alarm_rate
        self.sensors = sensors
        self.columns = columns

    def fit(self, X: Any, y: Any = None) -> Chi2Gate:
        alpha = _check_rate("Chi2Gate.false_alarm_rate", self.false_alarm_rate)
        self._resolve_nis(X)
        m = len(self._sensor_list())
        self.n_sensors_ = m
        self.dof_factor_ = 2.0 if self.window == 1 else 1.0
        self.threshold_ = -math.log(alpha)
        max_dof = 2 * m * self.window
        table = stats.chi2.isf(alpha, np.arange(max_dof + 1))
        table[0] = np.inf
        self.isf_ = table
        self.nis_idx_ = self.columns_idx_[:m]
        self.dof_idx_ = self.columns_idx_[m:]
        return self

    def _stat(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = self.n_sensors_
        return Z[:, :m].sum(axis=1), np.rint(Z[:, m:].sum(axis=1) * self.dof_factor_)

    def score_samples(self, X: Any) -> np.ndarray:
        nis, dof = self._stat(self._select(X))
        return -chi2_logsf(nis, dof)

    def predict(self, X: Any) -> np.ndarray:
        nis, dof = self._stat(self._select(X))
        return (nis > self.isf_[dof.astype(np.intp)]).astype(np.int64)

    def update(self, x: np.ndarray, k: int) -> bool:
        nis = 0.0
        dof = 0.0
        for i in self.nis_idx_:
            nis += x[i]
        for i in self.dof_idx_:
            dof += x[i]
        return bool(nis > self.isf_[int(round(dof * self.dof_factor_))])


# ============================================================================================== meta-detectors
def _raw_scorer(model: Any, higher_is_anomalous: bool | None, who: str) -> tuple[str, float]:
    """The scoring method of a fitted outlier model and the sign that makes its score higher = more anomalous.

    ``score_samples`` when the model has it, else ``decision_function``. scikit-learn's outlier detectors score
    higher = more normal (sign −1); PyOD's (``decision_scores_`` after fit) and isotree's score higher = more
    anomalous (+1). ``higher_is_anomalous`` overrides; a model of neither kind needs it stated.
    """
    method = "score_samples" if callable(getattr(model, "score_samples", None)) else "decision_function"
    if not callable(getattr(model, method, None)):
        raise TypeError(f"{who}: {type(model).__name__} has neither score_samples() nor decision_function()")
    if higher_is_anomalous is None:
        final = final_step(model)
        if type(final).__module__.split(".")[0] == "sklearn":
            higher_is_anomalous = False
        elif hasattr(final, "decision_scores_"):  # PyOD's BaseDetector contract
            higher_is_anomalous = True
        else:
            raise ValueError(f"{who}: cannot tell the sign of {type(final).__name__}.{method}; give "
                             "higher_is_anomalous=True (higher = more anomalous, PyOD/isotree) or False (sklearn)")
    return method, (1.0 if higher_is_anomalous else -1.0)


def _compiled_outlier(model: Any) -> Any:
    """A cheap per-sample scorer (higher = more anomalous) of a fitted sklearn IsolationForest or
    (StandardScaler +) LocalOutlierFactor (:mod:`fdir._neighbours`); None for any other model."""
    from sklearn.ensemble import IsolationForest
    from sklearn.neighbors import LocalOutlierFactor
    from sklearn.preprocessing import StandardScaler

    from fdir._neighbours import CompiledIsolationForest, CompiledLOF

    steps = [s for _, s in model.steps] if hasattr(model, "steps") else [model]
    if len(steps) == 1 and isinstance(steps[0], IsolationForest):
        return CompiledIsolationForest.from_sklearn(steps[0]).score
    scaler_ok = len(steps) == 1 or (len(steps) == 2 and isinstance(steps[0], StandardScaler))
    if scaler_ok and isinstance(steps[-1], LocalOutlierFactor) and getattr(steps[-1], "novelty", False):
        if getattr(steps[-1], "metric", "minkowski") in ("minkowski", "euclidean") and getattr(steps[-1], "p", 2) == 2:
            return CompiledLOF.from_sklearn(model).lof
    return None


class OutlierDetector(Detector):
    """Any outlier (novelty) detector as a binary anomaly detector: fitted on nominal rows, thresholded at the
    design false-alarm rate.

    The wrapped model needs ``fit(X)`` and ``score_samples(X)`` or ``decision_function(X)`` (scikit-learn's
    IsolationForest, LocalOutlierFactor(novelty=True), OneClassSVM, EllipticEnvelope; PyOD models; isotree;
    a ``Pipeline`` ending in one). ``fit`` clones it once per phase (eclipse / sunlit, thesis §6.1, when
    ``split_phase``), fits each clone on that phase's nominal rows (``y == 0`` when ``y`` is given) except a
    held-out calibration share, and sets each phase's threshold to the ``1 − false_alarm_rate`` quantile of the
    held-out scores. A phase with fewer than ``MIN_PHASE_ROWS`` nominal rows uses a model of all nominal rows.

    Parameters
    ----------
    estimator : object
        The unfitted outlier model (never modified; cloned in ``fit``).
    higher_is_anomalous : bool or None
        Sign of the model's score; None: scikit-learn models score higher = more normal, PyOD models (they
        have ``decision_scores_``) higher = more anomalous, others must say.
    false_alarm_rate : float
        Design probability of flagging a nominal step (threshold quantile on held-out nominal rows).
    split_phase : bool
        One model per phase (needs an ``eclipse`` column).
    max_train : int
        At most this many nominal rows per phase for fitting.
    calibration_fraction : float
        Share of the nominal rows held out to set the threshold.
    random_state : int
        Seeds the calibration split and every ``random_state`` of the model left at ``None``.
    columns : names / patterns or None

    Attributes
    ----------
    estimators_ : dict of int to object
        The fitted model of each phase (0 sunlit or all rows, 1 eclipse).
    estimator_ : object
        ``estimators_[0]``, the fitted model of the sunlit phase (of all rows without ``split_phase``).
    thresholds_ : dict of int to float
        Raw-score threshold of each phase.
    """

    def __init__(self, estimator: Any = None, higher_is_anomalous: bool | None = None,
                 false_alarm_rate: float = 0.01, split_phase: bool = True, max_train: int = 50_000,
                 calibration_fraction: float = 0.2, random_state: int = 0, columns: Any = None) -> None:
        self.estimator = estimator
        self.higher_is_anomalous = higher_is_anomalous
        self.false_alarm_rate = false_alarm_rate
        self.split_phase = split_phase
        self.max_train = max_train
        self.calibration_fraction = calibration_fraction
        self.random_state = random_state
        self.columns = columns

    def _phase_of(self, X: Any) -> np.ndarray | None:
        if not self.split_phase:
            return None
        if isinstance(X, pd.DataFrame):
            if "eclipse" not in X.columns:
                raise FeatureMismatchError(f"{type(self).__name__}.split_phase: needs an 'eclipse' column")
            return X["eclipse"].to_numpy(dtype=float) > 0.5
        arr = np.asarray(X, dtype=float)
        if arr.ndim == 1:
            arr = arr[None]
        return arr[:, self.phase_idx_] > 0.5

    def _raw(self, model: Any, Z: np.ndarray) -> np.ndarray:
        """Score of a fitted model, higher = more anomalous, shape (n,)."""
        return self.sign_ * np.asarray(getattr(model, self.method_)(np.ascontiguousarray(Z, dtype=float)),
                                       dtype=float)

    def fit(self, X: Any, y: Any = None) -> OutlierDetector:
        who = type(self).__name__
        alpha = _check_rate(f"{who}.false_alarm_rate", self.false_alarm_rate)
        cal = self.calibration_fraction
        if not (isinstance(cal, int | float) and 0.0 < cal < 1.0):
            raise ValueError(f"{who}.calibration_fraction: must be in (0, 1), got {cal!r}")
        clone_seeded(self.estimator, 0, f"{who}.estimator")  # validate before any work
        Z = self._resolve_columns(X)
        names = list(self.feature_names_in_)
        if self.split_phase:
            if "eclipse" not in names:
                raise FeatureMismatchError(f"{who}.split_phase: needs an 'eclipse' column")
            self.phase_idx_ = names.index("eclipse")
        phase = self._phase_of(X)
        nominal = np.ones(len(Z), dtype=bool) if y is None else (np.asarray(y).astype(int) == 0)
        rng = np.random.default_rng(self.random_state)
        self.estimators_: dict[int, Any] = {}
        self.thresholds_: dict[int, float] = {}
        self.shared_phases_: list[int] = []
        for p in ((0, 1) if self.split_phase else (0,)):
            sel = nominal if phase is None else nominal & (phase == bool(p))
            if sel.sum() < MIN_PHASE_ROWS:
                sel = nominal  # a phase the training data hardly has shares the joint model
                self.shared_phases_.append(p)
            rows = Z[sel]
            if len(rows) < MIN_PHASE_ROWS:
                raise ValueError(f"{who}.fit: only {len(rows)} nominal rows (need {MIN_PHASE_ROWS})")
            order = rng.permutation(len(rows))
            n_cal = max(1, int(round(cal * len(rows))))
            cal_rows = rows[order[:n_cal]]
            fit_rows = rows[order[n_cal:]][: self.max_train]
            model = clone_seeded(self.estimator, int(rng.integers(2**31 - 1)), f"{who}.estimator")
            model.fit(np.ascontiguousarray(fit_rows, dtype=float))
            if p == 0:
                self.method_, self.sign_ = _raw_scorer(model, self.higher_is_anomalous, f"{who}.estimator")
            self.estimators_[p] = model
            self.thresholds_[p] = float(np.quantile(self._raw(model, cal_rows), 1.0 - alpha))
        self.estimator_ = self.estimators_[0]
        self.threshold_ = 0.0
        self.compiled_ = {p: (_compiled_outlier(m) if self.method_ == "score_samples" else None)
                          for p, m in self.estimators_.items()}
        return self

    def update(self, x: np.ndarray, k: int) -> bool:
        p = int(x[self.phase_idx_] > 0.5) if self.split_phase else 0
        c = self.compiled_.get(p)
        if c is None:
            return super().update(x, k)
        return bool(c(np.asarray(x, dtype=float)[self.columns_idx_]) - self.thresholds_[p] > 0.0)

    def score_samples(self, X: Any) -> np.ndarray:
        Z = self._select(X)
        phase = self._phase_of(X)
        out = np.empty(len(Z))
        if phase is None:
            out[:] = self._raw(self.estimators_[0], Z) - self.thresholds_[0]
            return out
        for p in (0, 1):
            sel = phase == bool(p)
            if sel.any():
                out[sel] = self._raw(self.estimators_[p], Z[sel]) - self.thresholds_[p]
        return out


def _subsample(y: np.ndarray, n_max: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of a class-stratified random subsample of at most ``n_max`` rows (all rows if fewer)."""
    n = len(y)
    if n <= n_max:
        return np.arange(n)
    out = []
    classes, counts = np.unique(y, return_counts=True)
    for c, cnt in zip(classes, counts, strict=True):
        idx = np.flatnonzero(y == c)
        take = max(1, int(round(n_max * cnt / n)))
        out.append(rng.choice(idx, min(take, len(idx)), replace=False))
    return np.sort(np.concatenate(out))


class ClassifierDetector(SupervisedMeta, Detector):
    """Any scikit-learn classifier as a binary anomaly detector (supervised: 0 nominal, 1 anomalous).

    ``fit`` clones ``estimator`` and fits the clone on a class-stratified seeded subsample of at most
    ``max_train`` rows. The score is the probability of class 1 (threshold 0.5) when the model has
    ``predict_proba``, else its ``decision_function`` (threshold 0, e.g. an SVC without probabilities). A bare
    decision tree, random forest or extra-trees classifier is compiled for the per-step ``update``
    (:mod:`fdir._trees`, exactly its ``predict_proba``).

    Parameters
    ----------
    estimator : classifier
        The unfitted model (never modified), e.g. ``DecisionTreeClassifier(max_depth=5)`` (thesis Eq 8.1),
        ``RandomForestClassifier()``, ``make_pipeline(StandardScaler(), SVC())``, ``KNeighborsClassifier()``.
    max_train : int
        Rows used for fitting at most.
    random_state : int
        Seeds the subsample and every ``random_state`` of the model left at ``None``.
    columns : names / patterns or None

    Attributes
    ----------
    estimator_ : classifier
        The fitted clone.
    """

    def fit(self, X: Any, y: Any = None) -> ClassifierDetector:
        who = type(self).__name__
        model, Z, yy = self._fit_inputs(X, y, np.int64, "supervised, needs labels y")
        if len(np.unique(yy)) < 2:
            raise ValueError(f"{who}.fit: needs both nominal (0) and anomalous (1) rows")
        idx = _subsample(yy, self.max_train, np.random.default_rng(self.random_state))
        model.fit(Z[idx], yy[idx])
        self.estimator_ = model
        self.classes_ = np.asarray(model.classes_)
        if callable(getattr(model, "predict_proba", None)):
            self.response_, self.threshold_ = "predict_proba", 0.5
            self.compiled_ = compiled_forest(model)
        elif callable(getattr(model, "decision_function", None)):
            self.response_, self.threshold_ = "decision_function", 0.0
            self.compiled_ = None
        else:
            raise TypeError(f"{who}.estimator: {type(model).__name__} has neither predict_proba() nor "
                            "decision_function()")
        return self

    def score_samples(self, X: Any) -> np.ndarray:
        Z = self._select(X)
        if self.response_ == "predict_proba":
            return self.estimator_.predict_proba(Z)[:, int(np.flatnonzero(self.classes_ == 1)[0])]
        return np.asarray(self.estimator_.decision_function(Z), dtype=float)

    def update(self, x: np.ndarray, k: int) -> bool:
        if self.compiled_ is None:
            return super().update(x, k)
        return bool(self.compiled_.proba1(np.asarray(x, dtype=float)[self.columns_idx_]) > self.threshold_)


# ============================================================================================== references
def _steps_of(X: Any, n_labels: int, who: str) -> np.ndarray:
    """Step indices of the rows of X: its ``k`` column if a DataFrame has one, else 0..n−1."""
    if isinstance(X, pd.DataFrame) and "k" in X.columns:
        k = X["k"].to_numpy(dtype=np.int64)
    else:
        n = len(X)
        if n > n_labels:
            raise ValueError(f"{who}: {n} rows but only {n_labels} labelled steps")
        k = np.arange(n)
    if k.size and (k.min() < 0 or k.max() >= n_labels):
        raise ValueError(f"{who}: step index outside the {n_labels} labelled steps")
    return k


class ReferenceMixin:
    """What the reference (oracle) detectors and isolators share: they read the run's ground truth, the
    constructor argument named by ``truth_field`` (1-D, one entry per step), need no training and accept any
    feature layout; the decision of step ``k`` is ``decisions_[k]`` (made by ``_prepare``)."""

    is_oracle: ClassVar[bool] = True
    truth_field: ClassVar[str]

    def _truth(self) -> np.ndarray:
        v = np.asarray(getattr(self, self.truth_field))
        if v.ndim != 1:
            raise ValueError(f"{type(self).__name__}.{self.truth_field}: must be a 1-D array of the run's step "
                             f"{self.truth_field}")
        return v

    @abc.abstractmethod
    def _prepare(self) -> None:
        """Set ``decisions_`` (N,) from the truth."""

    def fit(self, X: Any, y: Any = None) -> Any:
        self._resolve_columns(X)  # type: ignore[attr-defined]
        self._prepare()
        return self

    def _decisions_at(self, X: Any) -> np.ndarray:
        """The decisions of the steps of the rows of X (:func:`_steps_of`)."""
        if not hasattr(self, "decisions_"):
            self._prepare()
        return self.decisions_[_steps_of(X, len(self.decisions_), type(self).__name__)]

    def _decision(self, k: int) -> Any:
        if not hasattr(self, "decisions_"):
            self._prepare()
        return self.decisions_[k]

    def _check_fitted(self) -> None:
        if not hasattr(self, "columns_idx_"):
            # a reference component needs no training: accept any feature layout
            self.columns_idx_ = np.zeros(0, dtype=np.intp)
            self.feature_names_in_ = np.zeros(0, dtype=object)
            self.columns_in_ = np.zeros(0, dtype=object)
            self.n_features_in_ = 0
            self._positional_ = False


def check_accuracy(who: str, a: Any) -> float:
    """``accuracy`` of a simulated reference component, checked to lie in [0, 1]."""
    if not (isinstance(a, int | float) and 0.0 <= a <= 1.0):
        raise ValueError(f"{who}.accuracy: must be in [0, 1], got {a!r}")
    return float(a)


class _ReferenceDetector(ReferenceMixin, Detector):
    """Base of the detectors that read ground-truth labels (reference cases only)."""

    truth_field: ClassVar[str] = "labels"

    def _prepare(self) -> None:
        self.decisions_ = self._truth().astype(bool)
        self.threshold_ = 0.5

    def score_samples(self, X: Any) -> np.ndarray:
        return self._decisions_at(X).astype(float)

    def update(self, x: np.ndarray, k: int) -> bool:
        return bool(self._decision(k))


class PerfectDetector(_ReferenceDetector):
    """The perfect oracle: flags exactly the labelled steps.

    Parameters
    ----------
    labels : array_like (N,) of bool
        The run's ground-truth labels (e.g. :func:`fdir.labels.step_labels`); required, so it cannot be used
        without passing the truth explicitly.
    """

    def __init__(self, labels: Any) -> None:
        self.labels = labels


class SimulatedDetector(_ReferenceDetector):
    """A detector of given accuracy: each step's decision is the label with probability ``accuracy``, else its
    negation (independent per step, drawn from ``numpy.random.default_rng(random_state)``).

    Parameters
    ----------
    labels : array_like (N,) of bool
        The run's ground-truth labels (required).
    accuracy : float
        Probability of a correct decision per step.
    random_state : int
    """

    def __init__(self, labels: Any, accuracy: float = 0.9, random_state: int = 0) -> None:
        self.labels = labels
        self.accuracy = accuracy
        self.random_state = random_state

    def _prepare(self) -> None:
        a = check_accuracy("SimulatedDetector", self.accuracy)
        lab = self._truth().astype(bool)
        flip = np.random.default_rng(self.random_state).random(len(lab)) >= a
        self.decisions_ = lab ^ flip
        self.threshold_ = 0.5


def extended_isolation_forest(ndim: int = 2, ntrees: int = 100, sample_size: int = 256, **params: Any) -> Any:
    """An unfitted ``isotree.IsolationForest`` with random hyperplane cuts (Hariri et al. 2021; the ``eif``
    preset), single-threaded and refusing missing values; ImportError with install instructions without isotree.

    Parameters
    ----------
    ndim : int
        Dimensions of each random hyperplane (>= 2: extended; 1 would be the plain forest).
    ntrees, sample_size : int
        isotree parameters.
    **params
        Any other isotree parameter.
    """
    if not (isinstance(ndim, int) and ndim >= 2):
        raise ValueError(f"eif.ndim: must be an integer >= 2, got {ndim!r}")
    isotree = import_isotree()
    kw: dict[str, Any] = {"nthreads": 1, "missing_action": "fail", **params}
    return isotree.IsolationForest(ndim=ndim, ntrees=ntrees, sample_size=sample_size, **kw)
