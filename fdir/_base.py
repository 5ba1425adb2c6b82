"""What detectors and isolators share: sklearn-style parameters, column selection, the online adapter.

Every detector and isolator is a scikit-learn estimator (``BaseEstimator``: the constructor stores keyword
parameters as given, ``fit`` validates and learns, fitted state ends in ``_``; ``get_params``/``clone``
work), so it composes with sklearn tools. Columns: a component trained on a DataFrame records
``feature_names_in_`` (all columns it was given) and ``columns_in_`` (the ones it uses, from its ``columns``
parameter: names or ``fnmatch`` patterns such as ``"nis_*"``; ``None`` = all). Prediction accepts a DataFrame
(columns picked by name) or an array in the ``feature_names_in_`` layout.

Online use: ``update(x, k)`` takes one feature vector ``x`` (d,) in the ``feature_names_in_`` layout and the
step index ``k`` and returns the decision (detector: bool; isolator: target name or None). The default
implementation calls the batch method on one row; components with a cheap per-step form override it.
:class:`Online` is the adapter a pipeline uses: it maps the extractor's feature vector onto the component's
layout once, and measures nothing itself (the pipeline records costs).

Oracles (``is_oracle = True``) read ground truth; they take the telemetry's labels as a required constructor
argument and a :class:`fdir.pipeline.Pipeline` refuses them unless built with ``reference=True``.
"""

from __future__ import annotations

import abc
import fnmatch
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator

from fdir.features import FeatureMismatchError

__all__ = ["FdirComponent", "NotFittedError", "Online", "Preset", "SupervisedMeta", "clone_seeded", "compiled_forest",
           "final_step"]


class NotFittedError(RuntimeError):
    """A detector or isolator was used before ``fit``."""


def _names_of(X: Any) -> list[str] | None:
    if isinstance(X, pd.DataFrame):
        return [str(c) for c in X.columns]
    return None


class FdirComponent(BaseEstimator, abc.ABC):
    """Base of detectors and isolators (see the module docstring).

    Class attributes: ``is_oracle`` (reads ground truth), ``kind`` ("detector" / "isolator").
    """

    is_oracle: ClassVar[bool] = False
    kind: ClassVar[str] = "component"
    columns: Any = None

    # ------------------------------------------------------------------------------------------ columns
    def _default_columns(self) -> Sequence[str] | None:
        """Columns used when ``columns`` is None (None: all)."""
        return None

    def _resolve_columns(self, X: Any) -> np.ndarray:
        """At fit: record the input layout and the used columns; return the used block (n, m) as float."""
        names = _names_of(X)
        arr = X.to_numpy(dtype=float) if names is not None else np.asarray(X, dtype=float)
        if arr.ndim != 2:
            raise ValueError(f"{type(self).__name__}.fit: X must be 2-D, got shape {arr.shape}")
        if names is None:
            names = [f"x{i}" for i in range(arr.shape[1])]
            self._positional_ = True
        else:
            self._positional_ = False
        self.feature_names_in_ = np.asarray(names, dtype=object)
        self.n_features_in_ = arr.shape[1]
        wanted = self.columns if self.columns is not None else self._default_columns()
        if wanted is None:
            used = list(names)
        else:
            if isinstance(wanted, str):
                wanted = (wanted,)
            used = []
            for pat in wanted:
                hits = [n for n in names if fnmatch.fnmatchcase(n, pat)]
                if not hits:
                    raise FeatureMismatchError(
                        f"{type(self).__name__}.columns: no input column matches {pat!r} "
                        f"(inputs: {', '.join(names[:12])}{', …' if len(names) > 12 else ''})")
                used += [h for h in hits if h not in used]
        self.columns_in_ = np.asarray(used, dtype=object)
        index = {n: i for i, n in enumerate(names)}
        self.columns_idx_ = np.asarray([index[n] for n in used], dtype=np.intp)
        return arr[:, self.columns_idx_]

    def _check_fitted(self) -> None:
        if not hasattr(self, "columns_idx_"):
            raise NotFittedError(f"{type(self).__name__}: call fit first")

    def _select(self, X: Any) -> np.ndarray:
        """The used columns of X (DataFrame by name, array in the ``feature_names_in_`` layout)."""
        self._check_fitted()
        names = _names_of(X)
        if names is not None:
            missing = [c for c in self.columns_in_ if c not in set(names)]
            if missing:
                raise FeatureMismatchError(f"{type(self).__name__}: input lacks the columns it was trained on: "
                                           f"{missing[:8]}")
            return X[list(self.columns_in_)].to_numpy(dtype=float)
        arr = np.asarray(X, dtype=float)
        if arr.ndim == 1:
            arr = arr[None]
        if arr.shape[1] != self.n_features_in_:
            raise FeatureMismatchError(f"{type(self).__name__}: X has {arr.shape[1]} columns, the model was "
                                       f"trained on {self.n_features_in_}")
        return arr[:, self.columns_idx_]

    def _column(self, name: str) -> int:
        """Position of a used column by name (in the selected block)."""
        hits = np.flatnonzero(self.columns_in_ == name)
        if hits.size == 0:
            raise FeatureMismatchError(f"{type(self).__name__}: needs column {name!r}")
        return int(hits[0])

    # ------------------------------------------------------------------------------------------ online
    @abc.abstractmethod
    def update(self, x: np.ndarray, k: int) -> Any:
        """Decision for one feature vector (d,) at step ``k`` (default: the batch method on one row)."""


class Online:
    """Adapter driving a fitted component step by step from an extractor's feature vectors.

    Parameters
    ----------
    component : FdirComponent
        A fitted detector or isolator.
    feature_names : sequence of str
        The column names of the vectors it will receive (the extractor's ``names_``).
    """

    def __init__(self, component: FdirComponent, feature_names: Sequence[str]) -> None:
        self.component = component
        component._check_fitted()
        names = list(feature_names)
        trained = [str(c) for c in component.feature_names_in_]
        if component.is_oracle:
            self.map_ = None  # references read the label of step k, not the features
        elif getattr(component, "_positional_", False):
            if len(trained) != len(names):
                raise FeatureMismatchError(f"{type(component).__name__}: trained on {len(trained)} unnamed "
                                           f"columns, the pipeline's features have {len(names)}")
            self.map_ = None
        elif trained == names:
            self.map_ = None
        else:
            index = {n: i for i, n in enumerate(names)}
            missing = [c for c in trained if c not in index]
            if missing:
                raise FeatureMismatchError(
                    f"{type(component).__name__}: trained on features the pipeline does not compute: "
                    f"{missing[:8]}{' …' if len(missing) > 8 else ''}")
            self.map_ = np.asarray([index[c] for c in trained], dtype=np.intp)

    def __call__(self, x: np.ndarray, k: int) -> Any:
        return self.component.update(x if self.map_ is None else x[self.map_], k)

    def batch(self, X: np.ndarray) -> np.ndarray:
        """The component's batch decisions on an (N, d) array of the pipeline's features."""
        Z = X if self.map_ is None else X[:, self.map_]
        return self.component.predict(Z)


# ---------------------------------------------------------------------------------------------- meta-estimators
def final_step(model: Any) -> Any:
    """The last step of a scikit-learn ``Pipeline`` (the model itself otherwise)."""
    steps = getattr(model, "steps", None)
    return steps[-1][1] if steps else model


def clone_seeded(estimator: Any, seed: int, who: str, needs: Sequence[str] = ("fit",)) -> Any:
    """A clone of ``estimator`` (scikit-learn ``clone``) whose unset ``random_state`` parameters are ``seed``.

    Parameters
    ----------
    estimator : object
        The model given to a meta-detector or meta-isolator (``estimator=...``); never modified.
    seed : int
        Given to every ``random_state`` parameter (also nested: ``svc__random_state``) that is ``None``, so a
        fit is deterministic without overriding a seed the caller chose (as ``sklearn.ensemble`` seeds its
        base estimators).
    who : str
        Name used in the error message (``"ClassifierDetector.estimator"``).
    needs : sequence of str
        Methods the estimator must have.
    """
    from sklearn.base import clone

    if estimator is None:
        raise ValueError(f"{who}: required (a scikit-learn style model, e.g. RandomForestClassifier())")
    missing = [m for m in needs if not callable(getattr(estimator, m, None))]
    if missing:
        raise TypeError(f"{who}: {type(estimator).__name__} has no {', '.join(missing)}()")
    model = clone(estimator)
    if hasattr(model, "get_params"):
        unset = {k: int(seed) for k, v in model.get_params(deep=True).items()
                 if (k == "random_state" or k.endswith("__random_state")) and v is None}
        if unset:
            model.set_params(**unset)
    return model


def compiled_forest(model: Any) -> Any:
    """The compiled per-sample form (:class:`fdir._trees.CompiledForest`) of a fitted single-output decision
    tree, random forest or extra-trees classifier given bare (not inside a ``Pipeline``); ``None`` for any other
    model (it is then scored by its own ``predict_proba``)."""
    from sklearn.ensemble import ExtraTreesClassifier, RandomForestClassifier
    from sklearn.tree import DecisionTreeClassifier

    if not isinstance(model, DecisionTreeClassifier | RandomForestClassifier | ExtraTreesClassifier):
        return None
    if getattr(model, "n_outputs_", 1) != 1:
        return None
    from fdir._trees import CompiledForest

    return CompiledForest.from_sklearn(model)


class SupervisedMeta:
    """What the classifier meta-detector and meta-isolator share: their parameters and the checked start of
    ``fit`` (mixed in before :class:`FdirComponent`; the parameters are documented on the concrete classes)."""

    def __init__(self, estimator: Any = None, max_train: int = 1_000_000, random_state: int = 0,
                 columns: Any = None) -> None:
        self.estimator = estimator
        self.max_train = max_train
        self.random_state = random_state
        self.columns = columns

    def _fit_inputs(self, X: Any, y: Any, dtype: Any, needs_y: str) -> tuple[Any, np.ndarray, np.ndarray]:
        """(seeded clone of ``estimator``, used columns (n, m), ``y`` as ``dtype`` (n,)), checked."""
        who = type(self).__name__
        if y is None:
            raise ValueError(f"{who}.fit: {needs_y}")
        model = clone_seeded(self.estimator, self.random_state, f"{who}.estimator", ("fit", "predict"))
        Z = self._resolve_columns(X)  # type: ignore[attr-defined]
        yy = np.asarray(y).astype(dtype)
        if yy.shape != (len(Z),):
            raise ValueError(f"{who}.fit: y must have shape ({len(Z)},), got {yy.shape}")
        return model, Z, yy


def _import(path: str) -> Any:
    import importlib

    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


class Preset:
    """A named configuration of a meta-detector or meta-isolator, as the registries hold them.

    ``Preset(ClassifierDetector, "sklearn.tree:DecisionTreeClassifier", max_depth=5)()`` is
    ``ClassifierDetector(estimator=DecisionTreeClassifier(max_depth=5))``. Calling a preset with keyword
    overrides sends the meta class's own parameters (``max_train``, ``columns``, …) to it and every other one
    to the wrapped model: ``DETECTORS["rf"](n_estimators=50, max_train=10_000)``.

    Parameters
    ----------
    meta : type
        The meta class (:class:`fdir.detectors.ClassifierDetector`, :class:`fdir.detectors.OutlierDetector`,
        :class:`fdir.isolators.ClassifierIsolator`).
    estimator : str or callable
        The wrapped model's class as ``"module:Class"`` (imported on first call, so the registry stays cheap to
        import) or any callable returning a model.
    scaled : bool
        Wrap the model as ``make_pipeline(StandardScaler(), model)`` (distance- and kernel-based models).
    meta_params : dict, optional
        Parameters of the meta class that differ from its defaults.
    **estimator_params
        Parameters of the wrapped model.
    """

    def __init__(self, meta: type, estimator: Any, *, scaled: bool = False, meta_params: dict[str, Any] | None = None,
                 **estimator_params: Any) -> None:
        self.meta = meta
        self.estimator = estimator
        self.scaled = scaled
        self.meta_params = dict(meta_params or {})
        self.estimator_params = estimator_params

    def make_estimator(self, **params: Any) -> Any:
        """A new wrapped model with the preset's parameters updated by ``params``."""
        factory = _import(self.estimator) if isinstance(self.estimator, str) else self.estimator
        model = factory(**{**self.estimator_params, **params})
        if self.scaled:
            from sklearn.pipeline import make_pipeline
            from sklearn.preprocessing import StandardScaler

            model = make_pipeline(StandardScaler(), model)
        return model

    def __call__(self, **params: Any) -> Any:
        own = set(self.meta._get_param_names())
        meta_kw = {**self.meta_params, **{k: v for k, v in params.items() if k in own}}
        inner = {k: v for k, v in params.items() if k not in own}
        if "estimator" in meta_kw:
            if inner:
                raise TypeError(f"{self.meta.__name__}: estimator= given, so {sorted(inner)} are not parameters of it")
            return self.meta(**meta_kw)
        return self.meta(estimator=self.make_estimator(**inner), **meta_kw)

    def __repr__(self) -> str:
        est = self.estimator if isinstance(self.estimator, str) else getattr(self.estimator, "__name__", "?")
        args = ", ".join(f"{k}={v!r}" for k, v in self.estimator_params.items())
        return f"Preset({self.meta.__name__}, {est}({args}){', scaled' if self.scaled else ''})"
