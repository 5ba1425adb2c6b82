"""Snapshot attitude from direction measurements: Markley's SVD solution of Wahba's problem, and a rate fit.

Wahba's problem: minimise ``L(A) = ½ Σ σᵢ⁻² ‖bᵢ − A rᵢ‖²`` over rotations ``A`` (``bᵢ`` measured unit vectors in
body, ``rᵢ`` reference unit vectors in ORC, so ``A = A_bo``). With ``B = Σ σᵢ⁻² bᵢ rᵢᵀ = U S Vᵀ`` the optimum is
``A = U diag(1, 1, det U det V) Vᵀ`` (Markley 1988; Markley & Crassidis 2014, §5.3) and the covariance of the
body-frame error ``δθ`` (``A_true = (I − [δθ×]) A``) is ``P_θθ = (Σ σᵢ⁻² (I − bᵢbᵢᵀ))⁻¹`` (the Fisher
information of the tangent-plane errors). ``2 L(A)`` at the optimum is a χ² statistic with ``2m − 3`` dof when the
m vectors agree (each vector has 2 dof, the attitude takes 3): the snapshot's own consistency test.

The rate from successive snapshots: the inertial attitudes ``q_bi,j = q_bo,j ⊗ q_oi,j`` of the last n
snapshots are written relative to the newest one as body-frame rotation vectors
``φⱼ = rotvec(q_bi,j ⊗ q_bi,n⁻¹) ≈ ω_bi (tⱼ − tₙ)`` (constant rate over the window, the Markley-product
kinematics ``q(t + dt) = δq(ω dt) ⊗ q(t)``), and ``ω`` is their least-squares slope through the origin-free line,
``var(ω) = σ_θ² / Σ (tⱼ − t̄)²`` per axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from testbed.attitude import dcm_to_quat, quat_conj, quat_mul, quat_to_rotvec

__all__ = ["MIN_ANGLE_RAD", "WahbaSolution", "rate_fit", "solve_wahba"]

# Two vectors closer than this to parallel (or antiparallel) do not fix the attitude about their common axis.
MIN_ANGLE_RAD = math.radians(5.0)


class WahbaSolution:
    """One snapshot: ``A_bo`` (3, 3), ``q_bo`` (4,), ``P_tt`` (3, 3, rad²), ``chi2`` (2·loss) and its ``dof``."""

    __slots__ = ("A", "P_tt", "chi2", "dof", "q")

    def __init__(self, A: np.ndarray, P_tt: np.ndarray, chi2: float, dof: int) -> None:
        self.A = A
        self.q = dcm_to_quat(A)
        self.P_tt = P_tt
        self.chi2 = chi2
        self.dof = dof


def solve_wahba(v_b: Sequence[np.ndarray], v_o: Sequence[np.ndarray], sigma: Sequence[float]
                ) -> WahbaSolution | None:
    """Markley's SVD solution of Wahba's problem (module docstring).

    Parameters
    ----------
    v_b, v_o : sequence of m ndarray (3,)
        Measured unit vectors (body) and reference unit vectors (ORC).
    sigma : sequence of m float
        Noise σ of each vector (rad).

    Returns
    -------
    WahbaSolution or None
        ``None`` with fewer than two vectors or when no pair is more than :data:`MIN_ANGLE_RAD` from parallel
        (the attitude about the common axis is unobservable).
    """
    m = len(v_b)
    if m < 2:
        return None
    Vb = np.asarray(v_b, dtype=float).reshape(m, 3)
    Vo = np.asarray(v_o, dtype=float).reshape(m, 3)
    w = 1.0 / np.asarray(sigma, dtype=float) ** 2
    c = np.abs(Vb @ Vb.T)
    if np.min(c[np.triu_indices(m, 1)]) > math.cos(MIN_ANGLE_RAD):
        return None
    B = (Vb * w[:, None]).T @ Vo
    U, _, Vt = np.linalg.svd(B)
    A = U @ np.diag([1.0, 1.0, np.linalg.det(U) * np.linalg.det(Vt)]) @ Vt
    info = np.zeros((3, 3))
    for i in range(m):
        info += w[i] * (np.eye(3) - np.outer(Vb[i], Vb[i]))
    P_tt = np.linalg.inv(info)
    r = Vb - Vo @ A.T
    chi2 = float(np.sum(w * np.sum(r * r, axis=1)))
    return WahbaSolution(A, 0.5 * (P_tt + P_tt.T), chi2, 2 * m - 3)


def rate_fit(t_s: Sequence[float], q_bi: Sequence[np.ndarray], sigma_theta_rad: float
             ) -> tuple[np.ndarray, float] | None:
    """Body rate ``ω_bi_b`` (3,, rad/s) and its per-axis variance from n ≥ 3 snapshots (module docstring).

    ``t_s`` (n,) times, ``q_bi`` (n, 4) inertial snapshot attitudes, ``sigma_theta_rad`` the per-axis σ of one
    snapshot's attitude. ``None`` with fewer than three snapshots or no time span.
    """
    n = len(t_s)
    if n < 3:
        return None
    t = np.asarray(t_s, dtype=float)
    tc = t - t.mean()
    stt = float(tc @ tc)
    if not stt > 0.0:
        return None
    ref = quat_conj(q_bi[-1])
    phi = np.array([quat_to_rotvec(quat_mul(q, ref)) for q in q_bi])
    phi -= phi.mean(axis=0)
    omega = tc @ phi / stt
    return omega, sigma_theta_rad**2 / stt
