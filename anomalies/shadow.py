"""Shadow of the spacecraft body on its solar panels (thesis Fig. 5.12) and body line-of-sight tests.

Geometry (body frame SBC, metres): the body is the box ``|x| ≤ Lx/2, |y| ≤ Ly/2, |z| ≤ Lz/2`` centred
at the origin (``body_size_m = (Lx, Ly, Lz)``); a panel is the rectangle of a
:class:`~testbed.scenario.PanelConfig` with in-plane axes ``u = u_axis_b`` (side ``size_m[0]``) and
``w = n × u`` (side ``size_m[1]``), ``n`` the outward normal of its active (cell) face. Sun directions
``sun_b`` are unit vectors from the spacecraft **to** the sun; the light travels along ``−sun_b``.

Method of :func:`panel_lit_fraction` (exact): a panel point ``P`` is shadowed when the ray ``P + t s``
(``t > 0``) hits the body. The shadow is therefore the parallel projection, along ``s`` onto the panel
plane, of the part of the box on the active side of that plane (the box clipped by the half-space
``(X − c)·n ≥ 0``: a body straddling the panel plane is handled, and a panel cutting through the body
is shadowed where it lies inside it). For a convex body that projection is the interior-disjoint union
of the projections of its sun-facing ("front") faces, so the shadowed area is the sum, over the at most
three front faces, of

    area( clip_to_rectangle( project_along_s( clip_to_half_space(face) ) ) )

by Sutherland–Hodgman clipping and the shoelace formula. When the whole box lies on the active side of
the panel plane (the preset) this equals "project the box's 8 corners along ``s``, take the convex
hull, intersect it with the panel rectangle", the reference the tests use besides an independent
ray-sampling oracle.

The kernels are compiled with numba (``cache=True``) and loop over time (``kernel.py_func`` is the same
code in pure Python). Cost on the project machine: ≤ 1 µs per step and panel for N = 5671 steps, ~5 µs
for one step (mostly argument checking).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from testbed.scenario import PanelConfig

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "as_points",
    "as_unit_rows",
    "body_blocks_ray",
    "body_half_sizes",
    "half_sizes",
    "panel_arrays",
    "panel_frame",
    "panel_lit_fraction",
]

#: Relative length tolerance (× the body's largest size) for "on the surface" decisions: rounding at a face
#: (1e-16 relative) must never turn an outward ray from a surface point into a blocked one.
REL_TOL = 1e-12


# --------------------------------------------------------------------------------------------- input checks
def as_unit_rows(v: ArrayLike, name: str) -> FloatArray:
    """Validate and normalise direction(s) ``v`` of shape (3,) or (N, 3) to unit rows, shape (N, 3).

    Raises
    ------
    ValueError
        Naming ``name`` when the shape is wrong or a vector is zero or non-finite.
    """
    a = np.asarray(v, dtype=np.float64)
    if a.shape == (3,) or a.shape == (1, 3):  # fast path for per-step calls (~2 µs instead of ~20 µs)
        x, y, z = a.reshape(3).tolist()
        nrm = math.sqrt(x * x + y * y + z * z)
        if not math.isfinite(nrm):
            raise ValueError(f"{name}: contains non-finite values")
        if nrm == 0.0:
            raise ValueError(f"{name}: contains a zero vector (a direction is needed)")
        return np.array([[x / nrm, y / nrm, z / nrm]])
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (3,) or (N, 3), got {np.shape(v)}")
    n = np.sqrt(np.einsum("ij,ij->i", a, a))
    if not np.all(np.isfinite(n)):
        raise ValueError(f"{name}: contains non-finite values")
    if np.any(n == 0.0):
        raise ValueError(f"{name}: contains a zero vector (a direction is needed)")
    return a / n[:, None]


def as_points(p: ArrayLike, name: str) -> FloatArray:
    """Validate finite point(s) of shape (3,) or (N, 3); returns an array of shape (N, 3) (m)."""
    a = np.asarray(p, dtype=np.float64)
    if a.shape == (3,):  # fast path for per-step calls
        x, y, z = a.tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError(f"{name}: contains non-finite values")
        return np.array([[x, y, z]])
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (3,) or (N, 3), got {np.shape(p)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def body_half_sizes(body_size_m: ArrayLike) -> FloatArray:
    """Half sizes, shape (3,), of the box body from its full sizes ``body_size_m`` (m); raises on bad input."""
    return half_sizes(body_size_m).copy()


@functools.lru_cache(maxsize=64)
def _half_sizes_cached(key: tuple[float, ...]) -> FloatArray:
    b = np.asarray(key, dtype=np.float64)
    if b.shape != (3,) or not np.all(np.isfinite(b)) or np.any(b <= 0.0):
        raise ValueError(f"body_size_m: expected 3 finite positive sizes (m), got {key!r}")
    return 0.5 * b


def half_sizes(body_size_m: ArrayLike) -> FloatArray:
    """Like :func:`body_half_sizes` but returns a shared cached array (internal; do not modify it)."""
    try:
        key = tuple(float(x) for x in body_size_m)  # type: ignore[union-attr]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"body_size_m: expected 3 finite positive sizes (m), got {body_size_m!r}") from exc
    return _half_sizes_cached(key)


@functools.lru_cache(maxsize=256)
def panel_frame(panel: PanelConfig) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float, float]:
    """Centre ``c`` (m), unit normal ``n`` of the active face, in-plane unit axes ``u`` and ``w = n × u``.

    Returns
    -------
    c, n, u, w : ndarray of shape (3,), body frame
    a, b : float
        Side lengths (m) along ``u`` and ``w``.

    The result is cached per (frozen, hashable) panel: treat the arrays as read-only.
    """
    c = np.asarray(panel.center_m, dtype=np.float64)
    n = np.asarray(panel.normal_b, dtype=np.float64)
    n = n / math.sqrt(n @ n)
    u = np.asarray(panel.u_axis_b, dtype=np.float64)
    u = u - (u @ n) * n
    u = u / math.sqrt(u @ u)
    w = np.array([n[1] * u[2] - n[2] * u[1], n[2] * u[0] - n[0] * u[2], n[0] * u[1] - n[1] * u[0]])
    return c, n, u, w, float(panel.size_m[0]), float(panel.size_m[1])


@functools.lru_cache(maxsize=64)
def panel_arrays(panels: tuple[PanelConfig, ...]) -> tuple[FloatArray, ...]:
    """Stacked panel frames for the kernels: centres, normals, u and w axes (P, 3) and half sides (P, 2).

    Cached per tuple of panels: treat the arrays as read-only.
    """
    frames = [panel_frame(p) for p in panels]
    C = np.array([f[0] for f in frames]).reshape(-1, 3)
    Nn = np.array([f[1] for f in frames]).reshape(-1, 3)
    U = np.array([f[2] for f in frames]).reshape(-1, 3)
    W = np.array([f[3] for f in frames]).reshape(-1, 3)
    half = np.array([[0.5 * f[4], 0.5 * f[5]] for f in frames]).reshape(-1, 2)
    return C, Nn, U, W, half


# --------------------------------------------------------------------------------------------- ray vs box
@njit(cache=True)
def ray_blocked(px: float, py: float, pz: float, dx: float, dy: float, dz: float,
                h: np.ndarray, t_max: float, tol: float) -> bool:
    """Scalar slab test (numba): does ``p + t d``, ``0 < t < t_max``, run > ``tol`` inside the open box ``h``?"""
    t_near = 0.0
    t_far = t_max
    p = (px, py, pz)
    d = (dx, dy, dz)
    for k in range(3):
        if d[k] == 0.0:
            if abs(p[k]) >= h[k] - tol:  # in (or outside) a face plane: never inside the open slab
                return False
        else:
            t1 = (-h[k] - p[k]) / d[k]
            t2 = (h[k] - p[k]) / d[k]
            if t1 > t2:
                t1, t2 = t2, t1
            t_near = max(t_near, t1)
            t_far = min(t_far, t2)
    return t_far - t_near > tol


@njit(cache=True)
def _blocks_kernel(p: np.ndarray, d: np.ndarray, h: np.ndarray, t_max: np.ndarray, tol: float,
                   out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        out[i] = ray_blocked(p[i, 0], p[i, 1], p[i, 2], d[i, 0], d[i, 1], d[i, 2], h, t_max[i], tol)


def body_blocks_ray(
    point_m: ArrayLike,
    dir_b: ArrayLike,
    body_size_m: ArrayLike,
    max_distance_m: ArrayLike | None = None,
) -> BoolArray:
    """Does the ray ``point + t·dir`` (``0 < t < max_distance``) pass through the body's interior?

    Slab test against the *open* box ``|x_k| < L_k/2``: a ray that only touches the surface (starts on a face
    and leaves outward, or runs along a face) is not blocked, so points on the surface never self-block for
    outward rays. A ray counts as blocked when its path inside the box is longer than ``1e-12 × max(L)``.
    Points strictly inside the body block every ray.

    Parameters
    ----------
    point_m : array_like of shape (3,) or (N, 3)
        Ray origin(s), body frame SBC, m.
    dir_b : array_like of shape (3,) or (N, 3)
        Ray direction(s), body frame (normalised here).
    body_size_m : array_like of shape (3,)
        Box sizes ``(Lx, Ly, Lz)`` (m), centred at the origin.
    max_distance_m : float or array_like of shape (N,), optional
        Only the first ``max_distance_m`` metres of the ray count (a segment); default: the whole ray.

    Returns
    -------
    ndarray of bool, shape (N,)
        N is the broadcast length of ``point_m`` and ``dir_b``.
    """
    p = as_points(point_m, "point_m")
    d = as_unit_rows(dir_b, "dir_b")
    h = half_sizes(body_size_m)
    p, d = np.broadcast_arrays(p, d)
    if max_distance_m is None:
        t_max = np.full(p.shape[0], np.inf)
    else:
        t_max = np.broadcast_to(np.asarray(max_distance_m, dtype=np.float64), (p.shape[0],))
        if np.any(np.isnan(t_max)):
            raise ValueError("max_distance_m: contains NaN")
    out = np.empty(p.shape[0], dtype=np.bool_)
    _blocks_kernel(np.ascontiguousarray(p), np.ascontiguousarray(d), h, np.ascontiguousarray(t_max),
                   REL_TOL * 2.0 * float(h.max()), out)
    return out


# --------------------------------------------------------------------------------------------- shadow
@njit(cache=True)
def _clip_halfplane(xs: np.ndarray, ys: np.ndarray, m: int, ax: float, ay: float, off: float,
                    ox: np.ndarray, oy: np.ndarray) -> int:
    """Sutherland–Hodgman: keep the part of polygon (xs, ys)[:m] with ``ax x + ay y ≤ off``; returns count."""
    k = 0
    if m == 0:
        return 0
    sx, sy = xs[m - 1], ys[m - 1]
    fs = ax * sx + ay * sy - off
    for i in range(m):
        ex, ey = xs[i], ys[i]
        fe = ax * ex + ay * ey - off
        if fe <= 0.0:
            if fs > 0.0:
                t = fs / (fs - fe)
                ox[k] = sx + t * (ex - sx)
                oy[k] = sy + t * (ey - sy)
                k += 1
            ox[k] = ex
            oy[k] = ey
            k += 1
        elif fs <= 0.0:
            t = fs / (fs - fe)
            ox[k] = sx + t * (ex - sx)
            oy[k] = sy + t * (ey - sy)
            k += 1
        sx, sy, fs = ex, ey, fe
    return k


@njit(cache=True)
def _rect_overlap_area(xs: np.ndarray, ys: np.ndarray, m: int, ha: float, hb: float,
                       bx: np.ndarray, by: np.ndarray) -> float:
    """Area of polygon (xs, ys)[:m] ∩ rectangle ``|x| ≤ ha, |y| ≤ hb`` (any orientation); uses buffers bx, by."""
    m = _clip_halfplane(xs, ys, m, 1.0, 0.0, ha, bx, by)
    m = _clip_halfplane(bx, by, m, -1.0, 0.0, ha, xs, ys)
    m = _clip_halfplane(xs, ys, m, 0.0, 1.0, hb, bx, by)
    m = _clip_halfplane(bx, by, m, 0.0, -1.0, hb, xs, ys)
    area = 0.0
    for i in range(m):
        j = (i + 1) % m
        area += xs[i] * ys[j] - xs[j] * ys[i]
    return abs(0.5 * area)


@njit(cache=True)
def shadowed_area_one(s: np.ndarray, c: np.ndarray, n: np.ndarray, u: np.ndarray, w: np.ndarray,
                      a: float, b: float, h: np.ndarray) -> float:
    """Area (m²) of the panel shadowed by the box for one sun direction ``s`` (3,) with ``s·n > 0`` (numba)."""
    sn = s[0] * n[0] + s[1] * n[1] + s[2] * n[2]
    su = s[0] * u[0] + s[1] * u[1] + s[2] * u[2]
    sw = s[0] * w[0] + s[1] * w[1] + s[2] * w[2]
    corner = np.empty((4, 3))
    hgt = np.empty(4)
    xs = np.empty(16)
    ys = np.empty(16)
    bx = np.empty(16)
    by = np.empty(16)
    signs_i = (1.0, -1.0, -1.0, 1.0)
    signs_j = (1.0, 1.0, -1.0, -1.0)
    total = 0.0
    for k in range(3):
        if s[k] == 0.0:
            continue  # both faces normal to axis k are edge-on to the sun: no front face
        i = (k + 1) % 3
        j = (k + 2) % 3
        sgn = 1.0 if s[k] > 0.0 else -1.0
        for q in range(4):
            corner[q, k] = sgn * h[k]
            corner[q, i] = signs_i[q] * h[i]
            corner[q, j] = signs_j[q] * h[j]
            hgt[q] = (corner[q, 0] - c[0]) * n[0] + (corner[q, 1] - c[1]) * n[1] + (corner[q, 2] - c[2]) * n[2]
        # clip the face to the active side (hgt >= 0), projecting each kept vertex along s onto the plane
        m = 0
        for q in range(4):
            p = (q + 3) % 4
            hs, he = hgt[p], hgt[q]
            if (hs >= 0.0) != (he >= 0.0):
                t = hs / (hs - he)
                X0 = corner[p, 0] + t * (corner[q, 0] - corner[p, 0])
                X1 = corner[p, 1] + t * (corner[q, 1] - corner[p, 1])
                X2 = corner[p, 2] + t * (corner[q, 2] - corner[p, 2])
                r0, r1, r2 = X0 - c[0], X1 - c[1], X2 - c[2]
                xs[m] = r0 * u[0] + r1 * u[1] + r2 * u[2]  # on the plane: no projection shift
                ys[m] = r0 * w[0] + r1 * w[1] + r2 * w[2]
                m += 1
            if he >= 0.0:
                r0, r1, r2 = corner[q, 0] - c[0], corner[q, 1] - c[1], corner[q, 2] - c[2]
                kk = he / sn
                xs[m] = r0 * u[0] + r1 * u[1] + r2 * u[2] - kk * su
                ys[m] = r0 * w[0] + r1 * w[1] + r2 * w[2] - kk * sw
                m += 1
        if m >= 3:
            total += _rect_overlap_area(xs, ys, m, 0.5 * a, 0.5 * b, bx, by)
    return total


@njit(cache=True)
def _lit_kernel(s: np.ndarray, c: np.ndarray, n: np.ndarray, u: np.ndarray, w: np.ndarray,
                a: float, b: float, h: np.ndarray, out: np.ndarray) -> None:
    for i in range(s.shape[0]):
        si = s[i]
        if si[0] * n[0] + si[1] * n[1] + si[2] * n[2] <= 0.0:
            out[i] = 0.0
        else:
            f = 1.0 - shadowed_area_one(si, c, n, u, w, a, b, h) / (a * b)
            out[i] = min(1.0, max(0.0, f))


def panel_lit_fraction(sun_b: ArrayLike, panel: PanelConfig, body_size_m: ArrayLike) -> FloatArray:
    """Fraction of the panel's active face that the sun illuminates, after the body's shadow (Fig. 5.12).

    0 when the sun is behind or in the plane of the active face (``s·n ≤ 0``); otherwise
    ``1 − A_shadow/A_panel`` with the exact shadow of the box body (module notes). The panel is a thin plate;
    eclipse is not applied here (the caller multiplies by the eclipse or penumbra factor). This is the area
    ratio ``A_illuminated/A_total`` of Eq 5.14 (printed upside down in the thesis).

    Parameters
    ----------
    sun_b : array_like of shape (3,) or (N, 3)
        Sun direction(s) from the spacecraft to the sun, body frame SBC (normalised here).
    panel : PanelConfig
        The panel (centre, active-face normal, in-plane axis, sizes; body frame, m).
    body_size_m : array_like of shape (3,)
        Box body sizes (m), centred at the origin.

    Returns
    -------
    ndarray of shape (N,)
        Lit fraction in [0, 1] (dimensionless).
    """
    s = np.ascontiguousarray(as_unit_rows(sun_b, "sun_b"))
    h = half_sizes(body_size_m)
    c, n, u, w, a, b = panel_frame(panel)
    out = np.empty(s.shape[0])
    _lit_kernel(s, c, n, u, w, a, b, h, out)
    return out
