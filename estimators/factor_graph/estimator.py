"""Sliding-window factor-graph attitude estimator (GTSAM fixed-lag smoother) with robust measurement factors.

Graph (one step = one time ``t_k``; keys ``x k``, ``w k``/``b k`` built from the integer step index):

* variables: attitude ``R_ob`` (``gtsam.Rot3``, :mod:`estimators.rot3` convention ``R_ob = A_boᵀ``) and the
  body rate ``ω_bi_b`` (``Vector3``, dynamics form) or the gyro bias ``β`` (``Vector3``, gyro form);
* prior on the first state: ``[Log(R₀ᵀ R), x − x₀]`` with the 6×6 covariance given to ``reset`` (propagated to
  the first measurement time if that is later);
* process factor between consecutive states: the MEKF's discrete model (``factor_graph/_kernels.py``), analytic
  Jacobians, Gaussian noise ``Q_d`` — the MEKF's discretisation of the same continuous white-noise model
  (torque noise PSD on ``J ω̇`` plus tachometer noise; Farrenkopf's model in the gyro form), computed once
  when the factor is created (at the prediction);
* one ``gtsam.MagFactor1(x k, measured = v_b, scale = 1, direction = v_o, bias = 0, model)`` per valid
  direction sensor (error: the chordal residual ``R_obᵀ v_o − v_b = A_bo v_o − v_b``, zero at the truth and
  growing monotonically up to 180°, unlike ``AttitudeFactorRot3``'s tangent error, which is zero at the
  antipode; 3 rows, isotropic σ from ``meas.sigma``, the thesis's R = σ² I₃), and the star tracker as a
  ``PriorFactorRot3`` (``q_bo = q_bi ⊗ q_oi⁻¹``, 3 rows, σ_st);
  robust noise models by name (:mod:`.robust`), or weights from the GNC loop.

Sliding window: ``gtsam.ISAM2`` (relinearisation threshold ``relinearize_threshold``, ``relinearizeSkip = 1``,
``findUnusedFactorSlots = True``, QR) with the window kept here, or ``gtsam.BatchFixedLagSmoother``
(Levenberg–Marquardt over the whole window at every step: robust weights re-evaluated at every iteration);
states older than ``t_k − lag_s`` are marginalised. With iSAM2 a step is one update with the new factors (iSAM2
orders the newest state into the root clique, so only the top of the Bayes tree is re-eliminated), one read of
the newest estimate, then ``marginalizeLeaves`` of the states leaving (every ``marginalize_every`` steps).

Published each step: the newest state (the filtered estimate) with its joint 6×6 marginal covariance in the
common convention (Rot3's right perturbation is the project's body-frame δθ), carried from step to step by the
6×6 recursion of :func:`~estimators.factor_graph._kernels.newest_marginal` through the factors as iSAM2
linearised them (equal to iSAM2's marginal to round-off; iSAM2's ``jointMarginalCovariance`` on the steps
where its linear system may have changed otherwise: a relinearisation, a removed factor); per sensor the innovation, its
covariance ``S`` and NIS against the **prediction**, computed before the measurement is added (the
quantities of the MEKF's first update, 2 dof per direction sensor); the robust weight of each measurement
factor at the new estimate (robust losses only); in ``extra["smoothed"]`` the state that left the window at
this step, ``(k_old, q_bo, ω_bi_b, P or None)``, with its last (smoothed) estimate.

Keyframed window (``keyframe_s`` > the step; iSAM2, not GNC): a state only every ``keyframe_s`` seconds; the
process factor between keyframes chains the one-step maps of the steps between them
(:func:`~estimators.factor_graph._kernels.chain_factor_whitened`, whitened by ``Q_d`` carried through the
steps); an in-between step's measurements become built-in factors on the key state through the rotation
predicted from it (frozen at the key estimate, σ inflated by the process noise and the key's rate variance over
the elapsed time), and the step publishes the prediction (one iSAM2 update per keyframe). docs/factor_graph.md,
"Keyframed window".

GNC (``loss="gnc"``): each step a graduated-non-convexity solve (GNC-GM or GNC-TLS, Yang et al. 2020) of the
newest state's problem — the prediction (the window marginalised onto the newest state) as a known-inlier
prior plus the step's measurements — gives the weights with which the new measurement factors enter the graph
(``σ/√w``; a weight below :data:`W_MIN` leaves the factor out); then (iSAM2) every measurement factor in the
window is re-weighted at μ = 1 (the final robust cost) at the smoothed estimate and replaced where its weight
moved by more than ``gnc_weight_tol``. ``GncLMOptimizer`` itself refuses graphs with Python factors.
See ``docs/factor_graph.md``.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import gtsam
import numpy as np

from estimators import _kernels as _mk
from estimators._base import (
    EstimatorBase,
    check_controls,
    check_reset,
    gravity_gradient_rate_of,
    inertia_of,
    usable_directions,
)
from estimators.factor_graph import _kernels as _fk
from estimators.factor_graph.robust import (
    DEFAULT_GNC_THRESHOLD,
    DEFAULT_THRESHOLD,
    LOSSES,
    direction_noise_model,
    m_estimator,
    noise_model,
)
from estimators.mekf import LOSSES as KERNEL_LOSSES
from estimators.mekf import TORQUE_PSD_NM2S
from testbed import kernels as _tk
from testbed.interfaces import Controls, Estimate, Measurements

__all__ = ["SOLVERS", "W_MIN", "FactorGraphEstimator"]

SOLVERS = ("isam2", "batch")
COVARIANCES = ("recursive", "isam2")
MODES = ("auto", "dynamics", "gyro")
GNC_SURROGATES = {"gm": _fk.GNC_GM, "tls": _fk.GNC_TLS}
# A GNC weight below this leaves the factor out of the graph (σ/√w would overflow the whitening).
W_MIN = 1e-6
_MAX_ROWS = 5  # four direction sensors + the star tracker
# losses whose measurement information the marginal recursion computes in _kernels.measurement_information
_INFO_LOSSES = {**KERNEL_LOSSES, "gnc": _mk.LOSS_NONE}  # the MEKF's loss name → kernel id; GNC weights: L2
_EYE6 = np.eye(6)
_UNIT6 = gtsam.noiseModel.Unit.Create(6)
_ZERO6 = np.zeros((6, 6))
_ZERO63 = np.zeros((6, 3))
_EYE63 = np.vstack([np.eye(3), np.zeros((3, 3))])
_EYE63B = np.vstack([np.zeros((3, 3)), np.eye(3)])
# Smoother lag (s) while a step is added to the iSAM2 smoother (phase 1): long enough to marginalise nothing.
_NO_MARGINALISATION_S = 1e12
_ZERO3 = np.zeros(3)  # MagFactor1's bias: none
# Tests set this to compare every cached first linearisation of a process factor with a fresh evaluation.
_CHECK_CACHED_LINEARISATION = False
# Tests set this to compare the GNC window pass's carried linearisation point and smoothed attitudes with iSAM2's.
_CHECK_GNC_WINDOW = False


def _check_cached(evaluate: Any, v: gtsam.Values, e: np.ndarray, H: np.ndarray) -> None:
    """``AssertionError`` unless the cached ``(e, H)`` equal the process factor evaluated at ``v`` (the point
    iSAM2 linearises it at), bit for bit: the same kernel on the same inputs."""
    e1, H1 = np.empty(6), np.empty((4, 6, 3))
    evaluate(v, e1, H1)
    if not (np.array_equal(e, e1) and np.array_equal(H, H1)):
        raise AssertionError(f"cached linearisation differs from iSAM2's point: |Δe| {np.abs(e - e1).max():.3g}, "
                             f"|ΔH| {np.abs(H - H1).max():.3g}")


def _symbol(c: str, k: int) -> int:
    """``gtsam.symbol(c, k)`` without the call: GTSAM's ``Symbol`` key is the character in the top 8 bits and
    the index in the low 56 (tested equal)."""
    return (ord(c) << 56) | int(k)


def _q_of_M(R_ob: np.ndarray) -> np.ndarray:
    """``q_bo`` (scalar last, ``q4 >= 0``) of a matrix ``R_ob`` — :func:`estimators.rot3.rot3_to_quat` on the
    compiled twin of Shepperd's method (140 µs → 3 µs; checked against it in the tests)."""
    return _tk.quat_from_dcm(R_ob.T.copy())


def _q_of_R(R: gtsam.Rot3) -> np.ndarray:
    """``q_bo`` (scalar last, ``q4 >= 0``) of a ``gtsam.Rot3`` ``R_ob``: its Hamilton quaternion's
    ``(x, y, z, w)`` are ``q_bo``'s components (the inverse of ``Rot3.Quaternion(q4, q1, q2, q3)``; tested against
    :func:`estimators.rot3.rot3_to_quat` to 1e-15). One GTSAM call instead of ``matrix()`` and Shepperd."""
    q = R.toQuaternion().coeffs()
    return -q if q[3] < 0.0 else q


class _State:
    """One state of the window: its step index, time, keys and (gyro form) gyro reading."""

    __slots__ = ("gyro", "k", "kv", "kx", "t")

    def __init__(self, k: int, t: float, kx: int, kv: int, gyro: np.ndarray | None) -> None:
        self.k = k
        self.t = t
        self.kx = kx
        self.kv = kv
        self.gyro = gyro  # gyro reading of the step (gyro form), for ω = g − β


class _Rows:
    """The measurement factors of the window, one row each, oldest first (a FIFO over arrays).

    Per row: step index ``k`` of its state, ``dof`` (2 direction, 3 star tracker), sensor ``name``, measured
    and reference unit vectors ``vb``/``vo`` (direction) or the measured ``R_ob`` ``Rm`` (star), ``sig``,
    the weight ``w`` it entered the graph with (1 unless GNC) and its iSAM2 factor ``slot`` (−1: not in the
    graph). Rows ``head … tail−1`` are live.
    """

    def __init__(self, cap: int = 64) -> None:
        self.head = 0
        self.tail = 0
        self.names: list[str] = []
        self._alloc(cap)

    def _alloc(self, cap: int) -> None:
        self.k = np.zeros(cap, dtype=np.int64)
        self.dof = np.zeros(cap, dtype=np.int64)
        self.vb = np.zeros((cap, 3))
        self.vo = np.zeros((cap, 3))
        self.Rm = np.zeros((cap, 3, 3))
        self.sig = np.ones(cap)
        self.w = np.ones(cap)
        self.slot = np.full(cap, -1, dtype=np.int64)
        self.r = np.zeros(cap)
        self.w_new = np.ones(cap)

    def _make_room(self) -> None:
        n = self.tail - self.head
        cap = self.k.shape[0]
        old = (self.k, self.dof, self.vb, self.vo, self.Rm, self.sig, self.w, self.slot)
        if n + _MAX_ROWS > cap // 2:
            self._alloc(2 * cap)
        else:
            self._alloc(cap)
        for dst, src in zip((self.k, self.dof, self.vb, self.vo, self.Rm, self.sig, self.w, self.slot), old,
                            strict=True):
            dst[:n] = src[self.head:self.tail]
        self.names = self.names[self.head:self.tail]
        self.head, self.tail = 0, n

    def reserve(self, m: int) -> int:
        """Make room for ``m`` more rows now (before a step takes row indices, which a later move of the live
        rows to the front would invalidate); returns how far the live rows moved (0: not at all)."""
        if self.tail + m <= self.k.shape[0]:
            return 0
        shift = self.head
        self._make_room()
        return shift

    def append(self, k: int, name: str, dof: int, sig: float, w: float, vb: np.ndarray | None = None,
               vo: np.ndarray | None = None, Rm: np.ndarray | None = None) -> int:
        if self.tail >= self.k.shape[0]:
            self._make_room()
        i = self.tail
        self.k[i] = k
        self.dof[i] = dof
        self.sig[i] = sig
        self.w[i] = w
        self.slot[i] = -1
        if dof == 2:
            self.vb[i] = vb
            self.vo[i] = vo
        else:
            self.Rm[i] = Rm
        self.names.append(name)
        self.tail += 1
        return i

    def drop_before(self, k: int) -> None:
        """Forget the rows of states with a step index below ``k`` (they left the window)."""
        while self.head < self.tail and self.k[self.head] < k:
            self.head += 1

    def name(self, i: int) -> str:
        return self.names[i]


class FactorGraphEstimator(EstimatorBase):
    """GTSAM sliding-window factor graph (see the module docstring).

    Parameters
    ----------
    inertia_kg_m2 : array_like (3, 3) or None
        Onboard inertia (kg·m²); ``None``: the thesis spacecraft (``estimators.run`` fills in the telemetry's).
    lag_s : float
        Window length (s): states older than ``t_k − lag_s`` are marginalised.
    solver : {"isam2", "batch"}
        ``IncrementalFixedLagSmoother`` (default) or ``BatchFixedLagSmoother`` (Levenberg–Marquardt, reference).
    loss : {"none", "huber", "cauchy", "tukey", "gm", "dcs", "gnc"}
        Robust model of the measurement factors (:mod:`estimators.factor_graph.robust`).
    threshold : float or None
        Threshold of ``loss`` on the whitened residual per degree of freedom (``None``: the defaults of
        :mod:`estimators.factor_graph.robust`).
    relinearize_threshold : float
        iSAM2 relinearises a variable when its update since its linearisation exceeds this (rad for
        attitudes, rad/s for rates). The default, 0.01 rad (0.57°), keeps the linearisation error of a
        direction factor (≈ δ²/2 ≤ 5e-5 rad) far below the best sensor's σ (1e-3) and, measured on the thesis
        preset, relinearises no process factor after convergence (1e-3 relinearised ~4 per step).
    wildfire_threshold : float
        iSAM2 back-substitution stops below this change (rad; GTSAM's default 1e-3 would leave the smoothed
        states of the window up to ~0.06° stale).
    gnc_surrogate : {"tls", "gm"}
        GNC surrogate: truncated least squares (binary weights: inliers keep the L2 accuracy) or Geman–McClure.
    gnc_mu_step : float
        GNC control-parameter factor per iteration (> 1).
    gnc_max_iter : int
        GNC iterations at most per step.
    gnc_weight_tol : float
        GNC convergence tolerance on the weights, and the weight change that replaces a window factor.
    torque_psd_Nm2s, attitude_psd_rad2_s, tachometer_sigma_Nms : float
        Continuous process noise of the dynamics form (as :class:`estimators.mekf.MEKF`): white torque PSD per
        axis (N²·m²·s), white noise on δθ̇ (rad²/s), tachometer noise (N·m·s) entering the gyroscopic torque.
    substeps : int
        RK4 steps per time step for ω.
    model : {"auto", "dynamics", "gyro"}
        ``"auto"``: the gyro form when the first measurement carries a gyro reading.
    gyro_sigma_rad_s, gyro_bias_walk_rad_s_sqrt_s, gyro_bias_sigma0_rad_s : float
        Gyro white noise per sample (rad/s), bias random walk (rad/s/√s), initial bias σ per axis (rad/s).
    batch_max_iterations : int
        Levenberg–Marquardt iterations per step at most (batch solver).
    smoothed_covariance : bool
        Also compute the marginal covariance of the state leaving the window (costs a marginal per step).
    covariance : {"recursive", "isam2"}
        How the newest state's 6×6 marginal is obtained (iSAM2 solver): ``"recursive"`` (default) carries it
        from step to step through the linearised process and measurement factors
        (:func:`~estimators.factor_graph._kernels.newest_marginal`; equal to iSAM2's to round-off), and asks
        iSAM2 (``jointMarginalCovariance``) only on steps where its linear system may have changed otherwise
        (a relinearisation, a factor removed); ``"isam2"``: ask iSAM2 every step (the check of the former).
    marginalize_every : int
        Marginalise the states older than ``t_k − lag_s`` every this many steps (iSAM2 solver; 1: every step,
        the window holds ``lag_s`` exactly; M > 1: up to M − 1 more states, and they leave in groups).
    keyframe_s : float
        Keyframed window (iSAM2, not GNC): a new graph state only every ``keyframe_s`` seconds (a step at
        least ``keyframe_s`` after the last keyframe); the process factor between keyframes spans all the
        steps between them (:func:`~estimators.factor_graph._kernels.chain_factor_whitened`, ``Q_d`` carried
        through the steps), the measurements of the steps in between are attached to the last keyframe
        through the predicted rotation from it, and those steps publish the prediction (one iSAM2 update per
        keyframe). ``keyframe_s`` ≤ the step (default 1 s): the per-step graph. See docs/factor_graph.md
        "Keyframed window".
    """

    def __init__(self, inertia_kg_m2: Any = None, lag_s: float = 20.0, solver: str = "isam2",
                 loss: str = "none", threshold: float | None = None, relinearize_threshold: float = 1e-2,
                 wildfire_threshold: float = 1e-6,
                 gnc_surrogate: str = "tls", gnc_mu_step: float = 1.4, gnc_max_iter: int = 100,
                 gnc_weight_tol: float = 0.05, torque_psd_Nm2s: float = TORQUE_PSD_NM2S,
                 attitude_psd_rad2_s: float = 0.0, tachometer_sigma_Nms: float = 1e-6, substeps: int = 1,
                 model: str = "auto", gyro_sigma_rad_s: float = 1e-4, gyro_bias_walk_rad_s_sqrt_s: float = 1e-6,
                 gyro_bias_sigma0_rad_s: float = 1e-3 / math.sqrt(3.0), batch_max_iterations: int = 10,
                 smoothed_covariance: bool = False, covariance: str = "recursive",
                 marginalize_every: int = 1, keyframe_s: float = 1.0) -> None:
        self.inertia_kg_m2 = inertia_kg_m2
        self.lag_s = lag_s
        self.solver = solver
        self.loss = loss
        self.threshold = threshold
        self.relinearize_threshold = relinearize_threshold
        self.wildfire_threshold = wildfire_threshold
        self.gnc_surrogate = gnc_surrogate
        self.gnc_mu_step = gnc_mu_step
        self.gnc_max_iter = gnc_max_iter
        self.gnc_weight_tol = gnc_weight_tol
        self.torque_psd_Nm2s = torque_psd_Nm2s
        self.attitude_psd_rad2_s = attitude_psd_rad2_s
        self.tachometer_sigma_Nms = tachometer_sigma_Nms
        self.substeps = substeps
        self.model = model
        self.gyro_sigma_rad_s = gyro_sigma_rad_s
        self.gyro_bias_walk_rad_s_sqrt_s = gyro_bias_walk_rad_s_sqrt_s
        self.gyro_bias_sigma0_rad_s = gyro_bias_sigma0_rad_s
        self.batch_max_iterations = batch_max_iterations
        self.smoothed_covariance = smoothed_covariance
        self.covariance = covariance
        self.marginalize_every = marginalize_every
        self.keyframe_s = keyframe_s

    # ------------------------------------------------------------------------------------------ config
    def _validate(self) -> None:
        self.J_ = inertia_of(self.inertia_kg_m2)
        self.Jinv_ = np.linalg.inv(self.J_)

        def positive(name: str, strict: bool = True) -> float:
            v = getattr(self, name)
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or (v <= 0.0 if strict else v < 0.0):
                raise ValueError(f"{name}: must be a finite number {'>' if strict else '>='} 0, got {v!r}")
            return float(v)

        positive("lag_s")
        if positive("keyframe_s") > 1.0 and (self.solver != "isam2" or self.loss == "gnc"):
            raise ValueError(f"keyframe_s: a keyframed window ({self.keyframe_s!r} s) needs solver='isam2' and a "
                             f"loss other than 'gnc', got solver={self.solver!r}, loss={self.loss!r}")
        positive("relinearize_threshold")
        positive("wildfire_threshold", strict=False)
        for name in ("torque_psd_Nm2s", "attitude_psd_rad2_s", "tachometer_sigma_Nms", "gyro_sigma_rad_s",
                     "gyro_bias_walk_rad_s_sqrt_s"):
            positive(name, strict=False)
        positive("gyro_bias_sigma0_rad_s")
        positive("gnc_weight_tol")
        if positive("gnc_mu_step") <= 1.0:
            raise ValueError(f"gnc_mu_step: must be > 1, got {self.gnc_mu_step!r}")
        if self.covariance not in COVARIANCES:
            raise ValueError(f"covariance: must be one of {COVARIANCES}, got {self.covariance!r}")
        for name in ("substeps", "gnc_max_iter", "batch_max_iterations", "marginalize_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: must be one of {SOLVERS}, got {self.solver!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss: must be one of {LOSSES}, got {self.loss!r}")
        if self.model not in MODES:
            raise ValueError(f"model: must be one of {MODES}, got {self.model!r}")
        if self.gnc_surrogate not in GNC_SURROGATES:
            raise ValueError(f"gnc_surrogate: must be one of {tuple(GNC_SURROGATES)}, got {self.gnc_surrogate!r}")
        if self.loss == "none":
            self.gamma_ = 0.0
        else:
            default = DEFAULT_GNC_THRESHOLD[self.gnc_surrogate] if self.loss == "gnc" else DEFAULT_THRESHOLD[self.loss]
            g = default if self.threshold is None else self.threshold
            if not (isinstance(g, int | float) and math.isfinite(g) and g > 0.0):
                raise ValueError(f"threshold: must be a finite number > 0, got {self.threshold!r}")
            self.gamma_ = float(g)
        self.robust_ = self.loss not in ("none",)
        self.gnc_ = self.loss == "gnc"
        self.mest_ = {m: m_estimator(self.loss, self.gamma_, m) for m in (2, 3)}
        # the measurement information of the marginal recursion in a kernel for the losses whose weight
        # estimators._kernels.robust_weight computes (GTSAM's threshold k = γ√m); GTSAM's linearisation otherwise
        self.info_loss_ = _INFO_LOSSES.get(self.loss)
        self.info_k_ = (self.gamma_ * math.sqrt(2.0), self.gamma_ * math.sqrt(3.0))
        self.surrogate_ = GNC_SURROGATES[self.gnc_surrogate]

    def _make_smoother(self) -> Any:
        if self.solver == "isam2":
            p = gtsam.ISAM2Params()
            p.setRelinearizeThreshold(float(self.relinearize_threshold))
            p.relinearizeSkip = 1
            p.findUnusedFactorSlots = True
            # QR: Cholesky declares the system indeterminate when a new state's only measurement factors carry
            # a (near) zero robust weight next to the stiff process factor (Tukey, GM, DCS, GNC outliers)
            p.setFactorization("QR")
            p.enablePartialRelinearizationCheck = True
            p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(float(self.wildfire_threshold)))
            return gtsam.ISAM2(p)
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(self.batch_max_iterations)
        return gtsam.BatchFixedLagSmoother(float(self.lag_s), lm)

    # ------------------------------------------------------------------------------------------ protocol
    def reset(self, t_s: float, q_bo: np.ndarray, omega_bi_b: np.ndarray, P0: np.ndarray) -> None:
        """Initialise at time ``t_s`` (s) with ``q_bo`` (4,), ``omega_bi_b`` (3,, rad/s) and the common 6×6
        covariance ``P0`` of ``[δθ, δω]`` (rad², rad²/s²); ``ValueError`` names a bad field. In the gyro form
        ``omega_bi_b`` is not used and the bias starts at 0 with σ ``gyro_bias_sigma0_rad_s``."""
        self._validate()
        self.t_, q0, self.omega0_, self.P0_ = check_reset(t_s, q_bo, omega_bi_b, P0)
        self.q_ = np.ascontiguousarray(q0)
        self.smoother_ = self._make_smoother()
        self.window_: deque[_State] = deque()
        self.mode_: int | None = None
        self.x_ = self.omega0_.copy()  # ω (dynamics) or β (gyro) of the newest state
        self.P_ = self.P0_.copy()  # joint marginal of the newest state ([δθ, δω] or [δθ, δβ])
        self.newest_: _State | None = None
        self.B_o_ = np.zeros(3)
        self.n_gg_ = 0.0  # gravity-gradient rate sqrt(μ/r³) of the previous step (rad/s)
        self.A_oi_ = np.eye(3)
        self.g_prev_ = np.zeros(3)
        self.noise_: dict[Any, Any] = {}  # (σ, dof) → isotropic model; σ → direction model
        self.Vb_ = np.zeros((_MAX_ROWS, 3))
        self.Vo_ = np.zeros((_MAX_ROWS, 3))
        self.sig_ = np.zeros(_MAX_ROWS)
        self.innov_ = np.zeros((_MAX_ROWS, 3))
        self.S3_ = np.zeros((_MAX_ROWS, 3, 3))
        self.nis_ = np.zeros(_MAX_ROWS)
        m_gnc = 2 * _MAX_ROWS + 1 if self.gnc_ else 0  # the GNC solve's linear model (none without GNC)
        self.Y_ = np.zeros(m_gnc)
        self.H_ = np.zeros((m_gnc, 3))
        self.rows_ = _Rows()
        self.Rwin_ = np.zeros((64, 3, 3))
        self.step_out_ = np.zeros(_fk.STEP_OUT)
        self.Lam_ = np.zeros((6, 6))  # the marginal recursion's measurement information (newest state)
        self.Rw1_ = np.zeros((1, 3, 3))  # the published weights' attitude and step index (one state)
        self.kw1_ = np.zeros(1, dtype=np.int64)
        o = self.step_out_
        self.step_views_ = (o[_fk.STEP_Q:_fk.STEP_Q + 4], o[_fk.STEP_X:_fk.STEP_X + 3],
                            o[_fk.STEP_P:_fk.STEP_P + 36].reshape((6, 6)),
                            o[_fk.STEP_QD:_fk.STEP_QD + 36].reshape((6, 6)),
                            o[_fk.STEP_W:_fk.STEP_W + 36].reshape((6, 6)))
        self.lin_: tuple[np.ndarray, ...] | None = None  # Jacobians the newest process/prior factor was linearised with
        self.theta_: gtsam.Values | None = None  # the newest state's linearisation point (its inserted values)
        self.lin_R_ = np.eye(3)  # linearisation point of the newest state: its inserted R_ob (3, 3) and x (3,)
        self.lin_x_ = np.zeros(3)
        self.exact_next_ = False  # the next step's marginal from iSAM2 (its linear system may change otherwise)
        self.n_marg_ = 0  # steps since the last marginalisation
        # keyframed window: constants and Q_d of the steps since the newest (key) state, its published R and P,
        # and the factors of the in-between measurements waiting for the next update
        self.kf_cs_ = np.zeros((8, _fk.N_DYN_CONST))
        self.kf_n_ = 0
        self.kf_Q_ = np.zeros((6, 6))
        self.key_R_ = np.eye(3)
        self.key_A_oi_ = np.eye(3)
        self.key_P_ = self.P_.copy()
        self.pending_: list[Any] = []
        self.pending_first_row_ = -1
        self.exact_now_ = False

    def _start(self, meas: Measurements) -> None:
        has_gyro = meas.gyro_rad_s is not None
        if self.model == "gyro" and not has_gyro:
            raise ValueError("model: 'gyro' needs a rate gyro (meas.gyro_rad_s is None)")
        self.mode_ = 1 if (self.model == "gyro" or (self.model == "auto" and has_gyro)) else 0
        if self.mode_ == 1:
            P = np.zeros((6, 6))
            P[:3, :3] = self.P0_[:3, :3]
            P[3:, 3:] = np.eye(3) * self.gyro_bias_sigma0_rad_s**2
            self.P_ = P
            self.x_ = np.zeros(3)
            g = meas.gyro_rad_s
            if math.isfinite(g[0]) and math.isfinite(g[1]) and math.isfinite(g[2]):
                self.g_prev_ = np.array(g, dtype=float)
        self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
        self.n_gg_ = gravity_gradient_rate_of(meas)
        self.A_oi_ = np.ascontiguousarray(meas.A_oi, dtype=float)

    # ------------------------------------------------------------------------------------------ pieces
    def _noise(self, sigma: float, dof: int) -> Any:
        """Cached (robust) isotropic noise model of a measurement factor."""
        key = (sigma, dof)
        nm = self.noise_.get(key)
        if nm is None:
            nm = noise_model(sigma, dof, self.mest_[dof])
            self.noise_[key] = nm
        return nm

    def _predict(self, dt: float, ctrl: Controls, A_oi: np.ndarray, g_now: np.ndarray, n: int, lin: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool,
                            tuple[np.ndarray, np.ndarray] | None]:
        """Prediction ``(q⁻, x⁻, P⁻)``, the process noise ``Q_d`` (the MEKF's), the factor constants and the
        whitening of ``Q_d`` over ``dt`` (:func:`estimators.factor_graph._kernels.dyn_step_predict` /
        ``gyro_step_predict``), and the predicted innovations of the ``n`` direction rows in ``Vb_, Vo_, sig_``
        (one compiled call). ``q⁻, x⁻, P⁻, Q_d`` are views of a buffer the next step overwrites; the
        constants and the whitening are copies (the factor keeps them). With ``lin``, the last element is the
        process factor's whitened ``(e, H)`` (6,), (4, 6, 3) at its first linearisation point (the newest
        state's linearisation point ``lin_R_, lin_x_`` and the prediction), computed in the same call; else
        ``None``."""
        out = self.step_out_
        e_lin = np.empty(6)
        H_lin = np.empty((4, 6, 3))
        if self.mode_ == 0:
            _fk.dyn_step_predict(
                self.q_, self.x_, self.P_, dt, self.J_, self.Jinv_, np.asarray(ctrl.dipole_b, dtype=float),
                self.B_o_, np.asarray(ctrl.wheel_torque_b, dtype=float), np.asarray(ctrl.wheel_h_b, dtype=float),
                self.n_gg_, self.substeps, float(self.torque_psd_Nm2s), float(self.attitude_psd_rad2_s),
                float(self.tachometer_sigma_Nms), self.A_oi_, A_oi, self.Vb_, self.Vo_, self.sig_, n, self.innov_,
                self.S3_, self.nis_, self.Y_, self.H_, out, lin, self.lin_R_, self.lin_x_, e_lin, H_lin)
            c = out[_fk.STEP_C:_fk.STEP_C + _fk.N_DYN_CONST].copy()
        else:
            _fk.gyro_step_predict(self.q_, self.x_, self.P_, dt, self.g_prev_, g_now, float(self.gyro_sigma_rad_s),
                                  float(self.gyro_bias_walk_rad_s_sqrt_s), self.A_oi_, A_oi, self.Vb_, self.Vo_,
                                  self.sig_, n, self.innov_, self.S3_, self.nis_, self.Y_, self.H_, out, lin,
                                  self.lin_R_, self.lin_x_, e_lin, H_lin)
            c = out[_fk.STEP_C:_fk.STEP_C + _fk.N_GYRO_CONST].copy()
        v = self.step_views_
        ok = bool(out[_fk.STEP_OK] > 0.0)
        if self.keyframe_s <= dt + 1e-9:  # every step a state: the per-step graph
            return v[0], v[1], v[2], v[3], c, v[4].copy(), ok, (e_lin, H_lin) if lin and ok else None
        if self.kf_n_ == self.kf_cs_.shape[0]:
            self.kf_cs_ = np.vstack([self.kf_cs_, np.zeros_like(self.kf_cs_)])
        self.kf_cs_[self.kf_n_, :c.shape[0]] = c
        # Q_d from the key state to this step, Φ Q Φᵀ + Q_d step by step (kf_Q_ = 0 after a keyframe)
        self.kf_Q_ = _fk.propagate_cov(self.kf_Q_, out[_fk.STEP_PHI:_fk.STEP_PHI + 36].reshape((6, 6)), v[3])
        self.kf_n_ += 1
        return v[0], v[1], v[2], v[3], c, v[4].copy(), ok, None

    def _innovations(self, q: np.ndarray, P: np.ndarray, n: int) -> None:
        """Predicted innovations of the ``n`` direction rows against ``(q, P)`` (no time update: dt = 0)."""
        _fk.predicted_innovations(_tk.dcm_from_quat(q), np.ascontiguousarray(P[:3, :3]), self.Vb_, self.Vo_,
                                  self.sig_, n, self.innov_, self.S3_, self.nis_, self.Y_, self.H_)

    def _update_isam2(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                      meas_graph: gtsam.NonlinearFactorGraph | None, st: _State, new_state: bool, first_row: int,
                      cutoff: float, smoothed: list) -> tuple[gtsam.Rot3, np.ndarray, np.ndarray]:
        """One iSAM2 update with the step's factors, the estimate of the newest state, its marginal, and the
        marginalisation of the states older than ``cutoff`` (see the module docstring): returns
        ``(R_ob (gtsam.Rot3), x, P)`` of the newest state; the states leaving go to ``smoothed``."""
        sm = self.smoother_
        rows = self.rows_
        exact = self.covariance == "isam2" or self.exact_next_ or self.exact_now_
        self.n_marg_ += 1
        leaving: list[_State] = []
        if self.n_marg_ >= self.marginalize_every:
            self.n_marg_ = 0
            while self.window_ and self.window_[0].t < cutoff:
                leaving.append(self.window_.popleft())
        lin_before = self.lin_
        if leaving and self.exact_next_:
            # a relinearisation may re-eliminate the oldest states: order the window chronologically so that
            # the states leaving stay leaves of the Bayes tree (what marginalizeLeaves needs)
            result = sm.update(graph, values, [], self._chronological_groups(leaving))
        else:
            # the new factors' variables are ordered last: the newest state lands in the root clique
            result = sm.update(graph, values)
        slots = result.getNewFactorsIndices()
        j = 1 if new_state else 0  # slot 0: the process (or prior) factor
        for i in range(first_row, rows.tail):
            if rows.w[i] >= W_MIN:
                rows.slot[i] = slots[j]
                j += 1
        R_k, x_k = self._estimate_of(st)
        # ------------------------------------------------ the newest state's marginal
        if exact or (new_state and (self.lin_ is lin_before or self.Qd_ is None)):
            P_k = self._marginal(st)
        else:
            Lam = self.Lam_
            if meas_graph is None:  # the step's rows at the new state's linearisation point (= theta_)
                _fk.measurement_information(self.lin_R_, rows.dof, rows.vb, rows.vo, rows.Rm, rows.sig, rows.w,
                                            first_row, rows.tail, W_MIN, self.info_loss_, self.info_k_[0],
                                            self.info_k_[1], Lam)
            else:
                Lam[:] = 0.0
                if meas_graph.size() > 0:
                    Lam[:3, :3] = meas_graph.linearize(values if new_state else self.theta_).hessian()[0]
            if new_state:
                H1, H2, H3, H4 = self.lin_
                Qd = self.Qd_
            else:  # a second epoch on the same state
                H1, H2, H3, H4 = _EYE63, _EYE63B, _EYE63, _EYE63B
                Qd = _ZERO6
            P_k = _fk.newest_marginal(self.P_, H1, H2, H3, H4, Qd, Lam)
        if new_state:
            self.theta_ = values
        # ------------------------------------------------ marginalisation
        for old in leaving:
            smoothed.append(self._smoothed(old))
        if leaving:
            keys = gtsam.KeyList()
            for old in leaving:
                keys.push_back(old.kx)
                keys.push_back(old.kv)
            sm.marginalizeLeaves(keys)
            rows.drop_before(self.window_[0].k)
        if self.gnc_:
            if self.exact_next_:  # the update may have relinearised: re-read the linearisation point where it can
                self._gnc_relinearisable()
            self.gnc_delta_ok_ = False  # the window pass's delta read (below) is the current delta
            self.gnc_relin_ = False  # whether the re-weighting update may relinearise (read by the next step)
            regraph, remove, changed = self._gnc_window()
            if remove or changed:
                if sm.getDelta().norm() >= float(self.relinearize_threshold):  # this update may relinearise
                    self._gnc_relinearisable()
                    self.gnc_relin_ = True
                result = sm.update(regraph, gtsam.Values(), remove, self._chronological_groups([self.window_[0]]))
                self.gnc_delta_ok_ = False
                for i, slot in zip(changed, result.getNewFactorsIndices(), strict=True):
                    rows.slot[i] = slot
                R_k, x_k = self._estimate_of(st)
                P_k = self._marginal(st)
        # iSAM2 relinearises a variable at the next update when its delta reaches the threshold (∞-norm);
        # the 2-norm of the whole delta bounds every one: below it, the linear system stays as it is
        self.exact_next_ = sm.getDelta().norm() >= float(self.relinearize_threshold)
        return R_k, x_k, P_k

    def _chronological_groups(self, first: list[_State]) -> gtsam.KeyGroupMap:
        """iSAM2 ordering constraints (ccolamd groups): the states ``first`` (those leaving, or the oldest)
        eliminated first, the newest state last (the root clique), the rest between (as
        ``IncrementalFixedLagSmoother`` does, plus the newest last)."""
        groups = gtsam.KeyGroupMap()
        skip = {old.kx for old in first}
        for old in first:
            groups.insert2(old.kx, 0)
            groups.insert2(old.kv, 0)
        newest = self.window_[-1]
        for st in self.window_:
            if st.kx in skip:
                continue
            g = 2 if st is newest else 1
            groups.insert2(st.kx, g)
            groups.insert2(st.kv, g)
        return groups

    def _process_factor(self, prev: _State, new: _State, Qd: np.ndarray, c: np.ndarray, W: np.ndarray,
                        ok: bool, lin: tuple[np.ndarray, np.ndarray] | None = None) -> gtsam.CustomFactor:
        """The process factor between ``prev`` and ``new`` (``CustomFactor``, the numba residual and Jacobians).

        The residual is whitened in the kernel by ``W`` (:func:`_kernels.process_whitening`: as GTSAM's
        ``Gaussian.Covariance(Q_d)`` whitens, so the factor carries a shared unit noise model instead of a new
        GTSAM model per step); GTSAM's own model only if ``not ok`` (a variance not > 0: a constrained model).
        Each linearisation leaves its whitened Jacobians (views of the factor's own buffer) in ``self.lin_``
        for the covariance recursion. ``lin``: the whitened ``(e, H)`` at the point of the factor's first
        linearisation, computed with the prediction (:meth:`_predict`); iSAM2's first linearisation of the new
        factor is at that point when no variable can be relinearised in the update that adds it (the previous
        state's linearisation point is its inserted value then, and the new state's is the prediction), and
        the callback returns them without evaluating the kernel again (set ``_CHECK_CACHED_LINEARISATION`` to
        compare them with a fresh evaluation, as the tests do)."""
        kx0, kv0, kx1, kv1 = prev.kx, prev.kv, new.kx, new.kv
        J, Jinv = self.J_, self.Jinv_
        if not ok:
            self.Qd_ = None  # no recursion through a constrained model: the marginal comes from iSAM2
            return self._process_factor_gtsam_noise(prev, new, Qd, c)
        self.Qd_ = _EYE6
        e_out, H_out = (np.empty(6), np.empty((4, 6, 3))) if lin is None else lin
        hv = (H_out[0], H_out[1], H_out[2], H_out[3])
        cached = lin is not None  # e_out, H_out hold the first linearisation
        if self.mode_ == 0:
            fac = _fk.dyn_factor_whitened

            def evaluate(v: gtsam.Values, e: np.ndarray, Hb: np.ndarray) -> None:
                fac(v.atRot3(kx0).matrix(), v.atVector(kv0), v.atRot3(kx1).matrix(), v.atVector(kv1), c, J, Jinv,
                    W, e, Hb)
        else:
            fac = _fk.gyro_factor_whitened

            def evaluate(v: gtsam.Values, e: np.ndarray, Hb: np.ndarray) -> None:
                fac(v.atRot3(kx0).matrix(), v.atVector(kv0), v.atRot3(kx1).matrix(), v.atVector(kv1), c, W, e, Hb)

        def error(this: gtsam.CustomFactor, v: gtsam.Values, H: Any) -> np.ndarray:
            nonlocal cached
            if H is None:  # an error evaluation, not a linearisation: the buffers are left alone
                e = np.empty(6)
                evaluate(v, e, np.empty((4, 6, 3)))
                return e
            if cached:  # the first linearisation: computed with the prediction
                cached = False
                if _CHECK_CACHED_LINEARISATION:
                    _check_cached(evaluate, v, e_out, H_out)
            else:
                evaluate(v, e_out, H_out)
            H[0] = hv[0]
            H[1] = hv[1]
            H[2] = hv[2]
            H[3] = hv[3]
            self.lin_ = hv
            return e_out

        return gtsam.CustomFactor(_UNIT6, [kx0, kv0, kx1, kv1], error)

    def _chain_factor(self, prev: _State, new: _State) -> gtsam.CustomFactor:
        """The process factor of a keyframed window across the ``kf_n_`` steps from ``prev`` to ``new``
        (:func:`_kernels.chain_factor_whitened`: the one-step maps chained with each step's constants, whitened
        by the ``Q_d`` carried through the steps, ``kf_Q_``)."""
        kx0, kv0, kx1, kv1 = prev.kx, prev.kv, new.kx, new.kv
        J, Jinv, mode = self.J_, self.Jinv_, int(self.mode_)
        n = self.kf_n_
        cs = self.kf_cs_[:n].copy()
        W, _, ok = _fk.process_whitening(self.kf_Q_)
        nm = _UNIT6
        if not ok:  # a variance not > 0: GTSAM's (constrained) model on the unwhitened residual
            W = _EYE6
            nm = gtsam.noiseModel.Gaussian.Covariance(self.kf_Q_.copy())
        e_out = np.empty(6)
        H_out = np.empty((4, 6, 3))
        fac = _fk.chain_factor_whitened

        def error(this: gtsam.CustomFactor, v: gtsam.Values, H: Any) -> np.ndarray:
            fac(mode, v.atRot3(kx0).matrix(), v.atVector(kv0), v.atRot3(kx1).matrix(), v.atVector(kv1), cs, n, J,
                Jinv, W, e_out, H_out)
            if H is not None:
                H[0] = H_out[0]
                H[1] = H_out[1]
                H[2] = H_out[2]
                H[3] = H_out[3]
            return e_out

        return gtsam.CustomFactor(nm, [kx0, kv0, kx1, kv1], error)

    def _between_rows(self, key: _State, used: list, n: int, star_q: np.ndarray | None, star_sigma: float,
                      q_pred: np.ndarray, A_oi: np.ndarray, t: float) -> None:
        """Measurement rows of an in-between step of a keyframed window, attached to the key state ``key``.

        The step's attitude is the prediction from the key, ``R_j = C R_key E`` with the ORC change
        ``C = A_oi,j A_oi,keyᵀ`` and ``E = R_keyᵀ Cᵀ R_j⁻`` frozen at the published key estimate and the
        prediction (the rotation integrated from the key's rate, or the gyro). A direction row becomes
        ``MagFactor1`` on the key with direction ``Cᵀ v_o`` and measurement ``E v_b`` (error
        ``E (R_jᵀ v_o − v_b)``: the same norm, so the same robust weight); the star tracker a ``PriorFactorRot3``
        of ``Cᵀ R_m Eᵀ``. σ² grows by ``(tr Q_θθ + τ² tr P_xx)/3``: the process noise from the key (``kf_Q_``)
        and the key's rate (or bias) uncertainty over ``τ = t − t_key``, which the frozen ``E`` leaves out."""
        rows = self.rows_
        R_pred = _tk.dcm_from_quat(q_pred).T
        C = A_oi @ self.key_A_oi_.T
        E = self.key_R_.T @ C.T @ R_pred
        tau = t - key.t
        Q, Pk = self.kf_Q_, self.key_P_
        infl = (Q[0, 0] + Q[1, 1] + Q[2, 2] + tau * tau * (Pk[3, 3] + Pk[4, 4] + Pk[5, 5])) / 3.0
        if not self.pending_:
            self.pending_first_row_ = rows.tail
        for i in range(n):
            nm, v_b, v_o, s = used[i]
            j = rows.append(key.k, nm, 2, math.sqrt(s * s + infl), 1.0, vb=E @ v_b, vo=C.T @ v_o)
            self.pending_.append(self._row_factor(j, key.kx, cache=False))
        if star_q is not None:
            Rm = C.T @ _tk.dcm_from_quat(star_q).T @ E.T
            j = rows.append(key.k, "star", 3, math.sqrt(star_sigma**2 + infl), 1.0, Rm=Rm)
            self.pending_.append(self._row_factor(j, key.kx, cache=False))

    def _publish_between(self, key: _State, meas: Measurements, n_gg: float, A_oi: np.ndarray, g_now: np.ndarray,
                         q_pred: np.ndarray, x_pred: np.ndarray, P_pred: np.ndarray, first_row: int,
                         rejected: list, innovations: dict, S: dict, nis: dict) -> Estimate:
        """The estimate of an in-between step of a keyframed window: the prediction (no update)."""
        self.q_ = q_pred.copy()
        self.x_ = x_pred.copy()
        self.P_ = P_pred.copy()
        self.t_ = float(meas.t_s)
        self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
        self.n_gg_ = n_gg
        self.A_oi_ = A_oi
        self.g_prev_ = g_now
        weights = self._weights(first_row, self.key_R_) if self.robust_ else {}
        extra: dict[str, Any] = {"rejected": tuple(rejected), "model": "gyro" if self.mode_ == 1 else "dynamics",
                                 "keyframe": False}
        if self.mode_ == 1:
            extra["gyro_bias_rad_s"] = self.x_.copy()
        omega = self.x_.copy() if self.mode_ == 0 else g_now - self.x_
        return Estimate(self.q_.copy(), omega, self._common_P(self.P_), innovations, S, nis, weights, extra)

    def _process_factor_gtsam_noise(self, prev: _State, new: _State, Qd: np.ndarray, c: np.ndarray
                                    ) -> gtsam.CustomFactor:
        """The process factor with GTSAM's noise model of ``Q_d`` (unwhitened kernels)."""
        kx0, kv0, kx1, kv1 = prev.kx, prev.kv, new.kx, new.kv
        J, Jinv = self.J_, self.Jinv_
        dyn = self.mode_ == 0

        def error(this: gtsam.CustomFactor, v: gtsam.Values, H: Any) -> np.ndarray:
            R1, x1, R2, x2 = v.atRot3(kx0).matrix(), v.atVector(kv0), v.atRot3(kx1).matrix(), v.atVector(kv1)
            e, H1, H2, H3, H4 = _fk.dyn_factor(R1, x1, R2, x2, c, J, Jinv) if dyn else \
                _fk.gyro_factor(R1, x1, R2, x2, c)
            if H is not None:
                H[0] = H1
                H[1] = H2
                H[2] = H3
                H[3] = H4
            return e

        return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(Qd), [kx0, kv0, kx1, kv1], error)

    @staticmethod
    def _prior_factor(st: _State, q: np.ndarray, x: np.ndarray, P: np.ndarray,
                      sink: FactorGraphEstimator | None = None) -> gtsam.CustomFactor:
        """Joint prior on ``(R, x)`` (``CustomFactor``); with ``sink``, each linearisation leaves its Jacobians
        in ``sink.lin_`` as ``(0, 0, H_R, H_x)`` (the form of :func:`_kernels.newest_marginal`)."""
        R0 = _tk.dcm_from_quat(q).T.copy()
        x0 = np.array(x, dtype=float)
        kx, kv = st.kx, st.kv
        fac = _fk.prior_factor

        def error(this: gtsam.CustomFactor, v: gtsam.Values, H: Any) -> np.ndarray:
            e, H1, H2 = fac(v.atRot3(kx).matrix(), v.atVector(kv), R0, x0)
            if H is not None:
                H[0] = H1
                H[1] = H2
                if sink is not None:
                    sink.lin_ = (_ZERO63, _ZERO63, H1, H2)
            return e

        nm = gtsam.noiseModel.Gaussian.Covariance(P)
        if sink is not None:
            sink.Qd_ = nm.covariance()
        return gtsam.CustomFactor(nm, [kx, kv], error)

    def _estimate_of(self, st: _State) -> tuple[gtsam.Rot3, np.ndarray]:
        """Current ``(R_ob, x)`` of a window state."""
        sm = self.smoother_
        return sm.calculateEstimateRot3(st.kx), sm.calculateEstimateVector(st.kv)

    def _marginal(self, st: _State) -> np.ndarray:
        """Joint marginal covariance (6, 6) of ``(R, x)`` of a window state, right perturbation on R."""
        keys = [st.kx, st.kv]
        if self.solver == "isam2":
            P = self.smoother_.jointMarginalCovariance(keys).fullMatrix()
        else:
            sm = self.smoother_
            P = gtsam.Marginals(sm.getFactors(), sm.calculateEstimate()).jointMarginalCovariance(keys).fullMatrix()
        return 0.5 * (P + P.T)

    def _omega_of(self, st: _State, x: np.ndarray) -> np.ndarray:
        return x.copy() if self.mode_ == 0 else st.gyro - x

    def _common_P(self, P: np.ndarray) -> np.ndarray:
        """Common 6×6 ``[δθ, δω]`` of a marginal: identity in the dynamics form; in the gyro form
        ``δω = −δβ − η_v`` gives ``[[P_θθ, −P_θβ], [−P_βθ, P_ββ + σ_g² I]]`` (as :class:`~estimators.mekf.MEKF`)."""
        if self.mode_ == 0:
            return P.copy()
        P6 = P.copy()
        P6[:3, 3:] *= -1.0
        P6[3:, :3] *= -1.0
        P6[3:, 3:] += np.eye(3) * self.gyro_sigma_rad_s**2
        return P6

    # ------------------------------------------------------------------------------------------ step
    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Estimate:
        """Add step ``k`` (prediction with ``ctrl`` held since the previous step, measurements), update the
        window, publish the newest state."""
        if not hasattr(self, "smoother_"):
            raise RuntimeError("FactorGraphEstimator.step: call reset() first")
        check_controls(meas, ctrl)
        n_gg = gravity_gradient_rate_of(meas)
        first = self.mode_ is None
        if first:
            self._start(meas)
        t = float(meas.t_s)
        dt = t - self.t_
        if dt < 0.0:
            raise ValueError(f"meas.t_s: {meas.t_s} is earlier than the previous step's {self.t_}")
        A_oi = np.ascontiguousarray(meas.A_oi, dtype=float)
        if not math.isfinite(sum(A_oi.ravel().tolist())):  # NaN or ±inf anywhere (|entries| ≤ 1: no overflow)
            raise ValueError("meas.A_oi: must be finite")
        used, rejected = usable_directions(meas)
        g_now = self.g_prev_
        if self.mode_ == 1:
            g = meas.gyro_rad_s
            if g is not None and math.isfinite(g[0]) and math.isfinite(g[1]) and math.isfinite(g[2]):
                g_now = np.array(g, dtype=float)
            else:
                rejected.append("gyro")  # propagate with the last good reading
        star_q = None
        if meas.star_q_bi is not None and meas.star_valid:
            qs = np.asarray(meas.star_q_bi, dtype=float)
            nq = float(qs @ qs)
            if np.all(np.isfinite(qs)) and nq > 0.0:
                if not (meas.star_sigma > 0.0 and math.isfinite(meas.star_sigma)):
                    raise ValueError(f"meas.star_sigma: must be finite and > 0, got {meas.star_sigma!r}")
                star_q = _mk.star_to_q_bo(qs / math.sqrt(nq), A_oi)
            else:
                rejected.append("star")

        isam = self.solver == "isam2"
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        # ---------------------------------------------------------------- prediction, innovations (before adding)
        n = len(used)
        for i in range(n):
            _, v_b, v_o, s = used[i]
            self.Vb_[i] = v_b
            self.Vo_[i] = v_o
            self.sig_[i] = s
        new_state = first or dt > 0.0
        lin = None
        R_new = None
        if new_state:
            if dt > 0.0:
                # the process factor's first linearisation with the prediction, when iSAM2 cannot relinearise
                # anything in this step's update (every step a state; GNC: nor in the previous step's second one)
                cache = not first and isam and not (self.gnc_ and self.gnc_relin_) and not self.exact_next_ and \
                    self.keyframe_s <= dt + 1e-9
                q_pred, x_pred, P_pred, Qd, c, W, ok, lin = self._predict(dt, ctrl, A_oi, g_now, n, cache)
                R_new = self.step_out_[_fk.STEP_R:_fk.STEP_R + 9].reshape((3, 3)).copy()
            else:
                q_pred, x_pred, P_pred = self.q_, self.x_, self.P_
                self._innovations(q_pred, P_pred, n)
            # keyframed window: a step less than keyframe_s after the newest state is an in-between step
            new_state = first or t - self.newest_.t >= float(self.keyframe_s) - 1e-9
        else:  # a second measurement epoch at the same time: the same state
            q_pred, x_pred, P_pred = self.q_, self.x_, self.P_
            self._innovations(q_pred, P_pred, n)
        between = not new_state and self.kf_n_ > 0  # attach the measurements to the key through the prediction
        if new_state:
            st = _State(int(k), t, _symbol("x", k), _symbol("w" if self.mode_ == 0 else "b", k),
                        g_now if self.mode_ == 1 else None)
            if first:
                graph.add(self._prior_factor(st, q_pred, x_pred, P_pred, self))
            elif self.kf_n_ <= 1:
                graph.add(self._process_factor(self.newest_, st, Qd, c, W, ok, lin))
            else:
                graph.add(self._chain_factor(self.newest_, st))
            for f in self.pending_:
                graph.add(f)
            if R_new is None:
                R_new = _tk.dcm_from_quat(q_pred).T.copy()
            # the linearisation point of the new state (iSAM2 keeps the matrix as given)
            self.lin_R_ = R_new
            self.lin_x_ = np.array(x_pred, dtype=float)
            values.insert(st.kx, rot3=gtsam.Rot3(R_new))  # by keyword: pybind11 skips the other overloads
            values.insert(st.kv, vector=self.lin_x_)
            if not isam:
                stamps[st.kx] = t
                stamps[st.kv] = t
            self.window_.append(st)
            self.newest_ = st
        else:
            st = self.newest_
        innovations: dict[str, np.ndarray] = {}
        S: dict[str, np.ndarray] = {}
        nis: dict[str, float] = {}
        if n:  # one copy of each buffer (rows of it per sensor) and the NIS as Python floats
            inn, S3, nis_n = self.innov_[:n].copy(), self.S3_[:n].copy(), self.nis_[:n].tolist()
            for i in range(n):
                nm = used[i][0]
                innovations[nm] = inn[i]
                S[nm] = S3[i]
                nis[nm] = nis_n[i]
        star_sigma = float(meas.star_sigma)
        if star_q is not None:
            q_conj = np.array([-q_pred[0], -q_pred[1], -q_pred[2], q_pred[3]])
            y = _mk.quat_to_rotvec(_tk.quat_product(star_q, q_conj))
            S_st = P_pred[:3, :3] + np.eye(3) * star_sigma**2
            innovations["star"] = y
            S["star"] = S_st
            nis["star"] = float(y @ np.linalg.solve(S_st, y))
        # ---------------------------------------------------------------- measurement factors
        w_new = self._gnc_step(n, star_q is not None, P_pred, star_sigma, innovations.get("star")) if self.gnc_ \
            else None
        rows = self.rows_
        # room for the step's rows first: first_row (and a keyframe's pending first row) stay valid
        shift = rows.reserve(_MAX_ROWS)
        if shift and self.pending_first_row_ >= 0:
            self.pending_first_row_ -= shift
        first_row = rows.tail
        if between:
            self._between_rows(st, used, n, star_q, star_sigma, q_pred, A_oi, t)
        # the step's own factors, for the marginal recursion's information when no kernel computes it
        meas_graph = gtsam.NonlinearFactorGraph() if isam and not between and self.info_loss_ is None else None
        for i in range(0 if between else n):
            nm, v_b, v_o, s = used[i]
            w = 1.0 if w_new is None else float(w_new[i])
            rows.append(st.k, nm, 2, s, w, vb=v_b, vo=v_o)
            if w >= W_MIN:
                f = self._direction_factor(st.kx, v_b, v_o, s, w)
                graph.add(f)
                if meas_graph is not None:
                    meas_graph.add(f)
        if star_q is not None and not between:
            w = 1.0 if w_new is None else float(w_new[n])
            j = rows.append(st.k, "star", 3, star_sigma, w, Rm=_tk.dcm_from_quat(star_q).T.copy())
            if w >= W_MIN:
                f = self._row_factor(j, st.kx)
                graph.add(f)
                if meas_graph is not None:
                    meas_graph.add(f)
        if between:  # no update: publish the prediction (the measurements enter at the next keyframe)
            return self._publish_between(st, meas, n_gg, A_oi, g_now, q_pred, x_pred, P_pred, first_row,
                                         rejected, innovations, S, nis)
        # ---------------------------------------------------------------- update
        cutoff = t - float(self.lag_s)
        smoothed: list[tuple[int, np.ndarray, np.ndarray, np.ndarray | None]] = []
        sm = self.smoother_
        if isam:
            slot_row = first_row
            if self.pending_ or self.kf_n_ > 1:  # the in-between rows are in the graph after the process factor
                slot_row = self.pending_first_row_ if self.pending_ else first_row
                self.exact_now_ = True  # no marginal recursion across a keyframe
            R_k, x_k, P_k = self._update_isam2(graph, values, meas_graph, st, new_state, slot_row, cutoff,
                                               smoothed)
            if self.exact_now_:
                self.pending_ = []
                self.pending_first_row_ = -1
                self.kf_n_ = 0
                self.kf_Q_ = np.zeros((6, 6))
                self.exact_now_ = False
            elif self.kf_n_:
                self.kf_n_ = 0
                self.kf_Q_ = np.zeros((6, 6))
        else:
            while self.window_ and self.window_[0].t < cutoff:
                smoothed.append(self._smoothed(self.window_.popleft()))
            rows.drop_before(self.window_[0].k)
            sm.update(graph, values, stamps)
            R_k, x_k = self._estimate_of(st)
            P_k = self._marginal(st)
        # ---------------------------------------------------------------- publish
        self.q_ = _q_of_R(R_k)
        self.x_ = np.ascontiguousarray(x_k)
        self.P_ = P_k
        self.key_R_ = R_k.matrix()  # (3, 3) R_ob
        self.key_P_ = P_k
        self.key_A_oi_ = A_oi
        self.t_ = t
        self.B_o_ = np.array(meas.mag_ref_o_T, dtype=float)
        self.n_gg_ = n_gg
        self.A_oi_ = A_oi
        self.g_prev_ = g_now
        weights: dict[str, float] = {}
        if self.robust_:
            weights = self._weights(first_row, self.key_R_)
        extra: dict[str, Any] = {"rejected": tuple(rejected), "model": "gyro" if self.mode_ == 1 else "dynamics"}
        if smoothed:
            extra["smoothed"] = smoothed[-1]
            if len(smoothed) > 1:
                extra["smoothed_all"] = smoothed
        if self.mode_ == 1:
            extra["gyro_bias_rad_s"] = x_k.copy()
        return Estimate(self.q_.copy(), self._omega_of(st, x_k), self._common_P(P_k), innovations, S, nis,
                        weights, extra)

    # ------------------------------------------------------------------------------------------ factors
    def _row_factor(self, i: int, kx: int, cache: bool = True) -> Any:
        """The GTSAM factor of measurement row ``i`` on the attitude key ``kx``: a direction row as
        ``MagFactor1`` (error ``R_obᵀ v_o − v_b``, the chordal residual, which grows up to 180° where
        ``AttitudeFactorRot3``'s tangent error returns to zero), or the star tracker's ``PriorFactorRot3``;
        GNC rows with σ/√w; ``cache`` False: a new noise model (the in-between rows of a keyframed window, each
        with its own σ)."""
        rows = self.rows_
        dof = int(rows.dof[i])
        s = float(rows.sig[i])
        if dof == 2:
            return self._direction_factor(kx, rows.vb[i], rows.vo[i], s, float(rows.w[i]), cache)
        if self.gnc_:
            nm = self._gnc_noise(dof, s, float(rows.w[i]))
        else:
            nm = self._noise(s, dof) if cache else noise_model(s, dof, self.mest_[dof])
        return gtsam.PriorFactorRot3(kx, gtsam.Rot3(rows.Rm[i]), nm)

    def _direction_factor(self, kx: int, v_b: np.ndarray, v_o: np.ndarray, s: float, w: float,
                          cache: bool = True) -> Any:
        """``MagFactor1`` of a direction measurement (unit ``v_b`` (3,) body, unit ``v_o`` (3,) ORC, σ ``s``) on
        the attitude key ``kx``: the chordal error ``R_obᵀ v_o − v_b`` (3 rows, full sphere; docs/factor_graph.md
        "Direction factor"), σ/√w with GNC weight ``w``; ``cache`` False: a new noise model (see
        :meth:`_row_factor`)."""
        if self.gnc_:
            nm = self._gnc_noise(3, s, w)
        elif not cache:
            nm = direction_noise_model(s, self.mest_[2])
        else:
            nm = self.noise_.get(s)
            if nm is None:
                nm = direction_noise_model(s, self.mest_[2])
                self.noise_[s] = nm
        return gtsam.MagFactor1(kx, v_b, 1.0, gtsam.Unit3(v_o), _ZERO3, nm)

    def _weights(self, first_row: int, R: np.ndarray) -> dict[str, float]:
        """Robust weight of each measurement factor of the newest state (rows ``first_row …``) at ``R``."""
        rows = self.rows_
        if self.gnc_:
            return {rows.name(i): float(rows.w[i]) for i in range(first_row, rows.tail)}
        if self.info_loss_ is not None:  # the weight in the kernel (estimators._kernels.robust_weight)
            Rw, kw = self.Rw1_, self.kw1_
            Rw[0] = R
            kw[0] = rows.k[first_row]
            _fk.residual_weights(Rw, kw, rows.k, rows.dof, rows.vb, rows.vo, rows.Rm, rows.sig, first_row,
                                 rows.tail, self.info_loss_, self.info_k_[0], self.info_k_[1], rows.r, rows.w_new)
            return dict(zip(rows.names[first_row:rows.tail], rows.w_new[first_row:rows.tail].tolist(), strict=True))
        Rw = R.reshape((1, 3, 3))
        kw = rows.k[first_row:first_row + 1].copy()
        _fk.residual_norms(Rw, kw, rows.k, rows.dof, rows.vb, rows.vo, rows.Rm, rows.sig, first_row, rows.tail,
                           rows.r)
        return {rows.name(i): float(self.mest_[int(rows.dof[i])].weight(float(rows.r[i])))
                for i in range(first_row, rows.tail)}

    # ------------------------------------------------------------------------------------------ GNC
    def _gnc_noise(self, dof: int, s: float, w: float) -> Any:
        """Isotropic noise model ``σ/√w`` (``dof`` rows) of a GNC measurement factor; the one of weight 1 (most
        factors) is made once per ``(dof, σ)`` and shared (a model is immutable), fractional weights each get
        their own."""
        if w != 1.0:
            return gtsam.noiseModel.Isotropic.Sigma(dof, s / math.sqrt(w))
        return self._noise(s, dof)  # GNC has no GTSAM M-estimator: the cached isotropic model

    def _gnc_step(self, n: int, star: bool, P_pred: np.ndarray, star_sigma: float,
                  star_innov: np.ndarray | None) -> np.ndarray:
        """GNC weights of the step's measurements on the newest state (see the module docstring): the problem
        assembled and solved in one compiled call (:func:`~estimators.factor_graph._kernels.gnc_step_weights`)."""
        if n + (1 if star else 0) == 0:
            return np.ones(0)
        w, ok = _fk.gnc_step_weights(P_pred, self.Y_, self.H_, self.sig_, n, star,
                                     star_innov if star else _ZERO3, star_sigma**2 if star else 0.0,
                                     self.gamma_**2, self.surrogate_, float(self.gnc_mu_step), self.gnc_max_iter,
                                     float(self.gnc_weight_tol))
        if not ok:
            raise ValueError("P (predicted attitude covariance): not positive definite, the GNC step cannot "
                             "weigh the measurements")
        return w

    def _gnc_window(self) -> tuple[gtsam.NonlinearFactorGraph, list[int], list[int]]:
        """Re-weight every measurement factor of the window at the smoothed estimate with the final GNC cost
        (μ = 1): returns the factors whose weight moved by more than ``gnc_weight_tol`` re-made with the new
        weight, the slots of the factors they replace, and their rows (all go into the next iSAM2 update).

        The smoothed attitudes are iSAM2's linearisation point (kept here, :meth:`_gnc_theta`) retracted by its
        delta (one ``getDelta`` read), with the residual norms and the weights in the same compiled call
        (:func:`~estimators.factor_graph._kernels.gnc_window_weights`) instead of one ``calculateEstimateRot3``
        per state."""
        rows = self.rows_
        graph = gtsam.NonlinearFactorGraph()
        if rows.tail == rows.head:
            return graph, [], []
        nw = self._gnc_theta()
        delta = self.smoother_.getDelta().vector(self.gnc_keys_)
        self.gnc_delta_ = delta  # kept for _gnc_relinearisable, with the states it belongs to
        self.gnc_delta_k_ = self.gnc_kl_[:]
        self.gnc_delta_ok_ = True
        n_changed = _fk.gnc_window_weights(self.gnc_R_, self.gnc_k_, self.gnc_h_, nw, delta, rows.k, rows.dof,
                                           rows.vb, rows.vo,
                                           rows.Rm, rows.sig, rows.w, rows.head, rows.tail, self.gamma_**2,
                                           self.surrogate_, float(self.gnc_weight_tol), self.Rwin_, rows.r,
                                           rows.w_new)
        if _CHECK_GNC_WINDOW:
            self._gnc_check_window(nw)
        if n_changed == 0:
            return graph, [], []
        remove: list[int] = []
        changed: list[int] = []
        tol = float(self.gnc_weight_tol)
        for i in range(rows.head, rows.tail):
            w = float(rows.w_new[i])
            if abs(w - rows.w[i]) <= tol:
                continue
            if rows.slot[i] >= 0:
                remove.append(int(rows.slot[i]))
            rows.w[i] = w
            rows.slot[i] = -1
            if w >= W_MIN:
                graph.add(self._row_factor(i, _symbol("x", int(rows.k[i]))))
                changed.append(i)
        return graph, remove, changed

    def _gnc_theta(self) -> int:
        """iSAM2's linearisation point ``R_ob`` of every window state, carried from step to step in
        ``gnc_R_[gnc_h_:]`` (oldest first; step indices in ``gnc_k_`` and ``gnc_kl_``, attitude keys in
        ``gnc_keys_``): a state enters with the value it was inserted with (``lin_R_``; iSAM2 does not relinearise a
        variable in the update that adds it) and leaves with the window; after an update that may have
        relinearised (the delta had reached ``relinearize_threshold``, see :meth:`_update_isam2`) the states it
        may have relinearised (``gnc_refresh_``, :meth:`_gnc_relinearisable`), or all of them when that is not
        known (``gnc_stale_``), are read back from ``getLinearizationPoint``. Returns the number of window
        states."""
        win = self.window_
        nw = len(win)
        if getattr(self, "gnc_sm_", None) is not self.smoother_ or self.gnc_R_.shape[0] < 2 * nw:
            cap = max(64, 4 * nw)
            self.gnc_sm_ = self.smoother_  # a reset() makes a new smoother: start again
            self.gnc_R_ = np.zeros((cap, 3, 3))
            self.gnc_k_ = np.zeros(cap, dtype=np.int64)
            self.gnc_h_ = 0
            self.gnc_kl_: list[int] = []
            self.gnc_keys_: list[int] = []
            self.gnc_refresh_: set[int] = set()
            self.gnc_stale_ = True
            if self.Rwin_.shape[0] < cap:
                self.Rwin_ = np.zeros((cap, 3, 3))
        kl = self.gnc_kl_
        if not self.gnc_stale_:
            m = len(kl)
            j = 0
            k0 = win[0].k
            while j < m and kl[j] < k0:  # states that left the window
                j += 1
            if j:
                del kl[:j]
                del self.gnc_keys_[:j]
                self.gnc_h_ += j
                m -= j
            newest = win[-1]
            if m == nw - 1 and (m == 0 or kl[-1] < newest.k):
                h = self.gnc_h_
                if h + m >= self.gnc_R_.shape[0]:  # back to the start of the buffer
                    self.gnc_R_[:m] = self.gnc_R_[h:h + m]
                    self.gnc_k_[:m] = self.gnc_k_[h:h + m]
                    h = self.gnc_h_ = 0
                self.gnc_R_[h + m] = self.lin_R_
                self.gnc_k_[h + m] = newest.k
                kl.append(newest.k)
                self.gnc_keys_.append(newest.kx)
                m += 1
            self.gnc_stale_ = m != nw or kl[0] != k0 or kl[-1] != newest.k
        if self.gnc_stale_:
            theta = self.smoother_.getLinearizationPoint()
            kl.clear()
            self.gnc_keys_.clear()
            self.gnc_h_ = 0
            for i, st in enumerate(win):
                self.gnc_R_[i] = theta.atRot3(st.kx).matrix()
                self.gnc_k_[i] = st.k
                kl.append(st.k)
                self.gnc_keys_.append(st.kx)
            self.gnc_stale_ = False
        elif self.gnc_refresh_:
            theta = self.smoother_.getLinearizationPoint()
            h = self.gnc_h_
            for i, k in enumerate(kl):
                if k in self.gnc_refresh_:
                    self.gnc_R_[h + i] = theta.atRot3(self.gnc_keys_[i]).matrix()
        self.gnc_refresh_.clear()
        return nw

    def _gnc_relinearisable(self) -> None:
        """Mark what an iSAM2 update about to run (or just run) may relinearise, for :meth:`_gnc_theta`. iSAM2
        relinearises a variable only where its delta's ∞-norm reaches ``relinearize_threshold`` (at the delta of
        the update's start): while the delta the window pass read last is still iSAM2's (no update since), the
        states whose attitude delta reached half the threshold are re-read (a margin, not needed by the rule);
        otherwise every state."""
        if not self.gnc_delta_ok_:
            self.gnc_stale_ = True
            return
        big = np.flatnonzero(np.abs(self.gnc_delta_).reshape((-1, 3)).max(axis=1)
                             >= 0.5 * float(self.relinearize_threshold))
        self.gnc_refresh_.update(self.gnc_delta_k_[i] for i in big)

    def _gnc_check_window(self, nw: int) -> None:
        """``AssertionError`` unless the carried linearisation point equals iSAM2's bit for bit and the smoothed
        attitudes of :meth:`_gnc_window` equal ``calculateEstimateRot3`` to round-off (1e-14: two evaluations of
        ``R_lin Exp(δ)`` with |δ| ≪ 1; the residual norms then agree to ~1e-14 σ⁻¹·σ)."""
        sm = self.smoother_
        theta = sm.getLinearizationPoint()
        h = self.gnc_h_
        for i, st in enumerate(self.window_):
            assert self.gnc_k_[h + i] == st.k == self.gnc_kl_[i] and self.gnc_keys_[i] == st.kx, (i, st.k)
            assert np.array_equal(self.gnc_R_[h + i], theta.atRot3(st.kx).matrix()), ("theta", st.k)
            err = np.abs(self.Rwin_[i] - sm.calculateEstimateRot3(st.kx).matrix()).max()
            assert err < 1e-14, ("estimate", st.k, err)
        assert nw == len(self.window_)

    def _smoothed(self, old: _State) -> tuple[int, np.ndarray, np.ndarray, np.ndarray | None]:
        """``(k, q_bo, ω_bi_b, P or None)`` of a state about to be marginalised (its last estimate)."""
        R, x = self._estimate_of(old)
        P = self._common_P(self._marginal(old)) if self.smoothed_covariance else None
        return old.k, _q_of_R(R), self._omega_of(old, x), P

    # ------------------------------------------------------------------------------------------ offline
    def window_estimates(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Current (smoothed) estimates ``(k, q_bo (4,), ω_bi_b (3,))`` of every state in the window, oldest
        first — with the ``extra["smoothed"]`` of the steps run, the smoothed track of a whole run."""
        out = []
        for st in self.window_:
            R, x = self._estimate_of(st)
            out.append((st.k, _q_of_R(R), self._omega_of(st, x)))
        return out

    def window_information(self) -> tuple[np.ndarray, np.ndarray, dict[str, list[tuple[int, int, np.ndarray,
                                                                                    np.ndarray]]], np.ndarray]:
        """The window's linear system as iSAM2 solves it (iSAM2 solver; computed on call only).

        Every factor the smoother holds (the marginalised prior of the states that left the window, the process
        factors, the measurement factors, robust ones reweighted) is linearised at iSAM2's linearisation point
        θ_lin, ``½‖A δ − b‖²`` (the marginalised prior is a Gaussian on the delta from θ_lin: it has no
        linearisation point of its own, so θ_lin is the point where the system is consistent); returns
        ``(Λ, η)`` = ``(AᵀA, Aᵀb)`` (n, n), (n,) over the window's states oldest first, 6 per state (``δθ``
        (rad) then ``δω`` (rad/s) or ``δβ``; the newest state is the last 6; ``Λ⁻¹η`` is iSAM2's delta, the
        estimate is ``θ_lin ⊕ Λ⁻¹η``) and, per sensor, its measurement factors in the window as
        ``(k, offset, A (3, 3), b (3,))``: step index, index of the state's ``δθ`` in ``Λ``, the whitened
        Jacobian on ``δθ`` and right-hand side; last, the information (n, n) of the marginalised prior alone.
        Used by :mod:`fdir.window_separation`.
        """
        if self.solver != "isam2":
            raise ValueError(f"solver: window_information needs 'isam2', got {self.solver!r}")
        sm = self.smoother_
        lin = self.lin_
        held = sm.getFactorsUnsafe()
        gfg = held.linearize(sm.getLinearizationPoint())
        self.lin_ = lin  # the process factors' callbacks record their Jacobians there (the recursion's input)
        order = gtsam.Ordering()
        at: dict[int, int] = {}
        for i, st in enumerate(self.window_):
            order.push_back(st.kx)
            order.push_back(st.kv)
            at[st.kx] = 6 * i
            at[st.kv] = 6 * i + 3
        Lam, eta = gfg.hessian(order)
        prior = np.zeros_like(Lam)
        marg = gtsam.GaussianFactorGraph()
        keys: set[int] = set()
        for i in range(held.size()):
            if isinstance(held.at(i), gtsam.LinearContainerFactor):
                marg.push_back(gfg.at(i))
                keys.update(gfg.at(i).keys())
        if keys:
            idx = np.concatenate([np.arange(at[k], at[k] + 3) for k in sorted(keys, key=at.__getitem__)])
            prior[np.ix_(idx, idx)] = marg.hessian(order)[0]
        factors: dict[str, list[tuple[int, int, np.ndarray, np.ndarray]]] = {}
        rows = self.rows_
        for i in range(rows.head, rows.tail):
            if rows.slot[i] >= 0:
                f = gfg.at(int(rows.slot[i]))
                A, b = f.jacobian()
                factors.setdefault(rows.names[i], []).append((int(rows.k[i]), at[f.keys()[0]], A, b))
        return Lam, eta, factors, prior

    def n_factors(self) -> int:
        """Number of factor slots held by the smoother (bounded when ``findUnusedFactorSlots`` reuses them)."""
        sm = self.smoother_
        return int(sm.getFactorsUnsafe().size() if self.solver == "isam2" else sm.getFactors().size())
