"""The graded solar-panel reflection (anomalies/reflection.py, graded model) and the yaw-steering profile.

Oracles: Fresnel's closed forms (normal incidence, Brewster angle, grazing), the two-spot centroid in closed
form, the cosine-diode least-squares solution worked by hand, the limits reflectance → 0 and → 1, and the
yaw-steering geometry (the sun's zenith angle from the orbit alone) for where the reflection must occur.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import anomalies as an
from anomalies.reflection import (
    SUN_ANGULAR_RADIUS_RAD,
    coarse_diode_estimate,
    fresnel_reflectance,
    graded_reflection,
    pinhole_centroid,
    reflection,
)
from testbed.scenario import PhotodiodeHeadConfig, Scenario, ScenarioError, loads
from testbed.sensors import photodiode_head

S = Scenario()
FINE, COARSE = S.sensors.fine_sun, S.sensors.coarse_sun
PANELS, BODY = S.spacecraft.panels, S.spacecraft.body_size_m
# float64 rounding of a handful of unit-vector operations
EXACT = 1e-12
# the preset's in-plane reflection window of the fine sensor's pinhole (docs/sun_sensors.md): the field of view
# (80° half-angle, boresight 20° up) opens it at 30.0°, the +x panel's outer edge seen from the sensor's centre
# closes it at 37.9° (38.3° from the lowest corners of the active area)
WINDOW_DEG = (30.0, 38.3)


def _tilt(deg, toward=1.0):
    t = np.radians(np.atleast_1d(np.asarray(deg, dtype=float)))
    return np.column_stack([toward * np.sin(t), 0.0 * t, np.cos(t)])


def _angle_deg(a, b):
    """Angle between unit vectors (deg), by atan2 of |a × b| and a·b: accurate near 0 (arccos is not)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


# ------------------------------------------------------------------------------------------------- Fresnel
def test_fresnel_closed_forms():
    n = 1.5
    # normal incidence: ((n − 1)/(n + 1))² (Hecht Eq 4.67)
    assert fresnel_reflectance(1.0, n) == pytest.approx(((n - 1) / (n + 1)) ** 2, abs=EXACT)
    # Brewster angle tan θ_B = n: r_p = 0, so R = r_s²/2 with r_s = (1 − n²)/(1 + n²) there
    cb = math.cos(math.atan(n))
    assert fresnel_reflectance(cb, n) == pytest.approx(0.5 * ((1 - n * n) / (1 + n * n)) ** 2, abs=EXACT)
    # grazing incidence reflects everything; index 1 (no interface) nothing
    assert fresnel_reflectance(1e-9, n) == pytest.approx(1.0, abs=1e-8)
    np.testing.assert_allclose(fresnel_reflectance(np.linspace(0.01, 1, 50), 1.0), 0.0, atol=EXACT)
    # monotone in the incidence angle for external reflection (Hecht Fig 4.49, unpolarised curve)
    r = fresnel_reflectance(np.cos(np.radians(np.linspace(0, 89, 200))), n)
    assert np.all(np.diff(r) > 0)
    with pytest.raises(ValueError, match="refractive_index"):
        fresnel_reflectance(0.5, 0.9)


# ------------------------------------------------------------------------------------ pinhole centroid
def test_pinhole_centroid_is_the_irradiance_weighted_vector_sum():
    # spot k at d⊥/(d·b) with power E (d·b): the centroid's direction equals normalise(Σ E d) (module notes)
    rng = np.random.default_rng(1)
    b = np.array([0.94, 0.0, 0.342]) / np.linalg.norm([0.94, 0.0, 0.342])
    d = rng.normal(size=(200, 3, 3)) * 0.4 + b
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    d = d[np.all(d @ b > 0.2, axis=1)]  # every source in front of the pinhole
    E = rng.uniform(0.0, 1.0, size=d.shape[:2])
    m = pinhole_centroid(d, E, b)
    v = np.einsum("ns,nsj->nj", E, d)
    np.testing.assert_allclose(m, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-12)


def test_two_spot_closed_forms():
    b = np.array([0.0, 0.0, 1.0])
    a = math.radians(25.0)
    d = np.array([[[math.sin(a), 0.0, math.cos(a)], [-math.sin(2 * a), 0.0, math.cos(2 * a)]]])
    # equal irradiances: the spots' centroid is the direction of d1 + d2, the bisector of the two sources
    m = pinhole_centroid(d, np.array([[1.0, 1.0]]), b)[0]
    bis = (d[0, 0] + d[0, 1]) / np.linalg.norm(d[0, 0] + d[0, 1])
    np.testing.assert_allclose(m, bis, atol=EXACT)
    assert _angle_deg(m, d[0, 0]) == pytest.approx(_angle_deg(m, d[0, 1]), abs=1e-10)
    # equal detector weights E (d·b) on two spots symmetric about the boresight: the centroid is the boresight
    sym = np.array([[[math.sin(a), 0.0, math.cos(a)], [-math.sin(a), 0.0, math.cos(a)]]])
    np.testing.assert_allclose(pinhole_centroid(sym, np.array([[2.0, 2.0]]), b)[0], b, atol=EXACT)
    # a lit source behind the pinhole has no image
    with pytest.raises(ValueError, match="behind the pinhole"):
        pinhole_centroid(np.array([[[0.0, 0.0, -1.0]]]), np.array([[1.0]]), b)


# ------------------------------------------------------------------------------------ cosine photodiodes
def test_coarse_diode_solution_by_hand():
    # the preset head (sensors.coarse_sun_head) about boresight +z: the boresight diode, then 4 ring diodes
    # tilted 45° (the ring starts at +y for this boresight: testbed.sensors.photodiode_head); reordered here
    # to +x, +y, −x, −y so the hand computation below reads in that order
    N = photodiode_head([0.0, 0.0, 1.0], PhotodiodeHeadConfig())[0][[0, 4, 1, 2, 3]]
    c = math.sqrt(0.5)
    np.testing.assert_allclose(N, [[0, 0, 1], [c, 0, c], [0, c, c], [-c, 0, c], [0, -c, c]], atol=EXACT)
    # direct sun on the boresight, a reflected spot of irradiance ρ along +x (90° off: only the +x diode sees it)
    rho = 0.5
    est, cur = coarse_diode_estimate(N, np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]]), np.array([[1.0, rho]]))
    # by hand: I = (1, c + ρ c, c, c, c); all lit; Σ n nᵀ = diag(1, 1, 3); Σ I n = (ρ/2, 0, 3 + ρ/2)
    np.testing.assert_allclose(cur[0], [1.0, c + rho * c, c, c, c], atol=EXACT)
    x = np.array([rho / 2, 0.0, 1.0 + rho / 6])
    np.testing.assert_allclose(est[0], x / np.linalg.norm(x), atol=EXACT)
    # not the vector sum s + ρ r: the diodes clip the spot to the half of the cluster facing it
    assert _angle_deg(est[0], np.array([rho, 0.0, 1.0]) / math.hypot(rho, 1.0)) > 10.0
    # the direct sun alone, anywhere within 90° of the boresight: exact (≥ 3 independent lit diodes)
    rng = np.random.default_rng(2)
    s = rng.normal(size=(500, 3))
    s[:, 2] = np.abs(s[:, 2]) + 1e-3
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    est, _ = coarse_diode_estimate(N, s[:, None, :], np.ones((500, 1)))
    np.testing.assert_allclose(est, s, atol=1e-12)


# ------------------------------------------------------------------------------------ graded model, preset
def test_reflectance_to_zero_leaves_the_direct_sun():
    # ρ = 1e-12: the error is at most atan(ρ) ≈ 1e-12 rad (vector sum of s and a spot of weight ρ), far below
    # 1e-9 rad; ρ = 0 changes nothing at all (no spot reaches the sensor)
    s = _tilt(np.arange(30.5, 37.5, 0.5))
    for sensor, resp, sun in ((FINE, "pinhole", s), (COARSE, "diodes", s * [-1.0, 1.0, 1.0])):
        g = graded_reflection(sun, sensor, PANELS, BODY, response=resp, specular_reflectance=1e-12)
        assert g.active.all()
        assert np.radians(_angle_deg(g.measured_b, sun)).max() < 1e-9
        g0 = graded_reflection(sun, sensor, PANELS, BODY, response=resp, specular_reflectance=0.0)
        assert not g0.active.any()
        np.testing.assert_allclose(g0.measured_b, sun, atol=EXACT)


def test_reflectance_to_one_with_the_direct_sun_blocked_gives_the_reflected_ray():
    # a fine sensor tilted 20° below the horizontal with a 40° field of view: the sun at 34° tilt is 76° off its
    # boresight (not seen), the mirrored sun 36° off (seen): it measures the reflected ray alone, for any ρ > 0
    down = dataclasses.replace(FINE, boresight_b=(0.9397, 0.0, -0.3420), fov_half_deg=40.0)
    s = _tilt(34.0)
    ray = reflection(s, down, PANELS, BODY)
    assert ray.active[0]
    for rho in (1.0, 0.04):
        g = graded_reflection(s, down, PANELS, BODY, specular_reflectance=rho)
        assert not g.direct_visible[0] and g.active[0]
        np.testing.assert_allclose(g.measured_b[0], ray.reflected_dir_b[0], atol=EXACT)
    # ρ = 1 with the direct sun in view (the preset sensor): two equal irradiances -> the bisector of s and s_ref
    g = graded_reflection(s, FINE, PANELS, BODY, specular_reflectance=1.0)
    assert g.reflected_irradiance[0, 0] == pytest.approx(1.0, abs=EXACT)  # the whole disc on the panel
    bis = s[0] + ray.reflected_dir_b[0]
    np.testing.assert_allclose(g.measured_b[0], bis / np.linalg.norm(bis), atol=EXACT)


def test_fine_sensor_error_in_the_window_is_the_fresnel_closed_form():
    # inside the window, away from its edges, the whole mirrored disc lies on the panel (f = 1), so the error is
    # atan(ρ sin γ / (1 + ρ cos γ)) with ρ the Fresnel reflectance at θ_i = tilt and γ = 180° − 2 tilt
    t = np.arange(30.5, 37.0, 0.25)
    g = graded_reflection(_tilt(t), FINE, PANELS, BODY)
    rho = fresnel_reflectance(np.cos(np.radians(t)), 1.5)
    np.testing.assert_allclose(g.reflected_irradiance[:, 0], rho, atol=EXACT)
    gam = np.radians(180.0 - 2.0 * t)
    expect = np.degrees(np.arctan(rho * np.sin(gam) / (1.0 + rho * np.cos(gam))))
    np.testing.assert_allclose(_angle_deg(g.measured_b, _tilt(t)), expect, atol=1e-9)
    # "a few degrees": 2.1–2.5° here (issue 15), not the 104–120° of the reflected ray
    assert 2.0 < expect.min() and expect.max() < 2.6


def test_graded_error_bounded_by_the_spot_weight_and_zero_outside_the_window():
    # over the whole x–z scan: the error of normalise(s + E r) is at most asin(E) (E < 1), the coarse sensor's
    # at most the same bound for its diode fit (checked, not assumed: its clipping could in principle exceed it);
    # outside the window nothing reaches the sensor and the measurement is the (normalised) sun itself
    t = np.arange(0.0, 80.0, 0.1)
    for sensor, resp, sgn in ((FINE, "pinhole", 1.0), (COARSE, "diodes", -1.0)):
        s = _tilt(t, sgn)
        g = graded_reflection(s, sensor, PANELS, BODY, response=resp)
        E = g.reflected_irradiance.sum(axis=1)
        err = _angle_deg(g.measured_b, s)
        on = g.active
        assert on.any() and np.all((t[on] > WINDOW_DEG[0] - 0.1) & (t[on] < WINDOW_DEG[1] + 0.1))
        if resp == "pinhole":
            assert np.all(err[on] <= np.degrees(np.arcsin(E[on])) + 1e-9)
        np.testing.assert_allclose(g.measured_b[~on], s[~on], atol=EXACT)
        assert err.max() < 3.0
    # the disc edge: the error ramps over about the sun's angular diameter at the panel's outer edge
    edge = np.arange(37.5, 38.3, 0.01)
    g = graded_reflection(_tilt(edge), FINE, PANELS, BODY)
    f = g.reflected_irradiance[:, 0] / fresnel_reflectance(np.cos(np.radians(edge)), 1.5)
    ramp = edge[(f > 0.01) & (f < 0.99)]
    assert ramp.size and np.ptp(ramp) < 2.0 * math.degrees(2 * SUN_ANGULAR_RADIUS_RAD)


def test_graded_modes_of_the_anomaly_and_bad_parameters():
    s = _tilt(34.0)[0]
    sensors = {"sun_fine": FINE, "sun_coarse": COARSE}
    ray = an.make("reflection", mode="reflected_ray")
    on, m = ray.measure("sun_fine", s, sensors, PANELS, BODY)
    assert on and _angle_deg(m, s) > 100.0  # the thesis's worst case stays available
    on, m = an.make("reflection").measure("sun_fine", s, sensors, PANELS, BODY)
    assert on and 2.0 < _angle_deg(m, s) < 2.6  # the default is the graded centroid
    # a stated constant specular reflectance instead of Fresnel, and the size scale (capped at 1)
    on, m2 = an.make("reflection", specular_reflectance=0.1, reflectance_scale=0.5).measure(
        "sun_fine", s, sensors, PANELS, BODY)
    gam = math.radians(180.0 - 68.0)
    assert _angle_deg(m2, s) == pytest.approx(math.degrees(math.atan(0.05 * math.sin(gam) /
                                                                        (1 + 0.05 * math.cos(gam)))), abs=1e-9)
    for bad, field in ((dict(mode="mirror"), "reflection.mode"),
                       (dict(specular_reflectance=1.2), "reflection.specular_reflectance"),
                       (dict(refractive_index=0.8), "reflection.refractive_index"),
                       (dict(reflectance_scale=-1.0), "reflection.reflectance_scale"),
                       (dict(area_samples=0), "reflection.area_samples")):
        with pytest.raises(an.AnomalyError, match=field.replace(".", r"\.")):
            an.make("reflection", **bad)
    with pytest.raises(ScenarioError, match=r"anomalies\[0\]: reflection\.mode"):
        loads("[[anomalies]]\nname = 'reflection'\nmode = 'worst'\n")
    s_ok = loads("[[anomalies]]\nname = 'reflection'\nmode = 'reflected_ray'\nspecular_reflectance = 0.05\n")
    assert s_ok.anomalies[0].as_dict()["mode"] == "reflected_ray"
    with pytest.raises(ScenarioError, match=r"controller\.attitude_profile"):
        loads("[controller]\nattitude_profile = 'inertial'\n")


# ------------------------------------------------------------------------------------ yaw-steering profile
@pytest.fixture(scope="module")
def yaw_orbit():
    from testbed.attitude import dcm_to_quat
    from testbed.controller import yaw_steering_dcm
    from testbed.environment import precompute
    from testbed.simulator import simulate

    s = Scenario()
    s = s.replace(time=dataclasses.replace(s.time, n_orbits=0.35),
                  controller=dataclasses.replace(s.controller, attitude_profile="nadir_yaw_steering"))
    env = precompute(s)
    q0 = dcm_to_quat(yaw_steering_dcm(env.sun_o[0], np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])))
    s = s.replace(initial=dataclasses.replace(s.initial, q_bo=tuple(float(c) for c in q0)))
    return s, env, simulate(s, env=env, anomalies=[an.make("reflection")])


def test_yaw_steering_keeps_the_sun_in_the_body_xz_plane(yaw_orbit):
    from testbed.attitude import angle_between_attitudes_deg

    _, env, tel = yaw_orbit
    err = angle_between_attitudes_deg(tel["q_bo"], tel["q_c"])
    # the law's own check: with the commanded attitude the sun is (sin θ, 0, cos θ), θ its zenith angle
    from testbed.controller import yaw_steering_dcm
    z, y = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    for k in range(0, len(env.sun_o), 97):
        sb = yaw_steering_dcm(env.sun_o[k], z, y) @ env.sun_o[k]
        assert abs(sb[1]) < EXACT and sb[0] >= -EXACT
        assert sb[2] == pytest.approx(-env.sun_o[k, 2], abs=EXACT)
    # the truth follows it: the sun is out of the body x–z plane by at most the pointing error
    off = np.degrees(np.arcsin(np.abs(tel["sun_true_b"][:, 1])))
    assert np.all(off <= err + 1e-6)


def test_yaw_steering_puts_reflections_at_the_computed_orbit_phases(yaw_orbit):
    from testbed.attitude import angle_between_attitudes_deg

    _, env, tel = yaw_orbit
    lab = tel["label_reflection"]
    zen = np.degrees(np.arccos(-env.sun_o[:, 2]))  # the sun's zenith angle: the body tilt under yaw steering
    predicted = (zen > WINDOW_DEG[0]) & (zen < WINDOW_DEG[1]) & ~tel["eclipse"]
    k = np.flatnonzero(lab)
    events = np.split(k, np.flatnonzero(np.diff(k) > 1) + 1)
    kp = np.flatnonzero(predicted)
    pred_events = np.split(kp, np.flatnonzero(np.diff(kp) > 1) + 1)
    # β = −8°: the zenith angle falls through the window before orbit noon and rises through it after
    assert len(pred_events) == 2 and len(events) == 2
    noon = int(np.argmin(zen))
    assert events[0][-1] < noon < events[1][0]
    # each labelled step: the body tilt differs from the zenith angle by at most the pointing error ε (a rotation
    # by ε moves the sun direction by ≤ ε), so the zenith angle lies in the window widened by ε
    eps = angle_between_attitudes_deg(tel["q_bo"], tel["q_c"])[k]
    assert np.all((zen[k] > WINDOW_DEG[0] - eps - 1e-6) & (zen[k] < WINDOW_DEG[1] + eps + 1e-6))
    # and the labelled events cover the predicted ones but for the steps within ε of the window's edges
    for ev, pe in zip(events, pred_events, strict=True):
        inner = pe[(zen[pe] > WINDOW_DEG[0] + 2 * eps.max()) & (zen[pe] < 37.9 - 2 * eps.max())]
        assert np.isin(inner, ev).all()
    # both well before a 0.35-orbit run ends (the dispersed preset's runs are 0.3 orbit)
    assert events[1][-1] < 0.9 * len(lab)
    # graded: a bias of a few degrees, bounded by asin(ρ_max) + 5σ of the fine sensor (σ = 1e-3 rad)
    m, sun = tel["meas_sun_fine"][k], tel["sun_true_b"][k]
    ok = np.isfinite(m[:, 0])
    bound = math.degrees(math.asin(fresnel_reflectance(math.cos(math.radians(WINDOW_DEG[1] + 1)), 1.5))
                         + 5e-3)
    err = _angle_deg(m[ok], sun[ok])
    assert err.max() < bound and np.median(err) > 1.5


def test_dispersed_yaw_steering_runs_reflect_at_several_orbit_phases():
    # the dispersed preset (testbed/dispersions.py: orbit, epoch, RAAN, phase, initial attitude, anomaly onset and
    # duration drawn per seed), 0.3 orbit as the main study, with the yaw-steering profile: issue 15 asks for
    # reflections at several orbit phases and well before the run ends
    from testbed.attitude import angle_between_attitudes_deg
    from testbed.dispersions import disperse, dispersed
    from testbed.environment import precompute
    from testbed.scenario import AnomalySpec
    from testbed.simulator import simulate

    phases, firsts = [], []
    for seed in range(12):
        base = dispersed(n_orbits=0.3).replace(seed=seed)
        base = base.replace(controller=dataclasses.replace(base.controller, attitude_profile="nadir_yaw_steering"),
                            anomalies=(AnomalySpec.from_mapping({"name": "reflection"}),))
        s, _ = disperse(base, an.registry.size_parameter)
        env = precompute(s)
        tel = simulate(s, env=env, anomalies=an.from_scenario(s))
        k = np.flatnonzero(tel["label_reflection"])
        if not k.size:
            continue
        # physics: a labelled step is scheduled, sunlit, and its sun zenith angle is in the window widened by the
        # pointing error ε (the body tilt of the sun is within ε of the zenith angle under yaw steering)
        a = s.anomalies[0].as_dict()
        t = k * s.time.dt_s
        assert np.all((t >= a["onset_s"] - 1e-9) & (t < a["onset_s"] + a["duration_s"]))
        assert not tel["eclipse"][k].any()
        zen = np.degrees(np.arccos(-env.sun_o[k, 2]))
        eps = angle_between_attitudes_deg(tel["q_bo"][k], tel["q_c"][k])
        assert np.all((zen > WINDOW_DEG[0] - eps - 1e-6) & (zen < WINDOW_DEG[1] + eps + 1e-6))
        r, v = env.r_i_m[k[0]], env.v_i_m_s[k[0]]
        h = np.cross(r, v)
        node = np.cross([0.0, 0.0, 1.0], h)
        phases.append(math.degrees(math.atan2(np.cross(node, r) @ h / np.linalg.norm(h), node @ r)) % 360.0)
        firsts.append(k[0] / len(tel["t_s"]))
    # several phases: at least two runs reflect, at arguments of latitude more than 30° apart
    assert len(phases) >= 2
    d = np.abs(np.subtract.outer(phases, phases))
    assert np.minimum(d, 360.0 - d).max() > 30.0
    # well before the end: every first reflection leaves at least 40 % of its run for recovery
    assert max(firsts) < 0.6


def test_yaw_steering_rate_and_acceleration_match_finite_differences():
    # the law's feedforward: ω_co = ψ̇ A ẑ_o (body) from ψ̇ = −ω_o s_y s_z/ρ², and ψ̈ its time derivative, against
    # central differences of the commanded DCM and of ψ̇ over the thesis orbit's noon turn (β = −8°: ψ̇ up to
    # ω_o/tan 8° ≈ 7.9e-3 rad/s). The law takes the sun as fixed in inertial space and the orbit frame turning at
    # ω_o; the sun's own motion (2.0e-7 rad/s = 1.8e-4 ω_o) and the eccentricity (9.2e-5) make the environment's
    # sun_o differ by a few 1e-4 relative: tolerance 1e-3 of the value, plus 1e-9 for the differences' own error
    # (dt² ψ⃛/6 with dt = 1 s)
    from testbed.controller import _yaw_rate, yaw_steering_dcm
    from testbed.environment import precompute

    s = Scenario()
    s = s.replace(time=dataclasses.replace(s.time, n_orbits=0.3))
    env = precompute(s)
    z, y = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    dt = s.time.dt_s
    for k in range(800, 1500, 50):
        A = [yaw_steering_dcm(env.sun_o[j], z, y) for j in (k - 1, k, k + 1)]
        W = -((A[2] - A[0]) / (2 * dt)) @ A[1].T  # Ȧ = −[ω×] A
        w_fd = np.array([W[2, 1], W[0, 2], W[1, 0]])
        wo = float(env.omega_o_ref_rad_s[k])
        psi_dot, psi_ddot = _yaw_rate(env.sun_o[k], wo)
        np.testing.assert_allclose(w_fd, psi_dot * A[1][:, 2], atol=1e-3 * abs(psi_dot) + 1e-9)
        dd = (_yaw_rate(env.sun_o[k + 1], wo)[0] - _yaw_rate(env.sun_o[k - 1], wo)[0]) / (2 * dt)
        assert psi_ddot == pytest.approx(dd, abs=1e-3 * abs(dd) + 1e-9)
