"""Orbit: TLE parsing with validation, vectorised SGP4, mean-motion period, cubic Hermite interpolation.

SGP4 (Vallado et al. 2006, "Revisiting Spacetrack Report #3", via the ``sgp4`` package with the WGS-72
constants TLEs are fitted with) returns TEME positions and velocities, which the project treats as the
inertial frame EIC (:mod:`testbed.frames`). Inside this module positions are converted to metres and
velocities to m/s. Accuracy: the Vallado verification set shipped with ``sgp4`` (``SGP4-VER.TLE`` /
``tcppver.out``) is reproduced through :func:`parse_tle` and :func:`propagate` to within the 1e-8 km
(0.01 mm) printing resolution of ``tcppver.out`` (``tests/test_environment_orbit.py``).

Errors: a malformed TLE raises :class:`TLEError` naming the line and the field; any nonzero SGP4 error code
raises :class:`OrbitError` naming the code, its meaning and the first failing epoch.
"""

from __future__ import annotations

import math
import re

import numpy as np
from numpy.typing import ArrayLike, NDArray
from sgp4.api import SGP4_ERRORS, Satrec

FloatArray = NDArray[np.float64]

__all__ = [
    "OrbitError",
    "Satrec",
    "TLEError",
    "hermite_interpolate",
    "orbit_period_s",
    "parse_tle",
    "position_rate",
    "propagate",
    "tle_checksum",
]

TLE_LINE_LENGTH = 69
#: Half-step (s) of the central difference in :func:`position_rate`: SGP4 positions carry ~1e-6 m of
#: numerical noise (noise/2h ≈ 1e-5 m/s) and the truncation error is h²|r⃛|/6 ≈ 4e-8 m/s in LEO.
RATE_STEP_S = 0.05


class TLEError(ValueError):
    """A two-line element set is malformed; the message names the line and the field."""


class OrbitError(ValueError):
    """SGP4 returned a nonzero error code (decayed or invalid orbit); the message names code and epoch."""


# Columns are 0-based half-open slices of the 69-character lines (the official card format
# '1 NNNNNC NNNNNAAA NNNNN.NNNNNNNN +.NNNNNNNN +NNNNN-N +NNNNN-N N NNNNN' and
# '2 NNNNN NNN.NNNN NNN.NNNN NNNNNNN NNN.NNNN NNN.NNNN NN.NNNNNNNNNNNNNN').
_BLANKS_1 = (1, 8, 17, 32, 43, 52, 61, 63)
_BLANKS_2 = (1, 7, 16, 25, 33, 42, 51)
_SATNUM_RE = re.compile(r"^(?:[ 0-9]{4}[0-9]|[A-HJ-NP-Z][0-9]{4})$")  # digits or Alpha-5
_EXP_RE = re.compile(r"^[ +-][0-9]{5}[+-][0-9]$")  # implied-decimal mantissa with exponent
_DIGITS_OR_BLANK_RE = re.compile(r"^ *[0-9]* *$")


def tle_checksum(line: str) -> int:
    """Mod-10 checksum of the first 68 characters: the sum of the digits, each '-' counting 1."""
    total = 0
    for c in line[:68]:
        if c.isdigit():
            total += ord(c) - 48
        elif c == "-":
            total += 1
    return total % 10


def _float_field(line: str, name: str, field: str, lo: int, hi: int, vmin: float, vmax: float) -> float:
    text = line[lo:hi]
    try:
        value = float(text)
    except ValueError:
        raise TLEError(f"{name}: {field} (columns {lo + 1}-{hi}) is not a number: {text!r}") from None
    if not math.isfinite(value) or not vmin <= value <= vmax:
        raise TLEError(f"{name}: {field} (columns {lo + 1}-{hi}) = {value!r} outside [{vmin}, {vmax}]")
    return value


def _check_line(line: str, number: str, name: str) -> None:
    if not isinstance(line, str):
        raise TLEError(f"{name}: must be a string, got {type(line).__name__}")
    if len(line) != TLE_LINE_LENGTH:
        raise TLEError(f"{name}: must be {TLE_LINE_LENGTH} characters long, got {len(line)}")
    if not line.isascii():
        raise TLEError(f"{name}: contains non-ASCII characters")
    if line[0] != number:
        raise TLEError(f"{name}: line number (column 1) must be {number!r}, got {line[0]!r}")
    for col in _BLANKS_1 if number == "1" else _BLANKS_2:
        if line[col] != " ":
            raise TLEError(f"{name}: column {col + 1} must be blank, got {line[col]!r}")
    if not _SATNUM_RE.match(line[2:7]):
        raise TLEError(f"{name}: satellite number (columns 3-7) is malformed: {line[2:7]!r}")
    if not line[68].isdigit():
        raise TLEError(f"{name}: checksum (column 69) must be a digit, got {line[68]!r}")
    expected = tle_checksum(line)
    if int(line[68]) != expected:
        raise TLEError(f"{name}: checksum {line[68]} does not match the mod-10 sum of columns 1-68 ({expected})")


def parse_tle(line1: str, line2: str, *, name: str = "orbit.tle") -> Satrec:
    """Validate a two-line element set and initialise SGP4 on it (WGS-72, improved mode).

    Checks, in order, for each line: length 69, line number, blank separator columns, satellite number
    (digits or Alpha-5), mod-10 checksum; then both satellite numbers equal, and every numeric field:
    epoch year and day, ṅ/2, n̈/6 and B* (implied-decimal exponent form), ephemeris type and element-set
    number (digit(s) or blank: SGP4 does not use them), inclination [0, 180]°, RAAN, argument of perigee
    and mean anomaly [0, 360]°, eccentricity (7 digits), mean motion (> 0 rev/day, ≤ 20), revolution
    number (digits or blank). Trailing ``\\r``/``\\n`` are stripped, nothing else.

    Parameters
    ----------
    line1, line2 : str
        The two TLE lines (69 characters each).
    name : str
        Prefix of the field names in error messages; the lines are called ``{name}_line1``/``{name}_line2``
        (``orbit.tle_line1`` by default, ``orbit.onboard_tle_line1`` for the onboard TLE).

    Returns
    -------
    sgp4.api.Satrec

    Raises
    ------
    TLEError
        Naming the line and the field (e.g. ``"orbit.tle_line1: checksum 3 does not match ..."``).
    """
    n1, n2 = f"{name}_line1", f"{name}_line2"
    l1 = line1.rstrip("\r\n") if isinstance(line1, str) else line1
    l2 = line2.rstrip("\r\n") if isinstance(line2, str) else line2
    _check_line(l1, "1", n1)
    _check_line(l2, "2", n2)
    if l1[2:7] != l2[2:7]:
        raise TLEError(f"{n2}: satellite number {l2[2:7]!r} differs from line 1's {l1[2:7]!r}")
    # ---- line 1
    if not l1[18:20].isdigit():
        raise TLEError(f"{n1}: epoch year (columns 19-20) must be two digits, got {l1[18:20]!r}")
    _float_field(l1, n1, "epoch day", 20, 32, 1.0, 366.99999999)
    _float_field(l1, n1, "first derivative of mean motion", 33, 43, -1.0, 1.0)
    for field, lo, hi in (("second derivative of mean motion", 44, 52), ("B* drag term", 53, 61)):
        if not _EXP_RE.match(l1[lo:hi]):
            raise TLEError(f"{n1}: {field} (columns {lo + 1}-{hi}) must look like ' NNNNN-N', got {l1[lo:hi]!r}")
    if not (l1[62].isdigit() or l1[62] == " "):
        raise TLEError(f"{n1}: ephemeris type (column 63) must be a digit or blank, got {l1[62]!r}")
    if not _DIGITS_OR_BLANK_RE.match(l1[64:68]):
        raise TLEError(f"{n1}: element set number (columns 65-68) is malformed: {l1[64:68]!r}")
    # ---- line 2
    _float_field(l2, n2, "inclination", 8, 16, 0.0, 180.0)
    _float_field(l2, n2, "right ascension of the ascending node", 17, 25, 0.0, 360.0)
    if not l2[26:33].isdigit():
        raise TLEError(f"{n2}: eccentricity (columns 27-33) must be 7 digits, got {l2[26:33]!r}")
    _float_field(l2, n2, "argument of perigee", 34, 42, 0.0, 360.0)
    _float_field(l2, n2, "mean anomaly", 43, 51, 0.0, 360.0)
    mm = _float_field(l2, n2, "mean motion", 52, 63, 0.0, 20.0)
    if mm <= 0.0:
        raise TLEError(f"{n2}: mean motion (columns 53-63) must be > 0 rev/day, got {mm!r}")
    if not _DIGITS_OR_BLANK_RE.match(l2[63:68]):
        raise TLEError(f"{n2}: revolution number (columns 64-68) is malformed: {l2[63:68]!r}")
    try:
        return Satrec.twoline2rv(l1, l2)
    except (ValueError, RuntimeError) as exc:  # pragma: no cover - the checks above should catch it
        raise TLEError(f"{name}: sgp4 rejected the element set: {exc}") from exc


def propagate(sat: Satrec, jd: ArrayLike, fr: ArrayLike, *, name: str = "orbit") -> tuple[FloatArray, FloatArray]:
    """SGP4 position and velocity at all epochs at once (``Satrec.sgp4_array``).

    Parameters
    ----------
    sat : sgp4.api.Satrec
        From :func:`parse_tle`.
    jd, fr : array_like of shape (N,)
        UTC Julian dates as whole part plus fraction (the fraction may exceed 1).
    name : str
        Prefix of the error message (e.g. ``orbit.tle`` or ``orbit.onboard_tle``).

    Returns
    -------
    r_i_m : ndarray of shape (N, 3)
        Position in EIC (TEME), m.
    v_i_m_s : ndarray of shape (N, 3)
        Velocity in EIC (TEME), m/s.

    Raises
    ------
    OrbitError
        If SGP4 returns a nonzero error code at any epoch (naming the code, its meaning and the first
        failing epoch) or a non-finite state.
    """
    jd_a, fr_a = np.broadcast_arrays(
        np.atleast_1d(np.asarray(jd, dtype=np.float64)), np.atleast_1d(np.asarray(fr, dtype=np.float64))
    )
    jd_a = np.ascontiguousarray(jd_a)
    fr_a = np.ascontiguousarray(fr_a)
    if jd_a.ndim != 1:
        raise ValueError(f"{name}: jd and fr must be 1-D, got shape {jd_a.shape}")
    if not (np.all(np.isfinite(jd_a)) and np.all(np.isfinite(fr_a))):
        raise ValueError(f"{name}: jd and fr must be finite")
    err, r_km, v_km_s = sat.sgp4_array(jd_a, fr_a)
    bad = np.flatnonzero(err)
    if bad.size:
        k = int(bad[0])
        code = int(err[k])
        meaning = SGP4_ERRORS.get(code, "unknown SGP4 error")
        t_min = ((jd_a[k] - sat.jdsatepoch) + (fr_a[k] - sat.jdsatepochF)) * 1440.0
        raise OrbitError(
            f"{name}: SGP4 error code {code} ({meaning}) for satellite {sat.satnum_str} at epoch index {k}, "
            f"JD {jd_a[k] + fr_a[k]:.8f} ({t_min:.3f} min from the TLE epoch); "
            f"{bad.size} of {err.size} epochs failed"
        )
    if not (np.all(np.isfinite(r_km)) and np.all(np.isfinite(v_km_s))):
        k = int(np.flatnonzero(~np.all(np.isfinite(r_km) & np.isfinite(v_km_s), axis=1))[0])
        raise OrbitError(f"{name}: SGP4 returned a non-finite state at epoch index {k}")
    return r_km * 1e3, v_km_s * 1e3


def position_rate(
    sat: Satrec, jd: ArrayLike, fr: ArrayLike, *, h_s: float = RATE_STEP_S, name: str = "orbit"
) -> FloatArray:
    """Time derivative of the SGP4 **position** (central difference over ±``h_s``), m/s, shape (N, 3).

    SGP4's own velocity output is not exactly the derivative of its position: its short-periodic terms
    are truncated differently, and the two differ by up to 2.4 cm/s (median 0.9 cm/s) in the thesis orbit.
    A cubic Hermite interpolant built on (r, SGP4 v) inherits that as up to 2.3 mm of position error at
    τ = 1/4; built on (r, this derivative) it is within ~1e-5 m of SGP4 (the noise floor of SGP4's
    float arithmetic). Two further ``sgp4_array`` calls.
    """
    jd = np.asarray(jd, dtype=np.float64)
    fr = np.asarray(fr, dtype=np.float64)
    d = h_s / 86400.0
    r_plus, _ = propagate(sat, jd, fr + d, name=name)
    r_minus, _ = propagate(sat, jd, fr - d, name=name)
    return (r_plus - r_minus) / (2.0 * h_s)


def orbit_period_s(sat: Satrec) -> float:
    """Orbit period from the TLE's (Kozai) mean motion: ``2π / n``, s (5670.97 s for the thesis TLE)."""
    n_rad_min = float(sat.no_kozai)
    if not n_rad_min > 0.0:
        raise OrbitError(f"orbit: mean motion must be > 0, got {n_rad_min!r} rad/min")
    return 2.0 * math.pi / n_rad_min * 60.0


def hermite_interpolate(
    r0: ArrayLike, v0: ArrayLike, r1: ArrayLike, v1: ArrayLike, dt: float | ArrayLike, tau: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Cubic Hermite position and velocity between two samples of an orbit.

    With ``h00 = 2τ³ − 3τ² + 1``, ``h10 = τ³ − 2τ² + τ``, ``h01 = −2τ³ + 3τ²``, ``h11 = τ³ − τ²``:
    ``r(τ) = h00 r0 + h10 Δt v0 + h01 r1 + h11 Δt v1`` and ``v(τ) = dr/dτ / Δt``. It matches position and
    velocity at both ends. With the velocities of :func:`position_rate` it is within 0.02 mm of SGP4 at
    1 s steps in LEO (``tests/test_environment_orbit.py``); with SGP4's own velocity output, whose
    inconsistency with its position reaches 2.4 cm/s, the error grows to ~2.3 mm.

    Parameters
    ----------
    r0, v0, r1, v1 : array_like of shape (..., 3)
        Position and velocity at the start (τ = 0) and end (τ = 1) of the interval (any consistent
        length unit; velocity per second).
    dt : float or array_like broadcastable to (...)
        Interval length, s.
    tau : array_like broadcastable to (...)
        Normalised time(s) in [0, 1] (values outside extrapolate).

    Returns
    -------
    r, v : ndarray of shape broadcast(..., tau) + (3,)
    """
    tau = np.asarray(tau, dtype=np.float64)[..., None]
    dt = np.asarray(dt, dtype=np.float64)[..., None]
    r0, v0, r1, v1 = (np.asarray(x, dtype=np.float64) for x in (r0, v0, r1, v1))
    t2 = tau * tau
    t3 = t2 * tau
    h00 = 2.0 * t3 - 3.0 * t2 + 1.0
    h10 = t3 - 2.0 * t2 + tau
    h01 = -2.0 * t3 + 3.0 * t2
    h11 = t3 - t2
    r = h00 * r0 + h10 * dt * v0 + h01 * r1 + h11 * dt * v1
    d00 = 6.0 * t2 - 6.0 * tau
    d10 = 3.0 * t2 - 4.0 * tau + 1.0
    d11 = 3.0 * t2 - 2.0 * tau
    v = (d00 * (r0 - r1)) / dt + d10 * v0 + d11 * v1
    return r, v
