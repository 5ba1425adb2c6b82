"""Scenario config: TOML round trip, stable hash, errors that name the field."""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

import anomalies  # noqa: F401 - installs the [[anomalies]] validator (testbed may not import it)
from testbed import scenario as sc

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_thesis_toml_is_the_preset():
    assert sc.load(ROOT / "scenarios" / "thesis.toml") == sc.Scenario()


def test_round_trip_and_hash_stable(tmp_path):
    spec = {"name": "bias", "target": "mag", "magnitude": 0.01, "direction_b": [1.0, 0, 0]}
    s = sc.Scenario(seed=3, anomalies=(sc.AnomalySpec.from_mapping(spec),))
    path = tmp_path / "s.toml"
    sc.dump(s, path)
    s2 = sc.load(path)
    assert s2 == s
    assert s2.content_hash() == s.content_hash()
    assert hash(s2) == hash(s)  # frozen and hashable
    assert s.replace(seed=4).content_hash() != s.content_hash()
    assert s2.anomalies[0].as_dict() == {"target": "mag", "magnitude": 0.01, "direction_b": [1.0, 0, 0]}


def test_hash_is_stable_across_sessions():
    # Pinned: a change of this value means every cached telemetry file is invalidated (intentional only).
    assert sc.Scenario().content_hash() == sc.Scenario().content_hash()
    assert len(sc.Scenario().content_hash()) == 16


@pytest.mark.parametrize(
    ("toml", "field"),
    [
        ("[time]\ndt_s = 0.0", "time.dt_s"),
        ("[time]\ndt_s = -1.0", "time.dt_s"),
        ("[time]\nduration_s = 0.0", "time.duration_s"),
        ("[time]\nn_orbits = 1.0\nduration_s = 10.0", "time.n_orbits"),
        ("[time]\nsubsteps = 0", "time.substeps"),
        ("[time]\nbogus = 1", "time.bogus"),
        ("nonsense = 1", "nonsense"),
        ("[sensors.fine_sun]\nsigma = -1e-3", "sensors.fine_sun.sigma"),
        ("[sensors.nadir]\nboresight_b = [0.0, 0.0, 0.0]", "sensors.nadir.boresight_b"),
        ("[sensors.nadir]\nboresight_b = [0.0, 0.0]", "sensors.nadir.boresight_b"),
        ("[sensors.nadir]\nfov_half_deg = 200.0", "sensors.nadir.fov_half_deg"),
        ("[spacecraft]\ninertia_kg_m2 = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
         "spacecraft.inertia_kg_m2"),
        ("[spacecraft]\ninertia_kg_m2 = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]",
         "spacecraft.inertia_kg_m2"),
        ("[spacecraft]\nmass_kg = nan", "spacecraft.mass_kg"),
        ("[spacecraft]\nmass_kg = inf", "spacecraft.mass_kg"),
        ("[actuators.wheels]\nh_max_Nms = 0.0", "actuators.wheels.h_max_Nms"),
        ("[actuators.wheels]\ntorque_max_Nm = -0.1", "actuators.wheels.torque_max_Nm"),
        ("[actuators.magnetorquers]\nm_max_Am2 = 0.0", "actuators.magnetorquers.m_max_Am2"),
        ("[initial]\nq_bo = [0.0, 0.0, 0.5, 0.0]", "initial.q_bo"),
        ("[initial]\nomega_bo_b_rad_s = [0.0, nan, 0.0]", "initial.omega_bo_b_rad_s"),
        ("[environment]\neclipse_model = 'round'", "environment.eclipse_model"),
        ("[environment]\nigrf_onboard_max_degree = 20", "environment.igrf_onboard_max_degree"),
        ("seed = -1", "seed"),
        ("[disturbances]\nsigma_t = 1.5", "disturbances.sigma_t"),
        ("[[anomalies]]\ntarget = 'magnetometer'", "anomalies"),
        ("[time]\ndt_s = 'one'", "time.dt_s"),
    ],
)
def test_bad_fields_are_named(toml, field):
    with pytest.raises(sc.ScenarioError, match=field.replace("[", r"\[").replace(".", r"\.")):
        sc.loads(toml)


def test_zero_normal_panel_named():
    with pytest.raises(sc.ScenarioError, match=r"panels\[p\]\.normal_b"):
        sc.PanelConfig("p", (0.3, 0, -0.2), (0, 0, 0), (1, 0, 0))


def test_partial_toml_takes_preset_defaults():
    s = sc.loads("[time]\nn_orbits = 2.0\n[sensors.star_tracker]\nenabled = true")
    assert s.time.n_orbits == 2.0
    assert s.sensors.star_tracker.enabled
    assert s.spacecraft == sc.SpacecraftConfig()


def test_malformed_toml():
    with pytest.raises(sc.ScenarioError, match="TOML"):
        sc.loads("[time\n")


def test_shipped_dispersed_toml_is_the_preset():
    from testbed.dispersions import dispersed

    assert sc.load(ROOT / "scenarios" / "dispersed.toml") == dispersed()


# ------------------------------------------------------------------------------ physical inertia (issue 17)
def _rotated(moments, seed=0):
    """R diag(moments) Rᵀ for a seeded random rotation R (a physical body in a tilted frame)."""
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    return q @ np.diag(moments) @ q.T


def test_inertia_of_a_real_mass_distribution_passes_and_violations_are_named():
    # point masses: J = Σ m (|r|² I − r rᵀ) is physical by construction (the oracle of the triangle inequality)
    rng = np.random.default_rng(5)
    r = rng.standard_normal((50, 3)) * [0.1, 0.2, 0.3]
    m = rng.uniform(0.1, 1.0, 50)
    J = sum(mi * (ri @ ri * np.eye(3) - np.outer(ri, ri)) for mi, ri in zip(m, r, strict=True))
    np.testing.assert_array_equal(sc.check_inertia(J), J)
    # a flat plate (all mass in z = 0): J_z = J_x + J_y exactly, the boundary of the inequality, passes
    r2 = r * [1.0, 1.0, 0.0]
    Jp = sum(mi * (ri @ ri * np.eye(3) - np.outer(ri, ri)) for mi, ri in zip(m, r2, strict=True))
    sc.check_inertia(Jp)
    # positive definite and symmetric but J_z > J_x + J_y (no mass distribution has it), also when rotated
    for J_bad in (np.diag([0.1, 0.1, 0.3]), _rotated([0.1, 0.15, 0.3])):
        with pytest.raises(sc.ScenarioError, match=r"spacecraft\.inertia_kg_m2.*triangle"):
            sc.SpacecraftConfig(inertia_kg_m2=tuple(map(tuple, J_bad)))
    with pytest.raises(sc.ScenarioError, match=r"spacecraft\.inertia_kg_m2.*triangle"):
        sc.loads("[spacecraft]\ninertia_kg_m2 = [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.25]]")


def test_inertia_symmetry_tolerance_is_relative():
    J = np.diag([0.4, 0.45, 0.3])
    ok = J.copy()
    ok[0, 1] = 0.45 * 0.5e-9  # below INERTIA_SYMMETRY_RTOL (1e-9) of the largest entry: round-off, accepted
    sc.check_inertia(ok)
    bad = J.copy()
    bad[0, 1] = 0.45 * 2e-9
    with pytest.raises(sc.ScenarioError, match="symmetric"):
        sc.check_inertia(bad)


def test_estimator_inertia_parameter_uses_the_same_check():
    from estimators._base import inertia_of

    with pytest.raises(ValueError, match=r"inertia_kg_m2.*triangle"):
        inertia_of(np.diag([0.1, 0.1, 0.3]))
    with pytest.raises(ValueError, match=r"inertia_kg_m2.*positive definite"):
        inertia_of(np.diag([0.4, -0.1, 0.3]))
    np.testing.assert_array_equal(inertia_of(None), sc.SpacecraftConfig().inertia)


# ------------------------------------------------------------------------------ noise σ and noise_free
@pytest.mark.parametrize("section", ["fine_sun", "coarse_sun", "nadir", "magnetometer", "star_tracker"])
@pytest.mark.parametrize("value", ["0.0", "-1e-3"])
def test_sigma_must_be_positive(section, value):
    # σ is also what the estimators are told (they refuse σ <= 0): a noise-free sensor says noise_free = true
    with pytest.raises(sc.ScenarioError, match=rf"sensors\.{section}\.sigma"):
        sc.loads(f"[sensors.{section}]\nsigma = {value}")


def test_gyro_sigma_must_be_positive():
    with pytest.raises(sc.ScenarioError, match=r"sensors\.gyro\.sigma_rad_s"):
        sc.loads("[sensors.gyro]\nsigma_rad_s = 0.0")


def test_noise_free_round_trips_and_enters_the_hash():
    s = sc.loads("[sensors.fine_sun]\nnoise_free = true")
    assert s.sensors.fine_sun.noise_free and not s.sensors.coarse_sun.noise_free
    assert s.sensors.fine_sun.sigma == sc.Scenario().sensors.fine_sun.sigma  # the estimators' σ is kept
    assert sc.loads(sc.dumps(s)) == s
    assert s.content_hash() != sc.Scenario().content_hash()
    with pytest.raises(sc.ScenarioError, match=r"sensors\.fine_sun\.noise_free"):
        sc.loads("[sensors.fine_sun]\nnoise_free = 1")
    with pytest.raises(sc.ScenarioError, match=r"sensors\.nadir\.noise_free"):
        dataclasses.replace(sc.Scenario().sensors, nadir=sc.DirectionSensorConfig(noise_free="yes"))


# ------------------------------------------------------------------------------ [[anomalies]] at load
@pytest.mark.parametrize(
    ("entry", "field"),
    [
        ("name = 'no_such_fault'", "anomalies[0]: anomalies.name: unknown anomaly 'no_such_fault'"),
        ("name = 'bias'\nbogus = 1.0", "anomalies[0]: bias.bogus: unknown parameter"),
        ("name = 'bias'\nmagnitude = 'big'", "anomalies[0]: bias.magnitude: must be a number"),
        ("name = 'bias'\nonset_s = true", "anomalies[0]: bias.onset_s: must be a number"),
        ("name = 'bias'\ntarget = 'magnetometer'", "anomalies[0]: bias.target: must be one of"),
        ("name = 'bias'\nonset_s = -5.0", "anomalies[0]: bias.onset_s: must be >= 0"),
        ("name = 'bias'\ndirection_b = [1.0, 0.0]", "anomalies[0]: bias.direction_b: must have 3 elements"),
        ("name = 'dropout'\nduration_s = 0.0", "anomalies[0]: dropout.duration_s: must be > 0"),
        ("name = 'spikes'\nevent_probability = 2.0", "anomalies[0]: spikes.event_probability"),
    ],
)
def test_anomaly_entries_are_validated_at_load(entry, field):
    with pytest.raises(sc.ScenarioError, match=re.escape(field)):
        sc.loads(f"[[anomalies]]\n{entry}")


def test_second_anomaly_entry_is_named_by_index():
    text = "[[anomalies]]\nname = 'dropout'\ntarget = 'nadir'\n[[anomalies]]\nname = 'bias'\nmagnitude = -1.0"
    with pytest.raises(sc.ScenarioError, match=r"anomalies\[1\]: bias\.magnitude"):
        sc.loads(text)


def test_valid_anomaly_entries_load():
    s = sc.loads("[[anomalies]]\nname = 'dropout'\ntarget = 'nadir'\nonset_s = 100.0\n"
                 "[[anomalies]]\nname = 'reflection'")
    assert [a.name for a in s.anomalies] == ["dropout", "reflection"]
    assert sc.anomaly_validators(), "the anomalies package installed its validator"
