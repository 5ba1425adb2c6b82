"""Orbit sources (testbed.environment.orbit_source): two-body, tabulated, SGP4, callable; precompute(orbit=)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from testbed.environment import (
    OrbitError,
    SGP4Orbit,
    StaleTLEWarning,
    TabulatedOrbit,
    TwoBodyOrbit,
    precompute,
)
from testbed.environment.orbit import parse_tle, position_rate, propagate
from testbed.environment.orbit_source import MU_EARTH_M3_S2, TLE_AGE_WARN_DAYS, CallableOrbit, as_orbit
from testbed.scenario import THESIS_TLE, thesis

DATA = Path(__file__).parent / "data"
# Basilisk integrates the point-mass orbit with RK4 at 0.1 s: its position error over 5,800 s is far below
# 1 mm (the bound tests/test_dynamics.py already uses for the circular closed form)
BASILISK_ORBIT_TOL_M = 1e-3
# DOP853 at rtol 1e-13 over one orbit: integration error ~1e-6 m; the closed form is exact to round-off
ODE_TOL_M = 1e-3
# cubic Hermite between 10 s samples in LEO: error bound Δt⁴ max|r⁽⁴⁾| / 384 = Δt⁴ n⁴ |r| / 384 ≈ 2.7e-4 m
# (n = 1.1e-3 rad/s, |r| = 6,878 km); the bound with a factor ~2 for the eccentricity and the rounding
HERMITE_10S_TOL_M = 5e-4


def _two_body_ode(mu, r0, v0, t):
    def f(_, x):
        r = x[:3]
        return np.concatenate([x[3:], -mu * r / np.linalg.norm(r) ** 3])

    sol = solve_ivp(f, (t[0], t[-1]), np.concatenate([r0, v0]), t_eval=t, method="DOP853", rtol=1e-13,
                    atol=1e-9)
    return sol.y[:3].T, sol.y[3:].T


def test_two_body_matches_basilisk_point_mass_orbit():
    b = np.load(DATA / "basilisk_gg_reference.npz")
    orbit = TwoBodyOrbit(b["r0_N_m"], b["v0_N_m_s"], mu_m3_s2=float(b["mu_m3_s2"]))
    s = orbit.sample(b["t_s"])
    assert np.linalg.norm(s.r - b["r_BN_N_m"], axis=1).max() < BASILISK_ORBIT_TOL_M
    assert np.linalg.norm(s.v - b["v_BN_N_m_s"], axis=1).max() < BASILISK_ORBIT_TOL_M / 1000.0
    np.testing.assert_array_equal(s.v, s.rdot)
    np.testing.assert_allclose(orbit.period_s(), 2 * np.pi * np.sqrt(6_875_000.0**3 / float(b["mu_m3_s2"])),
                               rtol=1e-9)


def test_two_body_eccentric_orbit_against_numerical_integration():
    orbit = TwoBodyOrbit.from_elements(8_000e3, 0.15, 63.4, 40.0, 270.0, 10.0)
    t = np.linspace(0.0, 1.3 * orbit.period_s(), 400)
    s = orbit.sample(t)
    r_ode, v_ode = _two_body_ode(MU_EARTH_M3_S2, orbit.r0, orbit.v0, t)
    assert np.linalg.norm(s.r - r_ode, axis=1).max() < ODE_TOL_M
    assert np.linalg.norm(s.v - v_ode, axis=1).max() < ODE_TOL_M / 1000.0
    # elements: perigee radius a(1 − e) at true anomaly 0 is reached (here at −10° + one period)
    rn = np.linalg.norm(orbit.sample(np.linspace(0, orbit.period_s(), 20001)).r, axis=1)
    np.testing.assert_allclose([rn.min(), rn.max()], [8_000e3 * 0.85, 8_000e3 * 1.15], rtol=1e-7)
    # energy and angular momentum are invariants of the closed form (round-off only)
    energy = 0.5 * np.sum(s.v**2, axis=1) - MU_EARTH_M3_S2 / np.linalg.norm(s.r, axis=1)
    h = np.cross(s.r, s.v)
    assert np.ptp(energy) / abs(energy[0]) < 1e-12
    assert np.abs(h - h[0]).max() / np.linalg.norm(h[0]) < 1e-12


def test_two_body_rejects_unbound_orbits_and_bad_elements():
    with pytest.raises(OrbitError, match="not elliptic"):
        TwoBodyOrbit([7e6, 0, 0], [0, 11e3, 0])
    with pytest.raises(OrbitError, match=r"orbit\.e"):
        TwoBodyOrbit.from_elements(7e6, 1.0, 0, 0, 0, 0)
    with pytest.raises(OrbitError, match=r"orbit\.a_m"):
        TwoBodyOrbit.from_elements(-7e6, 0.0, 0, 0, 0, 0)


def test_tabulated_orbit_hermite_between_samples():
    exact = TwoBodyOrbit.from_elements(6_878e3, 0.001, 97.4, 275.0, 0.0, 30.0)
    t_tab = np.arange(0.0, 3001.0, 10.0)
    tab = exact.sample(t_tab)
    orbit = TabulatedOrbit(t_tab, tab.r, tab.v)
    t = np.arange(0.0, 3000.0, 0.7)
    s, e = orbit.sample(t), exact.sample(t)
    assert np.linalg.norm(s.r - e.r, axis=1).max() < HERMITE_10S_TOL_M
    # exact at the samples
    np.testing.assert_allclose(orbit.sample(t_tab).r, tab.r, rtol=0, atol=1e-8)
    np.testing.assert_allclose(orbit.period_s(), exact.period_s(), rtol=1e-12)
    with pytest.raises(OrbitError, match=r"orbit\.table: times .* leave the table's range"):
        orbit.sample([0.0, 3001.0])
    with pytest.raises(OrbitError, match="strictly increasing"):
        TabulatedOrbit([0.0, 0.0, 1.0], tab.r[:3], tab.v[:3])
    # a (t, r, v) tuple and a callable become sources
    assert isinstance(as_orbit((t_tab, tab.r, tab.v)), TabulatedOrbit)
    f = as_orbit(lambda tt: (exact.sample(tt).r, exact.sample(tt).v))
    assert isinstance(f, CallableOrbit)
    np.testing.assert_array_equal(f.sample(t).r, e.r)
    with pytest.raises(TypeError, match="orbit"):
        as_orbit(42)


def test_sgp4_orbit_is_todays_sgp4_and_warns_when_the_tle_is_stale():
    sat = parse_tle(*THESIS_TLE)
    orbit = SGP4Orbit(*THESIS_TLE)
    t = np.arange(0.0, 600.0, 1.0)
    jd0, fr0 = orbit.epoch_jd()
    s = orbit.sample(t)
    jd, fr = np.full(t.size, jd0), fr0 + t / 86400.0
    r, v = propagate(sat, jd, fr)
    np.testing.assert_array_equal(s.r, r)
    np.testing.assert_array_equal(s.v, v)
    np.testing.assert_array_equal(s.rdot, position_rate(sat, jd, fr))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        orbit.sample(t, (jd0, fr0 + TLE_AGE_WARN_DAYS - 1.0))
        orbit.sample(t, (jd0, fr0 - TLE_AGE_WARN_DAYS + 1.0))
    with pytest.warns(StaleTLEWarning, match=r"orbit\.tle: the run starts 31\.0 days from the TLE epoch"):
        orbit.sample(t, (jd0, fr0 + 31.0))
    assert orbit.period_s() == pytest.approx(5670.97, abs=0.01)


def test_precompute_with_a_two_body_orbit():
    base = thesis(duration_s=1200.0)
    sat_orbit = SGP4Orbit(*THESIS_TLE)
    s0 = sat_orbit.sample([0.0])
    orbit = TwoBodyOrbit(s0.r[0], s0.v[0])
    env = precompute(base, orbit=orbit)
    ref = orbit.sample(env.t_s)
    np.testing.assert_array_equal(env.r_i_m, ref.r)
    np.testing.assert_array_equal(env.rdot_i_m_s, ref.v)
    # the onboard orbit defaults to the truth orbit
    np.testing.assert_array_equal(env.r_i_ref_m, env.r_i_m)
    # two-body versus SGP4 from the same state: J2 and drag split them by km within 20 min, not by 100 km
    sgp = precompute(base)
    d = np.linalg.norm(env.r_i_m - sgp.r_i_m, axis=1)
    assert d[0] < 1e-6 and 10.0 < d[-1] < 100e3
    # one orbit by default: the run length comes from the source's period
    env1 = precompute(thesis(duration_s=None, n_orbits=0.5), orbit=orbit)
    assert env1.n == round(0.5 * orbit.period_s() / env1.dt_s)
    # an explicit onboard orbit (e.g. orbit-knowledge error)
    env2 = precompute(base, orbit=orbit, onboard_orbit=sat_orbit)
    np.testing.assert_array_equal(env2.r_i_ref_m, sgp.r_i_m)
    # arrays are accepted as they are by propagate: a (t, r, v) table (Hermite between its samples)
    rows = np.r_[0 : env.n : 10, env.n - 1]
    env3 = precompute(base, orbit=(env.t_s[rows], ref.r[rows], ref.v[rows]))
    assert np.linalg.norm(env3.r_i_m - env.r_i_m, axis=1).max() < HERMITE_10S_TOL_M
    with pytest.raises(OrbitError, match=r"orbit\.table"):
        precompute(base, orbit=TabulatedOrbit(ref.r[:2, 0] * 0 + [0.0, 1.0], ref.r[:2], ref.v[:2]))
