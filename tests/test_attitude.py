"""Property tests of the attitude algebra (testbed.attitude) and the one GTSAM conversion."""

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from estimators.rot3 import quat_to_rot3, rot3_to_quat
from testbed import attitude as att

# Round-off of a few float64 operations on unit-norm quantities.
TOL = 1e-12

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
raw_quat = arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
quats = raw_quat.map(att.quat_normalize)
vec3 = arrays(np.float64, 3, elements=st.floats(-3.0, 3.0, allow_nan=False))


def same_rotation(p, q, tol=TOL):
    return min(np.abs(p - q).max(), np.abs(p + q).max()) < tol


@given(quats, quats)
def test_product_composes_matrices(p, q):
    # A(p ⊗ q) = A(p) A(q): the Markley & Crassidis convention (DESIGN.md)
    np.testing.assert_allclose(att.quat_to_dcm(att.quat_mul(p, q)), att.quat_to_dcm(p) @ att.quat_to_dcm(q),
                               atol=TOL)


@given(quats, quats, quats)
def test_product_associative(p, q, r):
    np.testing.assert_allclose(att.quat_mul(att.quat_mul(p, q), r), att.quat_mul(p, att.quat_mul(q, r)),
                               atol=TOL)


@given(quats)
def test_inverse(q):
    np.testing.assert_allclose(att.quat_mul(q, att.quat_inv(q)), [0, 0, 0, 1], atol=TOL)
    np.testing.assert_allclose(att.quat_to_dcm(att.quat_inv(q)), att.quat_to_dcm(q).T, atol=TOL)


@given(quats)
def test_dcm_orthonormal_and_round_trip(q):
    A = att.quat_to_dcm(q)
    np.testing.assert_allclose(A @ A.T, np.eye(3), atol=TOL)
    assert abs(np.linalg.det(A) - 1.0) < TOL
    assert same_rotation(att.dcm_to_quat(A), q, 1e-10)


def test_dcm_round_trip_near_180_deg():
    # Shepperd's method must stay accurate where q4 -> 0 (the thesis initial attitude [0, 0, 1, 0])
    for q in ([0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], att.quat_normalize([1, 1, 0, 1e-9])):
        assert same_rotation(att.dcm_to_quat(att.quat_to_dcm(q)), att.quat_normalize(q), 1e-12)


def test_dcm_matches_thesis_eq_3_10_element():
    # Eq 3.10, element (1,2) = 2(q1 q2 + q3 q4); a 90° rotation about z maps x_o to -y_b
    q = att.rotvec_to_quat([0, 0, np.pi / 2])
    A = att.quat_to_dcm(q)
    np.testing.assert_allclose(A @ [1, 0, 0], [0, -1, 0], atol=TOL)
    q1, q2, q3, q4 = q
    assert A[0, 1] == pytest.approx(2 * (q1 * q2 + q3 * q4))


@given(vec3)
def test_rotvec_round_trip(theta):
    if np.linalg.norm(theta) >= np.pi - 1e-6:
        theta = theta / np.linalg.norm(theta) * 3.0
    np.testing.assert_allclose(att.quat_to_rotvec(att.rotvec_to_quat(theta)), theta, atol=1e-10)


@given(vec3)
def test_rotvec_matrix_is_rodrigues(theta):
    phi = np.linalg.norm(theta)
    K = att.skew(theta / phi) if phi > 0 else np.zeros((3, 3))
    A_expected = np.eye(3) - np.sin(phi) * K + (1 - np.cos(phi)) * K @ K  # passive
    np.testing.assert_allclose(att.quat_to_dcm(att.rotvec_to_quat(theta)), A_expected, atol=1e-12)


@given(quats, arrays(np.float64, 3, elements=st.floats(-0.1, 0.1)))
def test_attitude_error_right_perturbation(q, dtheta):
    q_true = att.quat_mul(att.rotvec_to_quat(dtheta), q)
    np.testing.assert_allclose(att.attitude_error(q_true, q), dtheta, atol=1e-12)
    # small-angle form A_true ≈ (I − [δθ×]) A_est
    A_lin = (np.eye(3) - att.skew(dtheta)) @ att.quat_to_dcm(q)
    assert np.abs(att.quat_to_dcm(q_true) - A_lin).max() < 0.6 * np.linalg.norm(dtheta) ** 2 + 1e-15


@given(st.floats(-np.pi, np.pi), st.floats(-1.5, 1.5), st.floats(-np.pi, np.pi))
def test_euler_round_trip(psi, phi, theta):
    A = att.euler_to_dcm(psi, phi, theta)
    np.testing.assert_allclose(A @ A.T, np.eye(3), atol=TOL)
    np.testing.assert_allclose(att.euler_to_dcm(*att.dcm_to_euler(A)), A, atol=1e-9)


def test_euler_gimbal_lock_keeps_rotation():
    A = att.euler_to_dcm(0.3, np.pi / 2, 0.2)
    np.testing.assert_allclose(att.euler_to_dcm(*att.dcm_to_euler(A)), A, atol=1e-9)


@given(quats, arrays(np.float64, 3, elements=st.floats(-0.05, 0.05)), st.floats(0.01, 2.0))
@settings(max_examples=50)
def test_closed_form_propagation_matches_rk4(q, w, dt):
    # Eq 4.5 closed form is exact for constant ω: compare with a fine RK4 of q̇ = ½ Ω(ω) q
    Om = att.omega_matrix(w)
    x = q.copy()
    n = 200
    h = dt / n
    for _ in range(n):
        k1 = 0.5 * Om @ x
        k2 = 0.5 * Om @ (x + h / 2 * k1)
        k3 = 0.5 * Om @ (x + h / 2 * k2)
        k4 = 0.5 * Om @ (x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert same_rotation(att.quat_propagate(q, w, dt), x / np.linalg.norm(x), 1e-10)


@given(quats, arrays(np.float64, 3, elements=st.floats(-0.05, 0.05)))
def test_kinematics_is_body_rate(q, w):
    # q̇ = ½ Ω(ω) q equals ½ [ω; 0] ⊗ q: the body-frame rate convention
    qdot = 0.5 * att.omega_matrix(w) @ q
    np.testing.assert_allclose(qdot, 0.5 * att.quat_mul(np.r_[w, 0.0], q), atol=TOL)


def test_vectorised_over_time():
    rng = np.random.default_rng(1)
    q = att.quat_normalize(rng.normal(size=(50, 4)))
    p = att.quat_normalize(rng.normal(size=(50, 4)))
    A = att.quat_to_dcm(att.quat_mul(p, q))
    assert A.shape == (50, 3, 3)
    np.testing.assert_allclose(A[7], att.quat_to_dcm(p[7]) @ att.quat_to_dcm(q[7]), atol=TOL)
    assert att.dcm_to_quat(A).shape == (50, 4)


def test_normalize_rejects_zero_and_nan():
    with pytest.raises(ValueError, match="quaternion"):
        att.quat_normalize([0, 0, 0, 0])
    with pytest.raises(ValueError, match="quaternion"):
        att.quat_normalize([np.nan, 0, 0, 1])


@given(quats, vec3.map(lambda v: v / 30))
def test_rot3_conversion_consistent(q, d):
    R = quat_to_rot3(q)
    # v_b = A_bo v_o  <=>  v_o = R_ob v_b
    v_o = np.array([0.3, -0.5, 0.8])
    np.testing.assert_allclose(R.unrotate(v_o), att.quat_to_dcm(q) @ v_o, atol=1e-12)
    assert same_rotation(rot3_to_quat(R), q, 1e-10)
    # GTSAM right perturbation = project's body-frame error
    q_true = rot3_to_quat(R.compose(gtsam.Rot3.Expmap(d)))
    np.testing.assert_allclose(att.attitude_error(q_true, q), d, atol=1e-10)


# ----------------------------------------------------------------------------- MRPs
mrps = arrays(np.float64, 3, elements=st.floats(-5.0, 5.0, allow_nan=False)).filter(lambda s: np.linalg.norm(s) > 1e-6)


@given(quats)
def test_quat_mrp_round_trip(q):
    s = att.quat_to_mrp(q)
    assert np.linalg.norm(s) <= 1.0 + TOL  # the non-shadow set, |σ| = tan(Φ/4) ≤ 1
    assert same_rotation(att.mrp_to_quat(s), q)
    assert att.mrp_to_quat(s)[3] >= 0.0


@given(mrps)
def test_mrp_shadow_set_is_the_same_rotation(s):
    q = att.mrp_to_quat(s)
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=TOL)
    # the shadow set −σ/|σ|² gives the same quaternion (q4 ≥ 0 normalisation)
    np.testing.assert_allclose(att.mrp_to_quat(att.mrp_shadow(s)), q, atol=1e-10)
    # σ → q → σ returns σ itself if |σ| ≤ 1, else its shadow set
    back = att.quat_to_mrp(q)
    expect = s if np.linalg.norm(s) <= 1.0 else att.mrp_shadow(s)
    np.testing.assert_allclose(back, expect, atol=1e-9 * max(1.0, np.linalg.norm(s) ** 2))
    # σ = e tan(Φ/4) (Schaub & Junkins)
    phi = att.quat_angle(q)
    np.testing.assert_allclose(np.linalg.norm(back), np.tan(phi / 4.0), atol=1e-10)


def test_mrp_matches_basilisk_convention():
    """A(mrp_to_quat(sigma_BN)) = [BN] on every stored Basilisk sample (tools/basilisk_reference.py).

    The stored dcm_BN is the MRP matrix I + (8[σ×]² − 4(1 − σ²)[σ×])/(1 + σ²)², checked in the tool against
    Basilisk's RigidBodyKinematics.MRP2C (check_dcm_vs_rbk_MRP2C_max_abs in the file); the samples include
    Basilisk's shadow-set switches.
    """
    from pathlib import Path

    b = np.load(Path(__file__).parent / "data" / "basilisk_gg_reference.npz")
    assert float(b["check_dcm_vs_rbk_MRP2C_max_abs"]) < 1e-12
    sigma = b["sigma_BN"]
    assert np.linalg.norm(sigma, axis=1).max() <= 1.0 + 1e-12  # Basilisk keeps |σ| ≤ 1
    np.testing.assert_allclose(att.quat_to_dcm(att.mrp_to_quat(sigma)), b["dcm_BN"], atol=1e-12)
    # and the inverse: our MRP of the stored attitude is Basilisk's (both use the |σ| ≤ 1 set)
    np.testing.assert_allclose(att.quat_to_mrp(att.dcm_to_quat(b["dcm_BN"])), sigma, atol=1e-12)
