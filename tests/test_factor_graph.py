"""GTSAM sliding-window factor graph: factors, conventions, accuracy, consistency, robustness, memory, bad input.

Short runs (300–2000 s of the thesis preset) keep the file under ~60 s on 2 cores; telemetry is simulated
once per module.
"""

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

import anomalies
from estimators import _kernels as mk
from estimators.factor_graph import FACTOR_GRAPH_CONFIGS, FactorGraphEstimator
from estimators.factor_graph import _kernels as fk
from estimators.factor_graph import estimator as fge
from estimators.factor_graph.offline import smoothed_run
from estimators.factor_graph.robust import DEFAULT_THRESHOLD, m_estimator
from estimators.mekf import MEKF
from estimators.rot3 import quat_to_rot3, rot3_to_quat
from estimators.run import run
from studies.nees_vs_seeds import scenario_of
from testbed.attitude import attitude_error, quat_mul, quat_normalize, quat_to_dcm, rotvec_to_quat
from testbed.environment import precompute
from testbed.interfaces import Controls
from testbed.metrics import anees, attitude_error_deg, nees, nees_band_fraction, summary
from testbed.replay import initial_estimate
from testbed.scenario import Scenario
from testbed.simulator import simulate

# Central differences with step EPS on the manifold: truncation ~EPS²·|f'''| ≈ 1e-12, round-off
# ~1e-16·|f|/EPS ≈ 1e-10 for |f| ≲ 1: Jacobian entries (order 1) must agree to JAC_TOL.
EPS = 1e-6
JAC_TOL = 1e-7
CONVERGED_S = 100  # the 5° initial error is gone after ~60 s; judge accuracy after this
CONSISTENCY_FROM_S = 600.0  # and consistency after the rate covariance's transient (as the MEKF's tests)


def scenario(duration_s: float, seed: int = 0, **sensor_changes) -> Scenario:
    s = Scenario(seed=seed)
    s = s.replace(time=dataclasses.replace(s.time, duration_s=duration_s))
    if sensor_changes:
        s = s.replace(sensors=dataclasses.replace(s.sensors, **sensor_changes))
    return s


@pytest.fixture(scope="module")
def nominal_tel():
    return simulate(scenario(900.0))


@pytest.fixture(scope="module")
def spikes_tel():
    return simulate(scenario(600.0), anomalies=[anomalies.make("spikes", target="sun_fine",
                                                                event_probability=0.1, angle_deg=30.0)])


def random_rot(rng, scale=1.0):
    q = quat_normalize(rng.standard_normal(4))
    return quat_to_dcm(q).T.copy() if scale == 1.0 else fk.so3_exp(rng.standard_normal(3) * scale)


def numeric_jacobian(f, x0, kind):
    """Central-difference Jacobian of ``f`` at ``x0``: right perturbation ``R Exp(δ)`` for rotations."""
    cols = []
    for i in range(3):
        d = np.zeros(3)
        d[i] = EPS
        if kind == "R":
            xp, xm = x0 @ fk.so3_exp(d), x0 @ fk.so3_exp(-d)
        else:
            xp, xm = x0 + d, x0 - d
        cols.append((f(xp) - f(xm)) / (2.0 * EPS))
    return np.array(cols).T


# ----------------------------------------------------------------------------------- conventions
def test_fast_rot3_conversion_is_rot3_module():
    """The compiled conversions of the hot path equal estimators.rot3's (R_ob = A_boᵀ, q4 ≥ 0)."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = quat_normalize(rng.standard_normal(4))
        R = quat_to_rot3(q)
        # the new state's inserted R_ob: the prediction kernel's A(q)ᵀ (STEP_R), kept as given by gtsam.Rot3
        assert np.allclose(gtsam.Rot3(fk._dcm(q).T.copy()).matrix(), R.matrix(), atol=1e-15)
        assert np.allclose(fge._q_of_M(R.matrix()), rot3_to_quat(R), atol=1e-15)
        assert np.allclose(fge._q_of_R(R), rot3_to_quat(R), atol=1e-15)


def test_rot3_right_perturbation_is_body_frame_dtheta():
    """R_true = R_est Exp(δ) ⇔ q_true = δq(δθ) ⊗ q_est with δθ = δ, GTSAM's retract and local coordinates too."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        q_est = quat_normalize(rng.standard_normal(4))
        d = rng.standard_normal(3) * 0.05
        R_est = quat_to_rot3(q_est)
        q_true = quat_mul(rotvec_to_quat(d), q_est)
        assert np.allclose(quat_to_rot3(q_true).matrix(), R_est.matrix() @ fk.so3_exp(d), atol=1e-14)
        assert np.allclose(attitude_error(q_true, q_est), d, atol=1e-14)
        # first order (GTSAM's chart may be Cayley): agreement to |d|³
        assert np.allclose(R_est.localCoordinates(quat_to_rot3(q_true)), d, atol=1e-4)
        assert np.allclose(attitude_error(rot3_to_quat(R_est.retract(d)), q_est), d, atol=1e-4)


def test_marginal_covariance_is_in_the_common_convention():
    """A prior of covariance Σ on (R, ω) gives back Σ as iSAM2's joint marginal, blocks in [δθ, δω] order."""
    rng = np.random.default_rng(2)
    L = rng.standard_normal((6, 6)) * 0.01
    Sigma = L @ L.T + np.eye(6) * 1e-6
    q = quat_normalize(rng.standard_normal(4))
    st = fge._State(0, 0.0, gtsam.symbol("x", 0), gtsam.symbol("w", 0), None)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(FactorGraphEstimator._prior_factor(st, q, np.zeros(3), Sigma))
    values = gtsam.Values()
    values.insert(st.kx, quat_to_rot3(q))
    values.insert(st.kv, np.zeros(3))
    isam = gtsam.ISAM2()
    isam.update(graph, values)
    P = isam.jointMarginalCovariance([st.kx, st.kv]).fullMatrix()
    assert np.allclose(P, Sigma, rtol=1e-9, atol=1e-15)


def test_direction_factor_is_the_estimators():
    """The estimator's direction factor is gtsam.MagFactor1 on R_ob (error A v_o − v_b, 3 rows, full sphere;
    its formula, Jacobian and antipode are checked in tests/test_estimators_direction.py)."""
    est = FactorGraphEstimator()
    est.reset(0.0, np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.eye(6) * 1e-4)
    rows = est.rows_
    j = rows.append(0, "mag", 2, 1e-3, 1.0, vb=np.array([0.0, 0.0, 1.0]), vo=np.array([0.0, 0.0, -1.0]))
    f = est._row_factor(j, 1)
    assert isinstance(f, gtsam.MagFactor1)
    values = gtsam.Values()
    values.insert(1, gtsam.Rot3())
    # identity attitude, measured = −reference: the antipode, error −2 e_z (tangent factor: 0)
    np.testing.assert_allclose(f.unwhitenedError(values), [0.0, 0.0, -2.0], atol=1e-15)


# ----------------------------------------------------------------------------------- process factors
@pytest.fixture(scope="module")
def dyn_case():
    rng = np.random.default_rng(4)
    J = np.array([[0.4, 0.01, -0.02], [0.01, 0.45, 0.005], [-0.02, 0.005, 0.3]])
    A0 = quat_to_dcm(quat_normalize(rng.standard_normal(4)))
    A1 = fk.so3_exp(np.array([0.0, -1.1e-3, 0.0])).T @ A0  # ORC turned by the orbit rate over 1 s
    # rates, torques and momenta of the size of the thesis preset, larger to exercise every term
    c = fk.dyn_constants(1.0, 1.1e-3, rng.standard_normal(3) * 0.1, rng.standard_normal(3) * 3e-5,
                         rng.standard_normal(3) * 1e-4, rng.standard_normal(3) * 0.02, 2, A0, A1)
    return J, np.linalg.inv(J), c, A0, A1, rng


@pytest.mark.parametrize("backend", ["numba", "python"])
def test_dynamics_process_factor_jacobians(dyn_case, backend):
    J, Jinv, c, _, _, rng = dyn_case
    K = fk.backend(backend)
    R1 = random_rot(rng)
    w1 = rng.standard_normal(3) * 0.02
    R_pred, w_pred, _ = K.dyn_predict(R1, w1, c, J, Jinv)
    R2 = R_pred @ fk.so3_exp(rng.standard_normal(3) * 1e-3)
    w2 = w_pred + rng.standard_normal(3) * 1e-4
    e, H1, H2, H3, H4 = K.dyn_factor(R1, w1, R2, w2, c, J, Jinv)
    args = {"R1": R1, "w1": w1, "R2": R2, "w2": w2}
    for H, name, kind in ((H1, "R1", "R"), (H2, "w1", "w"), (H3, "R2", "R"), (H4, "w2", "w")):
        def f(x, name=name):
            a = dict(args, **{name: x})
            return K.dyn_factor(a["R1"], a["w1"], a["R2"], a["w2"], c, J, Jinv)[0]
        assert np.abs(H - numeric_jacobian(f, args[name], kind)).max() < JAC_TOL, name
    if backend == "python":  # the two backends run the same source
        e_nb = fk.dyn_factor(R1, w1, R2, w2, c, J, Jinv)[0]
        assert np.allclose(e, e_nb, rtol=0, atol=1e-15)


def test_gyro_process_factor_and_prior_jacobians(dyn_case):
    _, _, _, A0, A1, rng = dyn_case
    c = fk.gyro_constants(1.0, rng.standard_normal(3) * 0.01, rng.standard_normal(3) * 0.01, A0, A1)
    R1 = random_rot(rng)
    b1 = rng.standard_normal(3) * 1e-3
    R_pred, _, _ = fk.gyro_predict(R1, b1, c)
    R2 = R_pred @ fk.so3_exp(rng.standard_normal(3) * 1e-3)
    b2 = b1 + rng.standard_normal(3) * 1e-5
    _, H1, H2, H3, H4 = fk.gyro_factor(R1, b1, R2, b2, c)
    args = {"R1": R1, "b1": b1, "R2": R2, "b2": b2}
    for H, name, kind in ((H1, "R1", "R"), (H2, "b1", "w"), (H3, "R2", "R"), (H4, "b2", "w")):
        def f(x, name=name):
            a = dict(args, **{name: x})
            return fk.gyro_factor(a["R1"], a["b1"], a["R2"], a["b2"], c)[0]
        assert np.abs(H - numeric_jacobian(f, args[name], kind)).max() < JAC_TOL, name
    R0 = random_rot(rng)
    x0 = rng.standard_normal(3)
    R = R0 @ fk.so3_exp(rng.standard_normal(3) * 0.1)
    x = x0 + rng.standard_normal(3)
    _, P1, P2 = fk.prior_factor(R, x, R0, x0)
    assert np.abs(P1 - numeric_jacobian(lambda y: fk.prior_factor(y, x, R0, x0)[0], R, "R")).max() < JAC_TOL
    assert np.abs(P2 - numeric_jacobian(lambda y: fk.prior_factor(R, y, R0, x0)[0], x, "w")).max() < JAC_TOL


def test_process_model_is_the_mekfs(dyn_case):
    """The factor's prediction is the MEKF's time update (inertial kinematics, RK4, step-mean gravity gradient),
    to round-off."""
    J, Jinv, c, A0, A1, rng = dyn_case
    q = quat_normalize(rng.standard_normal(4))
    w = rng.standard_normal(3) * 0.02
    R_pred, w_pred, Phi = fk.dyn_predict(quat_to_dcm(q).T.copy(), w, c, J, Jinv)
    q_mk, w_mk = mk.propagate_state(q, w, c[0], J, Jinv, c[2:5].copy(), c[5:8].copy(), c[8:11].copy(),
                                    c[11:14].copy(), c[1], np.zeros(3), int(c[14]), mk.KIN_INERTIAL_GG_MEAN, A0, A1)
    assert np.allclose(fge._q_of_M(R_pred), q_mk, atol=1e-15)
    assert np.allclose(w_pred, w_mk, atol=1e-18)
    # Φ of the discrete map agrees with the MEKF's I + F dt + F² dt²/2 to first order: they differ at
    # O((‖F'‖ dt)²), F' = F without the kinematic identity block (the MEKF's F is the continuous model's at
    # the step start, the factor's Φ the exact derivative of the discrete map)
    F = mk.mekf_F(q, w, c[11:14].copy(), c[2:5].copy(), c[5:8].copy(), c[1], J, Jinv)
    F_dyn = F - np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 6))]])
    second_order = (np.abs(F_dyn).sum(axis=1).max() * c[0]) ** 2
    assert np.abs(Phi - mk.taylor_phi(F, c[0])).max() < second_order
    gp, gn, beta = rng.standard_normal(3) * 0.01, rng.standard_normal(3) * 0.01, rng.standard_normal(3) * 1e-3
    Rg, _, _ = fk.gyro_predict(quat_to_dcm(q).T.copy(), beta, fk.gyro_constants(1.0, gp, gn, A0, A1))
    qg, _ = mk.mekf_propagate_gyro(q, beta, np.zeros((6, 6)), 1.0, gp, gn, 1e-4, 1e-6, A0, A1)
    assert np.allclose(fge._q_of_M(Rg), qg, atol=1e-15)


def test_rk4_tangent_linear_model(dyn_case):
    J, Jinv, _, _, _, rng = dyn_case
    w0, h0, N_w, tau = (rng.standard_normal(3) * s for s in (0.05, 0.02, 1e-3, 1e-3))
    w1, Dw, Dt = fk.rk4_omega_tlm(w0, h0, N_w, tau, J, Jinv, 1.0, 3)
    assert np.array_equal(w1, mk.rk4_omega(w0, h0, N_w, tau, J, Jinv, 1.0, 3))
    num_w = numeric_jacobian(lambda x: mk.rk4_omega(x, h0, N_w, tau, J, Jinv, 1.0, 3), w0, "w")
    num_t = numeric_jacobian(lambda x: mk.rk4_omega(w0, h0, N_w, x, J, Jinv, 1.0, 3), tau, "w")
    assert np.abs(Dw - num_w).max() < JAC_TOL
    assert np.abs(Dt - num_t).max() < JAC_TOL


# ----------------------------------------------------------------------------------- robust pieces
def test_robust_weights_are_normalised_and_per_dof():
    """Every loss has weight 1 at zero residual; the GTSAM threshold is γ√m (Φ = γ²m for DCS)."""
    for loss, gamma in DEFAULT_THRESHOLD.items():
        for dof in (2, 3):
            me = m_estimator(loss, gamma, dof)
            assert me.weight(0.0) == pytest.approx(1.0)
            assert me.weight(1e3) < 0.01
    k = 1.345 * math.sqrt(2.0)
    assert m_estimator("huber", 1.345, 2).weight(2.0 * k) == pytest.approx(0.5)
    assert fk.gnc_final_weight(3.0**2, 2.0**2 * 2, fk.GNC_GM) == pytest.approx(
        m_estimator("gm", 2.0, 2).weight(3.0))


@pytest.mark.parametrize("loss", ["none", "huber", "cauchy", "tukey", "gnc"])
def test_measurement_information_kernel_is_gtsams_hessian(loss):
    """:func:`_kernels.measurement_information` (the marginal recursion's Λ) equals GTSAM's own Hessian of the
    same factors — ``MagFactor1`` direction rows and a ``PriorFactorRot3`` star row, with the estimator's
    noise models (robust, or σ/√w for GNC) — linearised at the same attitude, to 1e-12 relative: both compute
    ``Σ ρ_w AᵀA/σ²`` from the same residuals, so only round-off (~1e-16 per term) separates them. Residuals
    from inliers to 40° outliers put every robust weight branch in play (1, < 1, and Tukey's 0); a row of
    weight below W_MIN and rows outside ``head … tail−1`` must be left out."""
    rng = np.random.default_rng(21)
    est = FactorGraphEstimator(loss=loss)
    est._validate()
    est.noise_ = {}  # the noise-model cache reset() makes
    R = gtsam.Rot3.Expmap(rng.standard_normal(3)).matrix()
    m = 8
    dof = np.full(m, 2)
    dof[5] = 3
    vo = rng.standard_normal((m, 3))
    vo /= np.linalg.norm(vo, axis=1)[:, None]
    ang = np.array([1e-4, 2e-3, 0.02, 0.7, 1e-3, 4e-3, 0.01, 0.05])  # rad off the model
    axes = rng.standard_normal((m, 3))
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    vb = np.array([gtsam.Rot3.Expmap(a * axes[i]).matrix() @ R.T @ vo[i] for i, a in enumerate(ang)])
    Rm = np.zeros((m, 3, 3))
    Rm[5] = R @ gtsam.Rot3.Expmap(np.array([3e-3, -2e-3, 1e-3])).matrix().T
    sig = np.array([1e-3, 2e-3, 5e-3, 1e-2, 1e-3, 1e-3, 3e-3, 1e-3])
    w = np.ones(m) if loss != "gnc" else np.array([1.0, 0.4, 0.9, 1e-3, 1.0, 0.7, 1e-9, 1.0])
    head, tail = 1, 7  # rows 0 and 7 belong to other states
    rows = est.rows_ = fge._Rows()
    for i in range(m):
        rows.append(0, f"s{i}", int(dof[i]), float(sig[i]), float(w[i]), vb=vb[i], vo=vo[i], Rm=Rm[i])
    graph = gtsam.NonlinearFactorGraph()
    for i in range(head, tail):
        if w[i] >= fge.W_MIN:
            graph.add(est._row_factor(i, 1))
    values = gtsam.Values()
    values.insert(1, gtsam.Rot3(R))
    ref = graph.linearize(values).hessian()[0]
    Lam = np.full((6, 6), np.nan)
    fk.measurement_information(R, rows.dof, rows.vb, rows.vo, rows.Rm, rows.sig, rows.w, head, tail, fge.W_MIN,
                               est.info_loss_, est.info_k_[0], est.info_k_[1], Lam)
    assert np.abs(Lam[:3, :3] - ref).max() <= 1e-12 * np.abs(ref).max(), loss
    assert not Lam[3:].any() and not Lam[:, 3:].any()
    if loss != "none":  # the residuals reach the robust part of the loss (else the check would be L2's)
        me = m_estimator("huber" if loss == "gnc" else loss, est.gamma_, 2)
        assert me is None or min(me.weight(np.linalg.norm(R.T @ vo[i] - vb[i]) / sig[i])
                                 for i in range(head, tail) if dof[i] == 2) < 0.5


def test_symbol_keys_are_gtsams():
    """The integer keys built without GTSAM's call are ``gtsam.symbol``'s (character in the top 8 bits)."""
    for c in "xwb":
        for k in (0, 1, 999, 123456789, 2**40 + 7):
            assert fge._symbol(c, k) == gtsam.symbol(c, k)
            assert gtsam.Symbol(fge._symbol(c, k)).index() == k


def test_every_step_publishes_its_weights_when_the_row_buffer_moves(spikes_tel):
    """The measurement rows live in a FIFO buffer that moves its live rows to the front when full (steps 42, 106
    and 170 here): every step with a sensor used (finite NIS) publishes that sensor's robust weight, also
    the step whose rows triggered the move (that step once lost its weights and factor slots), and every live
    row in the graph holds its factor slot."""
    h = run(spikes_tel, FactorGraphEstimator(loss="huber"), np.random.default_rng(3), stop=200)
    for nm, v in h.nis.items():
        assert np.array_equal(np.isfinite(h.weights[nm]), np.isfinite(v)), nm
    est = FactorGraphEstimator(loss="huber")
    sl = {}

    def spy(self, graph, values, meas_graph, st, new_state, first_row, cutoff, smoothed):
        out = orig(self, graph, values, meas_graph, st, new_state, first_row, cutoff, smoothed)
        r = self.rows_
        sl["bad"] = sl.get("bad", 0) + int(np.sum(r.slot[r.head:r.tail][r.w[r.head:r.tail] >= fge.W_MIN] < 0))
        sl["moved"] = sl.get("moved", 0) + int(r.head == 0 and r.tail > 0)
        return out

    orig = FactorGraphEstimator._update_isam2
    FactorGraphEstimator._update_isam2 = spy
    try:
        run(spikes_tel, est, np.random.default_rng(3), stop=200)
    finally:
        FactorGraphEstimator._update_isam2 = orig
    assert sl["bad"] == 0 and sl["moved"] > 0


@pytest.mark.parametrize("surrogate", ["gm", "tls"])
def test_gnc_solve_matches_gtsam_gnc(surrogate):
    """Our GNC on one state (prior as a known inlier + direction measurements, 3 gross outliers) finds the same
    inliers and nearly the same attitude as gtsam.GncLMOptimizer on the same (C++-only) graph."""
    rng = np.random.default_rng(5)
    q_true = quat_normalize(rng.standard_normal(4))
    A = quat_to_dcm(q_true)
    sigma, n, gamma = 1e-2, 10, (3.787 if surrogate == "gm" else 2.5)
    d_prior = rng.standard_normal(3) * 0.02
    q_prior = quat_mul(rotvec_to_quat(d_prior), q_true)
    P = np.eye(3) * 0.03**2
    Vo = rng.standard_normal((n, 3))
    Vo /= np.linalg.norm(Vo, axis=1, keepdims=True)
    Vb = Vo @ A.T + rng.standard_normal((n, 3)) * sigma
    outliers = [1, 4, 7]
    for i in outliers:
        Vb[i] = quat_to_dcm(rotvec_to_quat(rng.standard_normal(3) * 0.5)) @ Vb[i]
    Vb /= np.linalg.norm(Vb, axis=1, keepdims=True)
    innov, S3, nis = np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros(n)
    Y, H = np.zeros(2 * n), np.zeros((2 * n, 3))
    fk.predicted_innovations(quat_to_dcm(q_prior), P, Vb, Vo, np.full(n, sigma), n, innov, S3, nis, Y, H)
    cbar2 = np.full(n, gamma**2 * 2)
    w, d, _ = fk.gnc_solve(np.linalg.inv(P), Y, H, np.repeat(np.arange(n), 2), np.full(n, sigma**2), cbar2,
                           2 * n, n, fge.GNC_SURROGATES[surrogate], 1.4, 100, 1e-5)
    q_ours = quat_mul(rotvec_to_quat(d), q_prior)
    # GTSAM: prior factor (known inlier) + the estimator's direction factor (MagFactor1, chordal, 3 rows);
    # its thresholds are on ½‖ζ‖²
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorRot3(0, quat_to_rot3(q_prior), gtsam.noiseModel.Gaussian.Covariance(P)))
    for i in range(n):
        graph.add(gtsam.MagFactor1(0, Vb[i], 1.0, gtsam.Unit3(Vo[i]), np.zeros(3),
                                   gtsam.noiseModel.Isotropic.Sigma(3, sigma)))
    init = gtsam.Values()
    init.insert(0, quat_to_rot3(q_prior))
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.GM if surrogate == "gm" else gtsam.GncLossType.TLS)
    params.setKnownInliers([0])
    opt = gtsam.GncLMOptimizer(graph, init, params)
    opt.setInlierCostThresholds(gamma**2 * 2 / 2.0)
    q_gtsam = rot3_to_quat(opt.optimize().atRot3(0))
    w_gtsam = np.asarray(opt.getWeights())[1:]
    assert set(np.flatnonzero(w < 0.5)) == set(outliers) == set(np.flatnonzero(w_gtsam < 0.5))
    # ours is one Gauss–Newton step from the prior (‖δ‖ ≈ 2°): a second-order difference of < 0.01°
    assert attitude_error_deg(q_ours, q_gtsam) < 0.01
    # and both near the truth: 7 inliers of σ = 0.57° give ~0.3° per axis; 1° is > 3σ of the estimate
    assert attitude_error_deg(q_ours, q_true) < 1.0


# ----------------------------------------------------------------------------------- accuracy
def test_filtered_matches_mekf_and_smoothed_is_better(nominal_tel):
    """Nominal thesis preset, 900 s: filtered RMS within 20% of the MEKF's (same model and noise: expect ~1%),
    the 20-s fixed-lag smoothed estimate better than the filtered one; the batch reference agrees."""
    rng_seed = 11
    mekf = run(nominal_tel, MEKF(), np.random.default_rng(rng_seed))
    hist, sm = smoothed_run(nominal_tel, FactorGraphEstimator(), np.random.default_rng(rng_seed))
    q = nominal_tel["q_bo"]
    e_mekf = summary(attitude_error_deg(q, mekf.q_bo)[CONVERGED_S:])["rms"]
    e_filt = summary(attitude_error_deg(q, hist.q_bo)[CONVERGED_S:])["rms"]
    e_smooth = summary(attitude_error_deg(q, sm.q_bo)[CONVERGED_S:])["rms"]
    assert abs(e_filt / e_mekf - 1.0) < 0.2, (e_filt, e_mekf)
    assert e_smooth < 0.9 * e_filt, (e_smooth, e_filt)
    assert np.all(np.isfinite(sm.q_bo))
    assert hist.n_steps == nominal_tel.n_steps


def test_nees_inside_its_chi2_band():
    """NEES of the filtered estimate over M = 4 seeds, per step, against the two-sided 95% band for 4·6 dof
    (DESIGN.md: ≥ 90% of steps inside), over one orbit of the model-matched thesis scenario (aerodynamics off,
    onboard IGRF of the truth's degree; the thesis inertia and gravity gradient) with the honest torque PSD 0.

    On the thesis preset the truth-only aerodynamic torque is the same in every seed, so the band fraction falls
    as M grows for every filter (``python -m studies.nees_vs_seeds``; docs/estimators.md, "Consistency"): a
    check there passes or fails with the choice of seeds. Measured here: FG 0.993, MEKF 0.992, ANEES 0.98 (the
    other seed groups 0.993 / 1.000). Before the process factor averaged the gravity gradient over the step
    (it held it at the step start) the FG was over-confident on these runs: 0.54 in band, ANEES 2.6.
    """
    M = 4
    s = scenario_of("matched", 1.0)
    env = precompute(s)
    fg_nees, mekf_nees = [], []
    for seed in range(M):
        tel = simulate(s.replace(seed=seed), env=env)
        for est, out in ((FactorGraphEstimator(torque_psd_Nm2s=0.0), fg_nees), (MEKF(torque_psd_Nm2s=0.0), mekf_nees)):
            h = run(tel, est, np.random.default_rng(100 + seed))
            out.append(nees(tel["q_bo"], tel["omega_bi_b"], h.q_bo, h.omega_bi_b, h.P))
    mask = (tel["t_s"] - tel["t_s"][0]) >= CONSISTENCY_FROM_S
    fg = nees_band_fraction(np.array(fg_nees), dof=6, mask=mask)
    mekf = nees_band_fraction(np.array(mekf_nees), dof=6, mask=mask)
    assert fg["fraction"] >= 0.90 and fg["above"] <= 0.05, fg
    assert abs(fg["fraction"] - mekf["fraction"]) <= 0.03, (fg, mekf)
    assert 0.8 <= anees(np.array(fg_nees)[:, mask]) <= 1.2


def test_robust_graphs_reject_outliers_l2_does_not(nominal_tel, spikes_tel):
    """Spikes of 30° on the fine sun sensor in 10% of its steps: Huber, Cauchy and GNC stay within 25% of
    their nominal RMS, L2 is more than 3× worse; the robust weights separate the spikes from the rest."""
    lab = spikes_tel["label_spikes"].astype(bool)
    sel = np.arange(spikes_tel.n_steps) >= CONVERGED_S
    stop = spikes_tel.n_steps
    results = {}
    for name in ("fg-l2", "fg-huber", "fg-cauchy", "fg-gnc"):
        cls, kw = FACTOR_GRAPH_CONFIGS[name]
        h0 = run(nominal_tel, cls(**kw), np.random.default_rng(3), stop=stop)
        h = run(spikes_tel, cls(**kw), np.random.default_rng(3))
        nominal = summary(attitude_error_deg(nominal_tel["q_bo"][:stop], h0.q_bo)[sel])["rms"]
        spiky = summary(attitude_error_deg(spikes_tel["q_bo"], h.q_bo)[sel])["rms"]
        results[name] = (nominal, spiky)
        if name != "fg-l2":
            w = h.weights["sun_fine"]
            used = np.isfinite(w)
            assert np.median(w[used & lab & sel]) < 0.05, name  # spikes rejected
            assert np.mean(w[used & ~lab & sel] < 0.5) < 0.02, name  # inliers kept
    for name in ("fg-huber", "fg-cauchy", "fg-gnc"):
        assert results[name][1] < 1.25 * results[name][0], (name, results[name])
    assert results["fg-l2"][1] > 3.0 * results["fg-l2"][0], results["fg-l2"]


@pytest.mark.parametrize(("relin", "tol_deg"), [(1e-5, 1e-5), (1e-2, 2e-3)])
def test_batch_solve_agrees_with_long_lag_smoother(relin, tol_deg):
    """A lag longer than the run keeps every state: iSAM2's final estimates equal a Levenberg–Marquardt solve of
    the whole graph. With a relinearisation threshold of 1e-5 rad the two agree to 1e-5° (the LM tolerance);
    with the default 1e-2 rad a state is relinearised only once it moved 0.57°, which leaves a second-order
    linearisation error (measured 3e-4°, bound 2e-3°, ≪ the 0.13° accuracy)."""
    tel = simulate(scenario(120.0))
    est = FactorGraphEstimator(lag_s=1e4, relinearize_threshold=relin,
                               inertia_kg_m2=tel.scenario().spacecraft.inertia_kg_m2)
    q0, w0, P0 = initial_estimate(tel, np.random.default_rng(7), 5.0, 0.01)
    est.reset(0.0, q0, w0, P0)
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    for k in range(tel.n_steps):
        est.step(k, tel.measurements(k), ctrl)
        ctrl = tel.controls(k)
    inc = est.window_estimates()
    assert [k for k, _, _ in inc] == list(range(tel.n_steps))
    sm = est.smoother_
    lm = gtsam.LevenbergMarquardtParams()
    lm.setRelativeErrorTol(1e-12)
    lm.setAbsoluteErrorTol(1e-12)
    batch = gtsam.LevenbergMarquardtOptimizer(sm.getFactorsUnsafe(), sm.calculateEstimate(), lm).optimize()
    err = [attitude_error_deg(q, rot3_to_quat(batch.atRot3(gtsam.symbol("x", k)))) for k, q, _ in inc]
    assert max(err) < tol_deg, max(err)
    if relin == 1e-2:
        # the batch fixed-lag smoother (LM over the window at every step) gives the same filtered estimates
        bsm, _ = smoothed_run(tel, FactorGraphEstimator(lag_s=1e4, solver="batch"), np.random.default_rng(7))
        h_inc, _ = smoothed_run(tel, FactorGraphEstimator(lag_s=1e4), np.random.default_rng(7))
        assert attitude_error_deg(bsm.q_bo[60:], h_inc.q_bo[60:]).max() < tol_deg


def test_memory_bounded_over_a_long_run():
    """2000 steps, lag 20 s: the smoother's factor slots and the window stop growing after the first lag."""
    tel = simulate(scenario(2000.0))
    est = FactorGraphEstimator(inertia_kg_m2=tel.scenario().spacecraft.inertia_kg_m2)
    q0, w0, P0 = initial_estimate(tel, np.random.default_rng(8), 5.0, 0.01)
    est.reset(0.0, q0, w0, P0)
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    sizes = []
    old = []
    for k in range(tel.n_steps):
        e = est.step(k, tel.measurements(k), ctrl)
        ctrl = tel.controls(k)
        sizes.append(est.n_factors())
        if "smoothed" in e.extra:
            old.append((k, e.extra["smoothed"][0]))
    sizes = np.array(sizes)
    assert sizes[100:].max() <= sizes[100:200].max() + 5  # reused slots: no growth (± the sensor mix)
    assert len(est.window_) == 21  # t_k − 20 s … t_k at 1 s steps
    assert est.smoother_.getLinearizationPoint().size() == 2 * 21  # and iSAM2 holds only those variables
    assert all(k - ko == 21 for k, ko in old)  # the state leaving at step k is the one 21 s old


def test_gyro_and_star_tracker_variant():
    """With a rate gyro (bias states) and a star tracker: filtered RMS within 20% of the gyro-form MEKF."""
    s = Scenario()
    tel = simulate(scenario(400.0, star_tracker=dataclasses.replace(s.sensors.star_tracker, enabled=True),
                            gyro=dataclasses.replace(s.sensors.gyro, enabled=True)))
    assert tel["star_valid"].any()
    mekf = run(tel, MEKF(), np.random.default_rng(9))
    h = run(tel, FactorGraphEstimator(loss="huber"), np.random.default_rng(9))
    e_m = summary(attitude_error_deg(tel["q_bo"], mekf.q_bo)[CONVERGED_S:])["rms"]
    e_f = summary(attitude_error_deg(tel["q_bo"], h.q_bo)[CONVERGED_S:])["rms"]
    assert abs(e_f / e_m - 1.0) < 0.2, (e_f, e_m)
    assert "star" in h.nis and np.isfinite(h.weights["star"]).any()


# ----------------------------------------------------------------------------------- contract and bad input
def test_configs_params_and_clone():
    for name, (cls, kw) in FACTOR_GRAPH_CONFIGS.items():
        est = cls(**kw)
        assert est.get_params()["loss"] == kw["loss"], name
        from estimators import clone
        c = clone(est)
        assert c.get_params() == est.get_params() and c is not est
        assert not hasattr(c, "smoother_")


def test_bad_input_raises_or_is_rejected(nominal_tel):
    q0, w0, P0 = initial_estimate(nominal_tel, np.random.default_rng(10), 5.0, 0.01)
    with pytest.raises(ValueError, match="P0"):
        FactorGraphEstimator().reset(0.0, q0, w0, -P0)
    with pytest.raises(ValueError, match="P0"):
        FactorGraphEstimator().reset(0.0, q0, w0, P0 + np.triu(np.ones((6, 6)), 1))
    with pytest.raises(ValueError, match="loss"):
        FactorGraphEstimator(loss="l1").reset(0.0, q0, w0, P0)
    with pytest.raises(ValueError, match="lag_s"):
        FactorGraphEstimator(lag_s=0.0).reset(0.0, q0, w0, P0)
    with pytest.raises(ValueError, match="solver"):
        FactorGraphEstimator(solver="lm").reset(0.0, q0, w0, P0)
    with pytest.raises(ValueError, match="threshold"):
        FactorGraphEstimator(loss="huber", threshold=-1.0).reset(0.0, q0, w0, P0)
    with pytest.raises(RuntimeError, match="reset"):
        FactorGraphEstimator().step(0, nominal_tel.measurements(0), nominal_tel.controls(0))
    # a measurement flagged valid but NaN: left out and counted (the project's bad-measurement policy,
    # estimators._base), never a NaN estimate; a NaN model input raises naming the field
    est = FactorGraphEstimator(inertia_kg_m2=nominal_tel.scenario().spacecraft.inertia_kg_m2)
    est.reset(0.0, q0, w0, P0)
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    for k in range(5):
        meas = nominal_tel.measurements(k)
        meas.vectors_b = dict(meas.vectors_b, mag=np.array([np.nan, 0.0, 1.0]))
        e = est.step(k, meas, ctrl)
        assert "mag" in e.extra["rejected"] and "mag" not in e.nis
        assert np.all(np.isfinite(e.q_bo)) and np.all(np.isfinite(e.P))
        ctrl = nominal_tel.controls(k)
    meas = nominal_tel.measurements(5)
    meas.omega_o_rad_s = float("nan")
    with pytest.raises(ValueError, match="omega_o_rad_s"):
        est.step(5, meas, ctrl)


# ----------------------------------------------------------------------------------- restructuring for speed
REFERENCE = Path(__file__).resolve().parent / "data" / "fg_reference.npz"
# Tolerances of the comparison with the stored outputs of the former implementation (two iSAM2 updates and a
# joint marginal per step; tools/fg_reference.py). The restructuring changes no model, only the order of
# floating-point operations, so the outputs must agree far below any physical scale; the bounds are the
# issue's 1e-6 rad on the attitude, and on the rest the same relative size: 1e-9 rad/s on ω (1e-6 rad of
# attitude per 1000 s of propagation), 1e-6 of sqrt(P_ii P_jj) on every covariance entry, 1e-6 (relative, or
# absolute below 1) on NIS and robust weights. Measured: 2e-15 rad, 5e-17 rad/s, 4e-13, 4e-13.
REF_ATT_RAD = 1e-6
REF_OMEGA_RAD_S = 1e-9
REF_REL = 1e-6


def _reference_tool():
    spec = importlib.util.spec_from_file_location("fg_reference", Path(__file__).resolve().parents[1] / "tools"
                                                  / "fg_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_outputs_match_the_stored_reference():
    """The outputs of fg-l2 and fg-huber (300 s of the thesis preset, seed 0) and of the gyro + star-tracker
    graph (150 s) equal the stored outputs of the former implementation: attitude, rate, covariance, NIS and
    weights (tolerances above). Regenerate the file with ``python tools/fg_reference.py`` when the model
    changes on purpose (tools/README.md)."""
    ref = np.load(REFERENCE)
    meta = json.loads(str(ref["meta"]))
    out = _reference_tool().make(meta["steps"], meta["gyro_steps"])
    assert sorted(out) == sorted(k for k in ref.files if k != "meta")
    for name in ("fg-l2", "fg-huber", "gyro-star-huber"):
        att = np.deg2rad(attitude_error_deg(ref[f"{name}_q_bo"], out[f"{name}_q_bo"]))
        assert att.max() < REF_ATT_RAD, (name, att.max())
        assert np.abs(out[f"{name}_omega"] - ref[f"{name}_omega"]).max() < REF_OMEGA_RAD_S, name
        P0, P1 = ref[f"{name}_P"], out[f"{name}_P"]
        scale = np.sqrt(np.einsum("nii,njj->nij", P0, P0))
        assert (np.abs(P1 - P0) / scale).max() < REF_REL, name
        for key in (k for k in ref.files if k.startswith(f"{name}_nis_") or k.startswith(f"{name}_weight_")):
            a, b = ref[key], out[key]
            if "_weight_" in key and not np.isnan(a).all():
                # the stored run lost the weights of the steps whose rows moved the row buffer (a stale row
                # index; tests/test_factor_graph.py::test_every_step_publishes_its_weights_when_the_row_buffer
                # _moves): there the sensor was used (finite NIS) and a weight in [0, 1] must be published now
                lost = np.isnan(a) & ~np.isnan(ref[key.replace("_weight_", "_nis_")])
                # a move leaves ≥ 32 free rows (of ≥ 64) and a step adds ≤ 5: at most one move per 6 steps
                assert lost.sum() <= a.shape[0] // 6, key
                assert np.all((b[lost] >= 0.0) & (b[lost] <= 1.0)), key
                a = np.where(lost, b, a)
            assert np.array_equal(np.isnan(a), np.isnan(b)), key
            used = ~np.isnan(a)  # (L2 has no weights: all NaN, checked above)
            assert np.all(np.abs(b[used] - a[used]) < REF_REL * np.maximum(1.0, np.abs(a[used]))), key


def test_recursive_marginal_equals_isam2s_and_grouped_marginalisation(spikes_tel):
    """The newest state's covariance carried by the recursion equals iSAM2's joint marginal at every step
    (Huber factors on 30° spikes: robust weights, relinearisations), to 1e-9 of sqrt(P_ii P_jj) — round-off of
    two 6×6 eliminations of the same linear system (measured ~1e-12); marginalising in groups of 5 steps gives
    the same filtered estimates (marginalisation is exact on the linear system) within the reference's 1e-6 rad,
    and the window holds at most lag + 4 states."""
    runs = {}
    for label, kw in (("isam2", {"covariance": "isam2"}), ("recursive", {}), ("grouped", {"marginalize_every": 5})):
        runs[label] = run(spikes_tel, FactorGraphEstimator(loss="huber", **kw), np.random.default_rng(4))
    P0 = runs["isam2"].P
    scale = np.sqrt(np.einsum("nii,njj->nij", P0, P0))
    for label in ("recursive", "grouped"):
        assert (np.abs(runs[label].P - P0) / scale).max() < 1e-9, label
        for nm, v in runs["isam2"].nis.items():
            used = np.isfinite(v)
            assert np.allclose(runs[label].nis[nm][used], v[used], rtol=1e-9, atol=1e-12), (label, nm)
    for label in ("recursive", "grouped"):
        att = np.deg2rad(attitude_error_deg(runs["isam2"].q_bo, runs[label].q_bo))
        assert att.max() < REF_ATT_RAD, (label, att.max())
    est = FactorGraphEstimator(marginalize_every=5, inertia_kg_m2=spikes_tel.scenario().spacecraft.inertia_kg_m2)
    q0, w0, P0_ = initial_estimate(spikes_tel, np.random.default_rng(4), 5.0, 0.01)
    est.reset(0.0, q0, w0, P0_)
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    sizes = []
    for k in range(120):
        est.step(k, spikes_tel.measurements(k), ctrl)
        ctrl = spikes_tel.controls(k)
        sizes.append(len(est.window_))
    assert max(sizes[40:]) == 21 + 4 and min(sizes[40:]) == 21


def test_cached_first_linearisation_is_the_one_isam2_asks_for(spikes_tel, monkeypatch):
    """The process factor's first linearisation is computed with the prediction (one kernel call per step) and
    handed to iSAM2 by the callback; with ``_CHECK_CACHED_LINEARISATION`` the callback evaluates the kernel
    again at the values iSAM2 passes and requires both to be equal bit for bit (the same kernel on the same
    inputs: the previous state's linearisation point is its inserted value, the new state's the prediction).
    Huber on 30° spikes (robust weights, relinearisations) and the gyro + star-tracker form. The cache is
    skipped only on the steps after which iSAM2 may relinearise (the first ~20 steps of convergence and after
    large corrections), so it must serve most steps: more than half of them."""
    calls = []
    check = fge._check_cached

    def counting(*args):
        calls.append(1)
        check(*args)

    monkeypatch.setattr(fge, "_CHECK_CACHED_LINEARISATION", True)
    monkeypatch.setattr(fge, "_check_cached", counting)
    for tel in (spikes_tel, _gyro_star_tel(150.0)):
        calls.clear()
        run(tel, FactorGraphEstimator(loss="huber"), np.random.default_rng(4))
        assert len(calls) > 0.5 * tel.n_steps, (len(calls), tel.n_steps)


def test_process_whitening_is_gtsams():
    """The kernel's whitening of Q_d equals GTSAM's ``Gaussian.Covariance`` model: the same information WᵀW
    (to 1e-12 relative) for a covariance GTSAM keeps full and for one it makes diagonal (every off-diagonal
    entry ≤ 1e-9, as Q_d's at 1 s steps); ``ok`` False when a variance is zero (GTSAM: a constrained model)."""
    rng = np.random.default_rng(12)
    L = rng.standard_normal((6, 6))
    for scale in (1.0, 1e-11):
        Q = (L @ L.T + np.eye(6)) * scale
        W, Qu, ok = fk.process_whitening(Q)
        nm = gtsam.noiseModel.Gaussian.Covariance(Q)
        info = np.linalg.inv(nm.covariance())
        assert ok
        assert np.allclose(W.T @ W, info, rtol=1e-12, atol=0.0), scale
        assert np.allclose(Qu, nm.covariance(), rtol=1e-12, atol=0.0), scale
        e = rng.standard_normal(6) * math.sqrt(scale)
        assert math.isclose(float(np.sum((W @ e) ** 2)), float(np.sum(nm.whiten(e) ** 2)), rel_tol=1e-12)
    off = 1.0 - np.eye(6)
    Qu_small = fk.process_whitening(np.eye(6) * 1e-8 + 1e-10 * off)[1]  # off-diagonal ≤ 1e-9: diagonal
    Qu_big = fk.process_whitening(np.eye(6) * 1e-8 + 2e-9 * off)[1]  # one above: kept
    assert np.count_nonzero(Qu_small * off) == 0 and np.count_nonzero(Qu_big * off) == 30
    Q0 = np.eye(6)
    Q0[2, 2] = 0.0
    assert not fk.process_whitening(Q0)[2]


def test_newest_marginal_kernel_against_dense_elimination():
    """:func:`_kernels.newest_marginal` equals the marginal of the dense joint Gaussian of two states (prior on
    the first, a linear factor between them, measurement information on the second), to 1e-10 relative."""
    rng = np.random.default_rng(13)
    M = rng.standard_normal((6, 6))
    P1 = M @ M.T * 1e-6 + np.eye(6) * 1e-8
    A = rng.standard_normal((6, 6))
    B = np.eye(6) + 0.1 * rng.standard_normal((6, 6))
    N = rng.standard_normal((6, 6))
    Q = N @ N.T * 1e-8 + np.eye(6) * 1e-9
    G = rng.standard_normal((4, 6))
    Lam = G.T @ G * 1e4
    P = fk.newest_marginal(P1, A[:, :3].copy(), A[:, 3:].copy(), B[:, :3].copy(), B[:, 3:].copy(), Q, Lam)
    Qi = np.linalg.inv(Q)
    info = np.zeros((12, 12))
    info[:6, :6] = np.linalg.inv(P1) + A.T @ Qi @ A
    info[:6, 6:] = A.T @ Qi @ B
    info[6:, :6] = B.T @ Qi @ A
    info[6:, 6:] = B.T @ Qi @ B + Lam
    dense = np.linalg.inv(info)[6:, 6:]
    assert np.allclose(P, dense, rtol=1e-10, atol=1e-10 * np.abs(dense).max())


# ----------------------------------------------------------------------------------- keyframed window
def test_keyframe_of_one_step_is_the_per_step_graph(spikes_tel):
    """``keyframe_s`` ≤ the 1 s step makes every step a state: the outputs equal the per-step graph's
    exactly (the same code path; Huber on 30° spikes exercises robust weights and relinearisations)."""
    ref = run(spikes_tel, FactorGraphEstimator(loss="huber"), np.random.default_rng(4))
    for kf in (1.0, 0.5):
        h = run(spikes_tel, FactorGraphEstimator(loss="huber", keyframe_s=kf), np.random.default_rng(4))
        assert np.array_equal(h.q_bo, ref.q_bo) and np.array_equal(h.P, ref.P), kf
        for nm, v in ref.nis.items():
            assert np.array_equal(h.nis[nm], v, equal_nan=True), (kf, nm)
            assert np.array_equal(h.weights[nm], ref.weights[nm], equal_nan=True), (kf, nm)


def _gyro_star_tel(duration_s):
    s = Scenario()
    return simulate(scenario(duration_s, star_tracker=dataclasses.replace(s.sensors.star_tracker, enabled=True),
                             gyro=dataclasses.replace(s.sensors.gyro, enabled=True)))


@pytest.mark.parametrize("case", ["dynamics-l2", "dynamics-huber", "gyro-star-huber"])
def test_keyframed_window_stays_within_its_information_bound(case, nominal_tel):
    """A keyframed window (5 s and 10 s) against the per-step graph on a nominal run.

    Bound: the keyframed estimate uses a subset of the per-step graph's information (an in-between step
    publishes the prediction from the key, ≤ keyframe − 1 s of measurements not yet used, and the
    in-between directions enter with σ inflated by the transport error: process noise from the key — the
    gyro's angle random walk σ_g² dt τ in the gyro form — plus τ² times the key's rate/bias variance, for τ up
    to the keyframe length). For nested linear-Gaussian estimators the difference of the estimates has
    covariance ``P_kf − P_step``, so its mean square is ``tr(P_kf,θθ − P_step,θθ)``; the RMS difference after
    convergence must stay below 1.5× the root of its mean (the margin: a finite run of time-correlated errors
    and the frozen transport's linearisation). The keyframed graph must also stay consistent
    (mean e²/tr P_θθ of the attitude error within [0.5, 1.5], its expectation 1)."""
    tel = _gyro_star_tel(400.0) if case.startswith("gyro") else nominal_tel
    loss = "none" if case.endswith("l2") else "huber"
    ref = run(tel, FactorGraphEstimator(loss=loss), np.random.default_rng(9))
    trs = np.trace(ref.P[CONVERGED_S:, :3, :3], axis1=1, axis2=2)
    for kf in (5.0, 10.0):
        h = run(tel, FactorGraphEstimator(loss=loss, keyframe_s=kf), np.random.default_rng(9))
        d = np.deg2rad(attitude_error_deg(ref.q_bo, h.q_bo))[CONVERGED_S:]
        trk = np.trace(h.P[CONVERGED_S:, :3, :3], axis1=1, axis2=2)
        assert np.mean(trk - trs) > 0.0, (case, kf)  # less information
        assert np.sqrt(np.mean(d**2)) < 1.5 * np.sqrt(np.mean(trk - trs)), (case, kf)
        e = np.deg2rad(attitude_error_deg(tel["q_bo"], h.q_bo))[CONVERGED_S:]
        assert 0.5 < np.mean(e**2 / trk) < 1.5, (case, kf)


def test_keyframe_bad_input():
    for kw in ({"keyframe_s": 0.0}, {"keyframe_s": float("nan")}, {"keyframe_s": 5.0, "loss": "gnc"},
               {"keyframe_s": 5.0, "solver": "batch"}):
        with pytest.raises(ValueError, match="keyframe_s"):
            FactorGraphEstimator(**kw).reset(0.0, np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.eye(6) * 1e-4)
