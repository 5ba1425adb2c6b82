"""Closed-loop simulation: controller, sensors, actuators, telemetry, replay, hooks, bad input."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from testbed.attitude import angle_between_attitudes_deg, quat_mul, quat_to_dcm, rotvec_to_quat
from testbed.environment import precompute
from testbed.interfaces import DIRECTION_SENSORS, Commands
from testbed.replay import replay
from testbed.scenario import Scenario
from testbed.simulator import simulate
from testbed.telemetry import Telemetry

EPOCH_JD = 2457925.146  # thesis preset TLE epoch (SCENARIO.md)


def scenario(duration_s, start_offset_s=0.0, **changes):
    s = Scenario()
    t = dataclasses.replace(s.time, duration_s=duration_s,
                            start_jd=None if start_offset_s == 0 else EPOCH_JD + start_offset_s / 86400.0)
    return s.replace(time=t, **changes)


@pytest.fixture(scope="module")
def orbit_tel():
    """One orbit of the thesis preset, reference loop, all default disturbances."""
    return simulate(Scenario())


def test_nadir_pointing_settles_from_30_deg():
    """In eclipse from a 30° error: below 1° after 4/(ζ ωn) ≈ 600 s (2% settling of the design)."""
    base = Scenario()
    q0 = rotvec_to_quat(np.radians(30.0) * np.array([1.0, -1.0, 0.5]) / 1.5)
    s = scenario(1500.0, start_offset_s=3000.0, initial=dataclasses.replace(base.initial, q_bo=tuple(q0)))
    tel = simulate(s)
    assert tel["eclipse"].all()  # the window is inside the eclipse (thesis preset: 2882–5020 s)
    assert np.all(tel["mode"] == 0)
    err = angle_between_attitudes_deg(tel["q_bo"], [0, 0, 0, 1])
    assert err[0] == pytest.approx(30.0, abs=1e-6)
    c = base.controller
    t_settle = 4.0 / (c.zeta * c.omega_n_rad_s)
    assert err[int(t_settle):].max() < 1.0, err[int(t_settle):].max()
    assert err[: int(t_settle / 4)].min() > 1.0  # and it is not instantaneous
    w = base.actuators.wheels
    assert np.abs(tel["h_w"]).max() <= w.h_max_Nms + 1e-12
    assert np.abs(tel["wheel_torque_applied"]).max() <= w.torque_max_Nm + 1e-15


def test_momentum_dumping_reduces_wheel_momentum():
    """Eq 4.18 with the sign fixed: 200 s into nadir mode the magnetorquers bleed the wheel momentum."""
    base = Scenario()
    s = scenario(2000.0, start_offset_s=2950.0,
                 initial=dataclasses.replace(base.initial, q_bo=(0.0, 0.0, 0.0, 1.0),
                                             wheel_momentum_Nms=(0.01, -0.008, 0.006)))
    tel = simulate(s)
    assert np.all(tel["dipole_cmd_b"][:199] == 0.0)
    assert np.abs(tel["dipole_cmd_b"][250:]).max() > 0.0
    h = np.linalg.norm(tel["h_w"], axis=1)
    assert h[-1] < 0.5 * h[200]  # the wrong sign of Eq 4.18 as printed would spin the wheels up


def test_sun_following_points_panels_at_sun():
    """Sun following, no unmodelled torques: body +z within 1° of the sun in steady state."""
    base = Scenario()
    s = scenario(2000.0, disturbances=dataclasses.replace(base.disturbances, aerodynamic=False))
    tel = simulate(s)
    sunlit = ~tel["eclipse"]
    assert sunlit.all()
    ang = np.degrees(np.arccos(np.clip(tel["sun_true_b"][:, 2], -1.0, 1.0)))
    assert ang[0] > 90.0  # starts from the thesis attitude q_bo = [0, 0, 1, 0], far from the sun
    assert ang[1200:].max() < 1.0, ang[1200:].max()
    # the commanded attitude is inertially fixed in sun following (ω_ref = 0): q_c ⊗ q_oi constant,
    # with q_oi = q_bo⁻¹ ⊗ q_bi
    q_ob = np.c_[-tel["q_bo"][1200:, :3], tel["q_bo"][1200:, 3]]
    q_ci = quat_mul(tel["q_c"][1200:], quat_mul(q_ob, tel["q_bi"][1200:]))
    drift = angle_between_attitudes_deg(q_ci, q_ci[0])
    assert drift.max() < 0.05  # the sun moves ~1°/day


def test_sun_following_with_aero_reports_its_error(orbit_tel):
    """With the aerodynamic torque on, the proportional loop's steady error stays around a degree."""
    tel = orbit_tel
    ang = np.degrees(np.arccos(np.clip(tel["sun_true_b"][:, 2], -1.0, 1.0)))
    steady = slice(1200, 2800)
    assert (~tel["eclipse"][steady]).all()
    # aero torque ≲ 7e-7 N·m against Kp J/2 ≈ 3.6e-5 N·m/rad: ~1.1° (physics, not a controller flaw)
    assert 0.1 < ang[steady].max() < 2.0


def test_eclipse_fraction_of_thesis_preset(orbit_tel):
    # SCENARIO.md: 0.377 ± 0.005 (β = −8°, the author's runs' geometry with the corrected epoch)
    assert orbit_tel["eclipse"].mean() == pytest.approx(0.377, abs=0.005)


def test_disturbance_magnitudes(orbit_tel):
    """Order of magnitude for the thesis satellite (20 kg, 0.3×0.3×0.4 m, 497 km)."""
    gg = np.linalg.norm(orbit_tel["gg_torque_b"], axis=1)
    aero = np.linalg.norm(orbit_tel["aero_torque_b"], axis=1)
    assert 1e-8 < gg.max() < 1e-6
    assert 1e-8 < aero.max() < 1e-5


def test_sensor_noise_statistics(orbit_tel):
    """Tangent-plane error of each direction sensor: E|m − v|² ≈ 2σ² (2 dof), within sampling error."""
    tel, sig = orbit_tel, orbit_tel.meta["sigma"]
    truth = {"sun_fine": tel["sun_true_b"], "sun_coarse": tel["sun_true_b"], "nadir": tel["nadir_true_b"],
             "mag": tel["mag_true_b_T"] / np.linalg.norm(tel["mag_true_b_T"], axis=1, keepdims=True)}
    for s in DIRECTION_SENSORS:
        ok = tel[f"valid_{s}"]
        assert ok.sum() > 500, s
        m = tel[f"meas_{s}"][ok]
        np.testing.assert_allclose(np.linalg.norm(m, axis=1), 1.0, atol=1e-12)
        d = m - truth[s][ok]
        ratio = np.mean(np.sum(d * d, axis=1)) / (2 * sig[s] ** 2)
        # mean of χ²(2)/2 over n samples has sd 1/sqrt(n); n > 500 → 5 sd < 0.23; second-order terms ~σ²
        assert abs(ratio - 1.0) < 5.0 / math.sqrt(ok.sum()), (s, ratio)
        # zero mean along the tangent plane
        assert np.abs(d.mean(axis=0)).max() < 5 * sig[s] / math.sqrt(ok.sum())
        assert np.isnan(tel[f"meas_{s}"][~ok]).all()  # invalid is a flag and NaN, never a zero vector


def test_validity_follows_eclipse_and_fov(orbit_tel):
    tel = orbit_tel
    s = Scenario().sensors
    ecl = tel["eclipse"]
    sun = tel["sun_true_b"]
    for name, cfg in (("sun_fine", s.fine_sun), ("sun_coarse", s.coarse_sun)):
        b = np.asarray(cfg.boresight_b) / np.linalg.norm(cfg.boresight_b)
        face = np.sign(cfg.position_m[0]) * np.array([1.0, 0, 0])
        expect = ~ecl & (sun @ b > math.cos(math.radians(cfg.fov_half_deg))) & (sun @ face > 0)
        np.testing.assert_array_equal(tel[f"valid_{name}"], expect)
    assert not tel["valid_sun_fine"][ecl].any()
    # the nadir sensor is blinded whenever the sun is in its field of view
    cos_n = math.cos(math.radians(s.nadir.fov_half_deg))
    sun_in = ~ecl & (sun[:, 2] > cos_n)
    assert not tel["valid_nadir"][sun_in].any()
    assert tel["valid_nadir"][ecl & (tel["nadir_true_b"][:, 2] > cos_n)].all()
    assert tel["valid_mag"].all()


def test_star_tracker_and_gyro_when_enabled():
    base = Scenario()
    sens = dataclasses.replace(base.sensors,
                               star_tracker=dataclasses.replace(base.sensors.star_tracker, enabled=True),
                               gyro=dataclasses.replace(base.sensors.gyro, enabled=True))
    s = scenario(3000.0, start_offset_s=3000.0, sensors=sens,
                 initial=dataclasses.replace(base.initial, q_bo=(0.0, 0.0, 0.0, 1.0)))
    tel = simulate(s)
    ok = tel["star_valid"]
    assert ok.mean() > 0.5  # +y boresight, anti-normal when nadir pointing: away from sun and earth
    err = angle_between_attitudes_deg(tel["star_q_bi"][ok], tel["q_bi"][ok])
    # rotation-vector noise σ per axis: |δθ| ~ Maxwell, mean σ·sqrt(8/π)
    assert np.mean(np.radians(err)) == pytest.approx(1e-4 * math.sqrt(8 / math.pi), rel=0.05)
    g = tel["gyro"] - tel["omega_bi_b"]
    assert np.abs(g).max() < 1e-3 + 6e-4  # initial bias ≤ 1e-3 plus walk and white noise
    assert np.std(np.diff(g, axis=0)) == pytest.approx(math.sqrt(2) * 1e-4, rel=0.1)


def test_telemetry_round_trip(tmp_path):
    tel = simulate(scenario(60.0))
    df = tel.to_dataframe()
    assert "q_bo_3" in df.columns and "A_oi_ref_2_2" in df.columns
    back = Telemetry.from_dataframe(df)
    path = tmp_path / "tel.parquet"
    tel.to_parquet(path)
    disk = Telemetry.from_parquet(path)
    for t2 in (back, disk):
        assert set(t2.arrays) == set(tel.arrays)
        for k, v in tel.arrays.items():
            np.testing.assert_array_equal(t2.arrays[k], v, err_msg=k)
        assert t2.meta["scenario_hash"] == tel.meta["scenario_hash"]
    assert disk.scenario() == scenario(60.0)
    # the onboard orbit radius the estimators' gravity-gradient model uses is |r| of the onboard orbit
    env = precompute(scenario(60.0))
    np.testing.assert_allclose(tel["r_ref_m"], np.linalg.norm(env.r_i_ref_m[:tel.n_steps], axis=1), rtol=1e-15)
    assert tel.measurements(7).orbit_radius_m == tel["r_ref_m"][7]
    # telemetry of another format (an older testbed's cache) is refused by name, never replayed half-read
    df.attrs["testbed"] = dict(df.attrs["testbed"], format=1)
    with pytest.raises(ValueError, match=r"meta\['format'\]"):
        Telemetry.from_dataframe(df)


def test_replay_feeds_what_the_loop_saw():
    """The onboard hook in closed loop and a later replay see identical measurements and controls."""
    seen = []

    class Recorder:
        def step(self, k, meas, ctrl):
            seen.append((k, {n: meas.vectors_b[n].copy() for n in DIRECTION_SENSORS}, dict(meas.valid),
                         ctrl.wheel_torque_b.copy()))
            return Commands(np.array([1e-5, -1e-5, 2e-5]), np.zeros(3))

    s = scenario(120.0)
    tel = simulate(s, onboard=Recorder())
    assert tel.meta["closed_loop"]
    np.testing.assert_array_equal(tel["wheel_torque_applied"][5], [1e-5, -1e-5, 2e-5])
    out, cpu = replay(tel, lambda k, meas, ctrl: (k, {n: meas.vectors_b[n].copy() for n in DIRECTION_SENSORS},
                                                  dict(meas.valid), ctrl.wheel_torque_b.copy()))
    assert len(out) == len(seen) == tel.n_steps and cpu.shape == (tel.n_steps,)
    for a, b in zip(seen, out, strict=True):
        assert a[0] == b[0] and a[2] == b[2]
        np.testing.assert_array_equal(a[3], b[3])
        for n in DIRECTION_SENSORS:
            np.testing.assert_array_equal(a[1][n], b[1][n])


class _WheelStop:
    """A test-local plant-side hook: wheel 1 stops responding after step 50."""

    name, target, kind = "wheel_stop_test", "wheel_y", "test"

    def bind(self, ctx):
        self.n = ctx.n_steps

    def plant_side(self, k, state, plant):
        if k >= 50:
            plant.wheel_torque_Nm[1] = 0.0

    def active(self, k):
        return k >= 50


def test_plant_hook_and_label():
    tel = simulate(scenario(300.0), anomalies=[_WheelStop()])
    lab = tel["label_wheel_stop_test"]
    assert not lab[:50].any() and lab[50:].all()
    assert np.all(tel["wheel_torque_applied"][50:, 1] == 0.0)
    assert np.abs(tel["wheel_torque_cmd"][50:, 1]).max() > 1e-6
    assert tel.meta["labels"]["wheel_stop_test"]["target"] == "wheel_y"


def test_deterministic_and_seeded():
    a = simulate(scenario(100.0))
    b = simulate(scenario(100.0))
    c = simulate(scenario(100.0, seed=1))
    for k in a.arrays:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["meas_mag"], c["meas_mag"])
    # the reference loop controls on the true attitude but the tachometer's (noisy) wheel momentum
    assert angle_between_attitudes_deg(a["q_bo"], c["q_bo"]).max() < 1e-2


def test_nan_from_a_hook_is_caught():
    class Bad:
        name, target = "bad", "wheel_x"

        def bind(self, ctx):
            pass

        def plant_side(self, k, state, plant):
            plant.extra_torque_b_Nm[:] = np.nan

        def active(self, k):
            return True

    with pytest.raises(FloatingPointError, match="non-finite truth state"):
        simulate(scenario(50.0), anomalies=[Bad()])


def test_environment_reused_matches_fresh():
    s = scenario(30.0)
    env = precompute(s)
    np.testing.assert_array_equal(simulate(s, env=env)["q_bo"], simulate(s)["q_bo"])


def test_freeing_the_environment_and_step_inputs_changes_no_bit():
    """``simulate`` drops an environment it computed itself before the compiled loop and the loop-only inputs
    before finishing the telemetry (issue 16, memory): every array equals, bit for bit, a run on a caller's
    environment (which it must not touch) and the readable loop's run (which keeps the environment for hooks);
    the run covers eclipse entry, dumping, albedo and coil coupling."""
    base = _realistic(duration_s=700.0, start_offset_s=2500.0)  # sunlit coarse sensor, eclipse entry, dumping
    env_cfg = dataclasses.replace(base.environment, albedo=dataclasses.replace(base.environment.albedo, enabled=True))
    mtq = dataclasses.replace(base.actuators.magnetorquers, field_at_magnetometer=True,
                              positions_m=((0.1, 0.0, 0.0),) * 3)
    s = base.replace(environment=env_cfg, actuators=dataclasses.replace(base.actuators, magnetorquers=mtq))
    env = precompute(s)
    before = {f.name: np.array(getattr(env, f.name)) for f in dataclasses.fields(env)
              if isinstance(getattr(env, f.name), np.ndarray)}
    own, given, readable = simulate(s), simulate(s, env=env), simulate(s, loop="python")
    for other, what in ((given, "caller's environment"), (readable, "readable loop")):
        assert set(other.arrays) == set(own.arrays)
        for k, v in own.arrays.items():
            np.testing.assert_array_equal(v, other[k], err_msg=f"{what}: {k}")
    for name, arr in before.items():  # the caller's environment is intact
        np.testing.assert_array_equal(getattr(env, name), arr, err_msg=name)
    assert own["valid_sun_coarse"].any() and np.abs(own["dipole_applied_b"]).max() > 0.0


def test_plan_drops_only_the_loop_inputs():
    """:meth:`Plan.drop_step_inputs` frees the loop's inputs and keeps what the telemetry still reads."""
    from testbed.simulator import build_plan

    s = _realistic(duration_s=60.0)
    plan = build_plan(s, precompute(s))
    keep = {"star": plan.noise.star, "gyro_white": plan.noise.gyro_white, "gyro_bias": plan.noise.gyro_bias,
            "earth_radius": plan.earth_radius, "r_norm": plan.r_norm, **plan.refs}
    plan.drop_step_inputs()
    assert plan.env == () and plan.direction_noise.size == 0 and plan.noise.direction == {}
    assert plan.noise.tacho.size == 0 and plan.moon_o.size == 0
    kept = {"star": plan.noise.star, "gyro_white": plan.noise.gyro_white, "gyro_bias": plan.noise.gyro_bias,
            "earth_radius": plan.earth_radius, "r_norm": plan.r_norm, **plan.refs}
    assert all(kept[k] is v and v.shape[0] == plan.n_steps for k, v in keep.items())


def test_true_vectors_reads_the_environment_matrix_transposed():
    """Stage 1 takes ``A_oi`` and reads it transposed instead of a stored ``A_io`` copy: ``A_bo`` and the body
    vectors equal, bit for bit, the earlier form's sums ``Σ_m A_bi[i, m] A_io[m, j]`` in the same order."""
    from testbed import truth_loop

    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        A_oi = quat_to_dcm(rotvec_to_quat(rng.standard_normal(3)))
        sun_o, mag_o = rng.standard_normal(3), 3e-5 * rng.standard_normal(3)
        A_bi, A_bo, truth = np.empty((3, 3)), np.empty((3, 3)), np.empty((4, 3))
        truth_loop.true_vectors(q, np.ascontiguousarray(A_oi), sun_o, mag_o, A_bi, A_bo, truth)
        A_io = A_oi.T.copy()
        ref = np.array([[A_bi[i, 0] * A_io[0, j] + A_bi[i, 1] * A_io[1, j] + A_bi[i, 2] * A_io[2, j]
                         for j in range(3)] for i in range(3)])
        np.testing.assert_array_equal(A_bo, ref)
        for row, v in ((0, sun_o), (3, mag_o)):
            np.testing.assert_array_equal(truth[row], [ref[i, 0] * v[0] + ref[i, 1] * v[1] + ref[i, 2] * v[2]
                                                       for i in range(3)])
        np.testing.assert_array_equal(truth[2], ref[:, 2])


# ------------------------------------------------------------------ the compiled loop and the readable loop
REFERENCE = Path(__file__).parent / "data" / "reference_telemetry.npz"
# round-off only: the stored file was written by the simulator before the stage kernels replaced numpy's 3×3
# products (BLAS, possibly fused multiply-adds) with written-out sums; each op differs by ≲ 1 ulp and the controlled
# loop does not amplify it over 400 steps (measured ≈ 1e-15), so 1e-12 of each array's largest magnitude is
# round-off with a wide margin and far below any physical effect (noise σ ≥ 1e-3)
ROUND_OFF = 1e-12


def assert_same_telemetry(new, ref, keys, rel=ROUND_OFF, what=""):
    for k in keys:
        a, b = np.asarray(new[k]), np.asarray(ref[k])
        if b.dtype == bool or b.dtype.kind in "iu":
            np.testing.assert_array_equal(a, b, err_msg=f"{what} {k}")
            continue
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=f"{what} {k}: NaN pattern")
        scale = np.nanmax(np.abs(b)) if np.isfinite(b).any() else 0.0
        if scale > 0.0:
            np.testing.assert_allclose(np.nan_to_num(a), np.nan_to_num(b), rtol=0.0, atol=rel * scale,
                                       err_msg=f"{what} {k}")


@pytest.mark.parametrize("case", ["preset", "eclipse", "hooks"])
def test_reproduces_reference_telemetry(case):
    """The thesis preset (and a window with eclipse entry, dumping and three anomaly hooks) as the simulator gave it
    before the compiled loop (tools/make_reference_telemetry.py, commit 1694f09)."""
    import anomalies
    from testbed.scenario import loads

    d = np.load(REFERENCE)
    sc = loads(str(d[f"{case}__scenario_toml"]))
    # the run's inputs: today's environment with the stored magnetic fields, so a change of how IGRF is evaluated
    # (issue 16: a coarse time grid, ≤ 1 nT from the dense evaluation) leaves this comparison about the loop
    env = precompute(sc)
    fields = {f: d[f"{case}__env_{f}"] for f in ("B_i_T", "mag_o_ref_T")}
    for f, stored in fields.items():
        np.testing.assert_allclose(getattr(env, f), stored, rtol=0.0, atol=1e-9, err_msg=f)  # 1 nT
    env = dataclasses.replace(env, **fields)
    tel = simulate(sc, anomalies=anomalies.from_scenario(sc), env=env)
    # the stored labels are the geometric ones of the time; labels are effect-based since issue 15 (checked against
    # their effects in tests/test_labels.py and tests/test_anomalies.py), so only the physical arrays are compared
    keys = [f.split("__", 1)[1] for f in d.files if f.startswith(case + "__")
            and not f.endswith("scenario_toml") and "__env_" not in f and "__label_" not in f]
    assert len(keys) >= 25
    assert_same_telemetry(tel, {k: d[f"{case}__{k}"] for k in keys}, keys, what=case)
    if case != "preset":
        assert (tel["mode"] == 0).any() and (tel["mode"] == 1).any()  # both controller modes are exercised
        assert np.abs(tel["dipole_cmd_b"]).max() > 0.0  # and the dumping law


def _realistic(duration_s=400.0, start_offset_s=2800.0, **changes):
    """A window with sunlight, eclipse entry and dumping; every realism field and the star tracker and gyro on."""
    base = Scenario()
    sn = base.sensors
    sensors = dataclasses.replace(
        sn,
        fine_sun=dataclasses.replace(sn.fine_sun, misalignment_rad=(1e-3, -2e-3, 5e-4), bias=(1e-3, 0.0, -1e-3),
                                     quantisation_bits=10),
        coarse_sun=dataclasses.replace(sn.coarse_sun, quantisation_bits=6),
        nadir=dataclasses.replace(sn.nadir, misalignment_rad=(0.0, 3e-3, 0.0)),
        magnetometer=dataclasses.replace(sn.magnetometer, saturation=3e-5, quantisation_bits=12,
                                         residual_field_b_T=(2e-7, -1e-7, 3e-7), bias=(0.0, 2e-3, 0.0)),
        star_tracker=dataclasses.replace(sn.star_tracker, enabled=True),
        gyro=dataclasses.replace(sn.gyro, enabled=True))
    act = base.actuators
    actuators = dataclasses.replace(
        act,
        wheels=dataclasses.replace(act.wheels, torque_scale=(1.02, 0.97, 1.0),
                                   axis_misalignment_rad=((0.0, 5e-3, 0.0), (0.0, 0.0, 0.0), (-4e-3, 0.0, 2e-3))),
        magnetorquers=dataclasses.replace(act.magnetorquers, dipole_scale=(0.9, 1.1, 1.0),
                                          axis_misalignment_rad=((0.0, 0.0, 0.02), (0.01, 0.0, 0.0), (0.0, 0.0, 0.0))))
    return scenario(duration_s, start_offset_s=start_offset_s, sensors=sensors, actuators=actuators,
                    disturbances=dataclasses.replace(base.disturbances, wheel_imbalance=True), **changes)


@pytest.mark.parametrize("control", [True, False])
def test_compiled_and_readable_loops_agree(control):
    """Where both apply (no hooks, no onboard), the compiled loop and the readable loop give the same telemetry,
    every realism field on (both paths honour them)."""
    s = _realistic()
    env = precompute(s)
    fast = simulate(s, env=env, control=control)
    slow = simulate(s, env=env, control=control, loop="python")
    assert set(fast.arrays) == set(slow.arrays)
    assert_same_telemetry(fast, slow, sorted(fast.arrays), what=f"control={control}")
    assert fast["star_valid"].any() and np.isfinite(fast["gyro"]).all()


def test_control_off_is_a_dynamics_only_run():
    """control=False: zero commands, no mode, no commanded attitude; torque-free (gravity gradient and aerodynamics
    off) the inertial angular momentum of body + wheels is conserved (RK4 at 0.1 s: ≲ 1e-12 relative per orbit
    fraction; 1e-9 bounds it)."""
    base = Scenario()
    s = scenario(600.0, initial=dataclasses.replace(base.initial, omega_bo_b_rad_s=(0.01, -0.02, 0.015),
                                                    wheel_momentum_Nms=(0.01, 0.0, -0.005)),
                 disturbances=dataclasses.replace(base.disturbances, gravity_gradient=False, aerodynamic=False))
    tel = simulate(s, control=False)
    assert tel.meta["control"] is False
    assert np.all(tel["wheel_torque_cmd"] == 0.0) and np.all(tel["dipole_cmd_b"] == 0.0)
    assert np.all(tel["mode"] == -1) and np.isnan(tel["q_c"]).all()
    J = base.spacecraft.inertia
    H_b = tel["omega_bi_b"] @ J.T + tel["h_w"] @ np.asarray(base.actuators.wheels.axes_b, dtype=float)
    A_bi = quat_to_dcm(tel["q_bi"])
    H_i = np.einsum("nji,nj->ni", A_bi, H_b)
    np.testing.assert_allclose(H_i, np.broadcast_to(H_i[0], H_i.shape), rtol=0.0, atol=1e-9 * np.linalg.norm(H_i[0]))
    with pytest.raises(ValueError, match="control=False"):
        simulate(s, control=False, onboard=object())


def test_orbit_is_passed_to_precompute(monkeypatch):
    """simulate(orbit=...) hands the orbit source to precompute (it is passed only when given)."""
    import testbed.simulator as sim

    seen = {}
    real = sim.precompute

    def fake(scenario, **kw):
        seen.update(kw)
        return real(scenario)

    monkeypatch.setattr(sim, "precompute", fake)
    s = scenario(20.0)
    sim.simulate(s)
    assert seen == {}
    marker = object()
    sim.simulate(s, orbit=marker)
    assert seen == {"orbit": marker}
    with pytest.raises(ValueError, match="env"):
        sim.simulate(s, env=real(s), orbit=marker)
    with pytest.raises(ValueError, match="compiled"):
        sim.simulate(s, anomalies=[_WheelStop()], loop="compiled")
