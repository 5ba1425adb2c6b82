"""Disturbance torques (thesis Ch. 3.3) outside the RK4 kernel.

* Gravity gradient (Eq 3.18) in closed form, ``3 μ/|r|³ (n̂ × J n̂)`` — the same formula the kernel in
  :mod:`testbed.dynamics` evaluates at every RK4 stage; this vectorised form serves the estimators' model,
  the tests and plots.
* Aerodynamic torque per flat surface (Eq 3.20–3.22): the six body faces and both sides of every panel,
  centres of pressure at the surface centres. Held over each 1 s step (it varies on the orbit time scale).
  Panels and body do not shadow each other from the flow (a stated simplification).
* Wheel imbalance (Eq 3.23–3.25) is integrated inside the kernel (stage-averaged; see :mod:`testbed.dynamics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from testbed.dynamics import MU_EARTH_M3_S2
from testbed.kernels import aero_torque
from testbed.scenario import SpacecraftConfig

FloatArray = NDArray[np.float64]

OMEGA_EARTH_RAD_S = 7.292115e-5  # Earth rotation rate (Vallado 2013)

__all__ = ["OMEGA_EARTH_RAD_S", "Surfaces", "aerodynamic_torque", "gravity_gradient_rate", "gravity_gradient_torque",
           "surfaces_of"]


def gravity_gradient_torque(nadir_b: ArrayLike, J: ArrayLike, r_m: ArrayLike, mu: float = MU_EARTH_M3_S2
                            ) -> FloatArray:
    """Gravity-gradient torque (N·m) ``3 μ/|r|³ (n̂_b × J n̂_b)``, thesis Eq 3.18–3.19.

    Parameters
    ----------
    nadir_b : array_like of shape (..., 3)
        Unit nadir direction in body (``A_bo @ [0, 0, 1]``).
    J : array_like of shape (3, 3)
        Inertia (kg·m²).
    r_m : array_like of shape (...)
        Orbit radius (m); ``μ/r³ = ω_o²`` on a circular orbit, as the thesis writes it.
    """
    n = np.asarray(nadir_b, dtype=np.float64)
    k = 3.0 * gravity_gradient_rate(np.asarray(r_m, dtype=np.float64), mu) ** 2
    return k[..., None] * np.cross(n, n @ np.asarray(J, dtype=np.float64).T)


def gravity_gradient_rate(r_m: ArrayLike, mu: float = MU_EARTH_M3_S2) -> FloatArray | float:
    """The rate ``n = sqrt(μ/|r|³)`` (rad/s) whose square is the gravity-gradient coefficient of
    :func:`gravity_gradient_torque` (thesis Eq 3.18–3.19 writes ``ω_o²`` for it, exact on a circular orbit).

    ``r_m`` (m), any shape; the result has the same shape (a Python float for a Python float). The onboard
    estimators' compiled torque model (``estimators._kernels.gravity_gradient``) takes this rate.
    """
    if isinstance(r_m, float):  # the per-step scalar path of the estimators: ~10× cheaper than through numpy
        return math.sqrt(mu / (r_m * r_m * r_m))
    return np.sqrt(mu / np.asarray(r_m, dtype=np.float64) ** 3)


@dataclass(frozen=True)
class Surfaces:
    """Flat surfaces for the aerodynamic model: areas (m², (n,)), unit outward normals and centres (m, (n, 3))."""

    area_m2: FloatArray
    normal_b: FloatArray
    centre_m: FloatArray


def surfaces_of(spacecraft: SpacecraftConfig) -> Surfaces:
    """Six body faces of the box plus the front and back face of every panel, in SBC."""
    sx, sy, sz = spacecraft.body_size_m
    areas, normals, centres = [], [], []
    for axis, (size, other) in enumerate(((sx, sy * sz), (sy, sx * sz), (sz, sx * sy))):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            areas.append(other)
            normals.append(n)
            centres.append(n * size / 2.0)
    for p in spacecraft.panels:
        n = np.asarray(p.normal_b, dtype=float)
        n = n / np.linalg.norm(n)
        for sign in (1.0, -1.0):
            areas.append(p.size_m[0] * p.size_m[1])
            normals.append(sign * n)
            centres.append(np.asarray(p.center_m, dtype=float))
    return Surfaces(np.asarray(areas), np.asarray(normals), np.asarray(centres))


def aerodynamic_torque(v_rel_b: ArrayLike, density_kg_m3: float, surfaces: Surfaces, sigma_t: float,
                       sigma_n: float, exit_velocity_ratio: float) -> FloatArray:
    """Aerodynamic torque (N·m) of thesis Eq 3.20 about the centre of mass.

    ``N = Σ ρ|v|² A_i H(cos α_i) cos α_i (σ_t (r_i × v̂) + [σ_n S + (2 − σ_n − σ_t) cos α_i](r_i × n̂_i))``
    with ``v`` the velocity of the atmosphere relative to the spacecraft in body (Eq 3.22: ``ω_E × r − v``
    rotated to SBC), ``n̂_i`` the *inward* unit normal, ``cos α_i = n̂_i · v̂`` (> 0 on surfaces facing the
    flow) and ``S`` the ratio of molecular exit velocity to ``|v|``.

    Parameters
    ----------
    v_rel_b : array_like of shape (3,)
        Atmosphere velocity relative to the spacecraft, body frame (m/s).
    density_kg_m3 : float
    surfaces : Surfaces
    sigma_t, sigma_n, exit_velocity_ratio : float
        Tangential and normal accommodation coefficients and S.
    """
    return aero_torque(np.asarray(v_rel_b, dtype=np.float64), float(density_kg_m3), surfaces.area_m2,
                       surfaces.normal_b, surfaces.centre_m, float(sigma_t), float(sigma_n),
                       float(exit_velocity_ratio))
