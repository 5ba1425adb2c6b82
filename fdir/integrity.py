"""Attitude integrity: protection levels, solution separation and the integrity state of every step.

Satellite navigation bounds its error with a *protection level* (PL) that holds with a stated probability and
compares it with an *alert limit* (AL) (ARAIM: Blanch et al., IEEE TAES 51(1), 2015; Kalman-filter integrity:
Joerger & Pervan, JGCD 36(5), 2013). This module brings that to the attitude error angle
θ = |δθ| (rad; δθ the body-frame small-angle error of the project's convention). Derivation and choices:
docs/integrity.md.

Covariance PL (every estimator)
    With δθ ~ N(0, P) (P the 3×3 attitude block), δθᵀP⁻¹δθ ~ χ²(3) and |δθ|² ≤ λ_max(P)·δθᵀP⁻¹δθ, so
    ``PL = sqrt(λ_max(P) · χ²₃⁻¹(1 − p))`` bounds θ with probability ≥ 1 − p (:func:`covariance_pl`). The χ²(3)
    quantile is used rather than a 1-D Gaussian one because the bounded quantity is the magnitude of a 3-vector;
    the largest eigenvalue makes it exact when the error is one-dimensional and conservative otherwise.

Solution separation (:func:`solution_separation_pl`, :class:`SolutionSeparationBank`)
    An all-in-view estimate x̂₀ and, per fault hypothesis j (one sensor faulty), a sub-estimate x̂ⱼ that excludes
    that sensor. For optimal estimators x̂₀ is the MMSE estimate given a superset of x̂ⱼ's data, so its error is
    orthogonal to x̂₀ − x̂ⱼ and ``cov(x̂₀ − x̂ⱼ) = Pⱼ − P₀`` (the orthogonality principle; Brenner 1996 for
    snapshot solutions, Joerger & Pervan 2013 for filters). The test is the Mahalanobis form
    ``qⱼ = Δⱼᵀ (Pⱼ − P₀)⁺ Δⱼ`` of the separation ``Δⱼ = δθ(x̂₀, x̂ⱼ)`` against ``χ²₃⁻¹(1 − P_fa/n)`` (the
    false-alert budget split over the n hypotheses; a pseudo-inverse where a direction is not separated). A
    separation that passes is bounded in angle by ``Tⱼ = sqrt(λ_max(Pⱼ − P₀) · χ²₃⁻¹(1 − P_fa/n))``; protection
    level
    ``PL = max(PL₀, maxⱼ (Tⱼ + sqrt(λ_max(Pⱼ) · χ²₃⁻¹(1 − P_md,ⱼ))))`` with the integrity budget split as
    ``P_HMI,ⱼ = P_HMI/(n + 1)``, ``P_md,ⱼ = min(1, P_HMI,ⱼ / P_fault,ⱼ)`` and the fault-free term
    ``PL₀ = sqrt(λ_max(P₀) · χ²₃⁻¹(1 − P_HMI,₀))`` (:class:`IntegrityBudget`).

Integrity state of a step (:func:`integrity_state`)
    available = PL < AL; misleading information (MI) = θ > PL; hazardous MI (HMI) = θ > AL while PL < AL and no
    alert was raised; alert = a solution-separation test failed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from fdir.recovery import exclude_sensors
from testbed.attitude import attitude_error
from testbed.interfaces import Controls, Estimate, Measurements

__all__ = [
    "IntegrityBudget",
    "SolutionSeparationBank",
    "covariance_pl",
    "integrity_state",
    "separation_statistic",
    "snapshot_covariance",
    "solution_separation_pl",
]


@dataclass(frozen=True)
class IntegrityBudget:
    """Risk budgets per epoch (one estimate), the alert limit and the a-priori fault probabilities.

    Attributes
    ----------
    p_hmi : float
        Integrity risk: allowed probability of hazardous misleading information per epoch.
    p_fa : float
        Continuity budget: allowed probability of a false alert per epoch (fault-free).
    p_fault : float
        A-priori probability that a given sensor is faulty at an epoch (each hypothesis).
    alert_limit_deg : float
        The alert limit AL on the attitude error angle (deg).
    """

    p_hmi: float = 1e-5
    p_fa: float = 1e-3
    p_fault: float = 1e-3
    alert_limit_deg: float = 5.0

    def __post_init__(self) -> None:
        for name in ("p_hmi", "p_fa", "p_fault"):
            v = getattr(self, name)
            if not (isinstance(v, float | int) and 0.0 < v < 1.0):
                raise ValueError(f"IntegrityBudget.{name}: must lie in (0, 1), got {v!r}")
        if not (np.isfinite(self.alert_limit_deg) and self.alert_limit_deg > 0):
            raise ValueError(f"IntegrityBudget.alert_limit_deg: must be > 0, got {self.alert_limit_deg!r}")


def _att_block(P: np.ndarray) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    if P.shape[-2:] == (6, 6):
        P = P[..., :3, :3]
    if P.shape[-2:] != (3, 3):
        raise ValueError(f"covariance: expected (..., 3, 3) or (..., 6, 6), got {P.shape}")
    return P


def _lam_max(P: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of symmetric 3×3 matrices (..., 3, 3); non-finite → inf, negative → 0."""
    P = _att_block(P)
    out = np.full(P.shape[:-2], np.inf)
    ok = np.all(np.isfinite(P), axis=(-2, -1))
    if np.any(ok):
        Ps = 0.5 * (P[ok] + np.swapaxes(P[ok], -1, -2))
        out[ok] = np.maximum(np.linalg.eigvalsh(Ps)[..., -1], 0.0)
    return out


def covariance_pl(P: np.ndarray, p: float) -> np.ndarray:
    """Covariance protection level (rad) of the attitude error angle at exceedance probability ``p``.

    Parameters
    ----------
    P : ndarray of shape (..., 3, 3) or (..., 6, 6)
        Covariance (the attitude block ``[:3, :3]`` is used).
    p : float
        Allowed probability that the error angle exceeds the PL.

    Returns
    -------
    ndarray of shape (...)
        ``sqrt(λ_max(P) · χ²₃⁻¹(1 − p))``; ``inf`` for a non-finite covariance.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"covariance_pl.p: must lie in (0, 1), got {p!r}")
    return np.sqrt(_lam_max(P) * stats.chi2.isf(p, 3))


def solution_separation_pl(P0: np.ndarray, Psub: Sequence[np.ndarray], budget: IntegrityBudget,
                           ) -> tuple[float, np.ndarray, float]:
    """Protection level of one epoch from the all-in-view and sub-solution covariances.

    Parameters
    ----------
    P0 : ndarray (3, 3) or (6, 6)
        All-in-view covariance.
    Psub : sequence of ndarray (3, 3) or (6, 6)
        One per fault hypothesis (sensor excluded); a non-finite one (unobservable sub-solution) gives an
        infinite PL.
    budget : IntegrityBudget

    Returns
    -------
    pl : float
        Protection level (rad).
    thresholds : ndarray (n,)
        Detection thresholds ``Tⱼ`` (rad) on the separation angle.
    pl0 : float
        The fault-free term (rad).
    """
    n = len(Psub)
    p_hmi_j = budget.p_hmi / (n + 1)
    pl0 = float(covariance_pl(P0, p_hmi_j))
    if n == 0:
        return pl0, np.zeros(0), pl0
    k_fa2 = stats.chi2.isf(budget.p_fa / n, 3)
    p_md = min(1.0 - 1e-16, p_hmi_j / budget.p_fault)
    k_md2 = stats.chi2.isf(p_md, 3)
    T = np.empty(n)
    pls = np.empty(n)
    for j, Pj in enumerate(Psub):
        lam_j = float(_lam_max(Pj))
        dP = _att_block(np.asarray(Pj, float)) - _att_block(np.asarray(P0, float))
        lam_d = float(_lam_max(dP)) if np.isfinite(lam_j) else np.inf
        T[j] = np.sqrt(lam_d * k_fa2)
        pls[j] = T[j] + np.sqrt(lam_j * k_md2)
    return float(max(pl0, pls.max())), T, pl0


def separation_statistic(delta: np.ndarray, Pj: np.ndarray, P0: np.ndarray) -> float:
    """Mahalanobis statistic ``Δᵀ (Pⱼ − P₀)⁺ Δ`` of a solution separation ``Δ`` (3,), rad.

    The separation covariance is symmetrised and its eigenvalues below 1e-12 of the largest (directions the two
    solutions share) are dropped; a non-finite ``Pⱼ`` (unobservable sub-solution) gives 0 (nothing to test).
    """
    dP = _att_block(np.asarray(Pj, float)) - _att_block(np.asarray(P0, float))
    if not np.all(np.isfinite(dP)):
        return 0.0
    w, V = np.linalg.eigh(0.5 * (dP + dP.T))
    if w[-1] <= 0.0:
        return 0.0
    keep = w > 1e-12 * w[-1]
    y = V[:, keep].T @ np.asarray(delta, float)
    return float(np.sum(y * y / w[keep]))


def integrity_state(err_rad: np.ndarray, pl_rad: np.ndarray, alert: np.ndarray, alert_limit_rad: float,
                    ) -> dict[str, np.ndarray]:
    """Per-step integrity state.

    Parameters
    ----------
    err_rad, pl_rad : ndarray (N,)
        True attitude error angle and protection level (rad).
    alert : ndarray of bool (N,)
        Alert raised by a monitor at that step.
    alert_limit_rad : float

    Returns
    -------
    dict of ndarray of bool (N,)
        ``available`` (PL < AL), ``mi`` (error > PL), ``hmi`` (error > AL while PL < AL and no alert).
    """
    e = np.asarray(err_rad, dtype=float)
    pl = np.asarray(pl_rad, dtype=float)
    a = np.asarray(alert, dtype=bool)
    available = pl < alert_limit_rad
    mi = e > pl
    hmi = (e > alert_limit_rad) & available & ~a
    return {"available": available, "mi": mi, "hmi": hmi}


class SolutionSeparationBank:
    """A bank of one all-in-view estimator and one sub-estimator per excluded sensor (an ``Estimator``).

    The all-in-view estimator's estimate is published, with ``extra`` holding the integrity quantities of the
    step: ``pl_cov_rad`` (its covariance PL at ``p_hmi``), ``pl_ss_rad`` (the solution-separation PL),
    ``ss_alert`` (any separation test failed), and per sensor ``ss_q_<sensor>`` (the separation statistic qⱼ,
    against ``ss_gate``) and ``ss_bound_<sensor>_rad`` (Tⱼ, the largest angle a passing separation can have).
    Every member sees the same measurements, less the excluded sensor's (:func:`fdir.recovery.exclude_sensors`).

    Parameters
    ----------
    estimator : Estimator
        The base estimator (cloned for every member; any registered estimator).
    sensors : tuple of str
        One fault hypothesis per sensor.
    budget : IntegrityBudget or None
    inertia_kg_m2 : array_like (3, 3) or None
        Passed to every member that has this parameter (``None``: the members' own; the replay driver fills it
        from the telemetry's onboard inertia).
    """

    _PARAMS = ("estimator", "sensors", "budget", "inertia_kg_m2")

    def __init__(self, estimator: Any, sensors: tuple[str, ...] = ("sun_fine", "sun_coarse", "nadir", "mag"),
                 budget: IntegrityBudget | None = None, inertia_kg_m2: Any = None) -> None:
        self.estimator = estimator
        self.sensors = sensors
        self.budget = budget
        self.inertia_kg_m2 = inertia_kg_m2

    def get_params(self, deep: bool = False) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self._PARAMS}

    def set_params(self, **params: Any) -> SolutionSeparationBank:
        for k, v in params.items():
            if k not in self._PARAMS:
                raise ValueError(f"SolutionSeparationBank: unknown parameter {k!r} (known: {', '.join(self._PARAMS)})")
            setattr(self, k, v)
        return self

    def _member(self) -> Any:
        from estimators._base import clone

        e = clone(self.estimator)
        if self.inertia_kg_m2 is not None and "inertia_kg_m2" in getattr(e, "get_params", dict)():
            e.set_params(inertia_kg_m2=self.inertia_kg_m2)
        return e

    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        if not self.sensors:
            raise ValueError("SolutionSeparationBank.sensors: need at least one fault hypothesis")
        self.budget_ = self.budget if self.budget is not None else IntegrityBudget()
        self.main_ = self._member()
        self.subs_ = [self._member() for _ in self.sensors]
        for e in (self.main_, *self.subs_):
            e.reset(t_s, q_bo, omega_bi_b, P0)

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        e0 = self.main_.step(k, meas, ctrl)
        subs = [sub.step(k, exclude_sensors(meas, (s,)), ctrl) for sub, s in zip(self.subs_, self.sensors,
                                                                                  strict=True)]
        b = self.budget_
        pl, T, _ = solution_separation_pl(e0.P, [e.P for e in subs], b)
        gate = float(stats.chi2.isf(b.p_fa / len(subs), 3))
        q = np.array([separation_statistic(attitude_error(e0.q_bo, e.q_bo), e.P, e0.P) for e in subs])
        extra = dict(e0.extra)
        extra.update({
            "pl_cov_rad": float(covariance_pl(e0.P, b.p_hmi)),
            "pl_ss_rad": pl,
            "ss_alert": bool(np.any(q > gate)),
            "ss_gate": gate,
            **{f"ss_q_{s}": float(x) for s, x in zip(self.sensors, q, strict=True)},
            **{f"ss_bound_{s}_rad": float(t) for s, t in zip(self.sensors, T, strict=True)},
        })
        return dataclasses.replace(e0, extra=extra)


def snapshot_covariance(directions_b: Sequence[np.ndarray], sigmas: Sequence[float]) -> np.ndarray:
    """Attitude covariance (3, 3) of the snapshot least-squares (Wahba) solution from unit vectors.

    Each direction measurement with noise σ (2 dof, tangent plane) contributes the information
    ``(I − b bᵀ)/σ²`` (Shuster & Oh, JGCD 4(1), 1981, the QUEST covariance); the covariance is the inverse of
    the sum, ``inf`` (every element) when the vectors leave a rotation unobservable (fewer than two
    non-parallel directions).

    Parameters
    ----------
    directions_b : sequence of ndarray (3,)
    sigmas : sequence of float
    """
    info = np.zeros((3, 3))
    for b, s in zip(directions_b, sigmas, strict=True):
        u = np.asarray(b, dtype=float)
        u = u / np.linalg.norm(u)
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"snapshot_covariance.sigmas: must be > 0, got {s!r}")
        info += (np.eye(3) - np.outer(u, u)) / s**2
    w = np.linalg.eigvalsh(info)
    if w[0] <= 1e-12 * max(w[-1], 1e-300):
        return np.full((3, 3), np.inf)
    return np.linalg.inv(info)
