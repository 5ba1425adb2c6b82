"""The online FDIR pipeline: detector → isolator → recovery policy → estimator, step by step.

:class:`Pipeline` sits between the measurements and an estimator and has the estimator's interface
(``reset(t_s, q_bo, omega_bi_b, P0)``, ``step(k, meas, ctrl) -> Estimate``), so the one replay loop
(:func:`testbed.replay.replay`) and a closed-loop onboard wrapper drive it like any estimator. Each step:

1. features of the step (:class:`fdir.features.FeatureExtractor`, online; the estimator-dependent blocks from
   the pipeline's own previous estimate);
2. the detector decides (bool); if it flags, the isolator names the target;
3. the recovery policy edits a copy of the measurements/controls and may ask for a re-initialisation (from the
   previous estimate, covariance ``P_reset``);
4. the estimator steps on what the policy passed. A policy with a fallback estimator
   (:meth:`fdir.recovery.RecoveryPolicy.make_fallback`, e.g. :class:`fdir.recovery.Inflate` for the
   ``torque`` channel) has it stepped on the same inputs every step; on the steps its action says
   ``fallback``, the fallback's estimate is published, and when that ends the main estimator is
   re-initialised from the last published estimate if the policy's ``resync`` is set.

The target is a channel set's class name (:mod:`fdir.labels`). The decision is recorded in
``Estimate.extra["fdir"]`` (``detected``, ``score``, ``target``, ``excluded``, ``reset``, ``fallback``) and in
:meth:`Pipeline.history` (:class:`FdirHistory`).

Replay shortcut (DESIGN.md "Budget"): :meth:`Pipeline.prepare` computes the estimator-independent features of
a recorded run in one batch call and, for a detector or isolator that uses only those, its decisions in one
``predict`` call; the steps then read them. The results equal the step-by-step ones (the features' batch and
online forms agree, tested), and :func:`run` uses it. In the closed loop (no telemetry ahead), every step is
computed online.

Reference components (the perfect and simulated oracles) read ground truth: a pipeline refuses them unless
it is built with ``reference=True``.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from fdir._base import Online
from fdir.features import FeatureExtractor, FeatureMismatchError, RunData, StepInputs, default_extractor
from fdir.labels import NOMINAL
from fdir.recovery import NoRecovery, RecoveryPolicy
from testbed.interfaces import Controls, Estimate, Measurements
from testbed.replay import initial_estimate, replay
from testbed.telemetry import Telemetry

__all__ = ["FdirHistory", "Pipeline", "run"]


@dataclass
class FdirHistory:
    """A pipeline's decisions over the steps of one run (first axis N).

    Attributes
    ----------
    k : ndarray (N,) of int
    detected : ndarray (N,) of bool
    score : ndarray (N,)
        Detector score where it was computed (batch mode or a detector that gives it online), else NaN.
    target : ndarray (N,) of object
        Isolated target (None where nothing was isolated).
    excluded : list of tuple of str
        What the recovery removed at each step.
    reset : ndarray (N,) of bool
        Re-initialisations.
    fdir_s : ndarray (N,)
        Wall time of the FDIR part of each step (features, detection, isolation, recovery; s).
    fallback : ndarray (N,) of bool
        Steps whose published estimate is the recovery's fallback estimator's.
    """

    k: np.ndarray
    detected: np.ndarray
    score: np.ndarray
    target: np.ndarray
    excluded: list[tuple[str, ...]] = field(default_factory=list)
    reset: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    fdir_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fallback: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    @property
    def n_steps(self) -> int:
        return int(self.k.shape[0])

    def excluded_mask(self, name: str) -> np.ndarray:
        """(N,) bool: steps where ``name`` was excluded."""
        return np.array([name in e for e in self.excluded], dtype=bool)

    def to_dataframe(self) -> pd.DataFrame:
        """One row per step: ``k, detected, score, target, reset, fdir_s``, ``fallback`` (when recorded) and
        ``excluded_<name>`` columns."""
        df = pd.DataFrame({"k": self.k, "detected": self.detected, "score": self.score,
                           "target": [t if t is not None else "" for t in self.target], "reset": self.reset,
                           "fdir_s": self.fdir_s})
        if len(self.fallback) == len(df):
            df["fallback"] = self.fallback
        names = sorted({n for e in self.excluded for n in e})
        for n in names:
            df[f"excluded_{n}"] = self.excluded_mask(n)
        return df


class Pipeline:
    """FDIR between measurements and an estimator (see the module docstring).

    Parameters
    ----------
    detector : Detector or None
        Fitted binary detector (None: never detects).
    isolator : Isolator or None
        Fitted isolator (None: nothing isolated; policies that need no isolation still act).
    recovery : RecoveryPolicy or None
        Default :class:`fdir.recovery.NoRecovery`.
    estimator : Estimator
        Any estimator of the registry (run as given; :func:`run` clones the whole pipeline).
    features : FeatureExtractor or None
        The features the detector and isolator were trained on; ``None``: the extractor bundled with a
        loaded model (``extractor_``), else :func:`fdir.features.default_extractor`.
    reference : bool
        Allow oracle components (perfect / simulated); they read ground truth.
    """

    def __init__(self, detector: Any = None, isolator: Any = None, recovery: RecoveryPolicy | None = None,
                 estimator: Any = None, features: FeatureExtractor | None = None, reference: bool = False) -> None:
        self.detector = detector
        self.isolator = isolator
        self.recovery = recovery
        self.estimator = estimator
        self.features = features
        self.reference = reference

    # ------------------------------------------------------------------------------------------ params
    def get_params(self, deep: bool = False) -> dict[str, Any]:
        """The configuration given to ``__init__``."""
        return {"detector": self.detector, "isolator": self.isolator, "recovery": self.recovery,
                "estimator": self.estimator, "features": self.features, "reference": self.reference}

    def set_params(self, **params: Any) -> Pipeline:
        for k, v in params.items():
            if k not in self.get_params():
                raise ValueError(f"{k}: unknown parameter of Pipeline")
            setattr(self, k, v)
        return self

    def clone(self) -> Pipeline:
        """A fresh copy (fitted models kept, no running state shared)."""
        return Pipeline(**copy.deepcopy(self.get_params()))

    def __repr__(self) -> str:
        def nm(o: Any) -> str:
            return "None" if o is None else type(o).__name__

        return (f"Pipeline(detector={nm(self.detector)}, isolator={nm(self.isolator)}, "
                f"recovery={nm(self.recovery)}, estimator={nm(self.estimator)})")

    # ------------------------------------------------------------------------------------------ checks
    def _extractor(self) -> FeatureExtractor:
        if self.features is not None:
            return self.features
        for c in (self.detector, self.isolator):
            ex = getattr(c, "extractor_", None)
            if ex is not None:
                return ex
        return default_extractor()

    def _check(self, fx: FeatureExtractor) -> None:
        if self.estimator is None:
            raise ValueError("Pipeline.estimator: an estimator is required")
        for role, c in (("detector", self.detector), ("isolator", self.isolator)):
            if c is None:
                continue
            if getattr(c, "is_oracle", False) and not self.reference:
                raise ValueError(f"Pipeline.{role}: {type(c).__name__} reads ground-truth labels; build the "
                                 f"pipeline with reference=True for a reference case")
            want = getattr(c, "feature_hash_", None)
            if want is not None and want != fx.definition_hash:
                raise FeatureMismatchError(
                    f"Pipeline.{role}: {type(c).__name__} was trained on features {want} "
                    f"({getattr(c, 'feature_summary_', '?')}), the pipeline computes {fx.definition_hash}")
        inn = fx.block("innovations")
        if inn is not None and getattr(inn, "estimator", None):
            have = type(self.estimator).__name__
            if inn.estimator != have:
                raise FeatureMismatchError(f"Pipeline.features: the innovation features were defined for estimator "
                                           f"{inn.estimator!r}, the pipeline runs {have!r}")

    # ------------------------------------------------------------------------------------------ prepare
    def prepare(self, telemetry: Telemetry) -> Pipeline:
        """Batch the estimator-independent work of a recorded run (see the module docstring).

        Call before :meth:`reset`; the next run must replay this ``telemetry`` from step 0.
        """
        fx = self._extractor()
        self._check(fx)
        X = fx.transform(RunData(telemetry), only_independent=True)
        indep = set(np.asarray(fx.names_)[fx.independent_mask()])
        prep: dict[str, Any] = {"X": X, "t_s": np.asarray(telemetry["t_s"], dtype=float).copy()}
        for role, c in (("detector", self.detector), ("isolator", self.isolator)):
            if c is None:
                continue
            uses = [str(n) for n in getattr(c, "columns_in_", [])]
            if getattr(c, "is_oracle", False) or all(n in indep for n in uses):
                ad = Online(c, fx.names_)
                if role == "detector":
                    prep["det"] = np.asarray(ad.batch(X), dtype=bool)
                    try:
                        Z = X if ad.map_ is None else X[:, ad.map_]
                        prep["score"] = np.asarray(c.score_samples(Z), dtype=float)
                    except AttributeError:
                        prep["score"] = np.full(len(X), np.nan)
                else:
                    prep["iso"] = np.asarray(ad.batch(X), dtype=object)
        prep["wheel_axes_b"] = np.asarray(telemetry.meta.get("wheel_axes_b", np.eye(3)), dtype=float)
        self.prepared_ = prep
        return self

    # ------------------------------------------------------------------------------------------ protocol
    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        """Initialise the estimator and clear every online state."""
        fx = self._extractor()
        self._check(fx)
        self.features_ = fx.copy()
        self.features_.reset()
        self.recovery_ = self.recovery if self.recovery is not None else NoRecovery()
        prep = getattr(self, "prepared_", None)
        axes = prep["wheel_axes_b"] if prep is not None else None
        self.recovery_.reset(np.asarray(P0, dtype=float), axes)
        self.det_ = Online(self.detector, fx.names_) if self.detector is not None else None
        self.iso_ = Online(self.isolator, fx.names_) if self.isolator is not None else None
        self.det_batch_ = prep.get("det") if prep is not None else None
        self.score_batch_ = prep.get("score") if prep is not None else None
        self.iso_batch_ = prep.get("iso") if prep is not None else None
        self.X_batch_ = prep["X"] if prep is not None else None
        online_det = self.det_ is not None and self.det_batch_ is None
        online_iso = self.iso_ is not None and self.iso_batch_ is None
        # the features must run every step when a component needs them online (stateful windows), but only
        # the blocks those components read
        self.need_x_ = online_det or online_iso
        used: list[str] = []
        for on, c in ((online_det, self.detector), (online_iso, self.isolator)):
            if on and not getattr(c, "is_oracle", False):
                used += [str(n) for n in c.columns_in_]
        self.active_ = self.features_.blocks_for(used)
        self.estimator.reset(t_s, q_bo, omega_bi_b, P0)
        self.fallback_ = self.recovery_.make_fallback(self.estimator)
        if self.fallback_ is not None:
            self.fallback_.reset(t_s, q_bo, omega_bi_b, P0)
        self.fb_on_ = False
        self.last_: Estimate | None = None
        self.last_t_: float | None = None
        self._k: list[int] = []
        self._det: list[bool] = []
        self._score: list[float] = []
        self._tgt: list[str | None] = []
        self._exc: list[tuple[str, ...]] = []
        self._rst: list[bool] = []
        self._cost: list[float] = []
        self._fb: list[bool] = []

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """FDIR then the estimator's step ``k`` (see the module docstring)."""
        clock = time.perf_counter
        t0 = clock()
        prev = self.last_
        x = None
        if self.need_x_:
            row = None
            if self.X_batch_ is not None:
                if not (k < len(self.X_batch_) and self.prepared_["t_s"][k] == meas.t_s):
                    raise RuntimeError("Pipeline.step: prepare() was called for another run")
                row = self.X_batch_[k]
            x = self.features_.update(StepInputs(k, meas, ctrl, prev, self.last_t_), row, self.active_)
        score = float("nan")
        if self.det_batch_ is not None:
            detected = bool(self.det_batch_[k])
            score = float(self.score_batch_[k])
        elif self.det_ is not None:
            detected = bool(self.det_(x, k))
        else:
            detected = False
        target: str | None = None
        if detected:
            if self.iso_batch_ is not None:
                t = self.iso_batch_[k]
                target = None if t == NOMINAL or t is None else str(t)
            elif self.iso_ is not None:
                target = self.iso_(x, k)
        act = self.recovery_.apply(k, meas, ctrl, detected, target, prev)
        if act.reset and prev is not None:
            P_reset = self.recovery_.reset_covariance()
            self.estimator.reset(self.last_t_, prev.q_bo, prev.omega_bi_b, P_reset)
            if self.fallback_ is not None:
                self.fallback_.reset(self.last_t_, prev.q_bo, prev.omega_bi_b, P_reset)
        fb = self.fallback_ is not None and bool(act.fallback)
        if (self.fb_on_ and not fb and prev is not None and not act.reset
                and bool(getattr(self.recovery_, "resync", False))):
            # the torque mode ended: the main estimator restarts from the fallback's (published) estimate
            self.estimator.reset(self.last_t_, prev.q_bo, prev.omega_bi_b, prev.P)
        cost = clock() - t0
        est = self.estimator.step(k, act.meas, act.ctrl)
        if self.fallback_ is not None:
            est_fb = self.fallback_.step(k, act.meas, act.ctrl)
            if fb:
                est = est_fb
        self.fb_on_ = fb
        est.extra["fdir"] = {"detected": detected, "score": score, "target": target, "excluded": act.excluded,
                             "reset": bool(act.reset), "fallback": fb}
        self._k.append(k)
        self._det.append(detected)
        self._score.append(score)
        self._tgt.append(target)
        self._exc.append(act.excluded)
        self._rst.append(bool(act.reset))
        self._cost.append(cost)
        self._fb.append(fb)
        self.last_ = est
        self.last_t_ = meas.t_s
        return est

    def history(self) -> FdirHistory:
        """The decisions recorded since the last :meth:`reset`."""
        return FdirHistory(np.asarray(self._k, dtype=np.int64), np.asarray(self._det, dtype=bool),
                           np.asarray(self._score, dtype=float), np.asarray(self._tgt, dtype=object),
                           list(self._exc), np.asarray(self._rst, dtype=bool), np.asarray(self._cost, dtype=float),
                           np.asarray(self._fb, dtype=bool))


def _fill_inertia(estimator: Any, telemetry: Telemetry) -> None:
    """Set an ``inertia_kg_m2`` of None to the telemetry's spacecraft inertia (the onboard design value)."""
    if not hasattr(estimator, "get_params"):
        return
    params = estimator.get_params()
    if "inertia_kg_m2" in params and params["inertia_kg_m2"] is None:
        try:
            sc_ = telemetry.scenario().spacecraft
            estimator.set_params(inertia_kg_m2=sc_.onboard_inertia_kg_m2 or sc_.inertia_kg_m2)
        except (KeyError, ValueError):
            return


def run(telemetry: Telemetry, pipeline: Pipeline, rng: np.random.Generator | None = None,
        q0: np.ndarray | None = None, omega0: np.ndarray | None = None, P0: np.ndarray | None = None,
        start: int = 0, stop: int | None = None, prepare: bool = True) -> tuple[Any, FdirHistory]:
    """Replay ``telemetry`` through a clone of ``pipeline``: its estimate history and FDIR decisions.

    The initial estimate is drawn as in ``estimators.run`` (:func:`testbed.replay.initial_estimate` with the
    scenario's initial error sizes, from ``rng``; default ``default_rng(scenario seed)``), so a pipeline and
    its bare estimator start from the same state for the same ``rng``.

    Parameters
    ----------
    telemetry : Telemetry
    pipeline : Pipeline
    rng : numpy.random.Generator or None
    q0, omega0, P0 : optional initial estimate (4,), (3,), (6, 6)
    start, stop : int
        Step range (``stop`` exclusive).
    prepare : bool
        Use the batch shortcut of :meth:`Pipeline.prepare` (only with ``start == 0``).

    Returns
    -------
    history : estimators.run.EstimateHistory
    fdir : FdirHistory
    """
    from estimators.run import EstimateHistory

    if rng is None:
        rng = np.random.default_rng(int(telemetry.meta.get("seed", 0)))
    init = telemetry.scenario().initial
    q_i, w_i, P_i = initial_estimate(telemetry, rng, init.estimate_attitude_error_deg,
                                     init.estimate_rate_error_deg_s, k=start)
    q0 = q_i if q0 is None else np.asarray(q0, dtype=float)
    omega0 = w_i if omega0 is None else np.asarray(omega0, dtype=float)
    P0 = P_i if P0 is None else np.asarray(P0, dtype=float)
    pipe = pipeline.clone()
    _fill_inertia(pipe.estimator, telemetry)
    if prepare and start == 0:
        pipe.prepare(telemetry)
    pipe.reset(float(telemetry["t_s"][start]), q0, omega0, P0)
    outputs, cpu = replay(telemetry, pipe.step, start=start, stop=stop)
    stop = telemetry.n_steps if stop is None else stop
    params = pipe.estimator.get_params() if hasattr(pipe.estimator, "get_params") else {}
    hist = EstimateHistory.from_estimates(np.arange(start, stop), telemetry["t_s"][start:stop], outputs, cpu,
                                          params, type(pipe.estimator).__name__)
    return hist, pipe.history()

