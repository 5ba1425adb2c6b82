"""The moon on the IR earth sensor's horizon (thesis §5.2, Eq 5.10–5.12, with the SCENARIO.md fixes).

An IR horizon sensor finds the earth's centre by fitting a circle to the edge of the warm earth blob. When the
(warm, always "full" in the IR, §5.2.2) moon touches the limb it merges into the blob: the limb points it covers
disappear and the part of its edge outside the earth disc is added, so the fitted centre moves.

Geometry (body frame SBC): all directions are unit vectors from the spacecraft. The image is the gnomonic
(tangent-plane) projection centred on the **true** nadir ``n̂`` (the thesis's plane perpendicular to the
satellite–earth vector): a direction ``d`` maps to ``(d·e1, d·e2)/(d·n̂)`` with ``e1`` the body +x axis made
perpendicular to ``n̂`` (body +y if +x is within 1e-6 of ``n̂``) and ``e2 = n̂ × e1``. The earth's limb, the
tangent cone at the angular radius ``ρ = asin(R_E/|r|)`` (≈ 68° at 497 km), projects to the circle of radius
``tan ρ`` centred at the origin (the thesis projected a disc of radius R_E through the earth's centre, which is
not the apparent limb). The moon's edge is the small circle of angular radius ``α`` about ``m̂`` (≈ 0.26°),
generated exactly in 3-D and projected (near the limb the image stretches it radially by sec ρ ≈ 2.7).

Edge points (thesis §5.2.1, conditions 1–2 and 1–3):

* ``n_limb`` limb points (uniform in azimuth) inside the sensor's field of view and **not** inside the moon disc
  (``angle(L, m̂) < α``);
* if the moon disc overlaps the earth disc (``angle(n̂, m̂) < ρ + α``), ``n_moon`` moon-edge points inside the field
  of view and **outside** the earth disc (``angle(M, n̂) > ρ``), with
  ``n_moon = max(n_moon_min, ceil(n_limb α/ρ))`` (the thesis's "ratio of R_moon to R_Earth").

Circle fit (Eq 5.12): least squares of ``x² + y² = a x + b y + c`` with ``x_c = a/2``, ``y_c = b/2``,
``r_c² = c + x_c² + y_c²`` (Eq 5.10–5.11 with the printed typos ``b x`` and ``c = r_c² − √(x_c² + y_c²)`` fixed).
By default every point is weighted by its share of the boundary's arc length in the image (``arc_weighted=True``):
the fit is then the discretisation of a line integral over the blob's edge, as from an edge detector with a
uniform pixel density, and its bias does not depend on the arbitrary ``n_moon_min`` (a 0.5°-wide moon sampled by
32 points would otherwise weigh as much as 32° of limb). ``arc_weighted=False`` is the thesis's plain Eq 5.12. The
points are centred and scaled before the normal equations are solved, so the fit is exact to rounding on
noise-free circles. The fitted centre ``(x_c, y_c)`` is un-projected to ``normalise(n̂ + x_c e1 + y_c e2)``: the
measured nadir (noise is added by the sensor model, not here).

Bias (checked in the tests): the moon on the +x side of the image replaces limb points by points farther out, so
the fitted centre moves **toward** the moon (+x) and the fitted radius grows; the bias vanishes when the moon is
clear of the limb or hidden behind the earth. Preset size (nadir-pointing, ρ = 68.08°, α = 0.26°): up to 0.034°
arc-weighted (0.26° with the thesis's equal weights), growing as the moon moves outward across the limb and
dropping to zero once the discs no longer overlap — far below the sensor's 0.4° noise, as the thesis found.

Cost on the project machine: ~0.6 ms for one step (n_limb = 360; only for the steps :func:`moon_near_limb`
flags), ~0.1 ms per step in batches; the prefilter ~7 µs for one step, ~0.07 µs per step for N = 5671.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from anomalies.shadow import as_unit_rows

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

__all__ = [
    "EarthSensorResult",
    "earth_sensor_measurement",
    "fit_circle",
    "moon_near_limb",
]

#: Largest condition number of the centred, scaled normal matrix accepted as a circle fit. Points on a circle
#: give ~1–10 for arcs longer than ~30°; collinear points give > 1e15.
_MAX_COND = 1e10


class EarthSensorResult(NamedTuple):
    """Result of :func:`earth_sensor_measurement`; shapes follow the inputs (scalars/(3,) for one step)."""

    nadir_b: FloatArray
    """Measured nadir, unit, body frame: (N, 3) or (3,). The true nadir where ``valid`` is False."""
    active: BoolArray
    """The moon changes the edge-point set inside the field of view (a limb point removed or a moon point added)."""
    n_points: IntArray
    """Number of edge points used by the fit."""
    valid: BoolArray
    """False when fewer than 3 points remain or the fit is degenerate (the true nadir is returned)."""


# --------------------------------------------------------------------------------------------- circle fit
def _fit_circles(x: FloatArray, y: FloatArray, w: FloatArray
                 ) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """Weighted algebraic circle fits (Eq 5.12), batched: x, y, w of shape (N, K); weight 0 = point unused.

    Returns x_c, y_c, r_c (N,) and ok (N,) (≥ 3 points with weight > 0, well-conditioned, r_c² > 0).
    """
    used = w > 0.0
    count = used.sum(axis=-1)
    wsum = np.where(count > 0, w.sum(axis=-1), 1.0)
    xm = (w * x).sum(axis=-1) / wsum
    ym = (w * y).sum(axis=-1) / wsum
    dx = np.where(used, x - xm[:, None], 0.0)
    dy = np.where(used, y - ym[:, None], 0.0)
    scale = np.sqrt((w * (dx * dx + dy * dy)).sum(axis=-1) / wsum)
    ok = (count >= 3) & (scale > 0.0) & np.isfinite(scale)
    sc = np.where(ok, scale, 1.0)
    X = dx / sc[:, None]
    Y = dy / sc[:, None]
    G = np.stack([X, Y, np.where(used, 1.0, 0.0)], axis=-1)  # (N, K, 3)
    rhs = X * X + Y * Y
    M = np.einsum("nk,nki,nkj->nij", w, G, G)
    v = np.einsum("nk,nki,nk->ni", w, G, rhs)
    M = np.where(ok[:, None, None], M, np.eye(3))
    ev = np.linalg.eigvalsh(M)
    ok &= ev[:, 0] > ev[:, 2] / _MAX_COND
    M = np.where(ok[:, None, None], M, np.eye(3))
    sol = np.linalg.solve(M, v[..., None])[..., 0]
    xc = xm + sc * 0.5 * sol[:, 0]
    yc = ym + sc * 0.5 * sol[:, 1]
    r2 = sc * sc * (sol[:, 2] + 0.25 * (sol[:, 0] ** 2 + sol[:, 1] ** 2))
    ok &= r2 > 0.0
    rc = np.sqrt(np.where(ok, r2, 0.0))
    return xc, yc, rc, ok


def fit_circle(x: ArrayLike, y: ArrayLike, weights: ArrayLike | None = None) -> tuple[float, float, float]:
    """Least-squares circle through points (thesis Eq 5.10–5.12, typos fixed).

    Solves ``x² + y² = a x + b y + c`` in the least-squares sense (optionally weighted) and returns
    ``x_c = a/2``, ``y_c = b/2``, ``r_c = √(c + x_c² + y_c²)``. The points are centred and scaled first, so
    noise-free points on a circle give its centre and radius to rounding error for any centre and radius.

    Parameters
    ----------
    x, y : array_like of shape (K,)
        Point coordinates (any length unit; the gnomonic image plane here, dimensionless).
    weights : array_like of shape (K,), optional
        Non-negative weights (default 1).

    Returns
    -------
    x_c, y_c, r_c : float
        Centre and radius (same unit as ``x``, ``y``).

    Raises
    ------
    ValueError
        If the inputs are not finite 1-D arrays of equal length, fewer than 3 points have positive weight, or
        the points do not determine a circle (collinear).
    """
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    if xa.ndim != 1 or xa.shape != ya.shape:
        raise ValueError(f"x, y: expected 1-D arrays of equal length, got shapes {xa.shape} and {ya.shape}")
    if not (np.all(np.isfinite(xa)) and np.all(np.isfinite(ya))):
        raise ValueError("x, y: contain non-finite values")
    wa = np.ones_like(xa) if weights is None else np.asarray(weights, dtype=np.float64)
    if wa.shape != xa.shape or not np.all(np.isfinite(wa)) or np.any(wa < 0.0):
        raise ValueError("weights: expected finite non-negative values, one per point")
    if np.count_nonzero(wa) < 3:
        raise ValueError(f"x, y: a circle needs at least 3 points, got {np.count_nonzero(wa)}")
    xc, yc, rc, ok = _fit_circles(xa[None], ya[None], wa[None])
    if not ok[0]:
        raise ValueError("x, y: the points do not determine a circle (collinear or degenerate)")
    return float(xc[0]), float(yc[0]), float(rc[0])


# --------------------------------------------------------------------------------------------- geometry
def _angles(values: ArrayLike, name: str, n: int) -> FloatArray:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim > 1 or (a.ndim == 1 and a.shape[0] not in (1, n)):
        raise ValueError(f"{name}: expected a scalar or shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return np.broadcast_to(a, (n,))


def _cross_rows(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise cross product of (N, 3) arrays (np.cross costs ~25 µs a call on small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _tangent_basis(nadir: FloatArray) -> tuple[FloatArray, FloatArray]:
    """e1 (body +x made perpendicular to nadir; +y near the pole) and e2 = nadir × e1, each (N, 3)."""
    ref = np.where((np.abs(nadir[:, 0]) > 1.0 - 1e-6)[:, None], np.array([0.0, 1.0, 0.0]), np.array([1.0, 0, 0]))
    e1 = ref - np.einsum("ni,ni->n", ref, nadir)[:, None] * nadir
    e1 /= np.sqrt(np.einsum("ni,ni->n", e1, e1))[:, None]
    return e1, _cross_rows(nadir, e1)


def _small_circle(center: FloatArray, radius: FloatArray, n_pts: int) -> FloatArray:
    """Unit directions (N, n_pts, 3) at angular radius ``radius`` (N,) about unit ``center`` (N, 3)."""
    f1, f2 = _tangent_basis(center)
    phi = 2.0 * np.pi * np.arange(n_pts) / n_pts
    ring = np.cos(phi)[None, :, None] * f1[:, None, :] + np.sin(phi)[None, :, None] * f2[:, None, :]
    return np.cos(radius)[:, None, None] * center[:, None, :] + np.sin(radius)[:, None, None] * ring


def _arc_weights(x: FloatArray, y: FloatArray) -> FloatArray:
    """Each point's share (half the distances to both neighbours) of a closed polyline's length, (N, K)."""
    dxn, dyn = np.roll(x, -1, axis=-1) - x, np.roll(y, -1, axis=-1) - y
    seg = np.hypot(dxn, dyn)
    return 0.5 * (seg + np.roll(seg, 1, axis=-1))


def moon_near_limb(
    nadir_b: ArrayLike,
    moon_b: ArrayLike,
    rho: ArrayLike,
    moon_radius: ArrayLike,
    margin: float = 1e-3,
) -> BoolArray:
    """Cheap prefilter: is the moon's disc within ``margin`` of the earth's limb? ``|∠(n̂, m̂) − ρ| ≤ α + margin``.

    A moon farther inside the earth disc is hidden behind the earth; one farther outside does not touch the
    limb; in both cases :func:`earth_sensor_measurement` returns the true nadir (``active`` False), so only the
    steps flagged here need it. The angle between nadir and moon does not depend on the attitude, so the whole
    run can be prefiltered at once from the environment arrays (e.g. in the orbit frame) before the loop.

    Parameters
    ----------
    nadir_b, moon_b : array_like of shape (3,) or (N, 3)
        True nadir and spacecraft-to-moon unit directions, body frame (any common frame works).
    rho : float or array_like of shape (N,)
        Earth angular radius ``asin(R_E/|r|)``, rad.
    moon_radius : float or array_like of shape (N,)
        Moon angular radius, rad.
    margin : float, optional
        Extra angle, rad (default 1e-3).

    Returns
    -------
    ndarray of bool, shape (N,) (or a 0-d array for (3,) inputs)
    """
    single = np.ndim(nadir_b) == 1 and np.ndim(moon_b) == 1
    n = as_unit_rows(nadir_b, "nadir_b")
    m = as_unit_rows(moon_b, "moon_b")
    if not math.isfinite(margin):
        raise ValueError(f"margin: must be finite, got {margin!r}")
    if single and np.ndim(rho) == 0 and np.ndim(moon_radius) == 0:  # per-step fast path (~5 µs)
        r0, a0 = float(rho), float(moon_radius)  # type: ignore[arg-type]
        if not (math.isfinite(r0) and math.isfinite(a0)):
            raise ValueError("rho, moon_radius: must be finite")
        (n0, n1, n2), (m0, m1, m2) = n[0].tolist(), m[0].tolist()
        c0, c1, c2 = n1 * m2 - n2 * m1, n2 * m0 - n0 * m2, n0 * m1 - n1 * m0
        d = math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), n0 * m0 + n1 * m1 + n2 * m2)
        return np.bool_(abs(d - r0) <= a0 + margin)
    N = max(n.shape[0], m.shape[0])
    if n.shape[0] not in (1, N) or m.shape[0] not in (1, N):
        raise ValueError(f"nadir_b, moon_b: lengths {n.shape[0]} and {m.shape[0]} do not broadcast")
    r = _angles(rho, "rho", N)
    a = _angles(moon_radius, "moon_radius", N)
    c = _cross_rows(n, m)
    delta = np.arctan2(np.sqrt(np.einsum("ni,ni->n", c, c)), np.einsum("ni,ni->n", *np.broadcast_arrays(n, m)))
    out = np.abs(delta - r) <= a + margin
    return out[0] if single else out


def earth_sensor_measurement(
    nadir_b: ArrayLike,
    moon_b: ArrayLike,
    moon_angular_radius_rad: ArrayLike,
    earth_angular_radius_rad: ArrayLike,
    boresight_b: ArrayLike = (0.0, 0.0, 1.0),
    fov_half_deg: float = 75.0,
    n_limb: int = 360,
    n_moon_min: int = 32,
    arc_weighted: bool = True,
) -> EarthSensorResult:
    """The IR earth sensor's measured nadir with the moon on (or off) the horizon (§5.2, Eq 5.10–5.12).

    See the module notes for the projection, the edge-point rules and the fit. Vectorised over N steps and over
    the edge points (arrays of N × (n_limb + n_moon) points); meant for the steps :func:`moon_near_limb` flags.

    Parameters
    ----------
    nadir_b : array_like of shape (3,) or (N, 3)
        True unit nadir, body frame SBC.
    moon_b : array_like of shape (3,) or (N, 3)
        Unit direction spacecraft → moon, body frame.
    moon_angular_radius_rad : float or array_like of shape (N,)
        Moon angular radius α (rad), ≥ 0.
    earth_angular_radius_rad : float or array_like of shape (N,)
        Earth angular radius ρ = asin(R_E/|r|) (rad), in (0, π/2).
    boresight_b : array_like of shape (3,), optional
        Sensor boresight, body frame (default +z).
    fov_half_deg : float, optional
        Field-of-view half-angle, deg (default 75).
    n_limb : int, optional
        Number of limb points (default 360).
    n_moon_min : int, optional
        Minimum number of moon-edge points (default 32).
    arc_weighted : bool, optional
        Weight points by their arc length in the image (default) or equally (thesis Eq 5.12).

    Returns
    -------
    EarthSensorResult
        ``nadir_b`` (N, 3) unit, ``active`` (N,) bool, ``n_points`` (N,) int, ``valid`` (N,) bool; for (3,)
        inputs ``nadir_b`` is (3,) and the others are 0-d.
    """
    single = np.ndim(nadir_b) == 1 and np.ndim(moon_b) == 1
    n = as_unit_rows(nadir_b, "nadir_b")
    m = as_unit_rows(moon_b, "moon_b")
    N = max(n.shape[0], m.shape[0])
    if n.shape[0] not in (1, N) or m.shape[0] not in (1, N):
        raise ValueError(f"nadir_b, moon_b: lengths {n.shape[0]} and {m.shape[0]} do not broadcast")
    n = np.ascontiguousarray(np.broadcast_to(n, (N, 3)))
    m = np.ascontiguousarray(np.broadcast_to(m, (N, 3)))
    alpha = _angles(moon_angular_radius_rad, "moon_angular_radius_rad", N)
    rho = _angles(earth_angular_radius_rad, "earth_angular_radius_rad", N)
    if np.any(alpha < 0.0) or np.any(alpha >= 0.5 * np.pi):
        raise ValueError("moon_angular_radius_rad: must be in [0, π/2)")
    if np.any(rho <= 0.0) or np.any(rho >= 0.5 * np.pi):
        raise ValueError("earth_angular_radius_rad: must be in (0, π/2)")
    b = as_unit_rows(boresight_b, "boresight_b")[0]
    if not (math.isfinite(fov_half_deg) and 0.0 < fov_half_deg <= 180.0):
        raise ValueError(f"fov_half_deg: must be in (0, 180], got {fov_half_deg!r}")
    if int(n_limb) != n_limb or n_limb < 3:
        raise ValueError(f"n_limb: must be an integer >= 3, got {n_limb!r}")
    if int(n_moon_min) != n_moon_min or n_moon_min < 3:
        raise ValueError(f"n_moon_min: must be an integer >= 3, got {n_moon_min!r}")
    cos_fov = math.cos(math.radians(fov_half_deg))
    e1, e2 = _tangent_basis(n)

    # limb: the tangent cone at ρ; image circle of radius tan ρ
    L = _small_circle(n, rho, int(n_limb))  # (N, K, 3)
    phi = 2.0 * np.pi * np.arange(int(n_limb)) / int(n_limb)
    tr = np.tan(rho)[:, None]
    lx, ly = tr * np.cos(phi), tr * np.sin(phi)
    l_fov = np.einsum("nki,i->nk", L, b) > cos_fov
    in_moon = np.einsum("nki,ni->nk", L, m) > np.cos(alpha)[:, None]
    l_keep = l_fov & ~in_moon
    removed = np.any(l_fov & in_moon, axis=-1)

    # moon edge, merged into the earth blob when the discs overlap
    n_moon = max(int(n_moon_min), math.ceil(int(n_limb) * float(np.max(alpha / rho))))
    Mdir = _small_circle(m, alpha, n_moon)  # (N, J, 3)
    mn = np.einsum("nji,ni->nj", Mdir, n)
    front = mn > 1e-9
    safe = np.where(front, mn, 1.0)
    mx = np.einsum("nji,ni->nj", Mdir, e1) / safe
    my = np.einsum("nji,ni->nj", Mdir, e2) / safe
    cdelta = np.clip(np.einsum("ni,ni->n", n, m), -1.0, 1.0)
    overlap = np.arccos(cdelta) < rho + alpha
    m_keep = (overlap[:, None] & front & (np.einsum("nji,i->nj", Mdir, b) > cos_fov)
              & (mn < np.cos(rho)[:, None]))
    added = np.any(m_keep, axis=-1)

    x = np.concatenate([lx, np.where(front, mx, 0.0)], axis=-1)
    y = np.concatenate([ly, np.where(front, my, 0.0)], axis=-1)
    if arc_weighted:
        wl = np.broadcast_to(2.0 * np.pi * tr / int(n_limb), lx.shape)
        wm = _arc_weights(np.where(front, mx, 0.0), np.where(front, my, 0.0))
        w = np.concatenate([np.where(l_keep, wl, 0.0), np.where(m_keep, wm, 0.0)], axis=-1)
    else:
        w = np.concatenate([l_keep, m_keep], axis=-1).astype(np.float64)
    xc, yc, _, ok = _fit_circles(x, y, w)
    meas = n + xc[:, None] * e1 + yc[:, None] * e2
    meas /= np.sqrt(np.einsum("ni,ni->n", meas, meas))[:, None]
    meas = np.where(ok[:, None], meas, n)
    active = removed | added
    count = np.count_nonzero(w > 0.0, axis=-1)
    if single:
        return EarthSensorResult(meas[0], active[0], count[0], ok[0])
    return EarthSensorResult(meas, active, count, ok)
