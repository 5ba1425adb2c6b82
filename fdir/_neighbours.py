"""Compiled per-sample scoring of fitted scikit-learn LocalOutlierFactor and IsolationForest models.

A ``score_samples`` call on one row costs 10–90 ms in scikit-learn (input validation, thread pools,
chunking); the same arithmetic on the fitted arrays in a numba loop costs tens of microseconds. Used by the
online (per-step) forms only; batch scoring stays with scikit-learn, and the tests check both agree.

* LOF (Breunig et al. 2000), as ``LocalOutlierFactor.score_samples`` computes it: the k nearest training
  points ``N_k(x)`` (Euclidean), ``reach(x, o) = max(d(x, o), k-dist(o))``,
  ``lrd(x) = 1 / (mean_o reach(x, o) + 1e-10)``, ``LOF(x) = mean_o lrd(o) / lrd(x)``.
* Isolation Forest (Liu et al. 2008), as ``IsolationForest.score_samples``: per tree the depth of x's leaf
  plus ``c(n_leaf)``, ``s = 2^(−mean depth / c(max_samples))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

__all__ = ["CompiledIsolationForest", "CompiledLOF"]


@njit(cache=True)
def _lof_value(x, fit_X, kdist, lrd, k):
    n = fit_X.shape[0]
    d_dim = fit_X.shape[1]
    best_d = np.full(k, np.inf)
    best_i = np.full(k, -1, dtype=np.int64)
    for i in range(n):
        acc = 0.0
        for j in range(d_dim):
            t = x[j] - fit_X[i, j]
            acc += t * t
        if acc < best_d[k - 1]:
            # insertion into the sorted list of the k best
            p = k - 1
            while p > 0 and best_d[p - 1] > acc:
                best_d[p] = best_d[p - 1]
                best_i[p] = best_i[p - 1]
                p -= 1
            best_d[p] = acc
            best_i[p] = i
    reach = 0.0
    lrd_o = 0.0
    for q in range(k):
        d = math.sqrt(best_d[q])
        kd = kdist[best_i[q]]
        reach += d if d > kd else kd
        lrd_o += lrd[best_i[q]]
    lrd_x = 1.0 / (reach / k + 1e-10)
    return (lrd_o / k) / lrd_x


@dataclass
class CompiledLOF:
    """Fitted arrays of a (scaler +) LocalOutlierFactor(novelty=True)."""

    mean: np.ndarray
    scale: np.ndarray
    fit_X: np.ndarray
    kdist: np.ndarray
    lrd: np.ndarray
    k: int

    @classmethod
    def from_sklearn(cls, model: Any) -> CompiledLOF:
        """From a fitted ``LocalOutlierFactor`` or a ``Pipeline(StandardScaler, LocalOutlierFactor)``."""
        steps = list(model) if hasattr(model, "steps") else [model]
        lof = steps[-1]
        if getattr(lof, "metric", "minkowski") not in ("minkowski", "euclidean") or getattr(lof, "p", 2) != 2:
            raise ValueError("CompiledLOF: only the Euclidean metric")
        d = lof._fit_X.shape[1]
        mean, scale = np.zeros(d), np.ones(d)
        if len(steps) == 2:
            mean = np.asarray(steps[0].mean_, dtype=float)
            scale = np.asarray(steps[0].scale_, dtype=float)
        elif len(steps) > 2:
            raise ValueError("CompiledLOF: a LOF, or a StandardScaler followed by a LOF")
        k = int(lof.n_neighbors_)
        return cls(mean, scale, np.ascontiguousarray(lof._fit_X, dtype=float),
                   np.ascontiguousarray(lof._distances_fit_X_[:, k - 1], dtype=float),
                   np.ascontiguousarray(lof._lrd, dtype=float), k)

    def lof(self, x: np.ndarray) -> float:
        """The LOF of one sample (= ``−score_samples``)."""
        z = (np.asarray(x, dtype=float) - self.mean) / self.scale
        return float(_lof_value(z, self.fit_X, self.kdist, self.lrd, self.k))


@njit(cache=True)
def _iforest_depth(x, roots, left, right, feature, threshold, leaf_extra):
    total = 0.0
    for t in range(roots.shape[0]):
        node = roots[t]
        depth = 0.0
        while left[node] >= 0:
            if x[feature[node]] <= threshold[node]:
                node = left[node]
            else:
                node = right[node]
            depth += 1.0
        total += depth + leaf_extra[node]
    return total


def _average_path_length(n: np.ndarray) -> np.ndarray:
    """``c(n)`` of Liu et al. (2008) as scikit-learn computes it (thesis Eq 8.3–8.4)."""
    n = np.asarray(n, dtype=float)
    out = np.zeros_like(n)
    m2 = n == 2
    big = n > 2
    out[m2] = 1.0
    out[big] = 2.0 * (np.log(n[big] - 1.0) + np.euler_gamma) - 2.0 * (n[big] - 1.0) / n[big]
    return out


@dataclass
class CompiledIsolationForest:
    """Flattened trees of a fitted ``IsolationForest`` (features mapped to the input columns)."""

    roots: np.ndarray
    left: np.ndarray
    right: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    leaf_extra: np.ndarray
    norm: float

    @classmethod
    def from_sklearn(cls, model: Any) -> CompiledIsolationForest:
        roots, lefts, rights, feats, thrs, extra = [], [], [], [], [], []
        offset = 0
        for est, cols in zip(model.estimators_, model.estimators_features_, strict=True):
            tr = est.tree_
            lf = tr.children_left.astype(np.int64)
            rt = tr.children_right.astype(np.int64)
            roots.append(offset)
            lefts.append(np.where(lf >= 0, lf + offset, -1))
            rights.append(np.where(rt >= 0, rt + offset, -1))
            f = np.maximum(tr.feature, 0)
            feats.append(np.asarray(cols, dtype=np.int64)[f])
            thrs.append(tr.threshold.astype(np.float64))
            extra.append(np.where(lf < 0, _average_path_length(tr.n_node_samples), 0.0))
            offset += tr.node_count
        norm = float(len(model.estimators_) * _average_path_length(np.array([model.max_samples_]))[0])
        return cls(np.asarray(roots, dtype=np.int64), np.concatenate(lefts), np.concatenate(rights),
                   np.concatenate(feats), np.concatenate(thrs), np.concatenate(extra), norm)

    def score(self, x: np.ndarray) -> float:
        """``−score_samples`` of one sample: ``2^(−Σ depth / (n_trees c(max_samples)))``."""
        xf = np.asarray(x, dtype=np.float32).astype(np.float64)
        d = _iforest_depth(xf, self.roots, self.left, self.right, self.feature, self.threshold, self.leaf_extra)
        return float(2.0 ** (-d / self.norm))
