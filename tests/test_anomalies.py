"""Anomaly library: registry, scenario form, schedules and labels, and each anomaly's effect (before/after onset)."""

import dataclasses
import math

import numpy as np
import pytest

import anomalies as an
from anomalies.generic import _decode, _encode
from testbed.environment import precompute
from testbed.interfaces import DIRECTION_SENSORS
from testbed.scenario import Scenario, ScenarioError, loads
from testbed.simulator import simulate

DUR = 900.0
ONSET = 400.0


def short(duration_s=DUR, start_offset_s=0.0):
    s = Scenario()
    start = None if start_offset_s == 0 else 2457925.146 + start_offset_s / 86400
    return s.replace(time=dataclasses.replace(s.time, duration_s=duration_s, start_jd=start))


@pytest.fixture(scope="module")
def sunlit():
    s = short()
    env = precompute(s)
    return s, env, simulate(s, env=env)


@pytest.fixture(scope="module")
def eclipse_run():
    s = short(900.0, start_offset_s=3000.0)
    env = precompute(s)
    return s, env, simulate(s, env=env)


@pytest.fixture(scope="module")
def orbit():
    s = Scenario()
    return s, precompute(s)


# ----------------------------------------------------------------------------------------------- registry
def test_registry_complete():
    expected = {"reflection", "moon_horizon", "panel_dipole", "wheel_failure", "wheel_ramp", "wheel_oscillation",
                "bias", "drift", "noise", "stuck", "dropout", "scale", "spikes", "bit_flip", "sign_flip", "zero_bit",
                "inverted_polarity", "albedo"}
    assert set(an.ANOMALIES) == expected
    for name in an.ANOMALIES:
        a = an.make(name)
        assert a.name == name and a.kind in ("physical", "generic")
        assert any(hasattr(a, h) for h in ("truth_side", "measurement_side", "plant_side")), name


def test_unknown_names_and_parameters_rejected():
    with pytest.raises(an.AnomalyError, match="unknown anomaly 'glare'"):
        an.make("glare")
    with pytest.raises(an.AnomalyError, match=r"bias\.magnitde: unknown parameter"):
        an.make("bias", magnitde=0.1)
    with pytest.raises(an.AnomalyError, match=r"bias\.target"):
        an.make("bias", target="gps")
    with pytest.raises(an.AnomalyError, match=r"noise\.factor"):
        an.make("noise", factor=0.5)
    with pytest.raises(an.AnomalyError, match=r"spikes\.event_probability"):
        an.make("spikes", event_probability=1.5)
    with pytest.raises(an.AnomalyError, match=r"dropout\.on_s/off_s"):
        an.make("dropout", on_s=10.0)
    with pytest.raises(an.AnomalyError, match=r"wheel_failure\.mode"):
        an.make("wheel_failure", mode="explode")


def test_scenario_file_form():
    s = loads("""
[[anomalies]]
name = "bias"
target = "sun_fine"
magnitude = 0.02
direction_b = [1.0, 0.0, 0.0]
onset_s = 100.0

[[anomalies]]
name = "bias"
target = "mag"
""")
    made = an.from_scenario(s)
    assert [a.label for a in made] == ["bias", "bias_2"]
    assert made[0].direction_b == (1.0, 0.0, 0.0) and made[0].onset_s == 100.0
    with pytest.raises(ScenarioError, match=r"anomalies\[0\]: bias\.size"):  # validated at load (issue 17)
        loads("[[anomalies]]\nname = 'bias'\nsize = 1.0")
    with pytest.raises(an.AnomalyError, match=r"bias\.size"):
        an.make("bias", size=1.0)


# ----------------------------------------------------------------------------------------------- schedules
def test_schedule_masks():
    rng = np.random.default_rng(0)
    a = an.make("dropout", onset_s=10.0, duration_s=20.0)
    m = a.schedule_mask(50, 1.0, rng)
    assert np.flatnonzero(m).tolist() == list(range(10, 30))
    b = an.make("dropout", onset_s=5.0, on_s=3.0, off_s=2.0)
    m = b.schedule_mask(20, 1.0, rng)
    assert m[:5].sum() == 0 and m[5:8].all() and not m[8:10].any() and m[10:13].all()
    c = an.make("dropout", duty_probability=0.25)
    m = c.schedule_mask(20000, 1.0, np.random.default_rng(1))
    assert m.mean() == pytest.approx(0.25, abs=0.015)  # binomial sd 0.003


# ----------------------------------------------------------------------------------------------- effects
GENERIC_SUNLIT = [("bias", "sun_fine", {}), ("drift", "mag", {}), ("noise", "mag", {}), ("stuck", "sun_fine", {}),
                  ("dropout", "sun_fine", {}), ("scale", "mag", {}), ("spikes", "mag", {}),
                  ("bit_flip", "mag", {}), ("sign_flip", "sun_fine", {}), ("zero_bit", "mag", {})]


@pytest.mark.parametrize(("name", "target", "kw"), GENERIC_SUNLIT)
def test_generic_fault_before_and_after_onset(sunlit, name, target, kw):
    s, env, nominal = sunlit
    a = an.make(name, target=target, onset_s=ONSET, **kw)
    tel = simulate(s, env=env, anomalies=[a])
    k0 = int(ONSET)
    lab = tel[f"label_{a.label}"]
    assert not lab[:k0].any()
    assert lab[k0:].any()
    # before the onset nothing differs; after it only the target's measurement does
    for arr in tel.arrays:
        if arr.startswith(("label_", "effect_")):
            continue
        np.testing.assert_array_equal(tel[arr][:k0], nominal[arr][:k0], err_msg=arr)
    for other in DIRECTION_SENSORS:
        if other != target:
            np.testing.assert_array_equal(tel[f"meas_{other}"], nominal[f"meas_{other}"])
    np.testing.assert_array_equal(tel["q_bo"], nominal["q_bo"])  # reference loop: the truth does not see it
    changed = ~np.all((tel[f"meas_{target}"] == nominal[f"meas_{target}"]) |
                      (np.isnan(tel[f"meas_{target}"]) & np.isnan(nominal[f"meas_{target}"])), axis=1)
    assert not changed[:k0].any()
    # effect-based label (anomalies.base): labelled exactly where the faulty measurement is more than
    # label_fraction (1) σ from the fault-free one of the same noise draw, a lost measurement counting as ∞
    ratio = effect_ratio(nominal, tel, target)
    near = np.abs(ratio - 1.0) < 1e-9  # round-off of two angle formulas at the threshold itself
    np.testing.assert_array_equal(lab[~near], (ratio > 1.0)[~near])
    assert not (lab & ~changed).any()


def effect_ratio(nominal, tel, sensor):
    """Angle between the faulty and the fault-free measurement ÷ σ (∞ where the fault lost a valid one, 0 where
    neither is valid)."""
    a, b = nominal[f"meas_{sensor}"], tel[f"meas_{sensor}"]
    ang = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))
    lost = nominal[f"valid_{sensor}"] & ~tel[f"valid_{sensor}"]
    both = nominal[f"valid_{sensor}"] & tel[f"valid_{sensor}"]
    return np.where(lost, np.inf, np.where(both, ang, 0.0)) / tel.meta["sigma"][sensor]


def test_bias_statistics(sunlit):
    s, env, nominal = sunlit
    d = np.array([0.0, 1.0, 0.0])
    a = an.make("bias", target="mag", magnitude=0.05, direction_b=tuple(d))
    tel = simulate(s, env=env, anomalies=[a])
    m0, m1 = nominal["meas_mag"], tel["meas_mag"]
    # m1 = normalise(m0 + b): the added vector is b up to the renormalisation, ≤ 0.05² relative
    diff = m1 * np.linalg.norm(m0 + 0.05 * d, axis=1, keepdims=True) - m0
    np.testing.assert_allclose(diff, np.tile(0.05 * d, (len(diff), 1)), atol=1e-12)


def test_noise_increase_statistics(sunlit):
    s, env, nominal = sunlit
    a = an.make("noise", target="mag", factor=5.0)
    tel = simulate(s, env=env, anomalies=[a])
    truth = nominal["mag_true_b_T"] / np.linalg.norm(nominal["mag_true_b_T"], axis=1, keepdims=True)
    e0 = np.mean(np.sum((nominal["meas_mag"] - truth) ** 2, axis=1))
    e1 = np.mean(np.sum((tel["meas_mag"] - truth) ** 2, axis=1))
    # variance ratio 25 (σ 1e-2 → 5e-2); 900 samples of χ²(2): ±10 % covers > 4 sd
    assert e1 / e0 == pytest.approx(25.0, rel=0.1)


def test_stuck_and_dropout(sunlit):
    s, env, _ = sunlit
    tel = simulate(s, env=env, anomalies=[an.make("stuck", target="mag", onset_s=ONSET)])
    k0 = int(ONSET)
    np.testing.assert_array_equal(tel["meas_mag"][k0:], np.tile(tel["meas_mag"][k0 - 1], (len(tel["t_s"]) - k0, 1)))
    tel = simulate(s, env=env, anomalies=[an.make("dropout", target="mag", onset_s=ONSET)])
    assert not tel["valid_mag"][k0:].any() and tel["valid_mag"][:k0].all()
    assert np.isnan(tel["meas_mag"][k0:]).all()


def test_spike_statistics(sunlit):
    s, env, nominal = sunlit
    a = an.make("spikes", target="mag", event_probability=0.2, angle_deg=30.0)
    tel = simulate(s, env=env, anomalies=[a])
    lab = tel["label_spikes"]
    assert lab.mean() == pytest.approx(0.2, abs=0.05)  # binomial sd 0.013 at N = 900
    cosang = np.sum(tel["meas_mag"][lab] * nominal["meas_mag"][lab], axis=1)
    np.testing.assert_allclose(np.degrees(np.arccos(np.clip(cosang, -1, 1))), 30.0, atol=1e-6)


def test_data_link_words():
    for x in (-1.0, -0.5, 0.0, 0.3, 1.0):
        assert _decode(_encode(x)) == pytest.approx(x, abs=1 / 32767)
    assert _decode(_encode(0.5) ^ 0x8000) < 0  # the sign bit
    rng = np.random.default_rng(0)
    a = an.make("bit_flip", target="mag", event_probability=1.0)
    m = np.array([0.6, 0.0, 0.8])
    outs = [a.strike(m, rng.random(3)) for _ in range(200)]
    assert all(abs(np.linalg.norm(o) - 1.0) < 1e-12 for o in outs)
    assert sum(np.abs(o - m).max() > 0.1 for o in outs) > 20  # high bits give gross errors


def test_wheel_failure_plant_side(sunlit):
    s, env, nominal = sunlit
    a = an.make("wheel_failure", target="wheel_y", onset_s=ONSET)
    tel = simulate(s, env=env, anomalies=[a])
    k0 = int(ONSET)
    assert np.all(tel["wheel_torque_applied"][k0:, 1] == 0.0)
    assert np.abs(tel["wheel_torque_cmd"][k0:, 1]).max() > 1e-6
    np.testing.assert_array_equal(tel["q_bo"][: k0 + 1], nominal["q_bo"][: k0 + 1])
    assert np.abs(tel["q_bo"][-1] - nominal["q_bo"][-1]).max() > 1e-4  # the truth now differs
    # the wheel_y channel is active where the lost motor torque exceeds τ_ref = √3 · 2e-7 N·m (anomalies.base)
    lab = tel["label_wheel_failure"]
    sat = s.actuators.wheels.torque_max_Nm
    lost = np.abs(np.clip(tel["wheel_torque_cmd"][:, 1], -sat, sat) - tel["wheel_torque_applied"][:, 1])
    np.testing.assert_array_equal(lab, lost / (np.sqrt(3.0) * 2e-7) > 1.0)
    assert lab[k0:].any() and not lab[:k0].any()
    assert tel.meta["labels"]["wheel_failure"]["channels"] == ["wheel_y"]


@pytest.mark.parametrize(("name", "kw", "expected"), [
    ("wheel_ramp", {"torque_Nm": 2e-4}, lambda t: 2e-4 + 0 * t),
    ("wheel_oscillation", {"amplitude_Nm": 5e-4, "period_s": 100.0}, lambda t: 5e-4 * np.sin(2 * np.pi * t / 100)),
])
def test_wheel_spurious_torques(sunlit, name, kw, expected):
    s, env, _ = sunlit
    a = an.make(name, target="wheel_x", onset_s=ONSET, **kw)
    tel = simulate(s, env=env, anomalies=[a])
    k0 = int(ONSET)
    sat = s.actuators.wheels.torque_max_Nm
    extra = tel["wheel_torque_applied"][k0:, 0] - np.clip(tel["wheel_torque_cmd"][k0:, 0], -sat, sat)
    np.testing.assert_allclose(extra, expected(np.arange(len(extra)) * 1.0), atol=1e-15)


def test_inverted_polarity(eclipse_run):
    s, env, _ = eclipse_run
    a = an.make("inverted_polarity", coils=(2,))
    tel = simulate(s, env=env, anomalies=[a])
    on = np.abs(tel["dipole_cmd_b"][:, 2]) > 0
    assert on.any()
    np.testing.assert_array_equal(tel["dipole_applied_b"][on, 2], -tel["dipole_cmd_b"][on, 2])
    np.testing.assert_array_equal(tel["dipole_applied_b"][:, :2], tel["dipole_cmd_b"][:, :2])
    # the magnetorquers channel: where the coil torque error |Δm × B| exceeds τ_ref (anomalies.base)
    err = np.linalg.norm(np.cross(tel["dipole_applied_b"] - tel["dipole_cmd_b"], tel["mag_true_b_T"]), axis=1)
    lab = tel["label_inverted_polarity"]
    np.testing.assert_array_equal(lab, err / (np.sqrt(3.0) * 2e-7) > 1.0)
    assert not (lab & ~on).any()
    # all three coils (dipoles up to ~7e-3 A·m² in ~3e-5 T: errors up to ~4e-7 N·m) cross τ_ref on some steps
    tel = simulate(s, env=env, anomalies=[an.make("inverted_polarity")])
    err = np.linalg.norm(np.cross(tel["dipole_applied_b"] - tel["dipole_cmd_b"], tel["mag_true_b_T"]), axis=1)
    lab = tel["label_inverted_polarity"]
    np.testing.assert_array_equal(lab, err / (np.sqrt(3.0) * 2e-7) > 1.0)
    assert lab.any()


# ----------------------------------------------------------------------------------------------- physical
def test_reflection_over_an_orbit(orbit):
    s, env = orbit
    nominal = simulate(s, env=env)
    tel = simulate(s, env=env, anomalies=[an.make("reflection", mode="reflected_ray")])
    lab = tel["label_reflection"]
    frac = lab.mean()
    # SCENARIO.md: ~0.5–2 % of an orbit expected (rough); the author's inconsistent geometry gave 4–5 %
    assert 0.002 < frac < 0.03, frac
    assert not lab[tel["eclipse"]].any()
    # where labelled, the fine sensor reports the mirrored sun: far from the true sun; elsewhere untouched
    ang = np.degrees(np.arccos(np.clip(np.sum(tel["meas_sun_fine"][lab] * tel["sun_true_b"][lab], 1), -1, 1)))
    assert ang.min() > 5.0
    same = ~lab & nominal["valid_sun_fine"]
    np.testing.assert_array_equal(tel["meas_sun_fine"][same], nominal["meas_sun_fine"][same])
    np.testing.assert_array_equal(tel["meas_sun_coarse"], nominal["meas_sun_coarse"])
    # the reflection happens in the slew out of eclipse (sunrise on +x_o), SCENARIO.md
    k = np.flatnonzero(lab)
    assert np.all(tel["mode"][k] == 1)


def test_moon_horizon_over_an_orbit(orbit):
    s, env = orbit
    tel = simulate(s, env=env, anomalies=[an.make("moon_horizon")])
    lab = tel["label_moon_horizon"]
    assert lab.mean() < 0.05  # the thesis: a rare event with no visible effect
    nominal = simulate(s, env=env)
    # effect-based label: the nadir channel where the shift of the fitted centre exceeds 1 σ (anomalies.base)
    eff = tel["effect_moon_horizon__nadir"] if "effect_moon_horizon__nadir" in tel.arrays else np.zeros(len(lab))
    np.testing.assert_array_equal(lab, eff > 1.0)
    touched = eff > 0
    np.testing.assert_array_equal(tel["meas_nadir"][~touched], nominal["meas_nadir"][~touched])
    if touched.any():
        # the same noise draw on both: the measured shift is the effect up to the noise's distortion (|n| ≲ 4√3σ)
        shift = effect_ratio(nominal, tel, "nadir")[touched]
        np.testing.assert_allclose(shift, eff[touched], rtol=0.1, atol=1e-3)
        assert np.degrees(shift.max() * tel.meta["sigma"]["nadir"]) < 5.0  # the moon covers < 0.3° of the limb


def test_moon_bias_in_a_constructed_geometry():
    """A moon straddling the limb biases the fitted centre toward the moon (the warm moon merges with the earth)."""
    from anomalies.moon_horizon import earth_sensor_measurement

    rho = math.asin(6378.137 / 6875.0)
    nadir = np.array([0.0, 0.0, 1.0])
    moon_dir = np.array([math.sin(rho), 0.0, math.cos(rho)])  # on the limb, toward +x
    res = earth_sensor_measurement(nadir, moon_dir, math.radians(0.26), rho, (0, 0, 1), 75.0)
    assert bool(res.active)
    assert res.nadir_b[0] > 0 and abs(res.nadir_b[1]) < 1e-12
    far = earth_sensor_measurement(nadir, np.array([0.0, 1.0, 0.0]), math.radians(0.26), rho, (0, 0, 1), 75.0)
    np.testing.assert_allclose(far.nadir_b, nadir, atol=1e-12)


def test_panel_dipole_over_an_orbit(orbit):
    s, env = orbit
    nominal = simulate(s, env=env)
    tel = simulate(s, env=env, anomalies=[an.make("panel_dipole")])
    lab = tel["label_panel_dipole"]
    assert not lab[tel["eclipse"]].any()
    m = np.linalg.norm(tel["dipole_extra_b"], axis=1)
    assert m.max() <= 2 * 0.09 * 0.45 + 1e-12  # two panels of A·I_max = 0.0405 A·m²
    assert np.all(m[tel["eclipse"]] == 0)
    # SI units: the loops' field at the magnetometer is ~1e-7 T (≈ 95 nT, SCENARIO.md), Earth's ~3e-5 T
    from anomalies.dipole import magnetometer_disturbance_T

    B_d = magnetometer_disturbance_T(tel["sun_true_b"][lab], s.spacecraft.panels, s.sensors.magnetometer.position_m,
                                     s.spacecraft.body_size_m)
    B_d_nT = 1e9 * np.linalg.norm(B_d, axis=1)
    assert 20.0 < np.median(B_d_nT) < 400.0, np.median(B_d_nT)
    assert np.linalg.norm(nominal["mag_true_b_T"], axis=1).min() > 1e-5
    # the torque m × B (~3e-6 N·m, ~30× the gravity gradient) is the larger effect: it moves the true attitude
    torque = np.linalg.norm(np.cross(tel["dipole_extra_b"], tel["mag_true_b_T"]), axis=1)
    assert 1e-7 < torque.max() < 1e-5
    assert np.median(torque[lab]) > 3 * np.median(np.linalg.norm(nominal["gg_torque_b"], axis=1))
    moved = np.degrees(np.arccos(np.clip(np.abs(np.sum(tel["q_bo"] * nominal["q_bo"], 1)), 0, 1)) * 2)
    assert moved.max() > 0.1
    # effect-based labels (anomalies.base): torque channel where |m × B| > τ_ref = √3 · 2e-7 N·m; mag channel
    # where the loops' field turns the measured field by more than σ_mag = 0.01 rad — never here: ≲ 400 nT on
    # ≥ 18 µT is ≲ 0.022 rad only where the field is weakest and the loops strongest; the label is their union
    B = tel["mag_true_b_T"]
    B_all = magnetometer_disturbance_T(tel["sun_true_b"], s.spacecraft.panels, s.sensors.magnetometer.position_m,
                                       s.spacecraft.body_size_m, eclipse=tel["eclipse"],
                                       sun_fraction=env.sunlit_fraction)
    ang = np.arctan2(np.linalg.norm(np.cross(B, B + B_all), axis=1), np.sum(B * (B + B_all), axis=1))
    torque_all = np.linalg.norm(np.cross(tel["dipole_extra_b"], B), axis=1) / (np.sqrt(3.0) * 2e-7)
    np.testing.assert_allclose(tel["effect_panel_dipole__torque"], torque_all, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tel["effect_panel_dipole__mag"], ang / 0.01, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(lab, (torque_all > 1.0) | (ang / 0.01 > 1.0))


def test_panel_dipole_hook_adds_the_loop_field(orbit):
    """The hook adds exactly the Eq 5.16 field of both panels' loops (in tesla) to the true field."""
    from anomalies.dipole import dipole_field_T, panel_dipoles_Am2
    from testbed.interfaces import StepState
    from testbed.simulator import SimContext

    s, env = orbit
    a = an.make("panel_dipole")
    a.bind(SimContext(s, env, env.t_s.shape[0], 1.0, np.random.default_rng(0), np.eye(3)))
    sun_b = np.array([0.2, 0.1, 0.97])
    sun_b /= np.linalg.norm(sun_b)
    B = np.array([2e-5, -1e-5, 3e-5])
    st = StepState(0, np.eye(3), np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3), sun_b, np.array([0, 0, 1.0]),
                   np.array([1.0, 0, 0]), B, False, 1.0, 1.19, 0.0045)
    truth = {"mag": B.copy()}
    a.truth_side(0, st, truth)
    m = panel_dipoles_Am2(sun_b, s.spacecraft.panels, s.spacecraft.body_size_m)[0]
    r = np.array([np.asarray(s.sensors.magnetometer.position_m) - np.asarray(p.center_m) for p in s.spacecraft.panels])
    np.testing.assert_allclose(truth["mag"] - B, dipole_field_T(r, m).sum(axis=0), rtol=1e-12)
    # the mag channel's effect: the angle the loop field turns the measured field by, in σ_mag
    B1 = truth["mag"]
    ang = math.atan2(np.linalg.norm(np.cross(B, B1)), B @ B1)
    assert a.effects_["mag"][0] == pytest.approx(ang / s.sensors.magnetometer.sigma, rel=1e-9)
    assert a.active(0) == (ang / s.sensors.magnetometer.sigma > 1.0)


def test_deterministic_for_a_fixed_seed(sunlit):
    s, env, _ = sunlit
    mk = lambda: [an.make("spikes", target="mag"), an.make("bias", target="sun_fine")]  # noqa: E731
    a = simulate(s, env=env, anomalies=mk())
    b = simulate(s, env=env, anomalies=mk())
    c = simulate(s.replace(seed=7), env=env, anomalies=mk())
    np.testing.assert_array_equal(a["meas_mag"], b["meas_mag"])
    np.testing.assert_array_equal(a["label_spikes"], b["label_spikes"])
    assert not np.array_equal(a["label_spikes"], c["label_spikes"])
