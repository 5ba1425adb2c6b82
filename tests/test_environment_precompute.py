"""Environment.precompute: grid, shapes, ORC frame, orbit rate, onboard reference set, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import testbed.environment as environment
from testbed.environment import (
    EnvironmentPrecomputeError,
    FieldModelError,
    OrbitError,
    TLEError,
    n_steps,
    precompute,
    start_time,
)
from testbed.environment.orbit import orbit_period_s, parse_tle, position_rate, propagate, tle_checksum
from testbed.scenario import THESIS_TLE, EnvironmentConfig, OrbitConfig, ScenarioError, TimeConfig, thesis

# ORC rows are built from normalised cross products: orthonormal to rounding.
ORTHO_TOL = 1e-12
# SGP4's osculating rate |r × v|/|r|² differs from the TLE's Kozai mean motion by the J2 short-periodic
# terms and the Kozai/Brouwer difference (~1e-3 relative; measured mean 6.7e-4).
ORBIT_RATE_REL_TOL = 2e-3
# Hermite interpolation of the step grid vs SGP4 at RK4 stage times (see test_environment_orbit.py)
ORBIT_AT_TOL_M = 1e-3


@pytest.fixture(scope="module")
def env():
    return precompute(thesis())


def _tle_with(line: str, col: int, text: str) -> str:
    s = line[:col] + text + line[col + len(text) :]
    return s[:68] + str(tle_checksum(s))


def test_grid_and_shapes(env):
    n = 5671
    assert env.n == n == n_steps(thesis())
    np.testing.assert_array_equal(env.t_s, np.arange(n) * 1.0)
    sat = parse_tle(*THESIS_TLE)
    assert np.all(env.jd == sat.jdsatepoch)
    np.testing.assert_array_equal(env.fr, sat.jdsatepochF + env.t_s / 86400.0)
    for name in ("r_i_m", "v_i_m_s", "rdot_i_m_s", "sun_i_m", "sun_sat_i", "moon_i_m", "B_i_T", "r_i_ref_m"):
        assert getattr(env, name).shape == (n, 3), name
    for name in ("sun_o_ref", "mag_o_ref_T", "sun_o", "mag_o_T", "v_i_ref_m_s"):
        assert getattr(env, name).shape == (n, 3), name
    assert env.A_oi.shape == env.A_oi_ref.shape == (n, 3, 3)
    for name in (
        "omega_o_rad_s",
        "gmst_rad",
        "sunlit_fraction",
        "density_kg_m3",
        "altitude_m",
        "omega_o_ref_rad_s",
    ):
        assert getattr(env, name).shape == (n,), name
    assert env.eclipse.dtype == np.bool_ and env.eclipse.shape == (n,)
    assert env.igrf_date.isoformat(timespec="seconds") == "2017-06-20T15:30:14"


def test_immutable(env):
    with pytest.raises(dataclasses.FrozenInstanceError):
        env.dt_s = 2.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        env.r_i_m[0, 0] = 0.0


def test_truth_orbit_is_sgp4_in_metres(env):
    sat = parse_tle(*THESIS_TLE)
    r, v = propagate(sat, env.jd, env.fr)
    np.testing.assert_array_equal(env.r_i_m, r)
    np.testing.assert_array_equal(env.v_i_m_s, v)
    radius = np.linalg.norm(env.r_i_m, axis=1)
    assert radius.mean() == pytest.approx(6874.8e3, abs=0.5e3)  # SCENARIO.md: mean radius 6874.8 km
    assert env.altitude_m.mean() == pytest.approx(496.7e3, abs=1e3)


def test_orc_frame(env):
    A = env.A_oi
    eye = np.einsum("nij,nkj->nik", A, A)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=ORTHO_TOL)
    np.testing.assert_allclose(np.linalg.det(A), 1.0, atol=ORTHO_TOL)
    r_hat = env.r_i_m / np.linalg.norm(env.r_i_m, axis=1, keepdims=True)
    h = np.cross(env.r_i_m, env.v_i_m_s)
    h_hat = h / np.linalg.norm(h, axis=1, keepdims=True)
    np.testing.assert_allclose(A[:, 2], -r_hat, atol=ORTHO_TOL)  # z to nadir
    np.testing.assert_allclose(A[:, 1], -h_hat, atol=ORTHO_TOL)  # y orbit anti-normal
    assert np.all(np.einsum("ni,ni->n", A[:, 0], env.v_i_m_s) > 0.0)  # x along the velocity
    nadir_o = np.einsum("nij,nj->ni", A, -r_hat)
    np.testing.assert_allclose(nadir_o, np.broadcast_to([0.0, 0.0, 1.0], nadir_o.shape), atol=ORTHO_TOL)


def test_orbit_rate(env):
    period = orbit_period_s(parse_tle(*THESIS_TLE))
    assert env.omega_o_rad_s.mean() == pytest.approx(2.0 * np.pi / period, rel=ORBIT_RATE_REL_TOL)
    h = np.linalg.norm(np.cross(env.r_i_m, env.v_i_m_s), axis=1)
    np.testing.assert_allclose(env.omega_o_rad_s, h / np.sum(env.r_i_m**2, axis=1), rtol=1e-14)


def test_sun_and_magnetic_vectors(env):
    np.testing.assert_allclose(np.linalg.norm(env.sun_sat_i, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(env.sun_o, axis=1), 1.0, atol=1e-14)
    # onboard TLE = truth TLE by default: same orbit, same sun direction; the field differs by truncation
    np.testing.assert_array_equal(env.r_i_ref_m, env.r_i_m)
    np.testing.assert_allclose(env.sun_o_ref, env.sun_o, atol=1e-15)
    np.testing.assert_array_equal(env.A_oi_ref, env.A_oi)
    assert not np.allclose(env.mag_o_ref_T, env.mag_o_T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(env.mag_o_T, axis=1), np.linalg.norm(env.B_i_T, axis=1), rtol=1e-14)
    # beta angle of the preset: -8.0° (SCENARIO.md)
    h = np.cross(env.r_i_m, env.v_i_m_s)
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    s = env.sun_i_m / np.linalg.norm(env.sun_i_m, axis=1, keepdims=True)
    assert np.degrees(np.arcsin(np.sum(h * s, axis=1))).mean() == pytest.approx(-8.0, abs=0.05)


def test_orbit_at_rk4_stages(env):
    sat = parse_tle(*THESIS_TLE)
    t = (np.arange(0, 600)[:, None] + np.array([0.0, 0.05, 0.5, 0.95])[None, :]).ravel()
    r, v = env.orbit_at(t)
    jd = np.full(t.size, env.jd[0])
    fr = env.fr[0] + t / 86400.0
    r_ref, _ = propagate(sat, jd, fr)
    assert np.linalg.norm(r - r_ref, axis=1).max() < ORBIT_AT_TOL_M
    assert np.linalg.norm(v - position_rate(sat, jd, fr), axis=1).max() < 1e-3
    r_k, v_k = env.orbit_at(env.t_s[:10])
    np.testing.assert_allclose(r_k, env.r_i_m[:10], rtol=0, atol=1e-9)
    np.testing.assert_allclose(v_k, env.rdot_i_m_s[:10], rtol=0, atol=1e-12)
    assert env.orbit_at(env.t_s[-1])[0] == pytest.approx(env.r_i_m[-1], abs=1e-9)
    for bad in (-1.0, env.t_s[-1] + 1.0, np.nan):
        with pytest.raises(ValueError, match="orbit_at"):
            env.orbit_at(bad)


def test_n_steps_and_start_time():
    assert n_steps(thesis()) == 5671
    assert n_steps(thesis(duration_s=100.0)) == 100
    assert n_steps(thesis(n_orbits=2.0)) == 11342
    assert n_steps(thesis(dt_s=0.5)) == 11342
    assert n_steps(thesis(dt_s=0.5, duration_s=10.0)) == 20
    sat = parse_tle(*THESIS_TLE)
    assert start_time(thesis()) == (sat.jdsatepoch, sat.jdsatepochF)
    whole, frac = start_time(thesis(start_jd=2457930.25))
    assert (whole, frac) == (2457930.0, 0.25)
    env = precompute(thesis(start_jd=2457930.25, duration_s=10.0, dt_s=2.0))
    assert env.n == 5 and env.dt_s == 2.0
    np.testing.assert_array_equal(env.t_s, [0.0, 2.0, 4.0, 6.0, 8.0])
    assert np.all(env.jd == 2457930.0) and env.fr[0] == 0.25


def test_onboard_tle_differs_from_truth():
    l2_ob = _tle_with(THESIS_TLE[1], 43, " 29.3100")  # mean anomaly +0.01°: ~1.2 km along track
    s = thesis(duration_s=600.0)
    s = s.replace(orbit=OrbitConfig(*THESIS_TLE, onboard_tle_line1=THESIS_TLE[0], onboard_tle_line2=l2_ob))
    env = precompute(s)
    d = np.linalg.norm(env.r_i_ref_m - env.r_i_m, axis=1)
    assert 1.0e3 < d.mean() < 1.5e3
    ang = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", env.A_oi_ref[:, 2], env.A_oi[:, 2]), -1, 1)))
    assert 0.005 < ang.mean() < 0.015
    assert env.omega_o_ref_rad_s.shape == (600,)
    assert not np.array_equal(env.sun_o_ref, env.sun_o)


def test_external_field_truth_only_and_seeded():
    base = thesis(duration_s=3000.0)
    cfg = EnvironmentConfig(external_field_nT=100.0)
    env0 = precompute(base)
    env1 = precompute(base.replace(environment=cfg))
    env1b = precompute(base.replace(environment=cfg))
    env2 = precompute(base.replace(environment=cfg, seed=1))
    ext = (env1.B_i_T - env0.B_i_T) * 1e9
    rms = np.sqrt(np.mean(np.sum(ext * ext, axis=1)))
    assert 20.0 < rms < 250.0  # expected 100 nT; a 3000 s window of periods 0.5–6 h
    np.testing.assert_array_equal(env1.B_i_T, env1b.B_i_T)
    assert not np.allclose(env2.B_i_T, env1.B_i_T, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(env1.mag_o_ref_T, env0.mag_o_ref_T)  # the onboard model never sees it


# ------------------------------------------------------------------------------------------ bad input
def test_malformed_truth_and_onboard_tle():
    bad = THESIS_TLE[0][:68] + "0"
    with pytest.raises(TLEError, match=r"^orbit\.tle_line1: checksum"):
        precompute(thesis().replace(orbit=OrbitConfig(bad, THESIS_TLE[1])))
    with pytest.raises(TLEError, match=r"^orbit\.onboard_tle_line2: must be 69 characters"):  # at scenario load
        s = thesis(duration_s=10.0).replace(
            orbit=OrbitConfig(*THESIS_TLE, onboard_tle_line1=THESIS_TLE[0], onboard_tle_line2="2 99999 bad")
        )
        precompute(s)


def test_decayed_orbit_raises_orbit_error():
    l1 = _tle_with(THESIS_TLE[0], 53, " 50000-0")  # B* = 0.5: decays within weeks
    s = thesis().replace(orbit=OrbitConfig(l1, THESIS_TLE[1]), time=TimeConfig(dt_s=3600.0, duration_s=200 * 86400.0))
    with pytest.raises(
        OrbitError, match=r"^orbit\.tle: SGP4 error code [16] \(.*\) for satellite 99999 at epoch index"
    ):
        precompute(s)


def test_epoch_outside_igrf_validity():
    l1 = _tle_with(THESIS_TLE[0], 18, "31")  # epoch in 2031, after IGRF-14's 2030.0
    with pytest.raises(FieldModelError, match=r"^orbit\.tle_line1 \(TLE epoch; time\.start_jd unset\): date 2031"):
        precompute(thesis().replace(orbit=OrbitConfig(l1, THESIS_TLE[1])))
    with pytest.raises(FieldModelError, match=r"^time\.start_jd: date 1899-12-31"):
        precompute(thesis(start_jd=2415020.0))
    # starts inside, ends after 2030-01-01 00:00 (JD 2462502.5)
    with pytest.raises(FieldModelError, match=r"^time\.start_jd \+ run length \(run end\)"):
        precompute(thesis(start_jd=2462502.5 - 0.02))


def test_non_positive_or_too_short_time():
    with pytest.raises(ScenarioError, match=r"time\.dt_s"):
        thesis(dt_s=0.0)
    with pytest.raises(ScenarioError, match=r"time\.duration_s"):
        thesis(duration_s=-5.0)
    with pytest.raises(EnvironmentPrecomputeError, match=r"^time\.duration_s: the run .* shorter than half a step"):
        precompute(thesis(duration_s=0.4))
    with pytest.raises(EnvironmentPrecomputeError, match=r"^time\.n_orbits"):
        precompute(thesis(n_orbits=1e-5, dt_s=60.0))


def test_non_finite_result_is_named(monkeypatch):
    real = environment.moon_position_eic

    def broken(jd, fr):
        out = real(jd, fr)
        out[7, 1] = np.nan
        return out

    monkeypatch.setattr(environment, "moon_position_eic", broken)
    with pytest.raises(EnvironmentPrecomputeError, match=r"^environment\.moon_i_m: non-finite value at step 7"):
        precompute(thesis(duration_s=20.0))
