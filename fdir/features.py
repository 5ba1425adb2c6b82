"""Feature extraction for detection and isolation: per-step vectors online, arrays over a run in batch.

Each feature *block* is a small class with ``update(inputs) -> ndarray (d,)`` (one step, online, stateful;
``reset()`` first) and ``transform(run) -> ndarray (N, d)`` (a whole run, for training and for scoring
estimator-independent features in one batch call). Both forms share their arithmetic, so the batch rows equal
the online vectors (to round-off). A :class:`FeatureExtractor` concatenates blocks; its
:meth:`~FeatureExtractor.definition` (block classes, parameters, column names and a digest of every fitted
array) and :attr:`~FeatureExtractor.definition_hash` identify the feature space a model was trained in.

Blocks
------
``RawVectors`` (thesis §6: the measured sun, magnetometer and nadir vectors, 9 features)
    Per direction sensor the measured unit vector in body (3) and a validity flag (1). **Invalid sensors are
    encoded as a zero vector with flag 0** (a valid unit vector is never zero, so trees and distance-based
    models see the difference, and no NaN reaches models that reject it). A measurement flagged valid but
    non-finite counts as invalid. Plus the modelled ``eclipse`` flag (the phase, thesis §6.1). The pseudo-
    sensor ``"sun"`` is the fine sun sensor where valid, else the coarse one (the thesis had one sun sensor).
``DMDResidual`` (thesis Eq 6.4–6.8, after the linear predictor of its reference)
    State ``x`` = the stacked raw vectors of its sensors (zeros where invalid), input ``u`` = the six control
    inputs ``[N_w (3, N·m), m (3, A·m²)]`` (commanded wheel torque and magnetorquer dipole, body frame,
    divided by their training standard deviations). ``x_k = A x_{k−1} + B u_k`` is fitted by least squares on
    nominal runs, one ``(A, B)`` per phase (eclipse / sunlit, thesis §6.1); the predictor
    ``x̂_k = A x̂_{k−1} + B u_k + K (x_{k−1} − x̂_{k−1})`` with ``K = 0.001`` (Eq 6.7) runs online, and the
    features are the residual ``e_k = x_k − x̂_k`` and the moving-average innovation covariance
    ``V_k = (1/N) Σ_{i=k−N+1}^{k} e_i e_iᵀ`` over ``N = 20`` steps (Eq 6.8; its upper triangle, since V is
    symmetric). ``u_k`` is the command of step ``k − 1``, applied over ``[k − 1, k]``.
``Innovations`` (the estimator's per-sensor innovations and NIS)
    ``source="prior"`` (default): the *a-priori* residual of every valid measurement against the previous
    step's estimate propagated over one step (``A⁻ = exp(−[θ×]) A(q̂_{k−1})``, ``θ = ω̂_bo dt`` with the
    rate extrapolated by the finite-difference angular acceleration of the last two estimates), before any
    fusion, so the detector can act on the step it sees and still sees a sensor the recovery excludes:
    innovation ``r = v_meas − A⁻ v_o`` (body), ``S₂ = H₂ P⁻_θθ H₂ᵀ + σ² I₂`` on the tangent plane of the
    prediction (``H = [b×]``, ``P⁻_θθ = P_θθ + dt (P_θω + P_ωθ) + dt² P_ωω``), ``NIS = r₂ᵀ S₂⁻¹ r₂``
    (2 dof) with ``r₂`` the full-sphere residual (``estimators._kernels.sphere_residual``: the tangent
    coordinates rescaled to the angle θ, so a reversed vector has NIS ≈ π²/σ², not 0).
    ``source="estimator"``: the innovations and NIS the estimator itself published at the previous step
    (``Estimate.innovations/nis``; one step late, and absent for an excluded sensor). Windowed sums of
    NIS and dof over each window in ``windows``, per sensor and in total; the predicted body direction, σ and
    ``P⁻_θθ`` (what the solution-separation isolator needs).
``LOFScore`` (thesis §6.1.1: the local outlier factor appended as a feature)
    The LOF (Breunig et al. 2000; ``novelty=True``) of the upstream features of the named blocks, fitted on
    nominal runs, one neighbourhood per phase; feature ``lof = −score_samples`` (≈ 1 for inliers).

Estimator-independent blocks (raw, DMD, LOF of those) depend only on the measurements and commands, so a
pipeline replaying telemetry computes them once per run (:meth:`FeatureExtractor.transform`) and scores them
in one batch call; ``Innovations`` depends on the pipeline's own estimates and runs online.
"""

from __future__ import annotations

import abc
import copy
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from sklearn.base import BaseEstimator

from testbed.interfaces import DIRECTION_SENSORS, Controls, Estimate, Measurements
from testbed.telemetry import Telemetry

__all__ = [
    "FEATURE_BLOCKS",
    "DMDResidual",
    "FeatureBlock",
    "FeatureExtractor",
    "FeatureMismatchError",
    "Innovations",
    "LOFScore",
    "RawVectors",
    "RunData",
    "StepInputs",
    "default_extractor",
    "prior_residuals",
    "thesis_extractor",
]

# Floor of the input scale used to standardise the DMD inputs (a control channel that never moved in the
# training runs is divided by 1, not by 0).
_U_SCALE_FLOOR = 1e-12
# Fewest nominal steps a per-phase model (DMD, LOF) is fitted on; a phase with fewer uses the joint model.
MIN_PHASE_STEPS = 200


class FeatureMismatchError(ValueError):
    """A model was trained on other features than the ones offered (the message says which differ)."""


@dataclass(slots=True)
class StepInputs:
    """What a feature block sees at step ``k`` (online).

    Attributes
    ----------
    k : int
    meas : Measurements
        The measurements as received (before any recovery policy edits a copy).
    ctrl : Controls
        The previous step's commanded controls (applied over ``[k − 1, k]``).
    prev : Estimate or None
        The pipeline's estimate of step ``k − 1`` (None at the first step).
    prev_t_s : float or None
        Time of ``prev`` (s).
    """

    k: int
    meas: Measurements
    ctrl: Controls
    prev: Estimate | None = None
    prev_t_s: float | None = None


@dataclass
class RunData:
    """One run for batch feature extraction: its telemetry and, for estimator-dependent blocks, the history of
    the estimator replayed over it (``estimators.run``; no FDIR)."""

    telemetry: Telemetry
    history: Any = None


def _sensor_arrays(tel: Telemetry, sensor: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) vectors with zeros where invalid and (N,) validity, for a sensor or the pseudo-sensor "sun"."""
    if sensor == "sun":
        vf, ff = _sensor_arrays(tel, "sun_fine")
        vc, fc = _sensor_arrays(tel, "sun_coarse")
        return np.where(ff[:, None], vf, vc), ff | fc
    v = np.asarray(tel[f"meas_{sensor}"], dtype=float)
    ok = np.asarray(tel[f"valid_{sensor}"], dtype=bool) & np.all(np.isfinite(v), axis=1)
    return np.where(ok[:, None], v, 0.0), ok


def _finite3(v: np.ndarray) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


def _sensor_step(meas: Measurements, sensor: str) -> tuple[np.ndarray | None, bool]:
    if sensor == "sun":
        v, ok = _sensor_step(meas, "sun_fine")
        return (v, ok) if ok else _sensor_step(meas, "sun_coarse")
    if meas.valid.get(sensor, False):
        v = meas.vectors_b[sensor]
        if _finite3(v):
            return v, True
    return None, False


def _controls_arrays(tel: Telemetry) -> np.ndarray:
    """(N, 6) ``[N_w_b, m_b]`` seen at each step (the command of the previous step; zeros at step 0)."""
    axes = np.asarray(tel.meta["wheel_axes_b"], dtype=float)
    u = np.zeros((tel.n_steps, 6))
    u[1:, :3] = tel["wheel_torque_cmd"][:-1] @ axes
    u[1:, 3:] = tel["dipole_cmd_b"][:-1]
    return u


def _digest(obj: Any) -> str:
    """A stable short digest of nested arrays / numbers / strings (fitted state of a block)."""
    h = hashlib.sha256()

    def feed(o: Any) -> None:
        if isinstance(o, np.ndarray):
            h.update(str(o.dtype).encode() + str(o.shape).encode())
            h.update(np.ascontiguousarray(o).tobytes())
        elif isinstance(o, dict):
            for key in sorted(o):
                h.update(str(key).encode())
                feed(o[key])
        elif isinstance(o, list | tuple):
            for x in o:
                feed(x)
        else:
            h.update(repr(o).encode())

    feed(obj)
    return h.hexdigest()[:16]


class FeatureBlock(BaseEstimator, abc.ABC):
    """Base of a feature block (sklearn-style parameters; fitted state ends in ``_``).

    Subclasses set ``name``, ``estimator_dependent``, ``needs_fit`` and implement ``columns``, ``reset``,
    ``update`` and ``transform`` (and ``fit`` / ``fitted_state`` when ``needs_fit``).
    """

    name: ClassVar[str] = "block"
    estimator_dependent: ClassVar[bool] = False
    needs_fit: ClassVar[bool] = False

    @abc.abstractmethod
    def columns(self) -> list[str]:
        """Implemented by every concrete subclass."""

    def fit(self, runs: Sequence[RunData], upstream: Sequence[np.ndarray]) -> FeatureBlock:
        """Fit on nominal runs (``upstream``: the preceding blocks' batch features of each run)."""
        return self

    def fitted_state(self) -> dict[str, Any]:
        """Fitted arrays (hashed into the extractor's definition)."""
        return {}

    def reset(self) -> None:
        """Clear the online state before a run."""

    @abc.abstractmethod
    def update(self, inputs: StepInputs, upstream: np.ndarray) -> np.ndarray:
        """Implemented by every concrete subclass."""

    @abc.abstractmethod
    def transform(self, run: RunData, upstream: np.ndarray) -> np.ndarray:
        """Implemented by every concrete subclass."""

    def is_dependent(self, blocks: Sequence[FeatureBlock]) -> bool:
        """Whether this block's output depends on the estimator (``blocks``: the preceding blocks)."""
        return self.estimator_dependent


# ============================================================================================== raw vectors
class RawVectors(FeatureBlock):
    """Measured unit vectors in body (zeros where invalid), validity flags and the eclipse flag.

    Parameters
    ----------
    sensors : tuple of str
        Direction sensors (``DIRECTION_SENSORS`` names, or ``"sun"``: fine where valid, else coarse).
    """

    name: ClassVar[str] = "raw"

    def __init__(self, sensors: tuple[str, ...] = DIRECTION_SENSORS) -> None:
        self.sensors = sensors

    def _check(self) -> None:
        for s in self.sensors:
            if s not in DIRECTION_SENSORS and s != "sun":
                raise ValueError(f"RawVectors.sensors: unknown sensor {s!r} (known: {DIRECTION_SENSORS} or 'sun')")

    def columns(self) -> list[str]:
        self._check()
        cols = []
        for s in self.sensors:
            cols += [f"meas_{s}_{j}" for j in range(3)] + [f"valid_{s}"]
        return [*cols, "eclipse"]

    def update(self, inputs: StepInputs, upstream: np.ndarray) -> np.ndarray:
        out = np.zeros(4 * len(self.sensors) + 1)
        for i, s in enumerate(self.sensors):
            v, ok = _sensor_step(inputs.meas, s)
            if ok:
                out[4 * i: 4 * i + 3] = v
                out[4 * i + 3] = 1.0
        out[-1] = 1.0 if inputs.meas.eclipse else 0.0
        return out

    def transform(self, run: RunData, upstream: np.ndarray) -> np.ndarray:
        self._check()
        tel = run.telemetry
        parts = []
        for s in self.sensors:
            v, ok = _sensor_arrays(tel, s)
            parts += [v, ok[:, None].astype(float)]
        parts.append(np.asarray(tel["eclipse_ref"], dtype=float)[:, None])
        return np.concatenate(parts, axis=1)


# ============================================================================================== DMD residual
class DMDResidual(FeatureBlock):
    """Residual and moving-average innovation covariance of the thesis's linear predictor (Eq 6.4–6.8).

    Parameters
    ----------
    sensors : tuple of str
        Sensors stacked into the state (default the thesis's sun, magnetometer, nadir: 9 states).
    gain : float
        Predictor correction gain ``K`` of Eq 6.7 (thesis: 0.001).
    window : int
        Moving-average length ``N`` of Eq 6.8 (thesis: 20 steps).
    split_phase : bool
        One ``(A, B)`` per phase (eclipse / sunlit).
    include_residual : bool
        Also output the residual ``e_k`` itself (besides ``V_k``).
    """

    name: ClassVar[str] = "dmd"
    needs_fit: ClassVar[bool] = True

    def __init__(self, sensors: tuple[str, ...] = ("sun", "mag", "nadir"), gain: float = 0.001,
                 window: int = 20, split_phase: bool = True, include_residual: bool = True) -> None:
        self.sensors = sensors
        self.gain = gain
        self.window = window
        self.split_phase = split_phase
        self.include_residual = include_residual

    def _n(self) -> int:
        return 3 * len(self.sensors)

    def columns(self) -> list[str]:
        n = self._n()
        cols = [f"dmd_e_{i}" for i in range(n)] if self.include_residual else []
        cols += [f"dmd_V_{i}_{j}" for i in range(n) for j in range(i, n)]
        return cols

    def _state_arrays(self, tel: Telemetry) -> np.ndarray:
        return np.concatenate([_sensor_arrays(tel, s)[0] for s in self.sensors], axis=1)

    def fit(self, runs: Sequence[RunData], upstream: Sequence[np.ndarray]) -> DMDResidual:
        if not (isinstance(self.window, int) and self.window >= 1):
            raise ValueError(f"DMDResidual.window: must be an integer >= 1, got {self.window!r}")
        if not (math.isfinite(self.gain) and 0.0 <= self.gain <= 1.0):
            raise ValueError(f"DMDResidual.gain: must be in [0, 1], got {self.gain!r}")
        if not runs:
            raise ValueError("DMDResidual.fit: needs at least one nominal run")
        Xs, Us, Ps = [], [], []
        for run in runs:
            X = self._state_arrays(run.telemetry)
            U = _controls_arrays(run.telemetry)
            ph = np.asarray(run.telemetry["eclipse_ref"], dtype=bool)
            Xs.append(X)
            Us.append(U)
            Ps.append(ph)
        u_all = np.concatenate(Us)
        self.u_scale_ = np.maximum(u_all.std(axis=0), _U_SCALE_FLOOR)
        n = self._n()

        def solve(p: bool | None) -> tuple[np.ndarray, np.ndarray] | None:
            rows_in, rows_out = [], []
            for X, U, ph in zip(Xs, Us, Ps, strict=True):
                sel = np.ones(len(X) - 1, dtype=bool) if p is None else (ph[1:] == p)
                rows_in.append(np.concatenate([X[:-1], U[1:] / self.u_scale_], axis=1)[sel])
                rows_out.append(X[1:][sel])
            Z = np.concatenate(rows_in)
            Y = np.concatenate(rows_out)
            if len(Z) < MIN_PHASE_STEPS:
                return None
            M, *_ = np.linalg.lstsq(Z, Y, rcond=None)  # Eq 6.5 with the inputs of Eq 6.6: Y = Z M
            return np.ascontiguousarray(M[:n].T), np.ascontiguousarray(M[n:].T)

        joint = solve(None)
        if joint is None:
            raise ValueError(f"DMDResidual.fit: fewer than {MIN_PHASE_STEPS} nominal training steps")
        self.A_: dict[int, np.ndarray] = {}
        self.B_: dict[int, np.ndarray] = {}
        # a phase the nominal runs never (or hardly) saw uses the joint model (recorded in shared_phases_)
        self.shared_phases_: list[int] = []
        for key in ((0, 1) if self.split_phase else (0,)):
            ab = solve(bool(key)) if self.split_phase else joint
            if ab is None:
                ab = joint
                self.shared_phases_.append(key)
            self.A_[key], self.B_[key] = ab
        return self

    def fitted_state(self) -> dict[str, Any]:
        return {"u_scale": self.u_scale_, "A": self.A_, "B": self.B_}

    def _key(self, eclipse: bool) -> int:
        return int(eclipse) if self.split_phase else 0

    def reset(self) -> None:
        self.xhat_: np.ndarray | None = None
        self.xprev_: np.ndarray | None = None
        self.buf_ = np.zeros((self.window, self._n()))
        self.count_ = 0
        n = self._n()
        self.iu_ = np.triu_indices(n)

    def _step(self, x: np.ndarray, u: np.ndarray, eclipse: bool) -> np.ndarray:
        if self.xhat_ is None:
            xhat = x.copy()  # the predictor starts on the first measurement
        else:
            key = self._key(eclipse)
            xhat = self.A_[key] @ self.xhat_ + self.B_[key] @ (u / self.u_scale_) \
                + self.gain * (self.xprev_ - self.xhat_)
        e = x - xhat
        self.buf_[self.count_ % self.window] = e
        self.count_ += 1
        m = min(self.count_, self.window)
        V = (self.buf_.T @ self.buf_) / m  # unfilled rows are zero
        self.xhat_ = xhat
        self.xprev_ = x
        Vf = V[self.iu_]
        return np.concatenate([e, Vf]) if self.include_residual else Vf

    def update(self, inputs: StepInputs, upstream: np.ndarray) -> np.ndarray:
        x = np.zeros(self._n())
        for i, s in enumerate(self.sensors):
            v, ok = _sensor_step(inputs.meas, s)
            if ok:
                x[3 * i: 3 * i + 3] = v
        c = inputs.ctrl
        u = np.concatenate([np.asarray(c.wheel_torque_b, float), np.asarray(c.dipole_b, float)])
        return self._step(x, u, bool(inputs.meas.eclipse))

    def transform(self, run: RunData, upstream: np.ndarray) -> np.ndarray:
        tel = run.telemetry
        X = self._state_arrays(tel)
        U = _controls_arrays(tel)
        ecl = np.asarray(tel["eclipse_ref"], dtype=bool)
        saved = (copy.deepcopy(self.__dict__))
        self.reset()
        out = np.empty((len(X), len(self.columns())))
        for k in range(len(X)):
            out[k] = self._step(X[k], U[k], bool(ecl[k]))
        self.__dict__.update(saved)  # batch use leaves the online state as it was
        return out


# ============================================================================================== innovations
def prior_residuals(A_prev: np.ndarray, omega_bi_b: np.ndarray, alpha: np.ndarray, omega_o: np.ndarray,
                    dt: np.ndarray, P: np.ndarray, v_meas: np.ndarray, v_ref: np.ndarray, sigma: np.ndarray,
                    used: np.ndarray, python: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A-priori residuals of direction measurements against the previous estimate propagated one step.

    ``A⁻ = exp(−[θ×]) A_prev`` with ``θ = (ω_bi + ½ α dt + ω_o A_prev[:, 1]) dt`` (the body rate relative to
    ORC, mean over the step), ``P⁻_θθ = P_θθ + dt (P_θω + P_ωθ) + dt² P_ωω``; per sensor ``b = A⁻ v_ref``,
    ``r = v_meas − b``, tangent basis ``(t₁, t₂, b)``, ``H₂ = Tᵀ[b×] = [−t₂; t₁]``,
    ``S₂ = H₂ P⁻_θθ H₂ᵀ + σ² I₂``, ``NIS = r₂ᵀ S₂⁻¹ r₂`` (2 dof) with the full-sphere residual
    ``r₂ = θ Tᵀr/‖Tᵀr‖`` (``estimators._kernels.sphere_residual``, θ the angle between ``b`` and ``v_meas``).

    Parameters
    ----------
    A_prev : (N, 3, 3)
        Previous estimate's attitude matrix ``A(q̂_bo)`` (ORC → body).
    omega_bi_b, alpha : (N, 3)
        Previous estimate's body rate (rad/s) and angular acceleration (rad/s²).
    omega_o : (N,)
        Orbit rate (rad/s); ORC rotates at ``[0, −ω_o, 0]`` relative to inertial.
    dt : (N,)
        Time since the previous estimate (s).
    P : (N, 6, 6)
        Previous covariance of ``[δθ, δω]``.
    v_meas, v_ref : (N, S, 3)
        Measured unit vectors (body) and onboard references (ORC) of S sensors.
    sigma : (N, S)
        Noise σ per sensor.
    used : (N, S) bool
        Which sensors have a valid measurement.
    python : bool
        Run the kernel's Python source instead of the compiled form.

    Returns
    -------
    innov : (N, S, 3)
        ``v_meas − A⁻ v_ref`` (zeros where not used).
    pred : (N, S, 3)
        Predicted unit directions ``A⁻ v_ref`` in body.
    nis : (N, S)
        NIS (zeros where not used).
    Ptt : (N, 3, 3)
        Propagated attitude covariance ``P⁻_θθ`` (rad²).
    """
    from fdir._kernels import prior_residuals_kernel

    N, S = v_meas.shape[:2]
    innov = np.empty((N, S, 3))
    pred = np.empty((N, S, 3))
    nis = np.empty((N, S))
    Ptt = np.empty((N, 3, 3))
    f = prior_residuals_kernel.py_func if python else prior_residuals_kernel
    f(np.ascontiguousarray(A_prev, dtype=float), np.ascontiguousarray(omega_bi_b, dtype=float),
      np.ascontiguousarray(alpha, dtype=float), np.ascontiguousarray(omega_o, dtype=float),
      np.ascontiguousarray(dt, dtype=float), np.ascontiguousarray(P, dtype=float),
      np.ascontiguousarray(v_meas, dtype=float), np.ascontiguousarray(v_ref, dtype=float),
      np.ascontiguousarray(sigma, dtype=float), np.ascontiguousarray(used, dtype=np.bool_),
      innov, pred, nis, Ptt)
    return innov, pred, nis, Ptt


class Innovations(FeatureBlock):
    """Per-sensor innovations and NIS (instantaneous and windowed sums), estimator-dependent.

    Parameters
    ----------
    windows : tuple of int
        Lengths (steps) of the windowed NIS sums.
    source : {"prior", "estimator"}
        A-priori residuals computed here (default) or the estimator's own published ones (one step late);
        see the module docstring.
    estimator : str or None
        Name of the estimator the features are meant for (recorded in the definition; a pipeline running
        another estimator class is refused). ``None``: any.
    """

    name: ClassVar[str] = "innovations"
    estimator_dependent: ClassVar[bool] = True

    def __init__(self, windows: tuple[int, ...] = (20,), source: str = "prior",
                 estimator: str | None = None) -> None:
        self.windows = windows
        self.source = source
        self.estimator = estimator

    def _check(self) -> None:
        if self.source not in ("prior", "estimator"):
            raise ValueError(f"Innovations.source: must be 'prior' or 'estimator', got {self.source!r}")
        for w in self.windows:
            if not (isinstance(w, int) and w >= 1):
                raise ValueError(f"Innovations.windows: each must be an integer >= 1, got {w!r}")

    def columns(self) -> list[str]:
        self._check()
        cols: list[str] = []
        for s in DIRECTION_SENSORS:
            cols += [f"innov_{s}_{j}" for j in range(3)] + [f"nis_{s}", f"used_{s}"]
            cols += [f"pred_{s}_{j}" for j in range(3)] + [f"sigma_{s}"]
            for w in self.windows:
                cols += [f"nis_w{w}_{s}", f"dof_w{w}_{s}"]
        cols += ["nis_total", "dof_total"]
        for w in self.windows:
            cols += [f"nis_w{w}_total", f"dof_w{w}_total"]
        cols += [f"Ptt_{i}{j}" for i in range(3) for j in range(i, 3)]
        return cols

    def _layout(self) -> dict[str, np.ndarray]:
        """Column indices of each per-sensor quantity in the output (computed once)."""
        cols = self.columns()
        ix = {c: i for i, c in enumerate(cols)}
        S = DIRECTION_SENSORS
        lay = {
            "innov": np.array([[ix[f"innov_{s}_{j}"] for j in range(3)] for s in S]),
            "pred": np.array([[ix[f"pred_{s}_{j}"] for j in range(3)] for s in S]),
            "nis": np.array([ix[f"nis_{s}"] for s in S]),
            "used": np.array([ix[f"used_{s}"] for s in S]),
            "sigma": np.array([ix[f"sigma_{s}"] for s in S]),
            "tot": np.array([ix["nis_total"], ix["dof_total"]]),
            "Ptt": np.array([ix[f"Ptt_{i}{j}"] for i in range(3) for j in range(i, 3)]),
        }
        for w in self.windows:
            lay[f"nis_w{w}"] = np.array([ix[f"nis_w{w}_{s}"] for s in S])
            lay[f"dof_w{w}"] = np.array([ix[f"dof_w{w}_{s}"] for s in S])
            lay[f"tot_w{w}"] = np.array([ix[f"nis_w{w}_total"], ix[f"dof_w{w}_total"]])
        return lay

    def _assemble(self, out: np.ndarray, innov: np.ndarray, pred: np.ndarray, nis: np.ndarray, used: np.ndarray,
                  sigma: np.ndarray, Ptt: np.ndarray, win: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Write the columns into ``out`` (n, d) from per-sensor arrays with a leading axis n."""
        lay = self.layout_
        n = out.shape[0]
        out[:, lay["innov"].ravel()] = innov.reshape(n, -1)
        out[:, lay["pred"].ravel()] = pred.reshape(n, -1)
        out[:, lay["nis"]] = nis
        out[:, lay["used"]] = used
        out[:, lay["sigma"]] = sigma
        out[:, lay["tot"][0]] = nis.sum(axis=1)
        out[:, lay["tot"][1]] = 2.0 * used.sum(axis=1)
        for w in self.windows:
            nsum, dsum = win[w]
            out[:, lay[f"nis_w{w}"]] = nsum
            out[:, lay[f"dof_w{w}"]] = dsum
            out[:, lay[f"tot_w{w}"][0]] = nsum.sum(axis=1)
            out[:, lay[f"tot_w{w}"][1]] = dsum.sum(axis=1)
        out[:, lay["Ptt"]] = Ptt[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]

    def reset(self) -> None:
        self._check()
        self.layout_ = self._layout()
        self.n_cols_ = len(self.columns())
        S = len(DIRECTION_SENSORS)
        self.omega_prev_: np.ndarray | None = None  # estimate rate of step k−2
        self.t_prev_: float | None = None
        self.nis_buf_ = {w: np.zeros((w, S)) for w in self.windows}
        self.dof_buf_ = {w: np.zeros((w, S)) for w in self.windows}
        self.count_ = 0
        # per-step work arrays (N = 1)
        self.vm_ = np.zeros((1, S, 3))
        self.vr_ = np.zeros((1, S, 3))
        self.sig_ = np.zeros((1, S))
        self.used_ = np.zeros((1, S), dtype=bool)

    def update(self, inputs: StepInputs, upstream: np.ndarray) -> np.ndarray:
        meas = inputs.meas
        vm, vr, sig, used = self.vm_, self.vr_, self.sig_, self.used_
        for i, s in enumerate(DIRECTION_SENSORS):
            sig[0, i] = meas.sigma.get(s, 0.0)
            vr[0, i] = meas.refs_o[s]
            v = meas.vectors_b[s]
            ok = meas.valid.get(s, False) and _finite3(v)
            used[0, i] = ok
            vm[0, i] = v if ok else 0.0
        prev = inputs.prev
        S = len(DIRECTION_SENSORS)
        if prev is None:
            innov = np.zeros((1, S, 3))
            pred = np.zeros((1, S, 3))
            nis = np.zeros((1, S))
            u = np.zeros((1, S), dtype=bool)
            Ptt = np.zeros((1, 3, 3))
        elif self.source == "prior":
            from testbed.kernels import dcm_from_quat

            dt = float(meas.t_s - inputs.prev_t_s) if inputs.prev_t_s is not None else 0.0
            w = np.asarray(prev.omega_bi_b, dtype=float)
            if self.omega_prev_ is not None and inputs.prev_t_s is not None and self.t_prev_ is not None \
                    and inputs.prev_t_s > self.t_prev_:
                alpha = (w - self.omega_prev_) / (inputs.prev_t_s - self.t_prev_)
            else:
                alpha = np.zeros(3)
            innov, pred, nis, Ptt = prior_residuals(
                dcm_from_quat(np.asarray(prev.q_bo, dtype=float))[None], w[None], alpha[None],
                np.array([meas.omega_o_rad_s]), np.array([dt]), np.asarray(prev.P, dtype=float)[None],
                vm, vr, sig, used)
            u = used
            self.omega_prev_ = w.copy()
            self.t_prev_ = inputs.prev_t_s
        else:
            innov = np.zeros((1, S, 3))
            pred = np.zeros((1, S, 3))
            nis = np.zeros((1, S))
            u = np.zeros((1, S), dtype=bool)
            for i, s in enumerate(DIRECTION_SENSORS):
                if s in prev.nis and math.isfinite(prev.nis[s]):
                    u[0, i] = True
                    nis[0, i] = prev.nis[s]
                    innov[0, i] = prev.innovations[s]
                    pred[0, i] = vm[0, i] - innov[0, i]
            Ptt = np.asarray(prev.P, dtype=float)[None, :3, :3]
        slot = self.count_
        self.count_ += 1
        win = {}
        for wl in self.windows:
            nb = self.nis_buf_[wl]
            db = self.dof_buf_[wl]
            nb[slot % wl] = nis[0]
            db[slot % wl] = 2.0 * u[0]
            win[wl] = (nb.sum(axis=0)[None], db.sum(axis=0)[None])
        out = np.empty((1, self.n_cols_))
        self._assemble(out, innov, pred, nis, u, sig, Ptt, win)
        return out[0]

    def transform(self, run: RunData, upstream: np.ndarray) -> np.ndarray:
        self._check()
        self.layout_ = self._layout()
        tel = run.telemetry
        h = run.history
        if h is None:
            raise ValueError("Innovations.transform: needs the estimator history of the run (RunData.history)")
        from testbed.telemetry import REF_OF

        N = tel.n_steps
        S = len(DIRECTION_SENSORS)
        vm = np.zeros((N, S, 3))
        vr = np.zeros((N, S, 3))
        used = np.zeros((N, S), dtype=bool)
        sig = np.tile(np.array([float(tel.meta["sigma"].get(s, 0.0)) for s in DIRECTION_SENSORS]), (N, 1))
        for i, s in enumerate(DIRECTION_SENSORS):
            v = np.asarray(tel[f"meas_{s}"], dtype=float)
            ok = np.asarray(tel[f"valid_{s}"], dtype=bool) & np.all(np.isfinite(v), axis=1)
            vm[:, i] = np.where(ok[:, None], v, 0.0)
            vr[:, i] = tel[REF_OF[s]]
            used[:, i] = ok
        used[0] = False  # no previous estimate at the first step
        if self.source == "prior":
            from testbed.attitude import quat_to_dcm

            t = np.asarray(h.t_s, dtype=float)
            w = np.asarray(h.omega_bi_b, dtype=float)
            alpha = np.zeros((N, 3))
            if N > 2:
                alpha[2:] = (w[1:-1] - w[:-2]) / (t[1:-1] - t[:-2])[:, None]
            A = quat_to_dcm(h.q_bo)
            dt = np.zeros(N)
            dt[1:] = np.asarray(tel["t_s"][1:], dtype=float) - t[:-1]
            A_prev = np.concatenate([np.eye(3)[None], A[:-1]])
            w_prev = np.concatenate([np.zeros((1, 3)), w[:-1]])
            P_prev = np.concatenate([np.zeros((1, 6, 6)), np.asarray(h.P[:-1], dtype=float)])
            innov, pred, nis, Ptt = prior_residuals(A_prev, w_prev, alpha, np.asarray(tel["omega_o_ref"], float),
                                                    dt, P_prev, vm, vr, sig, used)
            Ptt[0] = 0.0
            pred[0] = 0.0
        else:
            innov = np.zeros((N, S, 3))
            pred = np.zeros((N, S, 3))
            nis = np.zeros((N, S))
            Ptt = np.zeros((N, 3, 3))
            used[:] = False
            for i, s in enumerate(DIRECTION_SENSORS):
                if s not in h.nis:
                    continue
                ns = np.asarray(h.nis[s], dtype=float)
                ok = np.isfinite(ns)
                used[1:, i] = ok[:-1]
                nis[1:, i] = np.where(ok[:-1], ns[:-1], 0.0)
                inn = np.where(ok[:, None], np.asarray(h.innovations[s], dtype=float), 0.0)
                innov[1:, i] = inn[:-1]
                pred[1:, i] = np.where(used[1:, i, None], vm[1:, i] - inn[:-1], 0.0)
            Ptt[1:] = np.asarray(h.P[:-1], dtype=float)[:, :3, :3]
        win = {}
        dof = 2.0 * used
        for wl in self.windows:
            # exact window sums in the online order of addition is not needed: sums of <= wl terms
            nsum = np.zeros((N, S))
            dsum = np.zeros((N, S))
            for j in range(min(wl, N)):
                nsum[j:] += nis[: N - j]
                dsum[j:] += dof[: N - j]
            win[wl] = (nsum, dsum)
        out = np.empty((N, len(self.columns())))
        self._assemble(out, innov, pred, nis, used, sig, Ptt, win)
        return out


# ============================================================================================== LOF score
class LOFScore(FeatureBlock):
    """Local outlier factor of the upstream features (thesis §6.1.1), one neighbourhood per phase.

    Parameters
    ----------
    blocks : tuple of str
        Names of the preceding blocks whose outputs the LOF sees (default the raw vectors).
    n_neighbors : int
        ``MinPts`` (Breunig et al. 2000).
    split_phase : bool
        One LOF per phase (eclipse / sunlit, thesis §6.1); needs a block giving ``eclipse``.
    max_train : int
        At most this many nominal training rows per phase (seeded subsample).
    random_state : int
        Seed of the subsample.
    """

    name: ClassVar[str] = "lof"
    needs_fit: ClassVar[bool] = True

    def __init__(self, blocks: tuple[str, ...] = ("raw",), n_neighbors: int = 20, split_phase: bool = True,
                 max_train: int = 5000, random_state: int = 0) -> None:
        self.blocks = blocks
        self.n_neighbors = n_neighbors
        self.split_phase = split_phase
        self.max_train = max_train
        self.random_state = random_state

    def columns(self) -> list[str]:
        return ["lof"]

    def is_dependent(self, blocks: Sequence[FeatureBlock]) -> bool:
        return any(b.is_dependent(blocks[:i]) for i, b in enumerate(blocks) if b.name in self.blocks)

    def bind(self, upstream_columns: list[str], upstream_blocks: list[tuple[str, list[str]]]) -> None:
        """Resolve which upstream columns the LOF reads (called by the extractor)."""
        idx = []
        start = 0
        for name, cols in upstream_blocks:
            if name in self.blocks:
                idx += list(range(start, start + len(cols)))
            start += len(cols)
        if not idx:
            raise ValueError(f"LOFScore.blocks: none of {self.blocks} precedes the LOF block")
        self.idx_ = np.asarray(idx)
        self.phase_idx_ = upstream_columns.index("eclipse") if "eclipse" in upstream_columns else None
        if self.split_phase and self.phase_idx_ is None:
            raise ValueError("LOFScore.split_phase: needs an upstream 'eclipse' column (RawVectors)")

    def fit(self, runs: Sequence[RunData], upstream: Sequence[np.ndarray]) -> LOFScore:
        from sklearn.neighbors import LocalOutlierFactor
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        Z = np.concatenate(list(upstream))
        rng = np.random.default_rng(self.random_state)
        phases = (0, 1) if self.split_phase else (0,)
        self.models_ = {}
        self.shared_phases_: list[int] = []
        for p in phases:
            rows = Z if not self.split_phase else Z[Z[:, self.phase_idx_] == p]
            if len(rows) < max(MIN_PHASE_STEPS, self.n_neighbors + 1):
                rows = Z  # a phase the nominal runs hardly saw shares the joint neighbourhood
                self.shared_phases_.append(p)
            if len(rows) <= self.n_neighbors:
                raise ValueError(f"LOFScore.fit: only {len(rows)} nominal rows")
            if len(rows) > self.max_train:
                rows = rows[np.sort(rng.choice(len(rows), self.max_train, replace=False))]
            # kd-tree: exact Euclidean distances, so the compiled per-step form agrees to round-off
            model = make_pipeline(StandardScaler(), LocalOutlierFactor(n_neighbors=self.n_neighbors, novelty=True,
                                                                       algorithm="kd_tree"))
            model.fit(rows[:, self.idx_])
            self.models_[p] = model
        self._compile()
        return self

    def _compile(self) -> None:
        from fdir._neighbours import CompiledLOF

        self.compiled_ = {p: CompiledLOF.from_sklearn(m) for p, m in self.models_.items()}

    def fitted_state(self) -> dict[str, Any]:
        out = {}
        for p, m in self.models_.items():
            lof = m[-1]
            out[str(p)] = {"fit_X": np.asarray(lof._fit_X), "mean": m[0].mean_, "scale": m[0].scale_}
        return out

    def _score(self, Z: np.ndarray) -> np.ndarray:
        out = np.empty(len(Z))
        if self.split_phase:
            ph = Z[:, self.phase_idx_] > 0.5
            for p in (0, 1):
                sel = ph == bool(p)
                if sel.any():
                    out[sel] = -self.models_[p].score_samples(Z[sel][:, self.idx_])
        else:
            out[:] = -self.models_[0].score_samples(Z[:, self.idx_])
        return out

    def update(self, inputs: StepInputs, upstream: np.ndarray) -> np.ndarray:
        if not hasattr(self, "compiled_"):
            self._compile()
        p = int(upstream[self.phase_idx_] > 0.5) if self.split_phase else 0
        return np.array([self.compiled_[p].lof(upstream[self.idx_])])

    def transform(self, run: RunData, upstream: np.ndarray) -> np.ndarray:
        return self._score(upstream)[:, None]


FEATURE_BLOCKS: dict[str, type[FeatureBlock]] = {
    cls.name: cls for cls in (RawVectors, DMDResidual, Innovations, LOFScore)
}


# ============================================================================================== extractor
class FeatureExtractor:
    """An ordered set of feature blocks: batch ``transform`` and online ``update`` of their concatenation.

    Parameters
    ----------
    blocks : sequence of FeatureBlock
        Applied in order; a block may read the outputs of the blocks before it (``LOFScore``).

    Attributes
    ----------
    names_ : list of str
        Column names of the concatenated features.
    """

    def __init__(self, blocks: Sequence[FeatureBlock]) -> None:
        self.blocks = list(blocks)
        names = [b.name for b in self.blocks]
        if len(set(names)) != len(names):
            raise ValueError(f"FeatureExtractor.blocks: block names repeat: {names}")
        self.names_: list[str] = []
        self.slices_: list[slice] = []
        spec: list[tuple[str, list[str]]] = []
        for b in self.blocks:
            if isinstance(b, LOFScore):
                b.bind(list(self.names_), spec)
            cols = b.columns()
            self.slices_.append(slice(len(self.names_), len(self.names_) + len(cols)))
            spec.append((b.name, cols))
            self.names_ += cols
        if len(set(self.names_)) != len(self.names_):
            raise ValueError("FeatureExtractor: column names repeat across blocks")
        self.dependent_ = [b.is_dependent(self.blocks[:i]) for i, b in enumerate(self.blocks)]
        self.fitted_ = not any(b.needs_fit for b in self.blocks)

    # ------------------------------------------------------------------------------------------ properties
    @property
    def n_features(self) -> int:
        return len(self.names_)

    @property
    def estimator_dependent(self) -> bool:
        """Whether any block needs the estimator's outputs."""
        return any(self.dependent_)

    def independent_mask(self) -> np.ndarray:
        """(d,) bool: columns that depend only on measurements and commands."""
        m = np.zeros(self.n_features, dtype=bool)
        for sl, dep in zip(self.slices_, self.dependent_, strict=True):
            m[sl] = not dep
        return m

    def block(self, name: str) -> FeatureBlock | None:
        """The block called ``name`` (or None)."""
        for b in self.blocks:
            if b.name == name:
                return b
        return None

    # ------------------------------------------------------------------------------------------ fit / batch
    def fit(self, runs: Sequence[RunData]) -> FeatureExtractor:
        """Fit every block that needs it on nominal ``runs`` (in order, each on its upstream features)."""
        ups: list[list[np.ndarray]] = [[] for _ in runs]
        last_fit = max((i for i, b in enumerate(self.blocks) if b.needs_fit), default=-1)
        for i, b in enumerate(self.blocks[: last_fit + 1]):
            upstream = [np.concatenate(u, axis=1) if u else np.zeros((r.telemetry.n_steps, 0))
                        for u, r in zip(ups, runs, strict=True)]
            if b.needs_fit:
                b.fit(runs, upstream)
            if i == last_fit:
                break
            for j, r in enumerate(runs):
                if self.dependent_[i] and r.history is None:
                    ups[j].append(np.full((r.telemetry.n_steps, self.slices_[i].stop - self.slices_[i].start), np.nan))
                else:
                    ups[j].append(b.transform(r, upstream[j]))
        self.fitted_ = True
        return self

    def _require_fitted(self) -> None:
        if not self.fitted_:
            raise RuntimeError("FeatureExtractor: fit it on nominal runs first (DMD / LOF blocks)")

    def transform(self, run: RunData, only_independent: bool = False) -> np.ndarray:
        """Features of every step of ``run``, shape (N, d); with ``only_independent`` the estimator-dependent
        columns are NaN (and ``run.history`` is not needed)."""
        self._require_fitted()
        N = run.telemetry.n_steps
        out = np.full((N, self.n_features), np.nan)
        for b, sl, dep in zip(self.blocks, self.slices_, self.dependent_, strict=True):
            if dep and only_independent:
                continue
            out[:, sl] = b.transform(run, out[:, : sl.start])
        return out

    # ------------------------------------------------------------------------------------------ online
    def reset(self) -> None:
        """Clear every block's online state."""
        self._require_fitted()
        for b in self.blocks:
            b.reset()

    def update(self, inputs: StepInputs, row: np.ndarray | None = None,
               active: np.ndarray | None = None) -> np.ndarray:
        """Feature vector (d,) of one step. With ``row`` (precomputed independent columns, NaN elsewhere), only
        the estimator-dependent blocks are computed; with ``active`` (bool per block, see
        :meth:`blocks_for`), only those blocks (the other columns are NaN)."""
        if row is not None:
            out = np.array(row, dtype=float)
        elif active is not None:
            out = np.full(self.n_features, np.nan)
        else:
            out = np.empty(self.n_features)
        for i, (b, sl, dep) in enumerate(zip(self.blocks, self.slices_, self.dependent_, strict=True)):
            if (row is not None and not dep) or (active is not None and not active[i]):
                continue
            out[sl] = b.update(inputs, out[: sl.start])
        return out

    def blocks_for(self, columns: Sequence[str]) -> np.ndarray:
        """(n_blocks,) bool: the blocks that produce ``columns``, with the upstream blocks they read."""
        want = set(columns)
        active = np.array([any(n in want for n in self.names_[sl]) for sl in self.slices_], dtype=bool)
        for i in range(len(self.blocks) - 1, -1, -1):
            b = self.blocks[i]
            if active[i] and isinstance(b, LOFScore):
                for j, u in enumerate(self.blocks[:i]):
                    if u.name in b.blocks or (b.split_phase and "eclipse" in self.names_[self.slices_[j]]):
                        active[j] = True
        return active

    # ------------------------------------------------------------------------------------------ identity
    def definition(self) -> dict[str, Any]:
        """JSON-able identity of the feature space: blocks, parameters, columns, digests of fitted state."""
        self._require_fitted()
        blocks = []
        for b, sl in zip(self.blocks, self.slices_, strict=True):
            params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in sorted(b.get_params().items())}
            blocks.append({"block": b.name, "class": type(b).__name__, "params": params,
                           "columns": self.names_[sl], "fitted": _digest(b.fitted_state()) if b.needs_fit else ""})
        return {"version": 1, "blocks": blocks}

    @property
    def definition_hash(self) -> str:
        """SHA-256 (16 hex) of the canonical JSON of :meth:`definition`."""
        blob = json.dumps(self.definition(), sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def copy(self) -> FeatureExtractor:
        """A deep copy (fitted state kept; online state independent)."""
        return copy.deepcopy(self)

    def __repr__(self) -> str:
        return f"FeatureExtractor([{', '.join(repr(b) for b in self.blocks)}])"


def default_extractor(windows: tuple[int, ...] = (20,)) -> FeatureExtractor:
    """Raw vectors and prior innovations: needs no fitting (the model-based detectors' features)."""
    return FeatureExtractor([RawVectors(), Innovations(windows=windows)])


def thesis_extractor(windows: tuple[int, ...] = (20,), innovations: bool = True) -> FeatureExtractor:
    """The thesis's features (raw vectors, DMD residual + V, LOF score) plus, optionally, the innovations.

    Needs :meth:`FeatureExtractor.fit` on nominal runs.
    """
    blocks: list[FeatureBlock] = [RawVectors(), DMDResidual(), LOFScore(blocks=("raw",))]
    if innovations:
        blocks.append(Innovations(windows=windows))
    return FeatureExtractor(blocks)
