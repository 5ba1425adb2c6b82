"""Per-run dispersions (testbed.dispersions; DESIGN.md "Version 2: what a run varies", issue 13 item 1).

Distribution checks use enough draws that a correct sampler passes with probability > 99.9 %: each bound is
four standard errors of the estimated moment (stated at the assertion); the draws are seeded (deterministic).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from sgp4.api import Satrec

from anomalies.registry import size_parameter
from testbed import scenario as sc
from testbed.dispersions import disperse, dispersed, quantity_rng, shifted_tle
from testbed.environment.orbit import parse_tle
from testbed.scenario import AnomalySpec, DispersionsConfig, Scenario, ScenarioError

FULL = DispersionsConfig(
    epoch_span_days=365.25, raan_span_deg=360.0, arg_latitude=True, initial_attitude=True, initial_rate_deg_s=0.1,
    estimate_attitude_error_deg=(1.0, 10.0), estimate_rate_error_deg_s=(0.005, 0.02), density_scale_ln_sigma=0.4,
    cp_offset_m=0.01, accommodation=(0.6, 1.0), inertia_principal_frac=0.05, inertia_axes_deg=2.0,
    anomaly_onset=True, anomaly_duration_frac=(0.1, 0.4), anomaly_size_scale=(0.5, 2.0),
)


def _scn(seed: int = 0, d: DispersionsConfig = FULL, anomalies: tuple[AnomalySpec, ...] = ()) -> Scenario:
    return Scenario(seed=seed, dispersions=d, anomalies=anomalies, time=sc.TimeConfig(n_orbits=1.0))


def test_dispersions_table_round_trips_and_enters_the_hash():
    s = _scn()
    assert sc.loads(sc.dumps(s)) == s
    assert "[dispersions]" in sc.dumps(s)
    assert s.content_hash() != Scenario().content_hash()
    other = _scn(d=dataclasses.replace(FULL, raan_span_deg=10.0))
    assert other.content_hash() != s.content_hash()


def test_disabled_or_absent_dispersions_leave_the_preset_unchanged():
    assert disperse(Scenario()) == (Scenario(), {})
    off = Scenario(dispersions=dataclasses.replace(FULL, enabled=False))
    got, rec = disperse(off)
    assert got == Scenario() and rec == {}


def test_draws_are_deterministic_per_seed_and_differ_between_seeds_and_streams():
    a, ra = disperse(_scn(3), size_parameter)
    b, rb = disperse(_scn(3), size_parameter)
    assert a == b and ra == rb
    c, _ = disperse(_scn(4), size_parameter)
    assert c.orbit != a.orbit
    t, _ = disperse(_scn(3, dataclasses.replace(FULL, stream="training")), size_parameter)
    assert t.orbit != a.orbit and t.initial != a.initial


def test_switching_one_dispersion_off_leaves_the_other_draws_unchanged():
    _, full = disperse(_scn(7))
    _, part = disperse(_scn(7, dataclasses.replace(FULL, epoch_span_days=0.0, accommodation=None)))
    for k, v in part.items():
        if k != "epoch_shift_days":
            assert full[k] == v, k
    assert part["epoch_shift_days"] == 0.0


def test_shifted_tle_is_valid_and_moves_epoch_raan_and_mean_anomaly_exactly():
    l1, l2 = sc.THESIS_TLE
    n1, n2 = shifted_tle(l1, l2, 200.25, raan_deg=12.5, mean_anomaly_deg=359.75)
    parse_tle(n1, n2)  # checksums and columns valid
    s0, s1 = Satrec.twoline2rv(l1, l2), Satrec.twoline2rv(n1, n2)
    # epoch printed with 8 decimals of a day (0.86 ms): the shift is exact to that resolution
    assert (s1.jdsatepoch + s1.jdsatepochF) - (s0.jdsatepoch + s0.jdsatepochF) == pytest.approx(200.25, abs=1e-8)
    assert math.degrees(s1.nodeo) == pytest.approx(12.5, abs=1e-4)  # 4 decimals in the TLE
    assert math.degrees(s1.mo) == pytest.approx(359.75, abs=1e-4)
    assert s1.inclo == s0.inclo and s1.ecco == s0.ecco and s1.no_kozai == s0.no_kozai
    # across a year boundary (2017 day 171 + 200 days = 2018 day 6)
    assert n1[18:20] == "18"


def test_orbit_and_initial_state_distributions():
    n = 400
    shifts, raans, mas, qs, errs = [], [], [], [], []
    raan0 = float(sc.THESIS_TLE[1][17:25])
    for seed in range(n):
        _, r = disperse(_scn(seed))
        shifts.append(r["epoch_shift_days"])
        raans.append(r["raan_deg"])
        mas.append(r["mean_anomaly_deg"])
        qs.append([r[f"q_bo0_{i}"] for i in range(1, 5)])
        errs.append(r["estimate_attitude_error_deg"])
    shifts, mas, errs = np.array(shifts), np.array(mas), np.array(errs)
    q = np.array(qs)
    assert shifts.min() >= 0.0 and shifts.max() < 365.25
    # uniform: mean = span/2, standard error span/sqrt(12 n); four standard errors
    assert abs(shifts.mean() - 182.6) < 4 * 365.25 / math.sqrt(12 * n)
    assert abs(mas.mean() - 180.0) < 4 * 360.0 / math.sqrt(12 * n)
    d_raan = (np.array(raans) - raan0 + 180.0) % 360.0 - 180.0
    assert np.all(np.abs(d_raan) <= 180.0)
    # uniform on SO(3): E[q_i^2] = 1/4 for each component, Var(q_i^2) = 1/8 - 1/16 ... < 1/16; SE < 1/(4 sqrt n)
    assert np.allclose((q**2).mean(axis=0), 0.25, atol=4 / (4 * math.sqrt(n)))
    assert errs.min() >= 1.0 and errs.max() <= 10.0


def test_inertia_dispersion_is_physical_and_the_onboard_model_keeps_the_design_value():
    n = 300
    rel = []
    for seed in range(n):
        s, _ = disperse(_scn(seed))
        J = np.asarray(s.spacecraft.inertia_kg_m2)
        lam = np.linalg.eigvalsh(J)
        assert np.allclose(J, J.T, atol=1e-15)
        assert np.all(lam > 0) and np.all(lam <= lam.sum() - lam)  # triangle inequality
        assert s.spacecraft.onboard_inertia_kg_m2 == Scenario().spacecraft.inertia_kg_m2
        rel.append(np.trace(J) / np.trace(Scenario().spacecraft.inertia) - 1.0)
    # trace error: sum of three principal errors of 5 % each -> sigma of the relative trace ~ 0.05 * |lam|/sum
    lam0 = np.array([0.3, 0.4, 0.45])
    sigma = 0.05 * math.sqrt(np.sum(lam0**2)) / lam0.sum()
    assert np.std(rel) == pytest.approx(sigma, rel=4 / math.sqrt(2 * n))


def test_aerodynamic_dispersion_ranges():
    scales, st = [], []
    for seed in range(300):
        s, r = disperse(_scn(seed))
        scales.append(math.log(r["density_scale"]))
        st.append(s.disturbances.sigma_t)
        assert s.environment.density_scale == pytest.approx(r["density_scale"])
    # ln(scale) ~ N(0, 0.4^2): SE of the standard deviation ~ 0.4/sqrt(2n)
    assert np.std(scales) == pytest.approx(0.4, abs=4 * 0.4 / math.sqrt(600))
    assert 0.6 <= min(st) and max(st) <= 1.0


def test_anomaly_onset_duration_and_size():
    spec = (AnomalySpec.from_mapping({"name": "bias", "target": "mag", "magnitude": 0.05}),
            AnomalySpec.from_mapping({"name": "stuck", "target": "mag"}))
    T = 5671.0
    onsets = []
    for seed in range(200):
        s, _ = disperse(_scn(seed, anomalies=spec), size_parameter)
        b, st = s.anomalies[0].as_dict(), s.anomalies[1].as_dict()
        assert 0.1 * T - 1 <= b["duration_s"] <= 0.4 * T + 1
        assert 0.0 <= b["onset_s"] <= T - b["duration_s"] + 1
        assert 0.025 <= b["magnitude"] <= 0.1
        assert "magnitude" not in st  # stuck has no size parameter
        onsets.append(b["onset_s"] / T)
    # onset phases cover the run: some in each third
    o = np.array(onsets)
    assert all(np.any((o >= a) & (o < a + 1 / 3)) for a in (0.0, 1 / 3, 2 / 3 - 0.05))


def test_training_and_evaluation_runs_share_no_geometry():
    """Issue 13 item 4: no training run shares a (TLE, epoch, onset) with an evaluation run."""
    spec = (AnomalySpec.from_mapping({"name": "bias", "target": "mag"}),)
    keys = {}
    for stream in ("training", "evaluation", "tuning"):
        d = dataclasses.replace(FULL, stream=stream)
        keys[stream] = set()
        for seed in range(40):
            s, _ = disperse(_scn(seed, d, spec), size_parameter)
            keys[stream].add((s.orbit.tle_line1[18:32], s.orbit.tle_line2, s.anomalies[0].as_dict()["onset_s"]))
    assert not keys["training"] & keys["evaluation"]
    assert not keys["tuning"] & keys["evaluation"]
    assert not keys["training"] & keys["tuning"]


def test_bad_dispersion_fields_are_named():
    with pytest.raises(ScenarioError, match=r"dispersions\.raan_span_deg"):
        DispersionsConfig(raan_span_deg=400.0)
    with pytest.raises(ScenarioError, match=r"dispersions\.accommodation"):
        DispersionsConfig(accommodation=(0.8, 1.2))
    with pytest.raises(ScenarioError, match=r"dispersions\.stream"):
        DispersionsConfig(stream="test")  # type: ignore[arg-type]
    with pytest.raises(ScenarioError, match=r"dispersions\.estimate_attitude_error_deg"):
        sc.loads("[dispersions]\nestimate_attitude_error_deg = [5.0, 1.0]\n")
    with pytest.raises(ValueError, match=r"dispersions\.stream"):
        quantity_rng(0, "nope", "epoch")
    with pytest.raises(ScenarioError, match=r"anomaly_size_scale"):
        disperse(_scn(anomalies=(AnomalySpec.from_mapping({"name": "bias"}),)))


def test_training_database_runs_are_drawn_in_the_training_stream():
    """fdir's labelled database on a dispersed base: every run's geometry comes from the training stream, so
    none shares a TLE (epoch, RAAN, phase) with an evaluation run of any seed used by the studies."""
    from fdir.dataset import _scenario

    base = _scn(0)
    train = {_scenario(base, seed, 1.0).orbit for seed in list(range(20)) + list(range(10_000, 10_020))}
    evaluation = {disperse(_scn(seed), size_parameter)[0].orbit for seed in range(50)}
    assert len(train) == 40 and not train & evaluation
    assert all(_scenario(base, 0, 1.0).dispersions is None for _ in range(1))


def test_centre_of_pressure_offset_shifts_every_moment_arm():
    """The simulator's aerodynamic torque with an offset equals Eq 3.20 (testbed.disturbances, the one
    implementation) with every surface centre shifted by the offset; round-off tolerance."""
    from testbed.attitude import quat_to_dcm
    from testbed.disturbances import OMEGA_EARTH_RAD_S, Surfaces, aerodynamic_torque, surfaces_of
    from testbed.environment import precompute
    from testbed.simulator import simulate

    base = sc.thesis(duration_s=60.0)
    off = (0.01, -0.02, 0.005)
    s = base.replace(disturbances=dataclasses.replace(base.disturbances, cp_offset_m=off))
    tel0, tel = simulate(base), simulate(s)
    env = precompute(s)
    k = 30
    A_bi = quat_to_dcm(tel["q_bi"][k])
    v_rel_i = np.cross([0.0, 0.0, OMEGA_EARTH_RAD_S], env.r_i_m[k]) - env.v_i_m_s[k]
    surf = surfaces_of(s.spacecraft)
    shifted = Surfaces(surf.area_m2, surf.normal_b, surf.centre_m + np.asarray(off))
    ref = aerodynamic_torque(A_bi @ v_rel_i, float(env.density_kg_m3[k]), shifted, s.disturbances.sigma_t,
                             s.disturbances.sigma_n, s.disturbances.exit_velocity_ratio)
    np.testing.assert_allclose(tel["aero_torque_b"][k], ref, rtol=1e-9, atol=1e-18)
    assert not np.allclose(tel0["aero_torque_b"][k], tel["aero_torque_b"][k])


def test_onboard_inertia_is_what_the_controller_uses():
    from testbed.simulator import simulate

    base = sc.thesis(duration_s=120.0)
    same = base.replace(spacecraft=dataclasses.replace(base.spacecraft,
                                                       onboard_inertia_kg_m2=base.spacecraft.inertia_kg_m2))
    np.testing.assert_array_equal(simulate(base)["wheel_torque_cmd"], simulate(same)["wheel_torque_cmd"])
    other = base.replace(spacecraft=dataclasses.replace(
        base.spacecraft, onboard_inertia_kg_m2=((0.44, 0.0, 0.0), (0.0, 0.45, 0.0), (0.0, 0.0, 0.3))))
    assert not np.allclose(simulate(base)["wheel_torque_cmd"], simulate(other)["wheel_torque_cmd"])


def test_a_dispersed_run_simulates_with_every_drawn_field():
    from testbed.dispersions import dispersed
    from testbed.simulator import simulate

    s, rec = disperse(dispersed(duration_s=60.0).replace(seed=5), size_parameter)
    assert s.dispersions is None
    for key in ("epoch_shift_days", "raan_deg", "density_scale", "sigma_t", "inertia_00_kg_m2",
                "fine_sun_misalignment_deg", "coarse_sun_bias_x", "mag_residual_x_nT", "wheel0_torque_scale",
                "coil2_misalignment_deg"):
        assert key in rec, key
    tel = simulate(s)
    assert np.all(np.isfinite(tel["q_bo"]))
    assert sc.loads(tel.meta["scenario_toml"]) == s


def test_estimators_are_given_the_onboard_inertia_not_the_truth():
    import estimators
    from testbed.simulator import simulate

    base = sc.thesis(duration_s=30.0)
    J_true = ((0.42, 0.0, 0.0), (0.0, 0.45, 0.0), (0.0, 0.0, 0.3))
    s = base.replace(spacecraft=dataclasses.replace(base.spacecraft, inertia_kg_m2=J_true,
                                                    onboard_inertia_kg_m2=base.spacecraft.inertia_kg_m2))
    hist = estimators.run(simulate(s), estimators.make("mekf"), rng=np.random.default_rng(0))
    np.testing.assert_array_equal(np.asarray(hist.params["inertia_kg_m2"]), base.spacecraft.inertia)


def test_build_cells_start_offset_is_relative_to_each_runs_drawn_epoch():
    """A start offset on a dispersed base must not undo the epoch draw (it is added to each run's own epoch)."""
    from studies._common import build_cells
    from testbed.environment import start_time

    plain = build_cells(["nominal"], 3, 0.05, base=dispersed())
    moved = build_cells(["nominal"], 3, 0.05, base=dispersed(), start_s=1000.0)
    starts = []
    for a, b in zip(plain, moved, strict=True):
        assert a.scenario.orbit.tle_line1 == b.scenario.orbit.tle_line1  # the same drawn orbit
        ja, fa = start_time(a.scenario)
        jb, fb = start_time(b.scenario)
        # 1000 s to float64 precision of a Julian date (~1e-5 s per ulp at 2.46e6 days: 1e-3 s is generous)
        assert abs(((jb - ja) + (fb - fa)) * 86400.0 - 1000.0) < 1e-3
        starts.append(jb + fb)
    assert len({round(s, 6) for s in starts}) == 3  # the epochs stay dispersed


def test_geometric_anomalies_keep_their_schedule_and_the_size_draw_its_place():
    """A reflection acts where its geometry holds: the dispersions draw the run's geometry, not a window that
    would cut the geometric window short; the draw sequence of the other quantities is unchanged."""
    from anomalies.registry import geometric

    spec = (AnomalySpec.from_mapping({"name": "reflection", "target": "sun_fine"}),
            AnomalySpec.from_mapping({"name": "bias", "target": "mag", "magnitude": 0.05}))
    assert geometric("reflection") and geometric("panel_dipole") and not geometric("bias")
    assert not geometric("wheel_failure")  # an actuator fault happens at a time, not in a geometry
    for seed in range(5):
        s, rec = disperse(_scn(seed, anomalies=spec), size_parameter, geometric)
        all_timed, _ = disperse(_scn(seed, anomalies=spec), size_parameter)
        r, b = s.anomalies[0].as_dict(), s.anomalies[1].as_dict()
        assert r.get("onset_s", 0.0) == 0.0 and r.get("duration_s") is None  # the whole run
        assert "anomaly0_reflection_onset_s" not in rec
        # the size draw and the timed anomaly's window are the same as without the predicate
        assert r["reflectance_scale"] == all_timed.anomalies[0].as_dict()["reflectance_scale"]
        assert b == all_timed.anomalies[1].as_dict()


def test_every_study_case_disperses_into_valid_anomaly_parameters():
    """The dispersed preset scales each case's size parameter by U(0.5, 2): every drawn value must still be a
    valid parameter (e.g. an albedo ≤ 1), or the main study fails before its first run."""
    from studies._common import CASES, build_cells

    cells = build_cells(list(CASES), 40, 0.05, base=dispersed())
    assert len(cells) == 40 * len(CASES)
    drawn = [dict(c.extra).get("anomaly0_albedo_albedo") for c in cells if c.case == "albedo"]
    assert all(0.25 - 1e-12 <= a <= 1.0 for a in drawn)


def test_scenario_cases_change_the_scenario_of_their_cells_only():
    """``SCENARIO_CASES``: the yaw-steering reflection and the coil-coupling cases carry their scenario change into
    every cell (before the dispersions), other cases keep the base; an unknown override names its field."""
    from studies._common import SCENARIO_CASES, build_cells, with_overrides
    from testbed.runner import StudyError

    cells = build_cells(["nominal", "reflection_yaw", "coil_coupling", "coil_blanked"], 2, 0.05, base=dispersed())
    by = {}
    for c in cells:
        by.setdefault(c.case, []).append(c.scenario)
    assert all(s.controller.attitude_profile == "thesis" for s in by["nominal"])
    assert all(s.controller.attitude_profile == "nadir_yaw_steering" for s in by["reflection_yaw"])
    assert [a.name for a in by["reflection_yaw"][0].anomalies] == ["reflection"]
    assert all(s.actuators.magnetorquers.field_at_magnetometer for s in by["coil_coupling"] + by["coil_blanked"])
    assert not any(s.controller.mag_blanking for s in by["coil_coupling"])
    assert all(s.controller.mag_blanking for s in by["coil_blanked"])
    assert not any(s.actuators.magnetorquers.field_at_magnetometer for s in by["nominal"])
    # the same seed is the same drawn run in every case (paired): only the override differs
    assert by["coil_coupling"][0].orbit == by["nominal"][0].orbit
    assert set(SCENARIO_CASES) == {"reflection_yaw", "coil_coupling", "coil_blanked"}
    with pytest.raises(StudyError, match=r"scenario\.controller\.yaw_rate"):
        with_overrides(dispersed(), {"controller": {"yaw_rate": 1.0}})
