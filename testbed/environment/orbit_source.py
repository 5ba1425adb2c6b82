"""Orbit sources: where a run's positions and velocities come from (SGP4 from a TLE, two-body, a table).

Every source is an :class:`Orbit`: :meth:`Orbit.sample` returns EIC position ``r`` (m), velocity ``v``
(m/s) and the time derivative of the position ``rdot`` (m/s) at times ``t_s`` from the run start. ``rdot``
is what the cubic Hermite interpolation of the dynamics' RK4 stages uses
(:func:`testbed.environment.orbit.hermite_interpolate`, :func:`testbed.kernels.hermite_position`); it equals
``v`` except for SGP4, whose velocity output differs from the derivative of its position by up to 2.4 cm/s
(:func:`testbed.environment.orbit.position_rate`).

* :class:`SGP4Orbit` — SGP4 of a TLE (the scenario's default, :func:`testbed.environment.precompute`
  builds it from ``orbit.tle_line1/2``). Warns (:class:`StaleTLEWarning`) when the run starts more than
  :data:`TLE_AGE_WARN_DAYS` from the TLE epoch.
* :class:`TwoBodyOrbit` — point-mass Keplerian motion from ``r0, v0`` or classical elements (elliptic
  orbits), propagated in closed form by the f and g functions of the eccentric-anomaly difference
  (Vallado 2013 §2.3, Algorithm 8 in its elliptic form; Battin 1999 §4.3). The same physics Basilisk
  integrates with a point-mass Earth (``tests/test_dynamics.py`` reproduces its trajectory).
* :class:`TabulatedOrbit` — an ephemeris given as arrays ``(t, r, v)`` (another simulator's output, a
  precise orbit product), interpolated by cubic Hermite between the samples: exact position and velocity
  at the samples, error ≤ Δt⁴ |r⁽⁴⁾| / 384 between them (0.27 mm at 10 s spacing in LEO, 3e-8 m at 1 s).

Times are seconds from the run start; the absolute start (Julian date, whole part plus fraction) is
passed to :meth:`Orbit.sample` for the sources that need it (SGP4) and is ignored by the others.
"""

from __future__ import annotations

import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from testbed.environment.orbit import (
    OrbitError,
    Satrec,
    hermite_interpolate,
    orbit_period_s,
    parse_tle,
    position_rate,
    propagate,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "MU_EARTH_M3_S2",
    "TLE_AGE_WARN_DAYS",
    "CallableOrbit",
    "Orbit",
    "OrbitSample",
    "SGP4Orbit",
    "StaleTLEWarning",
    "TabulatedOrbit",
    "TwoBodyOrbit",
    "as_orbit",
]

MU_EARTH_M3_S2 = 3.986004418e14  # WGS-84/EGM-96 (Vallado 2013), the same constant as testbed.dynamics
#: A run starting further than this from its TLE's epoch gets a :class:`StaleTLEWarning`. SGP4's along-track
#: error grows by ~1–3 km per day from the epoch in LEO (Vallado et al. 2006; Vallado 2013 §9.8), so after
#: 30 days it is tens of km (≈ 0.3–0.8° of orbit phase, more in the magnetic-field and sun-vector references
#: than the sensors' noise) — the TLE no longer describes the run's orbit.
TLE_AGE_WARN_DAYS = 30.0


class StaleTLEWarning(UserWarning):
    """The run's epoch is far from its TLE's epoch (SGP4 accuracy degrades by ~1–3 km/day)."""


class OrbitSample(NamedTuple):
    """EIC position (m), velocity (m/s) and derivative of the position (m/s), each (N, 3)."""

    r: FloatArray
    v: FloatArray
    rdot: FloatArray


class Orbit(ABC):
    """A source of the orbit: EIC positions and velocities at times from the run start."""

    @abstractmethod
    def sample(self, t_s: ArrayLike, start_jd: tuple[float, float] | None = None) -> OrbitSample:
        """Position, velocity and position derivative at ``t_s`` (N,) s from the run start (EIC, SI).

        ``start_jd`` is the run start as (whole, fraction) Julian date (UTC), used by sources tied to an
        absolute epoch (SGP4; ``None`` = the TLE epoch); the others ignore it.
        """

    @abstractmethod
    def period_s(self) -> float:
        """Orbit period, s (for ``time.n_orbits`` and the default one-orbit run length)."""


def _osculating_period_s(r: FloatArray, v: FloatArray, mu: float, name: str) -> float:
    rn = float(np.sqrt(r @ r))
    energy = 0.5 * float(v @ v) - mu / rn
    if not energy < 0.0:
        raise OrbitError(f"{name}: the orbit is not elliptic (specific energy {energy!r} J/kg ≥ 0)")
    a = -mu / (2.0 * energy)
    return 2.0 * math.pi * math.sqrt(a**3 / mu)


def _times(t_s: ArrayLike, name: str) -> FloatArray:
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise ValueError(f"{name}: times must be a finite 1-D array")
    return t


class SGP4Orbit(Orbit):
    """SGP4 (``sgp4`` package, WGS-72) of a two-line element set; EIC = TEME.

    Parameters
    ----------
    line1, line2 : str
        The TLE (validated by :func:`testbed.environment.orbit.parse_tle`).
    name : str
        Field name in error messages (``orbit.tle``).
    """

    def __init__(self, line1: str, line2: str, *, name: str = "orbit.tle") -> None:
        self.line1, self.line2, self.name = line1, line2, name
        self.sat: Satrec = parse_tle(line1, line2, name=name)

    def epoch_jd(self) -> tuple[float, float]:
        """TLE epoch as (whole, fraction) Julian date."""
        return float(self.sat.jdsatepoch), float(self.sat.jdsatepochF)

    def period_s(self) -> float:
        return orbit_period_s(self.sat)

    def sample(self, t_s: ArrayLike, start_jd: tuple[float, float] | None = None) -> OrbitSample:
        t = _times(t_s, self.name)
        jd0, fr0 = self.epoch_jd() if start_jd is None else start_jd
        age = abs((jd0 - self.sat.jdsatepoch) + (fr0 - self.sat.jdsatepochF))
        if age > TLE_AGE_WARN_DAYS:
            warnings.warn(
                f"{self.name}: the run starts {age:.1f} days from the TLE epoch (more than "
                f"{TLE_AGE_WARN_DAYS:g} days; SGP4 drifts by ~1–3 km/day): use a TLE near time.start_jd",
                StaleTLEWarning,
                stacklevel=2,
            )
        jd = np.full(t.shape, jd0)
        fr = fr0 + t / 86400.0
        r, v = propagate(self.sat, jd, fr, name=self.name)
        return OrbitSample(r, v, position_rate(self.sat, jd, fr, name=self.name))


def _kepler_fg(
    r0: FloatArray, v0: FloatArray, mu: float, t: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Two-body r, v at times ``t`` after (r0, v0) by the f and g functions of ΔE (elliptic orbits)."""
    r0n = math.sqrt(float(r0 @ r0))
    v2 = float(v0 @ v0)
    a = 1.0 / (2.0 / r0n - v2 / mu)
    n = math.sqrt(mu / a**3)
    sig0 = float(r0 @ v0) / math.sqrt(mu)  # σ0 = r0·v0 / √μ
    sa = math.sqrt(a)
    c1 = 1.0 - r0n / a  # e cos E0
    c2 = sig0 / sa  # e sin E0
    M = n * t
    # Kepler's equation in difference form: M = ΔE − c1 sin ΔE + c2 (1 − cos ΔE); Newton from ΔE = M
    dE = M.copy()
    for _ in range(50):
        s, c = np.sin(dE), np.cos(dE)
        f = dE - c1 * s + c2 * (1.0 - c) - M
        step = f / (1.0 - c1 * c + c2 * s)
        dE -= step
        if np.max(np.abs(step)) < 1e-15 * max(1.0, float(np.max(np.abs(M)))):
            break
    else:  # pragma: no cover - Newton converges quadratically for e < 1
        raise OrbitError("orbit: Kepler's equation did not converge")
    s, c = np.sin(dE), np.cos(dE)
    r = a + (r0n - a) * c + sig0 * sa * s
    f = 1.0 - a / r0n * (1.0 - c)
    g = t - (dE - s) / n
    fd = -math.sqrt(mu * a) / (r * r0n) * s
    gd = 1.0 - a / r * (1.0 - c)
    return f[:, None] * r0 + g[:, None] * v0, fd[:, None] * r0 + gd[:, None] * v0


class TwoBodyOrbit(Orbit):
    """Keplerian (point-mass) orbit from an initial state, propagated in closed form.

    Parameters
    ----------
    r0_m, v0_m_s : array_like (3,)
        EIC position (m) and velocity (m/s) at the run start (t = 0). Elliptic orbits only.
    mu_m3_s2 : float
        Gravitational parameter (default WGS-84's Earth, 3.986004418e14).

    Notes
    -----
    r(t) = f r0 + g v0, v(t) = ḟ r0 + ġ v0 with the eccentric-anomaly difference ΔE from Kepler's
    equation ``n t = ΔE − (1 − r0/a) sin ΔE + σ0/√a (1 − cos ΔE)``, σ0 = r0·v0/√μ (Newton to 1e-15 rad):
    ``f = 1 − a/r0 (1 − cos ΔE)``, ``g = t − (ΔE − sin ΔE)/n``, ``ḟ = −√(μa) sin ΔE/(r r0)``,
    ``ġ = 1 − a/r (1 − cos ΔE)``.
    """

    def __init__(self, r0_m: ArrayLike, v0_m_s: ArrayLike, mu_m3_s2: float = MU_EARTH_M3_S2) -> None:
        self.r0 = np.array(r0_m, dtype=np.float64).reshape(3)
        self.v0 = np.array(v0_m_s, dtype=np.float64).reshape(3)
        self.mu_m3_s2 = float(mu_m3_s2)
        if not (np.all(np.isfinite(self.r0)) and np.all(np.isfinite(self.v0))):
            raise OrbitError("orbit.r0_m/v0_m_s: must be finite")
        if not self.mu_m3_s2 > 0.0:
            raise OrbitError(f"orbit.mu_m3_s2: must be > 0, got {mu_m3_s2!r}")
        self._period = _osculating_period_s(self.r0, self.v0, self.mu_m3_s2, "orbit.r0_m/v0_m_s")

    @classmethod
    def from_elements(
        cls,
        a_m: float,
        e: float,
        inclination_deg: float,
        raan_deg: float,
        arg_perigee_deg: float,
        true_anomaly_deg: float,
        mu_m3_s2: float = MU_EARTH_M3_S2,
    ) -> TwoBodyOrbit:
        """From classical elements at t = 0 (semi-major axis m, eccentricity 0 ≤ e < 1, angles deg)."""
        if not 0.0 <= e < 1.0:
            raise OrbitError(f"orbit.e: must be in [0, 1) (elliptic), got {e!r}")
        if not a_m > 0.0:
            raise OrbitError(f"orbit.a_m: must be > 0, got {a_m!r}")
        i, raan, w, nu = np.radians([inclination_deg, raan_deg, arg_perigee_deg, true_anomaly_deg])
        p = a_m * (1.0 - e * e)
        r_pf = p / (1.0 + e * math.cos(nu)) * np.array([math.cos(nu), math.sin(nu), 0.0])
        v_pf = math.sqrt(mu_m3_s2 / p) * np.array([-math.sin(nu), e + math.cos(nu), 0.0])
        cO, sO, ci, si, cw, sw = math.cos(raan), math.sin(raan), math.cos(i), math.sin(i), math.cos(w), math.sin(w)
        R = np.array([
            [cO * cw - sO * sw * ci, -cO * sw - sO * cw * ci, sO * si],
            [sO * cw + cO * sw * ci, -sO * sw + cO * cw * ci, -cO * si],
            [sw * si, cw * si, ci],
        ])
        return cls(R @ r_pf, R @ v_pf, mu_m3_s2)

    def period_s(self) -> float:
        return self._period

    def sample(self, t_s: ArrayLike, start_jd: tuple[float, float] | None = None) -> OrbitSample:
        t = _times(t_s, "orbit")
        r, v = _kepler_fg(self.r0, self.v0, self.mu_m3_s2, t)
        return OrbitSample(r, v, v)


class TabulatedOrbit(Orbit):
    """An ephemeris given as arrays, cubic-Hermite interpolated (:func:`.orbit.hermite_interpolate`).

    Parameters
    ----------
    t_s : array_like (M,)
        Strictly increasing sample times, s from the run start (M ≥ 2).
    r_m, v_m_s : array_like (M, 3)
        EIC position (m) and velocity (m/s) at the samples; ``v`` must be the derivative of ``r`` (for an
        SGP4 table use :func:`.orbit.position_rate`, not SGP4's velocity).
    mu_m3_s2 : float
        Only for :meth:`period_s` (osculating period of the first sample).
    """

    def __init__(
        self, t_s: ArrayLike, r_m: ArrayLike, v_m_s: ArrayLike, mu_m3_s2: float = MU_EARTH_M3_S2
    ) -> None:
        self.t = np.array(t_s, dtype=np.float64).reshape(-1)
        self.r = np.array(r_m, dtype=np.float64)
        self.v = np.array(v_m_s, dtype=np.float64)
        m = self.t.shape[0]
        if m < 2 or self.r.shape != (m, 3) or self.v.shape != (m, 3):
            raise OrbitError(
                f"orbit.table: need t (M,), r and v (M, 3) with M ≥ 2, got {self.t.shape}, {self.r.shape}, "
                f"{self.v.shape}"
            )
        if not (np.all(np.isfinite(self.t)) and np.all(np.isfinite(self.r)) and np.all(np.isfinite(self.v))):
            raise OrbitError("orbit.table: t, r and v must be finite")
        if not np.all(np.diff(self.t) > 0.0):
            raise OrbitError("orbit.table.t_s: must be strictly increasing")
        self.mu_m3_s2 = float(mu_m3_s2)

    def period_s(self) -> float:
        return _osculating_period_s(self.r[0], self.v[0], self.mu_m3_s2, "orbit.table")

    def sample(self, t_s: ArrayLike, start_jd: tuple[float, float] | None = None) -> OrbitSample:
        t = _times(t_s, "orbit.table")
        lo, hi = self.t[0], self.t[-1]
        span = max(1.0, abs(hi))
        if np.any(t < lo - 1e-9 * span) or np.any(t > hi + 1e-9 * span):
            raise OrbitError(
                f"orbit.table: times {float(t.min())!r}..{float(t.max())!r} s leave the table's range "
                f"{float(lo)!r}..{float(hi)!r} s"
            )
        k = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, self.t.shape[0] - 2)
        dt = self.t[k + 1] - self.t[k]
        r, v = hermite_interpolate(self.r[k], self.v[k], self.r[k + 1], self.v[k + 1], dt, (t - self.t[k]) / dt)
        return OrbitSample(r, v, v)


class CallableOrbit(Orbit):
    """An orbit given as a function ``f(t_s) -> (r (N, 3) m, v (N, 3) m/s)`` vectorised over times (N,)."""

    def __init__(
        self, fn: Callable[[FloatArray], tuple[ArrayLike, ArrayLike]], mu_m3_s2: float = MU_EARTH_M3_S2
    ) -> None:
        self.fn = fn
        self.mu_m3_s2 = float(mu_m3_s2)

    def period_s(self) -> float:
        s = self.sample(np.zeros(1))
        return _osculating_period_s(s.r[0], s.v[0], self.mu_m3_s2, "orbit")

    def sample(self, t_s: ArrayLike, start_jd: tuple[float, float] | None = None) -> OrbitSample:
        t = _times(t_s, "orbit")
        r, v = (np.asarray(x, dtype=np.float64).reshape(t.shape[0], 3) for x in self.fn(t))
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(v))):
            raise OrbitError("orbit: the orbit function returned a non-finite state")
        return OrbitSample(r, v, v)


def as_orbit(orbit: object, mu_m3_s2: float = MU_EARTH_M3_S2) -> Orbit:
    """An :class:`Orbit` from an ``Orbit``, a ``(t_s, r_m, v_m_s)`` tuple (:class:`TabulatedOrbit`) or a
    callable ``t -> (r, v)`` (:class:`CallableOrbit`)."""
    if isinstance(orbit, Orbit):
        return orbit
    if isinstance(orbit, tuple | list) and len(orbit) == 3:
        return TabulatedOrbit(*orbit, mu_m3_s2=mu_m3_s2)
    if callable(orbit):
        return CallableOrbit(orbit, mu_m3_s2)
    raise TypeError(
        f"orbit: expected an Orbit, a (t_s, r_m, v_m_s) tuple or a callable t -> (r, v), got {type(orbit).__name__}"
    )
