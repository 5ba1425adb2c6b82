"""IGRF through ppigrf against pyIGRF14, GMST against sgp4, truncation, validity, external field."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np
import ppigrf
import pyIGRF14.calculate
import pytest
from sgp4.propagation import gstime

from testbed.environment import precompute
from testbed.environment.magnetic import (
    IGRF_NODE_SPACING_S,
    FieldModelError,
    FieldModelExtrapolationWarning,
    check_igrf_date,
    external_field_eic,
    gmst_rad,
    igrf_eic,
    igrf_eic_degrees,
    igrf_eic_interpolated,
    igrf_validity,
    jd_to_datetime,
)
from testbed.frames import efc_dcm
from testbed.scenario import EnvironmentConfig, ScenarioError, thesis

# DESIGN.md: within 1 nT of pyIGRF14 (measured ≤ 0.18 nT; the residual is the two packages' different
# interpolation of the 5-yearly coefficients in time: pandas time-weighted vs decimal years).
IGRF_TOL_NT = 1.0
# sgp4's gstime adds jd + fr in one float (≈ 4e-10 day resolution ≈ 3e-9 rad of Earth rotation)
GMST_TOL_RAD = 1e-8
# SCENARIO.md: degree-10 truncation error ~11 nT median, ~31 nT max in LEO (measured on the preset orbit:
# 10.1 nT median, 27.1 nT max); a generous band that still catches a wrong or missing truncation.
TRUNC_MEDIAN_RANGE_NT = (5.0, 20.0)
TRUNC_MAX_RANGE_NT = (15.0, 60.0)
DATES = [
    dt.datetime(2001, 3, 1),
    dt.datetime(2017, 6, 20, 15, 30, 14),  # the thesis preset's epoch
    dt.datetime(2024, 11, 5, 6),
    dt.datetime(2029, 12, 1),
]


def _decimal_year(d: dt.datetime) -> float:
    y0, y1 = dt.datetime(d.year, 1, 1), dt.datetime(d.year + 1, 1, 1)
    return d.year + (d - y0) / (y1 - y0)


def _leo_points(n=300, seed=11):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    r = u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(6650e3, 7400e3, (n, 1))
    return r, rng.uniform(0.0, 2.0 * np.pi, n)


def _worst_vs_pyigrf14(r_i, gmst, b_i, date):
    """Largest |B_ours − B_pyIGRF14| (nT) over the points, compared in EFC (pyIGRF14 geocentric synthesis)."""
    A_fi = efc_dcm(gmst)
    r_f = np.einsum("nij,nj->ni", A_fi, r_i)
    b_f = np.einsum("nij,nj->ni", A_fi, b_i) * 1e9
    year = _decimal_year(date)
    worst = 0.0
    for rf, bf in zip(r_f, b_f, strict=True):
        rn = np.linalg.norm(rf)
        lat = np.degrees(np.arcsin(rf[2] / rn))
        lon = np.degrees(np.arctan2(rf[1], rf[0])) % 360.0
        # itype=2: geocentric input (radius km, geocentric latitude) and geocentric output
        # x north, y east, z down (pyIGRF14.calculate.igrf12syn docstring)
        x, y, z, _ = pyIGRF14.calculate.igrf12syn(year, 2, rn / 1e3, lat, lon)
        th, ph = np.radians(90.0 - lat), np.radians(lon)
        north = -np.array([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)])
        east = np.array([-np.sin(ph), np.cos(ph), 0.0])
        up = rf / rn
        ref = x * north + y * east - z * up
        worst = max(worst, float(np.linalg.norm(ref - bf)))
    return worst


@pytest.mark.parametrize("date", DATES, ids=[d.date().isoformat() for d in DATES])
def test_igrf_matches_pyigrf14(date):
    r_i, gmst = _leo_points()
    worst = _worst_vs_pyigrf14(r_i, gmst, igrf_eic(r_i, gmst, date), date)
    assert worst < IGRF_TOL_NT, worst


def test_gmst_matches_sgp4_gstime():
    jd = np.full(7, 2457925.0)
    fr = np.array([0.0, 0.146, 0.5, 0.9, 1.7, 35.2, -3000.4])
    ours = gmst_rad(jd, fr)
    ref = np.array([gstime(j + f) for j, f in zip(jd, fr, strict=True)])
    d = np.angle(np.exp(1j * (ours - ref)))
    assert np.abs(d).max() < GMST_TOL_RAD
    assert np.all((ours >= 0.0) & (ours < 2.0 * np.pi))


def test_field_magnitude_and_truncation_on_the_preset_orbit():
    env = precompute(thesis())
    b = np.linalg.norm(env.B_i_T, axis=1)
    assert 15e-6 < b.min() and b.max() < 60e-6  # LEO at ~500 km: ~18–52 µT
    d_nt = np.linalg.norm(env.mag_o_T - env.mag_o_ref_T, axis=1) * 1e9
    assert TRUNC_MEDIAN_RANGE_NT[0] < np.median(d_nt) < TRUNC_MEDIAN_RANGE_NT[1], np.median(d_nt)
    assert TRUNC_MAX_RANGE_NT[0] < d_nt.max() < TRUNC_MAX_RANGE_NT[1], d_nt.max()


def test_truncation_degrees():
    r, g = _leo_points(50)
    date = DATES[1]
    full = igrf_eic(r, g, date)
    np.testing.assert_array_equal(full, igrf_eic(r, g, date, 13))
    d10 = np.linalg.norm(full - igrf_eic(r, g, date, 10), axis=1)
    d1 = np.linalg.norm(full - igrf_eic(r, g, date, 1), axis=1)
    assert np.all(d10 < 100e-9) and np.median(d1) > 3e-6  # the dipole alone misses several µT


def test_date_outside_igrf_validity_raises():
    lo, hi = igrf_validity()
    assert (lo, hi) == (dt.datetime(1900, 1, 1), dt.datetime(2030, 1, 1))  # IGRF-14 as shipped by ppigrf
    r, g = _leo_points(3)
    with pytest.raises(FieldModelError, match=r"^time\.start_jd: date 2031-01-01 .* outside .* 1900-01-01"):
        igrf_eic(r, g, dt.datetime(2031, 1, 1), name="time.start_jd")
    with pytest.raises(FieldModelError, match="outside the IGRF model's validity"):
        check_igrf_date(dt.datetime(1899, 12, 31))
    for bad in (0, 14, 2.5, True):
        with pytest.raises(FieldModelError, match="igrf_max_degree"):
            igrf_eic(r, g, DATES[1], bad)


def test_jd_to_datetime():
    assert jd_to_datetime(2451545.0) == dt.datetime(2000, 1, 1, 12)
    d = jd_to_datetime(2457925.0, 0.146)
    assert abs((d - dt.datetime(2017, 6, 20, 15, 30, 14, 400000)).total_seconds()) < 1e-3


def test_external_field_rms_smooth_and_seeded():
    t = np.arange(0.0, 20 * 5671.0, 10.0)
    rms_nt = 100.0

    def draw(seed):
        return external_field_eic(t, rms_nt, np.random.default_rng(seed))

    b = draw(5)
    assert b.shape == (t.size, 3)
    np.testing.assert_array_equal(b, draw(5))
    assert not np.allclose(b, draw(6))
    rms = np.sqrt(np.mean(np.sum(b * b, axis=1))) * 1e9
    assert 0.6 * rms_nt < rms < 1.4 * rms_nt  # expected value rms_nt; a finite window of ~19 periods
    # slowly varying: periods ≥ 30 min, so the change over 10 s is < 2π·10/1800 of the amplitude
    step = np.abs(np.diff(b, axis=0)).max() * 1e9
    assert step < 2.0 * np.pi * 10.0 / 1800.0 * 2.0 * rms_nt
    np.testing.assert_array_equal(external_field_eic(t, 0.0, np.random.default_rng(0)), 0.0)


# ----------------------------------------------------------------------------- own synthesis, caching, grid
# The synthesis is ppigrf's (same Legendre functions, same sums) with cached coefficients: equal to
# ppigrf.igrf_gc to float64 round-off of ~5e4 nT sums (1e-11 relative).
SYNTH_TOL_NT = 1e-6
# issue 16: the interpolated field within 1 nT of the dense evaluation
INTERP_TOL_NT = 1.0


def test_synthesis_equals_ppigrf_and_reads_the_file_once(monkeypatch):
    r_i, gmst = _leo_points(200, seed=3)
    date = DATES[2]
    A_fi = efc_dcm(gmst)
    r_f = np.einsum("nij,nj->ni", A_fi, r_i)
    rn = np.linalg.norm(r_f, axis=1)
    theta = np.degrees(np.arccos(r_f[:, 2] / rn))
    phi = np.degrees(np.arctan2(r_f[:, 1], r_f[:, 0]))
    for deg in (13, 10, 1):
        br, bt, bp = (x[0] for x in ppigrf.igrf_gc(rn * 1e-3, theta, phi, date, max_degree=deg))
        b_f = np.einsum("nij,nj->ni", A_fi, igrf_eic(r_i, gmst, date, deg)) * 1e9
        st_, ct_ = np.sin(np.radians(theta)), np.cos(np.radians(theta))
        sp_, cp_ = np.sin(np.radians(phi)), np.cos(np.radians(phi))
        ref = np.stack([br * st_ * cp_ + bt * ct_ * cp_ - bp * sp_, br * st_ * sp_ + bt * ct_ * sp_ + bp * cp_,
                        br * ct_ - bt * st_], axis=-1)
        assert np.abs(b_f - ref).max() < SYNTH_TOL_NT
    # several degrees in one pass equal separate evaluations
    both = igrf_eic_degrees(r_i, gmst, date, (None, 10))
    np.testing.assert_allclose(both[0], igrf_eic(r_i, gmst, date), rtol=0, atol=1e-18)
    np.testing.assert_allclose(both[1], igrf_eic(r_i, gmst, date, 10), rtol=0, atol=1e-18)
    same = igrf_eic_degrees(r_i, gmst, date, (13, None))  # identical models: evaluated once, shared
    assert same[0] is same[1]
    np.testing.assert_array_equal(same[0], both[0])
    # the coefficient file is read once per process: no ppigrf read in further evaluations or a precompute
    calls = []
    monkeypatch.setattr(ppigrf.ppigrf, "read_shc", lambda *a, **k: calls.append(a))
    igrf_eic(r_i, gmst, DATES[0])
    precompute(thesis(duration_s=600.0))
    assert calls == []


def test_synthesis_chunks_do_not_change_the_field(monkeypatch):
    """Positions are synthesised in chunks of ``IGRF_CHUNK_SIZE`` (memory): one chunk, chunks of 7 and chunks of
    one position give the same bits (every sum runs over one position's terms)."""
    import testbed.environment.magnetic as magnetic

    r_i, gmst = _leo_points(50, seed=5)
    out = []
    for chunk in (10**6, 7, 1):
        monkeypatch.setattr(magnetic, "IGRF_CHUNK_SIZE", chunk)
        out.append(igrf_eic_degrees(r_i, gmst, DATES[1], (None, 10)))
    for other in out[1:]:
        for a, b in zip(out[0], other, strict=True):
            np.testing.assert_array_equal(a, b)


def _dense_and_interpolated(env, degrees, rows=None):
    rows = np.arange(env.n) if rows is None else rows
    dense = igrf_eic_degrees(env.r_i_m[rows], env.gmst_rad[rows], env.igrf_date, degrees)
    info: dict = {}
    interp = igrf_eic_interpolated(env.r_i_m, env.gmst_rad, env.t_s, env.igrf_date, degrees, info=info)
    return dense, [b[rows] for b in interp], info


def test_interpolated_field_within_1_nT_over_one_orbit():
    env = precompute(thesis())
    dense, interp, info = _dense_and_interpolated(env, (None, 10))
    assert info["stride"] == round(IGRF_NODE_SPACING_S / env.dt_s)  # the preset orbit needs no refinement
    for d, i in zip(dense, interp, strict=True):
        err = np.linalg.norm(d - i, axis=1).max() * 1e9
        assert err < INTERP_TOL_NT, err
    # precompute uses exactly this (truth degree 13, onboard degree 10 in the onboard ORC)
    np.testing.assert_array_equal(env.B_i_T, interp[0])
    np.testing.assert_allclose(env.mag_o_ref_T, np.einsum("nij,nj->ni", env.A_oi_ref, interp[1]), atol=1e-20)


def test_interpolated_field_within_1_nT_over_30_orbits():
    env = precompute(thesis(n_orbits=30.0))
    rows = np.random.default_rng(0).choice(env.n, 400, replace=False)
    rows = np.concatenate([rows, [0, env.n - 1, env.n - 2]])  # and the spline's end intervals
    dense, interp, _ = _dense_and_interpolated(env, (None,), rows)
    err = np.linalg.norm(dense[0] - interp[0], axis=1).max() * 1e9
    assert err < INTERP_TOL_NT, err


def test_interpolation_refines_the_grid_for_a_faster_varying_field():
    """A low eccentric orbit (perigee 262 km) with a coarse start (120 s) needs a finer grid: the midpoint
    check halves the spacing until the 1 nT bound holds."""
    from testbed.environment import TwoBodyOrbit

    orbit = TwoBodyOrbit.from_elements(6378137.0 + 1000e3, 0.1, 80.0, 30.0, 0.0, 0.0)
    t = np.arange(0.0, 3000.0, 1.0)
    s = orbit.sample(t)
    g = gmst_rad(np.full(t.size, 2457925.0), t / 86400.0)
    r_p = np.linalg.norm(s.r, axis=1).min() - 6378137.0
    assert r_p < 300e3
    info: dict = {}
    (interp,) = igrf_eic_interpolated(s.r, g, t, DATES[1], (None,), node_spacing_s=120.0, info=info)
    (dense,) = igrf_eic_degrees(s.r, g, DATES[1], (None,))
    assert info["stride"] < 120
    assert np.linalg.norm(dense - interp, axis=1).max() * 1e9 < INTERP_TOL_NT


# ----------------------------------------------------------------------------- field model beyond IGRF
def test_extrapolated_field_matches_the_official_secular_variation():
    """Past 2030 the extrapolation is the last model's SV: pyIGRF14 (a port of the official synthesis code,
    which itself extrapolates g_2025 + (t − 2025) ġ up to 2035) agrees within the oracle tolerance."""
    r_i, gmst = _leo_points(100, seed=5)
    for date in (dt.datetime(2031, 6, 1), dt.datetime(2034, 12, 1)):
        with pytest.raises(FieldModelError, match="igrf-extrapolated"):
            igrf_eic(r_i, gmst, date)
        b = igrf_eic(r_i, gmst, date, extrapolate=True)
        assert _worst_vs_pyigrf14(r_i, gmst, b, date) < IGRF_TOL_NT
    # continuity at the model's end, and identical to the plain model inside it
    end = dt.datetime(2030, 1, 1)
    np.testing.assert_array_equal(igrf_eic(r_i, gmst, end, extrapolate=True), igrf_eic(r_i, gmst, end))
    inside = dt.datetime(2027, 3, 1)
    np.testing.assert_array_equal(igrf_eic(r_i, gmst, inside, extrapolate=True), igrf_eic(r_i, gmst, inside))
    # never before the first epoch
    with pytest.raises(FieldModelError, match="1900-01-01"):
        igrf_eic(r_i, gmst, dt.datetime(1899, 6, 1), extrapolate=True)


@pytest.mark.filterwarnings("ignore::testbed.environment.StaleTLEWarning")  # the preset TLE is from 2017
def test_field_model_scenario_field_selects_extrapolation_with_a_warning():
    base = thesis(duration_s=120.0, start_jd=2463000.5)  # 2031-05-14, beyond IGRF-14
    with pytest.raises(FieldModelError, match=r"^time\.start_jd: date 2031-05-14.*field_model"):
        precompute(base)
    s = base.replace(environment=dataclasses.replace(base.environment, field_model="igrf-extrapolated"))
    with pytest.warns(FieldModelExtrapolationWarning, match=r"2031\.3.* 1\.3. years past .* \(2030\.0\)"):
        env = precompute(s)
    r_i, gmst = env.r_i_m[::30], env.gmst_rad[::30]
    assert _worst_vs_pyigrf14(r_i, gmst, env.B_i_T[::30], env.igrf_date) < IGRF_TOL_NT
    with pytest.raises(ScenarioError, match=r"environment\.field_model"):
        EnvironmentConfig(field_model="wmm")
