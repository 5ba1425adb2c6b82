"""Geomagnetic field: IGRF (current generation, IGRF-14) through ``ppigrf``, in EIC tesla.

Chain (thesis §3.2.3; Eq 3.3–3.5 for the Earth rotation):

1. EIC (TEME) → EFC by the Greenwich mean sidereal time (IAU-82, Vallado 2013 Eq 3-47, the formula of
   ``sgp4.propagation.gstime``, vectorised here), UT1 taken as UTC (|UT1 − UTC| < 0.9 s, ≤ 0.004° of
   Earth rotation); polar motion and the equation of the equinoxes are neglected (TEME's x axis is the
   mean-equinox direction, so GMST is the right angle for TEME → pseudo-Earth-fixed).
2. EFC Cartesian → geocentric spherical (r km, colatitude θ°, east longitude φ°).
3. **One** ``ppigrf.igrf_gc(r, θ, φ, date, max_degree=...)`` call for all positions (it re-reads its
   coefficient file on every call; runs longer than :data:`IGRF_CHUNK_SIZE` steps are split into chunks
   to bound memory): (B_r, B_θ, B_φ) in nT (up, south, east).
4. Back to EFC Cartesian, then EIC, in tesla.

The coefficients are evaluated at **one date per call**: :func:`testbed.environment.precompute` passes the
run's start date. The main field drifts by < 0.4 nT/day, i.e. < 1 nT over a 30-orbit (2-day) run, far below
the magnetometer noise (1e-2 of ~40 µT ≈ 400 nT).

Truncation: ``ppigrf.igrf_gc`` takes ``max_degree`` (1–13) and simply drops the terms of higher degree;
the truth uses the full degree 13, the onboard model degree 10 (thesis; SCENARIO.md: ~11 nT median,
~31 nT max difference in LEO).

Validity: the date must lie inside the coefficient file ppigrf ships (IGRF-14: 1900.0–2030.0, read from the
file itself); outside it :class:`FieldModelError` names the field (ppigrf itself only prints a warning).
Accuracy: within 1 nT of ``pyIGRF14`` (an independent port of the official synthesis code) at LEO points
(``tests/test_environment_magnetic.py``).
"""

from __future__ import annotations

import datetime as _dt
import functools
import math
from pathlib import Path

import numpy as np
import ppigrf
from numpy.typing import ArrayLike, NDArray

from testbed.frames import efc_dcm

FloatArray = NDArray[np.float64]

__all__ = [
    "FieldModelError",
    "check_igrf_date",
    "external_field_eic",
    "gmst_rad",
    "igrf_eic",
    "igrf_validity",
    "jd_to_datetime",
]

#: Positions per ``ppigrf.igrf_gc`` call: ppigrf holds several (n_positions × 208) float arrays at once
#: (~1.9 GB for 30 orbits in one call), so longer runs are split into chunks of this size (one orbit of
#: 5,671 steps is one call); each further chunk costs one more coefficient-file read (~30 ms).
IGRF_CHUNK_SIZE = 20_000
#: Colatitude is kept this far (deg) from the poles, where ppigrf divides B_φ by sin θ (≈ 1 cm at LEO).
POLE_GUARD_DEG = 1e-7
_JD_UNIX_EPOCH = 2440587.5  # 1970-01-01 00:00 UTC


class FieldModelError(ValueError):
    """The geomagnetic model cannot be evaluated (date outside its validity, bad degree); names the field."""


def gmst_rad(jd: ArrayLike, fr: ArrayLike = 0.0) -> FloatArray:
    """Greenwich mean sidereal time (IAU-82; Vallado 2013 Eq 3-47), rad in [0, 2π), shape of ``jd + fr``.

    Identical to ``sgp4.propagation.gstime(jd + fr)`` (which accepts scalars only); the Julian date is
    kept as whole part plus fraction. UT1 is taken as UTC.
    """
    jd = np.asarray(jd, dtype=np.float64)
    fr = np.asarray(fr, dtype=np.float64)
    tut1 = ((jd - 2451545.0) + fr) / 36525.0
    sec = (
        -6.2e-6 * tut1 * tut1 * tut1
        + 0.093104 * tut1 * tut1
        + (876600.0 * 3600.0 + 8640184.812866) * tut1
        + 67310.54841
    )
    return np.mod(sec * (np.pi / 180.0) / 240.0, 2.0 * np.pi)


def jd_to_datetime(jd: float, fr: float = 0.0) -> _dt.datetime:
    """UTC ``datetime`` (naive, microsecond resolution) of the Julian date ``jd + fr``."""
    days = (float(jd) - _JD_UNIX_EPOCH) + float(fr)
    return _dt.datetime(1970, 1, 1) + _dt.timedelta(days=days)


@functools.lru_cache(maxsize=4)
def _shc_header(path: str) -> tuple[int, float, float]:
    """(N_MAX, first year, last year) of a .shc coefficient file, read the way ppigrf reads it."""
    header = 2
    n_max = 0
    with open(path) as f:
        for line in f:
            if line.startswith("#"):
                continue
            if header == 2:
                n_max = int(line.split()[1])
                header = 1
                continue
            years = [float(x) for x in line.split()]
            return n_max, min(years), max(years)
    raise FieldModelError(f"magnetic: cannot read the IGRF coefficient file header of {path}")


def _year_to_datetime(year: float) -> _dt.datetime:
    y = math.floor(year)
    start = _dt.datetime(y, 1, 1)
    return start + (_dt.datetime(y + 1, 1, 1) - start) * (year - y)


def igrf_validity(coeff_fn: str | None = None) -> tuple[_dt.datetime, _dt.datetime]:
    """First and last date covered by the coefficient file ppigrf uses (IGRF-14: 1900-01-01, 2030-01-01)."""
    _, y0, y1 = _shc_header(str(coeff_fn or ppigrf.ppigrf.shc_fn))
    return _year_to_datetime(y0), _year_to_datetime(y1)


def check_igrf_date(date: _dt.datetime, name: str = "magnetic.date", coeff_fn: str | None = None) -> None:
    """Raise :class:`FieldModelError` naming ``name`` if ``date`` is outside the IGRF model's validity."""
    lo, hi = igrf_validity(coeff_fn)
    if not lo <= date <= hi:
        raise FieldModelError(
            f"{name}: date {date.isoformat(sep=' ', timespec='seconds')} UTC is outside the IGRF model's "
            f"validity {lo.date()} to {hi.date()} ({Path(coeff_fn or ppigrf.ppigrf.shc_fn).name})"
        )


def igrf_eic(
    r_i_m: ArrayLike,
    gmst: ArrayLike,
    date: _dt.datetime,
    max_degree: int | None = None,
    *,
    name: str = "magnetic.date",
    coeff_fn: str | None = None,
) -> FloatArray:
    """IGRF field at EIC positions, in EIC, tesla (one ``ppigrf.igrf_gc`` call).

    Parameters
    ----------
    r_i_m : array_like of shape (N, 3)
        Positions in EIC (TEME), m.
    gmst : array_like of shape (N,)
        Greenwich mean sidereal time at each position's epoch, rad (:func:`gmst_rad`).
    date : datetime.datetime
        UTC date at which the coefficients are evaluated (one date for all positions).
    max_degree : int or None
        Highest spherical-harmonic degree (1..13); ``None`` = the file's full degree (13).
    name : str
        Field name used in the error message for a date outside the model's validity.
    coeff_fn : str or None
        Coefficient file (default: the IGRF-14 file shipped with ppigrf).

    Returns
    -------
    ndarray of shape (N, 3)
        Magnetic field in EIC, T.

    Raises
    ------
    FieldModelError
        If ``date`` is outside the model's validity or ``max_degree`` is out of range.
    """
    fn = str(coeff_fn or ppigrf.ppigrf.shc_fn)
    n_max, _, _ = _shc_header(fn)
    deg = n_max if max_degree is None else max_degree
    if isinstance(deg, bool) or not isinstance(deg, int | np.integer) or not 1 <= deg <= n_max:
        raise FieldModelError(f"environment.igrf_max_degree: must be an integer in 1..{n_max}, got {deg!r}")
    check_igrf_date(date, name, fn)
    r_i = np.asarray(r_i_m, dtype=np.float64)
    A_fi = efc_dcm(gmst)
    r_f = np.einsum("nij,nj->ni", A_fi, r_i)
    rn = np.sqrt(np.einsum("ni,ni->n", r_f, r_f))
    theta = np.degrees(np.arccos(np.clip(r_f[:, 2] / rn, -1.0, 1.0)))
    theta = np.clip(theta, POLE_GUARD_DEG, 180.0 - POLE_GUARD_DEG)
    phi = np.degrees(np.arctan2(r_f[:, 1], r_f[:, 0]))
    n = r_i.shape[0]
    br, bt, bp = np.empty(n), np.empty(n), np.empty(n)
    for lo in range(0, n, IGRF_CHUNK_SIZE):
        sl = slice(lo, min(n, lo + IGRF_CHUNK_SIZE))
        out = ppigrf.igrf_gc(rn[sl] * 1e-3, theta[sl], phi[sl], date, coeff_fn=fn, max_degree=int(deg))
        br[sl], bt[sl], bp[sl] = out[0][0], out[1][0], out[2][0]
    th, ph = np.radians(theta), np.radians(phi)
    st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    # B_f = B_r r̂ + B_θ θ̂ + B_φ φ̂ (θ̂ points south, φ̂ east)
    b_f = np.stack(
        [br * st * cp + bt * ct * cp - bp * sp, br * st * sp + bt * ct * sp + bp * cp, br * ct - bt * st],
        axis=-1,
    )
    return np.einsum("nji,nj->ni", A_fi, b_f) * 1e-9


def external_field_eic(
    t_s: ArrayLike,
    rms_nT: float,
    rng: np.random.Generator,
    n_terms: int = 3,
    period_range_s: tuple[float, float] = (1800.0, 21600.0),
) -> FloatArray:
    """A smooth, seeded, slowly varying "external" field (EIC, tesla) to add to the truth only.

    Stands in for the magnetospheric and ionospheric fields IGRF does not model (DESIGN.md, "Truth and
    onboard models"). Each EIC axis is a sum of ``n_terms`` sinusoids with periods drawn log-uniformly in
    ``period_range_s`` (30 min to 6 h: slow against the orbit), uniform random phases and random weights,
    scaled so that the expected RMS of the vector magnitude is ``rms_nT``:
    ``E|B_ext|² = Σ_axes Σ_terms a²/2 = rms_nT²``.

    Parameters
    ----------
    t_s : array_like of shape (N,)
        Times from the run start, s.
    rms_nT : float
        RMS magnitude, nT (0 gives zeros).
    rng : numpy.random.Generator
        Source of the periods, phases and weights (derived from the scenario seed by the caller).
    n_terms : int
        Sinusoids per axis.
    period_range_s : (float, float)
        Range of the periods, s.

    Returns
    -------
    ndarray of shape (N, 3), T.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if rms_nT == 0.0:
        return np.zeros((t.size, 3))
    lo, hi = np.log(period_range_s[0]), np.log(period_range_s[1])
    periods = np.exp(rng.uniform(lo, hi, size=(3, n_terms)))
    phases = rng.uniform(0.0, 2.0 * np.pi, size=(3, n_terms))
    weights = rng.uniform(0.5, 1.0, size=(3, n_terms))
    amp = weights * rms_nT * np.sqrt(2.0 / np.sum(weights * weights))
    arg = 2.0 * np.pi * t[:, None, None] / periods[None] + phases[None]
    return np.sum(amp[None] * np.sin(arg), axis=-1) * 1e-9
