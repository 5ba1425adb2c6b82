"""The field of a point magnetic dipole (thesis Eq 5.16), the one implementation in the project.

With ``r`` the vector from the dipole to the field point and ``m`` the dipole moment (A·m²)::

    B(r) = μ0/(4π) · (3 r̂ (r̂·m) − m) / |r|³          (T, μ0 = 4π·1e-7 T·m/A)

On the dipole's axis (``r ∥ m``) this is ``μ0 m / (2π r³)`` along ``m``; in its equatorial plane (``r ⊥ m``)
``−μ0 m / (4π r³)``. It is the far field of any small current distribution of moment ``m`` — a loop of area
``A`` carrying ``I`` has ``m = A I n̂`` and its Biot–Savart field tends to this form with a relative error of
order ``(a/r)²`` (``a`` the loop size).

Users: the solar panels' current loops (:mod:`anomalies.dipole`, thesis §5.3) and the magnetorquers' own field at
the magnetometer (:func:`coil_coupling_matrix`, docs/anomalies.md "Coil coupling").
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["MU0_T_M_A", "coil_coupling_matrix", "dipole_field_T"]

#: Vacuum permeability μ0 (T·m/A), the classical value the thesis uses (4π·1e-7).
MU0_T_M_A = 4.0e-7 * np.pi


def dipole_field_T(r_m: ArrayLike, m_Am2: ArrayLike) -> FloatArray:
    """Field of a point dipole, ``B = μ0/(4π) (3 r̂ (r̂·m) − m)/|r|³`` (Eq 5.16), tesla.

    Parameters
    ----------
    r_m : array_like of shape (..., 3), e.g. (3,) or (N, 3)
        Vector from the dipole to the field point, m (body frame).
    m_Am2 : array_like of shape (..., 3)
        Dipole moment, A·m² (same frame); broadcast against ``r_m``.

    Returns
    -------
    ndarray of shape broadcast(r_m, m_Am2)
        Magnetic flux density, T, in the frame of the inputs.

    Raises
    ------
    ValueError
        If ``r_m`` has a zero or non-finite vector, or ``m_Am2`` is not finite.
    """
    r = np.asarray(r_m, dtype=np.float64)
    m = np.asarray(m_Am2, dtype=np.float64)
    if r.shape[-1:] != (3,) or m.shape[-1:] != (3,):
        raise ValueError(f"r_m, m_Am2: expected shapes (..., 3), got {r.shape} and {m.shape}")
    shape = np.broadcast_shapes(r.shape, m.shape)
    rr = np.ascontiguousarray(np.broadcast_to(r, shape).reshape(-1, 3))
    mm = np.ascontiguousarray(np.broadcast_to(m, shape).reshape(-1, 3))
    out = np.empty_like(rr)
    status = _field_kernel(rr, mm, MU0_T_M_A / (4.0 * np.pi), out)
    if status == 1:
        raise ValueError("r_m: contains non-finite values")
    if status == 2:
        raise ValueError("r_m: zero distance (the field point is at the dipole)")
    if status == 3:
        raise ValueError("m_Am2: contains non-finite values")
    return out.reshape(shape)


@njit(cache=True)
def _field_kernel(r, m, k, out):
    """Eq 5.16 row by row; returns 0, or 1/2/3 for a non-finite r, a zero r, a non-finite m."""
    for i in range(r.shape[0]):
        d2 = r[i, 0] * r[i, 0] + r[i, 1] * r[i, 1] + r[i, 2] * r[i, 2]
        if not np.isfinite(d2):
            return 1
        if d2 == 0.0:
            return 2
        if not (np.isfinite(m[i, 0]) and np.isfinite(m[i, 1]) and np.isfinite(m[i, 2])):
            return 3
        d = np.sqrt(d2)
        rm = (r[i, 0] * m[i, 0] + r[i, 1] * m[i, 1] + r[i, 2] * m[i, 2]) / d2  # (r̂·m)/|r|
        scale = k / (d2 * d)
        for j in range(3):
            out[i, j] = scale * (3.0 * r[i, j] * rm - m[i, j])
    return 0


def coil_coupling_matrix(magnetometer_position_m: ArrayLike, coil_positions_m: ArrayLike,
                         coil_axes_b: ArrayLike) -> FloatArray:
    """The magnetorquers' field at the magnetometer per unit body dipole: ``B_coil = K m_b`` (T per A·m², (3, 3)).

    Coil ``i`` sits at ``p_i`` with its (true) unit axis ``a_i`` and carries the scalar moment ``c_i``, so
    its field at the magnetometer position ``p_mag`` is :func:`dipole_field_T` ``(p_mag − p_i, c_i a_i)`` — linear
    in ``c_i``: ``B = G c`` with column ``G_i = dipole_field_T(p_mag − p_i, a_i)``. The body dipole the coils
    produce is ``m_b = Aᵀ c`` (rows of ``A`` the axes), so ``c = (Aᵀ)⁺ m_b`` (exact for three independent
    axes, the least-squares split otherwise) and ``K = G (Aᵀ)⁺``. A coil fault on the plant that changes the
    produced body dipole is thereby split back onto the coils the same way.

    Parameters
    ----------
    magnetometer_position_m : array_like (3,)
        Magnetometer position, body frame, m.
    coil_positions_m : array_like (n_c, 3)
        Coil centres, body frame, m (none may coincide with the magnetometer).
    coil_axes_b : array_like (n_c, 3)
        Unit coil axes in body (the true axes: the field comes from the real coils).

    Returns
    -------
    ndarray (3, 3)
        ``K`` (T per A·m²), body frame.
    """
    p = np.asarray(magnetometer_position_m, dtype=float)
    P = np.atleast_2d(np.asarray(coil_positions_m, dtype=float))
    A = np.atleast_2d(np.asarray(coil_axes_b, dtype=float))
    if P.shape != A.shape or P.shape[-1] != 3:
        raise ValueError(f"coil_positions_m, coil_axes_b: expected equal shapes (n_c, 3), got {P.shape} and "
                         f"{A.shape}")
    G = dipole_field_T(p - P, A).T  # (3, n_c): column i is the field of a unit moment on coil i
    return np.ascontiguousarray(G @ np.linalg.pinv(A.T))
