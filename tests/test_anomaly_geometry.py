"""Geometry and physics of the thesis's physical anomalies (Ch. 5): shadow, reflection, moon, dipole.

Oracles: closed-form shadows and fields, an independent ray-sampling estimate of the lit fraction, a convex-hull
+ clipping reference, the mirror law, and the symmetry of the preset (the coarse sensor mirrors the fine one).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from anomalies.dipole import (
    MU0_T_M_A,
    dipole_field_T,
    dipole_torque_Nm,
    magnetometer_disturbance_T,
    panel_current_A,
    panel_dipole_Am2,
    panel_dipoles_Am2,
    total_dipole_Am2,
)
from anomalies.moon_horizon import earth_sensor_measurement, fit_circle, moon_near_limb
from anomalies.reflection import (
    _reflection_kernel,
    _sensor_geometry,
    active_area_corners,
    reflected_direction,
    reflection,
    sun_visible,
)
from anomalies.shadow import _lit_kernel, body_blocks_ray, panel_arrays, panel_frame, panel_lit_fraction
from testbed.scenario import DirectionSensorConfig, PanelConfig, Scenario

SC = Scenario()
BODY = SC.spacecraft.body_size_m
PANELS = SC.spacecraft.panels
P_PX, P_MX = PANELS
FINE = SC.sensors.fine_sun
COARSE = SC.sensors.coarse_sun
MAG_POS = SC.sensors.magnetometer.position_m

# Closed-form geometry is computed to rounding: 1e-12 leaves room for ~1e4 ulps of accumulated error.
EXACT = 1e-12
# Ray sampling on an M × M grid of cell centres: the lit-fraction error is bounded by the shadow boundary's
# length times half a cell over the panel area, ≤ ~4 · (1/M) / 2 for M = 200 → 1e-2; observed ≤ 2e-4.
SAMPLING_TOL = 2e-3
RHO = math.asin(6378.137 / 6875.0)  # earth angular radius at the preset's mean radius, ≈ 68.08°
ALPHA = math.radians(0.26)  # moon angular radius


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _tilt(t_deg, az_deg=0.0):
    """Unit directions (N, 3) tilted t from +z toward azimuth az (from +x toward +y), degrees."""
    t, a = np.radians(np.atleast_1d(t_deg)), np.radians(np.atleast_1d(az_deg))
    return np.stack(np.broadcast_arrays(np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)), axis=-1)


unit_vectors = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: 0.2 < math.hypot(*v) <= 1.0).map(_unit)


# ============================================================================================ shadow
def test_sun_along_normal_fully_lights_panels_outside_the_footprint():
    lit = [panel_lit_fraction([0.0, 0.0, 1.0], p, BODY)[0] for p in PANELS]
    assert lit == [1.0, 1.0]


def test_panel_under_the_body_is_shadowed_where_it_is_under_it():
    # half of this panel (x in [0, 0.3]) lies under the body's bottom face, facing into the body
    half = PanelConfig("half", (0.15, 0.0, -0.2), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.3, 0.3))
    assert panel_lit_fraction([0.0, 0.0, 1.0], half, BODY)[0] == pytest.approx(0.5, abs=EXACT)


def test_sun_behind_or_edge_on_gives_zero():
    s = np.array([[0.0, 0.0, -1.0], [0.3, 0.2, -0.5], [1.0, 0.0, 0.0]])
    assert np.all(panel_lit_fraction(s, P_PX, BODY) == 0.0)


@pytest.mark.parametrize("t_deg", [0.0, 5.0, 20.0, 30.0, 36.0, 36.87, 45.0, 80.0])
def test_in_plane_oblique_shadow_matches_closed_form(t_deg):
    # sun tilted toward -x: the body's top edge (0.4 m above the panel plane) casts 0.4 tan t over the +x panel
    s = _tilt(-t_deg)
    shadow = min(0.4 * math.tan(math.radians(t_deg)), 0.3) * 0.3
    assert panel_lit_fraction(s, P_PX, BODY)[0] == pytest.approx(1.0 - shadow / 0.09, abs=EXACT)
    assert panel_lit_fraction(s, P_MX, BODY)[0] == pytest.approx(1.0, abs=EXACT)  # on the sun's side


@pytest.mark.parametrize(("dx", "dy"), [(0.2, 0.1), (0.05, 0.3), (0.3, 0.0), (0.12, -0.07)])
def test_skewed_shadow_matches_closed_form(dx, dy):
    # the shadow is the base square swept by d = (dx, dy): over the +x panel (same width as the body) its area
    # is dx (0.3 − |dy|/2) for 0 ≤ dx, |dy| ≤ 0.3 (integral of the strip widths)
    s = _unit([-dx, -dy, 0.4])
    expected = 1.0 - dx * (0.3 - abs(dy) / 2.0) / 0.09
    assert panel_lit_fraction(s, P_PX, BODY)[0] == pytest.approx(expected, abs=EXACT)


def _sampled_lit_fraction(s, panel, body, M=200):
    c, _, u, w, a, b = panel_frame(panel)
    g = (np.arange(M) + 0.5) / M - 0.5
    U, W = np.meshgrid(g * a, g * b)
    pts = c + U.reshape(-1, 1) * u + W.reshape(-1, 1) * w
    inside = np.all(np.abs(pts) < np.asarray(body) / 2.0, axis=1)
    blocked = body_blocks_ray(pts, np.broadcast_to(s, pts.shape), body)
    return 1.0 - np.mean(blocked | inside)


def test_lit_fraction_agrees_with_ray_sampling_for_arbitrary_panels():
    # independent oracle: shoot a ray toward the sun from every cell of the panel (any orientation, panels
    # crossing the body or its planes included)
    rng = np.random.default_rng(7)
    for _ in range(25):
        n = _unit(rng.normal(size=3))
        u = _unit(np.cross(n, rng.normal(size=3)))
        panel = PanelConfig("p", tuple(rng.uniform(-0.4, 0.4, 3)), tuple(n), tuple(u),
                            (rng.uniform(0.1, 0.5), rng.uniform(0.1, 0.5)))
        s = _unit(rng.normal(size=3))
        s = s if s @ n > 0 else -s
        f = panel_lit_fraction(s, panel, BODY)[0]
        assert f == pytest.approx(_sampled_lit_fraction(s, panel, BODY), abs=SAMPLING_TOL)


def _hull_clip_shadow_area(s, panel, body):
    """Reference: project the 8 corners along s, convex hull, clip the panel rectangle by it (box above)."""
    c, n, u, w, a, b = panel_frame(panel)
    h = np.asarray(body) / 2.0
    corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * h
    hgt = (corners - c) @ n
    proj = corners - (hgt / (s @ n))[:, None] * s - c
    pts2 = np.stack([proj @ u, proj @ w], axis=1)
    hull = pts2[ConvexHull(pts2).vertices]  # counter-clockwise
    poly = [(-a / 2, -b / 2), (a / 2, -b / 2), (a / 2, b / 2), (-a / 2, b / 2)]
    for i in range(len(hull)):  # Sutherland–Hodgman: clip the rectangle by each hull edge's half-plane
        p0, p1 = hull[i], hull[(i + 1) % len(hull)]
        e = p1 - p0

        def side(q, p0=p0, e=e):
            return e[0] * (q[1] - p0[1]) - e[1] * (q[0] - p0[0])

        out = []
        for j in range(len(poly)):
            A, B = np.array(poly[j - 1]), np.array(poly[j])
            fa, fb = side(A), side(B)
            if fb >= 0:
                if fa < 0:
                    out.append(A + fa / (fa - fb) * (B - A))
                out.append(B)
            elif fa >= 0:
                out.append(A + fa / (fa - fb) * (B - A))
        poly = out
        if not poly:
            return 0.0
    P = np.array(poly)
    return 0.5 * abs(np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1]))


@settings(max_examples=60, deadline=None)
@given(s=unit_vectors, cx=st.floats(-0.5, 0.5), cy=st.floats(-0.5, 0.5),
       a=st.floats(0.05, 0.6), b=st.floats(0.05, 0.6))
def test_lit_fraction_equals_convex_hull_reference(s, cx, cy, a, b):
    # panels in the body's bottom plane, active face +z (the whole box above): the projection of the 8 corners
    s = s if s[2] > 0 else s * np.array([1.0, 1.0, -1.0])
    if s[2] < 0.05:
        return  # grazing suns project the box to infinity; the hull reference loses precision there
    panel = PanelConfig("p", (cx, cy, -0.2), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (a, b))
    expected = 1.0 - _hull_clip_shadow_area(s, panel, BODY) / (a * b)
    assert panel_lit_fraction(s, panel, BODY)[0] == pytest.approx(max(expected, 0.0), abs=1e-9)


def test_numba_kernel_equals_its_pure_python_form():
    rng = np.random.default_rng(3)
    s = _unit(rng.normal(size=(20, 3)))
    c, n, u, w, a, b = panel_frame(P_PX)
    h = np.asarray(BODY) / 2.0
    fast, slow = np.empty(20), np.empty(20)
    _lit_kernel(s, c, n, u, w, a, b, h, fast)
    _lit_kernel.py_func(s, c, n, u, w, a, b, h, slow)
    np.testing.assert_allclose(fast, slow, rtol=0.0, atol=EXACT)


# ============================================================================================ body_blocks_ray
@settings(max_examples=50, deadline=None)
@given(d=unit_vectors, y=st.floats(-0.15, 0.15), z=st.floats(-0.2, 0.2))
def test_points_on_a_face_do_not_self_block_outward_rays(d, y, z):
    p = (0.15, y, z)  # on the +x face
    if d[0] > 1e-9:
        assert not body_blocks_ray(p, d, BODY)[0]
    elif d[0] < -1e-6 and abs(y) < 0.149 and abs(z) < 0.199:
        assert body_blocks_ray(p, d, BODY)[0]  # inward rays pass through the body


def test_ray_cases():
    pts = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.15, 0.0, 0.0], [0.0, 0.0, 0.0]])
    dirs = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    # through the body, away from it, passing beside it, grazing along a face, starting inside
    assert body_blocks_ray(pts, dirs, BODY).tolist() == [True, False, False, False, True]
    # a segment that stops before the body is not blocked
    assert not body_blocks_ray([1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], BODY, max_distance_m=0.5)[0]
    assert body_blocks_ray([1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], BODY, max_distance_m=0.9)[0]


@pytest.mark.parametrize(
    ("args", "name"),
    [(((0, 0, 0), (0, 0, 0), BODY), "dir_b"), (((0, np.nan, 0), (1, 0, 0), BODY), "point_m"),
     (((0, 0, 0), (1, 0, 0), (0.3, 0.0, 0.4)), "body_size_m"), (((0, 0, 0), (np.inf, 0, 0), BODY), "dir_b")],
)
def test_bad_input_names_the_argument(args, name):
    with pytest.raises(ValueError, match=name):
        body_blocks_ray(*args)


def test_shadow_bad_input():
    with pytest.raises(ValueError, match="sun_b"):
        panel_lit_fraction([0.0, 0.0, 0.0], P_PX, BODY)
    with pytest.raises(ValueError, match="sun_b"):
        panel_lit_fraction([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]], P_PX, BODY)


# ============================================================================================ reflection
@settings(max_examples=100, deadline=None)
@given(s=unit_vectors, n=unit_vectors)
def test_reflected_direction_obeys_the_mirror_law(s, n):
    r = reflected_direction(s, n)[0]
    assert np.linalg.norm(r) == pytest.approx(1.0, abs=EXACT)
    assert r @ n == pytest.approx(-(s @ n), abs=EXACT)  # angle in = angle out, on the other side
    assert np.linalg.norm(np.cross(r - s, n)) < 1e-12  # the change is along n: s, r and n are coplanar
    assert np.cross(s, r) @ n == pytest.approx(0.0, abs=1e-12)
    assert np.linalg.norm(r - (s - 2 * (s @ n) * n)) < EXACT  # Eq 5.2


def _fov_ok(sensor, d):
    return _unit(sensor.boresight_b) @ d > math.cos(math.radians(sensor.fov_half_deg))


def _corner_hits_panel(sensor, s, panel):
    """Independent check of condition 4 without shadowing: some corner's ray along s_ref meets the panel."""
    c, n, u, w, a, b = panel_frame(panel)
    r = s - 2 * (s @ n) * n
    for X in active_area_corners(sensor):
        t = ((X - c) @ n) / (s @ n)
        P = X + t * r - c
        if t > 0 and abs(P @ u) <= a / 2 and abs(P @ w) <= b / 2:
            return True
    return False


def test_preset_fine_sensor_sees_the_px_panel_in_its_tilt_window():
    s = _tilt(34.0)
    res = reflection(s, FINE, PANELS, BODY)
    assert res.active[0] and res.panel_index[0] == 0
    np.testing.assert_allclose(res.reflected_dir_b[0], _tilt(34.0)[0] * [1.0, 1.0, -1.0], atol=EXACT)


def test_preset_tilt_window_matches_its_analytic_bounds():
    # lower bound: the field of view (80° from a boresight 20° above +x): 10° + the boresight's elevation;
    # upper bound: the last corner whose ray along s_ref still lands on the panel's outer edge (x = 0.45)
    step = 0.01
    t = np.arange(0.0, 60.0, step)
    act = reflection(_tilt(t), FINE, PANELS, BODY).active
    b = np.asarray(FINE.boresight_b)
    lower = 10.0 + math.degrees(math.atan2(b[2], b[0]))
    X = active_area_corners(FINE)
    upper = max(math.degrees(math.atan((0.45 - x[0]) / (x[2] + 0.2))) for x in X)
    assert t[act].min() == pytest.approx(lower, abs=step)
    assert t[act].max() == pytest.approx(upper, abs=step)
    assert np.all(act[(t > lower + step) & (t < upper - step)])  # one contiguous window, ≈ 30.0°–38.3°
    assert 29.5 < lower < 30.5 and 37.5 < upper < 39.0  # SCENARIO.md: "roughly 30–38°"


def test_coarse_sensor_is_the_mirror_image_of_the_fine_one():
    rng = np.random.default_rng(11)
    s = _unit(rng.normal(size=(20000, 3)))
    mirror = np.array([-1.0, 1.0, 1.0])
    fine = reflection(s, FINE, PANELS, BODY)
    coarse = reflection(s * mirror, COARSE, PANELS, BODY)
    np.testing.assert_array_equal(fine.active, coarse.active)
    assert set(fine.panel_index[fine.active]) <= {0} and set(coarse.panel_index[coarse.active]) <= {1}
    np.testing.assert_allclose(coarse.reflected_dir_b, fine.reflected_dir_b * mirror, atol=EXACT)


def test_sun_behind_the_panels_never_reflects():
    rng = np.random.default_rng(5)
    s = _unit(rng.normal(size=(20000, 3)))
    s[:, 2] = -np.abs(s[:, 2])  # behind the active (+z) faces: the back side is not a mirror
    for sensor in (FINE, COARSE):
        res = reflection(s, sensor, PANELS, BODY)
        assert not res.active.any()
        assert np.all(res.panel_index == -1)
        np.testing.assert_allclose(res.reflected_dir_b, s, atol=EXACT)  # inactive: reports the sun itself


def test_rejected_only_by_the_field_of_view():
    s = _tilt(29.0)[0]  # the mirrored sun is 81° from the boresight
    r = s * np.array([1.0, 1.0, -1.0])
    assert _corner_hits_panel(FINE, s, P_PX)
    assert not body_blocks_ray(FINE.position_m, r, BODY)[0]
    assert panel_lit_fraction(s, P_PX, BODY)[0] == 1.0
    assert not _fov_ok(FINE, r)
    assert not reflection(s, FINE, PANELS, BODY).active[0]
    wide = dataclasses.replace(FINE, fov_half_deg=85.0)
    assert reflection(s, wide, PANELS, BODY).active[0]


def test_rejected_only_by_the_body_blocking_the_path():
    # a sensor on the top face looking sideways: the mirrored ray toward the +x panel runs through the body
    top = DirectionSensorConfig(True, 1e-3, (0.0, 0.0, 0.2), (1.0, 0.0, 0.0), 80.0, (0.01, 0.01))
    s = _tilt(45.0)[0]
    r = s * np.array([1.0, 1.0, -1.0])
    assert _fov_ok(top, r)
    assert _corner_hits_panel(top, s, P_PX)
    assert panel_lit_fraction(s, P_PX, BODY)[0] == 1.0
    assert body_blocks_ray(top.position_m, r, BODY)[0]
    assert not reflection(s, top, PANELS, BODY).active[0]
    tiny_body = (0.01, 0.01, 0.01)  # the same geometry without the body in the way
    assert reflection(s, top, PANELS, tiny_body).active[0]


def test_rejected_only_because_the_reflecting_spot_is_in_the_body_shadow():
    # a boom-mounted sensor above the +x panel; the sun low over -x shadows the whole +x panel
    boom = DirectionSensorConfig(True, 1e-3, (0.6, 0.0, 0.0), tuple(_unit([-0.5, 0.0, -0.8])), 80.0, (0.01, 0.01))
    s = _tilt(-50.0)[0]
    r = s * np.array([1.0, 1.0, -1.0])
    assert _fov_ok(boom, r) and _corner_hits_panel(boom, s, P_PX)
    assert not body_blocks_ray(boom.position_m, r, BODY)[0]
    assert panel_lit_fraction(s, P_PX, BODY)[0] == 0.0
    assert not reflection(s, boom, PANELS, BODY).active[0]
    assert reflection(s, boom, PANELS, (0.01, 0.01, 0.01)).active[0]


def test_sensor_behind_the_mirror_plane_gets_nothing():
    below = DirectionSensorConfig(True, 1e-3, (0.3, 0.0, -0.5), (0.0, 0.0, 1.0), 89.0, (0.01, 0.01))
    s = _unit(np.random.default_rng(2).normal(size=(2000, 3)))
    assert not reflection(s, below, PANELS, BODY).active.any()


def test_sun_visible():
    assert sun_visible([0.0, 0.0, 1.0], FINE, BODY)[0]  # sun-following: the sun 70° off the boresight
    assert not sun_visible([0.0, 0.0, 1.0], FINE, BODY, eclipse=True)[0]
    assert not sun_visible([0.0, 0.0, -1.0], FINE, BODY)[0]  # outside the field of view
    flat = dataclasses.replace(FINE, fov_half_deg=180.0)
    assert not sun_visible(_unit([-0.1, 0.0, 1.0]), flat, BODY)[0]  # behind the face plane: the body blocks it
    assert sun_visible(_unit([0.1, 0.0, 1.0]), flat, BODY)[0]
    # a panel can also occlude the sun when asked to: from below the +x panel
    s = _unit([0.3, 0.0, -1.0])
    assert sun_visible(s, flat, BODY)[0] != sun_visible(s, flat, BODY, panels=PANELS)[0]


def test_reflection_kernel_equals_its_pure_python_form():
    s = np.ascontiguousarray(_tilt(np.arange(25.0, 45.0, 0.5), np.arange(25.0, 45.0, 0.5) - 35.0))
    fast = reflection(s, FINE, PANELS, BODY)
    pos, bore, corners, cos_fov = _sensor_geometry(FINE)
    C, Nn, U, W, half = panel_arrays(PANELS)
    h = np.asarray(BODY) / 2.0
    act, ref, idx = np.empty(len(s), bool), np.empty((len(s), 3)), np.empty(len(s), np.int64)
    _reflection_kernel.py_func(s, pos, bore, cos_fov, corners, C, Nn, U, W, half, h, 1e-12, act, ref, idx)
    assert fast.active.any() and not fast.active.all()
    np.testing.assert_array_equal(act, fast.active)
    np.testing.assert_array_equal(idx, fast.panel_index)
    np.testing.assert_allclose(ref, fast.reflected_dir_b, atol=EXACT)


def test_reflection_bad_input():
    with pytest.raises(ValueError, match="sun_b"):
        reflection([0.0, 0.0, 0.0], FINE, PANELS, BODY)
    with pytest.raises(ValueError, match="panels"):
        reflection([0.0, 0.0, 1.0], FINE, [object()], BODY)
    with pytest.raises(ValueError, match="eclipse"):
        sun_visible([0.0, 0.0, 1.0], FINE, BODY, eclipse=np.array([0.5]))


# ============================================================================================ moon on the horizon
@settings(max_examples=100, deadline=None)
@given(xc=st.floats(-1e3, 1e3), yc=st.floats(-1e3, 1e3), r=st.floats(1e-3, 1e3),
       start=st.floats(0.0, 2 * math.pi), span=st.floats(math.radians(60), 2 * math.pi), k=st.integers(5, 400))
def test_circle_fit_is_exact_on_noise_free_points(xc, yc, r, start, span, k):
    phi = start + span * np.arange(k) / k
    got = fit_circle(xc + r * np.cos(phi), yc + r * np.sin(phi))
    # exact up to the rounding of the input coordinates (~1e-16 × their size)
    tol = EXACT * (abs(xc) + abs(yc) + r)
    assert got == pytest.approx((xc, yc, r), abs=tol)


def test_circle_fit_degenerate_input():
    with pytest.raises(ValueError, match="at least 3"):
        fit_circle([0.0, 1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="collinear"):
        fit_circle([0.0, 1.0, 2.0, 3.0], [0.0, 1.0, 2.0, 3.0])


def _moon_at(delta_rad, az_rad=0.0):
    return _tilt(math.degrees(delta_rad), math.degrees(az_rad))


def test_no_moon_gives_the_true_nadir():
    # nadir up to 25° off the boresight: the field of view then cuts the limb (an arc is fitted), still exact
    rng = np.random.default_rng(1)
    nadir = _tilt(rng.uniform(0.0, 25.0, 200), rng.uniform(-180.0, 180.0, 200))
    moon = -nadir  # far from the limb
    res = earth_sensor_measurement(nadir, moon, ALPHA, RHO)
    assert res.valid.all() and not res.active.any()
    np.testing.assert_allclose(res.nadir_b, nadir, atol=1e-9)
    assert res.n_points.min() < 360  # some of these steps fit an arc, not the whole limb


@pytest.mark.parametrize("arc_weighted", [True, False])
@pytest.mark.parametrize("az_deg", [0.0, -90.0, 137.0])
def test_moon_on_the_limb_pulls_the_centre_toward_it(arc_weighted, az_deg):
    az = math.radians(az_deg)
    toward = np.array([math.cos(az), math.sin(az), 0.0])
    nadir = np.array([0.0, 0.0, 1.0])
    for delta in (RHO - 0.5 * ALPHA, RHO, RHO + 0.8 * ALPHA):
        res = earth_sensor_measurement(nadir, _moon_at(delta, az)[0], ALPHA, RHO, arc_weighted=arc_weighted)
        assert res.active and res.valid
        shift = res.nadir_b - nadir
        shift = shift - (shift @ nadir) * nadir  # tangential part (the normalisation changes z to 2nd order)
        along = shift @ toward
        assert along > 0.0  # toward the moon
        assert np.linalg.norm(shift - along * toward) < 1e-3 * along  # and only toward it (symmetry)
        assert math.degrees(along) < 0.5  # a small bias: the thesis saw no visible effect
    for delta in (RHO + ALPHA + 1e-4, RHO - ALPHA - 1e-4, RHO + 0.2):  # clear of the limb, or hidden behind
        res = earth_sensor_measurement(nadir, _moon_at(delta, az)[0], ALPHA, RHO, arc_weighted=arc_weighted)
        assert not res.active
        np.testing.assert_allclose(res.nadir_b, nadir, atol=1e-12)


def test_arc_weighting_makes_the_bias_independent_of_the_moon_sampling():
    nadir, moon = np.array([0.0, 0.0, 1.0]), _moon_at(RHO + 0.3 * ALPHA)[0]
    biases = [earth_sensor_measurement(nadir, moon, ALPHA, RHO, n_moon_min=k).nadir_b[0] for k in (32, 128, 512)]
    assert biases[0] == pytest.approx(biases[2], rel=0.05)  # converged: a line integral over the edge
    plain = [earth_sensor_measurement(nadir, moon, ALPHA, RHO, n_moon_min=k, arc_weighted=False).nadir_b[0]
             for k in (32, 128)]
    assert plain[1] > 2.0 * plain[0]  # the thesis's equal weights: the bias grows with the moon's point count


def test_too_few_points_returns_the_truth_flagged_invalid():
    nadir = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    res = earth_sensor_measurement(nadir, _moon_at(RHO), ALPHA, RHO, fov_half_deg=30.0)  # the limb is at 68°
    assert not res.valid.any() and np.all(res.n_points == 0)
    np.testing.assert_array_equal(res.nadir_b, nadir)
    assert np.all(np.isfinite(res.nadir_b))


def test_prefilter_never_misses_an_active_step():
    rng = np.random.default_rng(4)
    N = 4000
    nadir = _tilt(rng.uniform(0.0, 10.0, N), rng.uniform(-180, 180, N))
    moon = _tilt(rng.uniform(RHO - 0.02, RHO + 0.02, N) * 180 / math.pi, rng.uniform(-180, 180, N))
    near = moon_near_limb(nadir, moon, RHO, ALPHA, margin=0.0)
    res = earth_sensor_measurement(nadir, moon, ALPHA, RHO)
    assert res.active.any()
    assert not np.any(res.active & ~near)
    assert moon_near_limb(nadir[0], moon[0], RHO, ALPHA) in (True, False)  # scalar fast path


def test_moon_bad_input():
    with pytest.raises(ValueError, match="nadir_b"):
        earth_sensor_measurement([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], ALPHA, RHO)
    with pytest.raises(ValueError, match="earth_angular_radius_rad"):
        earth_sensor_measurement([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], ALPHA, np.nan)
    with pytest.raises(ValueError, match="moon_b"):
        moon_near_limb([0.0, 0.0, 1.0], [np.inf, 0.0, 0.0], RHO, ALPHA)


# ============================================================================================ dipole
@settings(max_examples=50, deadline=None)
@given(r=unit_vectors, m=unit_vectors, d=st.floats(0.05, 10.0))
def test_dipole_field_falls_off_as_inverse_cube(r, m, d):
    B1 = dipole_field_T(d * r, m)
    B2 = dipole_field_T(2 * d * r, m)
    # relative to the field's magnitude: a component that is zero up to rounding (even a subnormal) has no rtol
    np.testing.assert_allclose(B2, B1 / 8.0, rtol=1e-12, atol=1e-12 * np.abs(B1).max() / 8.0)


def test_dipole_on_axis_and_equatorial_fields():
    m, r = 0.0405, 0.4
    on_axis = dipole_field_T([0.0, 0.0, r], [0.0, 0.0, m])
    np.testing.assert_allclose(on_axis, [0.0, 0.0, MU0_T_M_A * m / (2 * math.pi * r**3)], rtol=1e-14)
    equator = dipole_field_T([r, 0.0, 0.0], [0.0, 0.0, m])
    np.testing.assert_allclose(equator, [0.0, 0.0, -MU0_T_M_A * m / (4 * math.pi * r**3)], rtol=1e-14)
    assert MU0_T_M_A == pytest.approx(4 * math.pi * 1e-7, rel=1e-15)


def test_preset_dipole_current_field_and_torque():
    s = np.array([0.0, 0.0, 1.0])  # sun-following: both panels fully lit, normal incidence
    m = total_dipole_Am2(s, PANELS, BODY)[0]
    np.testing.assert_allclose(m, [0.0, 0.0, 2 * 0.09 * 0.45], rtol=1e-14)  # 0.081 A·m² along +z
    B = magnetometer_disturbance_T(s, PANELS, MAG_POS, BODY)[0]
    assert 90e-9 < np.linalg.norm(B) < 100e-9  # tesla: ≈ 95 nT (SCENARIO.md), not 95 T or 95 µT
    tau = dipole_torque_Nm(m, [30e-6, 0.0, 0.0])
    assert np.linalg.norm(tau) == pytest.approx(0.081 * 30e-6, rel=1e-12)  # ≈ 2.4e-6 N·m


def test_panel_current_follows_eq_5_14():
    t = np.array([0.0, 10.0, 25.0, 36.0, 60.0])
    s = _tilt(t)  # toward +x: the +x panel is unshadowed, the -x panel is shadowed by 0.4 tan t
    np.testing.assert_allclose(panel_current_A(s, P_PX, BODY), 0.45 * np.cos(np.radians(t)), atol=EXACT)
    lit = 1.0 - np.minimum(0.4 * np.tan(np.radians(t)), 0.3) / 0.3
    np.testing.assert_allclose(panel_current_A(s, P_MX, BODY), 0.45 * lit * np.cos(np.radians(t)), atol=EXACT)
    assert panel_current_A([0.0, 0.0, -1.0], P_PX, BODY)[0] == 0.0  # sun behind the cells
    assert panel_current_A([0.0, 0.0, 1.0], P_PX, BODY, eclipse=True)[0] == 0.0
    assert panel_current_A([0.0, 0.0, 1.0], P_PX, BODY, sun_fraction=0.5)[0] == pytest.approx(0.225)
    np.testing.assert_allclose(panel_dipole_Am2(s, P_PX, BODY), 0.09 * panel_current_A(s, P_PX, BODY)[:, None]
                               * np.array([0.0, 0.0, 1.0]), atol=EXACT)


def test_precomputed_dipoles_give_the_same_field():
    s = _tilt([0.0, 20.0, -35.0])
    md = panel_dipoles_Am2(s, PANELS, BODY, eclipse=np.array([False, False, True]))
    direct = magnetometer_disturbance_T(s, PANELS, MAG_POS, BODY, eclipse=np.array([False, False, True]))
    np.testing.assert_allclose(magnetometer_disturbance_T(s, PANELS, MAG_POS, BODY, panel_dipoles_Am2=md),
                               direct, rtol=0.0, atol=1e-20)
    assert np.all(direct[2] == 0.0)  # eclipse: no current, no field


@settings(max_examples=50, deadline=None)
@given(m=unit_vectors, B=unit_vectors)
def test_torque_is_perpendicular_to_field_and_dipole(m, B):
    tau = dipole_torque_Nm(0.08 * m, 3e-5 * B)
    assert abs(tau @ m) < 1e-18 and abs(tau @ B) < 1e-18
    np.testing.assert_allclose(tau, np.cross(0.08 * m, 3e-5 * B), atol=1e-20)


def test_dipole_bad_input():
    with pytest.raises(ValueError, match="r_m"):
        dipole_field_T([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="m_Am2"):
        dipole_field_T([0.0, 0.0, 1.0], [0.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="sun_fraction"):
        panel_current_A([0.0, 0.0, 1.0], P_PX, BODY, sun_fraction=1.5)
