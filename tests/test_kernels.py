"""The compiled single-step kernels equal their vectorised reference implementations."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from testbed import kernels
from testbed.attitude import dcm_to_quat, quat_mul, quat_normalize, quat_to_dcm
from testbed.disturbances import surfaces_of
from testbed.scenario import SpacecraftConfig

quats = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 1e-3).map(
    quat_normalize)


@settings(deadline=None)  # the first example includes numba's compilation
@given(quats, quats)
def test_dcm_and_product(p, q):
    np.testing.assert_allclose(kernels.dcm_from_quat(q), quat_to_dcm(q), atol=1e-15)
    np.testing.assert_allclose(kernels.quat_product(p, q), quat_mul(p, q), atol=1e-15)
    np.testing.assert_allclose(kernels.quat_from_dcm(quat_to_dcm(q)), dcm_to_quat(quat_to_dcm(q)), atol=1e-14)


def test_aero_kernel_against_numpy_formula():
    """Eq 3.20 written out with numpy (independent of the kernel's loop) on random flows."""
    surf = surfaces_of(SpacecraftConfig())
    rng = np.random.default_rng(3)
    st_, sn, s = 0.8, 0.8, 0.8
    for _ in range(20):
        v = rng.normal(size=3) * 7500.0
        rho = 1e-12
        vh = v / np.linalg.norm(v)
        n_in = -surf.normal_b
        c = n_in @ vh
        m = c > 0
        w = rho * (v @ v) * surf.area_m2[m] * c[m]
        expected = (w * st_) @ np.cross(surf.centre_m[m], vh) + (w * (sn * s + (2 - sn - st_) * c[m])) @ np.cross(
            surf.centre_m[m], n_in[m])
        got = kernels.aero_torque(v, rho, surf.area_m2, surf.normal_b, surf.centre_m, st_, sn, s)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-20)


def test_aero_symmetric_body_has_no_torque_in_symmetric_flow():
    surf = surfaces_of(SpacecraftConfig())
    # a flow along −x hits only the +x face, whose centre of pressure lies on the flow line: no torque
    tq = kernels.aero_torque(np.array([-7500.0, 0, 0]), 1e-12, surf.area_m2, surf.normal_b, surf.centre_m,
                             0.8, 0.8, 0.8)
    assert np.abs(tq).max() < 1e-20
    # tilted in the xz plane: mirror symmetric about xz → only a pitch (y) torque, from the panels below the CoM
    tq = kernels.aero_torque(np.array([-7000.0, 0, -2000.0]), 1e-12, surf.area_m2, surf.normal_b, surf.centre_m,
                             0.8, 0.8, 0.8)
    assert abs(tq[0]) < 1e-20 and abs(tq[2]) < 1e-20
    assert abs(tq[1]) > 1e-8


def test_hermite_kernel_matches_orbit_module():
    from testbed.environment.orbit import hermite_interpolate

    rng = np.random.default_rng(5)
    r0, v0, r1, v1 = (rng.normal(size=3) * 7e6 for _ in range(4))
    out = np.empty(3)
    for tau in (0.0, 0.25, 0.5, 0.95, 1.0):
        kernels.hermite_position(r0, v0, r1, v1, 1.0, tau, out)
        np.testing.assert_allclose(out, hermite_interpolate(r0, v0, r1, v1, 1.0, tau)[0], rtol=1e-14, atol=1e-6)


def test_attitude_and_gravity_gradient_kernels_match_their_references():
    """The single-step kernels the estimators import (skew, rotation vectors, Eq 4.5 closed form, normalisation,
    Eq 3.18 gravity gradient) equal the vectorised testbed formulas; and their py_func (the estimators'
    pure-Python backend) gives the same numbers as the compiled code."""
    from testbed.attitude import quat_propagate, quat_to_rotvec, rotvec_to_quat, skew
    from testbed.disturbances import gravity_gradient_rate, gravity_gradient_torque

    J = np.array([[0.4, 0.01, -0.02], [0.01, 0.45, 0.005], [-0.02, 0.005, 0.3]])
    rng = np.random.default_rng(0)
    for _ in range(30):
        q = quat_normalize(rng.standard_normal(4))
        w = rng.standard_normal(3) * 0.05
        v = rng.standard_normal(3)
        t = rng.standard_normal(3) * 0.7
        n = v / np.linalg.norm(v)
        r = rng.uniform(6.6e6, 7.4e6)
        gg = kernels.gravity_gradient(n, J, gravity_gradient_rate(r))
        np.testing.assert_allclose(gg, gravity_gradient_torque(n, J, r), rtol=1e-12)
        np.testing.assert_allclose(kernels.quat_propagate(q, w, 1.3), quat_propagate(q, w, 1.3), atol=1e-15)
        np.testing.assert_allclose(kernels.rotvec_to_quat(t), rotvec_to_quat(t), atol=1e-15)
        np.testing.assert_allclose(kernels.quat_to_rotvec(q), quat_to_rotvec(q), atol=1e-14)
        np.testing.assert_array_equal(kernels.skew(v), skew(v))
        raw = -2.5 * q
        np.testing.assert_allclose(kernels.quat_normalize(raw.copy()), quat_normalize(raw), atol=1e-16)
        for name, args in (("gravity_gradient", (n, J, 1.1e-3)), ("quat_propagate", (q, w, 1.3)),
                           ("rotvec_to_quat", (t,)), ("quat_to_rotvec", (q,))):
            f = getattr(kernels, name)
            np.testing.assert_array_equal(f(*args), f.py_func(*args))
    # small-angle branches (series / limits)
    np.testing.assert_allclose(kernels.rotvec_to_quat(np.array([1e-8, 0, 0])), rotvec_to_quat([1e-8, 0, 0]),
                               atol=1e-16)
    np.testing.assert_allclose(kernels.quat_propagate(q, np.zeros(3), 1.0), quat_normalize(q), atol=1e-16)
