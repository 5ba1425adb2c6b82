"""A per-step Wahba estimator: the complete one-file example of ``docs/plugging-in.md``."""

from __future__ import annotations

import numpy as np

from estimators import EstimatorBase, usable_directions
from estimators.wahba import solve_wahba
from testbed.attitude import (
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_propagate,
    quat_to_dcm,
    quat_to_rotvec,
)
from testbed.interfaces import Controls, Estimate, Measurements


class SvdWahba(EstimatorBase):
    """Attitude from each step's direction measurements alone (Markley's SVD solution of Wahba's problem).

    With two or more usable sensors: ``A_bo = U diag(1, 1, det U det V) Vᵀ`` from ``B = Σ σᵢ⁻² bᵢ rᵢᵀ`` and
    ``P_θθ = (Σ σᵢ⁻² (I − bᵢbᵢᵀ))⁻¹`` (body-frame error, Markley & Crassidis 2014, §5.3). The rate is the
    difference of two consecutive solutions (plus the ORC rate); with fewer than two sensors the attitude
    is propagated with the last rate (Eq 4.5) and its covariance grows.

    Parameters
    ----------
    rate_sigma_rad_s : float
        σ of the rate error assumed before two solutions exist (rad/s).
    """

    def __init__(self, rate_sigma_rad_s: float = 1e-3) -> None:
        self.rate_sigma_rad_s = rate_sigma_rad_s

    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        if not self.rate_sigma_rad_s > 0.0:
            raise ValueError(f"rate_sigma_rad_s: must be > 0, got {self.rate_sigma_rad_s!r}")
        P0 = np.asarray(P0, dtype=float)
        if P0.shape != (6, 6) or not np.allclose(P0, P0.T, rtol=0.0, atol=1e-12 * np.abs(P0).max()):
            raise ValueError("P0: must be a symmetric 6x6 matrix")
        try:
            np.linalg.cholesky(P0)
        except np.linalg.LinAlgError:
            raise ValueError("P0: must be positive definite") from None
        self.t_ = float(t_s)
        self.q_ = quat_normalize(q_bo)
        self.omega_ = np.array(omega_bi_b, dtype=float)
        self.P_ = P0.copy()
        self.last_solution_ = None  # (q, P_θθ) of the previous step's solution

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        dt = meas.t_s - self.t_
        self.t_ = meas.t_s
        c_b = quat_to_dcm(self.q_)[:, 1] * -meas.omega_o_rad_s  # ORC rate relative to EIC, in body
        if dt > 0.0:  # propagate: δθ_k = δθ_{k-1} + δω dt
            self.q_ = quat_propagate(self.q_, self.omega_ - c_b, dt)
            Phi = np.eye(6)
            Phi[:3, 3:] = dt * np.eye(3)
            self.P_ = Phi @ self.P_ @ Phi.T
        used, rejected = usable_directions(meas)
        sol = None
        if len(used) >= 2:
            sol = solve_wahba([u[1] for u in used], [u[2] for u in used], [u[3] for u in used])
        if sol is not None:
            q, P_tt = sol.q, sol.P_tt
            P = np.zeros((6, 6))
            P[:3, :3] = P_tt
            if self.last_solution_ is not None and dt > 0.0:  # ω from two solutions
                q_prev, P_prev = self.last_solution_
                self.omega_ = quat_to_rotvec(quat_mul(q, quat_conj(q_prev))) / dt + c_b
                P[:3, 3:] = P[3:, :3] = P_tt / dt
                P[3:, 3:] = (P_tt + P_prev) / dt**2
            else:
                P[3:, 3:] = self.rate_sigma_rad_s**2 * np.eye(3)
            self.q_, self.P_, self.last_solution_ = q, P, (q, P_tt)
        else:
            self.last_solution_ = None
        return Estimate(self.q_.copy(), self.omega_.copy(), self.P_.copy(), extra={"rejected": tuple(rejected)})
