"""Sensor and actuator realism (scenario fields, testbed.sensors and testbed.actuators), each against a closed form.

Noise-free cases set the sensor's σ to 0, so the model reduces to a formula the test writes out with numpy; the
tolerances are then round-off (1e-14 on unit vectors: a handful of float64 operations on O(1) numbers).
"""

import dataclasses
import math

import numpy as np
import pytest

from testbed import scenario as sc
from testbed.actuators import Magnetorquers, ReactionWheels
from testbed.attitude import quat_to_dcm
from testbed.scenario import Scenario, ScenarioError
from testbed.sensors import direction_measurement, quantise, rotation_matrix
from testbed.simulator import simulate

EPOCH_JD = 2457925.146  # thesis preset TLE epoch (SCENARIO.md)
UNIT_ROUND_OFF = 1e-14  # a few float64 operations on unit vectors


def run(duration_s=300.0, start_offset_s=0.0, sensors=None, actuators=None, **changes):
    base = Scenario()
    t = dataclasses.replace(base.time, duration_s=duration_s,
                            start_jd=None if start_offset_s == 0 else EPOCH_JD + start_offset_s / 86400.0)
    s = base.replace(time=t, sensors=sensors or base.sensors, actuators=actuators or base.actuators, **changes)
    return s, simulate(s)


def sensors_with(**per_sensor):
    sn = Scenario().sensors
    return dataclasses.replace(sn, **{k: dataclasses.replace(getattr(sn, k), **v) for k, v in per_sensor.items()})


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ------------------------------------------------------------------ scenario fields
REALISM = {
    ("sensors", "fine_sun", "misalignment_rad"): (1e-3, 0.0, -2e-3),
    ("sensors", "coarse_sun", "bias"): (0.01, 0.0, 0.0),
    ("sensors", "nadir", "quantisation_bits"): 8,
    ("sensors", "magnetometer", "saturation"): 6e-5,
    ("sensors", "magnetometer", "residual_field_b_T"): (1e-7, 0.0, 2e-7),
    ("actuators", "wheels", "torque_scale"): (1.0, 0.95, 1.05),
    ("actuators", "wheels", "axis_misalignment_rad"): ((0.0, 1e-3, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ("actuators", "magnetorquers", "dipole_scale"): (1.1, 1.0, 0.9),
    ("actuators", "magnetorquers", "axis_misalignment_rad"): ((0.0, 0.0, 0.01), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
}


def with_field(section, sub, name, value):
    s = Scenario()
    sec = getattr(s, section)
    return s.replace(**{section: dataclasses.replace(sec, **{sub: dataclasses.replace(getattr(sec, sub),
                                                                                         **{name: value})})})


def test_realism_off_in_the_preset():
    s = Scenario()
    for (section, sub, name) in REALISM:
        v = getattr(getattr(getattr(s, section), sub), name)
        assert v in (None, 0, 0.0, (0.0, 0.0, 0.0)), (sub, name, v)


@pytest.mark.parametrize("key", list(REALISM), ids=lambda k: ".".join(k))
def test_realism_field_round_trips_and_enters_the_hash(key):
    s = with_field(*key, REALISM[key])
    back = sc.loads(sc.dumps(s))
    assert back == s
    assert back.content_hash() == s.content_hash() != Scenario().content_hash()


@pytest.mark.parametrize("toml, field", [
    ("[sensors.fine_sun]\nmisalignment_rad = [4.0, 0.0, 0.0]", "sensors.fine_sun.misalignment_rad"),
    ("[sensors.nadir]\nbias = [1.0, 0.5, 0.0]", "sensors.nadir.bias"),
    ("[sensors.nadir]\nquantisation_bits = -1", "sensors.nadir.quantisation_bits"),
    ("[sensors.nadir]\nquantisation_bits = 2.5", "sensors.nadir.quantisation_bits"),
    ("[sensors.fine_sun]\nsaturation = 1.0", "sensors.fine_sun.saturation"),
    ("[sensors.magnetometer]\nsaturation = -1e-5", "sensors.magnetometer.saturation"),
    ("[sensors.magnetometer]\nquantisation_bits = 12", "sensors.magnetometer.quantisation_bits"),
    ("[sensors.coarse_sun]\nresidual_field_b_T = [1e-7, 0.0, 0.0]", "sensors.coarse_sun.residual_field_b_T"),
    ("[sensors.magnetometer]\nresidual_field_b_T = [1e-7, 0.0]", "sensors.magnetometer.residual_field_b_T"),
    ("[actuators.wheels]\ntorque_scale = [1.0, 1.0]", "actuators.wheels.torque_scale"),
    ("[actuators.wheels]\ntorque_scale = [1.0, 0.0, 1.0]", "actuators.wheels.torque_scale[1]"),
    ("[actuators.wheels]\naxis_misalignment_rad = [[0.0, 0.0, 0.0]]", "actuators.wheels.axis_misalignment_rad"),
    ("[actuators.magnetorquers]\ndipole_scale = [1.0, -1.0, 1.0]", "actuators.magnetorquers.dipole_scale[1]"),
    ("[actuators.magnetorquers]\naxis_misalignment_rad = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 9.0]]",
     "actuators.magnetorquers.axis_misalignment_rad[2]"),
])
def test_bad_realism_values_name_the_field(toml, field):
    with pytest.raises(ScenarioError, match=field.replace("[", r"\[").replace("]", r"\]")):
        sc.loads(toml)


# ------------------------------------------------------------------ the kernels
def test_rotation_matrix_is_the_active_rotation():
    """R(θ e_z) turns x̂ towards ŷ by θ (right hand); R is orthonormal; R(θ) = A(q(θ))ᵀ."""
    th = 0.3
    np.testing.assert_allclose(rotation_matrix([0.0, 0.0, th]) @ [1.0, 0.0, 0.0], [math.cos(th), math.sin(th), 0.0],
                               atol=UNIT_ROUND_OFF)
    R = rotation_matrix([0.1, -0.2, 0.05])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=UNIT_ROUND_OFF)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=UNIT_ROUND_OFF)


@pytest.mark.parametrize("bits", [1, 4, 10])
def test_quantise_rounds_to_the_lsb(bits):
    """Mid-tread rounding over ±L: every output is a multiple of the LSB 2L/2ⁿ within LSB/2 of the input (inside
    the range), clipped to ±L outside it."""
    rng = np.random.default_rng(3)
    L = 2.5
    lsb = 2 * L / 2**bits
    for _ in range(200):
        x = rng.uniform(-1.2 * L, 1.2 * L, 3)
        q = x.copy()
        quantise(q, L, bits)
        inside = np.abs(x) <= L - lsb / 2
        assert np.all(np.abs(q[inside] - x[inside]) <= lsb / 2 + 1e-15)
        assert np.all(np.abs(q) <= L)
        on_grid = np.abs(q / lsb - np.rint(q / lsb)) < 1e-9
        assert np.all(on_grid | (np.abs(q) == L))
    q = np.array([0.3, -0.7, 0.1])
    quantise(q, 1.0, 0)
    np.testing.assert_array_equal(q, [0.3, -0.7, 0.1])  # 0 bits: off


def test_direction_measurement_everything_off_is_the_thesis_formula():
    """With R = I, no bias, quantisation or saturation: normalise(v/|v| + σ n) to the last bit (the preset)."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        v, n = rng.normal(size=3) * 3e-5, rng.normal(size=3)
        out = np.empty(3)
        assert direction_measurement(v, np.eye(3), np.zeros(3), 1e-2, n, 0, 0.0, out)
        u = v / math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
        m = u + 1e-2 * n
        np.testing.assert_array_equal(out, m / math.sqrt(m[0] ** 2 + m[1] ** 2 + m[2] ** 2))


# ------------------------------------------------------------------ the sensors in the simulator
def test_misaligned_sensor_measures_the_rotated_vector():
    """noise-free: the magnetometer measures R(θ) b̂ exactly, so its error angle is the closed form
    2 asin(sin(|θ|/2) |ê × b̂|) — the misalignment angle itself where the field is perpendicular to the axis;
    the fine sun sensor's mean error equals the misalignment angle (θ perpendicular to the sun)."""
    theta = np.array([0.0, 0.0, 0.02])
    _, tel = run(sensors=sensors_with(magnetometer={"noise_free": True, "misalignment_rad": tuple(theta)}))
    b = unit(tel["mag_true_b_T"])
    m = tel["meas_mag"]
    np.testing.assert_allclose(m, b @ rotation_matrix(theta).T, atol=UNIT_ROUND_OFF)
    ang = np.arccos(np.clip(np.sum(m * b, axis=1), -1, 1))
    e = theta / np.linalg.norm(theta)
    expect = 2 * np.arcsin(math.sin(0.01) * np.linalg.norm(np.cross(e, b), axis=1))
    np.testing.assert_allclose(ang, expect, atol=1e-7)  # arccos near 1 loses ~sqrt(eps) ≈ 1.5e-8 rad
    # sun following in steady state (from 1200 s) holds the sun near body +z: a misalignment about body x then
    # turns every fine-sun measurement by the closed form, ≈ |θ| (|x̂ × ŝ| ≥ cos 2° while the sun is within 2°)
    th = 5e-3
    _, tel3 = run(duration_s=1600.0,
                  sensors=sensors_with(fine_sun={"noise_free": True, "misalignment_rad": (th, 0.0, 0.0)}))
    ok = tel3["valid_sun_fine"] & (tel3["t_s"] >= 1200.0)
    assert ok.sum() > 250
    v = tel3["sun_true_b"][ok]
    assert v[:, 2].min() > math.cos(math.radians(2.0))
    err = np.arccos(np.clip(np.sum(tel3["meas_sun_fine"][ok] * v, axis=1), -1, 1))
    perp = np.linalg.norm(np.cross([1.0, 0.0, 0.0], v), axis=1)
    np.testing.assert_allclose(err, 2 * np.arcsin(math.sin(th / 2) * perp), atol=1e-7)
    assert err.mean() == pytest.approx(th, rel=1 - math.cos(math.radians(2.0)))


def test_misalignment_with_noise_biases_the_mean_error():
    """σ > 0: m − R b̂ has zero mean (5 σ/√n, as the noise test) while m − b̂ averages to the misalignment's shift."""
    theta = (0.0, 0.0, 0.05)
    s, tel = run(duration_s=600.0, sensors=sensors_with(magnetometer={"misalignment_rad": theta}))
    sig = s.sensors.magnetometer.sigma
    b = unit(tel["mag_true_b_T"])
    m = tel["meas_mag"]
    n = len(m)
    rb = b @ rotation_matrix(theta).T
    assert np.abs((m - rb).mean(axis=0)).max() < 5 * sig / math.sqrt(n)
    shift = np.linalg.norm((rb - b).mean(axis=0))
    assert np.linalg.norm((m - b).mean(axis=0)) == pytest.approx(shift, abs=5 * sig * math.sqrt(3 / n))


def test_bias_and_residual_field_closed_form():
    """Noise-free: m = normalise(R(B + B_res)/|…| + bias) with R = I."""
    bias, b_res = np.array([0.02, -0.01, 0.0]), np.array([3e-7, -2e-7, 5e-7])
    _, tel = run(sensors=sensors_with(magnetometer={"noise_free": True, "bias": tuple(bias),
                                                    "residual_field_b_T": tuple(b_res)}))
    expect = unit(unit(tel["mag_true_b_T"] + b_res) + bias)
    np.testing.assert_allclose(tel["meas_mag"], expect, atol=UNIT_ROUND_OFF)
    # and the torque uses the Earth field only (the spacecraft's own field exerts no torque on itself)
    np.testing.assert_allclose(tel["magnetic_torque_b"], np.cross(tel["dipole_applied_b"], tel["mag_true_b_T"]),
                               rtol=0.0, atol=1e-20)


def test_quantisation_error_within_half_an_lsb():
    """Noise-free, n bits over [−1, 1]: each axis moves by ≤ LSB/2, so the direction error is ≤ asin(√3 LSB/2)
    (a 3-vector
    displaced by at most √3 LSB/2 from a unit vector); the error is there (not off) and its RMS per tangent axis is
    that of a uniform rounding error, LSB/√12, within 30 % (≈ 300 correlated samples)."""
    bits = 7
    lsb = 2.0 / 2**bits
    _, tel = run(duration_s=1600.0, sensors=sensors_with(fine_sun={"noise_free": True, "quantisation_bits": bits}))
    ok = tel["valid_sun_fine"]
    assert ok.sum() > 200
    m, v = tel["meas_sun_fine"][ok], tel["sun_true_b"][ok]
    err = np.arccos(np.clip(np.sum(m * v, axis=1), -1, 1))
    assert err.max() <= math.asin(math.sqrt(3) * lsb / 2)
    d = m - v
    tangent = d - np.sum(d * v, axis=1, keepdims=True) * v
    rms_axis = math.sqrt(np.mean(np.sum(tangent**2, axis=1)) / 2)
    assert rms_axis == pytest.approx(lsb / math.sqrt(12), rel=0.3)


def test_magnetometer_saturation_clips_and_quantises_in_tesla():
    """Noise-free: m = normalise(clip(B, ±L)) per axis; with n bits the tesla values sit within LSB/2 = L/2ⁿ of the
    clipped field."""
    _, nominal = run(sensors=sensors_with(magnetometer={"noise_free": True}))
    B = nominal["mag_true_b_T"]
    L = 0.6 * np.abs(B).max()  # clips the largest components on part of the run
    _, tel = run(sensors=sensors_with(magnetometer={"noise_free": True, "saturation": L}))
    np.testing.assert_allclose(tel["mag_true_b_T"], B, rtol=0.0, atol=0.0)  # same truth (no torque from a sensor)
    clipped = np.clip(B, -L, L)
    assert (np.abs(B) > L).any(axis=1).sum() > 10
    np.testing.assert_allclose(tel["meas_mag"], unit(clipped), atol=UNIT_ROUND_OFF)
    bits = 10
    lsb = 2 * L / 2**bits
    _, tq = run(sensors=sensors_with(magnetometer={"noise_free": True, "saturation": L, "quantisation_bits": bits}))
    # the measured direction is that of a vector whose axes are within LSB/2 of the clipped field, so its angle
    # from the clipped field is at most asin(√3 LSB/2 / |clip(B)|); and quantisation is on (not a no-op)
    m = tq["meas_mag"]
    err = np.arccos(np.clip(np.sum(m * unit(clipped), axis=1), -1, 1))
    assert np.all(err <= np.arcsin(math.sqrt(3) * lsb / 2 / np.linalg.norm(clipped, axis=1)) + 1e-7)
    assert err.max() > 0.1 * lsb / np.linalg.norm(clipped, axis=1).max()


# ------------------------------------------------------------------ the actuators
def test_wheel_torque_scale_shows_in_the_applied_torque():
    """applied = sat(s · cmd); away from the limits, applied = s · cmd, and ḣ_w = applied (exact over a step)."""
    scale = np.array([1.05, 0.9, 1.0])
    base = Scenario().actuators
    act = dataclasses.replace(base, wheels=dataclasses.replace(base.wheels, torque_scale=tuple(scale)))
    s, tel = run(actuators=act)
    cmd, app = tel["wheel_torque_cmd"], tel["wheel_torque_applied"]
    free = np.abs(cmd * scale) < s.actuators.wheels.torque_max_Nm
    free &= (np.abs(tel["h_w"]) < 0.5 * s.actuators.wheels.h_max_Nms)
    assert free.sum() > 100
    np.testing.assert_allclose(app[free], (cmd * scale)[free], rtol=1e-15, atol=0.0)
    sat = ~free & (np.abs(cmd * scale) >= s.actuators.wheels.torque_max_Nm)
    assert np.all(np.abs(app[sat]) <= s.actuators.wheels.torque_max_Nm)
    # ten substep additions of τ h to |h_w| ≲ 0.06: absolute round-off ≈ 10 eps |h_w|
    np.testing.assert_allclose(np.diff(tel["h_w"], axis=0), app[:-1] * s.time.dt_s, rtol=0.0,
                               atol=10 * np.finfo(float).eps * np.abs(tel["h_w"]).max())


def test_wheel_axis_misalignment_moves_the_true_spin_axes():
    """Torque-free except the wheels (gravity gradient, aerodynamics off; sunlight, so no dumping): the inertial
    angular momentum of body + wheels about the TRUE (misaligned) axes is conserved (RK4: 1e-9 relative), while
    the one formed with the nominal axes is off by ≈ |θ| |h_w| — the effect is real and of the right size."""
    mis = ((0.0, 0.02, 0.0), (0.0, 0.0, 0.0), (-0.015, 0.0, 0.01))
    base = Scenario()
    act = dataclasses.replace(base.actuators,
                              wheels=dataclasses.replace(base.actuators.wheels, axis_misalignment_rad=mis))
    dist = dataclasses.replace(base.disturbances, gravity_gradient=False, aerodynamic=False)
    s, tel = run(duration_s=600.0, actuators=act, disturbances=dist)
    assert (~tel["eclipse"]).all() and np.abs(tel["dipole_applied_b"]).max() == 0.0
    wheels = ReactionWheels(s.actuators.wheels, s.time.dt_s)
    np.testing.assert_allclose(wheels.true_axes_b[1], wheels.axes_b[1], atol=0.0)
    J = s.spacecraft.inertia
    A_bi = quat_to_dcm(tel["q_bi"])

    def h_inertial(axes):
        return np.einsum("nji,nj->ni", A_bi, tel["omega_bi_b"] @ J.T + tel["h_w"] @ axes)

    H_true = h_inertial(wheels.true_axes_b)
    H_nom = h_inertial(wheels.axes_b)
    h_scale = np.abs(tel["h_w"]).max()
    assert h_scale > 1e-4  # the wheels work (the slew from the preset's initial attitude)
    assert np.abs(H_true - H_true[0]).max() < 1e-9 * max(np.linalg.norm(H_true[0]), h_scale)
    drift_nom = np.abs(H_nom - H_nom[0]).max()
    assert 0.1 * 0.02 * h_scale < drift_nom < 3 * 0.025 * 2 * h_scale


def test_coil_scale_and_misalignment_in_the_produced_dipole():
    """dipole_applied = Σ c_i clip(m_i) R(θ_i) a_i, dipole_cmd keeps the nominal axes and scales, torque m × B."""
    scale = (0.8, 1.2, 1.0)
    mis = ((0.0, 0.0, 0.05), (0.03, 0.0, 0.0), (0.0, 0.0, 0.0))
    base = Scenario()
    act = dataclasses.replace(base.actuators, magnetorquers=dataclasses.replace(
        base.actuators.magnetorquers, dipole_scale=scale, axis_misalignment_rad=mis))
    s, tel = run(duration_s=600.0, start_offset_s=3000.0, actuators=act,
                 initial=dataclasses.replace(base.initial, q_bo=(0.0, 0.0, 0.0, 1.0),
                                             wheel_momentum_Nms=(0.01, -0.008, 0.006)))
    cmd = tel["dipole_cmd_b"]
    assert np.abs(cmd).max() > 0.0  # dumping runs
    coils = Magnetorquers(s.actuators.magnetorquers)
    per_coil = cmd @ np.linalg.pinv(coils.axes_b.T).T  # nominal per-coil dipoles (already clipped)
    true_axes = np.array([rotation_matrix(m) @ a for a, m in zip(coils.axes_b, mis, strict=True)])
    expect = (per_coil * np.asarray(scale)) @ true_axes
    np.testing.assert_allclose(tel["dipole_applied_b"], expect, rtol=0.0,
                               atol=1e-15 * s.actuators.magnetorquers.m_max_Am2)
    assert np.abs(tel["dipole_applied_b"] - cmd).max() > 0.01 * np.abs(cmd).max()
    np.testing.assert_allclose(tel["magnetic_torque_b"], np.cross(tel["dipole_applied_b"], tel["mag_true_b_T"]),
                               rtol=0.0, atol=1e-20)



def test_nan_command_is_not_saturated_into_a_torque():
    """A NaN command (a diverged onboard estimate) stays NaN through the limits, so the run stops on a non-finite
    state instead of flying a saturated torque."""
    from testbed.interfaces import Commands

    wheels = ReactionWheels(Scenario().actuators.wheels, 1.0)
    out = wheels.saturate(np.array([np.nan, 1.0, -1.0]), np.zeros(3))
    assert np.isnan(out[0]) and out[1] == wheels.torque_max and out[2] == -wheels.torque_max
    assert np.isnan(Magnetorquers(Scenario().actuators.magnetorquers).saturate(np.array([np.nan, 0.0, 0.0]))).any()

    class Diverged:
        def step(self, k, meas, ctrl):
            return Commands(np.full(3, np.nan) if k >= 5 else np.zeros(3), np.zeros(3))

    base = Scenario()
    s = base.replace(time=dataclasses.replace(base.time, duration_s=20.0))
    with pytest.raises(FloatingPointError, match="non-finite truth state at step 6"):
        simulate(s, onboard=Diverged())


def test_direction_noise_is_one_array_of_each_sensors_stream():
    """The direction sensors' draws are written into one (4, N, 3) array (the loop's input, no stacked copy; issue
    16): each slice is exactly the standard-normal draw of that sensor's own stream, in the order of
    ``DIRECTION_SENSORS``, ``direction`` holds views of it, and a noise-free sensor gets zeros without moving the
    others' draws."""
    from testbed.interfaces import DIRECTION_SENSORS
    from testbed.sensors import DIRECTION_CONFIG, SENSOR_STREAMS, SensorNoise

    assert tuple(DIRECTION_CONFIG) == DIRECTION_SENSORS
    cfg = Scenario().sensors
    quiet = dataclasses.replace(cfg, nadir=dataclasses.replace(cfg.nadir, noise_free=True))
    n = 257
    for config in (cfg, quiet):
        noise = SensorNoise(config, n, 3, np.random.SeedSequence(11), 1.0)
        children = np.random.SeedSequence(11).spawn(len(SENSOR_STREAMS))
        assert noise.direction_stacked.shape == (4, n, 3)
        for i, name in enumerate(DIRECTION_SENSORS):
            if getattr(config, DIRECTION_CONFIG[name]).noise_free:
                expected = np.zeros((n, 3))
            else:
                expected = np.random.default_rng(children[SENSOR_STREAMS[name]]).standard_normal((n, 3))
            np.testing.assert_array_equal(noise.direction_stacked[i], expected, err_msg=name)
            assert np.shares_memory(noise.direction[name], noise.direction_stacked)
            np.testing.assert_array_equal(noise.direction[name], expected)
