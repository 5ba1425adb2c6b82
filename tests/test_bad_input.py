"""Bad input (issue 17 items 4 and 6): scenario files, TLEs and measurements, each probe asserting the error
that names the field or the documented recovery (DESIGN.md "Bad input"; ``docs/conventions.md``, "Input
contracts"). The CLI and result-file probes are in ``tests/test_bad_input_cli.py``.

Measurement-path policy under test (``estimators._base``): a valid-flagged direction measurement that is NaN,
Inf, zero, subnormal or of a length outside ``DIRECTION_LENGTH_RANGE`` (1e200) is left out of the update and
counted (``Estimate.extra["rejected"]``, ``EstimateHistory.n_rejected``); the estimate stays finite. An
onboard *model* input (reference vector, σ) that is bad raises ``ValueError`` naming it.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

import anomalies  # also installs the [[anomalies]] validator
import estimators
from estimators import ESTIMATORS, make, run
from estimators._base import DIRECTION_LENGTH_RANGE, direction_length, usable_directions
from testbed import scenario as sc
from testbed.environment import precompute
from testbed.environment.orbit import OrbitError
from testbed.interfaces import DIRECTION_SENSORS, Measurements
from testbed.replay import ReplayInputs
from testbed.simulator import simulate

L1, L2 = sc.THESIS_TLE
N_STEPS = 120  # 2 min at 1 s: enough for every estimator to take its measurement updates


def _short(s: sc.Scenario, duration_s: float = float(N_STEPS)) -> sc.Scenario:
    return s.replace(time=dataclasses.replace(s.time, duration_s=duration_s))


def _checksum(line: str) -> str:
    """``line`` (68 characters) with its mod-10 checksum appended."""
    return line + str(sum(int(c) if c.isdigit() else (c == "-") for c in line[:68]) % 10)


@pytest.fixture(scope="module")
def tel():
    return simulate(_short(sc.Scenario()))


# ------------------------------------------------------------------------------------------ scenario files
@pytest.mark.parametrize(
    ("toml", "message"),
    [
        # bad types
        ("[time]\nsubsteps = 1.5", "time.substeps: must be an integer"),
        ("[sensors.nadir]\nenabled = 'yes'", "sensors.nadir.enabled: must be true or false"),
        ("[spacecraft]\nmass_kg = '20'", "spacecraft.mass_kg: must be a number"),
        ("seed = true", "seed: must be an integer"),
        ("[sensors]\nfine_sun = 3", "sensors.fine_sun: must be a table"),
        # unknown keys
        ("[sensors.fine_sun]\nsigmaa = 0.001", "sensors.fine_sun.sigmaa: unknown field"),
        ("[sensor]\nenabled = true", "sensor: unknown field"),
        # inertia
        ("[spacecraft]\ninertia_kg_m2 = [[1.0, 0.0], [0.0, 1.0]]", "spacecraft.inertia_kg_m2"),
        ("[spacecraft]\ninertia_kg_m2 = [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.3]]",
         "spacecraft.inertia_kg_m2: principal moments"),
        ("[spacecraft]\ninertia_kg_m2 = [[0.4, 0.01, 0.0], [0.0, 0.45, 0.0], [0.0, 0.0, 0.3]]",
         "spacecraft.inertia_kg_m2: must be symmetric"),
        ("[spacecraft]\ninertia_kg_m2 = [[0.4, 0.0, 0.0], [0.0, nan, 0.0], [0.0, 0.0, 0.3]]",
         "spacecraft.inertia_kg_m2: must be finite"),
        ("[spacecraft]\ninertia_kg_m2 = [[0.4, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.3]]",
         "spacecraft.inertia_kg_m2: must be positive definite"),
        # noise σ (> 0 always; noise_free = true is the noise-free switch)
        ("[sensors.fine_sun]\nsigma = 0.0", "sensors.fine_sun.sigma: must be > 0"),
        ("[sensors.magnetometer]\nsigma = -0.01", "sensors.magnetometer.sigma: must be > 0"),
        ("[sensors.nadir]\nsigma = nan", "sensors.nadir.sigma: must be finite"),
        ("[sensors.star_tracker]\nsigma = 0.0", "sensors.star_tracker.sigma: must be > 0"),
        # [[anomalies]] entries
        ("[[anomalies]]\nname = 'glitch'", "anomalies[0]: anomalies.name: unknown anomaly 'glitch'"),
        ("[[anomalies]]\nname = 'bias'\nmagnitud = 0.01", "anomalies[0]: bias.magnitud: unknown parameter"),
        ("[[anomalies]]\nname = 'drift'\nrate_per_s = [1.0]", "anomalies[0]: drift.rate_per_s: must be a number"),
        ("[[anomalies]]\nname = 'noise'\nfactor = 0.5", "anomalies[0]: noise.factor"),
        ("[[anomalies]]\nname = 'bias'\nlabel = 3", "anomalies[0]: bias.label: must be a string"),
        ("[[anomalies]]\ntarget = 'mag'", "anomalies[0].name: every anomaly needs a string 'name'"),
    ],
)
def test_scenario_file_probe(toml, message):
    with pytest.raises(sc.ScenarioError, match=re.escape(message)):
        sc.loads(toml)


# ------------------------------------------------------------------------------------------ TLEs
@pytest.mark.parametrize(
    ("line1", "line2", "message"),
    [
        (L1[:60], L2, "orbit.tle_line1: must be 69 characters long"),
        (L1[:68] + "0", L2, "orbit.tle_line1: checksum 0 does not match"),
        (L1, L2[:68] + "9", "orbit.tle_line2: checksum 9 does not match"),
        ("2" + L1[1:], L2, "orbit.tle_line1: line number (column 1) must be '1'"),
        (L1, _checksum(L2[:8] + "197.4000" + L2[16:68]), "orbit.tle_line2: inclination"),
        (L1, _checksum(L2[:52] + "-5.2355000" + L2[62:68]), "orbit.tle_line2: mean motion"),
    ],
)
def test_tle_probe_named_at_scenario_load(line1, line2, message):
    with pytest.raises(sc.ScenarioError, match=re.escape(message)):
        sc.OrbitConfig(line1, line2)


def test_onboard_tle_probe_is_named_as_the_onboard_line():
    with pytest.raises(sc.ScenarioError, match=re.escape("orbit.onboard_tle_line1: checksum")):
        sc.OrbitConfig(L1, L2, L1[:68] + "0", L2)


def test_decayed_orbit_is_an_sgp4_error_naming_the_code():
    # B* = 0.5 /earth radii (the drag term of line 1, columns 54-61) decays the thesis orbit within days
    # (tests/test_environment_orbit.py); 4 days after the epoch SGP4 returns error code 6 (decayed)
    decaying = _checksum(L1[:53] + " 50000-0" + L1[61:68])
    s = sc.Scenario(orbit=sc.OrbitConfig(decaying, L2))  # the TLE itself is well formed: accepted at load
    jd_epoch = 2457925.646  # 2017 day 171.646 (the TLE epoch)
    s = s.replace(time=sc.TimeConfig(duration_s=60.0, start_jd=jd_epoch + 4.0))
    with pytest.raises(OrbitError, match=r"^orbit\.tle: SGP4 error code \d \("):
        precompute(s)


# ------------------------------------------------------------------------------------------ measurements
BAD_VECTORS = {
    "nan": [np.nan, 0.0, 1.0],
    "inf": [np.inf, 0.0, 0.0],
    "minus_inf": [0.0, -np.inf, 0.0],
    "zero": [0.0, 0.0, 0.0],
    "huge_1e200": [1e200, 0.0, 0.0],
    "huge_all_1e200": [1e200, -1e200, 1e200],
    "subnormal": [1e-310, 0.0, 5e-311],
}


def _with_vector(meas: Measurements, name: str, v) -> Measurements:
    return dataclasses.replace(meas, vectors_b={**meas.vectors_b, name: np.asarray(v, dtype=float)},
                               valid={**meas.valid, name: True})


@pytest.mark.parametrize("kind", sorted(BAD_VECTORS))
def test_bad_measurement_rejected_and_counted_by_usable_directions(tel, kind):
    meas = _with_vector(tel.measurements(10), "mag", BAD_VECTORS[kind])
    used, rejected = usable_directions(meas)
    assert rejected == ["mag"] and "mag" not in [u[0] for u in used]


@pytest.mark.parametrize("kind", sorted(BAD_VECTORS))
@pytest.mark.parametrize("name", ["mekf", "ekf-thesis", "fg-l2"])
def test_bad_measurement_rejected_by_every_estimator_family(tel, name, kind):
    q0, w0 = tel["q_bo"][0], tel["omega_bi_b"][0]
    est = make(name, inertia_kg_m2=tel.scenario().spacecraft.inertia_kg_m2)
    est.reset(0.0, q0, w0, np.diag([1e-4] * 3 + [1e-8] * 3))
    est.step(0, tel.measurements(0), tel.controls(0))
    e = est.step(1, _with_vector(tel.measurements(1), "mag", BAD_VECTORS[kind]), tel.controls(0))
    assert "mag" in e.extra["rejected"] and "mag" not in e.nis
    assert np.all(np.isfinite(e.q_bo)) and np.all(np.isfinite(e.P))


def test_direction_length_does_not_overflow_or_underflow():
    # oracle: exact lengths of scaled Pythagorean triples (3, 4, 12) -> 13, far outside the range where
    # the plain sqrt(v·v) works (it gives inf at 1e200 and 0 at 1e-310)
    for scale in (1e200, 1e-310, 1.0, 1e-160, 1e154):
        assert direction_length(np.array([3.0, 4.0, 12.0]) * scale) == pytest.approx(13.0 * scale, rel=1e-15)
    assert np.isnan(direction_length([np.nan, 1.0, 0.0]))
    assert direction_length([0.0, 0.0, 0.0]) == 0.0
    assert direction_length([np.inf, 0.0, 0.0]) == np.inf
    # the MEKF kernel applies the same length range, as squared lengths
    from estimators import _kernels

    lo, hi = DIRECTION_LENGTH_RANGE
    assert (_kernels.DIR_LEN_SQ_MIN, _kernels.DIR_LEN_SQ_MAX) == (lo * lo, hi * hi)


def test_non_unit_measurement_inside_the_range_is_normalised(tel):
    # a raw magnetometer in tesla (~3e-5) or nT (~3e4) is a direction, normalised (documented recovery)
    meas = tel.measurements(10)
    for scale in (3e-5, 3e4):
        used, rejected = usable_directions(_with_vector(meas, "mag", scale * np.asarray(meas.vectors_b["mag"])))
        assert rejected == []
        v = dict((u[0], u[1]) for u in used)["mag"]
        np.testing.assert_allclose(v, meas.vectors_b["mag"], rtol=0, atol=1e-15)


def test_wrong_shape_measurement_is_named(tel):
    meas = _with_vector(tel.measurements(10), "nadir", [0.0, 1.0])
    with pytest.raises(ValueError, match=re.escape("meas.vectors_b['nadir']: must have shape (3,)")):
        usable_directions(meas)


def test_wrong_shape_telemetry_array_is_named(tel):
    bad = dataclasses.replace(tel, arrays={**tel.arrays, "meas_mag": tel["meas_mag"][:, :2]})
    with pytest.raises(ValueError, match=re.escape("telemetry['meas_mag']: must have shape")):
        ReplayInputs(bad)


def test_bad_reference_vector_is_an_onboard_model_error_named(tel):
    meas = tel.measurements(10)
    meas = dataclasses.replace(meas, refs_o={**meas.refs_o, "mag": np.array([np.nan, 0.0, 1.0])},
                               valid={**meas.valid, "mag": True})
    with pytest.raises(ValueError, match=re.escape("meas.refs_o['mag']")):
        usable_directions(meas)


def test_bad_sigma_in_measurements_is_named(tel):
    meas = dataclasses.replace(tel.measurements(10), sigma={**tel.meta["sigma"], "mag": 0.0},
                               valid={**tel.measurements(10).valid, "mag": True})
    with pytest.raises(ValueError, match=re.escape("meas.sigma['mag']")):
        usable_directions(meas)


@pytest.mark.parametrize("name", ["mekf", "fg-huber"])
def test_huge_vector_in_telemetry_continues_and_counts_one_rejection(tel, name):
    """Issue 17: a 1e200 magnetometer vector overflowed in ``usable_directions`` and was used as a zero vector
    (``fg-huber`` then failed in GTSAM). Now the replay continues and the history counts exactly one rejection."""
    arrays = {k: v.copy() for k, v in tel.arrays.items()}
    k_bad = 40
    assert arrays["valid_mag"][k_bad]
    arrays["meas_mag"][k_bad] = [1e200, 1e200, -1e200]
    bad = dataclasses.replace(tel, arrays=arrays)
    h = run(bad, make(name), rng=np.random.default_rng(0))
    assert h.n_rejected == {"mag": 1} and h.rejected["mag"][k_bad]
    assert np.isnan(h.nis["mag"][k_bad]) and np.isfinite(h.nis["mag"][k_bad + 1])
    assert np.all(np.isfinite(h.q_bo)) and np.all(np.isfinite(h.P))


# ------------------------------------------------------------------------------------------ noise_free
@pytest.fixture(scope="module")
def noise_free_tel():
    s = sc.Scenario()
    sens = s.sensors
    sens = dataclasses.replace(
        sens, **{f: dataclasses.replace(getattr(sens, f), noise_free=True)
                 for f in ("fine_sun", "coarse_sun", "nadir", "magnetometer")})
    # 420 s: the fine sun sensor sees the sun from step 343 on (the initial slew), the others from step 0
    return simulate(_short(s.replace(sensors=sens), 420.0))


def test_noise_free_sensor_measures_the_true_vector(noise_free_tel):
    t = noise_free_tel
    truth = {"sun_fine": t["sun_true_b"], "sun_coarse": t["sun_true_b"], "nadir": t["nadir_true_b"],
             "mag": t["mag_true_b_T"] / np.linalg.norm(t["mag_true_b_T"], axis=1, keepdims=True)}
    for s in DIRECTION_SENSORS:
        ok = t[f"valid_{s}"]
        assert ok.any(), s
        # normalise(v/|v| + σ·0) = v up to the rounding of the two normalisations of DirectionSensor.noisy
        # (a few ulp of 1.1e-16; 1e-15 is twelve orders below the smallest σ, 1e-3)
        np.testing.assert_allclose(t[f"meas_{s}"][ok], truth[s][ok], rtol=0, atol=1e-15, err_msg=s)
    # the estimators are still told the scenario's σ > 0
    cfg = sc.Scenario().sensors
    assert t.meta["sigma"] == {"sun_fine": cfg.fine_sun.sigma, "sun_coarse": cfg.coarse_sun.sigma,
                               "nadir": cfg.nadir.sigma, "mag": cfg.magnetometer.sigma}


def test_noise_free_star_tracker_and_gyro():
    s = sc.Scenario()
    sens = dataclasses.replace(
        s.sensors, star_tracker=dataclasses.replace(s.sensors.star_tracker, enabled=True, noise_free=True,
                                                    sun_exclusion_deg=0.0, earth_exclusion_deg=0.0),
        gyro=dataclasses.replace(s.sensors.gyro, enabled=True, noise_free=True))
    t = simulate(_short(s.replace(sensors=sens), 30.0))
    ok = t["star_valid"]
    assert ok.any()
    np.testing.assert_allclose(t["star_q_bi"][ok], t["q_bi"][ok], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(t["gyro"], t["omega_bi_b"])


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_every_estimator_runs_on_noise_free_telemetry(noise_free_tel, name):
    h = run(noise_free_tel, estimators.make(name), rng=np.random.default_rng(1))
    assert h.n_steps == noise_free_tel.n_steps
    assert np.all(np.isfinite(h.q_bo)) and np.all(np.isfinite(h.P))
    assert any(np.isfinite(v).any() for v in h.nis.values()), "measurement updates took place"


# ------------------------------------------------------------------------------------------ studies
def test_orbit_summary_validates_and_honours_the_scenarios_anomalies(tmp_path, capsys):
    """``studies.orbit_summary --scenario`` validates ``[[anomalies]]`` at load (field named) and injects
    them (it ignored them before issue 17): a nadir dropout from t = 30 s leaves the nadir sensor invalid."""
    from studies import orbit_summary

    good = tmp_path / "good.toml"
    good.write_text("[[anomalies]]\nname = 'dropout'\ntarget = 'nadir'\nonset_s = 30.0\n")
    out = tmp_path / "out"
    orbit_summary.main(["--scenario", str(good), "--orbits", "0.01", "--out", str(out)])
    text = (out / "summary.md").read_text()
    # the dropout is active on every step from 30 s on where the nadir sensor would be valid: its row is there
    assert "anomaly `dropout` (dropout on nadir): active fraction" in text
    bad = tmp_path / "bad.toml"
    bad.write_text("[[anomalies]]\nname = 'dropout'\ntarget = 'nadir'\nonset_s = -30.0\n")
    # a command-line study turns the named scenario error into a one-line usage error, exit status 2
    with pytest.raises(SystemExit) as exc:
        orbit_summary.main(["--scenario", str(bad), "--orbits", "0.01", "--out", str(out)])
    assert exc.value.code == 2
    assert "anomalies[0]: dropout.onset_s: must be >= 0" in capsys.readouterr().err


def test_orbit_summary_telemetry_shows_the_dropout():
    """The same scenario simulated as orbit_summary does: the nadir sensor is never valid after the onset."""
    s = sc.loads("[[anomalies]]\nname = 'dropout'\ntarget = 'nadir'\nonset_s = 30.0\n")
    t = simulate(_short(s, 60.0), anomalies=anomalies.from_scenario(s))
    assert t["valid_nadir"][:30].any() and not t["valid_nadir"][30:].any()
    assert t["label_dropout"][30:].any() and not t["label_dropout"][:30].any()
