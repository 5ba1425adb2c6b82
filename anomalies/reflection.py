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

**Graded model** (:func:`graded_reflection`, the anomaly's default ``mode = "centroid"``): the sensor measures
the irradiance-weighted combination of the direct sun and the reflected spot instead of the reflected ray.
Irradiances are in units of the direct solar irradiance ``E☉``:

* direct sun ``E_d = 1`` where :func:`sun_visible` (in the field of view, not blocked by the body), else 0;
* reflected spot of panel ``p``: ``E_p = ρ(θ_i) · f_p`` with ``cos θ_i = s·n`` the incidence on the panel.
  A flat specular mirror conserves radiance times ``ρ``, so the mirrored sun has the sun's own solid angle
  and irradiance ``ρ E☉`` (Hecht, *Optics*, 5th ed., §4.6; Born & Wolf, *Principles of Optics*, §1.5.2);
  ``f_p ∈ [0, 1]`` is the fraction of it the panel layout delivers to the sensor (below);
* ``ρ(θ_i)`` is the unpolarised Fresnel reflectance of the cover glass (refractive index ``n``, default 1.5:
  ceria-doped borosilicate and fused-silica cover glasses are 1.46–1.52 in the visible)::

      cos θ_t = √(1 − sin²θ_i / n²)
      r_s = (cos θ_i − n cos θ_t) / (cos θ_i + n cos θ_t),   r_p = (n cos θ_i − cos θ_t) / (n cos θ_i + cos θ_t)
      ρ = (r_s² + r_p²) / 2                                     (Hecht Eq 4.42–4.43; 0.040 at normal incidence)

  or a stated constant specular reflectance; either times ``reflectance_scale`` (capped at 1);
* ``f_p`` — pinhole (fine) sensor: the fraction of the mirrored sun's disc (angular radius
  :data:`SUN_ANGULAR_RADIUS_RAD`, ``disc_samples`` equal-area directions around ``s_ref``) whose rays from the
  pinhole at ``position_m`` meet the lit panel; photodiode (coarse) sensor: the fraction of its active area
  (``area_samples × area_samples`` points) whose ray along ``s_ref`` meets the lit panel. Conditions 1–3
  above gate both; condition 4 becomes this fraction.

Sensor response:

* **pinhole / imaging fine sensor**: each source makes a spot on the detector at ``x_k = f d_k⊥ / (d_k·b)``
  (gnomonic projection through the pinhole, ``b`` the boresight) with power ``E_k A (d_k·b)`` (the pinhole's
  projected area). The sensor reports the direction of the power-weighted spot centroid,
  ``x_c = Σ E_k (d_k·b) x_k / Σ E_k (d_k·b)``, i.e. ``normalise(b + x_c / f)``. The obliquity factors
  cancel, so

      m_fine = normalise(E_d s + Σ_p E_p s_ref,p)                              (pinhole centroid)

  — the irradiance-weighted vector sum of the sources in the field of view: equal irradiances give the
  bisector, ``ρ → 0`` gives ``s``, a blocked direct sun gives ``s_ref``.
* **cosine photodiode coarse sensor**: the scenario's diode head (``sensors.coarse_sun_head``, the one head the
  albedo model uses too; preset: one diode on the boresight and four tilted 45° about it, the classic pyramid;
  Wertz, *Spacecraft Attitude Determination and Control*, §6.2), each with current
  ``I_k = E_d max(0, n_k·s) + Σ_p E_p max(0, n_k·s_ref,p)``.
  The sensor's solution is the least-squares fit over the lit diodes (``I_k > 0``),
  ``m = normalise((Σ_lit n_k n_kᵀ)⁻¹ Σ_lit I_k n_k)`` (as Basilisk's ``cssWlsEst``, unit weights;
  :func:`testbed.sensors.coarse_diode_estimate`). With the
  direct sun alone (≥ 3 independent lit diodes: any sun within 90° of the boresight) it returns ``s`` exactly,
  so the error is the reflection's alone.

For the preset (sun tilted θ_i toward +x in the x–z plane) the Fresnel reflectance in the window
(θ_i = 30–38°) is 0.0415–0.0444 and the fine sensor's error ``atan(E_p sin γ / (1 + E_p cos γ))``
(``γ = 180° − 2 θ_i`` between ``s`` and ``s_ref``) is 2.1–2.5°, falling to 0 over the last ~0.5° as the
mirrored sun's disc crosses the panel's outer edge; the coarse sensor's is 1.5–1.9°, ramping down over the last
~1.3° as the reflected patch leaves its active area: a bias of a few degrees (~40 σ of the fine sensor) that
switches on and off with the geometry instead of the 104–120° of the reflected ray (``docs/anomalies.md``).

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
from testbed.scenario import DirectionSensorConfig, PanelConfig, PhotodiodeHeadConfig
from testbed.sensors import coarse_diode_estimate, photodiode_head

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

__all__ = [
    "SUN_ANGULAR_RADIUS_RAD",
    "GradedReflection",
    "ReflectionResult",
    "active_area_corners",
    "coarse_diode_estimate",
    "fresnel_reflectance",
    "graded_reflection",
    "pinhole_centroid",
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


# =============================================================================================== graded model
#: The sun's mean angular radius: asin(R☉ / 1 au), R☉ = 695 700 km (IAU 2015 B3), 1 au = 149 597 870.7 km.
SUN_ANGULAR_RADIUS_RAD = math.asin(6.957e8 / 1.495978707e11)


class GradedReflection(NamedTuple):
    """Result of :func:`graded_reflection`."""

    measured_b: FloatArray
    """(N, 3) unit, body frame: what the sensor measures (``sun_b`` where nothing reaches it)."""
    active: BoolArray
    """(N,) bool: a reflected spot reaches the sensor (``reflected_irradiance > 0``)."""
    reflected_irradiance: FloatArray
    """(N, P) reflected irradiance ``E_p`` per panel, in units of the direct solar irradiance."""
    direct_visible: BoolArray
    """(N,) bool: the sensor sees the sun directly (:func:`sun_visible`)."""


def fresnel_reflectance(cos_incidence: ArrayLike, refractive_index: float) -> FloatArray:
    """Unpolarised Fresnel reflectance of an air–glass interface (Hecht, *Optics*, Eq 4.42–4.43).

    Parameters
    ----------
    cos_incidence : array_like
        Cosine of the angle of incidence, in [0, 1] (clipped there).
    refractive_index : float
        Refractive index of the glass (> 1 for an external reflection; 1 gives 0).

    Returns
    -------
    ndarray, same shape as ``cos_incidence``
        ``(r_s² + r_p²) / 2`` in [0, 1]; ``((n − 1)/(n + 1))²`` at normal incidence, 1 at grazing incidence.
    """
    n = float(refractive_index)
    if not (math.isfinite(n) and n >= 1.0):
        raise ValueError(f"refractive_index: must be a finite number >= 1, got {refractive_index!r}")
    ci = np.clip(np.asarray(cos_incidence, dtype=np.float64), 0.0, 1.0)
    ct = np.sqrt(1.0 - (1.0 - ci * ci) / (n * n))
    with np.errstate(invalid="ignore", divide="ignore"):
        rs = (ci - n * ct) / (ci + n * ct)
        rp = (n * ci - ct) / (n * ci + ct)
    r = 0.5 * (rs * rs + rp * rp)
    return np.where(ci > 0.0, r, 1.0)


def pinhole_centroid(directions_b: ArrayLike, irradiance: ArrayLike, boresight_b: ArrayLike) -> FloatArray:
    """Direction of the power-weighted spot centroid on a pinhole sensor's detector (module notes).

    Spot ``k`` lies at ``x_k = d_k⊥ / (d_k·b)`` (focal length 1) with power ``E_k (d_k·b)``; the sensor reports
    ``normalise(b + Σ w_k x_k / Σ w_k)``. Computed literally (not via the equivalent vector sum), so the tests
    can check the identity with ``normalise(Σ E_k d_k)``.

    Parameters
    ----------
    directions_b : array_like of shape (N, S, 3)
        Unit source directions, body frame; every one in front of the pinhole (``d·b > 0``).
    irradiance : array_like of shape (N, S)
        Source irradiances (≥ 0, any unit); rows summing to 0 give NaN.
    boresight_b : array_like of shape (3,)
        Unit boresight.

    Returns
    -------
    ndarray of shape (N, 3)
        Unit measured direction, body frame.
    """
    d = np.asarray(directions_b, dtype=np.float64)
    E = np.asarray(irradiance, dtype=np.float64)
    b = as_unit_rows(boresight_b, "boresight_b")[0]
    db = d @ b
    if np.any(db[E > 0.0] <= 0.0):
        raise ValueError("directions_b: a lit source is behind the pinhole (d·b <= 0)")
    with np.errstate(invalid="ignore", divide="ignore"):
        x = d / db[..., None] - b  # spot position / f, in the detector plane (⊥ b)
        w = E * db
        xc = np.einsum("ns,nsj->nj", w, np.where(E[..., None] > 0.0, x, 0.0)) / w.sum(axis=1)[:, None]
    m = b + xc
    return m / np.linalg.norm(m, axis=1, keepdims=True)


@functools.lru_cache(maxsize=16)
def _disc_offsets(n: int) -> FloatArray:
    """``n`` equal-area points of the unit disc (Vogel's sunflower spiral), (n, 2)."""
    j = np.arange(n) + 0.5
    r = np.sqrt(j / n)
    a = j * math.pi * (3.0 - math.sqrt(5.0))
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


@njit(cache=True)
def _spot_fraction_kernel(s, pos, bore, cos_fov, pts, disc, alpha, C, Nn, U, W, half, h, tol, frac):
    """``frac[i, p]``: share of the (point, disc-direction) samples whose ray toward the mirrored sun meets the lit
    panel ``p``, gated by conditions 1–3 of the module notes (0 where a condition fails)."""
    n_s = pts.shape[0] * disc.shape[0]
    for i in range(s.shape[0]):
        s0, s1, s2 = s[i, 0], s[i, 1], s[i, 2]
        for p in range(C.shape[0]):
            frac[i, p] = 0.0
            n0, n1, n2 = Nn[p, 0], Nn[p, 1], Nn[p, 2]
            sn = s0 * n0 + s1 * n1 + s2 * n2
            if sn <= 0.0:  # 1. the sun lights the active (mirror) face
                continue
            r0, r1, r2 = s0 - 2.0 * sn * n0, s1 - 2.0 * sn * n1, s2 - 2.0 * sn * n2
            if r0 * bore[0] + r1 * bore[1] + r2 * bore[2] <= cos_fov:  # 2. inside the field of view
                continue
            hc = (pos[0] - C[p, 0]) * n0 + (pos[1] - C[p, 1]) * n1 + (pos[2] - C[p, 2]) * n2
            t_max = hc / sn if hc > 0.0 else 0.0
            if ray_blocked(pos[0], pos[1], pos[2], r0, r1, r2, h, t_max, tol):  # 3. panel-to-sensor path
                continue
            # an orthonormal pair perpendicular to s_ref for the disc samples
            if abs(r0) < 0.9:
                a0, a1, a2 = 0.0, -r2, r1  # x̂ × r
            else:
                a0, a1, a2 = r2, 0.0, -r0  # ŷ × r
            na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            a0, a1, a2 = a0 / na, a1 / na, a2 / na
            b0, b1, b2 = r1 * a2 - r2 * a1, r2 * a0 - r0 * a2, r0 * a1 - r1 * a0
            hits = 0
            for q in range(disc.shape[0]):
                d0 = r0 + alpha * (disc[q, 0] * a0 + disc[q, 1] * b0)
                d1 = r1 + alpha * (disc[q, 0] * a1 + disc[q, 1] * b1)
                d2 = r2 + alpha * (disc[q, 0] * a2 + disc[q, 1] * b2)
                dn = d0 * n0 + d1 * n1 + d2 * n2
                if dn >= 0.0:
                    continue  # this ray never reaches the mirror plane from the active side
                for m in range(pts.shape[0]):
                    x0, x1, x2 = pts[m, 0], pts[m, 1], pts[m, 2]
                    hq = (x0 - C[p, 0]) * n0 + (x1 - C[p, 1]) * n1 + (x2 - C[p, 2]) * n2
                    if hq <= 0.0:
                        continue  # this point is behind the mirror plane
                    t = -hq / dn
                    e0 = x0 + t * d0 - C[p, 0]
                    e1 = x1 + t * d1 - C[p, 1]
                    e2 = x2 + t * d2 - C[p, 2]
                    pu = e0 * U[p, 0] + e1 * U[p, 1] + e2 * U[p, 2]
                    pw = e0 * W[p, 0] + e1 * W[p, 1] + e2 * W[p, 2]
                    if abs(pu) <= half[p, 0] and abs(pw) <= half[p, 1]:
                        if not ray_blocked(e0 + C[p, 0], e1 + C[p, 1], e2 + C[p, 2], s0, s1, s2, h, np.inf, tol):
                            hits += 1
            frac[i, p] = hits / n_s


@functools.lru_cache(maxsize=64)
def _area_grid(sensor: DirectionSensorConfig, n: int) -> FloatArray:
    pos, bore, _, _ = _sensor_geometry(sensor)
    e1, e2 = _sensor_axes(bore)
    g = (np.arange(n) + 0.5) / n - 0.5
    size = np.asarray(sensor.active_size_m, dtype=np.float64)
    return np.array([pos + u * size[0] * e1 + v * size[1] * e2 for u in g for v in g])


def graded_reflection(
    sun_b: ArrayLike,
    sensor: DirectionSensorConfig,
    panels: Sequence[PanelConfig],
    body_size_m: ArrayLike,
    response: str = "pinhole",
    refractive_index: float = 1.5,
    specular_reflectance: float | None = None,
    reflectance_scale: float = 1.0,
    diode_normals_b: ArrayLike | None = None,
    area_samples: int = 8,
    disc_samples: int = 64,
) -> GradedReflection:
    """What a sun sensor measures with the direct sun and the panels' reflected spots (module notes).

    Parameters
    ----------
    sun_b : array_like of shape (3,) or (N, 3)
        Spacecraft-to-sun unit direction(s), body frame SBC (normalised here). Call only in sunlight.
    sensor : DirectionSensorConfig
        The sun sensor (position m, boresight, ``fov_half_deg``, ``active_size_m`` m).
    panels : sequence of PanelConfig
        The mirror panels (body frame, m); every panel's spot counts.
    body_size_m : array_like of shape (3,)
        Box body sizes (m).
    response : {"pinhole", "diodes"}
        The fine sensor's imaging centroid, or the coarse sensor's cosine-photodiode cluster.
    refractive_index : float
        Cover-glass index for the Fresnel reflectance (used when ``specular_reflectance`` is None).
    specular_reflectance : float or None
        A constant specular reflectance in [0, 1] instead of Fresnel.
    reflectance_scale : float
        Factor (≥ 0) on the reflectance; the product is capped at 1.
    diode_normals_b : array_like of shape (K, 3), optional
        The coarse sensor head's diode normals, body frame (``response = "diodes"``; from
        :func:`testbed.sensors.photodiode_head` of the scenario's ``sensors.coarse_sun_head``; default: the
        preset head about the sensor's boresight).
    area_samples : int
        Samples per side of the active area (``response = "diodes"``).
    disc_samples : int
        Samples of the mirrored sun's disc (``response = "pinhole"``).

    Returns
    -------
    GradedReflection
        ``measured_b`` (N, 3), ``active`` (N,), ``reflected_irradiance`` (N, P), ``direct_visible`` (N,).
    """
    if response not in ("pinhole", "diodes"):
        raise ValueError(f"response: must be 'pinhole' or 'diodes', got {response!r}")
    for name, v, lo in (("area_samples", area_samples, 1), ("disc_samples", disc_samples, 1)):
        if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{name}: must be an integer >= {lo}, got {v!r}")
    if specular_reflectance is not None and not (0.0 <= float(specular_reflectance) <= 1.0):
        raise ValueError(f"specular_reflectance: must be in [0, 1], got {specular_reflectance!r}")
    if not (math.isfinite(float(reflectance_scale)) and reflectance_scale >= 0.0):
        raise ValueError(f"reflectance_scale: must be a finite number >= 0, got {reflectance_scale!r}")
    s = np.ascontiguousarray(as_unit_rows(sun_b, "sun_b"))
    pos, bore, _, cos_fov = _sensor_geometry(sensor)
    h = half_sizes(body_size_m)
    panels = tuple(panels)
    for k, p in enumerate(panels):
        if not isinstance(p, PanelConfig):
            raise ValueError(f"panels[{k}]: expected a PanelConfig, got {type(p).__name__}")
    N = s.shape[0]
    direct = sun_visible(s, sensor, body_size_m)
    if not panels:
        return GradedReflection(s.copy(), np.zeros(N, dtype=np.bool_), np.zeros((N, 0)), direct)
    C, Nn, U, W, half = panel_arrays(panels)
    if response == "pinhole":
        pts, disc, alpha = pos[None, :].copy(), _disc_offsets(disc_samples), SUN_ANGULAR_RADIUS_RAD
    else:
        pts, disc, alpha = _area_grid(sensor, area_samples), np.zeros((1, 2)), 0.0
    frac = np.empty((N, len(panels)))
    _spot_fraction_kernel(s, pos, bore, cos_fov, pts, disc, alpha, C, Nn, U, W, half, h,
                          REL_TOL * 2.0 * float(h.max()), frac)
    if not frac.any():  # no spot reaches the sensor: the direct sun alone
        return GradedReflection(s, np.zeros(N, dtype=np.bool_), frac, direct)
    cos_i = np.clip(s @ Nn.T, 0.0, 1.0)  # (N, P)
    rho = (fresnel_reflectance(cos_i, refractive_index) if specular_reflectance is None
           else np.full_like(cos_i, float(specular_reflectance)))
    E_ref = np.minimum(rho * float(reflectance_scale), 1.0) * frac  # (N, P)
    active = np.any(E_ref > 0.0, axis=1)
    refl = s[:, None, :] - 2.0 * cos_i[..., None] * Nn[None, :, :]  # s_ref per panel (N, P, 3)
    dirs = np.concatenate([s[:, None, :], refl], axis=1)  # (N, 1 + P, 3)
    E = np.concatenate([direct.astype(np.float64)[:, None], E_ref], axis=1)
    measured = s.copy()
    if active.any():
        a = np.flatnonzero(active)
        if response == "pinhole":
            measured[a] = pinhole_centroid(dirs[a], E[a], bore)
        else:
            normals = (photodiode_head(bore, PhotodiodeHeadConfig())[0] if diode_normals_b is None
                       else as_unit_rows(diode_normals_b, "diode_normals_b"))
            measured[a] = coarse_diode_estimate(normals, dirs[a], E[a])[0]
    return GradedReflection(measured, active, E_ref, direct)
