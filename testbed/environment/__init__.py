"""The orbit environment, precomputed for all N steps at once before the simulation loop.

:func:`precompute` turns a :class:`testbed.scenario.Scenario` into an :class:`Environment`: arrays over the
time grid ``t_s = k * dt_s`` (k = 0..N−1) from the run start (``time.start_jd``, default the TLE epoch),
with the Julian date kept as whole part ``jd`` plus fraction ``fr``. Every model is vectorised over N
(one SGP4 array call per orbit, the field on a node grid with cubic-spline interpolation):

========================  ====================================================================  ========
field                     model (module)                                                        shape
========================  ====================================================================  ========
``r_i_m, v_i_m_s``        truth orbit source (default SGP4 of the TLE), EIC, m, m/s (below)     (N, 3)
``rdot_i_m_s``            derivative of the position (for :meth:`Environment.orbit_at`)          (N, 3)
``A_oi``                  EIC → ORC, thesis Eq 3.6 (:func:`testbed.frames.orc_dcm`)              (N, 3, 3)
``omega_o_rad_s``         orbit rate ``|r × v|/|r|²`` (:func:`testbed.frames.orbit_rate`)         (N,)
``gmst_rad``              Greenwich mean sidereal time, IAU-82 (:mod:`.magnetic`)                (N,)
``sun_i_m``               geocentric sun, thesis Eq 3.13 (:mod:`.sun`)                           (N, 3)
``sun_sat_i``             unit vector satellite → sun, EIC                                        (N, 3)
``moon_i_m``              geocentric moon, Vallado Algorithm 31 (:mod:`.moon`)                   (N, 3)
``eclipse``               chosen shadow model (below) (:mod:`.eclipse`)                           (N,) bool
``sunlit_fraction``       conical umbra/penumbra visible-disc fraction, always computed          (N,)
``B_i_T``                 truth field: IGRF to ``igrf_truth_max_degree`` (+ external), EIC, T     (N, 3)
``altitude_m``            ``|r| − R_E``, spherical Earth (:mod:`.atmosphere`)                     (N,)
``density_kg_m3``         exponential atmosphere, halved in eclipse if configured                 (N,)
``r_i_ref_m, v_i_ref_m_s``  onboard orbit (the truth's, or SGP4 of the onboard TLE)             (N, 3)
``A_oi_ref``              EIC → ORC of the onboard orbit                                          (N, 3, 3)
``omega_o_ref_rad_s``     onboard orbit rate                                                      (N,)
``sun_o_ref``             unit sun direction from the onboard position, onboard ORC               (N, 3)
``mag_o_ref_T``           IGRF to ``igrf_onboard_max_degree`` at the onboard position, ORC, T     (N, 3)
========================  ====================================================================  ========

Orbit: ``precompute(scenario, orbit=...)`` takes any :class:`.orbit_source.Orbit` — :class:`SGP4Orbit` (the
default, from ``orbit.tle_line1/2``; a :class:`StaleTLEWarning` when the run starts more than 30 days from the TLE
epoch), :class:`TwoBodyOrbit`, :class:`TabulatedOrbit` (arrays, cubic Hermite) — and ``onboard_orbit=...``.

Choices (each a scenario field, see DESIGN.md "Truth and onboard models"):

* ``environment.eclipse_model = "cylindrical"`` (default, the thesis): ``eclipse`` is the line-of-sight
  test, the sun's centre hidden by a spherical Earth. ``"conical"``: ``eclipse = sunlit_fraction < 1``,
  i.e. any part of the solar disc hidden (penumbra or umbra), the conservative choice for "sunlit only"
  sensors; the penumbra lasts 8.35 s per crossing in the thesis orbit, half of it outside the cylindrical
  boundary, so the conical eclipse is ~8 s longer per orbit.
* ``environment.igrf_truth_max_degree`` (None = 13) and ``igrf_onboard_max_degree`` (10): both fields are
  evaluated with the coefficients of the run's **start date** (< 0.4 nT/day drift), on the same orbit from one
  Legendre evaluation, every 30 s with cubic-spline interpolation (≤ 0.1 nT, :mod:`.magnetic`).
* ``environment.field_model``: ``"igrf"`` raises :class:`FieldModelError` outside IGRF's validity;
  ``"igrf-extrapolated"`` extrapolates the last model's secular variation past its end, with a
  :class:`FieldModelExtrapolationWarning` naming the years.
* ``environment.external_field_nT > 0`` adds :func:`.magnetic.external_field_eic` to the truth only, drawn
  from ``numpy.random.default_rng(SeedSequence(scenario.seed, spawn_key=(EXTERNAL_FIELD_STREAM,)))`` — a
  child stream of the scenario seed reserved for it, so it never shares draws with other consumers.
* ``environment.halve_density_in_eclipse`` (thesis §3.3: ρ/2 in eclipse) applies to ``density_kg_m3``.
* The onboard TLE (``orbit.onboard_tle_line1/2``) defaults to the truth TLE; the sun and moon models are the
  same on both sides (their errors, 0.01° and 0.3°, are below the sensor noise that matters).

Every array is checked finite (:class:`EnvironmentPrecomputeError` names the field and the first bad step)
and stored read-only. Cost: ~0.1 s per orbit (5,671 steps) on 2 cores, linear in N
(``python -m benchmarks.environment``).
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from testbed.environment.atmosphere import altitude_m, density_kg_m3
from testbed.environment.eclipse import sun_centre_hidden, sunlit_fraction
from testbed.environment.magnetic import (
    FieldModelError,
    FieldModelExtrapolationWarning,
    check_igrf_date,
    external_field_eic,
    gmst_rad,
    igrf_eic_interpolated,
    jd_to_datetime,
    warn_if_extrapolated,
)
from testbed.environment.moon import moon_position_eic
from testbed.environment.orbit import (
    OrbitError,
    Satrec,
    TLEError,
    hermite_interpolate,
    orbit_period_s,
    parse_tle,
)
from testbed.environment.orbit_source import (
    Orbit,
    OrbitSample,
    SGP4Orbit,
    StaleTLEWarning,
    TabulatedOrbit,
    TwoBodyOrbit,
    as_orbit,
)
from testbed.environment.sun import sun_position_eic
from testbed.frames import normalize, orbit_rate, orc_dcm
from testbed.scenario import Scenario

FloatArray = NDArray[np.float64]

__all__ = [
    "EXTERNAL_FIELD_STREAM",
    "Environment",
    "EnvironmentPrecomputeError",
    "FieldModelError",
    "FieldModelExtrapolationWarning",
    "Orbit",
    "OrbitError",
    "OrbitSample",
    "SGP4Orbit",
    "StaleTLEWarning",
    "TLEError",
    "TabulatedOrbit",
    "TwoBodyOrbit",
    "as_orbit",
    "n_steps",
    "precompute",
    "start_time",
]

#: ``SeedSequence`` spawn key of the external-field stream (ASCII "EXTF"); other consumers of the scenario
#: seed must use other keys.
EXTERNAL_FIELD_STREAM = 0x45585446


class EnvironmentPrecomputeError(ValueError):
    """The environment cannot be precomputed (run length, non-finite result); the message names the field."""


def _matvec(A: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("nij,nj->ni", A, v)


@dataclass(frozen=True, eq=False)
class Environment:
    """Precomputed environment over N steps (see the module docstring for every field's model and shape).

    SI units: m, m/s, rad, rad/s, T, kg/m³. Frames: ``_i`` EIC (TEME), ``_o`` ORC (z nadir, y anti-normal).
    The ``_ref`` fields are what the onboard software knows (its own TLE, truncated IGRF). The arrays are
    read-only.
    """

    dt_s: float
    t_s: FloatArray
    jd: FloatArray
    fr: FloatArray
    r_i_m: FloatArray
    v_i_m_s: FloatArray
    rdot_i_m_s: FloatArray
    A_oi: FloatArray
    omega_o_rad_s: FloatArray
    gmst_rad: FloatArray
    sun_i_m: FloatArray
    sun_sat_i: FloatArray
    moon_i_m: FloatArray
    eclipse: NDArray[np.bool_]
    sunlit_fraction: FloatArray
    B_i_T: FloatArray
    density_kg_m3: FloatArray
    altitude_m: FloatArray
    r_i_ref_m: FloatArray
    v_i_ref_m_s: FloatArray
    A_oi_ref: FloatArray
    sun_o_ref: FloatArray
    mag_o_ref_T: FloatArray
    omega_o_ref_rad_s: FloatArray
    igrf_date: _dt.datetime
    eclipse_model: str

    @property
    def n(self) -> int:
        """Number of steps N."""
        return int(self.t_s.shape[0])

    @property
    def sun_o(self) -> FloatArray:
        """Truth unit sun direction (satellite → sun) in the truth ORC, shape (N, 3)."""
        return _matvec(self.A_oi, self.sun_sat_i)

    @property
    def mag_o_T(self) -> FloatArray:
        """Truth magnetic field in the truth ORC, T, shape (N, 3)."""
        return _matvec(self.A_oi, self.B_i_T)

    def orbit_at(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Truth position and velocity (EIC, m and m/s) at arbitrary times in ``[0, t_s[-1]]``.

        Cubic Hermite interpolation (:func:`.orbit.hermite_interpolate`) of ``r_i_m`` and ``rdot_i_m_s``
        (the derivative of the SGP4 position, not SGP4's velocity output, which differs from it by up to
        2.4 cm/s) between the bracketing steps — for the dynamics' RK4 stages (DESIGN.md, "Integration");
        within 0.02 mm of SGP4 at 1 s steps. At the steps themselves it returns ``r_i_m`` and
        ``rdot_i_m_s``.

        Parameters
        ----------
        t_s : array_like of shape (M,) or scalar
            Times from the run start, s.

        Returns
        -------
        r, v : ndarray of shape (M, 3) (or (3,) for a scalar)
        """
        t = np.asarray(t_s, dtype=np.float64)
        t_end = float(self.t_s[-1])
        if not np.all(np.isfinite(t)) or np.any(t < 0.0) or np.any(t > t_end * (1.0 + 1e-12)):
            raise ValueError(f"environment.orbit_at: times must lie in [0, {t_end}] s")
        if self.n == 1:
            shape = (*t.shape, 3)
            r0 = np.broadcast_to(self.r_i_m[0], shape).copy()
            return r0, np.broadcast_to(self.rdot_i_m_s[0], shape).copy()
        x = t / self.dt_s
        k = np.clip(np.floor(x).astype(np.int64), 0, self.n - 2)
        tau = x - k
        return hermite_interpolate(
            self.r_i_m[k], self.rdot_i_m_s[k], self.r_i_m[k + 1], self.rdot_i_m_s[k + 1], self.dt_s, tau
        )


def _truth_sat(scenario: Scenario) -> Satrec:
    return parse_tle(scenario.orbit.tle_line1, scenario.orbit.tle_line2, name="orbit.tle")


def n_steps(scenario: Scenario, sat: Satrec | None = None, *, period_s: float | None = None) -> int:
    """Number of steps N of a run.

    ``time.duration_s`` gives ``round(duration_s / dt_s)`` steps, ``time.n_orbits`` gives
    ``round(n_orbits · period / dt_s)``; neither gives one orbit, ``round(period / dt_s)`` (5,671 for the
    thesis preset), the period from the TLE's mean motion (:func:`.orbit.orbit_period_s`) or ``period_s``
    (an :class:`.orbit_source.Orbit`'s :meth:`~.orbit_source.Orbit.period_s`).

    Raises
    ------
    EnvironmentPrecomputeError
        If the run would have no step (length shorter than half a step).
    """
    tc = scenario.time
    if tc.duration_s is None:
        if period_s is None:
            period_s = orbit_period_s(sat if sat is not None else _truth_sat(scenario))
            where = "orbit.tle_line2 (mean motion)"
        else:
            where = "orbit (period)"
    if tc.duration_s is not None:
        length, field = tc.duration_s, "time.duration_s"
    elif tc.n_orbits is not None:
        length, field = tc.n_orbits * period_s, "time.n_orbits"
    else:
        length, field = period_s, where
    n = math.floor(length / tc.dt_s + 0.5)
    if n < 1:
        raise EnvironmentPrecomputeError(
            f"{field}: the run ({length!r} s) is shorter than half a step (time.dt_s = {tc.dt_s!r} s)"
        )
    return n


def start_time(scenario: Scenario, sat: Satrec | None = None) -> tuple[float, float]:
    """Run start as (whole, fraction) Julian date: ``time.start_jd`` or the TLE epoch (``jdsatepoch + F``)."""
    if scenario.time.start_jd is None:
        sat = sat if sat is not None else _truth_sat(scenario)
        return float(sat.jdsatepoch), float(sat.jdsatepochF)
    whole = math.floor(scenario.time.start_jd)
    return float(whole), float(scenario.time.start_jd - whole)


def _check_finite(fields: dict[str, np.ndarray], t_s: FloatArray) -> None:
    for name, arr in fields.items():
        if arr.dtype.kind != "f":
            continue
        ok = np.isfinite(arr)
        if not np.all(ok):
            k = int(np.flatnonzero(~ok.reshape(arr.shape[0], -1).all(axis=1))[0])
            raise EnvironmentPrecomputeError(f"environment.{name}: non-finite value at step {k} (t = {t_s[k]!r} s)")


class _Timer:
    def __init__(self, timings: dict[str, float] | None) -> None:
        self.timings = timings
        self.t = time.perf_counter()

    def lap(self, key: str) -> None:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings[key] = self.timings.get(key, 0.0) + (now - self.t)
        self.t = now


def precompute(
    scenario: Scenario,
    *,
    orbit: Orbit | tuple | Callable | None = None,
    onboard_orbit: Orbit | tuple | Callable | None = None,
    timings: dict[str, float] | None = None,
) -> Environment:
    """Compute the whole environment of a scenario, vectorised over all N steps.

    Parameters
    ----------
    scenario : testbed.scenario.Scenario
    orbit : testbed.environment.orbit_source.Orbit, (t_s, r, v) tuple or callable, optional
        The truth orbit. ``None`` = SGP4 of the scenario's TLE (``orbit.tle_line1/2``). Any other source
        (:class:`.orbit_source.TwoBodyOrbit`, :class:`.orbit_source.TabulatedOrbit`, arrays or a function
        ``t -> (r, v)``, :func:`.orbit_source.as_orbit`) replaces it; the run
        still starts at ``time.start_jd`` (default the scenario TLE's epoch), which dates the sun, moon,
        Earth rotation and field model, and the run length in orbits uses the source's period.
    onboard_orbit : Orbit, optional
        What the onboard software believes. ``None`` = the truth orbit, unless the scenario sets a distinct
        onboard TLE (``orbit.onboard_tle_line1/2``), whose SGP4 is then used.
    timings : dict, optional
        If given, filled with the wall time (s) of each component: ``sgp4`` (the orbit sources),
        ``frames``, ``sun``, ``moon``, ``eclipse``, ``igrf_truth``, ``igrf_onboard``, ``density`` (for the
        benchmark; with truth and onboard fields evaluated together, ``igrf_truth`` holds both).

    Returns
    -------
    Environment

    Warns
    -----
    StaleTLEWarning
        An SGP4 orbit whose TLE epoch is more than :data:`.orbit_source.TLE_AGE_WARN_DAYS` from the run start.
    FieldModelExtrapolationWarning
        ``environment.field_model = "igrf-extrapolated"`` and the run lies past the IGRF model's end.

    Raises
    ------
    TLEError
        Malformed truth or onboard TLE (names ``orbit.tle_line1`` etc.).
    OrbitError
        SGP4 error code at some step (decayed/invalid orbit; names the code and the first failing epoch),
        or a tabulated orbit that does not cover the run.
    FieldModelError
        Run dates outside the IGRF model's validity with ``field_model = "igrf"`` (names ``time.start_jd``
        or the TLE epoch), or before its first epoch.
    EnvironmentPrecomputeError
        No step in the run, or a non-finite result (names the field and step).
    """
    clock = _Timer(timings)
    env_cfg = scenario.environment
    dt_s = float(scenario.time.dt_s)
    sat = _truth_sat(scenario)
    truth_orbit = SGP4Orbit(scenario.orbit.tle_line1, scenario.orbit.tle_line2) if orbit is None else as_orbit(orbit)
    if onboard_orbit is not None:
        onboard_orbit = as_orbit(onboard_orbit)
    n = n_steps(scenario, sat, period_s=None if orbit is None else truth_orbit.period_s())
    jd0, fr0 = start_time(scenario, sat)
    t_s = np.arange(n, dtype=np.float64) * dt_s
    jd = np.full(n, jd0)
    fr = fr0 + t_s / 86400.0
    # the cheap validity check first: the field coefficients are taken at the start date
    date = jd_to_datetime(jd0, fr0)
    if scenario.time.start_jd is not None:
        where = "time.start_jd"
    else:
        where = "orbit.tle_line1 (TLE epoch; time.start_jd unset)"
    extrapolate = env_cfg.field_model == "igrf-extrapolated"
    end = jd_to_datetime(jd[-1], fr[-1])
    if extrapolate:
        warn_if_extrapolated(date, end, where)
    check_igrf_date(date, where, extrapolate=extrapolate)
    check_igrf_date(end, f"{where} + run length (run end)", extrapolate=extrapolate)

    # ---- truth and onboard orbits
    truth = truth_orbit.sample(t_s, (jd0, fr0))
    r, v, rdot = truth.r, truth.v, truth.rdot
    ob = scenario.orbit
    same_orbit = onboard_orbit is None and (
        ob.onboard_tle_line1 is None or (ob.onboard_tle_line1 == ob.tle_line1 and ob.onboard_tle_line2 == ob.tle_line2)
    )
    if same_orbit:
        r_ref, v_ref = r, v
    else:
        if onboard_orbit is None:
            onboard_orbit = SGP4Orbit(ob.onboard_tle_line1, ob.onboard_tle_line2, name="orbit.onboard_tle")
        ref = onboard_orbit.sample(t_s, (jd0, fr0))
        r_ref, v_ref = ref.r, ref.v
    clock.lap("sgp4")

    # ---- frames
    A_oi = orc_dcm(r, v)
    omega_o = orbit_rate(r, v)
    if same_orbit:
        A_oi_ref, omega_ref = A_oi, omega_o
    else:
        A_oi_ref, omega_ref = orc_dcm(r_ref, v_ref), orbit_rate(r_ref, v_ref)
    gmst = gmst_rad(jd, fr)
    clock.lap("frames")

    # ---- sun and moon (the same analytic models onboard)
    sun_i = sun_position_eic(jd, fr)
    sun_sat = normalize(sun_i - r, "environment.sun_sat_i")
    sun_o_ref = _matvec(A_oi_ref, sun_sat if same_orbit else normalize(sun_i - r_ref, "sun_o_ref"))
    clock.lap("sun")
    moon_i = moon_position_eic(jd, fr)
    clock.lap("moon")

    # ---- shadow
    nu = sunlit_fraction(r, sun_i)
    eclipse = sun_centre_hidden(r, sun_i) if env_cfg.eclipse_model == "cylindrical" else nu < 1.0
    clock.lap("eclipse")

    # ---- magnetic field: truth and onboard, coefficients at the start date, on a coarse node grid
    # (cubic spline in time, ≤ 1 nT) and, on the same orbit, one Legendre evaluation for both degrees
    kw = dict(name=where, extrapolate=extrapolate)
    deg_truth, deg_ref = env_cfg.igrf_truth_max_degree, env_cfg.igrf_onboard_max_degree
    if same_orbit:
        B_i, B_ref = igrf_eic_interpolated(r, gmst, t_s, date, (deg_truth, deg_ref), **kw)
    else:
        (B_i,) = igrf_eic_interpolated(r, gmst, t_s, date, (deg_truth,), **kw)
    if env_cfg.external_field_nT > 0.0:
        rng = np.random.default_rng(np.random.SeedSequence(scenario.seed, spawn_key=(EXTERNAL_FIELD_STREAM,)))
        B_i = B_i + external_field_eic(t_s, env_cfg.external_field_nT, rng)
    clock.lap("igrf_truth")
    if not same_orbit:
        (B_ref,) = igrf_eic_interpolated(r_ref, gmst, t_s, date, (deg_ref,), **kw)
    mag_o_ref = _matvec(A_oi_ref, B_ref)
    clock.lap("igrf_onboard")

    # ---- atmosphere
    h = altitude_m(r)
    try:
        rho = density_kg_m3(h)
    except ValueError as exc:
        raise EnvironmentPrecomputeError(f"environment.altitude_m: {exc}") from exc
    if env_cfg.halve_density_in_eclipse:
        rho = np.where(eclipse, 0.5 * rho, rho)
    if env_cfg.density_scale != 1.0:  # a run's density-model error (testbed.dispersions)
        rho = rho * env_cfg.density_scale
    clock.lap("density")

    fields: dict[str, np.ndarray] = {
        "t_s": t_s,
        "jd": jd,
        "fr": fr,
        "r_i_m": r,
        "v_i_m_s": v,
        "rdot_i_m_s": rdot,
        "A_oi": A_oi,
        "omega_o_rad_s": omega_o,
        "gmst_rad": gmst,
        "sun_i_m": sun_i,
        "sun_sat_i": sun_sat,
        "moon_i_m": moon_i,
        "eclipse": eclipse,
        "sunlit_fraction": nu,
        "B_i_T": B_i,
        "density_kg_m3": rho,
        "altitude_m": h,
        "r_i_ref_m": r_ref,
        "v_i_ref_m_s": v_ref,
        "A_oi_ref": A_oi_ref,
        "sun_o_ref": sun_o_ref,
        "mag_o_ref_T": mag_o_ref,
        "omega_o_ref_rad_s": omega_ref,
    }
    _check_finite(fields, t_s)
    for arr in fields.values():
        arr.flags.writeable = False
    return Environment(dt_s=dt_s, igrf_date=date, eclipse_model=env_cfg.eclipse_model, **fields)
