"""Small helpers for single 3-vectors in per-step code.

``np.cross`` and ``np.linalg.norm`` cost 20–35 µs a call on 3-vectors in numpy 2.x (DESIGN.md); these
element-wise forms cost ~1–2 µs. Use them in the per-step loops; use numpy's own on arrays over time.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["angle_between", "cross", "dot", "norm", "unit"]


def dot(a: np.ndarray, b: np.ndarray) -> float:
    """``a · b`` of two (3,) vectors."""
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of two (3,) vectors, shape (3,)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def norm(a: np.ndarray) -> float:
    """Euclidean norm of a (3,) vector."""
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def unit(a: np.ndarray, name: str = "vector") -> np.ndarray:
    """``a / |a|`` of a (3,) vector; ``ValueError`` naming ``name`` if it is zero or not finite."""
    n = norm(a)
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError(f"{name}: zero or non-finite vector cannot be normalised")
    return a / n


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) between two (3,) vectors, robust near 0 and π (atan2 form)."""
    c = cross(a, b)
    return math.atan2(norm(c), dot(a, b))
