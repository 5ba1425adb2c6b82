"""Reference frames and the conventions of the whole project.

Frames (suffix in names):

* **EIC** ``_i`` — Earth inertial: the TEME frame that SGP4 returns, treated as inertial. The sun and moon
  models are evaluated in the same of-date frame (mixing in J2000/GCRS would cost ~0.36° of precession).
* **EFC** ``_f`` — Earth fixed: EIC rotated about z by the Greenwich hour angle (GMST, thesis Eq 3.3–3.5);
  polar motion is neglected.
* **ORC** ``_o`` — orbit referenced (thesis Eq 3.6): z to nadir, y along the orbit anti-normal, x completes
  the right-handed set (along the velocity for a circular orbit).
* **SBC** ``_b`` — satellite body.

Matrices are named ``A_xy`` and map frame y to frame x: ``v_x = A_xy @ v_y`` (e.g. ``A_oi``: EIC → ORC,
``A_bo``: ORC → SBC, the thesis's attitude matrix of Eq 3.10). Attitude quaternions ``q_xy`` are scalar last
with ``A_xy = A(q_xy)`` (:mod:`testbed.attitude`). Rates ``omega_xy_z``: frame x relative to frame y,
expressed in z (``omega_bi_b`` is the body rate relative to inertial, in body).

GTSAM's ``Rot3`` is an active rotation ``nRb`` (``v_n = R v_b``), so ``A_bo = R_ob.T``; the one conversion
lives in ``estimators/rot3.py`` (``testbed`` never imports gtsam).

Units: SI and radians inside (positions in m, velocities in m/s unless a name says ``_km``); degrees only
at the edges (tables, plots, config fields ending in ``_deg``). Time: integer step index ``k`` and
``t_s = k * dt_s`` from the scenario epoch; never accumulated with ``+=``. Arrays over time have shape
``(N, 3)`` for vectors and ``(N, 3, 3)`` for matrices.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["efc_dcm", "normalize", "orbit_rate", "orc_dcm"]


def normalize(v: ArrayLike, name: str = "vector") -> FloatArray:
    """Unit vector(s) along ``v``, shape (..., 3); ``ValueError`` naming ``name`` on a zero or non-finite one."""
    v = np.asarray(v, dtype=np.float64)
    n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    if not np.all(np.isfinite(n)) or np.any(n == 0.0):
        raise ValueError(f"{name}: zero or non-finite vector cannot be normalised")
    return v / n


def orc_dcm(r_i: ArrayLike, v_i: ArrayLike) -> FloatArray:
    """EIC → ORC matrix ``A_oi = [u v w]ᵀ`` of thesis Eq 3.6.

    ``w = −r/|r|`` (nadir), ``v = −(r × v)/|r × v|`` (orbit anti-normal), ``u = v × w``.

    Parameters
    ----------
    r_i, v_i : array_like of shape (..., 3)
        Position and velocity in EIC (any consistent units).

    Returns
    -------
    ndarray of shape (..., 3, 3), rows ``u, v, w`` expressed in EIC.
    """
    r = np.asarray(r_i, dtype=np.float64)
    vel = np.asarray(v_i, dtype=np.float64)
    w = -normalize(r, "orbit position r_i")
    v = -normalize(np.cross(r, vel), "orbit angular momentum r_i x v_i")
    u = np.cross(v, w)
    return np.stack([u, v, w], axis=-2)


def orbit_rate(r_i: ArrayLike, v_i: ArrayLike) -> FloatArray:
    """Instantaneous orbit rate ω_o = |r × v| / |r|² (rad/s), shape (...).

    The ORC frame rotates relative to EIC at ``omega_oi_o = [0, −ω_o, 0]`` (about the anti-normal's opposite).
    """
    r = np.asarray(r_i, dtype=np.float64)
    vel = np.asarray(v_i, dtype=np.float64)
    h = np.cross(r, vel)
    return np.sqrt(np.sum(h * h, axis=-1)) / np.sum(r * r, axis=-1)


def efc_dcm(gmst_rad: ArrayLike) -> FloatArray:
    """EIC → EFC matrix ``A_fi`` for Greenwich hour angle(s) α_G (rad): the transpose of thesis Eq 3.5.

    Returns
    -------
    ndarray of shape (..., 3, 3)
    """
    a = np.asarray(gmst_rad, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, s, z], -1), np.stack([-s, c, z], -1), np.stack([z, z, o], -1)], -2)
