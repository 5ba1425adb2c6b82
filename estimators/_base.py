"""What every estimator of the package shares: sklearn-style parameters, input checks, the update order.

* :class:`EstimatorBase` gives ``get_params`` / ``set_params`` / ``clone`` / ``repr`` from the ``__init__``
  signature (scikit-learn's contract: ``__init__`` stores keyword config as given, validation happens in
  ``reset``, running state ends in ``_``).
* :func:`check_reset` validates the arguments of ``reset`` (naming the field on error).
* :func:`usable_directions` decides which direction measurements a step uses. **Bad measurement policy**
  (DESIGN.md "Bad input"): a measurement flagged valid but non-finite (NaN/Inf), or whose length is outside
  :data:`DIRECTION_LENGTH_RANGE` (zero, subnormal, 1e200: not a direction but a corrupted word), is *marked
  invalid and counted*: it is left out of the update and its sensor name is listed in
  ``Estimate.extra["rejected"]`` (``EstimateHistory.rejected`` flags the steps, ``n_rejected`` counts them).
  A measurement of any other length is normalised; its length is computed without overflow or underflow
  (:func:`direction_length`: scaled by the largest component first), so no rejected vector is ever used as a
  zero vector. Onboard *model* inputs (reference vectors, σ, orbit rate, field, controls) are not sensor data:
  a non-finite one raises ``ValueError`` naming the field.
* :func:`inertia_of` checks an onboard inertia parameter with the scenario's physical-inertia check
  (:func:`testbed.scenario.check_inertia`: symmetric, positive definite, triangle inequality).
"""

from __future__ import annotations

import copy
import inspect
import math
from typing import Any

import numpy as np

from testbed.attitude import quat_normalize
from testbed.disturbances import gravity_gradient_rate
from testbed.interfaces import Controls, Measurements
from testbed.scenario import SpacecraftConfig, check_inertia

__all__ = [
    "DIRECTION_LENGTH_RANGE",
    "UPDATE_ORDER",
    "EstimatorBase",
    "check_controls",
    "check_covariance",
    "check_reset",
    "clone",
    "direction_length",
    "inertia_of",
    "usable_directions",
]

# Sequential update order of the thesis EKF (SCENARIO.md): magnetometer, earth, sun (fine, then coarse).
UPDATE_ORDER: tuple[str, ...] = ("mag", "nadir", "sun_fine", "sun_coarse")

# P0 symmetry tolerance: relative to its largest entry (round-off of a covariance built by products)
SYMMETRY_RTOL = 1e-9

# Lengths of a valid-flagged direction measurement that are normalised and used. Measurements are unit vectors
# by the interface (testbed.interfaces.Measurements); the range is wide enough for any raw field-sensor unit
# (a magnetometer in tesla, ~3e-5, to nT, ~5e4) and excludes zero, subnormal and overflowing (1e200) vectors.
# The same range, as squared lengths, is the MEKF kernel's (estimators._kernels.direction_row_status).
DIRECTION_LENGTH_RANGE = (1e-6, 1e6)


class EstimatorBase:
    """sklearn-style parameter handling for estimators (``get_params``, ``set_params``, ``clone``)."""

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return [p.name for p in sig.parameters.values()
                if p.name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The configuration given to ``__init__`` (what a results table records)."""
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params: Any) -> EstimatorBase:
        """Change configuration (unknown names raise ``ValueError``); takes effect at the next ``reset``."""
        names = set(self._param_names())
        for key, value in params.items():
            if key not in names:
                raise ValueError(f"{key}: unknown parameter of {type(self).__name__} (known: {sorted(names)})")
            setattr(self, key, value)
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"


def clone(estimator: Any) -> Any:
    """A fresh, unreset copy with the same configuration (sklearn's ``clone``)."""
    if hasattr(estimator, "get_params"):
        return type(estimator)(**copy.deepcopy(estimator.get_params(deep=False)))
    return copy.deepcopy(estimator)


def inertia_of(value: Any) -> np.ndarray:
    """The onboard inertia (3, 3) kg·m² of a parameter value (``None``: the thesis spacecraft's); ``ValueError``
    naming ``inertia_kg_m2`` unless it is physical (:func:`testbed.scenario.check_inertia`)."""
    if value is None:
        return SpacecraftConfig().inertia
    return check_inertia(value, "inertia_kg_m2")  # ScenarioError is a ValueError naming the parameter


def check_covariance(P: Any, name: str, n: int) -> np.ndarray:
    """A symmetric positive definite (n, n) covariance, or ``ValueError`` naming ``name``."""
    P = np.asarray(P, dtype=float)
    if P.shape != (n, n):
        raise ValueError(f"{name}: must have shape ({n}, {n}), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name}: must be finite")
    scale = np.abs(P).max()
    if not np.allclose(P, P.T, rtol=0.0, atol=SYMMETRY_RTOL * scale):
        raise ValueError(f"{name}: must be symmetric")
    try:
        np.linalg.cholesky(0.5 * (P + P.T))
    except np.linalg.LinAlgError:
        raise ValueError(f"{name}: must be positive definite (it is singular or indefinite)") from None
    return 0.5 * (P + P.T)


def check_reset(t_s: Any, q_bo: Any, omega_bi_b: Any, P0: Any) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Validate ``reset`` arguments: returns ``(t_s, unit q_bo, ω, P0)``; ``ValueError`` names the field."""
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"t_s: must be finite, got {t_s!r}")
    q = np.asarray(q_bo, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        raise ValueError(f"q_bo: must be a finite non-zero quaternion of shape (4,), got {q_bo!r}")
    w = np.asarray(omega_bi_b, dtype=float)
    if w.shape != (3,) or not np.all(np.isfinite(w)):
        raise ValueError(f"omega_bi_b: must be a finite vector of shape (3,), got {omega_bi_b!r}")
    return t, quat_normalize(q), w.copy(), check_covariance(P0, "P0", 6)


def _finite3(v: Any) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


def direction_length(v: Any) -> float:
    """Euclidean length of a 3-vector computed without overflow or underflow: the largest absolute component
    ``m`` first, then ``m·sqrt(Σ(v_i/m)²)`` (exact to rounding for 1e200 or 1e-310 components, where the plain
    ``sqrt(Σ v_i²)`` gives inf or 0). NaN if a component is NaN, inf if one is infinite, 0 for the zero vector."""
    a, b, c = abs(float(v[0])), abs(float(v[1])), abs(float(v[2]))
    m = max(a, b, c)
    if not (m > 0.0 and m < math.inf):
        return math.nan if (a != a or b != b or c != c) else m
    a, b, c = a / m, b / m, c / m
    return m * math.sqrt(a * a + b * b + c * c)


def _length(v: Any) -> float:
    # the plain sqrt(v·v) where v·v is a normal number (bit-identical to the historical normalisation), else
    # the scaled direction_length (v·v overflowed to inf or underflowed to 0 / subnormal, or is NaN)
    x, y, z = float(v[0]), float(v[1]), float(v[2])  # Python floats overflow to inf without a warning
    s = x * x + y * y + z * z
    if 1e-300 < s < 1e300:
        return math.sqrt(s)
    return direction_length(v)


def gravity_gradient_rate_of(meas: Measurements) -> float:
    """The gravity-gradient rate ``sqrt(μ/r³)`` (rad/s) of the onboard orbit radius ``meas.orbit_radius_m``
    (:func:`testbed.disturbances.gravity_gradient_rate`); ``ValueError`` naming the field unless it is a finite
    radius > 0."""
    try:
        r = float(meas.orbit_radius_m)
    except (TypeError, ValueError):
        r = math.nan
    if not (math.isfinite(r) and r > 0.0):
        raise ValueError(f"meas.orbit_radius_m: must be a finite radius > 0 (m), got {meas.orbit_radius_m!r}")
    return gravity_gradient_rate(r)


def check_controls(meas: Measurements, ctrl: Controls) -> None:
    """``ValueError`` naming the field if an onboard model input the dynamics model uses is not finite."""
    if not math.isfinite(meas.omega_o_rad_s):
        raise ValueError(f"meas.omega_o_rad_s: must be finite, got {meas.omega_o_rad_s!r}")
    if not math.isfinite(meas.t_s):
        raise ValueError(f"meas.t_s: must be finite, got {meas.t_s!r}")
    if not _finite3(meas.mag_ref_o_T):
        raise ValueError("meas.mag_ref_o_T: must be finite")
    for name in ("wheel_torque_b", "dipole_b", "wheel_h_b"):
        if not _finite3(getattr(ctrl, name)):
            raise ValueError(f"ctrl.{name}: must be finite")


def usable_directions(meas: Measurements, order: tuple[str, ...] = UPDATE_ORDER
                      ) -> tuple[list[tuple[str, np.ndarray, np.ndarray, float]], list[str]]:
    """The direction measurements of a step to use, in ``order``, and the names rejected as bad input.

    Returns
    -------
    used : list of (name, v_b, v_o, sigma)
        Unit measured vector in body (3,), unit reference in ORC (3,), noise σ.
    rejected : list of str
        Sensors flagged valid whose vector is non-finite or of a length outside :data:`DIRECTION_LENGTH_RANGE`
        (zero, subnormal, overflowing; left out and counted, see the module docstring).

    Raises
    ------
    ValueError
        If a used sensor's reference vector or σ is not finite and positive (an onboard model error).
    """
    used = []
    rejected = []
    lo, hi = DIRECTION_LENGTH_RANGE
    for name in order:
        if not meas.valid.get(name, False):
            continue
        v = meas.vectors_b[name]
        if np.shape(v) != (3,):
            raise ValueError(f"meas.vectors_b[{name!r}]: must have shape (3,), got {np.shape(v)}")
        n = _length(v)
        if not lo <= n <= hi:  # NaN (non-finite components) fails too
            rejected.append(name)
            continue
        r = meas.refs_o[name]
        nr = _length(r)
        if not 0.0 < nr < math.inf:
            raise ValueError(f"meas.refs_o[{name!r}]: reference vector must be finite and non-zero")
        s = float(meas.sigma[name])
        if not (math.isfinite(s) and s > 0.0):
            raise ValueError(f"meas.sigma[{name!r}]: must be finite and > 0, got {s!r}")
        used.append((name, v / n if n != 1.0 else v, r / nr if nr != 1.0 else r, s))
    return used, rejected
