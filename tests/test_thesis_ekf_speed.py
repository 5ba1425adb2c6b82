"""The thesis EKF family restructured for speed (issue 16): its model functions as numba kernels
(estimators/_kernels.py ``thesis_model``, ``thesis_update``, ``author_propagate``, ``thesis_matched_q``,
``thesis_map_in``, ``thesis_publish``), filterpy's ``ExtendedKalmanFilter`` kept.

Checks: the outputs equal the stored outputs of the former implementation (tools/thesis_ekf_reference.py); the
author's propagation against independent oracles (matrix exponential, the closed form of Algorithm 4.2's
substep, a high-order ODE solver); the matched Q and the covariance map against their direct matrix forms;
the fused direction update against filterpy's ``update`` path.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from estimators import _kernels as K
from estimators.thesis_ekf import NORM_VAR, ThesisEKF, author_propagate
from testbed import attitude as att
from testbed.metrics import attitude_error_deg

REFERENCE = Path(__file__).resolve().parent / "data" / "thesis_ekf_reference.npz"
# Tolerances of the comparison with the stored outputs of the former implementation (main at the commit in the
# file's meta; tools/thesis_ekf_reference.py). The restructuring changes no formula, only the order of
# floating-point operations (loops instead of BLAS products, Cholesky instead of LU in the author's gain), so
# the outputs must agree to round-off amplified over 150 steps: the bound of 1e-12 on the attitude
# (rad), the rate (rad/s) and the covariance (relative to sqrt(P_ii P_jj)); 1e-12 (relative, or absolute below
# 1) on the published NIS, innovations and S. Measured on this machine: ekf-thesis and ekf-matched bit for bit
# equal, ekf-author ≤ 1.5e-13 rad and 5.5e-13 relative on P over a whole orbit.
REF_TOL = 1e-12

J = np.array([[0.12, 0.002, -0.001], [0.002, 0.10, 0.0015], [-0.001, 0.0015, 0.08]])  # kg m², off-diagonal
JINV = np.linalg.inv(J)
Q0 = att.quat_normalize(np.array([0.2, -0.4, 0.3, 0.85]))
W0 = np.array([0.011, -0.007, 0.004])  # rad/s
OMEGA_O = 0.0011  # rad/s (LEO)


def _close(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference relative to max(1, |b|) (both NaN where a sensor was not used)."""
    assert np.array_equal(np.isnan(a), np.isnan(b))
    used = ~np.isnan(b)
    return float(np.max(np.abs(a[used] - b[used]) / np.maximum(1.0, np.abs(b[used])), initial=0.0))


def test_outputs_match_the_stored_reference():
    """ekf-thesis, ekf-matched and ekf-author over 150 s of the thesis preset, nominal and with a 0.1
    magnetometer bias from 50 s: attitude, rate, covariance, NIS, innovations and S equal the former
    implementation's (tolerances above). Regenerate with ``python tools/thesis_ekf_reference.py`` only when the
    model changes on purpose (tools/README.md)."""
    spec = importlib.util.spec_from_file_location(
        "thesis_ekf_reference", Path(__file__).resolve().parents[1] / "tools" / "thesis_ekf_reference.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    ref = np.load(REFERENCE)
    meta = json.loads(str(ref["meta"]))
    out = tool.make(meta["steps"])
    assert sorted(out) == sorted(k for k in ref.files if k != "meta")
    for key in out:
        a, b = out[key], ref[key]
        assert a.shape == b.shape, key
        if key.endswith("_q_bo"):
            err = np.deg2rad(attitude_error_deg(b, a)).max()
        elif key.endswith("_omega"):
            err = np.abs(a - b).max()
        elif key.endswith("_P"):
            scale = np.sqrt(np.einsum("nii,njj->nij", b, b))
            err = (np.abs(a - b) / scale).max()
        else:
            err = _close(a, b)
        assert err <= REF_TOL, (key, err)
    # the fault run differs from the nominal one (the comparison covers a fault, not the same run twice)
    assert np.abs(out["mag_bias_ekf-thesis_q_bo"] - out["nominal_ekf-thesis_q_bo"]).max() > 1e-3


@pytest.mark.parametrize("substeps", [1, 10])
def test_author_quaternion_propagation_is_rk4_of_the_held_rate(substeps):
    """Step 1 of the author's model update: RK4 of q̇ = ½ Ω(ω_bo) q with ω_bo = ω − A(q)[0, −ω_o, 0] held,
    normalised. Oracle: the exact solution exp(½ Ω dt) q (scipy's matrix exponential). RK4's truncation error
    (½|ω| hs)⁵/120 ≈ 6e-14 at hs = 1 s and 6e-19 at 0.1 s is below the bound of 1e-13, which is ~400 round-offs
    of a unit quaternion (40 stage evaluations)."""
    dt = 1.0
    q1, _, _ = author_propagate(Q0, W0, np.zeros(3), dt, J, JINV, np.zeros(3), np.zeros(3), OMEGA_O, substeps,
                                0.06, 0.035)
    w_bo = W0 - att.quat_to_dcm(Q0) @ np.array([0.0, -OMEGA_O, 0.0])
    q_exact = scipy.linalg.expm(0.5 * att.omega_matrix(w_bo) * dt) @ Q0
    np.testing.assert_allclose(q1, q_exact / np.linalg.norm(q_exact), rtol=0, atol=1e-13)


def _gg(q: np.ndarray) -> np.ndarray:
    z = att.quat_to_dcm(q)[:, 2]
    return 3.0 * OMEGA_O**2 * np.cross(z, J @ z)


def test_author_rate_substep_is_algorithm_4_2_as_printed():
    """Step 3 as printed: each k is added to the fixed derivative F₀, so one substep is
    ω += F₀ hs (1 + hs/2 + hs²/6 + hs³/24) (the sum (k₁ + 2k₂ + 2k₃ + k₄)/6 in closed form), with
    F₀ = J⁻¹(N_m − N_w + N_gg(q⁻) − ω × (Jω + h)) and h += N_w hs after it; N_gg once from the propagated
    attitude. Oracle written with numpy (cross products, the gravity gradient 3ω_o² z × Jz); bound 1e-15 rad/s
    (round-off of |Δω| ~ 1e-3 rad/s over 10 substeps)."""
    h0 = np.array([1e-3, -2e-3, 5e-4])
    N_w = np.array([1e-5, 2e-6, -4e-6])
    N_m = np.array([-3e-7, 1e-7, 2e-7])
    dt, n = 1.0, 10
    q1, w1, h1 = author_propagate(Q0, W0, h0, dt, J, JINV, N_w, N_m, OMEGA_O, n, 0.06, 0.035)
    hs = dt / n
    c = hs * (1.0 + hs / 2.0 + hs**2 / 6.0 + hs**3 / 24.0)
    tau = N_m - N_w + _gg(q1)
    w, h = W0.copy(), h0.copy()
    for _ in range(n):
        w = w + c * (JINV @ (tau - np.cross(w, J @ w + h)))
        h = h + N_w * hs
    np.testing.assert_allclose(w1, w, rtol=0, atol=1e-15)
    np.testing.assert_allclose(h1, h, rtol=0, atol=1e-18)


def test_author_rate_true_rk4_matches_an_ode_solver():
    """The ablation's ``true_rk4`` switch: RK4 of J ω̇ = τ − ω × (Jω + h(t)), h(t) = h + N_w t, τ held. Oracle:
    scipy's DOP853 at rtol 1e-13. RK4's error at hs = 0.1 s is ~(λ hs)⁴ |Δω| with λ ≈ |ω| + |J⁻¹h| ≈ 0.05 s⁻¹
    (≈ 1e-14 of |Δω| ≈ 2e-3 rad/s); bound 1e-14 rad/s."""
    h0 = np.array([2e-3, -1e-3, 3e-3])
    N_w = np.array([2e-5, -1e-5, 5e-6])
    N_m = np.array([1e-6, -2e-6, 5e-7])
    dt, n = 2.0, 20
    q1, w1, _ = author_propagate(Q0, W0, h0, dt, J, JINV, N_w, N_m, OMEGA_O, n, 0.06, 0.035, true_rk4=True)
    tau = N_m - N_w + _gg(q1)

    def f(t: float, w: np.ndarray) -> np.ndarray:
        return JINV @ (tau - np.cross(w, J @ w + h0 + N_w * t))

    sol = scipy.integrate.solve_ivp(f, (0.0, dt), W0, method="DOP853", rtol=1e-13, atol=1e-18)
    assert sol.success
    assert np.abs(w1 - W0).max() > 1e-4  # the rate moves: the comparison is not trivial
    np.testing.assert_allclose(w1, sol.y[:, -1], rtol=0, atol=1e-14)


def test_author_clips_its_wheel_momentum_and_rate():
    """The author's code clips its own wheel momentum to ±h_max after each substep and the rate to ±rate_max
    at the end (SCENARIO.md): exactly the limits."""
    h_max, rate_max = 0.06, 0.035
    h0 = np.array([0.0599, -0.0599, 0.0])
    N_w = np.array([1e-3, -1e-3, 0.0])  # 1e-3 N·m over 1 s passes either limit
    w = np.array([0.05, -0.05, 0.01])  # above the rate limit on x and y
    _, w1, h1 = author_propagate(Q0, w, h0, 1.0, J, JINV, N_w, np.zeros(3), OMEGA_O, 10, h_max, rate_max)
    assert h1[0] == h_max and h1[1] == -h_max and h1[2] == 0.0
    assert w1[0] == rate_max and w1[1] == -rate_max and abs(w1[2]) < rate_max


def test_matched_q_equals_its_direct_matrix_form():
    """The matched tuning's Q: discrete torque noise with this filter's F plus the tachometer term mapped by
    δq = ½ Ξ(q̂) δθ and NORM_VAR along q̂ — against the direct 7-state form
    σ_h² G Gᵀ, G = [½ Ξ(q̂)(−J⁻¹[ω×] dt²/2); −J⁻¹[ω×] dt]. Round-off only: rtol 1e-13, atol 1e-15·max|Q|."""
    psd, sig, dt = 1e-12, 1e-6, 1.0
    F7 = K.thesis_F(Q0, W0, np.array([1e-3, 0.0, -1e-3]), np.array([0.01, 0.02, -0.01]),
                    np.array([2e-5, -1e-5, 3e-5]), OMEGA_O, J, JINV)
    Qc = np.zeros((7, 7))
    Qc[4:, 4:] = psd * (JINV @ JINV.T)
    Qd = dt * Qc + 0.5 * dt**2 * (F7 @ Qc + Qc @ F7.T) + dt**3 / 3.0 * (F7 @ Qc @ F7.T)
    JW = JINV @ np.array([[0.0, -W0[2], W0[1]], [W0[2], 0.0, -W0[0]], [-W0[1], W0[0], 0.0]])  # J⁻¹[ω×]
    Xi = np.array([[Q0[3], -Q0[2], Q0[1]], [Q0[2], Q0[3], -Q0[0]], [-Q0[1], Q0[0], Q0[3]],
                   [-Q0[0], -Q0[1], -Q0[2]]])
    G = np.vstack([0.5 * Xi @ (-JW * 0.5 * dt * dt), -JW * dt])
    Qd = Qd + sig**2 * (G @ G.T)
    Qd[:4, :4] += NORM_VAR * np.outer(Q0, Q0)
    Qk = K.thesis_matched_q(Q0, W0, F7, dt, JINV, psd, sig, NORM_VAR)
    np.testing.assert_allclose(Qk, Qk.T, rtol=0, atol=0)
    np.testing.assert_allclose(Qk, Qd, rtol=1e-13, atol=1e-15 * np.abs(Qd).max())


def test_covariance_map_in_and_out_round_trip():
    """``thesis_map_in`` (δq = ½ Ξ(q̂) δθ, + NORM_VAR q̂q̂ᵀ) followed by the published map T = blockdiag(2Ξᵀ, I)
    returns the 6×6 it started from: 2Ξᵀ·½Ξ = ΞᵀΞ = I₃ and Ξᵀq̂ = 0 for a unit q̂. Round-off: 1e-14·max|P|."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal((6, 6))
    P6 = A @ A.T * 1e-4
    P7 = K.thesis_map_in(Q0, P6, NORM_VAR)
    assert np.all(np.linalg.eigvalsh(P7) > 0.0)  # positive definite thanks to the norm direction's variance
    np.testing.assert_allclose(K.thesis_covariance_6(Q0, P7), P6, rtol=0, atol=1e-14 * np.abs(P6).max())


def test_fused_direction_update_equals_filterpys_update_path():
    """``update_direction`` (h, H, Joseph update, renormalisation and NIS in one kernel) against the
    filterpy-signature ``update`` of the same filter (HJacobian/Hx callbacks) followed by the renormalisation
    and the NIS written out: the same kernel arithmetic, so P, y, S, K are equal bit for bit and x to one
    rounding of the norm."""
    est = ThesisEKF(tuning="matched", inertia_kg_m2=J)
    est.reset(0.0, Q0, W0, np.diag([1e-3] * 3 + [1e-6] * 3))
    a, b = est.kf_, ThesisEKF(tuning="matched", inertia_kg_m2=J)
    b.reset(0.0, Q0, W0, np.diag([1e-3] * 3 + [1e-6] * 3))
    b = b.kf_
    v_o = np.array([0.3, -0.5, 0.81])
    v_o /= np.linalg.norm(v_o)
    v_b = att.quat_to_dcm(att.quat_normalize(Q0 + np.array([0.01, -0.02, 0.0, 0.0]))) @ v_o
    nis = a.update_direction(v_b, v_o, 0.01**2)
    hx, H = K.thesis_measurement(b.x, v_o)
    b.update(v_b, lambda _x: H, lambda _x: hx, R=np.eye(3) * 0.01**2)
    for name in ("P", "y", "S", "K"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_allclose(a.x, np.concatenate([b.x[:4] / np.linalg.norm(b.x[:4]), b.x[4:]]), rtol=0,
                               atol=4e-16)
    assert nis == pytest.approx(K.direction_nis(v_b, b.S, hx / np.linalg.norm(hx)), rel=1e-12)
    assert nis > 0.1  # a ~2° error against the prior's ~1.8° σ: a NIS of order 1, not a trivial zero
