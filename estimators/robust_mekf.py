"""Robust MEKF: M-estimator measurement updates by iteratively reweighted least squares.

Karlgaard & Schaub ("Huber-based divided difference filtering", JGCD 30(3), 2007; "Adaptive Huber-based
filtering", AIAA GNC 2008) write the Kalman update as a linear regression of the prior and the measurement,
whiten it, and replace the quadratic cost by Huber's ρ, solved by IRLS. Here, per sensor update of the
:class:`~estimators.mekf.MEKF` (prior ``δx̄ = 0``, covariance P; measurement ``y = H δx + v``, ``R = σ² I_m``):

    minimise  ½ δxᵀ P⁻¹ δx + ρ(r),   r = ‖R^{-1/2} (y − H δx)‖ / √m   (whitened residual per dof)

IRLS: start with the weight w = 1 (the Kalman update), then repeat ``δx = P Hᵀ (H P Hᵀ + R/w)⁻¹ y``,
``w ← ψ(r)/r`` until w changes by less than 1e-6 (at most ``max_iter`` times); the covariance is the Joseph
form with ``R/w``. Using the residual's norm makes the weight independent of the tangent-plane basis (a
component-wise ψ, as in the paper, would depend on it); for m = 1 it is the paper's scalar form. The prior
rows stay quadratic (sensor faults are the target here, not state jumps). Each sensor's final weight is
published in ``Estimate.weights`` (1 = fully used, → 0 rejected), so the robust filter can be scored as a
detector.

Losses (``ψ(r)/r`` in :func:`estimators._kernels.robust_weight`) and default thresholds γ (95% Gaussian
efficiency): Huber 1.345, Cauchy 2.3849, Tukey biweight 4.685.
"""

from __future__ import annotations

import math
from typing import Any

from estimators.mekf import MEKF, TORQUE_PSD_NM2S

__all__ = ["RobustMEKF"]


class RobustMEKF(MEKF):
    """:class:`~estimators.mekf.MEKF` with an M-estimator update (default Huber); same parameters."""

    def __init__(self, loss: str = "huber", gamma: float | None = None, max_iter: int = 10,
                 inertia_kg_m2: Any = None, torque_psd_Nm2s: float = TORQUE_PSD_NM2S,
                 attitude_psd_rad2_s: float = 0.0, substeps: int = 1, model: str = "auto",
                 gyro_sigma_rad_s: float = 1e-4, gyro_bias_walk_rad_s_sqrt_s: float = 1e-6,
                 gyro_bias_sigma0_rad_s: float = 1e-3 / math.sqrt(3.0), disturbance_tau_s: float | None = None,
                 disturbance_sigma_Nm: float = 1.5e-7, tachometer_sigma_Nms: float = 1e-6,
                 backend: str = "numba") -> None:
        super().__init__(inertia_kg_m2=inertia_kg_m2, torque_psd_Nm2s=torque_psd_Nm2s,
                         attitude_psd_rad2_s=attitude_psd_rad2_s, substeps=substeps, model=model,
                         gyro_sigma_rad_s=gyro_sigma_rad_s, gyro_bias_walk_rad_s_sqrt_s=gyro_bias_walk_rad_s_sqrt_s,
                         gyro_bias_sigma0_rad_s=gyro_bias_sigma0_rad_s, loss=loss, gamma=gamma, max_iter=max_iter,
                         disturbance_tau_s=disturbance_tau_s, disturbance_sigma_Nm=disturbance_sigma_Nm,
                         tachometer_sigma_Nms=tachometer_sigma_Nms, backend=backend)

    def _validate(self) -> None:
        super()._validate()
        if self.loss == "none":
            raise ValueError("loss: a RobustMEKF needs an M-estimator ('huber', 'cauchy' or 'tukey'); use MEKF")
