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

__all__ = ["FdirComponent", "NotFittedError", "Online"]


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
