"""Attitude algebra: quaternions (scalar last), attitude matrices, Euler angles, rotation vectors.

Conventions (see ``docs/conventions.md`` and :mod:`testbed.frames`):

* A quaternion is ``q = [q1, q2, q3, q4]`` with the scalar part last (thesis Eq 3.9):
  ``q = [e sin(Φ/2), cos(Φ/2)]``.
* The attitude matrix is the thesis Eq 3.10 (Markley & Crassidis 2014, Eq 2.125),
  ``A(q) = (q4² − |e|²) I + 2 e eᵀ − 2 q4 [e×]``, a *passive* matrix: for ``q_bo``,
  ``v_b = A(q_bo) @ v_o``.
* The quaternion product is the one of Markley & Crassidis (2014, Eq 2.82b), chosen so that
  ``A(p ⊗ q) = A(p) A(q)``:  ``p ⊗ q = [p4 q_v + q4 p_v − p_v × q_v,  p4 q4 − p_v · q_v]``.
* Small-angle attitude error (body frame, "right perturbation" in GTSAM terms):
  ``q_true = δq(δθ) ⊗ q_est`` so that ``A_true = A(δq) A_est ≈ (I − [δθ×]) A_est``.

Every function is vectorised over leading dimensions: a quaternion argument has shape ``(..., 4)``,
a vector ``(..., 3)``, a matrix ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "angle_between_attitudes_deg",
    "attitude_error",
    "dcm_to_euler",
    "dcm_to_quat",
    "euler_to_dcm",
    "mrp_shadow",
    "mrp_to_quat",
    "omega_matrix",
    "quat_angle",
    "quat_conj",
    "quat_identity",
    "quat_inv",
    "quat_mul",
    "quat_normalize",
    "quat_propagate",
    "quat_to_dcm",
    "quat_to_mrp",
    "quat_to_rotvec",
    "rotvec_to_quat",
    "skew",
]


def _as_float(x: ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)


def quat_identity(shape: tuple[int, ...] = ()) -> FloatArray:
    """Identity quaternion(s) ``[0, 0, 0, 1]`` of shape ``shape + (4,)``."""
    q = np.zeros((*shape, 4))
    q[..., 3] = 1.0
    return q


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternion(s) with non-negative scalar part.

    Parameters
    ----------
    q : array_like of shape (..., 4)

    Raises
    ------
    ValueError
        If any quaternion has zero or non-finite norm.
    """
    q = _as_float(q)
    n = np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
    if not np.all(np.isfinite(n)) or np.any(n == 0.0):
        raise ValueError("quaternion: zero or non-finite norm cannot be normalised")
    q = q / n
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quat_conj(q: ArrayLike) -> FloatArray:
    """Conjugate ``[-q_v, q4]`` (the inverse of a unit quaternion), shape (..., 4)."""
    q = _as_float(q)
    out = -q
    out[..., 3] = q[..., 3]
    return out


quat_inv = quat_conj


def quat_mul(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Quaternion product ``p ⊗ q`` with ``A(p ⊗ q) = A(p) A(q)`` (Markley & Crassidis Eq 2.82b).

    Parameters
    ----------
    p, q : array_like of shape (..., 4), scalar last (broadcast against each other)

    Returns
    -------
    ndarray of shape (..., 4)
    """
    p = _as_float(p)
    q = _as_float(q)
    p1, p2, p3, p4 = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    q1, q2, q3, q4 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # vector part: p4 q_v + q4 p_v - p_v x q_v
    x = p4 * q1 + q4 * p1 - (p2 * q3 - p3 * q2)
    y = p4 * q2 + q4 * p2 - (p3 * q1 - p1 * q3)
    z = p4 * q3 + q4 * p3 - (p1 * q2 - p2 * q1)
    w = p4 * q4 - (p1 * q1 + p2 * q2 + p3 * q3)
    return np.stack([x, y, z, w], axis=-1)


def skew(v: ArrayLike) -> FloatArray:
    """Cross-product matrix ``[v×]`` with ``[v×] u = v × u``; shape (..., 3) -> (..., 3, 3)."""
    v = _as_float(v)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def quat_to_dcm(q: ArrayLike) -> FloatArray:
    """Attitude matrix of thesis Eq 3.10 (passive: ``v_b = A @ v_o`` for ``q_bo``).

    Parameters
    ----------
    q : array_like of shape (..., 4), unit quaternion(s), scalar last

    Returns
    -------
    ndarray of shape (..., 3, 3)
    """
    q = _as_float(q)
    q1, q2, q3, q4 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    A = np.empty((*q.shape[:-1], 3, 3))
    A[..., 0, 0] = q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4
    A[..., 0, 1] = 2.0 * (q1 * q2 + q3 * q4)
    A[..., 0, 2] = 2.0 * (q1 * q3 - q2 * q4)
    A[..., 1, 0] = 2.0 * (q1 * q2 - q3 * q4)
    A[..., 1, 1] = -q1 * q1 + q2 * q2 - q3 * q3 + q4 * q4
    A[..., 1, 2] = 2.0 * (q2 * q3 + q1 * q4)
    A[..., 2, 0] = 2.0 * (q1 * q3 + q2 * q4)
    A[..., 2, 1] = 2.0 * (q2 * q3 - q1 * q4)
    A[..., 2, 2] = -q1 * q1 - q2 * q2 + q3 * q3 + q4 * q4
    return A


def dcm_to_quat(A: ArrayLike) -> FloatArray:
    """Inverse of :func:`quat_to_dcm`, robust for every rotation (Shepperd's method).

    Parameters
    ----------
    A : array_like of shape (..., 3, 3), proper orthogonal

    Returns
    -------
    ndarray of shape (..., 4), unit quaternion with ``q4 >= 0``
    """
    A = _as_float(A)
    tr = A[..., 0, 0] + A[..., 1, 1] + A[..., 2, 2]
    # four candidate (unnormalised) quaternions, Markley & Crassidis Eq 2.134
    cands = np.stack(
        [
            np.stack(
                [1 + 2 * A[..., 0, 0] - tr, A[..., 0, 1] + A[..., 1, 0], A[..., 0, 2] + A[..., 2, 0],
                 A[..., 1, 2] - A[..., 2, 1]], axis=-1),
            np.stack(
                [A[..., 1, 0] + A[..., 0, 1], 1 + 2 * A[..., 1, 1] - tr, A[..., 1, 2] + A[..., 2, 1],
                 A[..., 2, 0] - A[..., 0, 2]], axis=-1),
            np.stack(
                [A[..., 2, 0] + A[..., 0, 2], A[..., 2, 1] + A[..., 1, 2], 1 + 2 * A[..., 2, 2] - tr,
                 A[..., 0, 1] - A[..., 1, 0]], axis=-1),
            np.stack(
                [A[..., 1, 2] - A[..., 2, 1], A[..., 2, 0] - A[..., 0, 2], A[..., 0, 1] - A[..., 1, 0],
                 1 + tr], axis=-1),
        ],
        axis=-2,
    )
    diag = np.stack([A[..., 0, 0], A[..., 1, 1], A[..., 2, 2], tr], axis=-1)
    idx = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, idx[..., None, None], axis=-2)[..., 0, :]
    return quat_normalize(q)


def omega_matrix(omega: ArrayLike) -> FloatArray:
    """Kinematics matrix Ω of thesis Eq 4.5, ``q̇ = ½ Ω(ω) q``; shape (..., 3) -> (..., 4, 4)."""
    w = _as_float(omega)
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    om = np.zeros((*w.shape[:-1], 4, 4))
    om[..., 0, 1], om[..., 0, 2], om[..., 0, 3] = wz, -wy, wx
    om[..., 1, 0], om[..., 1, 2], om[..., 1, 3] = -wz, wx, wy
    om[..., 2, 0], om[..., 2, 1], om[..., 2, 3] = wy, -wx, wz
    om[..., 3, 0], om[..., 3, 1], om[..., 3, 2] = -wx, -wy, -wz
    return om


def quat_propagate(q: ArrayLike, omega: ArrayLike, dt_s: float) -> FloatArray:
    """Closed-form propagation of thesis Eq 4.5 for a rate held constant over ``dt_s``.

    ``q⁺ = [cos(k) I + sin(k)/|ω| Ω(ω)] q``,  ``k = dt |ω| / 2``.

    Parameters
    ----------
    q : array_like of shape (..., 4)
    omega : array_like of shape (..., 3), rad/s, rate of the frame ``q`` describes relative to its
        reference, in that frame (e.g. ``omega_bo_b`` for ``q_bo``)
    dt_s : float, s
    """
    q = _as_float(q)
    w = _as_float(omega)
    n = np.sqrt(np.sum(w * w, axis=-1))
    k = 0.5 * dt_s * n
    # sin(k)/|ω| -> dt/2 as |ω| -> 0
    s = np.where(n > 1e-12, np.sin(k) / np.where(n > 1e-12, n, 1.0), 0.5 * dt_s)
    out = np.cos(k)[..., None] * q + s[..., None] * np.einsum("...ij,...j->...i", omega_matrix(w), q)
    return quat_normalize(out)


def rotvec_to_quat(theta: ArrayLike) -> FloatArray:
    """Quaternion of a rotation vector ``θ = Φ e`` (rad), shape (..., 3) -> (..., 4)."""
    t = _as_float(theta)
    phi = np.sqrt(np.sum(t * t, axis=-1))
    half = 0.5 * phi
    # sin(Φ/2)/Φ -> 1/2 for small Φ (series to 4th order)
    s = np.where(phi > 1e-6, np.sin(half) / np.where(phi > 1e-6, phi, 1.0), 0.5 - phi**2 / 48.0)
    return np.concatenate([s[..., None] * t, np.cos(half)[..., None]], axis=-1)


def quat_to_rotvec(q: ArrayLike) -> FloatArray:
    """Rotation vector ``Φ e`` (rad, Φ in [0, π]) of quaternion(s), shape (..., 4) -> (..., 3)."""
    q = _as_float(q)
    q = np.where(q[..., 3:4] < 0.0, -q, q)
    v = q[..., :3]
    s = np.sqrt(np.sum(v * v, axis=-1))
    phi = 2.0 * np.arctan2(s, q[..., 3])
    scale = np.where(s > 1e-12, phi / np.where(s > 1e-12, s, 1.0), 2.0)
    return scale[..., None] * v


def mrp_to_quat(sigma: ArrayLike) -> FloatArray:
    """Quaternion (scalar last, ``q4 >= 0``) of modified Rodrigues parameters ``σ = e tan(Φ/4)``, (..., 3) -> (..., 4).

    ``q = [2σ, 1 − |σ|²] / (1 + |σ|²)`` (Schaub & Junkins 2018, *Analytical Mechanics of Space Systems*,
    modified Rodrigues parameters; the convention of Basilisk), so that ``A(q)`` is the MRP attitude matrix
    ``I + (8[σ×]² − 4(1 − |σ|²)[σ×]) / (1 + |σ|²)²``: Basilisk's ``sigma_BN`` (B relative to N, mapping N
    components to B, ``RigidBodyKinematics.MRP2C``) gives ``q_bi`` with ``A(q_bi) = [BN]``. A shadow set
    (``|σ| > 1``, same rotation) gives ``q4 < 0`` from the formula, returned negated: both sets give the
    same quaternion.
    """
    s = _as_float(sigma)
    ss = np.sum(s * s, axis=-1, keepdims=True)
    q = np.concatenate([2.0 * s, 1.0 - ss], axis=-1) / (1.0 + ss)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quat_to_mrp(q: ArrayLike) -> FloatArray:
    """Modified Rodrigues parameters ``σ = q_v / (1 + q4)`` of quaternion(s), the set with ``|σ| <= 1``.

    Of ``±q`` the one with ``q4 >= 0`` is used, so ``|σ| = tan(Φ/4) <= 1`` with Φ in [0, π] (the shadow set,
    :func:`mrp_shadow`, is the other sign). Shape (..., 4) -> (..., 3).
    """
    q = _as_float(q)
    q = np.where(q[..., 3:4] < 0.0, -q, q)
    return q[..., :3] / (1.0 + q[..., 3:4])


def mrp_shadow(sigma: ArrayLike) -> FloatArray:
    """Shadow set ``−σ/|σ|²`` of MRP(s) (the same attitude; Basilisk switches to it when ``|σ| > 1``)."""
    s = _as_float(sigma)
    ss = np.sum(s * s, axis=-1, keepdims=True)
    if np.any(ss == 0.0):
        raise ValueError("mrp_shadow: the zero MRP (identity) has no shadow set")
    return -s / ss


def quat_angle(q: ArrayLike) -> FloatArray:
    """Rotation angle Φ in [0, π] (rad) of quaternion(s), shape (..., 4) -> (...)."""
    q = _as_float(q)
    s = np.sqrt(np.sum(q[..., :3] ** 2, axis=-1))
    return 2.0 * np.arctan2(s, np.abs(q[..., 3]))


def attitude_error(q_true: ArrayLike, q_est: ArrayLike) -> FloatArray:
    """Body-frame small-angle error δθ (rad) with ``q_true = δq(δθ) ⊗ q_est``.

    This is the error convention of every published covariance (DESIGN.md): ``A_true ≈ (I − [δθ×]) A_est``,
    equivalently GTSAM's right perturbation ``R_true = R_est Exp(δθ)`` with ``R = Aᵀ``.

    Parameters
    ----------
    q_true, q_est : array_like of shape (..., 4)

    Returns
    -------
    ndarray of shape (..., 3), rad
    """
    return quat_to_rotvec(quat_mul(q_true, quat_conj(q_est)))


def angle_between_attitudes_deg(q_a: ArrayLike, q_b: ArrayLike) -> FloatArray:
    """Rotation angle (deg) of ``A(q_a) A(q_b)ᵀ``: the attitude error angle metric; shape (...)."""
    return np.degrees(quat_angle(quat_mul(q_a, quat_conj(q_b))))


def _rot_z(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, s, z], -1), np.stack([-s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _rot_x(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, s], -1), np.stack([z, -s, c], -1)], -2)


def _rot_y(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, -s], -1), np.stack([z, o, z], -1), np.stack([s, z, c], -1)], -2)


def euler_to_dcm(psi: ArrayLike, phi: ArrayLike, theta: ArrayLike) -> FloatArray:
    """Attitude matrix of thesis Eq 3.7, ``A = A_ψ(z) A_φ(x) A_θ(y)`` (rad); shape (...) -> (..., 3, 3).

    ``ψ`` is the yaw about z, ``φ`` the roll about x and ``θ`` the pitch about y, each a passive
    elementary rotation.
    """
    psi, phi, theta = (_as_float(a) for a in np.broadcast_arrays(psi, phi, theta))
    return _rot_z(psi) @ _rot_x(phi) @ _rot_y(theta)


def dcm_to_euler(A: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Inverse of :func:`euler_to_dcm`: ``(ψ, φ, θ)`` in rad, ``φ`` in [−π/2, π/2].

    Singular (gimbal lock) at ``φ = ±π/2``; there ``θ`` is set to 0 and ``ψ`` absorbs the rotation.
    """
    A = _as_float(A)
    # A = Rz(psi) Rx(phi) Ry(theta):  A[2,1] = -sin(phi), A[2,0] = cos(phi) sin(theta),
    # A[2,2] = cos(phi) cos(theta), A[0,1] = sin(psi) cos(phi), A[1,1] = cos(psi) cos(phi)
    phi = np.arcsin(np.clip(-A[..., 2, 1], -1.0, 1.0))
    cphi = np.cos(phi)
    lock = cphi < 1e-9
    theta = np.where(lock, 0.0, np.arctan2(A[..., 2, 0], A[..., 2, 2]))
    psi = np.where(lock, np.arctan2(-A[..., 1, 0], A[..., 0, 0]), np.arctan2(A[..., 0, 1], A[..., 1, 1]))
    return psi, phi, theta
