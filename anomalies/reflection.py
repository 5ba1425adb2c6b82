"""Sun reflected by the solar panels onto a sun sensor (thesis §5.1, Eq 5.1–5.3), with the SCENARIO.md fixes.

Conventions (body frame SBC, metres): ``sun_b`` is the unit direction from the spacecraft **to** the sun; the
light travels along ``−s``. A panel is a mirror plane (Eq 5.1: a point ``c`` and the unit normal ``n`` of its
active face). Eq 5.2, ``r_ref = r_sun − 2 n (r_sun·n)``, applied to the incoming light direction ``−s`` gives
the outgoing light direction ``−s + 2 (s·n) n``; a sensor that receives that light sees it coming from

    s_ref = s − 2 (s·n) n                                                   (Eq 5.2, direction of view)

the direction from the sensor to the mirror image of the sun. This ``s_ref`` is what the sensor reports.

The sensor reports ``s_ref`` instead of the true sun (the thesis's worst case: any reflection wins, intensity
ignored) while all of these hold:

1. the sun illuminates the panel's active face, ``s·n > 0``. Only the active (cell) face is a mirror: the preset
   panels' back side is not, so light on the back face never reflects;
2. the reflected ray arrives inside the sensor's field of view, ``angle(s_ref, boresight) < fov_half_deg``
   (the check the thesis author's code lacked, SCENARIO.md);
3. the path from the panel to the sensor is not blocked by the body: the ray from the sensor's centre along
   ``s_ref`` up to the panel plane (:func:`anomalies.shadow.body_blocks_ray`);
4. some corner ``X`` of the sensor's active area (``active_size_m``, perpendicular to the boresight, centred at
   ``position_m``) lies in the reflected patch: the ray ``X + t s_ref`` (``t > 0``, towards the mirrored sun)
   meets the panel rectangle at a point ``P`` — the thesis's test (Eq 5.3, corners ``W, X, Y, Z`` against the
   mirrored panel ``A'B'CD``) done in 3-D — **and** ``P`` is sunlit: the ray ``P + t s`` does not hit the body.
   That is the exact body-shadowing of the panel (thesis Fig. 5.12) applied point by point, so only the lit part
   of the panel reflects.

The active area's first side ``active_size_m[0]`` runs along ``e1``, the component perpendicular to the
boresight of the body axis least aligned with it (body +y for both preset sun sensors); the second side along
``e2 = boresight × e1``. If several panels satisfy the conditions the first one in ``panels`` order is reported
(the two preset panels are coplanar, so their ``s_ref`` coincide anyway). Other panels are not tested as
occluders of the reflected path (they are thin plates in the preset's plane ``z = −0.2 m``, below both sensors).

Preset result (thesis preset, measured by scanning sun directions; ``docs/sun_sensors.md``): the +x panel's
reflection reaches the fine sun sensor only for sun directions tilted **30.0°–38.3°** from +z toward +x in the
x–z plane. The lower bound is the field of view (10° + the boresight's 20.0° elevation: the mirrored sun must be
less than 80° from the boresight), the upper one the panel's outer edge (x = 0.45 m) seen from the lowest corners
of the active area (37.9° for a point sensor at the centre). Toward ±y the window moves to larger tilts
(31.7°–40.0° at 20° of azimuth) and closes at ±36.5° of azimuth; it covers 0.76% of all sun directions. The
coarse sensor is the mirror image (tilts toward −x, the −x panel, the same window). For the preset neither
condition 3 nor the shadow part of condition 4 ever binds (checked over 2e6 sun directions): each sensor looks
out over its own panel, and a sun tilted toward a panel leaves it unshadowed.

Per-call cost on the project machine: ~10 µs for one step, ~0.06 µs per step for N = 5671 (numba kernel).

The kernel is compiled with numba (``cache=True``) and loops over time; ``_reflection_kernel.py_func`` is the
pure-Python form of the same code.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from anomalies.shadow import (
    REL_TOL,
    as_unit_rows,
    body_blocks_ray,
    half_sizes,
    panel_arrays,
    panel_frame,
    ray_blocked,
)
from testbed.scenario import DirectionSensorConfig, PanelConfig

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

__all__ = [
    "ReflectionResult",
    "active_area_corners",
    "reflected_direction",
    "reflection",
    "sun_visible",
]


class ReflectionResult(NamedTuple):
    """Result of :func:`reflection` (unpacks as ``active, reflected_dir_b, panel_index``)."""

    active: BoolArray
    """(N,) bool: the sensor reports the reflected ray."""
    reflected_dir_b: FloatArray
    """(N, 3) unit, body frame: the direction the sensor reports, ``s_ref`` where active, ``sun_b`` elsewhere."""
    panel_index: IntArray
    """(N,) int: index into ``panels`` of the reflecting panel, −1 where inactive."""


def reflected_direction(sun_b: ArrayLike, normal_b: ArrayLike) -> FloatArray:
    """Mirror image of the sun direction in a plane with unit normal ``n``: ``s − 2 (s·n) n`` (Eq 5.2).

    Parameters
    ----------
    sun_b : array_like of shape (3,) or (N, 3)
        Spacecraft-to-sun direction(s), body frame (normalised here).
    normal_b : array_like of shape (3,)
        Mirror normal, body frame (normalised here).

    Returns
    -------
    ndarray of shape (N, 3)
        Unit direction(s) from the sensor to the mirrored sun, body frame.
    """
    s = as_unit_rows(sun_b, "sun_b")
    n = as_unit_rows(normal_b, "normal_b")[0]
    return s - 2.0 * (s @ n)[:, None] * n


def _sensor_axes(boresight: FloatArray) -> tuple[FloatArray, FloatArray]:
    k = int(np.argmin(np.abs(boresight)))
    e1 = np.zeros(3)
    e1[k] = 1.0
    e1 = e1 - (e1 @ boresight) * boresight
    e1 = e1 / math.sqrt(e1 @ e1)
    e2 = np.array([boresight[1] * e1[2] - boresight[2] * e1[1], boresight[2] * e1[0] - boresight[0] * e1[2],
                   boresight[0] * e1[1] - boresight[1] * e1[0]])
    return e1, e2


def active_area_corners(sensor: DirectionSensorConfig) -> FloatArray:
    """The four corners (4, 3) of a sensor's active area, body frame SBC, m.

    The area (``active_size_m``) is perpendicular to the boresight and centred at ``position_m``; its first side
    runs along ``e1`` (the body axis least aligned with the boresight, made perpendicular to it), the second
    along ``boresight × e1``. A zero size gives four coincident corners (a point sensor).
    """
    return _sensor_geometry(sensor)[2].copy()


@functools.lru_cache(maxsize=64)
def _sensor_geometry(sensor: DirectionSensorConfig) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    pos = np.asarray(sensor.position_m, dtype=np.float64)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise ValueError(f"sensor.position_m: expected 3 finite coordinates (m), got {sensor.position_m!r}")
    bore = as_unit_rows(sensor.boresight_b, "sensor.boresight_b")[0]
    fov = float(sensor.fov_half_deg)
    if not (math.isfinite(fov) and 0.0 < fov <= 180.0):
        raise ValueError(f"sensor.fov_half_deg: must be in (0, 180], got {sensor.fov_half_deg!r}")
    size = np.asarray(sensor.active_size_m, dtype=np.float64)
    if size.shape != (2,) or not np.all(np.isfinite(size)) or np.any(size < 0.0):
        raise ValueError(f"sensor.active_size_m: expected 2 finite sizes >= 0 (m), got {sensor.active_size_m!r}")
    e1, e2 = _sensor_axes(bore)
    h1, h2 = 0.5 * size[0], 0.5 * size[1]
    corners = np.array([pos + i * h1 * e1 + j * h2 * e2 for i, j in ((1, 1), (-1, 1), (-1, -1), (1, -1))])
    return pos, bore, corners, math.cos(math.radians(fov))


@njit(cache=True)
def _reflection_kernel(s, pos, bore, cos_fov, corners, C, Nn, U, W, half, h, tol, active, ref, idx):
    for i in range(s.shape[0]):
        s0, s1, s2 = s[i, 0], s[i, 1], s[i, 2]
        active[i] = False
        idx[i] = -1
        ref[i, 0], ref[i, 1], ref[i, 2] = s0, s1, s2
        for p in range(C.shape[0]):
            n0, n1, n2 = Nn[p, 0], Nn[p, 1], Nn[p, 2]
            sn = s0 * n0 + s1 * n1 + s2 * n2
            if sn <= 0.0:  # 1. the sun must light the active (mirror) face
                continue
            r0, r1, r2 = s0 - 2.0 * sn * n0, s1 - 2.0 * sn * n1, s2 - 2.0 * sn * n2
            if r0 * bore[0] + r1 * bore[1] + r2 * bore[2] <= cos_fov:  # 2. inside the field of view
                continue
            hc = (pos[0] - C[p, 0]) * n0 + (pos[1] - C[p, 1]) * n1 + (pos[2] - C[p, 2]) * n2
            t_max = hc / sn if hc > 0.0 else 0.0
            if ray_blocked(pos[0], pos[1], pos[2], r0, r1, r2, h, t_max, tol):  # 3. panel-to-sensor path
                continue
            hit = False
            for q in range(corners.shape[0]):  # 4. a corner inside the lit reflected patch
                x0, x1, x2 = corners[q, 0], corners[q, 1], corners[q, 2]
                hq = (x0 - C[p, 0]) * n0 + (x1 - C[p, 1]) * n1 + (x2 - C[p, 2]) * n2
                if hq <= 0.0:
                    continue  # this corner is behind the mirror plane
                t = hq / sn  # r·n = −s·n
                d0 = x0 + t * r0 - C[p, 0]
                d1 = x1 + t * r1 - C[p, 1]
                d2 = x2 + t * r2 - C[p, 2]
                pu = d0 * U[p, 0] + d1 * U[p, 1] + d2 * U[p, 2]
                pw = d0 * W[p, 0] + d1 * W[p, 1] + d2 * W[p, 2]
                if abs(pu) <= half[p, 0] and abs(pw) <= half[p, 1]:
                    if not ray_blocked(d0 + C[p, 0], d1 + C[p, 1], d2 + C[p, 2], s0, s1, s2, h, np.inf, tol):
                        hit = True
                        break
            if hit:
                active[i] = True
                idx[i] = p
                ref[i, 0], ref[i, 1], ref[i, 2] = r0, r1, r2
                break


def reflection(
    sun_b: ArrayLike,
    sensor: DirectionSensorConfig,
    panels: Sequence[PanelConfig],
    body_size_m: ArrayLike,
) -> ReflectionResult:
    """Does a panel reflect the sun onto the sensor, and which direction does the sensor then report?

    Implements the four conditions of the module notes (Eq 5.1–5.3 in 3-D, with the field-of-view and
    body-blocking checks of SCENARIO.md and the exact body shadow of the panel). Eclipse is not applied here:
    the caller only asks in sunlight (a sensor sees nothing in eclipse).

    Parameters
    ----------
    sun_b : array_like of shape (3,) or (N, 3)
        Spacecraft-to-sun unit direction(s), body frame SBC (normalised here).
    sensor : DirectionSensorConfig
        The sun sensor: ``position_m`` (m), ``boresight_b``, ``fov_half_deg``, ``active_size_m`` (m).
    panels : sequence of PanelConfig
        The mirror panels (body frame, m); the first reflecting one wins.
    body_size_m : array_like of shape (3,)
        Box body sizes (m), centred at the origin.

    Returns
    -------
    ReflectionResult
        ``active`` (N,) bool; ``reflected_dir_b`` (N, 3) unit, body frame — ``s_ref`` where active and ``sun_b``
        elsewhere, so it is always the direction the sensor would report if it sees anything;
        ``panel_index`` (N,) int, −1 where inactive.
    """
    s = np.ascontiguousarray(as_unit_rows(sun_b, "sun_b"))
    pos, bore, corners, cos_fov = _sensor_geometry(sensor)
    h = half_sizes(body_size_m)
    panels = tuple(panels)
    for k, p in enumerate(panels):
        if not isinstance(p, PanelConfig):
            raise ValueError(f"panels[{k}]: expected a PanelConfig, got {type(p).__name__}")
    N = s.shape[0]
    active = np.empty(N, dtype=np.bool_)
    ref = np.empty((N, 3))
    idx = np.empty(N, dtype=np.int64)
    if not panels:
        active[:] = False
        idx[:] = -1
        ref[:] = s
        return ReflectionResult(active, ref, idx)
    C, Nn, U, W, half = panel_arrays(panels)
    _reflection_kernel(s, pos, bore, cos_fov, corners, C, Nn, U, W, half, h, REL_TOL * 2.0 * float(h.max()),
                       active, ref, idx)
    return ReflectionResult(active, ref, idx)


def _ray_hits_panels(pos: FloatArray, d: FloatArray, panels: tuple[PanelConfig, ...]) -> BoolArray:
    hit = np.zeros(d.shape[0], dtype=np.bool_)
    for p in panels:
        c, n, u, w, a, b = panel_frame(p)
        dn = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((c - pos) @ n) / dn
        X = pos + np.where(np.isfinite(t), t, 0.0)[:, None] * d - c
        hit |= (dn != 0.0) & (t > 0.0) & (np.abs(X @ u) <= 0.5 * a) & (np.abs(X @ w) <= 0.5 * b)
    return hit


def sun_visible(
    sun_b: ArrayLike,
    sensor: DirectionSensorConfig,
    body_size_m: ArrayLike,
    eclipse: ArrayLike | None = None,
    panels: Sequence[PanelConfig] = (),
) -> BoolArray:
    """Does the sensor see the sun directly: sunlit, inside its field of view, not blocked by the body?

    The line of sight is the ray from the sensor's centre ``position_m`` along ``sun_b``
    (:func:`anomalies.shadow.body_blocks_ray`, open box: a sensor on a face sees grazing suns). Panels given in
    ``panels`` also occlude the line of sight (thin plates, both faces); by default only the body does.

    Parameters
    ----------
    sun_b : array_like of shape (3,) or (N, 3)
        Spacecraft-to-sun unit direction(s), body frame SBC.
    sensor : DirectionSensorConfig
        The sun sensor (position m, boresight, ``fov_half_deg``).
    body_size_m : array_like of shape (3,)
        Box body sizes (m).
    eclipse : array_like of bool, shape () or (N,), optional
        True where the spacecraft is in the Earth's shadow; default: never.
    panels : sequence of PanelConfig, optional
        Panels that may occlude the sun (default none).

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    s = np.ascontiguousarray(as_unit_rows(sun_b, "sun_b"))
    pos, bore, _, cos_fov = _sensor_geometry(sensor)
    N = s.shape[0]
    vis = (s @ bore) > cos_fov if sensor.fov_half_deg < 180.0 else np.ones(N, dtype=np.bool_)
    if eclipse is not None:
        ecl = np.asarray(eclipse)
        if ecl.dtype != np.bool_:
            raise ValueError(f"eclipse: expected booleans, got dtype {ecl.dtype}")
        vis &= ~np.broadcast_to(ecl, (N,))
    vis &= ~body_blocks_ray(pos, s, body_size_m)
    panels = tuple(panels)
    if panels:
        vis &= ~_ray_hits_panels(pos, s, panels)
    return vis
