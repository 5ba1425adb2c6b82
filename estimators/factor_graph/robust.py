"""Robust noise models of the factor graph's measurement factors, by name.

Every threshold is given, as in the robust MEKF (:mod:`estimators.mekf`), on the whitened residual **per
degree of freedom**, ``γ`` with ``‖ζ‖/√m`` (``ζ = residual/σ``, ``m`` = 2 for a direction sensor, 3 for the
star tracker). GTSAM's M-estimators act on the norm ``‖ζ‖`` of the whole whitened error (block reweighting),
so the parameter handed to GTSAM is ``k = γ √m`` (and ``Φ = γ² m`` for DCS, whose threshold is on ``‖ζ‖²``).
A direction factor has 3 rows (the chordal error, :func:`direction_noise_model`) but 2 dof: ``m = 2``.
The weight of a factor is ``w = ρ'(‖ζ‖)/‖ζ‖``, 1 for an inlier (``‖ζ‖ → 0``) for every loss here.

=================  ===========================  ========================  ================================
name               GTSAM                        default γ (per dof)        reason for the default
=================  ===========================  ========================  ================================
``"none"``         Gaussian (L2)                —                          —
``"huber"``        ``mEstimator.Huber``         1.345                      95% efficiency at the Gaussian
``"cauchy"``       ``mEstimator.Cauchy``        2.3849                     95% efficiency
``"tukey"``        ``mEstimator.Tukey``         4.685                      95% efficiency
``"gm"``           ``mEstimator.GemanMcClure``  3.787                      95% efficiency (computed here)
``"dcs"``          ``mEstimator.DCS``           1.898 (Φ = γ² m)           95% efficiency (computed here)
``"gnc"``          GNC loop (GM or TLS)         3.787 (GM), 2.5 (TLS)      GM as above; TLS: χ²₂ ≤ 12.5
=================  ===========================  ========================  ================================

The 95%-efficiency values are the asymptotic relative efficiency ``E[ψ']²/E[ψ²] = 0.95`` of the scalar
location M-estimator under N(0, 1) (Huber 1964; Holland & Welsch 1977 for Huber, Cauchy and Tukey; the GM
and DCS values were found here by the same integral). The TLS inlier bound γ = 2.5 per dof (``‖ζ‖² ≤ 12.5``
for a direction sensor) keeps 99.8% of Gaussian inliers (χ²₂).
"""

from __future__ import annotations

import math
from typing import Any

import gtsam

__all__ = [
    "DEFAULT_GNC_THRESHOLD",
    "DEFAULT_THRESHOLD",
    "LOSSES",
    "direction_noise_model",
    "m_estimator",
    "noise_model",
]

LOSSES: tuple[str, ...] = ("none", "huber", "cauchy", "tukey", "gm", "dcs", "gnc")
DEFAULT_THRESHOLD: dict[str, float] = {"huber": 1.345, "cauchy": 2.3849, "tukey": 4.685, "gm": 3.787,
                                       "dcs": 1.898}
DEFAULT_GNC_THRESHOLD: dict[str, float] = {"gm": 3.787, "tls": 2.5}

_FACTORIES = {
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "tukey": gtsam.noiseModel.mEstimator.Tukey,
    "gm": gtsam.noiseModel.mEstimator.GemanMcClure,
    "dcs": gtsam.noiseModel.mEstimator.DCS,
}


def m_estimator(loss: str, gamma: float, dof: int) -> Any:
    """The GTSAM M-estimator of ``loss`` for a factor of ``dof`` rows, threshold ``gamma`` per dof.

    Returns ``None`` for ``"none"`` and ``"gnc"`` (no GTSAM robust model: L2, or weights set by the GNC loop).
    """
    if loss in ("none", "gnc"):
        return None
    if loss not in _FACTORIES:
        raise ValueError(f"loss: must be one of {LOSSES}, got {loss!r}")
    k = gamma * math.sqrt(dof)
    return _FACTORIES[loss].Create(k * k if loss == "dcs" else k)


def noise_model(sigma: float, dof: int, estimator: Any = None) -> Any:
    """Isotropic noise of ``dof`` rows and σ ``sigma``, wrapped in ``noiseModel.Robust`` if ``estimator``."""
    base = gtsam.noiseModel.Isotropic.Sigma(dof, sigma)
    return base if estimator is None else gtsam.noiseModel.Robust.Create(estimator, base)


def direction_noise_model(sigma: float, estimator: Any = None) -> Any:
    """Noise of a direction factor (``gtsam.MagFactor1``, 3 rows: the chordal error ``A v_o − v_b``).

    Isotropic σ on the 3 rows (the thesis's ``R = σ² I₃``). The direction carries 2 degrees of freedom: the
    chordal error's component along the prediction is ``cos θ − 1 = O(θ²)``, so near the solution the
    whitened norm equals the tangent-plane one and the information is ``(I − bbᵀ)/σ²``, as with 2 rows.
    ``estimator`` must therefore be the 2-dof M-estimator (threshold ``γ √2``, :func:`m_estimator` with
    ``dof = 2``)."""
    base = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
    return base if estimator is None else gtsam.noiseModel.Robust.Create(estimator, base)
