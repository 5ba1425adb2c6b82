"""Low-precision sun position (thesis Eq 3.12–3.13; Vallado 2013, Algorithm 29).

The geocentric sun vector in the of-date equatorial frame (mean equator and mean equinox of date, obliquity
of date, no nutation): the frame the project treats as EIC (TEME, :mod:`testbed.frames`). The model is the
Astronomical Almanac's low-precision formula as given by Vallado; measured against skyfield + DE421 in the
true-of-date frame it is within 0.0099° over a year (``tests/test_environment_sun_moon.py``; DESIGN.md
tolerance 0.015°).

**Erratum of the thesis:** Eq 3.12 prints ``T_JC = (J_t − 2 452 545)/36 525``; J2000 is JD **2 451 545.0**
(the thesis text above the equation says so). The typo shifts the sun by 1000 days; this module uses the
correct constant (SCENARIO.md, "Orbit and time"). Eq 3.13 also prints the ``cos 2M`` distance coefficient as
0.00139589; Vallado (and the Astronomical Almanac, 0.00014) give 0.000139589, used here (it changes only the
distance, by < 0.13 %, never the direction).

Time scale: the model wants T_UT1 for the mean longitude and T_TDB for the mean anomaly; both are taken from
the UTC Julian date given (|UT1 − UTC| < 0.9 s, TDB − UTC ≈ 69 s, i.e. ≲ 0.001° of solar motion).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["AU_M", "JD_J2000", "sun_position_eic"]

#: Julian date of the J2000.0 epoch (2000-01-01 12:00 TT). The thesis's Eq 3.12 prints 2452545 (typo).
JD_J2000 = 2451545.0
#: Astronomical unit (IAU 2012), m.
AU_M = 149_597_870_700.0


def sun_position_eic(jd: ArrayLike, fr: ArrayLike = 0.0) -> FloatArray:
    """Geocentric sun position in the of-date (EIC) frame, thesis Eq 3.13.

    ``r_sun = r [cos λ_e, cos ε sin λ_e, sin ε sin λ_e]`` with
    ``M = 357.5277233° + 35999.05034 T``, ``λ_M = 280.4606184° + 36000.77005361 T``,
    ``λ_e = λ_M + 1.914666471° sin M + 0.019994643° sin 2M``, ``ε = 23.439291° − 0.0130042° T``,
    ``r = 1.000140612 − 0.016708617 cos M − 0.000139589 cos 2M`` AU,
    ``T = (JD − 2451545.0)/36525`` Julian centuries.

    Parameters
    ----------
    jd, fr : array_like of shape (N,) (or scalars, broadcast together)
        UTC Julian date as whole part plus fraction (``jd + fr``), kept apart to avoid float rounding.

    Returns
    -------
    ndarray of shape (N, 3)
        Sun position, m, EIC (of-date) frame; shape (3,) for scalar input.
    """
    jd = np.asarray(jd, dtype=np.float64)
    fr = np.asarray(fr, dtype=np.float64)
    t = ((jd - JD_J2000) + fr) / 36525.0
    deg = np.pi / 180.0
    mean_anom = (357.5277233 + 35999.05034 * t) * deg
    mean_lon = 280.4606184 + 36000.77005361 * t
    lam = (mean_lon + 1.914666471 * np.sin(mean_anom) + 0.019994643 * np.sin(2.0 * mean_anom)) * deg
    eps = (23.439291 - 0.0130042 * t) * deg
    r_au = 1.000140612 - 0.016708617 * np.cos(mean_anom) - 0.000139589 * np.cos(2.0 * mean_anom)
    r = r_au * AU_M
    cl = np.cos(lam)
    sl = np.sin(lam)
    return np.stack([r * cl, r * np.cos(eps) * sl, r * np.sin(eps) * sl], axis=-1)
