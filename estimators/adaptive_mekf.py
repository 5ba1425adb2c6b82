"""MEKF with adaptive process noise: innovation-based covariance matching with a forgetting factor.

Covariance matching (Mehra, "On the identification of variances and adaptive Kalman filtering", IEEE TAC
15(2), 1970): a filter whose model is right has innovations whose sample covariance matches the predicted
``S``, i.e. the NIS per degree of freedom averages 1. Here the mismatch is attributed to the process noise
(the sensors' σ are known; the unmodelled torques are not: a dead wheel, aerodynamics), and one scale ``α`` on
the white torque-noise PSD ``q = α q₀`` is adapted so that the exponentially weighted NIS per dof,

    r̄_k = (1 − b_k) r̄_{k−1} + b_k (Σᵢ NISᵢ / Σᵢ dofᵢ),   b_k = (1 − λ)/(1 − λ^{k+1})

(the fading-memory weights of Sage & Husa, "Adaptive filtering with unknown prior statistics", JACC 1969, with
forgetting factor λ), returns to 1: ``ln α ← ln α + (1 − λ) ln r̄`` (a stochastic approximation of the
fixed point r̄ = 1 on the log scale), clipped to ``[alpha_min, alpha_max]``. With λ = 0.99 the memory is
~100 steps: fast enough to follow the onset of an unmodelled torque, slow enough that the NIS noise
(σ(r̄) ≈ √(2/(dof·100)) ≈ 0.06 with three sensors) moves α by a few per cent only. The time update, the
measurement updates and the published quantities are the MEKF's (:mod:`estimators.mekf`); the current PSD is
published in ``Estimate.extra["torque_psd_Nm2s"]``.
"""

from __future__ import annotations

import math
from typing import Any

from estimators.mekf import MEKF, TORQUE_PSD_NM2S
from testbed.interfaces import DIRECTION_SENSORS, Controls, Estimate, Measurements

__all__ = ["AdaptiveMEKF"]


class AdaptiveMEKF(MEKF):
    """:class:`~estimators.mekf.MEKF` (dynamics form) whose torque-noise PSD is adapted (module docstring).

    Parameters
    ----------
    forgetting : float
        λ in (0, 1): the fading-memory factor of the NIS average and of the adaptation.
    alpha_min, alpha_max : float
        Bounds of the scale α on ``torque_psd_Nm2s``.
    inertia_kg_m2, torque_psd_Nm2s, substeps, tachometer_sigma_Nms, backend
        As :class:`~estimators.mekf.MEKF` (``torque_psd_Nm2s`` is q₀, the starting PSD).
    """

    def __init__(self, forgetting: float = 0.99, alpha_min: float = 1e-2, alpha_max: float = 1e4,
                 inertia_kg_m2: Any = None, torque_psd_Nm2s: float = TORQUE_PSD_NM2S, substeps: int = 1,
                 tachometer_sigma_Nms: float = 1e-6, backend: str = "numba") -> None:
        super().__init__(inertia_kg_m2=inertia_kg_m2, torque_psd_Nm2s=torque_psd_Nm2s, substeps=substeps,
                         tachometer_sigma_Nms=tachometer_sigma_Nms, backend=backend)
        self.forgetting = forgetting
        self.alpha_min = alpha_min
        self.alpha_max = alpha_max

    def _validate(self) -> None:
        super()._validate()
        if not (isinstance(self.forgetting, int | float) and 0.0 < self.forgetting < 1.0):
            raise ValueError(f"forgetting: must be in (0, 1), got {self.forgetting!r}")
        if not (0.0 < self.alpha_min <= 1.0 <= self.alpha_max and math.isfinite(self.alpha_max)):
            raise ValueError(f"alpha_min, alpha_max: need 0 < alpha_min <= 1 <= alpha_max < inf, got "
                             f"{self.alpha_min!r}, {self.alpha_max!r}")
        if self.torque_psd_Nm2s <= 0.0:
            raise ValueError("torque_psd_Nm2s: the adaptive MEKF scales it, so it must be > 0")

    def reset(self, t_s: float, q_bo: Any, omega_bi_b: Any, P0: Any) -> None:
        super().reset(t_s, q_bo, omega_bi_b, P0)
        self.alpha_ = 1.0
        self.r_bar_ = 1.0
        self.n_upd_ = 0

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """The MEKF step with the current PSD, then the adaptation from this step's NIS."""
        e = super().step(k, meas, ctrl)
        ns = 0.0
        nd = 0
        for nm in DIRECTION_SENSORS:
            if nm in e.nis:
                ns += e.nis[nm]
                nd += 2
        lam = self.forgetting
        if nd:
            self.n_upd_ += 1
            b = (1.0 - lam) / (1.0 - lam ** (self.n_upd_ + 1))
            self.r_bar_ = (1.0 - b) * self.r_bar_ + b * ns / nd
            a = self.alpha_ * math.exp((1.0 - lam) * math.log(max(self.r_bar_, 1e-12)))
            self.alpha_ = min(max(a, self.alpha_min), self.alpha_max)
            self.torque_psd_ = float(self.torque_psd_Nm2s) * self.alpha_
            self.prm_[0] = self.torque_psd_
        e.extra = {**e.extra, "torque_psd_Nm2s": self.torque_psd_, "nis_ratio": self.r_bar_}
        return e
