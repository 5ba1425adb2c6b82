"""Solution separation for the factor graph's sliding window: marginal-based sub-solutions, one per sensor.

A bank of sub-graphs (one factor graph per excluded sensor) costs five graphs per replay. This is the
marginal-based equivalent for the fixed-lag window (docs/integrity.md, "Factor graph: marginal-based solution
separation"):

* **Fault hypotheses.** ``H_j``: sensor j is faulty *within the window* (the last ``lag_s`` seconds). Everything
  older has been marginalised into the window's prior, which is common to the all-in-view solution and every
  sub-solution: it cannot be split by sensor any more. A fault older than the lag is in that prior.
* **System.** At each step every factor the smoother holds is linearised at the current (all-in-view) estimate
  x̂ (:meth:`~estimators.factor_graph.estimator.FactorGraphEstimator.window_information`): the Gauss–Newton model
  of the window cost is ``F(x̂ ⊕ δ) ≈ F(x̂) − ηᵀδ + ½ δᵀΛδ`` with ``Λ = Σ HᵢᵀRᵢ⁻¹Hᵢ`` (the prior's information
  included) and ``η = −∇F(x̂)``; sensor j's factors contribute ``(Λ_j, η_j)``.
* **Sub-solutions.** Without sensor j the cost is ``F − F_j``, with Hessian ``Λ − Λ_j`` and gradient
  ``−(η − η_j)`` at x̂, so one Gauss–Newton step gives ``δ_j = (Λ − Λ_j)⁻¹(η − η_j)``; the all-in-view step is
  ``δ₀ = Λ⁻¹η`` (≈ 0: x̂ is iSAM2's solution, off the optimum of this linearisation by its relinearisation
  threshold's second-order terms). Relative to the all-in-view solution, ``δ_j − δ₀ = (Λ − Λ_j)⁻¹ g_j`` with
  ``g_j = Λ_jδ₀ − η_j = Σ_{i∈j} HᵢᵀRᵢ⁻¹rᵢ`` the gradient of sensor j's factors there, i.e. one Gauss–Newton
  step ``−(Λ − Λ_j)⁻¹ ∇(F − F_j)`` on the remaining cost (whose gradient at the optimum is ``−g_j``).
* **Separation.** ``Δ_j = [δ_j − δ₀]_θ`` (the newest state's attitude; both steps are tangent vectors at the same
  x̂, so this is the angle between the two solutions to second order), covariances ``P₀ = [Λ⁻¹]``,
  ``P_j = [(Λ − Λ_j)⁻¹]`` (newest 6×6 blocks) and ``D_j = P_j − P₀``: exact for the linearised window with L2
  factors, because x̂₀ is the minimum-variance estimate from a superset of x̂_j's data with the same prior
  (the orthogonality argument of Brenner 1996; :func:`fdir.integrity.separation_covariance` without C).
* **Test and PL** are those of :class:`fdir.integrity.SolutionSeparationBank`, by the same functions
  (:func:`~fdir.integrity.separation_statistic`, :func:`~fdir.integrity.solution_separation_pl`, the gate
  ``χ²₃⁻¹(1 − P_fa/n)``).

Robust losses: ``Λ``, ``η`` carry the weights of the robust factors at x̂ (GTSAM's reweighted linearisation), so
the sub-solution keeps the all-in-view weights of the other sensors (it does not re-weight without j) and
``P_j − P₀`` is no longer exact (a down-weighted estimator is not the minimum-variance one).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import linalg

from estimators._base import EstimatorBase
from fdir.integrity import (
    AlbedoHead,
    IntegrityBudget,
    SolutionSeparationBank,
    covariance_pl,
    separation_covariance,
    separation_gate,
    separation_statistic,
    solution_separation_pl,
    systematic_jacobian,
)
from testbed.interfaces import Controls, Estimate, Measurements

__all__ = ["WindowSeparation", "WindowSubSolutions", "window_sub_solutions"]


@dataclasses.dataclass(frozen=True)
class WindowSubSolutions:
    """The sub-solutions of one step's window (newest state; rad, rad/s).

    Attributes
    ----------
    delta0 : ndarray (6,)
        All-in-view Gauss–Newton step ``[Λ⁻¹η]`` of the newest state (``δθ``, ``δω``).
    P0 : ndarray (6, 6)
        All-in-view marginal ``[Λ⁻¹]`` of the newest state.
    delta : list of ndarray (6,)
        Per hypothesis ``[δ_j − δ₀]``: the separation of the sub-solution (its attitude part is ``Δ_j``).
    P : list of ndarray (6, 6)
        Per hypothesis ``[(Λ − Λ_j)⁻¹]``; ``inf`` everywhere when ``Λ − Λ_j`` is not positive definite.
    D : list of ndarray (3, 3)
        Per hypothesis the attitude separation covariance ``P_j − P₀`` (rad²).
    solved : list of (ndarray (6, m) or None)
        Per hypothesis the newest state's rows of ``(Λ − Λ_j)⁻¹ G_j`` for the given right-hand sides.
    """

    delta0: np.ndarray
    P0: np.ndarray
    delta: list[np.ndarray]
    P: list[np.ndarray]
    D: list[np.ndarray]
    solved: list[np.ndarray | None]


def window_sub_solutions(Lam: np.ndarray, eta: np.ndarray, parts: Sequence[tuple[np.ndarray, np.ndarray]],
                         rhs: Sequence[np.ndarray | None] | None = None) -> WindowSubSolutions:
    """One-step sub-solutions of a linearised window without each part's factors (module docstring).

    Parameters
    ----------
    Lam : ndarray (n, n)
        Information ``Λ`` of the whole window (the common prior included), newest state's 6 rows last.
    eta : ndarray (n,)
        ``η = Aᵀb = −∇F`` at the linearisation point (the Gauss–Newton step is ``Λ⁻¹η``).
    parts : sequence of (ndarray (n, n), ndarray (n,))
        ``(Λ_j, η_j)`` of the factors each hypothesis removes (an empty part: ``Λ_j = 0``, no separation).
    rhs : sequence of (ndarray (n, m) or None), or None
        Per hypothesis further right-hand sides ``G``: ``[(Λ − Λ_j)⁻¹ G]`` of the newest state is returned in
        ``solved`` (the systematic sensitivity of the separation, :class:`WindowSeparation`).

    Returns
    -------
    WindowSubSolutions
    """
    Lam = np.asarray(Lam, dtype=float)
    eta = np.asarray(eta, dtype=float)
    n = Lam.shape[0]
    if Lam.shape != (n, n) or eta.shape != (n,) or n < 6:
        raise ValueError(f"window_sub_solutions: Lam must be (n, n) and eta (n,) with n >= 6, got {Lam.shape}, "
                         f"{eta.shape}")
    B = np.zeros((n, 7))  # [η − η_j, the newest state's unit columns]
    B[:, 0] = eta
    B[n - 6:, 1:] = np.eye(6)
    c0 = linalg.cho_factor(Lam, lower=True, check_finite=True)
    s0 = linalg.cho_solve(c0, B)
    d0 = s0[n - 6:, 0].copy()
    P0 = s0[n - 6:, 1:]
    P0 = 0.5 * (P0 + P0.T)
    delta, P, D, solved = [], [], [], []
    extra = list(rhs) if rhs is not None else [None] * len(parts)
    if len(extra) != len(parts):
        raise ValueError(f"window_sub_solutions.rhs: one per part ({len(parts)}), got {len(extra)}")
    for (L_j, e_j), G in zip(parts, extra, strict=True):
        B[:, 0] = eta - e_j
        try:
            c = linalg.cho_factor(Lam - L_j, lower=True, check_finite=True)
        except linalg.LinAlgError:  # sensor j's factors carry information nothing else in the window has
            delta.append(np.zeros(6))
            P.append(np.full((6, 6), np.inf))
            D.append(np.full((3, 3), np.inf))
            solved.append(None if G is None else np.full((6, G.shape[1]), np.inf))
            continue
        s = linalg.cho_solve(c, B if G is None else np.hstack([B, G]))
        Pj = s[n - 6:, 1:7]
        Pj = 0.5 * (Pj + Pj.T)
        delta.append(s[n - 6:, 0] - d0)
        P.append(Pj)
        D.append(separation_covariance(P0, Pj))
        solved.append(None if G is None else s[n - 6:, 7:].copy())
    return WindowSubSolutions(d0, P0, delta, P, D, solved)


@functools.cache
def _blas() -> Any:
    """The BLAS thread-pool controller (threadpoolctl): the window's 126-state solves run single-threaded —
    OpenBLAS's threads on these small matrices cost 2–4× the CPU on this loaded 2-core machine (400 steps of
    a dispersed replay: 7.0–13.4 CPU-s threaded, 3.2–3.4 CPU-s single-threaded)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def _graph_of(e: Any) -> Any:
    """The running factor graph of ``e`` (itself, or the one inside a lock-out monitor)."""
    from estimators.factor_graph import FactorGraphEstimator

    g = getattr(e, "inner_", e)
    if not isinstance(g, FactorGraphEstimator):
        raise ValueError(f"WindowSeparation.estimator: needs a FactorGraphEstimator (or a Monitored one), got "
                         f"{type(g).__name__}")
    return g


class WindowSeparation(EstimatorBase):
    """Solution separation of a factor graph's sliding window (an ``Estimator``; see the module docstring).

    Publishes the all-in-view estimate of ``estimator`` with, in ``Estimate.extra``, the quantities of
    :class:`fdir.integrity.SolutionSeparationBank` with the same meaning: ``pl_cov_rad`` (the covariance PL of
    the estimator's own covariance plus the systematic part), ``pl_ss_rad`` (the solution-separation PL),
    ``ss_alert``, ``ss_gate``, and per sensor ``ss_q_<sensor>`` (qⱼ) and ``ss_bound_<sensor>_rad`` (Tⱼ); also
    ``ss_gn_rad``, the norm of the all-in-view Gauss–Newton step of the newest attitude (how far the published
    estimate is from the optimum of the linearised window).

    Parameters
    ----------
    estimator : FactorGraphEstimator or Monitored
        The graph (iSAM2 solver, per-step graph); cloned at ``reset``.
    sensors : tuple of str
        The fault hypotheses (one per sensor: its factors in the window removed).
    budget : IntegrityBudget or None
    inertia_kg_m2 : array_like (3, 3) or None
        Passed to the estimator (and the companion) if it has this parameter.
    systematic : dict or None
        The sensors' calibration uncertainty (:func:`fdir.integrity.systematic_of`). A companion MEKF bank
        without hypotheses (``SolutionSeparationBank(companion, sensors=())``, as the study's ``fg-l2``
        pipeline) carries the sensitivity of the data before the window; the window's own linear system gives
        the all-in-view sensitivity ``E`` at every window state and the separation's, ``a_j = ∂Δⱼ/∂c``; then
        ``P₀ += Σ σ² M₀M₀ᵀ``, ``P_j += Σ σ² (M₀ − a_j)(M₀ − a_j)ᵀ``, ``D_j += Σ σ² a_j a_jᵀ`` (docs/integrity.md).
        ``pl_cov_rad`` uses the companion's ``P_sys`` (as ``fg-l2``).
    companion : str or None
        Registered name of that MEKF (``None``: ``"mekf"`` for an L2 graph, ``"mekf-huber"`` otherwise).
    albedo_head : AlbedoHead or None
        The coarse sun sensor's head (:func:`fdir.integrity.albedo_head_of`); needed when ``systematic`` has an
        ``"albedo"`` term (passed to the companion; the window rows use the same Jacobian).
    """

    def __init__(self, estimator: Any, sensors: tuple[str, ...] = ("sun_fine", "sun_coarse", "nadir", "mag"),
                 budget: IntegrityBudget | None = None, inertia_kg_m2: Any = None,
                 systematic: dict[str, dict[str, float]] | None = None, companion: str | None = None,
                 albedo_head: AlbedoHead | None = None) -> None:
        self.estimator = estimator
        self.sensors = sensors
        self.budget = budget
        self.inertia_kg_m2 = inertia_kg_m2
        self.systematic = systematic
        self.albedo_head = albedo_head
        self.companion = companion

    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        import estimators
        from estimators._base import clone

        if not self.sensors:
            raise ValueError("WindowSeparation.sensors: need at least one fault hypothesis")
        e = clone(self.estimator)
        if self.inertia_kg_m2 is not None and "inertia_kg_m2" in e.get_params():
            e.set_params(inertia_kg_m2=self.inertia_kg_m2)
        g = getattr(e, "estimator", e)
        _graph_of(g)
        if g.solver != "isam2":
            raise ValueError(f"WindowSeparation.estimator: needs solver='isam2', got {g.solver!r}")
        e.reset(t_s, q_bo, omega_bi_b, P0)
        self.estimator_ = e
        self.budget_ = self.budget if self.budget is not None else IntegrityBudget()
        self.gate_ = separation_gate(self.budget_.p_fa, len(self.sensors))
        self.companion_ = None
        if self.systematic:
            name = self.companion or ("mekf" if g.loss == "none" else "mekf-huber")
            self.companion_ = SolutionSeparationBank(estimators.make(name), sensors=(), budget=self.budget_,
                                                     inertia_kg_m2=self.inertia_kg_m2, systematic=self.systematic,
                                                     albedo_head=self.albedo_head)
            self.companion_.reset(t_s, q_bo, omega_bi_b, P0)
        self.hist_: dict[int, tuple[np.ndarray, dict[int, np.ndarray]]] = {}

    def _record_systematic(self, k: int, meas: Measurements, ctrl: Controls, q_bo: np.ndarray) -> np.ndarray:
        """Step the companion; keep its sensitivity ``M`` (n_c, 6, 3) and each parameter's vector error per unit
        ``J`` (n_c, 3, 3; :func:`fdir.integrity.systematic_jacobian` at the estimate ``q_bo``, zero where its sensor
        is not valid; a scalar parameter, the albedo coefficient, in the first column, the others zero) of
        step ``k``; return its ``P_sys`` (6, 6)."""
        comp = self.companion_
        comp.step(k, meas, ctrl)
        J = np.zeros((len(comp.sys_), 3, 3))
        M = np.zeros((len(comp.sys_), 6, 3))
        for c, (sensor, kind, _) in enumerate(comp.sys_):
            # a scalar parameter (the albedo coefficient) fills the first column; the others stay zero
            if sensor in meas.vectors_b and bool(meas.valid.get(sensor, False)):
                Jc = systematic_jacobian(meas, sensor, kind, q_bo, self.albedo_head)
                J[c, :, :Jc.shape[1]] = Jc
            M[c, :, :comp.M_[0][c].shape[1]] = comp.M_[0][c]
        self.hist_[int(k)] = (M, J, float(meas.t_s))
        return comp.systematic_covariances()[0]

    def _rows(self, rows: list[tuple[int, int, np.ndarray, np.ndarray]]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A sensor's window rows as arrays: state offsets (m,), ``A`` (m, 3, 3), the row whitening
        ``W = ‖A‖_F/√2`` (m,) (a direction row's unwhitened Jacobian ``[b×]`` has ``‖[b×]‖_F = √2``) and the
        recorded ``J`` of the row's step (m, n_c, 3, 3)."""
        n_c = len(self.companion_.sys_)
        off = np.array([r[1] for r in rows], dtype=np.int64)
        A = np.array([r[2] for r in rows])
        W = np.linalg.norm(A, axis=(1, 2)) / math.sqrt(2.0)
        zero = np.zeros((n_c, 3, 3))
        J = np.array([self.hist_[r[0]][1] if r[0] in self.hist_ else zero for r in rows])
        return off, A, W, J

    def _window_sensitivity(self, g: Any, Lam: np.ndarray, rows: dict, prior: np.ndarray) -> np.ndarray:
        """``E`` (n, 3 n_c): the all-in-view window solution's sensitivity to each calibration parameter
        (estimate relative to the truth, so ``δθ = −E c`` at every window state), from the linear system:
        ``E = Λ⁻¹ [Λ_p e_p + Σᵢ Aᵢᵀ Wᵢ J_c,ᵢ]`` with the prior's error ``e_p = −M⁻`` (the prior is the
        prediction of the state from the data before it: the companion's sensitivity at the step before,
        propagated by the kinematics ``δθ⁻ = δθ + dt δω``) and the window's measurement rows of each
        parameter's sensor (``rows``: :meth:`_rows` per sensor)."""
        sys_ = self.companion_.sys_
        n_c = len(sys_)
        n = Lam.shape[0]
        B = np.zeros((n, 3 * n_c))
        for i, st in enumerate(g.window_):
            cols = prior[:, 6 * i:6 * i + 6]
            h = self.hist_.get(st.k - 1)
            if h is None or not cols.any():
                continue
            Mp = h[0].copy()  # (n_c, 6, 3), predicted to the state
            Mp[:, :3] += (st.t - h[2]) * Mp[:, 3:]
            B -= cols @ np.concatenate(list(Mp), axis=1)
        for c, (s_c, _, _) in enumerate(sys_):
            if s_c in rows:
                off, A, W, J = rows[s_c]
                v = W[:, None, None] * np.einsum("mji,mjk->mik", A, J[:, c])  # Aᵢᵀ Wᵢ J_c,ᵢ
                idx = off[:, None] + np.arange(3)
                np.add.at(B[:, 3 * c:3 * c + 3], idx, v)
        return linalg.cho_solve(linalg.cho_factor(Lam, lower=True), B)

    def _systematic_rhs(self, n: int, rows: tuple, sensor: str, E: np.ndarray) -> np.ndarray:
        """``G_j`` (n, 3 n_c): per parameter c, ``−Σ_{i∈j} Aᵢᵀ(Aᵢ M_c,ᵢ + Wᵢ J_c,ᵢ)`` at the rows of sensor j
        (``M_c,ᵢ = −E_c`` the δθ sensitivity of the row's state; ``J`` only for sensor j's own parameters), so
        that ``[(Λ − Λ_j)⁻¹ G_j]`` is the separation's sensitivity ``∂Δⱼ/∂c``."""
        off, A, W, J = rows
        idx = off[:, None] + np.arange(3)
        AtA = np.einsum("mji,mjk->mik", A, A)
        g = np.einsum("mij,mjk->mik", AtA, E[idx])  # Aᵢᵀ Aᵢ E (m, 3, 3 n_c) = −Aᵢᵀ Aᵢ M
        for c, (s_c, _, _) in enumerate(self.companion_.sys_):
            if s_c == sensor:
                g[:, :, 3 * c:3 * c + 3] -= W[:, None, None] * np.einsum("mji,mjk->mik", A, J[:, c])
        G = np.zeros((n, E.shape[1]))
        np.add.at(G, idx, g)  # −Σ Aᵀ(A M + W J)
        return G

    def _sub_solutions(self, g: Any) -> tuple[WindowSubSolutions, np.ndarray | None]:
        """The step's sub-solutions and (with ``systematic``) the window sensitivity ``E``, single-threaded
        BLAS (:func:`_blas`)."""
        with _blas().limit(limits=1, user_api="blas"):
            Lam, eta, factors, prior = g.window_information()
            n = Lam.shape[0]
            E = None
            if self.companion_ is not None:
                arrs = {s: self._rows(r) for s, r in factors.items()}
                E = self._window_sensitivity(g, Lam, arrs, prior)
            parts, rhs = [], []
            for s in self.sensors:
                L_s, e_s = np.zeros((n, n)), np.zeros(n)
                for _, off, A, bb in factors.get(s, ()):
                    L_s[off:off + 3, off:off + 3] += A.T @ A
                    e_s[off:off + 3] += A.T @ bb
                parts.append((L_s, e_s))
                if self.companion_ is not None:
                    rhs.append(self._systematic_rhs(n, arrs[s], s, E) if s in factors else None)
            sub = window_sub_solutions(Lam, eta, parts, rhs if self.companion_ is not None else None)
            if self.companion_ is not None:
                k_old = g.window_[0].k
                for kk in [kk for kk in self.hist_ if kk < k_old - 1]:  # (k_old − 1: the prior's)
                    del self.hist_[kk]
        return sub, E

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        if not hasattr(self, "estimator_"):
            raise RuntimeError("WindowSeparation.step: call reset() first")
        e0 = self.estimator_.step(k, meas, ctrl)
        b = self.budget_
        S = self._record_systematic(k, meas, ctrl, e0.q_bo) if self.companion_ is not None else np.zeros((6, 6))
        extra = dict(e0.extra)
        extra["pl_cov_filter_rad"] = float(covariance_pl(e0.P, b.p_hmi))
        extra["pl_cov_rad"] = float(covariance_pl(e0.P + S, b.p_hmi)) if self.companion_ is not None \
            else extra["pl_cov_filter_rad"]
        g = _graph_of(self.estimator_)
        reinit = isinstance(extra.get("monitor"), dict) and bool(extra["monitor"].get("reinit", False))
        sub, E = None, None
        n_h = len(self.sensors)
        if not reinit and g.window_:  # (a fresh window after a re-initialisation: no separation to test yet)
            sub, E = self._sub_solutions(g)
        self.sub_ = sub
        if sub is None:
            q = np.zeros(n_h)
            pl, T = math.inf, np.full(n_h, math.inf)
            gn = 0.0
        else:
            P0 = sub.P0[:3, :3].copy()
            M0 = []  # the newest attitude's δθ sensitivity to each calibration parameter (3, 3)
            if E is not None:
                for c, (_, _, sig) in enumerate(self.companion_.sys_):
                    M0.append(-E[-6:-3, 3 * c:3 * c + 3])
                    P0 += sig * sig * (M0[c] @ M0[c].T)
            self.M0_ = M0
            Ps, D = [], []
            for Pj, Dj, a in zip(sub.P, sub.D, sub.solved, strict=True):
                if a is None:  # no calibration response of the separation: Pⱼ carries P₀'s systematic part
                    Pj = Pj[:3, :3] + (P0 - sub.P0[:3, :3])
                else:  # the separation's response to the calibration errors, a_c = ∂Δⱼ/∂c
                    Pj = Pj[:3, :3]
                    for c, (_, _, sig) in enumerate(self.companion_.sys_):
                        a_c = a[:3, 3 * c:3 * c + 3]
                        Dj = Dj + sig * sig * (a_c @ a_c.T)
                        m = M0[c] - a_c  # the sub-solution's sensitivity (δθⱼ = δθ₀ − Δⱼ)
                        Pj = Pj + sig * sig * (m @ m.T)
                Ps.append(Pj)
                D.append(Dj)
            pl, T, _ = solution_separation_pl(P0, Ps, b, D)
            q = np.array([separation_statistic(d[:3], Dj) for d, Dj in zip(sub.delta, D, strict=True)])
            gn = float(np.linalg.norm(sub.delta0[:3]))
        extra.update({
            "pl_ss_rad": float(pl),
            "ss_alert": bool(np.any(q > self.gate_)),
            "ss_gate": self.gate_,
            "ss_gn_rad": gn,
            **{f"ss_q_{s}": float(x) for s, x in zip(self.sensors, q, strict=True)},
            **{f"ss_bound_{s}_rad": float(t) for s, t in zip(self.sensors, T, strict=True)},
        })
        return dataclasses.replace(e0, extra=extra)
