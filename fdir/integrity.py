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
    that sensor. The separation ``Δⱼ = δθ(x̂₀, x̂ⱼ)`` has the covariance ``Dⱼ = P₀ + Pⱼ − C₀ⱼ − C₀ⱼᵀ``
    (:func:`separation_covariance`) with the cross-covariance ``C₀ⱼ`` that the bank propagates beside the filters
    (Joerger & Pervan 2013); ``C₀ⱼ = P₀`` (``Dⱼ = Pⱼ − P₀``, Brenner 1996) holds only for an optimal all-in-view
    solution with a correct model. Every covariance also carries the sensors' calibration uncertainty
    (constant misalignment, bias, residual field) through the filters' linearised sensitivity to it. The test is
    ``qⱼ = Δⱼᵀ Dⱼ⁺ Δⱼ`` against ``χ²₃⁻¹(1 − P_fa/n)`` (the false-alert budget split over the n hypotheses; a
    pseudo-inverse where a direction is not separated). A separation that passes is bounded in angle by
    ``Tⱼ = sqrt(λ_max(Dⱼ) · χ²₃⁻¹(1 − P_fa/n))``; protection level
    ``PL = max(PL₀, maxⱼ (Tⱼ + sqrt(λ_max(Pⱼ) · χ²₃⁻¹(1 − P_md,ⱼ))))`` with the integrity budget split as
    ``P_HMI,ⱼ = P_HMI/(n + 1)``, ``P_md,ⱼ = min(1, P_HMI,ⱼ / P_fault,ⱼ)`` and the fault-free term
    ``PL₀ = sqrt(λ_max(P₀) · χ²₃⁻¹(1 − P_HMI,₀))`` (:class:`IntegrityBudget`).

Integrity state of a step (:func:`integrity_state`)
    available = PL < AL; misleading information (MI) = θ > PL; hazardous MI (HMI) = θ > AL while PL < AL and no
    alert was raised; alert = a solution-separation test failed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from estimators._base import EstimatorBase
from fdir.recovery import exclude_sensors
from testbed.attitude import attitude_error, quat_to_dcm, skew
from testbed.interfaces import Controls, Estimate, Measurements

__all__ = [
    "SEPARATION_INFLATION",
    "SYSTEMATIC_KINDS",
    "AlbedoHead",
    "IntegrityBudget",
    "SolutionSeparationBank",
    "albedo_head_of",
    "albedo_jacobian",
    "chi2_3_isf",
    "covariance_pl",
    "integrity_state",
    "rate_ci",
    "separation_covariance",
    "separation_gate",
    "separation_statistic",
    "snapshot_covariance",
    "solution_separation_pl",
    "systematic_jacobian",
    "systematic_of",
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


#: σ inflation of the separation covariance per excluded sensor (the overbound of its unmodelled errors,
#: docs/integrity.md "Overbounding"); 1 for a sensor not named.
SEPARATION_INFLATION: dict[str, float] = {}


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


@functools.lru_cache(maxsize=256)
def chi2_3_isf(p: float) -> float:
    """``χ²₃⁻¹(1 − p)``, the 3-dof chi-square quantile with upper-tail probability ``p`` (cached: the integrity
    formulas ask for the same few quantiles at every step, and ``scipy.stats.chi2.isf`` costs ~0.2 ms a call)."""
    return float(stats.chi2.isf(float(p), 3))


def separation_gate(p_fa: float, n: int) -> float:
    """The separation test's threshold on ``qⱼ``: ``χ²₃⁻¹(1 − P_fa/n)``, the false-alert budget ``p_fa`` per
    epoch split over ``n`` hypotheses."""
    return chi2_3_isf(p_fa / int(n))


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
    return np.sqrt(_lam_max(P) * chi2_3_isf(p))


def solution_separation_pl(P0: np.ndarray, Psub: Sequence[np.ndarray], budget: IntegrityBudget,
                           Dsub: Sequence[np.ndarray] | None = None, per_hypothesis: bool = False,
                           ) -> tuple[float, np.ndarray, Any]:
    """Protection level of one epoch from the all-in-view and sub-solution covariances.

    Parameters
    ----------
    P0 : ndarray (3, 3) or (6, 6)
        All-in-view covariance.
    Psub : sequence of ndarray (3, 3) or (6, 6)
        One per fault hypothesis (sensor excluded); a non-finite one (unobservable sub-solution) gives an
        infinite PL.
    budget : IntegrityBudget
    Dsub : sequence of ndarray (3, 3) or None
        Separation covariances ``cov(x̂₀ − x̂ⱼ)`` (:func:`separation_covariance`); ``None``: ``Pⱼ − P₀``.
    per_hypothesis : bool
        Return the hypotheses' terms ``Tⱼ + sqrt(λ_max(Pⱼ) χ²₃⁻¹(1 − P_md,ⱼ))`` (n,) in place of ``pl0``.

    Returns
    -------
    pl : float
        Protection level (rad).
    thresholds : ndarray (n,)
        Detection thresholds ``Tⱼ`` (rad) on the separation angle.
    pl0 : float or ndarray (n,)
        The fault-free term (rad); with ``per_hypothesis`` each hypothesis's term (rad).
    """
    n = len(Psub)
    p_hmi_j = budget.p_hmi / (n + 1)
    pl0 = float(covariance_pl(P0, p_hmi_j))
    if n == 0:
        return pl0, np.zeros(0), (np.zeros(0) if per_hypothesis else pl0)
    if Dsub is None:
        Dsub = [separation_covariance(P0, Pj) for Pj in Psub]
    k_fa2 = separation_gate(budget.p_fa, n)
    p_md = min(1.0 - 1e-16, p_hmi_j / budget.p_fault)
    k_md2 = chi2_3_isf(p_md)
    T = np.empty(n)
    pls = np.empty(n)
    for j, (Pj, Dj) in enumerate(zip(Psub, Dsub, strict=True)):
        lam_j = float(_lam_max(Pj))
        lam_d = float(_lam_max(Dj)) if np.isfinite(lam_j) else np.inf
        T[j] = np.sqrt(lam_d * k_fa2)
        pls[j] = T[j] + np.sqrt(lam_j * k_md2)
    return float(max(pl0, pls.max())), T, (pls if per_hypothesis else pl0)


def separation_statistic(delta: np.ndarray, D: np.ndarray) -> float:
    """Mahalanobis statistic ``Δᵀ D⁺ Δ`` of a solution separation ``Δ`` (3,), rad, with its covariance ``D``.

    ``D`` is symmetrised and its eigenvalues below 1e-12 of the largest (directions the two solutions share)
    are dropped; a non-finite ``D`` (unobservable sub-solution) gives 0 (nothing to test).
    """
    D = _att_block(np.asarray(D, float))
    if not np.all(np.isfinite(D)):
        return 0.0
    w, V = np.linalg.eigh(0.5 * (D + D.T))
    if w[-1] <= 0.0:
        return 0.0
    keep = w > 1e-12 * w[-1]
    y = V[:, keep].T @ np.asarray(delta, float)
    return float(np.sum(y * y / w[keep]))


def rate_ci(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Clopper–Pearson (exact binomial) interval of a rate of ``k`` events in ``n`` epochs
    (``scipy.stats.binomtest(k, n).proportion_ci``); ``(nan, nan)`` for ``n = 0``. Epochs of one run are
    correlated in time, so the interval is the one of independent epochs: read it as a lower bound of the
    uncertainty."""
    if n <= 0:
        return float("nan"), float("nan")
    ci = stats.binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="exact")
    return float(ci.low), float(ci.high)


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


def separation_covariance(P0: np.ndarray, Pj: np.ndarray, C0j: np.ndarray | None = None) -> np.ndarray:
    """Covariance (3, 3) of the attitude separation ``x̂₀ − x̂ⱼ`` (rad²).

    ``cov(e₀ − eⱼ) = P₀ + Pⱼ − C₀ⱼ − C₀ⱼᵀ`` with the cross-covariance ``C₀ⱼ = E[e₀ eⱼᵀ]`` (Joerger & Pervan
    2013, Eq. 25); without ``C₀ⱼ`` the snapshot form ``Pⱼ − P₀`` (``C₀ⱼ = P₀``: exact for an optimal estimator that
    uses a superset of the sub-estimator's data, Brenner 1996). Non-finite input gives ``inf`` everywhere.
    """
    A = _att_block(np.asarray(P0, float))
    B = _att_block(np.asarray(Pj, float))
    if C0j is None:
        D = B - A
    else:
        C = _att_block(np.asarray(C0j, float))
        D = A + B - C - C.T
    if not np.all(np.isfinite(D)):
        return np.full((3, 3), np.inf)
    return 0.5 * (D + D.T)


class SolutionSeparationBank(EstimatorBase):
    """A bank of one all-in-view estimator and one sub-estimator per excluded sensor (an ``Estimator``).

    The all-in-view estimator's estimate is published, with ``extra`` holding the integrity quantities of the
    step: ``pl_cov_rad`` (its covariance PL at ``p_hmi``), ``pl_ss_rad`` (the solution-separation PL),
    ``ss_alert`` (any separation test failed), and per sensor ``ss_q_<sensor>`` (the separation statistic qⱼ,
    against ``ss_gate``) and ``ss_bound_<sensor>_rad`` (Tⱼ, the largest angle a passing separation can have).
    Every member sees the same measurements, less the excluded sensor's (:func:`fdir.recovery.exclude_sensors`).

    Separation covariance (``separation``):

    ``"cross"`` (default)
        The exact linearised cross-covariance ``C₀ⱼ = E[e₀ eⱼᵀ]`` of the all-in-view and each sub-filter,
        propagated beside the filters (Joerger & Pervan 2013, Eqs. 20–25) and recomputed from every member's
        public state: ``C⁻ = Φ₀ C Φⱼᵀ + ½(Q₀ + Q_c,ⱼ)`` (the same process noise drives both errors; ``Q_c,ⱼ`` is
        the sub-filter's process noise at the all-in-view filter's noise parameters, so extra torque noise given
        to a sub-filter by ``sub_params`` is its own and enters the separation covariance),
        ``C⁺ = A₀ C⁻ Aⱼᵀ + Σᵢ G₀ᵢ σᵢ² Gⱼᵢᵀ`` over the sensors i both used, with the update operator
        ``A = P⁺ (P⁻)⁻¹`` (= ∏(I − KᵢHᵢ) of the sequential updates) and the noise gain
        ``Gᵢ = wᵢ P⁺ H₃ᵢᵀ / σᵢ²`` (``H₃ᵢ = [[bᵢ×], 0]``, ``wᵢ`` the member's robust weight, 1 for L2): both follow
        from ``K = P⁺ Hᵀ R⁻¹`` of an update with the gain that is optimal for its (reweighted) R. For L2 filters with
        a common linearisation it reproduces ``C₀ⱼ = P₀`` (so ``Pⱼ − P₀``); robust weights, different
        linearisation points and skipped updates make it differ. Needs MEKF-family members in the dynamics form
        with the 6-state error (``mekf``, ``mekf-huber``, ``mekf-cauchy``); a monitored member is banked without
        its monitor (a re-initialisation would break the recursion).
    ``"difference"``
        ``Pⱼ − P₀`` (the snapshot formula), for any estimator.

    ``inflation`` (per sensor, ≥ 1) multiplies the separation σ of that hypothesis: the overbound of the
    separation's unmodelled errors (field-model, misalignment, time-correlated torque; docs/integrity.md),
    :data:`SEPARATION_INFLATION` by default.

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
    separation : {"cross", "difference"}
    inflation : dict of str to float, or None
        σ inflation of the separation per excluded sensor (``None``: :data:`SEPARATION_INFLATION`; a sensor not
        named: 1).
    systematic : dict or None
        The calibration uncertainty of each sensor, ``{sensor: {kind: σ}}`` with kinds ``"misalignment_rad"``
        (body rotation vector, σ per component), ``"bias"`` (added to the unit vector, σ per component),
        ``"residual_field_T"`` (magnetometer, σ per component, T) and ``"albedo"`` (``sun_coarse``: the Earth's
        albedo coefficient a, a scalar; σ is the root of the second moment it is bounded by, ``a_max``):
        constant errors the filters do not model (e.g. the ``[dispersions]`` table's, :func:`systematic_of`).
        Each member carries the linearised sensitivity ``M`` (6×m, m the parameter's dimension: 3, or 1 for
        the albedo) of its error to each such constant (``M⁺ = A Φ M − Gᵢ Jᵢ``, ``Jᵢ`` the vector error per
        unit parameter), so ``P_sys = Σ σ² M Mᵀ`` is added to every covariance and cross-covariance of the
        integrity formulas (``"cross"`` only). ``None``: none. ``sensors = ()`` with ``systematic`` gives the
        covariance PL of the estimator with its systematic errors (``extra["pl_cov_rad"]``) and no solution
        separation.
    albedo_head : AlbedoHead or None
        The coarse sun sensor's photodiode head and albedo grid (:func:`albedo_head_of`); needed when
        ``systematic`` has an ``"albedo"`` term (its Jacobian :func:`albedo_jacobian` is evaluated each step at
        the all-in-view estimate's attitude and the onboard orbit and sun).
    second_order_per_rad : float
        c ≥ 0 (1/rad): the systematic part's first-order model is off by at most c·r² (rad) in any direction for a
        response of r (rad) (measured: docs/integrity.md), carried as an isotropic attitude variance (c r²)² per
        parameter in each member's own systematic covariance (not in the cross terms: conservative for the
        separation). 0: first order only.
    sub_params : dict of str to dict, or None
        Estimator parameters of the sub-filter that excludes a sensor, ``{sensor: {parameter: value}}`` (e.g. a
        larger ``torque_psd_Nm2s``: a sub-filter that coasts on the dynamics about one vector needs more
        process noise to stay consistent than the all-in-view filter, docs/integrity.md "False alerts"); the
        all-in-view member keeps the base estimator's. ``None``: every member the same.
    """

    def __init__(self, estimator: Any, sensors: tuple[str, ...] = ("sun_fine", "sun_coarse", "nadir", "mag"),
                 budget: IntegrityBudget | None = None, inertia_kg_m2: Any = None, separation: str = "cross",
                 inflation: dict[str, float] | None = None,
                 systematic: dict[str, dict[str, float]] | None = None,
                 albedo_head: AlbedoHead | None = None, sub_params: dict[str, dict[str, Any]] | None = None,
                 second_order_per_rad: float = 0.0) -> None:
        self.estimator = estimator
        self.sensors = sensors
        self.budget = budget
        self.inertia_kg_m2 = inertia_kg_m2
        self.separation = separation
        self.inflation = inflation
        self.systematic = systematic
        self.albedo_head = albedo_head
        self.sub_params = sub_params
        self.second_order_per_rad = second_order_per_rad

    def _member(self, excluded: str | None = None) -> Any:
        from estimators._base import clone

        e = clone(self.estimator)
        if self.separation == "cross":
            from estimators.mekf import MEKF
            from estimators.monitor import Monitored

            if isinstance(e, Monitored):
                e = clone(e.estimator)
            if not isinstance(e, MEKF) or e.disturbance_tau_s is not None:
                raise ValueError("SolutionSeparationBank.separation: 'cross' needs an MEKF-family estimator with "
                                 f"the 6-state error (mekf, mekf-huber, mekf-cauchy), got {type(e).__name__}; "
                                 "use separation='difference'")
        if self.inertia_kg_m2 is not None and "inertia_kg_m2" in getattr(e, "get_params", dict)():
            e.set_params(inertia_kg_m2=self.inertia_kg_m2)
        if excluded is not None and self.sub_params and excluded in self.sub_params:
            e.set_params(**self.sub_params[excluded])
        return e

    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        if not self.sensors and not self.systematic:
            raise ValueError("SolutionSeparationBank.sensors: need at least one fault hypothesis (or systematic)")
        if self.separation not in ("cross", "difference"):
            raise ValueError(f"SolutionSeparationBank.separation: 'cross' or 'difference', got {self.separation!r}")
        infl = SEPARATION_INFLATION if self.inflation is None else dict(self.inflation)
        for s, v in infl.items():
            if not (isinstance(v, float | int) and math.isfinite(v) and v >= 1.0):
                raise ValueError(f"SolutionSeparationBank.inflation[{s!r}]: must be a finite number >= 1, got {v!r}")
        self.inflation_ = np.array([float(infl.get(s, 1.0)) for s in self.sensors])
        self.budget_ = self.budget if self.budget is not None else IntegrityBudget()
        unknown = set(self.sub_params or {}) - set(self.sensors)
        if unknown:
            raise ValueError(f"SolutionSeparationBank.sub_params: sensors {sorted(unknown)} are not hypotheses "
                             f"{self.sensors}")
        self.main_ = self._member()
        self.subs_ = [self._member(s) for s in self.sensors]
        for e in (self.main_, *self.subs_):
            e.reset(t_s, q_bo, omega_bi_b, P0)
        P = np.asarray(P0, dtype=float)
        self.C_ = [P.copy() for _ in self.sensors]  # identical initial errors: E[e0 ej'] = P0
        self.sys_: list[tuple[str, str, float]] = []
        for sensor, kinds in (self.systematic or {}).items():
            for kind, sig in kinds.items():
                if kind not in SYSTEMATIC_KINDS:
                    raise ValueError(f"SolutionSeparationBank.systematic[{sensor!r}]: unknown kind {kind!r} "
                                     f"(known: {', '.join(SYSTEMATIC_KINDS)})")
                if not (isinstance(sig, float | int) and math.isfinite(sig) and sig >= 0.0):
                    raise ValueError(f"SolutionSeparationBank.systematic[{sensor!r}][{kind!r}]: must be >= 0, "
                                     f"got {sig!r}")
                if sig > 0.0:
                    self.sys_.append((sensor, kind, float(sig)))
        if self.sys_ and self.separation != "cross":
            raise ValueError("SolutionSeparationBank.systematic: needs separation='cross'")
        if any(kind == "albedo" for _, kind, _ in self.sys_) and not isinstance(self.albedo_head, AlbedoHead):
            raise ValueError("SolutionSeparationBank.albedo_head: an 'albedo' systematic term needs the coarse sun "
                             f"sensor's AlbedoHead (albedo_head_of(scenario)), got {self.albedo_head!r}")
        n_m = len(self.sensors) + 1
        self.M_ = [[np.zeros((6, SYSTEMATIC_KINDS[kind])) for _, kind, _ in self.sys_] for _ in range(n_m)]

    # -------------------------------------------------------------------------------- cross-covariance
    @staticmethod
    def _pre(e: Any) -> tuple:
        """The member's state before its step (what its time update linearises at)."""
        return (e.q_.copy(), e.x2_.copy(), e.P_.copy(), np.array(e.B_o_, float), float(e.n_gg_),
                np.array(e.A_oi_, float), float(e.t_))

    @staticmethod
    def _linearisation(e: Any, pre: tuple, meas: Measurements, ctrl: Controls, est: Estimate,
                       prm_common: np.ndarray | None = None,
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
        """(Φ, Q, A, {sensor: G}, Q_c) of one member's step, recomputed from its public state with its own
        kernels; ``Q_c`` is its process noise with the noise parameters ``prm_common`` (the all-in-view filter's:
        the part of the process noise that is common to both errors), ``Q`` when they are its own."""
        q, x2, P, B_o, n_gg, A_oi0, t0 = pre
        if e.mode_ != 0:
            raise ValueError("SolutionSeparationBank.separation: 'cross' needs the MEKF's dynamics form (the "
                             "telemetry has a rate gyro: gyro form); use separation='difference'")
        k = e.kern_
        dt = float(meas.t_s) - t0
        Pp = est.P
        if dt > 0.0:
            F = k.mekf_F(q, x2[:3], np.asarray(ctrl.wheel_h_b, float), np.asarray(ctrl.dipole_b, float), B_o, n_gg,
                         e.J_, e.Jinv_)
            Phi = k.taylor_phi(F, dt)
            prm = e.prm_
            _, _, Pm = k.mekf_propagate_dynamics(q, x2, P, dt, e.J_, e.Jinv_, np.asarray(ctrl.dipole_b, float), B_o,
                                                 np.asarray(ctrl.wheel_torque_b, float),
                                                 np.asarray(ctrl.wheel_h_b, float), n_gg, e.substeps, prm[0], prm[1],
                                                 prm[2], prm[3], prm[4], A_oi0, np.asarray(meas.A_oi, float))
            Q = Pm - Phi @ P @ Phi.T
            Qc = Q
            if prm_common is not None and not np.array_equal(prm_common, prm):
                pc = prm_common
                _, _, Pmc = k.mekf_propagate_dynamics(q, x2, P, dt, e.J_, e.Jinv_, np.asarray(ctrl.dipole_b, float),
                                                      B_o, np.asarray(ctrl.wheel_torque_b, float),
                                                      np.asarray(ctrl.wheel_h_b, float), n_gg, e.substeps, pc[0],
                                                      pc[1], pc[2], pc[3], pc[4], A_oi0, np.asarray(meas.A_oi, float))
                Qc = Pmc - Phi @ P @ Phi.T
        else:
            Phi, Q, Pm = np.eye(6), np.zeros((6, 6)), P
            Qc = Q
        A = np.linalg.solve(Pm.T, Pp.T).T  # P⁺ (P⁻)⁻¹
        G = {}
        for s in est.nis:
            if s == "star":
                continue
            w = float(est.weights.get(s, 1.0)) if est.weights else 1.0
            if w <= 0.0:
                continue
            # the prediction the update linearised at: b = A(q̂) v_o (the posterior q̂: the sequential updates
            # relinearise, and the remaining difference is the step's correction, ~1e-4 rad)
            v_o = np.asarray(meas.refs_o[s], float)
            b = quat_to_dcm(est.q_bo) @ (v_o / np.linalg.norm(v_o))
            H3t = np.zeros((6, 3))
            H3t[:3, :] = -skew(b)  # [b×]ᵀ = −[b×]
            G[s] = w / float(meas.sigma[s]) ** 2 * (Pp @ H3t)
        return Phi, Q, A, G, Qc

    def _propagate_cross(self, pres: list, meas_list: list, ctrl: Controls, ests: list) -> None:
        prm0 = self.main_.prm_
        lin = [self._linearisation(e, p, m, ctrl, est, None if i == 0 else prm0) for i, (e, p, m, est) in enumerate(
            zip((self.main_, *self.subs_), pres, meas_list, ests, strict=True))]
        Phi0, Q0, A0, G0, _ = lin[0]
        meas = meas_list[0]
        for j, (Phij, _, Aj, Gj, Qcj) in enumerate(lin[1:]):
            # the process noise common to both errors: the all-in-view filter's model of the true disturbance,
            # linearised at each member's state; a sub-filter's extra noise (sub_params) is its own overbound
            C = Phi0 @ self.C_[j] @ Phij.T + 0.5 * (Q0 + Qcj)
            C = A0 @ C @ Aj.T
            for s in G0.keys() & Gj.keys():
                C = C + float(meas.sigma[s]) ** 2 * (G0[s] @ Gj[s].T)
            self.C_[j] = C
        if not self.sys_:
            return
        J = {}
        for i, (sensor, kind, _) in enumerate(self.sys_):
            if sensor in meas.vectors_b and bool(meas.valid.get(sensor, False)):
                # (the albedo's at the onboard geometry through the all-in-view estimate)
                J[i] = systematic_jacobian(meas, sensor, kind, ests[0].q_bo, self.albedo_head)
        for f, (Phi, _, A, G, _) in enumerate(lin):
            M = self.M_[f]
            for i, (sensor, _, _) in enumerate(self.sys_):
                m = A @ (Phi @ M[i])
                if sensor in G and i in J:
                    m = m - G[sensor] @ J[i]
                M[i] = m

    def systematic_covariances(self) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """``(P_sys,0, [P_sys,j], [C_sys,0j])`` (6, 6) of the current step: ``Σ σ² M Mᵀ`` and ``Σ σ² M₀ Mⱼᵀ``."""
        def cov(a: list[np.ndarray], b: list[np.ndarray]) -> np.ndarray:
            out = np.zeros((6, 6))
            for (_, _, sig), x, y in zip(self.sys_, a, b, strict=True):
                out += sig * sig * (x @ y.T)
            return out

        def floor(M: list[np.ndarray]) -> np.ndarray:
            # the linearisation's residual, bounded by c·|response|² (rad) in any direction: an isotropic attitude
            # variance (c r²)² per parameter, r = σ|M_att| (own errors only: not in the cross terms, which makes
            # the separation covariance larger, i.e. conservative)
            out = np.zeros((6, 6))
            c = float(self.second_order_per_rad or 0.0)
            if c > 0.0:
                for (_, _, sig), x in zip(self.sys_, M, strict=True):
                    r2 = sig * sig * float(np.sum(x[:3] ** 2))
                    out[:3, :3] += np.eye(3) * (c * r2) ** 2
            return out

        M0 = self.M_[0]
        return (cov(M0, M0) + floor(M0), [cov(Mj, Mj) + floor(Mj) for Mj in self.M_[1:]],
                [cov(M0, Mj) for Mj in self.M_[1:]])

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        cross = self.separation == "cross"
        members = (self.main_, *self.subs_)
        meas_list = [meas] + [exclude_sensors(meas, (s,)) for s in self.sensors]
        pres = [self._pre(e) for e in members] if cross else None
        ests = [e.step(k, m, ctrl) for e, m in zip(members, meas_list, strict=True)]
        if cross:
            self._propagate_cross(pres, meas_list, ctrl, ests)
        e0, subs = ests[0], ests[1:]
        b = self.budget_
        n = len(subs)
        P0 = e0.P
        Ps = [e.P for e in subs]
        Cs = list(self.C_) if cross else [None] * n
        if self.sys_:
            S0, Sj, Sc = self.systematic_covariances()
            P0 = P0 + S0
            Ps = [P + S for P, S in zip(Ps, Sj, strict=True)]
            Cs = [C + S for C, S in zip(Cs, Sc, strict=True)]
        extra = dict(e0.extra)
        extra["pl_cov_rad"] = float(covariance_pl(P0, b.p_hmi))
        extra["pl_cov_filter_rad"] = float(covariance_pl(e0.P, b.p_hmi))
        if n == 0:
            return dataclasses.replace(e0, extra=extra)
        D = [self.inflation_[j] ** 2 * separation_covariance(P0, Pj, Cj)
             for j, (Pj, Cj) in enumerate(zip(Ps, Cs, strict=True))]
        pl, T, pl_j = solution_separation_pl(P0, Ps, b, D, per_hypothesis=True)
        gate = separation_gate(b.p_fa, n)
        q = np.array([separation_statistic(attitude_error(e0.q_bo, e.q_bo), Dj) for e, Dj in zip(subs, D,
                                                                                                   strict=True)])
        self.P_int_ = [P0, *Ps]  # the covariances the integrity formulas used (with the systematic part)
        extra.update({
            "pl_ss_rad": pl,
            "ss_alert": bool(np.any(q > gate)),
            "ss_gate": gate,
            **{f"ss_q_{s}": float(x) for s, x in zip(self.sensors, q, strict=True)},
            **{f"ss_bound_{s}_rad": float(t) for s, t in zip(self.sensors, T, strict=True)},
            **{f"ss_pl_{s}_rad": float(x) for s, x in zip(self.sensors, pl_j, strict=True)},
        })
        return dataclasses.replace(e0, extra=extra)


#: systematic parameter kinds and their dimension (docs/integrity.md "Calibration uncertainty", "Earth albedo")
SYSTEMATIC_KINDS: dict[str, int] = {"misalignment_rad": 3, "bias": 3, "residual_field_T": 3, "albedo": 1}


@dataclass(frozen=True)
class AlbedoHead:
    """The coarse sun sensor's photodiode head and albedo grid, as the onboard software knows them (design data).

    Attributes
    ----------
    normals : ndarray (K, 3)
        Unit diode normals, body frame (:func:`testbed.sensors.photodiode_head`).
    solve : ndarray (3, K)
        The head's linear solve ``N⁺``.
    face : ndarray (3,)
        Outward normal of the body face the sensor sits on (cells behind it are blocked).
    has_face : bool
    radius_m : float
        Earth radius (m) of the albedo model.
    n_rings, n_azimuth : int
        Grid over the visible cap (``environment.albedo``).
    """

    normals: np.ndarray
    solve: np.ndarray
    face: np.ndarray
    has_face: bool
    radius_m: float
    n_rings: int
    n_azimuth: int


def albedo_head_of(scenario: Any) -> AlbedoHead:
    """The :class:`AlbedoHead` of a scenario's coarse sun sensor: the head and face of the simulator
    (:func:`testbed.sensors.photodiode_head`, :func:`testbed.sensors.mount_face_normal`) and the albedo grid of
    ``environment.albedo`` (not its albedo value: that is the per-run truth the onboard software does not know)."""
    from testbed.environment.eclipse import R_EARTH_M
    from testbed.sensors import mount_face_normal, photodiode_head

    cs = scenario.sensors.coarse_sun
    normals, solve = photodiode_head(cs.boresight_b, scenario.sensors.coarse_sun_head)
    face = mount_face_normal(cs.position_m, scenario.spacecraft.body_size_m)
    cfg = scenario.environment.albedo
    return AlbedoHead(normals, solve, np.ascontiguousarray(face, dtype=float), True, float(R_EARTH_M),
                      int(cfg.n_rings), int(cfg.n_azimuth))


def albedo_jacobian(head: AlbedoHead, nadir_b: np.ndarray, sun_b: np.ndarray, r_m: float) -> np.ndarray:
    """Coarse-sun direction error per unit albedo coefficient, ``J_a`` (3, 1), body frame.

    The truth's sensor sees ``v = s + a·d`` with ``d = N⁺ ΔI(a = 1)`` (:func:`testbed.sensors.albedo_offset`,
    the same kernel the simulator's sensor stage calls; ``ΔI`` is linear in ``a``), then normalises:
    ``v/|v| = s + a (I − s sᵀ) d + O(a²|d|²)``, so ``J_a = (I − s sᵀ) d``.

    Parameters
    ----------
    head : AlbedoHead
    nadir_b, sun_b : ndarray (3,)
        Unit nadir and sun directions in body (onboard: the orbit-frame references through the estimated
        attitude).
    r_m : float
        Orbit radius (m).
    """
    from testbed.sensors import albedo_offset

    s = np.ascontiguousarray(sun_b, dtype=float)
    s = s / np.linalg.norm(s)
    n = np.ascontiguousarray(nadir_b, dtype=float)
    n = n / np.linalg.norm(n)
    currents = np.empty(head.normals.shape[0])
    d = np.empty(3)
    albedo_offset(n, s, float(r_m), head.normals, head.solve, head.face, bool(head.has_face), 1.0,
                  float(head.radius_m), int(head.n_rings), int(head.n_azimuth), currents, d)
    return ((np.eye(3) - np.outer(s, s)) @ d)[:, None]


def _systematic_jacobian(meas: Measurements, sensor: str, kind: str) -> np.ndarray:
    """Vector error (3,) per unit systematic parameter (3,) of a direction sensor, at the measured vector v:
    misalignment θ: ``R(θ)v − v ≈ θ × v = −[v×]θ``; bias β added before normalisation: ``(I − vvᵀ)β``; residual
    field r (T) added to the field: ``(I − vvᵀ) r / |B|`` (|B| of the onboard reference field)."""
    v = np.asarray(meas.vectors_b[sensor], float)
    v = v / np.linalg.norm(v)
    if kind == "misalignment_rad":
        return -skew(v)
    T = np.eye(3) - np.outer(v, v)
    if kind == "bias":
        return T
    return T / float(np.linalg.norm(meas.mag_ref_o_T))


def systematic_jacobian(meas: Measurements, sensor: str, kind: str, q_bo: np.ndarray,
                        albedo_head: AlbedoHead | None) -> np.ndarray:
    """Vector error per unit systematic parameter of ``sensor`` at this step (3, d): (3, 3) for the vector
    parameters (:func:`_systematic_jacobian`), (3, 1) for the albedo coefficient (:func:`albedo_jacobian` at the
    onboard geometry through the estimate ``q_bo``: nadir and sun references in body, the orbit radius)."""
    if kind == "albedo":
        A = quat_to_dcm(q_bo)
        return albedo_jacobian(albedo_head, A @ np.asarray(meas.refs_o["nadir"], float),
                               A @ np.asarray(meas.refs_o[sensor], float), float(meas.orbit_radius_m))
    return _systematic_jacobian(meas, sensor, kind)


def systematic_of(scenario: Any) -> dict[str, dict[str, float]]:
    """The sensors' calibration uncertainty from a scenario's ``[dispersions]`` table (σ per component), in the
    form of :class:`SolutionSeparationBank`'s ``systematic``.

    With the Earth's albedo on (``environment.albedo.enabled``) the coarse sun sensor also gets an ``"albedo"``
    term whose σ is the largest albedo the onboard software must allow for: the upper end of
    ``dispersions.albedo`` when the scenario draws it, else the scenario's ``environment.albedo.albedo``. The
    albedo's error is not zero-mean (a ≥ 0), so σ bounds its second moment, ``E[a²] ≤ a_max²``
    (docs/integrity.md "Earth albedo"). ``{}`` without dispersions and albedo.
    """
    d = getattr(scenario, "dispersions", None)
    alb = getattr(getattr(scenario, "environment", None), "albedo", None)
    albedo_on = bool(alb is not None and alb.enabled)
    a_max = 0.0
    if albedo_on:
        drawn = d is not None and d.enabled and d.albedo is not None
        a_max = float(d.albedo[1]) if drawn else float(alb.albedo)
    if d is None or not d.enabled:
        return {"sun_coarse": {"albedo": a_max}} if a_max > 0 else {}
    out: dict[str, dict[str, float]] = {}
    for attr, name in (("fine_sun", "sun_fine"), ("coarse_sun", "sun_coarse"), ("nadir", "nadir"),
                       ("magnetometer", "mag")):
        sd = getattr(d.sensors, attr)
        k = {"misalignment_rad": math.radians(sd.misalignment_deg), "bias": float(sd.bias)}
        if name == "mag":
            k["residual_field_T"] = float(d.sensors.residual_field_nT) * 1e-9
        if name == "sun_coarse":
            k["albedo"] = a_max
        out[name] = {a: v for a, v in k.items() if v > 0}
    return {a: v for a, v in out.items() if v}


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
