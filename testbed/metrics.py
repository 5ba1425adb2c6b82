"""Estimation metrics (DESIGN.md "Metrics"), each defined once, vectorised over time (and seeds).

Inputs are arrays over steps: quaternions ``(N, 4)`` (scalar last), rates ``(N, 3)`` (rad/s), covariances
``(N, 6, 6)`` of the common error ``[δθ, δω]`` (body-frame small angle, :func:`testbed.attitude.attitude_error`),
per-sensor NIS ``(N,)`` with NaN where a sensor was not used. Angles out are in degrees, times in seconds.

=======================  ==================================================================================
metric                   definition
=======================  ==================================================================================
attitude error angle     rotation angle of ``A_true A_estᵀ`` (deg)
summary                  RMS, 95th percentile and maximum of an error over a mask
NEES                     ``eᵀ P⁻¹ e`` with ``e = [attitude_error(q_true, q_est), ω_true − ω_est]`` (6 dof)
ANEES                    mean NEES over all steps (and seeds) divided by the dimension (≈ 1 if consistent)
band fraction            mean over M seeds per step; fraction of steps inside the two-sided (1−α) χ² band
                         for M·dof degrees of freedom, divided by M (NEES: 6 dof; NIS: 2 per direction sensor)
estimation metric        thesis: angle between ``A_true v`` and ``A_est v``, ``v = [0, 0.707, 0.707]`` (deg)
pointing metric          thesis: the same between the commanded attitude ``q_c`` and the truth (deg)
diverged                 error above 30° for more than 60 s, or any non-finite estimate
time to recover          from the anomaly's end until the error stays below 3× the nominal RMS (of the same
                         pipeline) for 60 s (s); ``inf`` if it never does
=======================  ==================================================================================
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from testbed.attitude import angle_between_attitudes_deg, attitude_error, quat_to_dcm

FloatArray = NDArray[np.float64]

__all__ = [
    "DIVERGENCE_DEG",
    "DIVERGENCE_HOLD_S",
    "RECOVERY_FACTOR",
    "RECOVERY_HOLD_S",
    "THESIS_METRIC_VECTOR",
    "anees",
    "attitude_error_deg",
    "chi2_band",
    "diverged",
    "estimation_metric_deg",
    "events",
    "independent_directions",
    "nees",
    "nees_band_fraction",
    "nis_band_fraction",
    "per_event_rms_deg",
    "phase_rms_deg",
    "pointing_metric_deg",
    "summary",
    "time_to_recover_s",
]

THESIS_METRIC_VECTOR = np.array([0.0, 0.707, 0.707])  # thesis estimation/pointing metric vector (ORC)
DIVERGENCE_DEG = 30.0
DIVERGENCE_HOLD_S = 60.0
RECOVERY_FACTOR = 3.0
RECOVERY_HOLD_S = 60.0


def attitude_error_deg(q_true: ArrayLike, q_est: ArrayLike) -> FloatArray:
    """Attitude error angle (deg): rotation angle of ``A(q_true) A(q_est)ᵀ``; shape (...,)."""
    return angle_between_attitudes_deg(q_true, q_est)


def _mask(n: int, mask: ArrayLike | None) -> NDArray[np.bool_]:
    if mask is None:
        return np.ones(n, dtype=bool)
    m = np.asarray(mask, dtype=bool)
    if m.shape != (n,):
        raise ValueError(f"mask: must have shape ({n},), got {m.shape}")
    return m


def summary(err: ArrayLike, mask: ArrayLike | None = None) -> dict[str, float]:
    """RMS, 95th percentile and maximum of ``err`` (N,) over ``mask`` (N,) bool (NaN when it selects nothing).

    Returns
    -------
    dict with keys ``rms``, ``p95``, ``max``, ``n``
    """
    e = np.asarray(err, dtype=float)
    x = e[_mask(e.shape[0], mask)]
    if x.size == 0:
        return {"rms": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    return {"rms": float(np.sqrt(np.mean(x * x))), "p95": float(np.percentile(x, 95.0)), "max": float(x.max()),
            "n": int(x.size)}


def nees(q_true: ArrayLike, omega_true: ArrayLike, q_est: ArrayLike, omega_est: ArrayLike,
         P: ArrayLike) -> FloatArray:
    """Normalised estimation error squared per step (6 dof).

    Parameters
    ----------
    q_true, q_est : array_like (..., 4)
    omega_true, omega_est : array_like (..., 3), rad/s
    P : array_like (..., 6, 6)
        Covariance of ``[δθ, δω]`` (rad², rad²/s²).

    Returns
    -------
    ndarray (...,)
        ``eᵀ P⁻¹ e`` (by a linear solve, not an inverse); NaN where P is singular or not finite.
    """
    e = np.concatenate([attitude_error(q_true, q_est),
                        np.asarray(omega_true, dtype=float) - np.asarray(omega_est, dtype=float)], axis=-1)
    P = np.asarray(P, dtype=float)
    out = np.full(e.shape[:-1], np.nan)
    ok = np.all(np.isfinite(P), axis=(-2, -1)) & np.all(np.isfinite(e), axis=-1)
    if np.any(ok):
        x = np.linalg.solve(P[ok], e[ok][..., None])[..., 0]
        out[ok] = np.sum(e[ok] * x, axis=-1)
    return out


def anees(nees_values: ArrayLike, dof: int = 6) -> float:
    """Average NEES over all finite entries (steps and seeds), divided by ``dof`` (≈ 1 when consistent)."""
    x = np.asarray(nees_values, dtype=float)
    return float(np.nanmean(x) / dof)


def chi2_band(n_runs: ArrayLike, dof: int, alpha: float = 0.05) -> tuple[FloatArray, FloatArray]:
    """Two-sided ``(1 − α)`` band of the mean of ``n_runs`` χ²(dof) variables: ``χ²_{n·dof}(α/2, 1−α/2)/n``."""
    n = np.asarray(n_runs, dtype=float)
    from scipy import stats  # here, not at import: scipy.stats costs ~0.5 s (a study's --help imports this)

    lo = stats.chi2.ppf(alpha / 2.0, n * dof) / n
    hi = stats.chi2.ppf(1.0 - alpha / 2.0, n * dof) / n
    return lo, hi


def _band_fraction(values: ArrayLike, dof: int, alpha: float, mask: ArrayLike | None) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    if v.ndim == 1:
        v = v[None, :]
    finite = np.isfinite(v)
    m = finite.sum(axis=0)
    sel = _mask(v.shape[1], mask) & (m > 0)
    if not np.any(sel):
        return {"fraction": float("nan"), "below": float("nan"), "above": float("nan"), "n_steps": 0,
                "mean": float("nan")}
    mean = np.where(finite, v, 0.0).sum(axis=0)[sel] / m[sel]
    lo, hi = chi2_band(m[sel], dof, alpha)
    return {"fraction": float(np.mean((mean >= lo) & (mean <= hi))), "below": float(np.mean(mean < lo)),
            "above": float(np.mean(mean > hi)), "n_steps": int(sel.sum()), "mean": float(np.mean(mean))}


def nees_band_fraction(nees_values: ArrayLike, dof: int = 6, alpha: float = 0.05,
                       mask: ArrayLike | None = None) -> dict[str, float]:
    """Consistency over seeds: per step the mean NEES over the M runs, against the χ² band for M·dof.

    Parameters
    ----------
    nees_values : array_like (M, N) or (N,)
        NEES of M runs (seeds) over the same N steps; NaN entries are left out of that step's mean.
    dof : int
    alpha : float
        Two-sided band ``[α/2, 1 − α/2]``.
    mask : array_like (N,) of bool or None
        Steps to judge (e.g. after the initial convergence).

    Returns
    -------
    dict
        ``fraction`` of judged steps inside the band, ``below``/``above`` fractions, ``n_steps``, and
        ``mean`` (the mean of the per-step averages).
    """
    return _band_fraction(nees_values, dof, alpha, mask)


def nis_band_fraction(nis_values: ArrayLike, dof: int = 2, alpha: float = 0.05,
                      mask: ArrayLike | None = None) -> dict[str, float]:
    """:func:`nees_band_fraction` for one sensor's NIS (M, N), 2 dof per direction sensor; steps where the
    sensor was used in no run are left out, the others use the number of runs that used it."""
    return _band_fraction(nis_values, dof, alpha, mask)


def _body_vectors(q: ArrayLike, v: ArrayLike) -> FloatArray:
    return np.einsum("...ij,j->...i", quat_to_dcm(q), np.asarray(v, dtype=float))


def _angle_deg(a: FloatArray, b: FloatArray) -> FloatArray:
    c = np.cross(a, b)
    return np.degrees(np.arctan2(np.sqrt(np.sum(c * c, axis=-1)), np.sum(a * b, axis=-1)))


def estimation_metric_deg(q_true: ArrayLike, q_est: ArrayLike, v: ArrayLike = THESIS_METRIC_VECTOR) -> FloatArray:
    """Thesis estimation metric (deg): angle between ``A(q_true) v`` and ``A(q_est) v``; shape (...,)."""
    return _angle_deg(_body_vectors(q_true, v), _body_vectors(q_est, v))


def pointing_metric_deg(q_c: ArrayLike, q_true: ArrayLike, v: ArrayLike = THESIS_METRIC_VECTOR) -> FloatArray:
    """Thesis pointing metric (deg): angle between ``A(q_c) v`` and ``A(q_true) v``; shape (...,)."""
    return _angle_deg(_body_vectors(q_c, v), _body_vectors(q_true, v))


def _runs(flag: NDArray[np.bool_]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Start and end (exclusive) indices of the maximal runs of True."""
    f = np.concatenate([[False], flag, [False]]).astype(np.int8)
    d = np.diff(f)
    return np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]


def diverged(err_deg: ArrayLike, dt_s: float, q_est: ArrayLike | None = None, omega_est: ArrayLike | None = None,
             threshold_deg: float = DIVERGENCE_DEG, hold_s: float = DIVERGENCE_HOLD_S) -> bool:
    """True if the error exceeds ``threshold_deg`` for more than ``hold_s`` (consecutive steps of ``dt_s``),
    or if the error or any estimate given is not finite."""
    e = np.asarray(err_deg, dtype=float)
    for x in (e, q_est, omega_est):
        if x is not None and not np.all(np.isfinite(np.asarray(x, dtype=float))):
            return True
    starts, ends = _runs(e > threshold_deg)
    return bool(np.any((ends - starts) * dt_s > hold_s))


def time_to_recover_s(err_deg: ArrayLike, t_s: ArrayLike, anomaly_end_s: float, nominal_rms_deg: float,
                      factor: float = RECOVERY_FACTOR, hold_s: float = RECOVERY_HOLD_S) -> float:
    """Time (s) from ``anomaly_end_s`` until the error stays below ``factor × nominal_rms_deg`` for ``hold_s``.

    The recovery instant is the first step at or after the anomaly's end from which the error is below the
    threshold at every step of the following ``hold_s`` (inclusive window). Returns ``inf`` if that never
    happens within the run (including a run that ends less than ``hold_s`` after the last good start).
    """
    e = np.asarray(err_deg, dtype=float)
    t = np.asarray(t_s, dtype=float)
    good = np.isfinite(e) & (e < factor * nominal_rms_deg)
    starts, ends = _runs(good)
    for s, en in zip(starts, ends, strict=True):
        if en <= 0 or t[en - 1] < anomaly_end_s:
            continue
        s0 = max(s, int(np.searchsorted(t, anomaly_end_s, side="left")))
        if t[en - 1] - t[s0] >= hold_s:
            return float(t[s0] - anomaly_end_s)
    return float("inf")


def phase_rms_deg(err_deg: ArrayLike, eclipse: ArrayLike, mask: ArrayLike | None = None) -> dict[str, float]:
    """RMS error (deg) in sunlight and in eclipse separately, over the steps of ``mask``.

    Parameters
    ----------
    err_deg, eclipse : array_like of shape (N,)
    mask : array_like of bool, shape (N,), or None (all steps)

    Returns
    -------
    dict with ``sunlit_rms``, ``eclipse_rms`` (NaN where the phase has no step in ``mask``) and the step counts
    ``sunlit_n``, ``eclipse_n``.
    """
    e = np.asarray(err_deg, dtype=float)
    m = _mask(e.shape[0], mask)
    ecl = np.asarray(eclipse, dtype=bool)
    out: dict[str, float] = {}
    for name, sel in (("sunlit", m & ~ecl), ("eclipse", m & ecl)):
        n = int(sel.sum())
        out[f"{name}_rms"] = float(np.sqrt(np.mean(e[sel] ** 2))) if n else float("nan")
        out[f"{name}_n"] = float(n)
    return out


def events(active: ArrayLike) -> list[tuple[int, int]]:
    """The events of a label: maximal runs of active steps, as (start, end) step indices (end exclusive)."""
    starts, ends = _runs(np.asarray(active, dtype=bool))
    return [(int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def per_event_rms_deg(err_deg: ArrayLike, active: ArrayLike, mask: ArrayLike | None = None) -> FloatArray:
    """RMS error (deg) of each event of ``active`` (an intermittent anomaly's occurrences), restricted to
    ``mask``; events with no step in ``mask`` are left out. Shape (n_events,)."""
    e = np.asarray(err_deg, dtype=float)
    m = _mask(e.shape[0], mask)
    out = []
    for s, en in events(active):
        sel = m[s:en]
        if sel.any():
            out.append(float(np.sqrt(np.mean(e[s:en][sel] ** 2))))
    return np.asarray(out, dtype=float)


def independent_directions(valid: dict[str, ArrayLike], star_valid: ArrayLike | None = None) -> NDArray[np.intp]:
    """Number of independent reference directions measured at each step, shape (N,).

    The two sun sensors measure one direction (the sun), the earth sensor the nadir, the magnetometer the
    field; a star tracker fixes the whole attitude (counts 2). Fewer than 2 leaves a rotation about the one
    measured vector unobservable from that step's measurements alone.
    """
    sun = np.zeros(0, dtype=bool)
    for key in ("sun_fine", "sun_coarse"):
        if key in valid:
            v = np.asarray(valid[key], dtype=bool)
            sun = v if sun.size == 0 else (sun | v)
    count = sun.astype(np.intp) if sun.size else None
    for key in ("nadir", "mag"):
        if key in valid:
            v = np.asarray(valid[key], dtype=bool).astype(np.intp)
            count = v if count is None else count + v
    if star_valid is not None:
        s = 2 * np.asarray(star_valid, dtype=bool).astype(np.intp)
        count = s if count is None else count + s
    if count is None:
        raise ValueError("independent_directions.valid: no direction sensor given")
    return count
