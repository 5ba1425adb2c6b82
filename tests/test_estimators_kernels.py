"""Oracle checks of the estimators' kernels: analytic Jacobians against numerical derivatives, compiled twins
against the testbed formulas, the Joseph update against filterpy's, the pure-Python backend against numba."""

import dataclasses

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from estimators import _kernels as K
from estimators._base import usable_directions
from testbed import attitude as att
from testbed.disturbances import gravity_gradient_torque
from testbed.dynamics import MU_EARTH_M3_S2
from testbed.environment import precompute
from testbed.interfaces import Measurements
from testbed.scenario import Scenario
from testbed.simulator import simulate

J = np.array([[0.4, 0.01, 0.0], [0.01, 0.45, -0.02], [0.0, -0.02, 0.3]])
JINV = np.linalg.inv(J)
ZERO3 = np.zeros(3)

# A state with every Jacobian block well above round-off: fast rates and a large wheel momentum (gyroscopic
# terms ~0.05 rad/s), a 1 A·m² dipole in a 5e-5 T field and an orbit rate of 0.01 rad/s (magnetic and
# gravity-gradient blocks ~1e-4 rad/s² per rad) — the test is about the formulas, not realistic sizes.
Q0 = att.quat_normalize([0.3, -0.2, 0.5, 0.8])
W0 = np.array([0.02, -0.015, 0.03])
H0 = np.array([0.01, -0.02, 0.015])
DIP = np.array([0.6, -0.5, 0.6])
B_O = np.array([2e-5, -1e-5, 4.5e-5])
NW = np.array([1e-3, -2e-3, 5e-4])
OMEGA_O = 0.01

# Central differences: steps small enough for the O(ε²) truncation, large enough for round-off
EPS_ANGLE = 1e-5  # rad
EPS_RATE = 1e-5  # rad/s
TAU = 3e-3  # s, time step of the flow-map derivative (its O(τ²) truncation is ~2e-8 here)
# Tolerance of an analytic F against the numerical one: the flow-map derivative carries an O(τ²) truncation
# (measured 2.4e-8 at τ = 3e-3, scaling as τ²) and round-off ~1e-16/(ε τ) ≈ 1e-8; relative 1e-5 on top.
F_ATOL = 1e-7
F_RTOL = 1e-5


def _box_plus(q, w, d):
    return att.quat_mul(att.rotvec_to_quat(d[:3]), q), w + d[3:]


def _box_minus(q, w, q_ref, w_ref):
    return np.concatenate([att.attitude_error(q, q_ref), w - w_ref])


def _orc_pair(tau):
    """Onboard A_oi at the step start (identity) and after ``tau`` (ORC turns at [0, -ω_o, 0])."""
    return np.eye(3), att.quat_to_dcm(att.rotvec_to_quat([0.0, -OMEGA_O * tau, 0.0]))


def _flow_mekf(q, w, tau):
    A0, A1 = _orc_pair(tau)
    return K.propagate_state(q, w, tau, J, JINV, DIP, B_O, NW, H0, OMEGA_O, ZERO3, 1, K.KIN_INERTIAL_GG_MEAN,
                             A0, A1)


def _numerical_F(flow, n_eps):
    """F = d/dt of the Jacobian of the flow map at t = 0, by central differences in δx and in time."""
    eps = np.array([EPS_ANGLE] * 3 + [EPS_RATE] * (n_eps - 3))

    def phi(tau):
        qr, wr = flow(Q0, W0, tau)
        cols = []
        for i in range(n_eps):
            d = np.zeros(n_eps)
            d[i] = eps[i]
            out = []
            for sgn in (1.0, -1.0):
                qa, wa = _box_plus(Q0, W0, sgn * d)
                qb, wb = flow(qa, wa, tau)
                out.append(_box_minus(qb, wb, qr, wr))
            cols.append((out[0] - out[1]) / (2.0 * eps[i]))
        return np.array(cols).T

    return (phi(TAU) - phi(-TAU)) / (2.0 * TAU)


def test_mekf_F_matches_numerical_derivative():
    F = K.mekf_F(Q0, W0, H0, DIP, B_O, OMEGA_O, J, JINV)
    F_num = _numerical_F(_flow_mekf, 6)
    np.testing.assert_allclose(F, F_num, rtol=F_RTOL, atol=F_ATOL)
    # the blocks this test is meant to see are far above the tolerance
    assert np.abs(F[3:, :3]).max() > 1e3 * F_ATOL and np.abs(F[3:, 3:]).max() > 1e3 * F_ATOL


def test_mekf_F_disturbance_state_blocks():
    # [δθ, δω, δτ]: δω̇ gets J⁻¹ δτ and δτ̇ = −δτ/τ_c; check through the propagation of the 9-state filter
    tau_c = 50.0
    x2 = np.concatenate([W0, [1e-6, -2e-6, 5e-7]])
    P = np.eye(9) * 1e-8

    def mean(x2_, tau):
        q1, x21, _ = K.mekf_propagate_dynamics(Q0, x2_, P, tau, J, JINV, DIP, B_O, NW, H0, OMEGA_O, 1, 0.0, 0.0,
                                                 tau_c, 1e-7, 0.0, *_orc_pair(tau))
        return q1, x21

    eps = 1e-6  # N·m
    for i in range(3):
        d = np.zeros(6)
        d[3 + i] = eps
        rate = []
        for tau in (TAU, -TAU):
            _, xp = mean(x2 + d, tau)
            _, xm = mean(x2 - d, tau)
            rate.append((xp - xm) / (2 * eps))
        dxdot = (rate[0] - rate[1]) / (2 * TAU)  # d/dt ∂x₂/∂τ_i at t = 0
        np.testing.assert_allclose(dxdot[:3], JINV[:, i], rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(dxdot[3:], -np.eye(3)[i] / tau_c, rtol=1e-6, atol=1e-9)


def test_gyro_form_F_matches_numerical_derivative():
    # δθ̇ = −[ω̂×] δθ − δβ, δβ̇ = 0 with ω̂ = g − β̂ (Markley & Crassidis Eq 6.55)
    g = np.array([0.03, -0.02, 0.01])
    beta = np.array([1e-3, -5e-4, 2e-4])
    P = np.eye(6) * 1e-8
    w_hat = g - beta
    F = np.zeros((6, 6))
    F[:3, :3] = -att.skew(w_hat)
    F[:3, 3:] = -np.eye(3)

    def flow(q, b, tau):
        A0, A1 = _orc_pair(tau)
        q1, _ = K.mekf_propagate_gyro(q, b, P, tau, g, g, 1e-4, 1e-6, A0, A1)
        return q1, b

    def phi(tau):
        qr, br = flow(Q0, beta, tau)
        cols = []
        for i in range(6):
            d = np.zeros(6)
            d[i] = EPS_ANGLE if i < 3 else EPS_RATE
            out = []
            for sgn in (1.0, -1.0):
                qa, ba = _box_plus(Q0, beta, sgn * d)
                qb, bb = flow(qa, ba, tau)
                out.append(_box_minus(qb, bb, qr, br))
            cols.append((out[0] - out[1]) / (2.0 * d[i]))
        return np.array(cols).T

    np.testing.assert_allclose((phi(TAU) - phi(-TAU)) / (2 * TAU), F, rtol=F_RTOL, atol=F_ATOL)
    # and the kernel's covariance step (noise off) is Φ P Φᵀ with Φ = I + F dt + F² dt²/2 of that F
    Lp = np.random.default_rng(3).standard_normal((6, 6)) * 1e-3
    P0 = Lp @ Lp.T
    _, Pn = K.mekf_propagate_gyro(Q0, beta, P0, 1.0, g, g, 0.0, 0.0, np.eye(3), np.eye(3))
    Phi = np.eye(6) + F + F @ F / 2.0
    np.testing.assert_allclose(Pn, Phi @ P0 @ Phi.T, rtol=1e-12, atol=1e-20)


def _thesis_f(x):
    """Continuous thesis model f(x) of x = [q, ω], written with testbed's reference formulas."""
    q, w = x[:4], x[4:]
    A = att.quat_to_dcm(q)  # quadratic in q: the raw-component model of the thesis EKF
    c = A @ np.array([0.0, -OMEGA_O, 0.0])
    r = (MU_EARTH_M3_S2 / OMEGA_O**2) ** (1.0 / 3.0)  # 3μ/r³ = 3ω_o²
    tau = np.cross(DIP, A @ B_O) - NW + gravity_gradient_torque(A[:, 2], J, r) - np.cross(w, J @ w + H0)
    return np.concatenate([0.5 * att.omega_matrix(w - c) @ q, JINV @ tau])


def test_thesis_F_matches_numerical_jacobian():
    x = np.concatenate([Q0, W0])
    F = K.thesis_F(Q0, W0, H0, DIP, B_O, OMEGA_O, J, JINV)
    F_num = np.zeros((7, 7))
    for i in range(7):
        e = np.zeros(7)
        e[i] = 1e-6
        F_num[:, i] = (_thesis_f(x + e) - _thesis_f(x - e)) / 2e-6
    # f is a smooth polynomial in q: the central difference is exact to ~1e-12 (ε² f''' and round-off)
    np.testing.assert_allclose(F, F_num, rtol=1e-7, atol=1e-10)


def test_thesis_H_matches_numerical_jacobian():
    v = att.quat_normalize(np.array([0.2, -0.7, 0.4, 0.0]))[:3]
    x = np.concatenate([Q0, W0])
    hx, H = K.thesis_measurement(x, v)
    np.testing.assert_allclose(hx, att.quat_to_dcm(Q0) @ v, atol=1e-15)
    H_num = np.zeros((3, 7))
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1e-6
        H_num[:, i] = (att.quat_to_dcm(Q0 + e) @ v - att.quat_to_dcm(Q0 - e) @ v) / 2e-6
    np.testing.assert_allclose(H, H_num, atol=1e-9)  # quadratic in q: exact up to round-off


def test_mekf_H_sign_right_perturbation():
    # A(δq(δθ) ⊗ q̂) v ≈ b + [b×] δθ: H = [[b×], 0] with b = A(q̂) v (DESIGN.md error convention)
    v = np.array([0.3, -0.5, 0.81])
    v /= np.linalg.norm(v)
    b = att.quat_to_dcm(Q0) @ v
    H_num = np.zeros((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = EPS_ANGLE
        hp = att.quat_to_dcm(att.quat_mul(att.rotvec_to_quat(d), Q0)) @ v
        hm = att.quat_to_dcm(att.quat_mul(att.rotvec_to_quat(-d), Q0)) @ v
        H_num[:, i] = (hp - hm) / (2 * EPS_ANGLE)
    np.testing.assert_allclose(K.skew(b), H_num, atol=1e-9)


def test_thesis_covariance_map_numerically():
    # δθ = attitude_error(q̂ + δq, q̂) ≈ 2 Ξ(q̂)ᵀ δq, including a zero response to a change of the norm
    T = K.thesis_error_map(Q0)
    T_num = np.zeros((3, 4))
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1e-7
        T_num[:, i] = (att.attitude_error(att.quat_normalize(Q0 + e), Q0)
                       - att.attitude_error(att.quat_normalize(Q0 - e), Q0)) / 2e-7
    np.testing.assert_allclose(T[:3, :4], T_num, atol=1e-8)
    np.testing.assert_allclose(T[:3, :4] @ Q0, 0.0, atol=1e-15)
    np.testing.assert_array_equal(T[3:, 4:], np.eye(3))


def test_testbed_formulas_are_imported_not_copied():
    """The attitude and gravity-gradient kernels are testbed's own (one implementation each, issue 20): the
    compiled names are testbed.kernels' dispatchers, the pure-Python backend uses their py_func."""
    from testbed import kernels as tk

    pure = K.pure_python()
    for name in ("skew", "rotvec_to_quat", "quat_to_rotvec", "quat_propagate", "quat_normalize", "gravity_gradient"):
        assert getattr(K, name) is getattr(tk, name), name
        assert getattr(pure, name) is getattr(tk, name).py_func, name
    # (their formulas are checked against testbed.attitude / testbed.disturbances in tests/test_kernels.py)


def test_estimator_only_formulas():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = att.quat_normalize(rng.standard_normal(4))
        w = rng.standard_normal(3) * 0.05
        v = rng.standard_normal(3)
        np.testing.assert_allclose(K.xi(q) @ w, att.omega_matrix(w) @ q, atol=1e-16)  # Ω(ω) q = Ξ(q) ω
        np.testing.assert_allclose(K.omega_dot(w, H0, v * 1e-3, J, JINV),
                                   JINV @ (v * 1e-3 - np.cross(w, J @ w + H0)), rtol=1e-12)


def test_mekf_one_step_prediction_matches_the_truth_integrator():
    """From the true state, the MEKF's time update reproduces the truth's next step (RK4, 10 substeps, gravity
    gradient at every stage) when fed what the truth used: the true wheel momentum and μ/r³ for ω_o².

    With the gravity-gradient torque held at the step-start attitude (``KIN_INERTIAL``) the prediction is off by
    ~1e-9 rad/s per step in sun-following (nadir turns in body at the ORC rate); the step mean of the MEKF's
    ``KIN_INERTIAL_GG_MEAN`` leaves ~1e-11 (measured max 1.9e-11 over a whole orbit).
    """
    s = Scenario()
    s = s.replace(time=dataclasses.replace(s.time, duration_s=300.0),
                  disturbances=dataclasses.replace(s.disturbances, aerodynamic=False),
                  environment=dataclasses.replace(s.environment, igrf_onboard_max_degree=13))
    env = precompute(s)
    tel = simulate(s, env=env)
    Jt = np.asarray(s.spacecraft.inertia_kg_m2, dtype=float)
    Jt_inv = np.linalg.inv(Jt)
    axes = np.asarray(tel.meta["wheel_axes_b"], dtype=float)
    omega_gg = np.sqrt(MU_EARTH_M3_S2 / np.linalg.norm(env.r_i_m, axis=1) ** 3)
    err = {}
    for kin in (K.KIN_INERTIAL, K.KIN_INERTIAL_GG_MEAN):
        e = []
        for k in range(0, tel.n_steps - 1, 3):
            c = tel.controls(k)
            q1, w1 = K.propagate_state(tel["q_bo"][k], tel["omega_bi_b"][k], tel.dt_s, Jt, Jt_inv, c.dipole_b,
                                       tel["mag_ref_o_T"][k], c.wheel_torque_b, tel["h_w"][k] @ axes,
                                       float(omega_gg[k]), ZERO3, 1, kin, tel["A_oi_ref"][k], tel["A_oi_ref"][k + 1])
            e.append(np.concatenate([tel["omega_bi_b"][k + 1] - w1, att.attitude_error(tel["q_bo"][k + 1], q1)]))
        err[kin] = np.abs(np.array(e))
    assert tel["mode"][0] == 1  # sun-following: nadir turns in body at the ORC rate
    assert err[K.KIN_INERTIAL_GG_MEAN][:, :3].max() < 1e-10, err[K.KIN_INERTIAL_GG_MEAN][:, :3].max()
    assert err[K.KIN_INERTIAL][:, :3].max() > 10 * err[K.KIN_INERTIAL_GG_MEAN][:, :3].max()
    # the attitude step (Eq 4.5 with the mean rate) agrees to ~1e-8 rad while the controller slews (measured 1.4e-8)
    assert err[K.KIN_INERTIAL_GG_MEAN][:, 3:].max() < 5e-8


def test_direction_nis_is_the_projected_two_dof_form_to_first_order():
    """For small residuals the full-sphere NIS is the projected 2-dof form (θ/sin θ − 1 ≈ θ²/6 ≤ 2e-4 here);
    the full-sphere properties are in tests/test_estimators_direction.py."""
    rng = np.random.default_rng(1)
    for _ in range(10):
        b = rng.standard_normal(3)
        b /= np.linalg.norm(b)
        Lm = rng.standard_normal((3, 3)) * 1e-3
        S = Lm @ Lm.T + 1e-4 * np.eye(3)
        v = b + rng.standard_normal(3) * 1e-2
        v /= np.linalg.norm(v)
        y = v - b
        Pi = np.eye(3) - np.outer(b, b)
        expected = (Pi @ y) @ np.linalg.pinv(Pi @ S @ Pi, rcond=1e-10) @ (Pi @ y)
        assert K.direction_nis(v, S, b) == pytest.approx(expected, rel=2 * 0.04**2 / 6 + 1e-9)
    # white S = σ²I: NIS = θ²/σ² (θ = 0.1 rad about x, σ = 0.01)
    v = np.array([0.0, -np.sin(0.1), np.cos(0.1)])
    assert K.direction_nis(v, 1e-4 * np.eye(3), np.array([0.0, 0.0, 1.0])) == pytest.approx(100.0, rel=1e-12)


def test_joseph_update_matches_filterpy():
    rng = np.random.default_rng(2)
    x = rng.standard_normal(7)
    Lp = rng.standard_normal((7, 7))
    P = Lp @ Lp.T + np.eye(7)
    H = rng.standard_normal((3, 7))
    R = 0.5 * np.eye(3)
    z = rng.standard_normal(3)
    hx = H @ x
    kf = ExtendedKalmanFilter(dim_x=7, dim_z=3)
    kf.x = x.reshape(7, 1).copy()
    kf.P = P.copy()
    kf.update(z.reshape(3, 1), lambda _x: H, lambda _x: hx.reshape(3, 1), R=R)
    xn, Pn, _, S, Kg = K.joseph_update(x, P, z, H, hx, R)
    np.testing.assert_allclose(xn, kf.x[:, 0], rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(Pn, kf.P, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(S, kf.S, rtol=1e-13)
    np.testing.assert_allclose(Kg, kf.K, rtol=1e-10, atol=1e-13)


def test_robust_weights():
    assert K.robust_weight(1.0, K.LOSS_HUBER, 1.345) == 1.0
    assert K.robust_weight(2.69, K.LOSS_HUBER, 1.345) == pytest.approx(0.5)
    assert K.robust_weight(2.3849, K.LOSS_CAUCHY, 2.3849) == pytest.approx(0.5)
    assert K.robust_weight(0.0, K.LOSS_TUKEY, 4.685) == 1.0
    assert K.robust_weight(4.685, K.LOSS_TUKEY, 4.685) == 0.0
    assert K.robust_weight(5.0, K.LOSS_NONE, 1.0) == 1.0


def test_robust_update_downweights_an_outlier():
    P = np.diag([1e-6] * 3 + [1e-10] * 3)
    v_o = np.array([0.0, 0.0, 1.0])
    b = att.quat_to_dcm(Q0) @ v_o
    bad = att.quat_to_dcm(att.rotvec_to_quat([0.2, 0.0, 0.0])) @ b  # 11° off, σ = 1e-3: 200 σ
    out = {}
    gamma = {K.LOSS_NONE: 0.0, K.LOSS_HUBER: 1.345, K.LOSS_CAUCHY: 2.3849}
    for loss in (K.LOSS_NONE, K.LOSS_HUBER, K.LOSS_CAUCHY):
        q1, _, _, nis, w, _ = K.direction_update(Q0, W0, P, bad, v_o, 1e-3, loss, gamma[loss], 20, np.zeros(3),
                                                 np.zeros((3, 3)))
        out[loss] = (np.degrees(np.linalg.norm(att.attitude_error(q1, Q0))), w, nis)
    assert out[K.LOSS_NONE][1] == 1.0 and out[K.LOSS_NONE][0] > 3.0  # the Kalman update follows the outlier
    assert out[K.LOSS_HUBER][1] < 0.05 and out[K.LOSS_HUBER][0] < 1.0
    assert out[K.LOSS_CAUCHY][1] < 1e-3 and out[K.LOSS_CAUCHY][0] < 0.05
    assert out[K.LOSS_NONE][2] == out[K.LOSS_HUBER][2]  # NIS is of the prior innovation


def _meas(vectors, valid, refs, sigma):
    return Measurements(k=0, t_s=0.0, vectors_b=vectors, valid=valid, refs_o=refs, sigma=sigma,
                        mag_ref_o_T=np.array([1e-5, 0.0, 2e-5]), omega_o_rad_s=1e-3, orbit_radius_m=6.9e6,
                        eclipse=False, wheel_h_Nms=np.zeros(3), A_oi=np.eye(3))


@pytest.mark.parametrize("vector, status", [
    ([0.0, 0.6, 0.8], K.ROW_USED), ([np.nan, 0.0, 1.0], K.ROW_REJECTED), ([np.inf, 0.0, 1.0], K.ROW_REJECTED),
    ([0.0, 0.0, 0.0], K.ROW_REJECTED), ([0.0, 3.0, 4.0], K.ROW_USED)])
def test_rejection_policy_same_in_python_and_kernel(vector, status):
    v = np.array(vector)
    ref = np.array([0.0, 0.0, 1.0])
    assert K.direction_row_status(True, v, ref, 0.01) == status
    used, rejected = usable_directions(_meas({"mag": v}, {"mag": True}, {"mag": ref}, {"mag": 0.01}))
    assert (rejected == ["mag"]) == (status == K.ROW_REJECTED)
    if used:
        np.testing.assert_allclose(np.linalg.norm(used[0][1]), 1.0)
    assert K.direction_row_status(False, v, ref, 0.01) == K.ROW_UNUSED
    assert K.direction_row_status(True, np.array([0.0, 0.0, 1.0]), np.array([np.nan] * 3), 0.01) == \
        K.ROW_BAD_REFERENCE
    assert K.direction_row_status(True, np.array([0.0, 0.0, 1.0]), ref, 0.0) == K.ROW_BAD_SIGMA
