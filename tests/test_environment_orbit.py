"""Orbit: TLE validation, SGP4 against the Vallado verification vectors, period, Hermite interpolation."""

from __future__ import annotations

import importlib.resources

import numpy as np
import pytest

from testbed.environment.orbit import (
    OrbitError,
    TLEError,
    hermite_interpolate,
    orbit_period_s,
    parse_tle,
    position_rate,
    propagate,
    tle_checksum,
)
from testbed.scenario import THESIS_TLE

# tcppver.out prints positions to 1e-8 km (0.01 mm) and velocities to 1e-9 km/s: a correct propagation
# reproduces them to half a unit of the last printed digit (measured: 0.0050 mm, 0.0005 mm/s).
POS_TOL_M = 0.5e-5 + 1e-7
VEL_TOL_M_S = 0.5e-6 + 1e-8
# 20413's second run goes to tsince = 1,844,340 min (3.5 years): the JD fraction (~1280 days) is resolved
# to float64 ulp ≈ 2e-13 day ≈ 20 ns, i.e. ~0.1 mm at its ~5 km/s perigee speed (measured 0.16 mm).
FAR_TIME_MIN = 1.0e5
FAR_POS_TOL_M = 1.0e-3
# Cubic Hermite between 1 s samples: interpolation error ~ (ω Δt)⁴ r / 384 ≈ 3e-8 m in LEO, on top of
# SGP4's own numerical noise (~1e-5 m, measured 0.007 mm max); "sub-millimetre" is the DESIGN.md requirement.
HERMITE_TOL_M = 1.0e-3
HERMITE_VEL_TOL_M_S = 1.0e-4
# SGP4's velocity output differs from the derivative of its position by up to 2.4 cm/s in the thesis orbit
# (measured 0.0241 m/s max, 0.0094 m/s median); asserted as < 5 cm/s so a regression is seen.
SGP4_VELOCITY_INCONSISTENCY_M_S = 0.05

# Deliberately odd entries of SGP4-VER.TLE (documented by sgp4's own tests): the checksums of 33333 (both
# lines), 33334 (line 1) and 33335 (both lines) are wrong on purpose. We assert that parse_tle rejects them
# with a checksum error, then repair the checksum (sgp4.io.fix_checksum) and run them like the others.
BAD_CHECKSUM_SATS = {"33333", "33334", "33335"}
# 33334 fails SGP4 initialisation (error 3): tcppver.out's single line for it is a stale copy of the
# previous satellite's state (the C++ driver prints its unchanged buffer; sgp4's test replaces it with
# "(Use previous data line)"). We check that propagate raises OrbitError at the first epoch instead.
STALE_LINE_SATS = {"33334"}


def _verification_cases():
    tle = (importlib.resources.files("sgp4") / "SGP4-VER.TLE").read_text().splitlines()
    out = (importlib.resources.files("sgp4") / "tcppver.out").read_text().replace("\r", "").splitlines()
    blocks: list[tuple[str, list[list[float]]]] = []
    for line in out:
        if line.endswith("xx"):
            blocks.append((line.split()[0], []))
        elif line.strip():
            blocks[-1][1].append([float(x) for x in line.split()[:7]])
    lines = [ln for ln in tle if ln[:1] in ("1", "2")]
    pairs = list(zip(lines[0::2], lines[1::2], strict=True))
    assert len(pairs) == len(blocks) == 33
    cases = []
    for (l1, l2), (num, rows) in zip(pairs, blocks, strict=True):
        assert int(l1[2:7]) == int(num)
        # columns 70+ of line 2 hold this test's start/stop/step (minutes), not part of the TLE
        t0, t1, step = (float(x) for x in l2[69:].split())
        times, t = [], t0
        while t <= t1:  # the time list of sgp4's own test driver (generate_satellite_output)
            times.append(t)
            t += step
        if t - t1 < step - 1e-6:
            times.append(t1)
        if times[0] != 0.0:
            times.insert(0, 0.0)
        cases.append((l1, l2[:69], np.array(times), np.array(rows)))
    return cases


CASES = _verification_cases()


@pytest.mark.parametrize("case", CASES, ids=[c[0][2:7] + f"@{c[2][-1]:g}" for c in CASES])
def test_sgp4_vallado_verification(case):
    from sgp4.io import fix_checksum

    l1, l2, times, rows = case
    num = l1[2:7]
    if num in BAD_CHECKSUM_SATS:
        with pytest.raises(TLEError, match="checksum"):
            parse_tle(l1, l2)
        l1, l2 = fix_checksum(l1[:68]), fix_checksum(l2[:68])
    sat = parse_tle(l1, l2)
    whole, frac = np.divmod(times / 1440.0, 1.0)
    jd, fr = sat.jdsatepoch + whole, sat.jdsatepochF + frac
    err, _, _ = sat.sgp4_array(jd, fr)
    n_ok = int(np.argmax(err != 0)) if np.any(err) else len(times)
    if num in STALE_LINE_SATS:
        assert n_ok == 0 and len(rows) == 1
        with pytest.raises(OrbitError, match=r"error code 3 \(perturbed eccentricity"):
            propagate(sat, jd, fr)
        return
    # tcppver.out lists exactly the epochs before the first error
    assert len(rows) == n_ok
    np.testing.assert_allclose(rows[:, 0], times[:n_ok], rtol=0, atol=1e-6)
    if n_ok < len(times):
        with pytest.raises(OrbitError, match=rf"error code {int(err[n_ok])} \(") as info:
            propagate(sat, jd, fr)
        assert f"epoch index {n_ok}," in str(info.value)
        r, v = propagate(sat, jd[:n_ok], fr[:n_ok])
    else:
        r, v = propagate(sat, jd, fr)
    far = np.abs(times[:n_ok]) > FAR_TIME_MIN
    dr = np.abs(r - rows[:, 1:4] * 1e3).max(axis=1)
    dv = np.abs(v - rows[:, 4:7] * 1e3).max(axis=1)
    assert np.all(dr[~far] <= POS_TOL_M), dr.max()
    assert np.all(dr[far] <= FAR_POS_TOL_M), dr.max()
    assert np.all(dv <= VEL_TOL_M_S), dv.max()


def test_verification_set_has_the_expected_errors():
    # the seven error cases sgp4's own test expects: codes 1, 1, 6, 6, 4, 3, 6
    codes = []
    from sgp4.io import fix_checksum

    for l1, l2, times, _ in CASES:
        if l1[2:7] in BAD_CHECKSUM_SATS:
            l1, l2 = fix_checksum(l1[:68]), fix_checksum(l2[:68])
        sat = parse_tle(l1, l2)
        whole, frac = np.divmod(times / 1440.0, 1.0)
        err, _, _ = sat.sgp4_array(sat.jdsatepoch + whole, sat.jdsatepochF + frac)
        if np.any(err):
            codes.append(int(err[np.argmax(err != 0)]))
    assert codes == [1, 1, 6, 6, 4, 3, 6]


# ------------------------------------------------------------------------------------------ TLE checks
L1, L2 = THESIS_TLE


def _with(line: str, col: int, text: str, fix: bool = True) -> str:
    """Replace columns starting at 0-based ``col`` and (optionally) repair the checksum."""
    s = line[:col] + text + line[col + len(text) :]
    return s[:68] + str(tle_checksum(s)) if fix else s


def test_thesis_tle_parses():
    sat = parse_tle(L1, L2)
    assert sat.satnum_str == "99999"
    assert sat.jdsatepoch + sat.jdsatepochF == pytest.approx(2457925.146, abs=1e-9)
    assert parse_tle(L1 + "\n", L2 + "\r\n").satnum_str == "99999"


@pytest.mark.parametrize(
    ("line1", "line2", "message"),
    [
        (_with(L1, 68, "0", fix=False), L2, r"orbit\.tle_line1: checksum 0 does not match .*\(5\)"),
        (L1, _with(L2, 68, "3", fix=False), r"orbit\.tle_line2: checksum 3 does not match"),
        (L1[:68], L2, r"orbit\.tle_line1: must be 69 characters long, got 68"),
        (L1, L2 + " ", r"orbit\.tle_line2: must be 69 characters long, got 70"),
        (_with(L1, 0, "2"), L2, r"orbit\.tle_line1: line number \(column 1\) must be '1', got '2'"),
        (L1, _with(L2, 0, "1"), r"orbit\.tle_line2: line number \(column 1\) must be '2', got '1'"),
        (L2, L1, r"orbit\.tle_line1: line number"),
        (L1, _with(L2, 2, "99998"), r"orbit\.tle_line2: satellite number '99998' differs"),
        (_with(L1, 2, "9a999"), L2, r"orbit\.tle_line1: satellite number \(columns 3-7\) is malformed"),
        (L1, _with(L2, 8, " 97.4x00"), r"orbit\.tle_line2: inclination \(columns 9-16\) is not a number"),
        (L1, _with(L2, 8, "197.4000"), r"orbit\.tle_line2: inclination .* outside \[0\.0, 180\.0\]"),
        (L1, _with(L2, 26, "00009 0"), r"orbit\.tle_line2: eccentricity \(columns 27-33\) must be 7 digits"),
        (L1, _with(L2, 52, " 0.00000000"), r"orbit\.tle_line2: mean motion .* must be > 0"),
        (L1, _with(L2, 43, "369.3000"), r"orbit\.tle_line2: mean anomaly"),
        (_with(L1, 20, "171.646x0000"), L2, r"orbit\.tle_line1: epoch day \(columns 21-32\)"),
        (_with(L1, 18, "1x"), L2, r"orbit\.tle_line1: epoch year"),
        (_with(L1, 53, " 19400+x"), L2, r"orbit\.tle_line1: B\* drag term \(columns 54-61\)"),
        (_with(L1, 44, "000000-0"), L2, r"orbit\.tle_line1: second derivative of mean motion"),
        (_with(L1, 62, "x"), L2, r"orbit\.tle_line1: ephemeris type"),
        (_with(L1, 17, "x"), L2, r"orbit\.tle_line1: column 18 must be blank"),
    ],
)
def test_malformed_tle_raises_naming_the_field(line1, line2, message):
    with pytest.raises(TLEError, match=message):
        parse_tle(line1, line2)


def test_tle_error_names_the_onboard_tle():
    with pytest.raises(TLEError, match=r"^orbit\.onboard_tle_line1: checksum"):
        parse_tle(_with(L1, 68, "0", fix=False), L2, name="orbit.onboard_tle")
    assert issubclass(TLEError, ValueError) and issubclass(OrbitError, ValueError)


# ------------------------------------------------------------------------------------------ propagation
def test_decayed_orbit_raises_orbit_error_at_the_first_failing_epoch():
    # the thesis orbit with a huge drag term (B* = 0.5 /earth radii) decays within weeks
    sat = parse_tle(_with(L1, 53, " 50000-0"), L2)
    days = np.arange(0.0, 200.0, 1.0)
    err, _, _ = sat.sgp4_array(np.full(days.size, sat.jdsatepoch), sat.jdsatepochF + days)
    first = int(np.argmax(err != 0))
    assert err[first] != 0 and first > 0
    with pytest.raises(OrbitError) as info:
        propagate(sat, np.full(days.size, sat.jdsatepoch), sat.jdsatepochF + days, name="orbit.tle")
    msg = str(info.value)
    assert msg.startswith(f"orbit.tle: SGP4 error code {int(err[first])} (")
    assert f"epoch index {first}," in msg and f"({days[first] * 1440.0:.3f} min from the TLE epoch)" in msg


def test_propagate_units_and_shapes():
    sat = parse_tle(L1, L2)
    jd = np.full(3, sat.jdsatepoch)
    fr = sat.jdsatepochF + np.array([0.0, 60.0, 120.0]) / 86400.0
    r, v = propagate(sat, jd, fr)
    assert r.shape == v.shape == (3, 3)
    _, r_km, v_km_s = sat.sgp4(jd[1], fr[1])
    np.testing.assert_allclose(r[1], np.array(r_km) * 1e3, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v[1], np.array(v_km_s) * 1e3, rtol=0, atol=1e-12)
    assert 6.85e6 < np.linalg.norm(r[0]) < 6.90e6
    with pytest.raises(ValueError, match="finite"):
        propagate(sat, jd, fr * np.nan)


def test_orbit_period_from_mean_motion():
    sat = parse_tle(L1, L2)
    assert orbit_period_s(sat) == pytest.approx(86400.0 / 15.2355, rel=1e-12)
    assert round(orbit_period_s(sat)) == 5671


# ------------------------------------------------------------------------------------------ Hermite
def test_hermite_sub_millimetre_at_1s_steps_against_sgp4():
    sat = parse_tle(L1, L2)
    t = np.arange(0.0, 5671.0, 1.0)
    jd = np.full(t.size, sat.jdsatepoch)
    r, v_sgp4 = propagate(sat, jd, sat.jdsatepochF + t / 86400.0)
    v = position_rate(sat, jd, sat.jdsatepochF + t / 86400.0)
    inconsistency = np.linalg.norm(v - v_sgp4, axis=1).max()
    assert 0.0 < inconsistency < SGP4_VELOCITY_INCONSISTENCY_M_S, inconsistency
    # RK4 stage times of 10 substeps: tau = j/20, j = 1..19, plus random points
    tau = np.concatenate([np.arange(1, 20) / 20.0, np.random.default_rng(3).uniform(0, 1, 31)])
    tq = (t[:-1, None] + tau[None, :]).ravel()
    k = np.repeat(np.arange(t.size - 1), tau.size)
    ri, vi = hermite_interpolate(r[k], v[k], r[k + 1], v[k + 1], 1.0, np.tile(tau, t.size - 1))
    rq, vq = propagate(sat, np.full(tq.size, sat.jdsatepoch), sat.jdsatepochF + tq / 86400.0)
    err_r = np.linalg.norm(ri - rq, axis=1).max()
    vq = position_rate(sat, np.full(tq.size, sat.jdsatepoch), sat.jdsatepochF + tq / 86400.0)
    err_v = np.linalg.norm(vi - vq, axis=1).max()
    assert err_r < HERMITE_TOL_M, err_r
    assert err_v < HERMITE_VEL_TOL_M_S, err_v


def test_hermite_matches_end_points_and_broadcasts():
    rng = np.random.default_rng(0)
    r0, v0, r1, v1 = rng.normal(size=(4, 5, 3))
    for tau, (re, ve) in ((0.0, (r0, v0)), (1.0, (r1, v1))):
        r, v = hermite_interpolate(r0, v0, r1, v1, 2.0, np.full(5, tau))
        np.testing.assert_allclose(r, re, atol=1e-12)
        np.testing.assert_allclose(v, ve, atol=1e-12)
    # a cubic polynomial is reproduced exactly
    c = rng.normal(size=(4, 3))

    def p(t):
        return c[0] + c[1] * t + c[2] * t**2 + c[3] * t**3

    def dp(t):
        return c[1] + 2 * c[2] * t + 3 * c[3] * t**2

    r, v = hermite_interpolate(p(1.0), dp(1.0), p(3.0), dp(3.0), 2.0, np.array([0.3, 0.7]))
    np.testing.assert_allclose(r, [p(1.6), p(2.4)], atol=1e-12)
    np.testing.assert_allclose(v, [dp(1.6), dp(2.4)], atol=1e-12)
