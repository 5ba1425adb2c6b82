"""Geomagnetic field: IGRF (current generation, IGRF-14, the coefficient file ``ppigrf`` ships), in EIC tesla.

Chain (thesis §3.2.3; Eq 3.3–3.5 for the Earth rotation):

1. EIC (TEME) → EFC by the Greenwich mean sidereal time (IAU-82, Vallado 2013 Eq 3-47, the formula of
   ``sgp4.propagation.gstime``, vectorised here), UT1 taken as UTC (|UT1 − UTC| < 0.9 s, ≤ 0.004° of
   Earth rotation); polar motion and the equation of the equinoxes are neglected (TEME's x axis is the
   mean-equinox direction, so GMST is the right angle for TEME → pseudo-Earth-fixed).
2. EFC Cartesian → geocentric spherical (r km, colatitude θ°, east longitude φ°).
3. Spherical-harmonic synthesis (B_r, B_θ, B_φ) in nT (up, south, east): ppigrf's own formulas and Legendre
   functions (``ppigrf.get_legendre``), with the coefficient table read **once per process** by ppigrf's reader
   (``ppigrf.read_shc``, cached; ``ppigrf.igrf_gc`` itself re-reads the file on every call) and several
   truncation degrees (truth 13, onboard 10) from one Legendre evaluation (:func:`igrf_eic_degrees`). Equal to
   ``ppigrf.igrf_gc`` to < 1e-6 nT.
4. Back to EFC Cartesian, then EIC, in tesla.

Along an orbit (:func:`igrf_eic_interpolated`, what :func:`testbed.environment.precompute` uses) the field is
evaluated at nodes every :data:`IGRF_NODE_SPACING_S` = 30 s and interpolated by a cubic spline in time, with a
midpoint check that refines the grid where the orbit's field varies faster: ≤ 0.093 nT from the dense
evaluation on the thesis orbit (bound 1 nT, issue 16), ~15× fewer evaluations.

The coefficients are evaluated at **one date per call**: :func:`testbed.environment.precompute` passes the
run's start date. The main field drifts by < 0.4 nT/day, i.e. < 1 nT over a 30-orbit (2-day) run, far below
the magnetometer noise (1e-2 of ~40 µT ≈ 400 nT). Between the file's 5-yearly epochs the coefficients are
linear in time (ppigrf's interpolation).

Validity: the date must lie inside the coefficient file (IGRF-14: 1900.0–2030.0, read from the file itself);
outside it :class:`FieldModelError` names the field (ppigrf itself only prints a warning). With
``extrapolate=True`` (scenario ``environment.field_model = "igrf-extrapolated"``) dates after the end continue
the last model's secular variation linearly (:func:`field_coefficients`), with a
:class:`FieldModelExtrapolationWarning` naming the years. Accuracy: within 1 nT of ``pyIGRF14`` (an independent
port of the official synthesis code) at LEO points, inside the validity and for the extrapolation to 2035
(``tests/test_environment_magnetic.py``).
"""

from __future__ import annotations

import datetime as _dt
import functools
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import ppigrf
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from testbed.frames import efc_dcm

FloatArray = NDArray[np.float64]

__all__ = [
    "FieldModelError",
    "FieldModelExtrapolationWarning",
    "check_igrf_date",
    "external_field_eic",
    "field_coefficients",
    "gmst_rad",
    "igrf_eic",
    "igrf_eic_degrees",
    "igrf_eic_interpolated",
    "igrf_validity",
    "jd_to_datetime",
    "warn_if_extrapolated",
]

#: Positions per synthesis chunk: the synthesis holds ~12 (n_positions × 104) float arrays and ppigrf's Legendre
#: functions (2 × 196 arrays of n_positions) at once, ~13 kB per position, so positions are evaluated in chunks
#: of this size (~55 MB at most; 20,000 held ~100 MB above the environment's own arrays during a 30-orbit
#: precompute, issue 16). Every sum is over one position's terms, so the result does not depend on the chunk
#: (tested).
IGRF_CHUNK_SIZE = 4096
#: Colatitude is kept this far (deg) from the poles, where ppigrf divides B_φ by sin θ (≈ 1 cm at LEO).
POLE_GUARD_DEG = 1e-7
#: Time between the nodes at which :func:`igrf_eic_interpolated` evaluates IGRF along an orbit, s.
IGRF_NODE_SPACING_S = 30.0
#: Bound (nT) on the interpolation error (issue 16: ≤ 1 nT against the dense evaluation).
IGRF_INTERP_TOL_NT = 1.0
#: Largest accepted spline error at the interval midpoints (nT); above it the spacing is halved. A quarter of
#: :data:`IGRF_INTERP_TOL_NT`: the midpoints sample the interpolation error near its per-interval maximum.
IGRF_MIDPOINT_TOL_NT = 0.25
_JD_UNIX_EPOCH = 2440587.5  # 1970-01-01 00:00 UTC


class FieldModelError(ValueError):
    """The geomagnetic model cannot be evaluated (date outside its validity, bad degree); names the field."""


class FieldModelExtrapolationWarning(UserWarning):
    """The field model is evaluated past its validity by extrapolating its secular variation."""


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


def check_igrf_date(
    date: _dt.datetime, name: str = "magnetic.date", coeff_fn: str | None = None, *, extrapolate: bool = False
) -> None:
    """Raise :class:`FieldModelError` naming ``name`` if ``date`` is outside the IGRF model's validity.

    With ``extrapolate`` only dates before the model's first epoch are refused (see
    :func:`field_coefficients`).
    """
    lo, hi = igrf_validity(coeff_fn)
    if not lo <= date <= hi and not (extrapolate and date > hi):
        hint = "" if extrapolate else "; environment.field_model = 'igrf-extrapolated' extrapolates past its end"
        raise FieldModelError(
            f"{name}: date {date.isoformat(sep=' ', timespec='seconds')} UTC is outside the IGRF model's "
            f"validity {lo.date()} to {hi.date()} ({Path(coeff_fn or ppigrf.ppigrf.shc_fn).name}){hint}"
        )


def _decimal_year(date: _dt.datetime) -> float:
    y0, y1 = _dt.datetime(date.year, 1, 1), _dt.datetime(date.year + 1, 1, 1)
    return date.year + (date - y0) / (y1 - y0)


def warn_if_extrapolated(
    start: _dt.datetime, end: _dt.datetime, name: str = "magnetic.date", coeff_fn: str | None = None
) -> None:
    """Warn (:class:`FieldModelExtrapolationWarning`) if a run from ``start`` to ``end`` passes the model's end.

    The message names the model's last year and the run's years, and how far past the end they are.
    """
    _, hi = igrf_validity(coeff_fn)
    if end > hi:
        y_hi = _decimal_year(hi)
        y0, y1 = _decimal_year(start), _decimal_year(end)
        warnings.warn(
            f"{name}: the run ({y0:.2f}–{y1:.2f}) lies up to {y1 - y_hi:.2f} years past the end of the IGRF "
            f"model ({y_hi:.1f}); the field is the last model's secular variation extrapolated linearly "
            "(environment.field_model = 'igrf-extrapolated'), uncertain by ~10–20 nT per year of extrapolation",
            FieldModelExtrapolationWarning,
            stacklevel=3,
        )


@dataclass(frozen=True)
class _Coefficients:
    """Gauss coefficients of a .shc file: epochs (s since 1970, UTC) and g, h (n_epochs, K), nT."""

    epochs_s: FloatArray
    g: FloatArray
    h: FloatArray
    keys: tuple[tuple[int, int], ...]
    n: NDArray[np.int64]
    m: NDArray[np.int64]


@functools.lru_cache(maxsize=4)
def _coefficients(path: str) -> _Coefficients:
    """The coefficient table of ``path``, read **once per process** by ppigrf's own reader
    (``ppigrf.read_shc``; ``ppigrf.igrf_gc`` re-reads the file on every call, ~30–50 ms)."""
    g_df, h_df = ppigrf.ppigrf.read_shc(path)
    epochs = np.array([(t - _dt.datetime(1970, 1, 1)).total_seconds() for t in g_df.index.to_pydatetime()])
    keys = tuple((int(a), int(b)) for a, b in g_df.columns)
    n, m = (np.array(x, dtype=np.int64) for x in zip(*keys, strict=True))
    return _Coefficients(epochs, g_df.to_numpy(np.float64), h_df.to_numpy(np.float64), keys, n, m)


def field_coefficients(
    date: _dt.datetime,
    coeff_fn: str | None = None,
    *,
    extrapolate: bool = False,
    name: str = "magnetic.date",
) -> tuple[FloatArray, FloatArray]:
    """Gauss coefficients ``g, h`` (K,) (nT) at ``date``, linear in time between the file's epochs.

    Inside the file's range this is ppigrf's own interpolation (``pandas.interpolate(method="time")``, linear
    in time between the 5-yearly models; the last interval, 2025–2030 in IGRF-14, is the official secular
    variation of the last model: the file's 2030 column is ``g_2025 + 5 · ġ_2025``). With ``extrapolate``,
    dates after the last epoch continue the last interval's line, i.e. the last model's **secular variation
    extrapolated linearly** — the official synthesis code's own rule up to 5 years past the model
    (``pyIGRF14`` computes it to 2035.0 with a warning); its error grows with the secular acceleration
    (the predictive SV of an IGRF generation is uncertain by of order 10–20 nT/yr at the surface, less at LEO
    altitude; Alken et al. 2021, "International Geomagnetic Reference Field: the thirteenth generation"). Dates
    before the first epoch (1900) are never extrapolated.

    Raises
    ------
    FieldModelError
        Date outside the file's range (after it only if ``extrapolate`` is False), naming ``name``.
    """
    fn = str(coeff_fn or ppigrf.ppigrf.shc_fn)
    c = _coefficients(fn)
    t = (date - _dt.datetime(1970, 1, 1)).total_seconds()
    check_igrf_date(date, name, fn, extrapolate=extrapolate)
    if t <= c.epochs_s[-1]:
        k = int(np.clip(np.searchsorted(c.epochs_s, t, side="right") - 1, 0, len(c.epochs_s) - 2))
    else:
        k = len(c.epochs_s) - 2
    w = (t - c.epochs_s[k]) / (c.epochs_s[k + 1] - c.epochs_s[k])
    return (1.0 - w) * c.g[k] + w * c.g[k + 1], (1.0 - w) * c.h[k] + w * c.h[k + 1]


def _spherical(r_f: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    rn = np.sqrt(np.einsum("ni,ni->n", r_f, r_f))
    theta = np.degrees(np.arccos(np.clip(r_f[:, 2] / rn, -1.0, 1.0)))
    theta = np.clip(theta, POLE_GUARD_DEG, 180.0 - POLE_GUARD_DEG)
    phi = np.degrees(np.arctan2(r_f[:, 1], r_f[:, 0]))
    return rn, theta, phi


def _synthesis(
    r_km: FloatArray, theta_deg: FloatArray, phi_deg: FloatArray, g: FloatArray, h: FloatArray,
    c: _Coefficients, degrees: tuple[int, ...],
) -> list[FloatArray]:
    """(B_r, B_θ, B_φ) (N, 3) in nT for each truncation degree, one Legendre evaluation for all of them.

    The spherical-harmonic synthesis of ``ppigrf.igrf_gc`` (same Schmidt semi-normalised Legendre functions,
    ``ppigrf.get_legendre``, and the same sums), with the coefficients given instead of re-read::

        B_r = Σ (a/r)^(n+2) (n+1) P_n^m (g cos mφ + h sin mφ)
        B_θ = −Σ (a/r)^(n+2) dP_n^m/dθ (g cos mφ + h sin mφ)
        B_φ = −Σ (a/r)^(n+2) m P_n^m (h cos mφ − g sin mφ) / sin θ

    with a = 6371.2 km. The columns are ordered by degree, so a truncation is a prefix of the sums.
    """
    P, dP = ppigrf.ppigrf.get_legendre(theta_deg, c.keys)
    ph = np.radians(phi_deg)[:, None] * c.m[None, :]
    cm, sm = np.cos(ph), np.sin(ph)
    ar = (ppigrf.ppigrf.RE / r_km)[:, None] ** (c.n[None, :] + 2)
    gc_hs = g * cm + h * sm
    t_r = ar * (c.n + 1) * P * gc_hs
    t_t = -ar * dP * gc_hs
    t_p = -ar * c.m * P * (h * cm - g * sm) / np.sin(np.radians(theta_deg))[:, None]
    out = []
    for d in degrees:
        k = int(np.searchsorted(c.n, d, side="right"))
        out.append(np.stack([t_r[:, :k].sum(axis=1), t_t[:, :k].sum(axis=1), t_p[:, :k].sum(axis=1)], axis=-1))
    return out


def _check_degree(deg: object, n_max: int) -> int:
    if isinstance(deg, bool) or not isinstance(deg, int | np.integer) or not 1 <= deg <= n_max:
        raise FieldModelError(f"environment.igrf_max_degree: must be an integer in 1..{n_max}, got {deg!r}")
    return int(deg)


def igrf_eic_degrees(
    r_i_m: ArrayLike,
    gmst: ArrayLike,
    date: _dt.datetime,
    degrees: tuple[int | None, ...],
    *,
    name: str = "magnetic.date",
    coeff_fn: str | None = None,
    extrapolate: bool = False,
) -> list[FloatArray]:
    """IGRF field (EIC, T, (N, 3)) at EIC positions for several truncation degrees at once.

    The coefficient table is read once per process, the coefficients are evaluated once at ``date`` (one
    date for all positions, :func:`field_coefficients`), and the Legendre functions once for all degrees
    (a degree-``d`` truncation drops the terms of degree > d, as ``ppigrf.igrf_gc(max_degree=d)``).
    ``None`` in ``degrees`` is the file's full degree (13); equal degrees are evaluated once and share one
    array. Positions are processed in chunks of :data:`IGRF_CHUNK_SIZE` to bound memory.
    """
    fn = str(coeff_fn or ppigrf.ppigrf.shc_fn)
    n_max, _, _ = _shc_header(fn)
    asked = tuple(_check_degree(n_max if d is None else d, n_max) for d in degrees)
    degs = tuple(sorted(set(asked)))  # equal degrees (truth = onboard model) are evaluated once
    g, h = field_coefficients(date, fn, extrapolate=extrapolate, name=name)
    c = _coefficients(fn)
    r_i = np.asarray(r_i_m, dtype=np.float64).reshape(-1, 3)
    A_fi = efc_dcm(np.asarray(gmst, dtype=np.float64).reshape(-1))
    r_f = np.einsum("nij,nj->ni", A_fi, r_i)
    rn, theta, phi = _spherical(r_f)
    n = r_i.shape[0]
    sph = [np.empty((n, 3)) for _ in degs]
    for lo in range(0, n, IGRF_CHUNK_SIZE):
        sl = slice(lo, min(n, lo + IGRF_CHUNK_SIZE))
        for dst, src in zip(sph, _synthesis(rn[sl] * 1e-3, theta[sl], phi[sl], g, h, c, degs), strict=True):
            dst[sl] = src
    th, ph = np.radians(theta), np.radians(phi)
    st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    out = []
    for b in sph:
        br, bt, bp = b[:, 0], b[:, 1], b[:, 2]
        # B_f = B_r r̂ + B_θ θ̂ + B_φ φ̂ (θ̂ points south, φ̂ east)
        b_f = np.stack(
            [br * st * cp + bt * ct * cp - bp * sp, br * st * sp + bt * ct * sp + bp * cp, br * ct - bt * st],
            axis=-1,
        )
        out.append(np.einsum("nji,nj->ni", A_fi, b_f) * 1e-9)
    return [out[degs.index(d)] for d in asked]


def igrf_eic(
    r_i_m: ArrayLike,
    gmst: ArrayLike,
    date: _dt.datetime,
    max_degree: int | None = None,
    *,
    name: str = "magnetic.date",
    coeff_fn: str | None = None,
    extrapolate: bool = False,
) -> FloatArray:
    """IGRF field at EIC positions, in EIC, tesla (dense: every position evaluated).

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
    extrapolate : bool
        Allow dates after the model's last epoch (:func:`field_coefficients`).

    Returns
    -------
    ndarray of shape (N, 3)
        Magnetic field in EIC, T.

    Raises
    ------
    FieldModelError
        If ``date`` is outside the model's validity or ``max_degree`` is out of range.
    """
    return igrf_eic_degrees(
        r_i_m, gmst, date, (max_degree,), name=name, coeff_fn=coeff_fn, extrapolate=extrapolate
    )[0]


def node_stride(dt_s: float, node_spacing_s: float) -> int:
    """Steps between interpolation nodes: ``max(1, floor(node_spacing_s / dt_s))``."""
    return max(1, int(math.floor(node_spacing_s / dt_s + 1e-9)))


def igrf_eic_interpolated(
    r_i_m: ArrayLike,
    gmst: ArrayLike,
    t_s: ArrayLike,
    date: _dt.datetime,
    degrees: tuple[int | None, ...],
    *,
    node_spacing_s: float = IGRF_NODE_SPACING_S,
    name: str = "magnetic.date",
    coeff_fn: str | None = None,
    extrapolate: bool = False,
    info: dict[str, float] | None = None,
) -> list[FloatArray]:
    """IGRF along a trajectory: evaluated at nodes every ``stride`` steps, cubic spline in time between.

    The field seen along a LEO orbit is smooth in time: its fastest content is the degree-13 structure
    crossed at ~7.6 km/s (wavelength 2π(R_E + h)/13 ≈ 3,300 km, ≈ 440 s), so a not-a-knot cubic spline of
    the EIC components (error ∝ spacing⁴) through nodes :data:`IGRF_NODE_SPACING_S` = 30 s apart is
    within 0.09 nT of the dense evaluation on the thesis orbit (0.019 nT at 20 s, 0.29 nT at 40 s, 1.5 nT
    at 60 s; measured). The grid is chosen from the orbit's own field variation: the field is also
    evaluated at every interval's midpoint step, and if the spline misses it there by more than
    :data:`IGRF_MIDPOINT_TOL_NT` the spacing is halved (down to the dense evaluation), so a lower or
    eccentric orbit gets a finer grid. ``tests/test_environment_magnetic.py`` checks ≤
    :data:`IGRF_INTERP_TOL_NT` against the dense evaluation over one orbit (every step) and a 30-orbit run
    (sampled steps). Runs with ``dt_s`` ≥ half the spacing, or with fewer than 4 nodes, are dense.
    Cost: (nodes + midpoints) ≈ N/15 positions instead of N at 1 s steps.

    Parameters
    ----------
    r_i_m : array_like of shape (N, 3)
        EIC positions at the steps, m.
    gmst : array_like of shape (N,)
        GMST at the steps, rad.
    t_s : array_like of shape (N,)
        Step times, s (increasing).
    date, degrees, name, coeff_fn, extrapolate
        As :func:`igrf_eic_degrees`.
    node_spacing_s : float
        Initial time between nodes, s.
    info : dict, optional
        Filled with the ``stride`` used, the number of ``nodes`` and the ``midpoint_error_nT`` found.

    Returns
    -------
    list of ndarray of shape (N, 3)
        Field in EIC, T, one per degree.
    """
    r_i = np.asarray(r_i_m, dtype=np.float64)
    gm = np.asarray(gmst, dtype=np.float64)
    t = np.asarray(t_s, dtype=np.float64)
    n = t.shape[0]
    kw = dict(name=name, coeff_fn=coeff_fn, extrapolate=extrapolate)
    stride = node_stride(float(t[1] - t[0]) if n > 1 else 1.0, node_spacing_s)
    while stride >= 2:
        nodes = np.arange(0, n, stride)
        if nodes[-1] != n - 1:
            nodes = np.append(nodes, n - 1)
        if nodes.size < 4:
            break
        # the nodes and, as a check of this orbit's field variation, every interval's midpoint step
        mids = nodes[:-1] + (np.diff(nodes) // 2)
        mids = mids[(mids > nodes[:-1])]
        both = igrf_eic_degrees(r_i[np.concatenate([nodes, mids])], gm[np.concatenate([nodes, mids])], date,
                                degrees, **kw)
        splines = [CubicSpline(t[nodes], b[: nodes.size], axis=0) for b in both]
        check_nT = max(float(np.sqrt(np.max(np.sum((sp(t[mids]) - b[nodes.size:]) ** 2, axis=1)))) * 1e9
                       for sp, b in zip(splines, both, strict=True))
        if check_nT <= IGRF_MIDPOINT_TOL_NT:
            if info is not None:
                info.update(stride=stride, nodes=int(nodes.size), midpoint_error_nT=check_nT)
            return [sp(t) for sp in splines]
        stride //= 2
    if info is not None:
        info.update(stride=1, nodes=n, midpoint_error_nT=0.0)
    return igrf_eic_degrees(r_i, gm, date, degrees, **kw)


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
