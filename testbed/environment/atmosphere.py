"""Exponential atmosphere (thesis Eq 3.19; Vallado 2013, Table 8-4).

``ρ = ρ0 exp(−(h − h0)/H)`` with the base altitude h0, nominal density ρ0 and scale height H of the band
``h0 ≤ h < h0,next`` of Vallado's table (CIRA-72 based, 0 km to 1000 km; the last band extends above
1000 km). The altitude is ``h = |r| − R_E`` over a **spherical** Earth of radius R_E = 6378.137 km (the
thesis's choice; over the ellipsoid the altitude of a 97°-inclined orbit varies by up to 21 km more, which
changes ρ by up to ~40 % at 500 km — well inside the factor-of-several uncertainty of the model itself,
which ignores solar and geomagnetic activity).

The table is piecewise but each band's H is fitted to the next band's ρ0, so the density is continuous at
the band edges to within the 4-significant-figure rounding of ρ0: ≤ 0.02 % at every edge except 25 km
(0.14 %, where the 0–25 km band's H is not fitted to 25 km), measured in
``tests/test_environment_atmosphere.py``. Halving the density in eclipse (thesis §3.3) is applied by
:func:`testbed.environment.precompute`, not here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["ATMOSPHERE_TABLE", "R_EARTH_M", "altitude_m", "density_kg_m3"]

#: Spherical Earth radius for the altitude, m.
R_EARTH_M = 6_378_137.0

#: Vallado (2013) Table 8-4: (base altitude h0 km, nominal density ρ0 kg/m³, scale height H km).
ATMOSPHERE_TABLE: tuple[tuple[float, float, float], ...] = (
    (0.0, 1.225, 7.249),
    (25.0, 3.899e-2, 6.349),
    (30.0, 1.774e-2, 6.682),
    (40.0, 3.972e-3, 7.554),
    (50.0, 1.057e-3, 8.382),
    (60.0, 3.206e-4, 7.714),
    (70.0, 8.770e-5, 6.549),
    (80.0, 1.905e-5, 5.799),
    (90.0, 3.396e-6, 5.382),
    (100.0, 5.297e-7, 5.877),
    (110.0, 9.661e-8, 7.263),
    (120.0, 2.438e-8, 9.473),
    (130.0, 8.484e-9, 12.636),
    (140.0, 3.845e-9, 16.149),
    (150.0, 2.070e-9, 22.523),
    (180.0, 5.464e-10, 29.740),
    (200.0, 2.789e-10, 37.105),
    (250.0, 7.248e-11, 45.546),
    (300.0, 2.418e-11, 53.628),
    (350.0, 9.518e-12, 53.298),
    (400.0, 3.725e-12, 58.515),
    (450.0, 1.585e-12, 60.828),
    (500.0, 6.967e-13, 63.822),
    (600.0, 1.454e-13, 71.835),
    (700.0, 3.614e-14, 88.667),
    (800.0, 1.170e-14, 124.64),
    (900.0, 5.245e-15, 181.05),
    (1000.0, 3.019e-15, 268.00),
)

_H0_M = np.array([row[0] for row in ATMOSPHERE_TABLE]) * 1e3
_RHO0 = np.array([row[1] for row in ATMOSPHERE_TABLE])
_H_M = np.array([row[2] for row in ATMOSPHERE_TABLE]) * 1e3


def altitude_m(r_m: ArrayLike, r_earth_m: float = R_EARTH_M) -> FloatArray:
    """Altitude over a spherical Earth, ``|r| − R_E`` (m); ``r_m`` has shape (N, 3), the result (N,)."""
    r = np.asarray(r_m, dtype=np.float64)
    return np.sqrt(np.einsum("...i,...i->...", r, r)) - r_earth_m


def density_kg_m3(h_m: ArrayLike) -> FloatArray:
    """Exponential-atmosphere density at altitude(s) ``h_m`` (m), kg/m³, same shape as ``h_m``.

    Raises
    ------
    ValueError
        If an altitude is negative or not finite (names the first one).
    """
    h = np.asarray(h_m, dtype=np.float64)
    bad = ~np.isfinite(h) | (h < 0.0)
    if np.any(bad):
        k = int(np.flatnonzero(bad.ravel())[0])
        raise ValueError(
            f"atmosphere.altitude_m: must be finite and >= 0 (model valid 0-1000+ km), "
            f"got {h.ravel()[k]!r} at index {k}"
        )
    i = np.searchsorted(_H0_M, h, side="right") - 1
    return _RHO0[i] * np.exp(-(h - _H0_M[i]) / _H_M[i])
