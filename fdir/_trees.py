"""A compiled per-sample form of fitted scikit-learn decision trees and random forests.

``sklearn``'s ``predict_proba`` on one row costs ~0.3 ms (tree) to ~5 ms (forest of 100) of call overhead
(DESIGN.md "Budget"); traversing the same node arrays in a numba loop costs microseconds. The compiled form
reproduces ``predict_proba`` exactly: inputs are rounded to float32 first, as sklearn's trees do, and each
tree's leaf values are normalised to class fractions and averaged over the trees (checked in the tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

__all__ = ["CompiledForest"]


@njit(cache=True)
def _forest_proba(x, roots, left, right, feature, threshold, value, out):
    n_classes = value.shape[1]
    for c in range(n_classes):
        out[c] = 0.0
    for t in range(roots.shape[0]):
        node = roots[t]
        while left[node] >= 0:
            if x[feature[node]] <= threshold[node]:
                node = left[node]
            else:
                node = right[node]
        for c in range(n_classes):
            out[c] += value[node, c]
    inv = 1.0 / roots.shape[0]
    for c in range(n_classes):
        out[c] *= inv


@dataclass
class CompiledForest:
    """Flattened node arrays of one tree or a forest (children −1 at leaves; node ids offset per tree)."""

    roots: np.ndarray
    left: np.ndarray
    right: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    value: np.ndarray
    classes: np.ndarray

    @classmethod
    def from_sklearn(cls, model: Any) -> CompiledForest:
        """From a fitted ``DecisionTreeClassifier`` or ``RandomForestClassifier`` (single output)."""
        trees = [model] if hasattr(model, "tree_") else list(model.estimators_)
        roots, lefts, rights, feats, thrs, vals = [], [], [], [], [], []
        offset = 0
        n_classes = len(model.classes_)
        for est in trees:
            tr = est.tree_
            n = tr.node_count
            lf = tr.children_left.astype(np.int64)
            rt = tr.children_right.astype(np.int64)
            roots.append(offset)
            lefts.append(np.where(lf >= 0, lf + offset, -1))
            rights.append(np.where(rt >= 0, rt + offset, -1))
            feats.append(np.maximum(tr.feature, 0).astype(np.int64))
            thrs.append(tr.threshold.astype(np.float64))
            v = tr.value[:, 0, :].astype(np.float64)
            # a forest's trees may see fewer classes than the forest (bootstrap): map them
            cls_t = getattr(est, "classes_", model.classes_)
            full = np.zeros((n, n_classes))
            pos = np.searchsorted(model.classes_, cls_t) if len(cls_t) != n_classes else np.arange(n_classes)
            full[:, pos] = v
            s = full.sum(axis=1, keepdims=True)
            vals.append(full / np.where(s > 0, s, 1.0))
            offset += n
        return cls(np.asarray(roots, dtype=np.int64), np.concatenate(lefts), np.concatenate(rights),
                   np.concatenate(feats), np.concatenate(thrs), np.ascontiguousarray(np.concatenate(vals)),
                   np.asarray(model.classes_))

    def proba(self, x: np.ndarray) -> np.ndarray:
        """Class probabilities (n_classes,) of one sample x (d,) (the model's ``predict_proba`` row)."""
        xf = np.asarray(x, dtype=np.float32).astype(np.float64)
        out = np.empty(self.value.shape[1])
        _forest_proba(xf, self.roots, self.left, self.right, self.feature, self.threshold, self.value, out)
        return out

    def proba1(self, x: np.ndarray) -> float:
        """Probability of class 1 (binary models with classes [0, 1])."""
        p = self.proba(x)
        hits = np.flatnonzero(self.classes == 1)
        return float(p[hits[0]]) if hits.size else 0.0
