"""Eclipse: line-of-sight flag vs skyfield's is_sunlit, the preset's eclipse fraction, the conical model."""

from __future__ import annotations

import datetime as dt
import warnings

import numpy as np
import pytest

from testbed.environment import precompute
from testbed.environment.eclipse import R_EARTH_M, R_SUN_M, sun_centre_hidden, sunlit_fraction
from testbed.environment.magnetic import jd_to_datetime
from testbed.environment.orbit import parse_tle, propagate
from testbed.environment.sun import AU_M, sun_position_eic
from testbed.scenario import THESIS_TLE, EnvironmentConfig, thesis

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # skyfield-data warns that its bundled finals2000A.all has "expired"
    import skyfield_data
    from skyfield.api import EarthSatellite, Loader

# skyfield uses DE421 and the GCRS; our sun differs by ≤ 0.01°, i.e. ~0.03 s of shadow-boundary timing at
# 0.063°/s orbital rate (the boundary is grazing, so allow a few seconds around each transition).
TRANSITION_SLACK_STEPS = 3
# SCENARIO.md: the preset sees eclipse 37.7 % of the orbit (measured 0.3775).
PRESET_ECLIPSE_FRACTION = 0.377
PRESET_ECLIPSE_TOL = 0.005
# The penumbra lasts ~8 s per crossing here (measured 8.35 s: the sun's 0.53° diameter at the geometry's
# crossing rate); the cylindrical (centre-hidden) boundary lies inside it.
PENUMBRA_MAX_S = 15.0
# the half-disc boundary (ν = 0.5) is the centre-hidden boundary up to the Earth limb's curvature across the
# 0.27° solar radius (negligible): measured to coincide at the 0.05 s sampling.
HALF_DISC_TOL_S = 0.2


@pytest.fixture(scope="module")
def env():
    return precompute(thesis())


def test_line_of_sight_matches_skyfield_is_sunlit(env):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load = Loader(skyfield_data.get_skyfield_data_path(), expire=False)
        ts = load.timescale(builtin=True)
        eph = load("de421.bsp")
    times = [jd_to_datetime(a, b).replace(tzinfo=dt.UTC) for a, b in zip(env.jd, env.fr, strict=True)]
    sat = EarthSatellite(*THESIS_TLE, ts=ts)
    lit = np.asarray(sat.at(ts.from_datetimes(times)).is_sunlit(eph))
    transitions = np.flatnonzero(np.diff(env.eclipse.astype(np.int8))) + 1
    assert transitions.size == 2  # one shadow entry, one exit per orbit
    near = np.zeros(env.n, dtype=bool)
    for k in transitions:
        near[max(0, k - TRANSITION_SLACK_STEPS) : k + TRANSITION_SLACK_STEPS + 1] = True
    disagree = (~lit) != env.eclipse
    assert not np.any(disagree & ~near), np.flatnonzero(disagree & ~near)
    assert disagree.sum() <= 2 * TRANSITION_SLACK_STEPS  # measured: 0


def test_preset_eclipse_fraction(env):
    assert env.eclipse.mean() == pytest.approx(PRESET_ECLIPSE_FRACTION, abs=PRESET_ECLIPSE_TOL)


def _fine_entry(env, step_s=0.05):
    """Sunlit fraction and cylindrical flag at 0.05 s around the shadow entry and exit."""
    sat = parse_tle(*THESIS_TLE)
    out = []
    for k in np.flatnonzero(np.diff(env.eclipse.astype(np.int8))) + 1:
        t = env.t_s[k] + np.arange(-15.0, 15.0, step_s)
        jd = np.full(t.size, env.jd[0])
        fr = env.fr[0] + t / 86400.0
        r, _ = propagate(sat, jd, fr)
        sun = sun_position_eic(jd, fr)
        out.append((t, sunlit_fraction(r, sun), sun_centre_hidden(r, sun), env.eclipse[k]))
    return out


def test_conical_fraction_monotone_through_penumbra(env):
    for t, nu, hidden, entering in _fine_entry(env):
        if entering:
            assert nu[0] == 1.0 and nu[-1] == 0.0
            assert np.all(np.diff(nu) <= 1e-12)
        else:
            assert nu[0] == 0.0 and nu[-1] == 1.0
            assert np.all(np.diff(nu) >= -1e-12)
        pen = (nu > 0.0) & (nu < 1.0)
        assert 0.0 < pen.sum() * (t[1] - t[0]) < PENUMBRA_MAX_S
        # the centre-hidden boundary falls inside the penumbra, near ν = 0.5
        k_c = np.argmax(hidden != hidden[0])
        assert pen[k_c] or pen[k_c - 1]
        k_h = np.argmax((nu < 0.5) != (nu[0] < 0.5))
        assert abs(t[k_c] - t[k_h]) <= HALF_DISC_TOL_S


def test_conical_umbra_duration_close_to_cylindrical(env):
    dt_s = env.dt_s
    cyl = env.eclipse.sum() * dt_s
    umbra = (env.sunlit_fraction == 0.0).sum() * dt_s
    any_shadow = (env.sunlit_fraction < 1.0).sum() * dt_s
    assert umbra < cyl < any_shadow
    assert cyl - umbra <= PENUMBRA_MAX_S  # measured: 8 s (4 s of penumbra inside each side)
    assert any_shadow - cyl <= PENUMBRA_MAX_S


def test_conical_eclipse_model_flag():
    s = thesis(duration_s=6000.0)
    s = s.replace(environment=EnvironmentConfig(eclipse_model="conical"))
    env_c = precompute(s)
    np.testing.assert_array_equal(env_c.eclipse, env_c.sunlit_fraction < 1.0)
    assert env_c.eclipse.sum() > precompute(thesis(duration_s=6000.0)).eclipse.sum()


def test_shadow_geometry_cases():
    sun = np.array([AU_M, 0.0, 0.0])
    r = np.array(
        [
            [7.0e6, 0.0, 0.0],  # sub-solar: lit
            [-7.0e6, 0.0, 0.0],  # anti-solar: umbra
            [-7.0e6, 6.0e6, 0.0],  # behind, inside the cylinder
            [-7.0e6, 6.5e6, 0.0],  # behind, outside the cylinder
            [0.0, 7.0e6, 0.0],  # terminator plane, lit
        ]
    )
    hidden = sun_centre_hidden(r, sun)
    np.testing.assert_array_equal(hidden, [False, True, True, False, False])
    nu = sunlit_fraction(r, sun)
    assert nu[0] == 1.0 and nu[1] == 0.0 and nu[4] == 1.0
    assert np.all((nu >= 0.0) & (nu <= 1.0))
    # annular case: far behind the Earth the sun's disc is larger than the Earth's
    far = np.array([[-3.0e9, 0.0, 0.0]])
    b, a = np.arcsin(R_EARTH_M / 3.0e9), np.arcsin(R_SUN_M / (AU_M + 3.0e9))
    assert sunlit_fraction(far, sun)[0] == pytest.approx(1.0 - (b / a) ** 2, rel=1e-9)
