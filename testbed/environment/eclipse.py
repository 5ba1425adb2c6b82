"""Earth shadow: the line-of-sight (sun-centre) test and the conical umbra/penumbra model.

* :func:`sun_centre_hidden` — the thesis's eclipse definition (§3.2.2) in its corrected form (SCENARIO.md,
  errata): the satellite is in eclipse when the segment from it to the **centre** of the sun passes through
  a spherical Earth of radius R_E = 6378.137 km. (The thesis printed θ_E = sin(R_E/|r|) and compared a dot
  product with an angle; the segment test is the geometry it describes.) Checked against skyfield's
  ``is_sunlit`` (DE421), which makes the same test.
* :func:`sunlit_fraction` — the conical shadow model of Montenbruck & Gill (2000), *Satellite Orbits*,
  §3.4.2 (Eq 3.85–3.87): the fraction ν ∈ [0, 1] of the solar disc visible from the satellite, from the
  apparent radii of the sun ``a = asin(R_S/|s|)`` and the Earth ``b = asin(R_E/|r|)`` and their apparent
  separation ``c = acos(−r·s/(|r||s|))`` (``s`` satellite → sun): ν = 1 if ``c ≥ a + b``, 0 if
  ``c ≤ b − a`` (umbra), ``1 − b²/a²`` in the annular case ``c ≤ a − b``, otherwise
  ``1 − A/(π a²)`` with the overlap area ``A = a² acos(x/a) + b² acos((c − x)/b) − c y``,
  ``x = (c² + a² − b²)/(2c)``, ``y = √(a² − x²)``. Both bodies are spheres; refraction and the atmosphere
  are neglected.

All functions are vectorised over the leading dimension (N,).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["R_EARTH_M", "R_SUN_M", "sun_centre_hidden", "sunlit_fraction"]

#: Earth radius for the shadow (WGS-84 equatorial), m.
R_EARTH_M = 6_378_137.0
#: Solar radius (IAU 2015 nominal), m.
R_SUN_M = 695_700_000.0


def _dot(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.einsum("...i,...i->...", a, b)


def sun_centre_hidden(r_sat_m: ArrayLike, r_sun_m: ArrayLike, r_earth_m: float = R_EARTH_M) -> BoolArray:
    """True where the segment satellite → sun centre intersects the Earth sphere (eclipse).

    Parameters
    ----------
    r_sat_m : array_like of shape (N, 3)
        Geocentric satellite position, m (any frame, the same as ``r_sun_m``).
    r_sun_m : array_like of shape (N, 3) or (3,)
        Geocentric sun position, m.
    r_earth_m : float
        Radius of the shadowing sphere, m.

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    r = np.asarray(r_sat_m, dtype=np.float64)
    s = np.asarray(r_sun_m, dtype=np.float64) - r  # satellite -> sun
    # closest point of the segment r + t s, t in [0, 1], to the Earth's centre
    t = np.clip(-_dot(r, s) / _dot(s, s), 0.0, 1.0)
    p = r + t[..., None] * s
    return _dot(p, p) < r_earth_m * r_earth_m


def sunlit_fraction(
    r_sat_m: ArrayLike, r_sun_m: ArrayLike, r_earth_m: float = R_EARTH_M, r_sun_radius_m: float = R_SUN_M
) -> FloatArray:
    """Visible fraction of the solar disc, conical umbra/penumbra model (Montenbruck & Gill 2000, §3.4.2).

    Parameters
    ----------
    r_sat_m : array_like of shape (N, 3)
        Geocentric satellite position, m.
    r_sun_m : array_like of shape (N, 3) or (3,)
        Geocentric sun position, m (same frame).
    r_earth_m, r_sun_radius_m : float
        Radii of the occulting Earth and of the sun, m.

    Returns
    -------
    ndarray of shape (N,)
        ν ∈ [0, 1]: 1 in full sunlight, 0 in the umbra.
    """
    r = np.asarray(r_sat_m, dtype=np.float64)
    s = np.asarray(r_sun_m, dtype=np.float64) - r
    rn = np.sqrt(_dot(r, r))
    sn = np.sqrt(_dot(s, s))
    a = np.arcsin(np.minimum(r_sun_radius_m / sn, 1.0))
    b = np.arcsin(np.minimum(r_earth_m / rn, 1.0))
    c = np.arccos(np.clip(-_dot(r, s) / (rn * sn), -1.0, 1.0))
    nu = np.ones_like(c)
    partial = (c < a + b) & (c > np.abs(a - b))
    if np.any(partial):
        ap, bp, cp = a[partial], b[partial], c[partial]
        x = (cp * cp + ap * ap - bp * bp) / (2.0 * cp)
        y = np.sqrt(np.maximum(ap * ap - x * x, 0.0))
        area = (
            ap * ap * np.arccos(np.clip(x / ap, -1.0, 1.0))
            + bp * bp * np.arccos(np.clip((cp - x) / bp, -1.0, 1.0))
            - cp * y
        )
        nu[partial] = 1.0 - area / (np.pi * ap * ap)
    inner = c <= np.abs(a - b)
    nu[inner & (b >= a)] = 0.0  # umbra: the Earth covers the whole disc
    annular = inner & (b < a)
    nu[annular] = 1.0 - (b[annular] / a[annular]) ** 2
    return np.clip(nu, 0.0, 1.0)
