"""Low-precision moon position (Vallado 2013, *Fundamentals of Astrodynamics and Applications*, Algorithm 31).

Geocentric moon vector in the of-date equatorial frame (mean equator and equinox of date), the frame the
project treats as EIC. Vallado quotes 0.3° in ecliptic longitude and 0.2° in latitude. Against skyfield +
DE421 (apparent, true equator and equinox of date) the direction error depends on the year: at most 0.31°
over the year from 2020-03-16 (the DESIGN.md measurement, tolerance 0.35°), 0.36° over the thesis preset's
year from 2017-06-20, 0.38° at worst over 2000–2030 (``tests/test_environment_sun_moon.py``).
The UTC Julian date is used for T_TDB (TDB − UTC ≈ 69 s, ≈ 0.01° of lunar motion).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from testbed.environment.sun import JD_J2000

FloatArray = NDArray[np.float64]

__all__ = ["R_EARTH_MOON_M", "moon_position_eic"]

#: Earth radius used by Algorithm 31 to turn the horizontal parallax into a distance (WGS-84 a), m.
R_EARTH_MOON_M = 6_378_137.0


def moon_position_eic(jd: ArrayLike, fr: ArrayLike = 0.0) -> FloatArray:
    """Geocentric moon position in the of-date (EIC) frame, Vallado Algorithm 31.

    Ecliptic longitude ``λ = 218.32° + 481267.8813 T + 6.29 sin(134.9 + 477198.85 T)
    − 1.27 sin(259.2 − 413335.38 T) + 0.66 sin(235.7 + 890534.23 T) + 0.21 sin(269.9 + 954397.70 T)
    − 0.19 sin(357.5 + 35999.05 T) − 0.11 sin(186.6 + 966404.05 T)``; latitude
    ``φ = 5.13 sin(93.3 + 483202.03 T) + 0.28 sin(228.2 + 960400.87 T) − 0.28 sin(318.3 + 6003.18 T)
    − 0.17 sin(217.6 − 407332.20 T)``; horizontal parallax ``℘ = 0.9508 + 0.0518 cos(134.9 + 477198.85 T)
    + 0.0095 cos(259.2 − 413335.38 T) + 0.0078 cos(235.7 + 890534.23 T) + 0.0028 cos(269.9 + 954397.70 T)``
    (all degrees); distance ``R_E / sin ℘``; obliquity ``ε = 23.439291° − 0.0130042° T``;
    ``r = d [cos φ cos λ, cos ε cos φ sin λ − sin ε sin φ, sin ε cos φ sin λ + cos ε sin φ]``.

    Parameters
    ----------
    jd, fr : array_like of shape (N,) (or scalars, broadcast together)
        UTC Julian date as whole part plus fraction.

    Returns
    -------
    ndarray of shape (N, 3)
        Moon position, m, EIC (of-date) frame; shape (3,) for scalar input.
    """
    jd = np.asarray(jd, dtype=np.float64)
    fr = np.asarray(fr, dtype=np.float64)
    t = ((jd - JD_J2000) + fr) / 36525.0
    deg = np.pi / 180.0
    a1 = (134.9 + 477198.85 * t) * deg
    a2 = (259.2 - 413335.38 * t) * deg
    a3 = (235.7 + 890534.23 * t) * deg
    a4 = (269.9 + 954397.70 * t) * deg
    lam = (
        218.32
        + 481267.8813 * t
        + 6.29 * np.sin(a1)
        - 1.27 * np.sin(a2)
        + 0.66 * np.sin(a3)
        + 0.21 * np.sin(a4)
        - 0.19 * np.sin((357.5 + 35999.05 * t) * deg)
        - 0.11 * np.sin((186.6 + 966404.05 * t) * deg)
    ) * deg
    phi = (
        5.13 * np.sin((93.3 + 483202.03 * t) * deg)
        + 0.28 * np.sin((228.2 + 960400.87 * t) * deg)
        - 0.28 * np.sin((318.3 + 6003.18 * t) * deg)
        - 0.17 * np.sin((217.6 - 407332.20 * t) * deg)
    ) * deg
    parallax = (0.9508 + 0.0518 * np.cos(a1) + 0.0095 * np.cos(a2) + 0.0078 * np.cos(a3) + 0.0028 * np.cos(a4)) * deg
    eps = (23.439291 - 0.0130042 * t) * deg
    d = R_EARTH_MOON_M / np.sin(parallax)
    cl, sl = np.cos(lam), np.sin(lam)
    cp, sp = np.cos(phi), np.sin(phi)
    ce, se = np.cos(eps), np.sin(eps)
    return np.stack([d * cp * cl, d * (ce * cp * sl - se * sp), d * (se * cp * sl + ce * sp)], axis=-1)
