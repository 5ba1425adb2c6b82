"""Coil coupling: the magnetorquers' dipole field at the magnetometer, and magnetometer blanking.

Oracles: the on-axis and equatorial closed forms of the point dipole, the exact on-axis field of a square current
loop and a Gauss–Legendre Biot–Savart integral of it (the dipole formula is their far-field limit, with a relative
error of second order in loop size / distance), and the simulator's noise-free magnetometer.
"""

import dataclasses
import math

import numpy as np
import pytest

import anomalies.dipole as panel_dipole
from testbed.environment import precompute
from testbed.magnetic_dipole import MU0_T_M_A, coil_coupling_matrix, dipole_field_T
from testbed.scenario import Scenario, ScenarioError
from testbed.simulator import build_plan, simulate

EPOCH_JD = 2457925.146  # thesis preset TLE epoch (SCENARIO.md)


def _square_loop_field(p, side, current, n_gl=64):
    """Biot–Savart field (T) of a square loop of side ``side`` in the xy plane centred at the origin,
    counter-clockwise seen from +z (moment +z), at point ``p`` — Gauss–Legendre on each straight side."""
    x, w = np.polynomial.legendre.leggauss(n_gl)
    h = side / 2.0
    corners = np.array([[h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0], [-h, -h, 0.0]])
    B = np.zeros(3)
    for i in range(4):
        a, c = corners[i], corners[(i + 1) % 4]
        half = (c - a) / 2.0
        pts = (a + c) / 2.0 + x[:, None] * half
        r = p - pts
        rn = np.linalg.norm(r, axis=1)
        B += MU0_T_M_A * current / (4 * math.pi) * np.sum(w[:, None] * np.cross(half, r) / rn[:, None] ** 3, axis=0)
    return B


def test_one_dipole_formula_for_panels_and_coils():
    # one implementation: the panel-dipole module re-exports the testbed formula, it does not have its own
    assert panel_dipole.dipole_field_T is dipole_field_T
    assert panel_dipole.MU0_T_M_A is MU0_T_M_A


def test_coupling_matrix_is_the_sum_of_the_coil_dipole_fields():
    rng = np.random.default_rng(3)
    mag = np.array([0.1, 0.1, 0.133])
    pos = rng.uniform(-0.15, 0.15, (3, 3))
    axes = np.linalg.qr(rng.standard_normal((3, 3)))[0]  # three orthonormal (true) coil axes, rows
    K = coil_coupling_matrix(mag, pos, axes)
    for _ in range(5):
        c = rng.uniform(-0.2, 0.2, 3)  # per-coil moments (A·m²)
        m_b = axes.T @ c  # the body dipole the coils produce
        direct = sum(dipole_field_T(mag - pos[i], c[i] * axes[i]) for i in range(3))
        np.testing.assert_allclose(K @ m_b, direct, rtol=1e-12, atol=1e-20)  # round-off of the 3×3 pinv


def test_coupling_on_axis_and_equatorial_closed_forms():
    # a coil at the origin along z: on its axis B = μ0 m/(2π d³) ẑ, in its equatorial plane −μ0 m/(4π d³) ẑ
    axes = np.eye(3)
    pos = np.zeros((3, 3))
    m, d = 0.2, 0.19
    K_axis = coil_coupling_matrix([0.0, 0.0, d], pos, axes)
    np.testing.assert_allclose(K_axis @ [0.0, 0.0, m], [0.0, 0.0, MU0_T_M_A * m / (2 * math.pi * d**3)],
                               rtol=1e-14, atol=1e-22)
    K_eq = coil_coupling_matrix([d, 0.0, 0.0], pos, axes)
    np.testing.assert_allclose(K_eq @ [0.0, 0.0, m], [0.0, 0.0, -MU0_T_M_A * m / (4 * math.pi * d**3)],
                               rtol=1e-14, atol=1e-22)


def test_coil_field_is_the_far_field_limit_of_a_square_loop():
    side, current = 0.1, 2.0
    m = np.array([0.0, 0.0, side * side * current])
    # exact on-axis field of a square loop: μ0 I a² / (2π (z² + a²/4) √(z² + a²/2)) → μ0 m/(2π z³)
    for z in (0.3, 1.0, 3.0):
        exact = MU0_T_M_A * current * side**2 / (2 * math.pi * (z * z + side**2 / 4) * math.sqrt(z * z + side**2 / 2))
        np.testing.assert_allclose(_square_loop_field(np.array([0.0, 0.0, z]), side, current)[2], exact, rtol=1e-12)
        dip = coil_coupling_matrix([0.0, 0.0, z], np.zeros((1, 3)), [[0.0, 0.0, 1.0]]) @ m
        # expanding the exact form: exact/dipole = 1 − (a/z)²/2 + O((a/z)⁴), so below (a/z)² in size
        assert abs(exact / dip[2] - 1.0) < (side / z) ** 2
    # off axis: the relative difference falls as (a/d)², so doubling d divides it by 4 (second-order far field)
    for direction in ([1.0, 0.0, 0.0], [0.6, 0.3, 0.74]):
        u = np.asarray(direction) / np.linalg.norm(direction)
        errs = []
        for d in (10 * side, 20 * side):
            loop = _square_loop_field(d * u, side, current)
            dip = dipole_field_T(d * u, m)
            errs.append(np.linalg.norm(loop - dip) / np.linalg.norm(dip))
        assert errs[0] < (side / (10 * side)) ** 2  # below (a/d)² = 1 % at d = 10 a
        assert 3.5 < errs[0] / errs[1] < 4.5  # the ratio of a second-order error under doubling is 4


def _dumping_scenario(**controller):
    """Nadir pointing in eclipse with wheel momentum to dump from the first step: the coils are on."""
    base = Scenario()
    t = dataclasses.replace(base.time, duration_s=300.0, start_jd=EPOCH_JD + 3000.0 / 86400.0)
    sens = dataclasses.replace(base.sensors, magnetometer=dataclasses.replace(base.sensors.magnetometer,
                                                                              noise_free=True))
    mtq = dataclasses.replace(base.actuators.magnetorquers, field_at_magnetometer=True,
                              positions_m=((0.0, -0.05, -0.1), (0.05, 0.0, -0.1), (0.0, 0.0, -0.12)))
    return base.replace(
        time=t, sensors=sens, actuators=dataclasses.replace(base.actuators, magnetorquers=mtq),
        controller=dataclasses.replace(base.controller, dump_delay_s=0.0, **controller),
        initial=dataclasses.replace(base.initial, q_bo=(0.0, 0.0, 0.0, 1.0), wheel_momentum_Nms=(0.02, -0.015, 0.01)))


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_magnetometer_sees_the_previous_steps_coil_dipole():
    s = _dumping_scenario()
    tel = simulate(s)
    m = tel["dipole_applied_b"]
    assert np.abs(m[1:]).max() > 0.01  # the coils are on (A·m²)
    K = build_plan(s, precompute(s)).sens[-1]
    B = tel["mag_true_b_T"]
    expected = _unit(B[1:] + m[:-1] @ K.T)  # the sample precedes the step's command
    # noise-free magnetometer: the measurement is the normalised sum to round-off
    np.testing.assert_allclose(tel["meas_mag"][1:], expected, atol=1e-14)
    np.testing.assert_allclose(tel["meas_mag"][0], _unit(B[0]), atol=1e-14)
    err_deg = np.degrees(np.arccos(np.clip(np.sum(tel["meas_mag"] * _unit(B), axis=1), -1, 1)))
    # the coupling is not negligible for coils 0.1–0.2 m from the magnetometer: above the 0.57° noise (σ = 0.01)
    assert err_deg.max() > math.degrees(0.01)


def test_blanking_removes_the_coil_field_and_reduces_the_duty():
    duty = 0.25
    s = _dumping_scenario(mag_blanking=True, blanking_duty=duty)
    tel = simulate(s)
    assert np.abs(tel["dipole_applied_b"][1:]).max() > 0.01
    # the valid samples carry the Earth field only
    assert tel["valid_mag"].all()
    np.testing.assert_allclose(tel["meas_mag"], _unit(tel["mag_true_b_T"]), atol=1e-14)
    # the coils are on for (1 − duty) of the step: the produced dipole is (1 − duty) of the unblanked one
    from testbed import truth_loop

    plan_on = build_plan(s, precompute(s))
    plan_off = build_plan(_dumping_scenario(), precompute(s))
    cmd = np.array([0.05, -0.12, 0.3])  # 0.3 saturates the z coil at 0.2 A·m² before the duty applies
    out = []
    for plan in (plan_on, plan_off):
        tw, dn, dt = np.empty(3), np.empty(3), np.empty(3)
        truth_loop.saturate(np.zeros(3), cmd, np.zeros(3), plan.act, tw, dn, dt)
        out.append((dn, dt))
    np.testing.assert_allclose(out[0][1], (1 - duty) * out[1][1], rtol=1e-15)
    np.testing.assert_allclose(out[0][0], (1 - duty) * out[1][0], rtol=1e-15)
    np.testing.assert_allclose(out[1][1], [0.05, -0.12, 0.2], rtol=1e-15)


def test_compiled_and_readable_loops_agree_with_coupling_and_albedo():
    s = _dumping_scenario()
    s = s.replace(environment=dataclasses.replace(s.environment, albedo=dataclasses.replace(
        s.environment.albedo, enabled=True, albedo=0.6)))
    env = precompute(s)
    a = simulate(s, env=env, loop="compiled")
    b = simulate(s, env=env, loop="python")
    for key in ("meas_mag", "meas_sun_coarse", "valid_sun_coarse", "q_bi", "omega_bi_b", "dipole_applied_b",
                "magnetic_torque_b"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_thesis_preset_has_no_coupling_and_bad_positions_are_named():
    s = Scenario()
    assert not s.actuators.magnetorquers.field_at_magnetometer and not s.controller.mag_blanking
    s5 = s.replace(time=dataclasses.replace(s.time, duration_s=5.0))
    on, K = build_plan(s5, precompute(s5)).sens[-2:]
    assert on is False and not K.any()
    with pytest.raises(ScenarioError, match=r"actuators\.magnetorquers\.positions_m"):
        dataclasses.replace(s.actuators.magnetorquers, positions_m=((0.0, 0.0, 0.0),))
    with pytest.raises(ScenarioError, match=r"controller\.blanking_duty"):
        dataclasses.replace(s.controller, blanking_duty=1.0)
    mtq = dataclasses.replace(s.actuators.magnetorquers, field_at_magnetometer=True,
                              positions_m=((0.1, 0.1, 0.133), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    bad = s.replace(actuators=dataclasses.replace(s.actuators, magnetorquers=mtq),
                    time=dataclasses.replace(s.time, duration_s=5.0))
    with pytest.raises(ValueError, match=r"actuators\.magnetorquers\.positions_m"):
        build_plan(bad, precompute(bad))
