"""Earth albedo on the coarse sun sensor: the model against Basilisk and a closed form, its zeros, the sensor.

Oracles: Basilisk 2.12.1 ``simulation.albedo`` (uniform-albedo option) stored in ``tests/data/albedo_reference.npz``
by ``tools/basilisk_albedo_reference.py``; the Lambert-sphere phase law far from the Earth; exact zeros where no
sunlit Earth is in view; the simulator's noise-free coarse sun sensor.
"""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from testbed.environment import precompute
from testbed.environment.albedo import (
    ALBEDO_MEAN,
    ALBEDO_RANGE,
    R_EARTH_M,
    albedo_irradiance,
    lambert_sphere_far_field,
)
from testbed.scenario import Scenario, ScenarioError
from testbed.sensors import albedo_offset, mount_face_normal, photodiode_head
from testbed.simulator import simulate

REFERENCE = Path(__file__).parent / "data" / "albedo_reference.npz"

# Tolerance against Basilisk: the two models integrate the same Lambertian cell sum but (a) Basilisk 2.12.1's planet
# grid has an equatorial and a polar radius (an oblate Earth, flattening 1/298) while ours is a sphere of the
# equatorial radius (measured up to 1.15 % with both grids refined, largest over the equator) and (b) our default
# 24 × 36 grid over the visible cap is within 0.6 % of a 400 × 720 grid (measured, below). 2.5 % covers (a) + (b)
# with margin; the absolute floor 0.004 (1.5 % of the largest value, 0.27) covers geometries near the terminator or
# the diode's horizon, where a few cells decide.
BASILISK_RTOL = 0.025
BASILISK_ATOL = 0.004


@pytest.fixture(scope="module")
def ref():
    d = np.load(REFERENCE)
    return {k: d[k] for k in d.files}


def _ours(ref, **kw):
    return np.array([albedo_irradiance(ref["r_sat_m"][i], ref["sun_dir"][i], [ref["normal"][i]],
                                       float(json.loads(str(ref["meta"]))["albedo"]), **kw)[0, 0]
                     for i in range(len(ref["labels"]))])


def test_reference_file_records_its_provenance(ref):
    meta = json.loads(str(ref["meta"]))
    assert meta["basilisk_version"] == "2.12.1"
    assert "tools/basilisk_albedo_reference.py" in meta["command"]
    assert meta["albedo"] == 0.3 and meta["fov_half_deg"] == 90.0
    assert len(ref["labels"]) == 378


def test_albedo_matches_basilisk(ref):
    b = ref["albedo_at_instrument"]
    o = _ours(ref)
    assert b.max() > 0.25  # the reference covers the bright cases (nadir detector under a high sun)
    lit = b > 0.02
    rel = np.abs(o[lit] - b[lit]) / b[lit]
    assert rel.max() < BASILISK_RTOL, (ref["labels"][lit][np.argmax(rel)], rel.max())
    np.testing.assert_allclose(o, b, rtol=0, atol=BASILISK_ATOL)
    # where Basilisk finds no sunlit Earth in view (zenith-facing detectors, the night side) ours is exactly zero
    dark = b == 0.0
    assert dark.sum() >= 54  # every zenith detector (54) at least
    assert np.all(o[dark] == 0.0)


def test_default_grid_is_converged_to_its_stated_accuracy(ref):
    coarse, finer, fine = _ours(ref), _ours(ref, n_rings=48, n_azimuth=72), _ours(ref, n_rings=400, n_azimuth=720)
    lit = fine > 0.02
    e_coarse = np.abs(coarse[lit] - fine[lit]) / fine[lit]
    e_finer = np.abs(finer[lit] - fine[lit]) / fine[lit]
    # docs/sun_sensors.md states the default 24 × 36 grid's accuracy as better than 1 %
    assert e_coarse.max() < 0.01
    # the midpoint rule is second order: halving both steps divides the error by ~4 (3 allows for the cells the
    # terminator cuts, where the integrand has a kink)
    assert np.all(e_coarse > 3.0 * e_finer)


@pytest.mark.parametrize("phase_deg", [0.0, 30.0, 60.0, 90.0, 120.0])
def test_far_field_tends_to_the_lambert_sphere_phase_law(phase_deg):
    a = math.radians(phase_deg)
    sun = np.array([math.cos(a), math.sin(a), 0.0])
    errs = []
    for k in (50.0, 200.0):
        r = np.array([k * R_EARTH_M, 0.0, 0.0])
        e = albedo_irradiance(r, sun, [[-1.0, 0.0, 0.0]], 0.3, n_rings=200, n_azimuth=360)[0, 0]
        errs.append(abs(e / lambert_sphere_far_field(k * R_EARTH_M, a, 0.3) - 1.0))
    # the cap is a hemisphere only in the limit: the finite-distance correction is first order in R/r, so it falls
    # 4× from 50 R to 200 R (3–5 allows for the next order), and at 200 R (R/r = 0.5 %) it is a few R/r at most
    assert 3.0 < errs[0] / errs[1] < 5.0
    assert errs[1] < 0.02


def test_zero_without_a_sunlit_earth_in_view():
    r = np.array([R_EARTH_M + 500e3, 0.0, 0.0])
    nadir = [[-1.0, 0.0, 0.0]]
    # midnight: the visible cap (half-angle acos(R/r) = 22°) is entirely on the night side
    assert albedo_irradiance(r, [-1.0, 0.0, 0.0], nadir)[0, 0] == 0.0
    # a cell λ from the sub-satellite point is lit when the sun is less than 90° + λ from the zenith: with the sun
    # beyond 90° + cap (cap = acos(R/r)) nothing in view is lit; 0.2 rad inside it the cap's rim is
    cap = math.acos(R_EARTH_M / np.linalg.norm(r))
    for ang, lit in ((math.pi / 2 + cap + 0.02, False), (math.pi / 2 + cap - 0.2, True)):
        e = albedo_irradiance(r, [math.cos(ang), math.sin(ang), 0.0], nadir)[0, 0]
        assert (e > 0.0) == lit, (math.degrees(ang), e)
    # a detector facing away from the Earth, or behind its mounting face, sees none
    assert albedo_irradiance(r, [1.0, 0.0, 0.0], [[1.0, 0.0, 0.0]])[0, 0] == 0.0
    assert albedo_irradiance(r, [1.0, 0.0, 0.0], nadir, face=[1.0, 0.0, 0.0])[0, 0] == 0.0
    # and the model is linear in the albedo
    e1 = albedo_irradiance(r, [1.0, 0.0, 0.0], nadir, 0.3)[0, 0]
    assert albedo_irradiance(r, [1.0, 0.0, 0.0], nadir, 0.6)[0, 0] == pytest.approx(2.0 * e1, rel=1e-14)
    assert albedo_irradiance(r, [1.0, 0.0, 0.0], nadir, 0.0)[0, 0] == 0.0


def test_albedo_constants_and_bad_input():
    assert ALBEDO_MEAN == 0.30 and ALBEDO_RANGE == (0.25, 0.40)
    with pytest.raises(ValueError, match="r_sat_m"):
        albedo_irradiance([1000.0, 0.0, 0.0], [1.0, 0.0, 0.0], [[-1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="albedo"):
        albedo_irradiance([7e6, 0.0, 0.0], [1.0, 0.0, 0.0], [[-1.0, 0.0, 0.0]], 1.5)
    with pytest.raises(ValueError, match="sun_dir"):
        albedo_irradiance([7e6, 0.0, 0.0], [np.nan, 0.0, 0.0], [[-1.0, 0.0, 0.0]])
    s = Scenario()
    with pytest.raises(ScenarioError, match=r"environment\.albedo\.albedo"):
        dataclasses.replace(s.environment.albedo, albedo=-0.1)
    with pytest.raises(ScenarioError, match=r"sensors\.coarse_sun_head\.tilt_deg"):
        dataclasses.replace(s.sensors.coarse_sun_head, tilt_deg=0.0)


def test_photodiode_head_solve_recovers_a_direction():
    s = Scenario().sensors
    normals, solve = photodiode_head(s.coarse_sun.boresight_b, s.coarse_sun_head)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, rtol=1e-15)
    np.testing.assert_allclose(solve @ normals, np.eye(3), atol=1e-14)
    b = np.asarray(s.coarse_sun.boresight_b) / np.linalg.norm(s.coarse_sun.boresight_b)
    # the preset head: the boresight diode, then 4 ring diodes tilted 45°
    assert normals.shape == (5, 3)
    np.testing.assert_allclose(normals[0], b, atol=1e-15)
    np.testing.assert_allclose(normals[1:] @ b, math.cos(math.radians(45.0)), rtol=1e-14)
    ring, _ = photodiode_head(s.coarse_sun.boresight_b,
                              dataclasses.replace(s.coarse_sun_head, boresight_diode=False))
    np.testing.assert_allclose(ring, normals[1:], atol=1e-15)


def _albedo_scenario(albedo=0.3, duration_s=900.0):
    base = Scenario()
    sens = dataclasses.replace(base.sensors, coarse_sun=dataclasses.replace(base.sensors.coarse_sun, noise_free=True))
    env = dataclasses.replace(base.environment, albedo=dataclasses.replace(base.environment.albedo, enabled=True,
                                                                           albedo=albedo))
    return base.replace(sensors=sens, environment=env, time=dataclasses.replace(base.time, duration_s=duration_s))


def test_coarse_sensor_sees_sun_plus_albedo_through_its_diodes():
    s = _albedo_scenario()
    env = precompute(s)
    tel = simulate(s, env=env)
    off = simulate(s.replace(environment=Scenario().environment), env=env)
    sun, nadir = tel["sun_true_b"], tel["nadir_true_b"]
    cfg = s.sensors
    normals, solve = photodiode_head(cfg.coarse_sun.boresight_b, cfg.coarse_sun_head)
    face = mount_face_normal(cfg.coarse_sun.position_m, s.spacecraft.body_size_m)
    r = np.linalg.norm(env.r_i_m, axis=1)
    v = tel["valid_sun_coarse"]
    assert v.sum() > 100  # the sensor sees the sun on part of the run (slew from the initial attitude)
    expected = np.full((len(r), 3), np.nan)
    cur, dv = np.empty(len(normals)), np.empty(3)
    for k in np.flatnonzero(v):
        albedo_offset(nadir[k], sun[k], r[k], normals, solve, face, True, 0.3, R_EARTH_M, 24, 36, cur, dv)
        expected[k] = (sun[k] + dv) / np.linalg.norm(sun[k] + dv)
    np.testing.assert_allclose(tel["meas_sun_coarse"][v], expected[v], atol=1e-14)
    # albedo off: the noise-free sensor reports the sun exactly (the thesis sensor), same validity
    np.testing.assert_array_equal(off["valid_sun_coarse"], v)
    np.testing.assert_allclose(off["meas_sun_coarse"][v], sun[v], atol=1e-15)
    err = np.degrees(np.arccos(np.clip(np.sum(tel["meas_sun_coarse"][v] * sun[v], axis=1), -1.0, 1.0)))
    # in sun following the coarse diodes see part of the sunlit Earth: the albedo bias exceeds the sensor's own
    # noise (σ = 3e-3 rad = 0.17°) on some steps — the reason it is modelled
    assert err.max() > math.degrees(3e-3)


def test_coarse_sensor_is_unchanged_in_eclipse():
    # the coarse sensor is invalid in eclipse (sunlit only) with or without albedo; eclipse 2882–5020 s (SCENARIO.md)
    s = _albedo_scenario(0.6, 300.0)
    s = s.replace(time=dataclasses.replace(s.time, start_jd=2457925.146 + 3200.0 / 86400.0))
    tel = simulate(s)
    assert tel["eclipse"].all()
    assert not tel["valid_sun_coarse"].any()


def test_bright_albedo_anomaly_adds_the_excess_over_the_nominal():
    import anomalies

    def angle(tel):
        return np.arccos(np.clip(np.sum(tel["meas_sun_coarse"] * tel["sun_true_b"], axis=1), -1.0, 1.0))

    strong = _albedo_scenario(0.6, 600.0)
    env = precompute(strong)
    ref = simulate(strong, env=env)  # the scenario's own albedo at 0.6
    sigma = strong.sensors.coarse_sun.sigma
    for nominal in (None, 0.3):  # albedo off in the scenario, or on at the mean
        s = strong.replace(environment=Scenario().environment) if nominal is None else _albedo_scenario(nominal, 600.0)
        tel = simulate(s, anomalies=[anomalies.make("albedo", albedo=0.6)], env=env)
        v = tel["valid_sun_coarse"]
        np.testing.assert_array_equal(v, ref["valid_sun_coarse"])
        # the model is linear in the albedo, so the split 0.3 + 0.3 equals 0.6 to round-off
        np.testing.assert_allclose(tel["meas_sun_coarse"][v], ref["meas_sun_coarse"][v], atol=1e-13)
        # effect-based label: where the anomaly's own share (0.6 − nominal) turns the sensed sun by more than the
        # sensor's 1σ; that share alone is what a scenario with the albedo off and 0.6 − 0.3 = 0.3 on would show
        share = ref if nominal is None else simulate(_albedo_scenario(0.6 - nominal, 600.0), env=env)
        expected = v & (angle(share) > sigma + 1e-12)
        undecided = v & (np.abs(angle(share) - sigma) <= 1e-12)
        lab = tel["label_albedo"]
        assert lab.any()
        np.testing.assert_array_equal(lab[~undecided], expected[~undecided])
    with pytest.raises(anomalies.AnomalyError, match=r"albedo\.albedo"):
        anomalies.make("albedo", albedo=1.5)


def test_dispersed_preset_draws_the_albedo_over_its_range():
    from anomalies.registry import size_parameter
    from testbed.dispersions import disperse, dispersed

    d = dispersed(duration_s=60.0)
    assert d.environment.albedo.enabled and d.dispersions.albedo == ALBEDO_RANGE
    draws = [disperse(d.replace(seed=i), size_parameter)[1]["albedo"] for i in range(20)]
    assert all(ALBEDO_RANGE[0] <= a <= ALBEDO_RANGE[1] for a in draws) and len(set(draws)) == 20
    s, rec = disperse(d.replace(seed=3), size_parameter)
    assert s.environment.albedo.albedo == rec["albedo"]
    # the thesis preset keeps the albedo off, and a scenario with it off draws none
    assert not Scenario().environment.albedo.enabled
    off = d.replace(environment=Scenario().environment)
    assert "albedo" not in disperse(off, size_parameter)[1]
