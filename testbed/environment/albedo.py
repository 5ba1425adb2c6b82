"""Earth albedo at a spacecraft: sunlight reflected by a Lambertian Earth onto flat cosine detectors.

Model (Lambertian sphere of uniform albedo ``a``; the integral Basilisk's ``albedo`` module evaluates on a
latitude–longitude grid, here on a grid over the visible cap only). A surface element ``dA`` of the Earth with
outward normal ``n_c``, lit by the sun at incidence ``cos θ_s = n_c·ŝ > 0``, reflects the radiance
``L = a E_sun cos θ_s / π``. A flat detector of normal ``n`` at distance ``ρ`` along the unit direction ``d̂``
(spacecraft → element) receives from it ``L cos θ_e cos θ_i dA / ρ²`` with ``cos θ_e = n_c·(−d̂)`` (emission,
> 0 on the visible cap) and ``cos θ_i = n·d̂`` (> 0 in the detector's hemisphere). As a fraction of the solar
irradiance at normal incidence::

    E/E_sun = (a/π) ∫_cap  max(0, n_c·ŝ) · (n_c·(−d̂)) · max(0, n·d̂) · dA / ρ²

The visible cap is ``0 ≤ λ < λ0 = acos(R/r)`` in central angle from the sub-satellite point; on a ring of
central angle λ, ``ρ² = R² + r² − 2 R r cos λ`` and ``cos θ_e = (r cos λ − R)/ρ``. The grid has ``n_rings``
rings uniform in λ and ``n_azimuth`` sectors; each cell is evaluated at its centre with its exact spherical area
``R² (cos λ₁ − cos λ₂) Δφ`` (midpoint rule, error O(Δλ²)). A detector mounted on a face of the body sees only
the cells in front of that face (``face·d̂ > 0``). The sun direction is the spacecraft's (the parallax between
the Earth's centre and the spacecraft, < 5e-5 rad, is neglected), so the albedo is zero where no sunlit Earth is
visible (in particular deep in eclipse) and falls smoothly across the terminator.

References: Basilisk ``simulation.albedo`` (AVS Lab; Lambertian cells, uniform ``ALB_avg`` or a data map);
Bhanderi & Bak, "Modeling Earth albedo for satellites in Earth orbit", AIAA GNC 2005 (the same cell sum with
TOMS reflectivity). Earth's mean (Bond) albedo 0.29–0.30 (CERES: 0.293 global annual mean, Stephens et al.
2015, Rev. Geophys. 53; ERBE 0.30), with zonal means from ~0.25 in the cloud-free subtropics to 0.4–0.7 over
polar ice and deep cloud (docs/sun_sensors.md "Earth albedo").

Closed-form limit (a check): far from the Earth (``r ≫ R``) the cap tends to a hemisphere and a detector facing
the Earth receives the Lambert-sphere phase law ``E/E_sun = (2a/3)(R/r)² (sin α + (π − α) cos α)/π`` at phase
angle α (sun–Earth–spacecraft).

The per-step formula is one numba kernel (:func:`albedo_step`) used by the simulator's sensor stage
(:mod:`testbed.truth_loop`) and by :func:`albedo_irradiance` (vectorised over time).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from testbed.environment.eclipse import R_EARTH_M

FloatArray = NDArray[np.float64]

__all__ = ["ALBEDO_MEAN", "ALBEDO_RANGE", "DEFAULT_N_AZIMUTH", "DEFAULT_N_RINGS", "albedo_irradiance",
           "albedo_step", "lambert_sphere_far_field"]

#: Earth's global annual mean (Bond) albedo, CERES EBAF (0.293) and ERBE (0.30), rounded.
ALBEDO_MEAN = 0.30
#: Range of zonal/cloud-dependent mean albedo used for dispersions (CERES zonal means ~0.25 subtropics to ~0.40
#: at 60° latitude; brighter cloud and ice scenes are the ``albedo`` anomaly's).
ALBEDO_RANGE = (0.25, 0.40)
#: Default grid over the visible cap (rings in central angle × azimuth sectors); see docs for its accuracy.
DEFAULT_N_RINGS = 24
DEFAULT_N_AZIMUTH = 36


@njit(cache=True)
def albedo_step(r_m, zenith, sun, normals, face, has_face, albedo, radius_m, n_rings, n_azimuth, out):
    """Albedo irradiance on each detector as a fraction of the solar irradiance (module docstring), one step.

    Parameters
    ----------
    r_m : float
        Distance of the spacecraft from the Earth's centre, m (> ``radius_m``).
    zenith : ndarray (3,)
        Unit vector Earth centre → spacecraft, in the frame of the other vectors (e.g. body: ``−nadir_b``).
    sun : ndarray (3,)
        Unit vector to the sun (same frame).
    normals : ndarray (K, 3)
        Unit detector normals (same frame).
    face : ndarray (3,)
        Outward normal of the face the detectors sit on (same frame); used when ``has_face``.
    has_face : bool
    albedo : float
        Uniform albedo ``a`` (0 gives zeros).
    radius_m : float
        Earth radius, m.
    n_rings, n_azimuth : int
        Grid over the visible cap.
    out : ndarray (K,)
        ``E_i / E_sun`` (≥ 0), written.
    """
    K = normals.shape[0]
    for i in range(K):
        out[i] = 0.0
    if albedo <= 0.0 or r_m <= radius_m:
        return
    # orthonormal basis (u = zenith, e1, e2)
    ux, uy, uz = zenith[0], zenith[1], zenith[2]
    if abs(ux) < 0.9:
        hx, hy, hz = 1.0, 0.0, 0.0
    else:
        hx, hy, hz = 0.0, 1.0, 0.0
    e1x, e1y, e1z = uy * hz - uz * hy, uz * hx - ux * hz, ux * hy - uy * hx
    n1 = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / n1, e1y / n1, e1z / n1
    e2x, e2y, e2z = uy * e1z - uz * e1y, uz * e1x - ux * e1z, ux * e1y - uy * e1x
    lam0 = math.acos(radius_m / r_m)
    dlam = lam0 / n_rings
    dphi = 2.0 * math.pi / n_azimuth
    R2 = radius_m * radius_m
    su = sun[0] * ux + sun[1] * uy + sun[2] * uz
    s1 = sun[0] * e1x + sun[1] * e1y + sun[2] * e1z
    s2 = sun[0] * e2x + sun[1] * e2y + sun[2] * e2z
    # per sector: cos φ, sin φ, the cell normal's tangential part along the sun, and the face's
    cps = np.empty(n_azimuth)
    sps = np.empty(n_azimuth)
    for m in range(n_azimuth):
        phi = (m + 0.5) * dphi
        cps[m] = math.cos(phi)
        sps[m] = math.sin(phi)
    for j in range(n_rings):
        lo = j * dlam
        hi = lo + dlam
        lam = lo + 0.5 * dlam
        cl = math.cos(lam)
        sl = math.sin(lam)
        rho2 = R2 + r_m * r_m - 2.0 * radius_m * r_m * cl
        rho = math.sqrt(rho2)
        cos_e = (r_m * cl - radius_m) / rho
        area = R2 * (math.cos(lo) - math.cos(hi)) * dphi
        ring_w = albedo / math.pi * cos_e * area / rho2
        for m in range(n_azimuth):
            cp = cps[m]
            sp = sps[m]
            # sun incidence on the cell: n_c = cl u + sl (cp e1 + sp e2)
            f1 = cl * su + sl * (cp * s1 + sp * s2)
            if f1 <= 0.0:
                continue
            # unit direction spacecraft -> cell: (R n_c − r u)/ρ
            a_u = (radius_m * cl - r_m) / rho
            a_t = radius_m * sl / rho
            dx = a_u * ux + a_t * (cp * e1x + sp * e2x)
            dy = a_u * uy + a_t * (cp * e1y + sp * e2y)
            dz = a_u * uz + a_t * (cp * e1z + sp * e2z)
            if has_face and dx * face[0] + dy * face[1] + dz * face[2] <= 0.0:
                continue
            w = ring_w * f1
            for i in range(K):
                f3 = normals[i, 0] * dx + normals[i, 1] * dy + normals[i, 2] * dz
                if f3 > 0.0:
                    out[i] += w * f3


@njit(cache=True)
def _albedo_series(r, zenith, sun, normals, face, has_face, albedo, radius_m, n_rings, n_azimuth, out):
    for k in range(r.shape[0]):
        albedo_step(r[k], zenith[k], sun[k], normals[k], face[k], has_face, albedo[k], radius_m, n_rings,
                    n_azimuth, out[k])


def _rows(x: ArrayLike, n: int, shape: tuple[int, ...], name: str) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape == shape:
        a = np.broadcast_to(a, (n, *shape))
    if a.shape != (n, *shape):
        raise ValueError(f"{name}: expected shape {shape} or {(n, *shape)}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return np.ascontiguousarray(a)


def albedo_irradiance(r_sat_m: ArrayLike, sun_dir: ArrayLike, normals: ArrayLike, albedo: ArrayLike = ALBEDO_MEAN,
                      face: ArrayLike | None = None, radius_m: float = R_EARTH_M,
                      n_rings: int = DEFAULT_N_RINGS, n_azimuth: int = DEFAULT_N_AZIMUTH) -> FloatArray:
    """Albedo irradiance on flat cosine detectors as a fraction of the solar irradiance, over N steps.

    Parameters
    ----------
    r_sat_m : array_like (N, 3) or (3,)
        Spacecraft position from the Earth's centre, m, any frame F.
    sun_dir : array_like (N, 3) or (3,)
        Unit direction to the sun, frame F.
    normals : array_like (K, 3) or (N, K, 3)
        Unit detector normals, frame F (per step if the attitude changes).
    albedo : float or array_like (N,)
        Uniform albedo in [0, 1].
    face : array_like (3,) or (N, 3), optional
        Outward normal of the mounting face in F: cells behind it are blocked by the body.
    radius_m : float
        Earth radius (m); default the project's spherical Earth (6378.137 km).
    n_rings, n_azimuth : int
        Grid over the visible cap.

    Returns
    -------
    ndarray (N, K)
        ``E_i/E_sun`` per step and detector (multiply by the solar irradiance, e.g. 1361 W/m², for W/m²).
    """
    r = np.asarray(r_sat_m, dtype=np.float64)
    n = 1 if r.ndim == 1 else r.shape[0]
    r = _rows(r, n, (3,), "r_sat_m")
    rn = np.sqrt(np.einsum("ij,ij->i", r, r))
    if np.any(rn <= radius_m):
        raise ValueError("r_sat_m: the spacecraft must be above the Earth's surface")
    s = _rows(sun_dir, n, (3,), "sun_dir")
    s = s / np.linalg.norm(s, axis=1, keepdims=True)
    nrm = np.asarray(normals, dtype=np.float64)
    K = nrm.shape[-2] if nrm.ndim >= 2 else 1
    nrm = _rows(nrm.reshape(-1, K, 3) if nrm.ndim == 3 else nrm.reshape(K, 3), n, (K, 3), "normals")
    nrm = nrm / np.linalg.norm(nrm, axis=2, keepdims=True)
    a = np.broadcast_to(np.asarray(albedo, dtype=np.float64), (n,))
    if not np.all(np.isfinite(a)) or np.any(a < 0.0) or np.any(a > 1.0):
        raise ValueError(f"albedo: must be in [0, 1], got {albedo!r}")
    for name, v in (("n_rings", n_rings), ("n_azimuth", n_azimuth)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
    has_face = face is not None
    f = _rows(np.zeros(3) if face is None else face, n, (3,), "face")
    out = np.zeros((n, K))
    _albedo_series(rn, np.ascontiguousarray(r / rn[:, None]), np.ascontiguousarray(s), nrm, f, has_face,
                   np.ascontiguousarray(a), float(radius_m), int(n_rings), int(n_azimuth), out)
    return out


def lambert_sphere_far_field(r_m: ArrayLike, phase_rad: ArrayLike, albedo: float = ALBEDO_MEAN,
                             radius_m: float = R_EARTH_M) -> FloatArray:
    """Lambert-sphere phase law: ``E/E_sun = (2a/3)(R/r)² (sin α + (π − α) cos α)/π`` on a detector facing the
    Earth from far away (``r ≫ R``), α the sun–Earth–spacecraft phase angle (rad). Shape broadcast(r, α)."""
    r = np.asarray(r_m, dtype=float)
    al = np.asarray(phase_rad, dtype=float)
    return 2.0 * albedo / 3.0 * (radius_m / r) ** 2 * (np.sin(al) + (np.pi - al) * np.cos(al)) / np.pi
