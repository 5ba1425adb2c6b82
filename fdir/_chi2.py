"""χ² tail probabilities for even degrees of freedom in closed form (every NIS here has 2 dof per sensor).

``P(χ²_{2m} > x) = e^{−x/2} Σ_{i<m} (x/2)^i / i!``, so ``ln P = −x/2 + logsumexp_i (i ln(x/2) − ln i!)``: exact,
finite for any x (``scipy.stats.chi2.logsf`` returns −inf beyond ~1e4, which would tie very different
statistics). A scalar form for the per-step paths and a vectorised one for batches, from the same table of
``ln i!``; an odd dof falls back to scipy.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

__all__ = ["chi2_logsf", "chi2_logsf_scalar"]

_MAX_HALF_DOF = 512
_LOG_FACT = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, _MAX_HALF_DOF + 1, dtype=float)))])


def chi2_logsf_scalar(x: float, dof: int) -> float:
    """``ln P(χ²_dof > x)`` of one statistic (0 for ``x <= 0``)."""
    if dof % 2 or dof // 2 > _MAX_HALF_DOF:
        return float(stats.chi2.logsf(x, dof))
    if x <= 0.0:
        return 0.0
    h = 0.5 * x
    lh = math.log(h)
    m = dof // 2
    terms = [i * lh - _LOG_FACT[i] for i in range(m)]
    top = max(terms)
    acc = 0.0
    for t in terms:
        acc += math.exp(t - top)
    return min(0.0, -h + top + math.log(acc))


def chi2_logsf(x: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """Vectorised :func:`chi2_logsf_scalar` over arrays of statistics and (integer) dofs of one shape."""
    x = np.asarray(x, dtype=float)
    d = np.rint(np.asarray(dof, dtype=float)).astype(np.int64)
    out = np.zeros(x.shape)
    for dv in np.unique(d):
        if dv <= 0:
            continue
        sel = d == dv
        xs = x[sel]
        if dv % 2 or dv // 2 > _MAX_HALF_DOF:
            out[sel] = stats.chi2.logsf(xs, dv)
            continue
        m = int(dv // 2)
        pos = xs > 0.0
        h = 0.5 * xs[pos]
        terms = np.log(h)[:, None] * np.arange(m)[None, :] - _LOG_FACT[:m][None, :]
        top = terms.max(axis=1)
        val = -h + top + np.log(np.exp(terms - top[:, None]).sum(axis=1))
        res = np.zeros(xs.shape)
        res[pos] = np.minimum(0.0, val)
        out[sel] = res
    return out
