"""Binary anomaly detectors (scikit-learn API; 1 = anomalous step, 0 = nominal).

Every detector has ``fit(X, y=None)``, ``score_samples(X)`` (anomaly score, **higher = more anomalous**, the
opposite sign of sklearn's outlier detectors), ``decision_function(X) = score_samples(X) − threshold_``
(> 0 flags), ``predict(X)`` (0/1) and the online ``update(x, k) -> bool`` (see :mod:`fdir._base`).

=====================  ===================================================================================
detector               method
=====================  ===================================================================================
``Chi2Gate``           model-based baseline: the sum of the per-sensor NIS (2 dof per direction sensor) of
                       one step, or its sum over the last N steps, against the χ² quantile
                       ``χ²_{1−α}(dof)`` at the design false-alarm rate α (``scipy.stats.chi2``); score
                       ``−ln P(χ²_dof > NIS)`` (closed form for even dof, :mod:`fdir._chi2`)
``IsolationForest``    Liu, Ting & Zhou (2008): mean path length to isolate a point in random axis-aligned
                       splits, ``s = 2^{−E h(x)/c(n)}`` (thesis Eq 8.2–8.4)
``ExtendedIF``         Hariri, Kind & Brunner (2021): random hyperplane cuts (``ndim >= 2``; isotree)
``LocalOutlierFactor`` Breunig et al. (2000): local reachability density relative to the k neighbours' (thesis
                       Eq 6.1–6.3), ``novelty=True``
``OneClassSVM``        Schölkopf et al. (2001): the support of the nominal data in an RBF feature space
``DecisionTree``       CART with the Gini index (thesis Eq 8.1), depths 5/10/20/100 as the thesis
``RandomForest``       Breiman (2001): bagged CART trees with random feature subsets
``SVM``                RBF support-vector classifier (Cortes & Vapnik 1995) on standardised features
``Simulated``          reads the label and reports it correctly with probability ``accuracy`` (seeded)
``Perfect``            reads the label (oracle; reference cases only)
=====================  ===================================================================================

The unsupervised detectors fit on nominal rows only (``y == 0`` when ``y`` is given), with one model per phase
(eclipse / sunlit, thesis §6.1) when ``split_phase``; their threshold is the ``1 − false_alarm_rate`` quantile
of the scores of a held-out calibration part of the nominal rows, so every detector is tuned to the same
design false-alarm rate as the χ² gate. Distance-based models (LOF, one-class SVM, SVM) standardise their
inputs first.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import pandas as pd
from scipy import stats

from fdir._base import FdirComponent
from fdir._chi2 import chi2_logsf
from fdir.features import FeatureMismatchError
from testbed.interfaces import DIRECTION_SENSORS

__all__ = [
    "Chi2Gate",
    "DecisionTreeDetector",
    "Detector",
    "ExtendedIsolationForestDetector",
    "IsolationForestDetector",
    "LOFDetector",
    "OneClassSVMDetector",
    "PerfectDetector",
    "RandomForestDetector",
    "SVMDetector",
    "SimulatedDetector",
    "import_isotree",
]


#: Fewest nominal rows a per-phase model is fitted on; a phase with fewer uses the model of all rows.
MIN_PHASE_ROWS = 200


def import_isotree() -> Any:
    """The optional ``isotree`` package, or an ImportError saying how to install it."""
    try:
        import isotree
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "ExtendedIsolationForestDetector needs the optional package 'isotree' (Extended Isolation Forest): "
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
class Chi2Gate(Detector):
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

    def _sensor_list(self) -> tuple[str, ...]:
        return tuple(self.sensors) if self.sensors is not None else DIRECTION_SENSORS

    def _default_columns(self) -> Sequence[str]:
        sens = self._sensor_list()
        if self.window == 1:
            return [f"nis_{s}" for s in sens] + [f"used_{s}" for s in sens]
        return [f"nis_w{self.window}_{s}" for s in sens] + [f"dof_w{self.window}_{s}" for s in sens]

    def fit(self, X: Any, y: Any = None) -> Chi2Gate:
        if not (isinstance(self.window, int) and self.window >= 1):
            raise ValueError(f"Chi2Gate.window: must be an integer >= 1, got {self.window!r}")
        alpha = _check_rate("Chi2Gate.false_alarm_rate", self.false_alarm_rate)
        self._resolve_columns(X)
        m = len(self._sensor_list())
        if len(self.columns_in_) != 2 * m:
            raise FeatureMismatchError("Chi2Gate: expected one NIS and one dof/used column per sensor")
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


# ============================================================================================== unsupervised
class _NoveltyDetector(Detector):
    """Fits on nominal rows, one model per phase, threshold from held-out nominal scores."""

    @abc.abstractmethod
    def _make(self, seed: int) -> Any:
        """Implemented by every concrete subclass."""

    @abc.abstractmethod
    def _raw(self, model: Any, Z: np.ndarray) -> np.ndarray:
        """Raw anomaly score of the model (higher = more anomalous)."""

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

    def fit(self, X: Any, y: Any = None) -> _NoveltyDetector:
        alpha = _check_rate(f"{type(self).__name__}.false_alarm_rate", self.false_alarm_rate)
        cal = self.calibration_fraction
        if not (isinstance(cal, int | float) and 0.0 < cal < 1.0):
            raise ValueError(f"{type(self).__name__}.calibration_fraction: must be in (0, 1), got {cal!r}")
        Z = self._resolve_columns(X)
        names = list(self.feature_names_in_)
        if self.split_phase:
            if "eclipse" not in names:
                raise FeatureMismatchError(f"{type(self).__name__}.split_phase: needs an 'eclipse' column")
            self.phase_idx_ = names.index("eclipse")
        phase = self._phase_of(X)
        nominal = np.ones(len(Z), dtype=bool) if y is None else (np.asarray(y).astype(int) == 0)
        rng = np.random.default_rng(self.random_state)
        self.models_: dict[int, Any] = {}
        self.thresholds_: dict[int, float] = {}
        self.shared_phases_: list[int] = []
        for p in ((0, 1) if self.split_phase else (0,)):
            sel = nominal if phase is None else nominal & (phase == bool(p))
            if sel.sum() < MIN_PHASE_ROWS:
                sel = nominal  # a phase the training data hardly has shares the joint model
                self.shared_phases_.append(p)
            rows = Z[sel]
            if len(rows) < MIN_PHASE_ROWS:
                raise ValueError(f"{type(self).__name__}.fit: only {len(rows)} nominal rows (need {MIN_PHASE_ROWS})")
            order = rng.permutation(len(rows))
            n_cal = max(1, int(round(cal * len(rows))))
            cal_rows = rows[order[:n_cal]]
            fit_rows = rows[order[n_cal:]]
            if len(fit_rows) > self.max_train:
                fit_rows = fit_rows[: self.max_train]
            model = self._make(int(rng.integers(2**31 - 1)))
            model.fit(fit_rows)
            self.models_[p] = model
            self.thresholds_[p] = float(np.quantile(self._raw(model, cal_rows), 1.0 - alpha))
        self.threshold_ = 0.0
        self.compiled_ = {p: self._compile(m) for p, m in self.models_.items()}
        return self

    def _compile(self, model: Any) -> Any:
        """A cheap per-sample scorer of a fitted model (None: use the batch method on one row)."""
        return None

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
            out[:] = self._raw(self.models_[0], Z) - self.thresholds_[0]
            return out
        for p in (0, 1):
            sel = phase == bool(p)
            if sel.any():
                out[sel] = self._raw(self.models_[p], Z[sel]) - self.thresholds_[p]
        return out


class IsolationForestDetector(_NoveltyDetector):
    """Isolation Forest (Liu et al. 2008; thesis Eq 8.2–8.4) on nominal data; score ``−score_samples``.

    Parameters
    ----------
    n_estimators, max_samples : sklearn ``IsolationForest`` parameters.
    false_alarm_rate : float
        Design false-alarm rate (threshold quantile on held-out nominal rows).
    split_phase : bool
        One forest per phase (eclipse / sunlit).
    max_train : int
        At most this many nominal rows per phase for fitting.
    calibration_fraction : float
        Share of the nominal rows held out to set the threshold.
    random_state : int
    columns : names / patterns or None
    """

    def __init__(self, n_estimators: int = 100, max_samples: Any = "auto", false_alarm_rate: float = 0.01,
                 split_phase: bool = True, max_train: int = 50_000, calibration_fraction: float = 0.2,
                 random_state: int = 0, columns: Any = None) -> None:
        self.n_estimators = n_estimators
        self.max_samples = max_samples
        self.false_alarm_rate = false_alarm_rate
        self.split_phase = split_phase
        self.max_train = max_train
        self.calibration_fraction = calibration_fraction
        self.random_state = random_state
        self.columns = columns

    def _make(self, seed: int) -> Any:
        from sklearn.ensemble import IsolationForest

        return IsolationForest(n_estimators=self.n_estimators, max_samples=self.max_samples, random_state=seed)

    def _raw(self, model: Any, Z: np.ndarray) -> np.ndarray:
        return -model.score_samples(Z)

    def _compile(self, model: Any) -> Any:
        from fdir._neighbours import CompiledIsolationForest

        return CompiledIsolationForest.from_sklearn(model).score


class ExtendedIsolationForestDetector(_NoveltyDetector):
    """Extended Isolation Forest (Hariri et al. 2021) through ``isotree`` (optional; imported lazily).

    Parameters
    ----------
    ndim : int
        Dimensions of each random hyperplane (>= 2: extended; 1 would be the plain forest).
    ntrees, sample_size : isotree parameters.
    Other parameters as :class:`IsolationForestDetector`.
    """

    def __init__(self, ndim: int = 2, ntrees: int = 100, sample_size: int = 256, false_alarm_rate: float = 0.01,
                 split_phase: bool = True, max_train: int = 50_000, calibration_fraction: float = 0.2,
                 random_state: int = 0, columns: Any = None) -> None:
        self.ndim = ndim
        self.ntrees = ntrees
        self.sample_size = sample_size
        self.false_alarm_rate = false_alarm_rate
        self.split_phase = split_phase
        self.max_train = max_train
        self.calibration_fraction = calibration_fraction
        self.random_state = random_state
        self.columns = columns

    def fit(self, X: Any, y: Any = None) -> ExtendedIsolationForestDetector:
        if not (isinstance(self.ndim, int) and self.ndim >= 2):
            raise ValueError(f"ExtendedIsolationForestDetector.ndim: must be an integer >= 2, got {self.ndim!r}")
        import_isotree()
        return super().fit(X, y)

    def _make(self, seed: int) -> Any:
        isotree = import_isotree()
        return isotree.IsolationForest(ndim=self.ndim, ntrees=self.ntrees, sample_size=self.sample_size,
                                       random_seed=seed, nthreads=1, missing_action="fail")

    def _raw(self, model: Any, Z: np.ndarray) -> np.ndarray:
        return np.asarray(model.predict(np.ascontiguousarray(Z, dtype=float), output="score"), dtype=float)


class LOFDetector(_NoveltyDetector):
    """Local outlier factor (Breunig et al. 2000; thesis Eq 6.1–6.3), ``novelty=True``, standardised inputs.

    Parameters
    ----------
    n_neighbors : int
        ``MinPts``.
    max_train : int
        Nominal rows per phase kept as the reference set (neighbour queries cost grows with it).
    Other parameters as :class:`IsolationForestDetector`.
    """

    def __init__(self, n_neighbors: int = 20, false_alarm_rate: float = 0.01, split_phase: bool = True,
                 max_train: int = 10_000, calibration_fraction: float = 0.2, random_state: int = 0,
                 columns: Any = None) -> None:
        self.n_neighbors = n_neighbors
        self.false_alarm_rate = false_alarm_rate
        self.split_phase = split_phase
        self.max_train = max_train
        self.calibration_fraction = calibration_fraction
        self.random_state = random_state
        self.columns = columns

    def _make(self, seed: int) -> Any:
        from sklearn.neighbors import LocalOutlierFactor
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        return make_pipeline(StandardScaler(), LocalOutlierFactor(n_neighbors=self.n_neighbors, novelty=True))

    def _raw(self, model: Any, Z: np.ndarray) -> np.ndarray:
        return -model.score_samples(Z)

    def _compile(self, model: Any) -> Any:
        from fdir._neighbours import CompiledLOF

        return CompiledLOF.from_sklearn(model).lof


class OneClassSVMDetector(_NoveltyDetector):
    """One-class SVM (Schölkopf et al. 2001), RBF kernel, standardised inputs; score ``−decision_function``.

    Parameters
    ----------
    nu, gamma : sklearn ``OneClassSVM`` parameters.
    max_train : int
        Nominal rows per phase for fitting (the fit is quadratic in it).
    Other parameters as :class:`IsolationForestDetector`.
    """

    def __init__(self, nu: float = 0.01, gamma: Any = "scale", false_alarm_rate: float = 0.01,
                 split_phase: bool = True, max_train: int = 5_000, calibration_fraction: float = 0.2,
                 random_state: int = 0, columns: Any = None) -> None:
        self.nu = nu
        self.gamma = gamma
        self.false_alarm_rate = false_alarm_rate
        self.split_phase = split_phase
        self.max_train = max_train
        self.calibration_fraction = calibration_fraction
        self.random_state = random_state
        self.columns = columns

    def _make(self, seed: int) -> Any:
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import OneClassSVM

        return make_pipeline(StandardScaler(), OneClassSVM(nu=self.nu, gamma=self.gamma))

    def _raw(self, model: Any, Z: np.ndarray) -> np.ndarray:
        return -model.decision_function(Z)


# ============================================================================================== supervised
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


class _SupervisedDetector(Detector):
    """A binary classifier; score = probability of the anomalous class (threshold 0.5)."""

    @abc.abstractmethod
    def _make(self) -> Any:
        """Implemented by every concrete subclass."""

    def fit(self, X: Any, y: Any = None) -> _SupervisedDetector:
        if y is None:
            raise ValueError(f"{type(self).__name__}.fit: supervised, needs labels y")
        Z = self._resolve_columns(X)
        yy = np.asarray(y).astype(np.int64)
        if yy.shape != (len(Z),):
            raise ValueError(f"{type(self).__name__}.fit: y must have shape ({len(Z)},), got {yy.shape}")
        if len(np.unique(yy)) < 2:
            raise ValueError(f"{type(self).__name__}.fit: needs both nominal (0) and anomalous (1) rows")
        rng = np.random.default_rng(self.random_state)
        idx = _subsample(yy, self.max_train, rng)
        self.model_ = self._make()
        self.model_.fit(Z[idx], yy[idx])
        self.threshold_ = 0.5
        self._compile()
        return self

    def _compile(self) -> None:
        """Prepare a cheap per-step form (tree ensembles)."""

    def score_samples(self, X: Any) -> np.ndarray:
        Z = self._select(X)
        return self.model_.predict_proba(Z)[:, 1]


class _TreeDetector(_SupervisedDetector):
    def _compile(self) -> None:
        from fdir._trees import CompiledForest

        self.compiled_ = CompiledForest.from_sklearn(self.model_)

    def update(self, x: np.ndarray, k: int) -> bool:
        return bool(self.compiled_.proba1(np.asarray(x, dtype=float)[self.columns_idx_]) > self.threshold_)


class DecisionTreeDetector(_TreeDetector):
    """CART decision tree (Gini index, thesis Eq 8.1).

    Parameters
    ----------
    max_depth : int or None
        Tree depth (the thesis compared 5, 10, 20 and 100).
    class_weight : sklearn ``class_weight``.
    max_train : int
        Rows used for fitting at most (class-stratified seeded subsample).
    random_state : int
    columns : names / patterns or None
    """

    def __init__(self, max_depth: int | None = 10, class_weight: Any = None, max_train: int = 1_000_000,
                 random_state: int = 0, columns: Any = None) -> None:
        self.max_depth = max_depth
        self.class_weight = class_weight
        self.max_train = max_train
        self.random_state = random_state
        self.columns = columns

    def _make(self) -> Any:
        from sklearn.tree import DecisionTreeClassifier

        return DecisionTreeClassifier(max_depth=self.max_depth, class_weight=self.class_weight,
                                      random_state=self.random_state)


class RandomForestDetector(_TreeDetector):
    """Random forest (Breiman 2001).

    Parameters
    ----------
    n_estimators, max_depth, min_samples_leaf, class_weight : sklearn ``RandomForestClassifier`` parameters.
    max_train, random_state, columns : as :class:`DecisionTreeDetector`.
    n_jobs : int
        Threads for fitting and batch prediction (results do not depend on it).
    """

    def __init__(self, n_estimators: int = 100, max_depth: int | None = None, min_samples_leaf: int = 1,
                 class_weight: Any = None, max_train: int = 200_000, random_state: int = 0,
                 columns: Any = None, n_jobs: int = 1) -> None:
        self.n_estimators = n_estimators
        self.max_depth = max_depth
        self.min_samples_leaf = min_samples_leaf
        self.class_weight = class_weight
        self.max_train = max_train
        self.random_state = random_state
        self.columns = columns
        self.n_jobs = n_jobs

    def _make(self) -> Any:
        from sklearn.ensemble import RandomForestClassifier

        return RandomForestClassifier(n_estimators=self.n_estimators, max_depth=self.max_depth,
                                      min_samples_leaf=self.min_samples_leaf, class_weight=self.class_weight,
                                      random_state=self.random_state, n_jobs=self.n_jobs)


class SVMDetector(_SupervisedDetector):
    """RBF support-vector classifier on standardised features; score = signed margin (threshold 0).

    Parameters
    ----------
    C, gamma, class_weight : sklearn ``SVC`` parameters.
    max_train : int
        Rows used for fitting (class-stratified seeded subsample; the fit is quadratic in it).
    random_state, columns : as :class:`DecisionTreeDetector`.
    """

    def __init__(self, C: float = 1.0, gamma: Any = "scale", class_weight: Any = None, max_train: int = 5_000,
                 random_state: int = 0, columns: Any = None) -> None:
        self.C = C
        self.gamma = gamma
        self.class_weight = class_weight
        self.max_train = max_train
        self.random_state = random_state
        self.columns = columns

    def _make(self) -> Any:
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVC

        return make_pipeline(StandardScaler(), SVC(C=self.C, gamma=self.gamma, class_weight=self.class_weight,
                                                   random_state=self.random_state))

    def fit(self, X: Any, y: Any = None) -> SVMDetector:
        super().fit(X, y)
        self.threshold_ = 0.0
        return self

    def score_samples(self, X: Any) -> np.ndarray:
        Z = self._select(X)
        return self.model_.decision_function(Z)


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


class _ReferenceDetector(Detector):
    """Base of the detectors that read ground-truth labels (reference cases only)."""

    is_oracle: ClassVar[bool] = True

    def _labels(self) -> np.ndarray:
        lab = np.asarray(self.labels)
        if lab.ndim != 1:
            raise ValueError(f"{type(self).__name__}.labels: must be a 1-D array of the run's step labels")
        return lab.astype(bool)

    def fit(self, X: Any, y: Any = None) -> _ReferenceDetector:
        self._resolve_columns(X)
        self._prepare()
        self.threshold_ = 0.5
        return self

    def _prepare(self) -> None:
        self.decisions_ = self._labels()

    def _ensure(self) -> None:
        if not hasattr(self, "decisions_"):
            self._prepare()
            self.threshold_ = 0.5

    def score_samples(self, X: Any) -> np.ndarray:
        self._ensure()
        return self.decisions_[_steps_of(X, len(self.decisions_), type(self).__name__)].astype(float)

    def update(self, x: np.ndarray, k: int) -> bool:
        self._ensure()
        return bool(self.decisions_[k])

    def _check_fitted(self) -> None:
        if not hasattr(self, "columns_idx_"):
            # a reference detector needs no training: accept any feature layout
            self.columns_idx_ = np.zeros(0, dtype=np.intp)
            self.feature_names_in_ = np.zeros(0, dtype=object)
            self.columns_in_ = np.zeros(0, dtype=object)
            self.n_features_in_ = 0
            self._positional_ = False
            self._any_layout_ = True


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
        a = self.accuracy
        if not (isinstance(a, int | float) and 0.0 <= a <= 1.0):
            raise ValueError(f"SimulatedDetector.accuracy: must be in [0, 1], got {a!r}")
        lab = self._labels()
        flip = np.random.default_rng(self.random_state).random(len(lab)) >= a
        self.decisions_ = lab ^ flip
