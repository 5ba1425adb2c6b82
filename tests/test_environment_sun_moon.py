"""Sun (thesis Eq 3.13) and moon (Vallado Algorithm 31) against skyfield + DE421, offline.

Geocentric apparent directions compared in the of-date frame: skyfield's true equator and equinox of date
(the analytic models are mean-of-date; the ≤ 0.005° of nutation between the two is part of the error).
Times are UTC Julian dates, converted for skyfield by its builtin leap-second table.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from testbed.environment.moon import moon_position_eic
from testbed.environment.sun import AU_M, JD_J2000, sun_position_eic

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # skyfield-data warns that its bundled finals2000A.all has "expired"
    import skyfield_data
    from skyfield import framelib
    from skyfield.api import Loader

# DESIGN.md oracle tolerances: the sun model reaches 0.0095–0.0099° over a year (measured here 0.0098° over
# the preset's year, 0.0129° at worst over 2000–2030); the moon 0.304–0.308° over the year DESIGN.md measured
# (from the author's 2020-03-16 epoch; measured here 0.310°).
SUN_TOL_DEG = 0.015
MOON_TOL_DEG = 0.35
# Vallado's moon is quoted at 0.3° in longitude and 0.2° in latitude; the direction error depends on the
# year (lunar perturbation phases): over the preset's year from 2017-06-20 it reaches 0.363°, over 2000–2030
# 0.382° (2008). The 0.35° of DESIGN.md does not hold for every year; this is the bound for the whole span.
MOON_TOL_ANY_YEAR_DEG = 0.40
PRESET_JD = 2457925.146
AUTHOR_JD = 2458925.146


@pytest.fixture(scope="module")
def sky():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load = Loader(skyfield_data.get_skyfield_data_path(), expire=False)
        ts = load.timescale(builtin=True)
        eph = load("de421.bsp")
    return ts, eph


def _angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def _skyfield_of_date(sky, body, jd_utc):
    ts, eph = sky
    t = ts.utc(2000, 1, 1, 12, 0, (jd_utc - JD_J2000) * 86400.0)
    pos = eph["earth"].at(t).observe(eph[body]).apparent()
    return pos.frame_xyz(framelib.true_equator_and_equinox_of_date).m.T


def _year(jd0, step_days=0.0913):
    return jd0 + np.arange(0.0, 365.25, step_days)  # ~4000 epochs, hours of day varying


def test_sun_within_tolerance_over_the_preset_year(sky):
    jd = _year(PRESET_JD)
    err = _angle_deg(sun_position_eic(jd), _skyfield_of_date(sky, "sun", jd))
    assert err.max() < SUN_TOL_DEG, err.max()


def test_sun_within_tolerance_2000_to_2030(sky):
    jd = JD_J2000 + np.arange(0.0, 30 * 365.25, 1.37)
    err = _angle_deg(sun_position_eic(jd), _skyfield_of_date(sky, "sun", jd))
    assert err.max() < SUN_TOL_DEG, err.max()


def test_sun_distance(sky):
    jd = _year(PRESET_JD, 3.0)
    r = np.linalg.norm(sun_position_eic(jd), axis=1)
    r_ref = np.linalg.norm(_skyfield_of_date(sky, "sun", jd), axis=1)
    # the 3-term distance series is good to ~1e-4 AU
    assert np.abs(r - r_ref).max() < 2e-4 * AU_M


def test_moon_within_tolerance_over_the_design_year(sky):
    jd = _year(AUTHOR_JD)
    err = _angle_deg(moon_position_eic(jd), _skyfield_of_date(sky, "moon", jd))
    assert err.max() < MOON_TOL_DEG, err.max()


def test_moon_within_tolerance_2000_to_2030(sky):
    jd = JD_J2000 + np.arange(0.0, 30 * 365.25, 0.411)
    err = _angle_deg(moon_position_eic(jd), _skyfield_of_date(sky, "moon", jd))
    assert err.max() < MOON_TOL_ANY_YEAR_DEG, err.max()
    preset = (jd >= PRESET_JD) & (jd < PRESET_JD + 365.25)
    assert err[preset].max() < MOON_TOL_ANY_YEAR_DEG


def test_moon_distance(sky):
    jd = _year(PRESET_JD, 0.5)
    r = np.linalg.norm(moon_position_eic(jd), axis=1)
    r_ref = np.linalg.norm(_skyfield_of_date(sky, "moon", jd), axis=1)
    # Vallado quotes ~1275 km for the parallax series; allow 1 % of the distance
    assert np.abs(r / r_ref - 1.0).max() < 0.01


def test_whole_plus_fraction_and_shapes():
    jd = np.full(5, 2457925.0)
    fr = np.linspace(0.0, 2.0, 5)
    np.testing.assert_allclose(sun_position_eic(jd, fr), sun_position_eic(jd + fr), rtol=1e-12)
    np.testing.assert_allclose(moon_position_eic(jd, fr), moon_position_eic(jd + fr), rtol=1e-11)
    assert sun_position_eic(2457925.146).shape == (3,)
    assert moon_position_eic(jd, fr).shape == (5, 3)


def test_thesis_j2000_typo_is_not_used():
    # with the thesis's printed 2452545 the sun would be 1000 days earlier: ~ 1000 × 0.9856°/day mod 360
    jd = PRESET_JD
    wrong = sun_position_eic(jd - 1000.0)
    assert _angle_deg(sun_position_eic(jd), wrong) > 30.0
    assert JD_J2000 == 2451545.0
