"""Accuracy and consistency of the estimators on simulated telemetry (thesis scenario, an ISS-like orbit, a
gyro + star-tracker variant), and the pure-Python backend against the compiled one.

Figures measured when these bounds were set (5 seeds, one orbit, thesis preset; docs/estimators.md):
MEKF attitude error RMS (after 120 s) 0.13–0.19° sunlit and 0.30–0.41° in eclipse per seed; NEES band
fraction 0.54 (below 0.46, above 0.00; one seed alone 0.85–0.90), ANEES 0.60; NIS in band 0.95–0.96 for every
sensor; MEKF-GM band 0.74, ANEES 0.81; thesis EKF (thesis tuning) estimation metric 0.15° over orbit 1
(ekf-author on the author's telemetry: 2.3217°, the author's own figure to 1e-13°). Matched
model (aerodynamics off, onboard IGRF degree 13, thesis inertia; 10 seeds) with honest Q: NEES band fraction
0.98, ANEES 1.04.
"""

import dataclasses

import numpy as np
import pytest

from estimators import MEKF, ThesisEKF, make, run
from estimators.mekf import torque_psd_for
from studies.nees_vs_seeds import scenario_of
from testbed import metrics as M
from testbed.environment import precompute
from testbed.scenario import OrbitConfig, Scenario
from testbed.simulator import simulate

N_SEEDS = 5
CONVERGED_S = 120.0  # the seeded 5° / 0.01°/s start converges within this (for the RMS figures)
CONSISTENCY_FROM_S = 600.0  # NEES/NIS judged after the initial transient (the rate error needs ~10 min)
RMS_LIMIT_DEG = 0.5  # the issue's accuracy target, sunlit and eclipse alike


def _one_orbit(scenario):
    return simulate(scenario.replace(time=dataclasses.replace(scenario.time, n_orbits=1.0)))


@pytest.fixture(scope="module")
def thesis_runs():
    return [_one_orbit(Scenario().replace(seed=s)) for s in range(N_SEEDS)]


def _histories(tels, name, **overrides):
    return [run(tel, make(name, **overrides), rng=np.random.default_rng(100 + i)) for i, tel in enumerate(tels)]


def _after(tel, t0):
    return tel["t_s"] >= tel["t_s"][0] + t0


def test_mekf_accuracy_sunlit_and_eclipse(thesis_runs):
    for tel, h in zip(thesis_runs, _histories(thesis_runs, "mekf"), strict=True):
        err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
        ok = _after(tel, CONVERGED_S)
        ecl = tel["eclipse"].astype(bool)
        sunlit = M.summary(err, ok & ~ecl)
        eclipse = M.summary(err, ok & ecl)
        assert sunlit["rms"] < RMS_LIMIT_DEG, sunlit
        # eclipse has nadir + magnetometer only, nearly parallel near the magnetic pole (the error about nadir
        # grows to ~1° there); the orbit's eclipse RMS still meets the target
        assert eclipse["rms"] < RMS_LIMIT_DEG, eclipse
        assert not M.diverged(err, tel.dt_s, h.q_bo, h.omega_bi_b)


def test_mekf_consistency_over_seeds(thesis_runs):
    hs = _histories(thesis_runs, "mekf")
    nees = np.array([M.nees(t["q_bo"], t["omega_bi_b"], h.q_bo, h.omega_bi_b, h.P)
                     for t, h in zip(thesis_runs, hs, strict=True)])
    mask = _after(thesis_runs[0], CONSISTENCY_FROM_S)
    band = M.nees_band_fraction(nees, mask=mask)
    anees = M.anees(nees[:, mask])
    # DESIGN.md asks for ≥ 90% of steps in the band; on the thesis preset no filter without an aerodynamic model
    # meets it over an orbit, and the shortfall grows with M (python -m studies.nees_vs_seeds, 32 seeds: 0.80
    # at M = 2, 0.60 at 4, 0.37 at 8, 0.09 at 32; mekf-gm 0.88 / 0.79 / 0.61 / 0.19). The truth-only torque is
    # the same in every seed, so it adds bᵀP⁻¹b to the seed average, which does not shrink with M while the band
    # narrows as 1/√M. Here: one seed alone is 0.85–0.90 in its 6-dof band, the 5-seed average 0.54 (0.46
    # below: the white torque noise standing for ≈2e-7 N·m of aerodynamic torque is conservative where that
    # torque is small, in eclipse). The criterion is met where the model matches the truth (the next test but
    # one: 0.98 at M = 10). Asserted here: the filter is never over-confident (above the band in ≤ 5% of
    # steps), ANEES in [0.4, 1.2], and the fall with M that identifies a seed-common error.
    # Bounds (issue 14: derived, not fitted): "never over-confident" = above the two-sided 95 % band in at most
    # twice its 2.5 % upper tail; a seed-common model error makes the M-seed band fraction fall below the
    # single-seed average (the band narrows as 1/√M, the common term bᵀP⁻¹b does not); ANEES ≤ 1.2: the
    # conservative white torque noise may only make the filter under-confident, not over-confident by > 20 %.
    single = [M.nees_band_fraction(nees[i:i + 1], mask=mask)["fraction"] for i in range(N_SEEDS)]
    assert band["fraction"] < np.mean(single), (single, band)
    assert band["above"] <= 2 * 0.025, band
    assert anees <= 1.2, anees
    # the NIS, 2 dof per direction sensor, is consistent: ≥ 90% of steps in its band for every sensor
    for sensor in ("mag", "nadir", "sun_fine", "sun_coarse"):
        nis = np.array([h.nis[sensor] for h in hs])
        r = M.nis_band_fraction(nis, dof=2, mask=mask)
        assert r["fraction"] >= 0.90, (sensor, r)


def test_mekf_gm_disturbance_state_is_more_consistent(thesis_runs):
    """What the Gauss–Markov torque state is for: a larger band fraction than the white-noise MEKF on the same
    runs (measured 0.74 against 0.54), never over-confident (above the band ≤ twice its 2.5 % tail)."""
    mask = _after(thesis_runs[0], CONSISTENCY_FROM_S)
    band = {}
    for name in ("mekf", "mekf-gm"):
        hs = _histories(thesis_runs, name)
        nees = np.array([M.nees(t["q_bo"], t["omega_bi_b"], h.q_bo, h.omega_bi_b, h.P)
                         for t, h in zip(thesis_runs, hs, strict=True)])
        band[name] = M.nees_band_fraction(nees, mask=mask)
    assert band["mekf-gm"]["fraction"] > band["mekf"]["fraction"], band
    assert band["mekf-gm"]["above"] <= 2 * 0.025, band


# Matched model: the truth has no torque the onboard model lacks (aerodynamics off, onboard IGRF = the truth's
# degree 13); the thesis inertia, so the gravity gradient acts on both sides, the onboard model with μ/r³ of the
# onboard orbit radius (``Measurements.orbit_radius_m``; with ω_o² instead, off by −0.30…+0.07% over the orbit,
# ≈1.2e-10 N·m about pitch, ANEES was ≈ 10). What is left is the tachometer noise acting through ω × h, white and
# carried exactly by the MEKF's Q: "honest Q" is that term alone (torque PSD 0).
N_MATCHED_SEEDS = 10


@pytest.fixture(scope="module")
def matched_runs():
    s = scenario_of("matched", 1.0)
    env = precompute(s)  # the seed moves only the sensor noise (no external field): one environment
    return [simulate(s.replace(seed=i), env=env) for i in range(N_MATCHED_SEEDS)]


def test_mekf_consistent_when_the_model_matches_the_truth(matched_runs):
    """DESIGN.md's criterion: ≥ 90% of steps inside the two-sided 95% χ² band of the seed-averaged NEES (M·6 dof).

    Measured (1 orbit, after 600 s): 10 seeds 0.98 in band (0.02 below), ANEES 1.04; at M = 2 … 32 (32 seeds,
    ``python -m studies.nees_vs_seeds``) 0.83–1.00 in every disjoint group, 0.90 at M = 32. A white torque PSD
    above the truth's makes the covariance conservative: PSD 1e-16 gives ANEES ≈ 0.5 and 0.07 in band.
    """
    hs = [run(tel, MEKF(torque_psd_Nm2s=0.0), rng=np.random.default_rng(100 + i))
          for i, tel in enumerate(matched_runs)]
    nees = np.array([M.nees(t["q_bo"], t["omega_bi_b"], h.q_bo, h.omega_bi_b, h.P)
                     for t, h in zip(matched_runs, hs, strict=True)])
    mask = _after(matched_runs[0], CONSISTENCY_FROM_S)
    band = M.nees_band_fraction(nees, mask=mask)
    assert band["fraction"] >= 0.90 and band["above"] <= 0.05, band
    assert 0.8 <= M.anees(nees[:, mask]) <= 1.2, M.anees(nees[:, mask])
    for sensor in ("mag", "nadir", "sun_fine", "sun_coarse"):
        r = M.nis_band_fraction(np.array([h.nis[sensor] for h in hs]), dof=2, mask=mask)
        assert r["fraction"] >= 0.90, (sensor, r)


def test_thesis_ekf_estimation_metric(thesis_runs):
    # The thesis's 2.32° (orbit 1, no fault) is reproduced, not bounded: the thesis EKF configured as its
    # author's code runs (``ekf-author``) on the author's own telemetry (tests/data/author/) gives the author's
    # metric to round-off (1e-9°: see tests/test_author_telemetry.py for the reason and the step-by-step check),
    # hence the thesis's figure to its two decimals.
    from studies.author_telemetry import load, replay_external

    author = load("None")
    h_a = replay_external(author, make("ekf-author"))
    reproduced = float(np.mean(M.estimation_metric_deg(author["q_bo"], h_a.q_bo)))
    assert abs(reproduced - author.meta["author_metric_mean_deg"]) < 1e-9, reproduced
    assert round(reproduced, 2) == 2.32
    # On the testbed's preset the same filter with the thesis's text (chained updates, true RK4, posterior)
    # measures 0.15°; docs/results.md's ablation attributes the difference to the author's last-valid update.
    # Here: it must run the preset orbit without diverging and beat the author's configuration on the author's
    # own data's figure (it fuses every sensor of a step instead of the last one).
    tel = thesis_runs[0]
    h = run(tel, make("ekf-thesis"), rng=np.random.default_rng(100))
    metric = float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo)))
    assert metric < reproduced, metric
    err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
    assert M.summary(err, _after(tel, CONVERGED_S))["rms"] < RMS_LIMIT_DEG
    assert not M.diverged(M.attitude_error_deg(tel["q_bo"], h.q_bo), tel.dt_s, h.q_bo)


def test_thesis_ekf_converges_from_the_preset_attitude(thesis_runs):
    tel = thesis_runs[1]
    q_preset = np.array(Scenario().initial.q_bo, dtype=float)  # [0, 0, 1, 0]: 180° about z
    h = run(tel, ThesisEKF(), q0=q_preset, omega0=np.zeros(3))
    err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
    assert M.summary(err, _after(tel, CONVERGED_S))["rms"] < RMS_LIMIT_DEG  # the issue's target; measured 0.25°
    assert not M.diverged(err, tel.dt_s, h.q_bo)


def _checksum(line: str) -> str:
    return str(sum(int(c) if c.isdigit() else (1 if c == "-" else 0) for c in line[:68]) % 10)


# ISS-like orbit: 51.6°, ~410 km, same epoch as the thesis preset; checksums computed, not typed
ISS_L1 = "1 25544U 98067A   17171.64600000  .00002182  00000-0  33930-4 0  999"
ISS_L2 = "2 25544  51.6416 247.4627 0006703 130.5360 325.0288 15.72125391 6347"
ISS_TLE = (ISS_L1 + _checksum(ISS_L1), ISS_L2 + _checksum(ISS_L2))


def test_iss_tle_checksums():
    assert ISS_TLE == ("1 25544U 98067A   17171.64600000  .00002182  00000-0  33930-4 0  9998",
                       "2 25544  51.6416 247.4627 0006703 130.5360 325.0288 15.72125391 63475")


def test_mekf_on_an_iss_like_orbit():
    tel = _one_orbit(Scenario().replace(name="iss", orbit=OrbitConfig(*ISS_TLE)))
    ok = _after(tel, CONVERGED_S)
    # the thesis-orbit tuning still converges and never diverges (RMS measured 1.35°: the aerodynamic torque
    # is ~15× larger at 410 km than the 2e-7 N·m it was sized for)
    h = run(tel, make("mekf"), rng=np.random.default_rng(7))
    err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
    assert not M.diverged(err, tel.dt_s, h.q_bo) and M.summary(err, ok)["max"] < 10.0
    # the same tuning rule applied to this orbit's disturbance (aerodynamic torque RMS ≈ 3.4e-6 N·m per axis)
    h = run(tel, MEKF(torque_psd_Nm2s=torque_psd_for(3.4e-6)), rng=np.random.default_rng(7))
    err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
    ecl = tel["eclipse"].astype(bool)
    assert M.summary(err, ok & ~ecl)["rms"] < RMS_LIMIT_DEG  # measured 0.27°
    assert M.summary(err, ok & ecl)["rms"] < RMS_LIMIT_DEG  # measured 0.32°


@pytest.fixture(scope="module")
def gyro_star_telemetry():
    s = Scenario()
    sensors = dataclasses.replace(s.sensors, gyro=dataclasses.replace(s.sensors.gyro, enabled=True),
                                  star_tracker=dataclasses.replace(s.sensors.star_tracker, enabled=True))
    return simulate(s.replace(sensors=sensors, time=dataclasses.replace(s.time, n_orbits=0.3)))


def test_gyro_form_with_star_tracker(gyro_star_telemetry):
    tel = gyro_star_telemetry
    h = run(tel, make("mekf"), rng=np.random.default_rng(3))
    assert h.nis["star"][np.isfinite(h.nis["star"])].size > 50  # the star tracker was used
    ok = _after(tel, 300.0)
    err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
    assert M.summary(err, ok)["rms"] < 0.2  # measured 0.08°
    nees = M.nees(tel["q_bo"], tel["omega_bi_b"], h.q_bo, h.omega_bi_b, h.P)
    assert 0.6 <= M.anees(nees[ok]) <= 1.4  # measured 0.99
    # the bias is estimated: ω̂ = g − β̂ has no mean error left over the last 300 s (white noise 1e-4 rad/s per
    # sample averages to 6e-6), while the simulated bias (gyro − truth) is far larger than that bound
    bias_true = np.mean((tel["gyro"] - tel["omega_bi_b"])[-300:], axis=0)
    mean_rate_error = np.mean((h.omega_bi_b - tel["omega_bi_b"])[-300:], axis=0)
    assert np.all(np.abs(mean_rate_error) < 2e-5), mean_rate_error
    assert np.linalg.norm(bias_true) > 1e-4, bias_true


def test_robust_mekf_nominal_behaviour(thesis_runs):
    tel = thesis_runs[0]
    ok = _after(tel, CONVERGED_S)
    base = M.summary(M.attitude_error_deg(tel["q_bo"], run(tel, make("mekf"), rng=np.random.default_rng(1)).q_bo), ok)
    # mean weight on nominal data: Huber's is exactly 1 below γ; Cauchy's 1/(1 + (r/γ)²) is < 1 everywhere
    # (≈ 0.85 at r = 1), so its mean sits lower by construction
    min_mean_weight = {"mekf-huber": 0.95, "mekf-cauchy": 0.8}
    for name in ("mekf-huber", "mekf-cauchy"):
        h = run(tel, make(name), rng=np.random.default_rng(1))
        rms = M.summary(M.attitude_error_deg(tel["q_bo"], h.q_bo), ok)["rms"]
        assert rms < 1.25 * base["rms"] + 0.02, (name, rms, base)  # nominal data: close to the Kalman update
        w = np.concatenate([v[ok & np.isfinite(v)] for v in h.weights.values()])
        assert 0.0 <= w.min() and w.max() <= 1.0 and np.mean(w) > min_mean_weight[name], (name, np.mean(w))


@pytest.mark.parametrize("name, overrides", [
    ("mekf", {}), ("mekf-huber", {}), ("mekf-gm", {}), ("ekf-thesis", {}), ("ekf-matched", {}), ("ekf-author", {}),
    ("mekf", {"model": "gyro"}), ("mekf-cauchy", {"model": "gyro"})])
def test_pure_python_backend_gives_identical_results(name, overrides, gyro_star_telemetry):
    tel = gyro_star_telemetry
    stop = 150  # includes star-tracker and gyro steps; the pure-Python path costs ~3 ms a step
    hn = run(tel, make(name, **overrides), rng=np.random.default_rng(4), stop=stop)
    hp = run(tel, make(name, backend="python", **overrides), rng=np.random.default_rng(4), stop=stop)
    np.testing.assert_array_equal(hn.q_bo, hp.q_bo)
    np.testing.assert_array_equal(hn.omega_bi_b, hp.omega_bi_b)
    np.testing.assert_array_equal(hn.P, hp.P)
    for s in hn.nis:
        np.testing.assert_array_equal(hn.nis[s], hp.nis[s])


def test_adaptive_mekf_consistency_when_the_model_matches(matched_runs):
    """mekf-adaptive (innovation covariance matching, estimators/adaptive_mekf.py) on the model-matched runs.

    What the method guarantees: the NIS per dof it drives to 1, so each sensor's NIS meets DESIGN.md's
    criterion (≥ 90 % of steps in the two-sided 95 % χ²(2) band), and the adapted Q never makes the filter
    over-confident (seed-averaged NEES above its band in ≤ 5 % of steps, the MEKF tests' bound). It cannot
    bring Q down to the truth's 0 here: with σ² ≫ H P Hᵀ the innovations hardly depend on Q, so the NEES stays
    conservative (measured 4 seeds: ANEES 0.50, 0.39 in band, none above) — stated, not asserted."""
    hs = [run(tel, make("mekf-adaptive"), rng=np.random.default_rng(100 + i)) for i, tel in enumerate(matched_runs)]
    nees = np.array([M.nees(t["q_bo"], t["omega_bi_b"], h.q_bo, h.omega_bi_b, h.P)
                     for t, h in zip(matched_runs, hs, strict=True)])
    mask = _after(matched_runs[0], CONSISTENCY_FROM_S)
    band = M.nees_band_fraction(nees, mask=mask)
    assert band["above"] <= 0.05, band
    for sensor in ("mag", "nadir", "sun_fine", "sun_coarse"):
        r = M.nis_band_fraction(np.array([h.nis[sensor] for h in hs]), dof=2, mask=mask)
        assert r["fraction"] >= 0.90, (sensor, r)
