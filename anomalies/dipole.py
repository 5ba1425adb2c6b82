"""Magnetic dipole of the solar panels' current loops (thesis §5.3, Eq 5.13–5.16), in SI units.

Each panel's cells carry a current that closes in a loop around the panel (the thesis: the loop encloses the
panel area, its normal is the cells' normal). With the sun on the active face

    I = I_max · (A_lit / A_total) · cos θ                                  (Eq 5.14, area ratio corrected)
    m = A · I · n̂                                                          (Eq 5.13)

with θ the angle between the active-face normal ``n̂`` and the sun, ``A_lit/A_total`` the fraction of the
panel not shadowed by the body (:func:`anomalies.shadow.panel_lit_fraction`, thesis Fig. 5.12), ``A`` the panel
area and ``I = 0`` in eclipse or when the sun is behind the active face. Sense of the current: counter-clockwise
seen from the active face (right-hand rule), so ``m`` points along the active-face normal; the true sense depends
on the harness layout, and reversing it flips ``m``.

The loop's field at a point ``r`` from its centre (far field of a small loop, Eq 5.16, μ0 = 4π·1e-7 T·m/A)

    B(r) = μ0/(4π) · (3 r̂ (r̂·m) − m) / |r|³

(:func:`testbed.magnetic_dipole.dipole_field_T`, the project's one implementation, also used for the
magnetorquers' own field) is added to the Earth field the magnetometer measures (in tesla: the thesis author's
code mixed nT and T), and the Earth field ``B`` exerts the torque ``τ = m × B`` (Eq 5.15) on the spacecraft.

Thesis preset (two 0.3 × 0.3 m panels, I_max = 0.45 A, magnetometer at (0.1, 0.1, 0.133) m), sun along the
sun-following axis +z: m = 0.0405 A·m² per panel, 0.081 A·m² in total along +z; field at the magnetometer
95.4 nT (110 nT from the +x panel 0.40 m away, 40 nT from the −x panel 0.53 m away, partly cancelling) — 0.11°
to 0.18° of a 50–30 µT Earth field, below the magnetometer's 0.57° noise; torque 2.4e-6 N·m in a 30 µT field
perpendicular to m. The point-dipole form (kept, as in the thesis) overstates the Biot–Savart field of the real
0.3 m square loops at this range by 13% for the +x panel and 6% in total (90.1 nT).

Cost on the project machine for one step: :func:`panel_dipoles_Am2` ~9 µs (numba kernel; ≤ 1 µs per step and
panel for long arrays), :func:`dipole_field_T` ~15 µs, :func:`dipole_torque_Nm` ~15 µs,
:func:`magnetometer_disturbance_T` ~30 µs (~15 µs given precomputed dipoles).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from anomalies.shadow import as_points, as_unit_rows, half_sizes, panel_arrays, panel_frame, shadowed_area_one
from testbed.magnetic_dipole import MU0_T_M_A, dipole_field_T
from testbed.scenario import PanelConfig

FloatArray = NDArray[np.float64]

__all__ = [
    "MU0_T_M_A",
    "dipole_field_T",
    "dipole_torque_Nm",
    "magnetometer_disturbance_T",
    "panel_current_A",
    "panel_dipole_Am2",
    "panel_dipoles_Am2",
    "total_dipole_Am2",
]


def _illumination(eclipse: ArrayLike | None, sun_fraction: ArrayLike | None, N: int) -> FloatArray:
    """Factor (N,) in [0, 1]: 0 in eclipse, else ``sun_fraction`` (penumbra model) or 1."""
    f = np.ones(N)
    if sun_fraction is not None:
        sf = np.asarray(sun_fraction, dtype=np.float64)
        if not np.all(np.isfinite(sf)) or np.any(sf < 0.0) or np.any(sf > 1.0):
            raise ValueError("sun_fraction: expected finite values in [0, 1]")
        f = f * np.broadcast_to(sf, (N,))
    if eclipse is not None:
        ecl = np.asarray(eclipse)
        if ecl.dtype != np.bool_:
            raise ValueError(f"eclipse: expected booleans, got dtype {ecl.dtype}")
        f = np.where(np.broadcast_to(ecl, (N,)), 0.0, f)
    return f


@njit(cache=True)
def _dipoles_kernel(s, C, Nn, U, W, half, i_max, h, illum, out):
    """m (N, P, 3) of every panel: ``A · I_max · lit · cos θ · illum · n̂`` (Eq 5.13–5.14)."""
    for i in range(s.shape[0]):
        si = s[i]
        for p in range(C.shape[0]):
            n = Nn[p]
            sn = si[0] * n[0] + si[1] * n[1] + si[2] * n[2]
            area = 4.0 * half[p, 0] * half[p, 1]
            if sn <= 0.0 or illum[i] <= 0.0:
                out[i, p, 0] = 0.0
                out[i, p, 1] = 0.0
                out[i, p, 2] = 0.0
                continue
            lit = 1.0 - shadowed_area_one(si, C[p], n, U[p], W[p], 2.0 * half[p, 0], 2.0 * half[p, 1], h) / area
            lit = min(1.0, max(0.0, lit))
            moment = area * i_max[p] * lit * sn * illum[i]
            out[i, p, 0] = moment * n[0]
            out[i, p, 1] = moment * n[1]
            out[i, p, 2] = moment * n[2]


def panel_dipoles_Am2(
    sun_b: ArrayLike,
    panels: Sequence[PanelConfig],
    body_size_m: ArrayLike,
    eclipse: ArrayLike | None = None,
    sun_fraction: ArrayLike | None = None,
) -> FloatArray:
    """Every panel's loop dipole ``m = A I n̂`` (Eq 5.13, 5.14), body frame, A·m², shape (N, P, 3).

    ``I = I_max (A_lit/A_total) cos θ`` times the illumination factor; ``A`` the panel area
    (``size_m[0] × size_m[1]``), ``n̂`` the active-face normal (current counter-clockwise seen from it).
    Compute this once per step and pass it to :func:`magnetometer_disturbance_T` (``panel_dipoles_Am2=``) and,
    summed over panels, to :func:`dipole_torque_Nm`.

    Parameters
    ----------
    sun_b : array_like of shape (3,) or (N, 3)
        Spacecraft-to-sun unit direction(s), body frame SBC.
    panels : sequence of PanelConfig
        The panels; ``current_max_A`` is I_max (A).
    body_size_m : array_like of shape (3,)
        Box body sizes (m), for the body's shadow on the panels.
    eclipse : array_like of bool, shape () or (N,), optional
        True in the Earth's shadow (no current). Default: never.
    sun_fraction : array_like of shape () or (N,), optional
        Visible fraction of the solar disc (conical umbra/penumbra model), multiplies the current.

    Returns
    -------
    ndarray of shape (N, P, 3)
        Dipole moments, A·m², body frame SBC; zero in eclipse and for panels lit from behind.
    """
    s = np.ascontiguousarray(as_unit_rows(sun_b, "sun_b"))
    panels = tuple(panels)
    out = np.empty((s.shape[0], len(panels), 3))
    if not panels:
        return out
    C, Nn, U, W, half = panel_arrays(panels)
    i_max = np.array([p.current_max_A for p in panels], dtype=np.float64)
    _dipoles_kernel(s, C, Nn, U, W, half, i_max, half_sizes(body_size_m),
                    _illumination(eclipse, sun_fraction, s.shape[0]), out)
    return out


def panel_dipole_Am2(
    sun_b: ArrayLike,
    panel: PanelConfig,
    body_size_m: ArrayLike,
    eclipse: ArrayLike | None = None,
    sun_fraction: ArrayLike | None = None,
) -> FloatArray:
    """One panel's loop dipole ``m = A I n̂`` (Eq 5.13), body frame, A·m², shape (N, 3).

    Arguments as :func:`panel_dipoles_Am2` (a single panel).
    """
    return panel_dipoles_Am2(sun_b, (panel,), body_size_m, eclipse, sun_fraction)[:, 0, :]


def panel_current_A(
    sun_b: ArrayLike,
    panel: PanelConfig,
    body_size_m: ArrayLike,
    eclipse: ArrayLike | None = None,
    sun_fraction: ArrayLike | None = None,
) -> FloatArray:
    """Loop current ``I = I_max (A_lit/A_total) cos θ`` (Eq 5.14 with the area ratio the right way up), A, (N,).

    θ is the angle between the active-face normal and the sun; ``I = 0`` in eclipse and when the sun is behind
    or edge-on to the active face. Arguments as :func:`panel_dipoles_Am2` (a single panel).
    """
    _, n, _, _, a, b = panel_frame(panel)
    return panel_dipole_Am2(sun_b, panel, body_size_m, eclipse, sun_fraction) @ n / (a * b)


def total_dipole_Am2(
    sun_b: ArrayLike,
    panels: Sequence[PanelConfig],
    body_size_m: ArrayLike,
    eclipse: ArrayLike | None = None,
    sun_fraction: ArrayLike | None = None,
) -> FloatArray:
    """Sum of the panels' dipoles (Eq 5.13), body frame, A·m², shape (N, 3): the moment that feels ``m × B``."""
    return panel_dipoles_Am2(sun_b, panels, body_size_m, eclipse, sun_fraction).sum(axis=1)


def magnetometer_disturbance_T(
    sun_b: ArrayLike,
    panels: Sequence[PanelConfig],
    magnetometer_position_m: ArrayLike,
    body_size_m: ArrayLike,
    eclipse: ArrayLike | None = None,
    sun_fraction: ArrayLike | None = None,
    panel_dipoles_Am2: ArrayLike | None = None,
) -> FloatArray:
    """Field of the panels' loops at the magnetometer, body frame, T, shape (N, 3) (Eq 5.13, 5.14, 5.16).

    Sum over panels of :func:`dipole_field_T` with ``r = magnetometer position − panel centre`` and the panel's
    dipole; add it to the Earth field (T) before the magnetometer's noise.

    Parameters
    ----------
    sun_b : array_like of shape (3,) or (N, 3)
        Spacecraft-to-sun unit direction(s), body frame SBC.
    panels : sequence of PanelConfig
    magnetometer_position_m : array_like of shape (3,)
        Magnetometer position, body frame, m.
    body_size_m : array_like of shape (3,)
        Box body sizes (m).
    eclipse, sun_fraction : optional
        As in :func:`panel_current_A`.
    panel_dipoles_Am2 : array_like of shape (N, P, 3), optional
        The panels' dipoles from :func:`panel_dipoles_Am2`, if already computed (then ``sun_b``, ``eclipse``
        and ``sun_fraction`` are not used).

    Returns
    -------
    ndarray of shape (N, 3)
        Magnetic flux density of the panels at the magnetometer, T, body frame SBC.
    """
    pos = as_points(magnetometer_position_m, "magnetometer_position_m")[0]
    panels = tuple(panels)
    if panel_dipoles_Am2 is None:
        m = _panel_dipoles(sun_b, panels, body_size_m, eclipse, sun_fraction)
    else:
        m = np.asarray(panel_dipoles_Am2, dtype=np.float64)
        if m.ndim != 3 or m.shape[1:] != (len(panels), 3):
            raise ValueError(f"panel_dipoles_Am2: expected shape (N, {len(panels)}, 3), got {m.shape}")
    if not panels:
        return np.zeros((m.shape[0], 3))
    return dipole_field_T(pos - panel_arrays(panels)[0], m).sum(axis=1)


_panel_dipoles = panel_dipoles_Am2  # the name is shadowed by an argument of magnetometer_disturbance_T


def dipole_torque_Nm(m_Am2: ArrayLike, B_b_T: ArrayLike) -> FloatArray:
    """Torque of the Earth field on a dipole, ``τ = m × B`` (Eq 5.15), N·m.

    Parameters
    ----------
    m_Am2 : array_like of shape (3,) or (N, 3)
        Dipole moment, body frame, A·m².
    B_b_T : array_like of shape (3,) or (N, 3)
        Earth magnetic field in the body frame, **tesla**.

    Returns
    -------
    ndarray of shape broadcast(m_Am2, B_b_T)
        Torque on the spacecraft, body frame, N·m.
    """
    m = np.asarray(m_Am2, dtype=np.float64)
    B = np.asarray(B_b_T, dtype=np.float64)
    if m.shape[-1:] != (3,) or B.shape[-1:] != (3,):
        raise ValueError(f"m_Am2, B_b_T: expected shapes (3,) or (N, 3), got {m.shape} and {B.shape}")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(B))):
        raise ValueError("m_Am2, B_b_T: contain non-finite values")
    out = np.empty(np.broadcast_shapes(m.shape, B.shape))
    out[..., 0] = m[..., 1] * B[..., 2] - m[..., 2] * B[..., 1]
    out[..., 1] = m[..., 2] * B[..., 0] - m[..., 0] * B[..., 2]
    out[..., 2] = m[..., 0] * B[..., 1] - m[..., 1] * B[..., 0]
    return out
