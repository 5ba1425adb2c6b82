"""Compiled per-step kernels of the FDIR features (numba, ``cache=True``).

One formula serves the batch form (N steps) and the online form (N = 1), so the batch features equal the
online ones. ``prior_residuals_kernel.py_func`` is the same source run by the Python interpreter (used by the
tests to check the compiled form). Direction residuals are the full-sphere ones of
:func:`estimators._kernels.sphere_residual` (norm = the angle, monotonic up to 180°), so every NIS here sees
a reversed vector.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from estimators._kernels import sphere_residual

__all__ = ["prior_residuals_kernel", "subset_nis_kernel", "tangent_basis"]


@njit(cache=True)
def tangent_basis(b0, b1, b2):
    """Right-handed orthonormal ``(t1, t2)`` with ``t1 × t2 = b`` for a unit ``b``: t1 from x (y when b is
    near x) orthogonalised against b, ``t2 = b × t1``. Returns the six components."""
    if abs(b0) < 0.9:
        e0, e1, e2 = 1.0, 0.0, 0.0
    else:
        e0, e1, e2 = 0.0, 1.0, 0.0
    eb = e0 * b0 + e1 * b1 + e2 * b2
    u0, u1, u2 = e0 - eb * b0, e1 - eb * b1, e2 - eb * b2
    un = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0, u1, u2 = u0 / un, u1 / un, u2 / un
    return u0, u1, u2, b1 * u2 - b2 * u1, b2 * u0 - b0 * u2, b0 * u1 - b1 * u0


@njit(cache=True)
def prior_residuals_kernel(A_prev, omega, alpha, omega_o, dt, P, vm, vr, sig, used, innov, pred, nis, Ptt):
    """A-priori residuals of S direction sensors at N steps (see :func:`fdir.features.prior_residuals`).

    Inputs ``A_prev (N,3,3)``, ``omega, alpha (N,3)``, ``omega_o, dt (N,)``, ``P (N,6,6)``, ``vm, vr (N,S,3)``,
    ``sig (N,S)``, ``used (N,S) bool``; outputs written into ``innov, pred (N,S,3)``, ``nis (N,S)``,
    ``Ptt (N,3,3)``.
    """
    N = A_prev.shape[0]
    S = vm.shape[1]
    R = np.empty((3, 3))
    Ap = np.empty((3, 3))
    Pt = np.empty((3, 3))
    for n in range(N):
        d = dt[n]
        # body rate relative to ORC, mean over the step: ω_bo = ω_bi + ½ α dt + ω_o A[:, 1]
        tx = (omega[n, 0] + 0.5 * alpha[n, 0] * d + omega_o[n] * A_prev[n, 0, 1]) * d
        ty = (omega[n, 1] + 0.5 * alpha[n, 1] * d + omega_o[n] * A_prev[n, 1, 1]) * d
        tz = (omega[n, 2] + 0.5 * alpha[n, 2] * d + omega_o[n] * A_prev[n, 2, 1]) * d
        phi2 = tx * tx + ty * ty + tz * tz
        phi = math.sqrt(phi2)
        if phi < 1e-8:
            a = 1.0 - phi2 / 6.0
            b = 0.5 - phi2 / 24.0
        else:
            a = math.sin(phi) / phi
            b = (1.0 - math.cos(phi)) / phi2
        # R = exp(−[θ×]) = I − a K + b K², K = [θ×]
        K00, K01, K02 = 0.0, -tz, ty
        K10, K11, K12 = tz, 0.0, -tx
        K20, K21, K22 = -ty, tx, 0.0
        KK00 = K01 * K10 + K02 * K20
        KK01 = K02 * K21
        KK02 = K01 * K12
        KK10 = K12 * K20
        KK11 = K10 * K01 + K12 * K21
        KK12 = K10 * K02
        KK20 = K21 * K10
        KK21 = K20 * K01
        KK22 = K20 * K02 + K21 * K12
        R[0, 0] = 1.0 - a * K00 + b * KK00
        R[0, 1] = -a * K01 + b * KK01
        R[0, 2] = -a * K02 + b * KK02
        R[1, 0] = -a * K10 + b * KK10
        R[1, 1] = 1.0 - a * K11 + b * KK11
        R[1, 2] = -a * K12 + b * KK12
        R[2, 0] = -a * K20 + b * KK20
        R[2, 1] = -a * K21 + b * KK21
        R[2, 2] = 1.0 - a * K22 + b * KK22
        for i in range(3):
            for j in range(3):
                Ap[i, j] = R[i, 0] * A_prev[n, 0, j] + R[i, 1] * A_prev[n, 1, j] + R[i, 2] * A_prev[n, 2, j]
                Pt[i, j] = P[n, i, j] + d * (P[n, i, 3 + j] + P[n, 3 + i, j]) + d * d * P[n, 3 + i, 3 + j]
        for i in range(3):
            for j in range(3):
                Ptt[n, i, j] = 0.5 * (Pt[i, j] + Pt[j, i])
        for s in range(S):
            b0 = Ap[0, 0] * vr[n, s, 0] + Ap[0, 1] * vr[n, s, 1] + Ap[0, 2] * vr[n, s, 2]
            b1 = Ap[1, 0] * vr[n, s, 0] + Ap[1, 1] * vr[n, s, 1] + Ap[1, 2] * vr[n, s, 2]
            b2 = Ap[2, 0] * vr[n, s, 0] + Ap[2, 1] * vr[n, s, 1] + Ap[2, 2] * vr[n, s, 2]
            pred[n, s, 0] = b0
            pred[n, s, 1] = b1
            pred[n, s, 2] = b2
            if not used[n, s]:
                innov[n, s, 0] = 0.0
                innov[n, s, 1] = 0.0
                innov[n, s, 2] = 0.0
                nis[n, s] = 0.0
                continue
            r0 = vm[n, s, 0] - b0
            r1 = vm[n, s, 1] - b1
            r2 = vm[n, s, 2] - b2
            innov[n, s, 0] = r0
            innov[n, s, 1] = r1
            innov[n, s, 2] = r2
            u0, u1, u2, w0, w1, w2 = tangent_basis(b0, b1, b2)
            # full-sphere residual (estimators._kernels.sphere_residual): Tᵀr = Tᵀv, b·v = 1 + b·r
            fs = sphere_residual(u0 * r0 + u1 * r1 + u2 * r2, w0 * r0 + w1 * r1 + w2 * r2,
                                 1.0 + b0 * r0 + b1 * r1 + b2 * r2)
            z1 = fs[0]
            z2 = fs[1]
            # H₂ = Tᵀ[b×] = [−t2; t1]: S₂ = H₂ P H₂ᵀ + σ² I
            h00, h01, h02 = -w0, -w1, -w2
            h10, h11, h12 = u0, u1, u2
            p00 = Ptt[n, 0, 0] * h00 + Ptt[n, 0, 1] * h01 + Ptt[n, 0, 2] * h02
            p01 = Ptt[n, 1, 0] * h00 + Ptt[n, 1, 1] * h01 + Ptt[n, 1, 2] * h02
            p02 = Ptt[n, 2, 0] * h00 + Ptt[n, 2, 1] * h01 + Ptt[n, 2, 2] * h02
            q00 = Ptt[n, 0, 0] * h10 + Ptt[n, 0, 1] * h11 + Ptt[n, 0, 2] * h12
            q01 = Ptt[n, 1, 0] * h10 + Ptt[n, 1, 1] * h11 + Ptt[n, 1, 2] * h12
            q02 = Ptt[n, 2, 0] * h10 + Ptt[n, 2, 1] * h11 + Ptt[n, 2, 2] * h12
            var = sig[n, s] * sig[n, s]
            s11 = h00 * p00 + h01 * p01 + h02 * p02 + var
            s12 = h10 * p00 + h11 * p01 + h12 * p02
            s22 = h10 * q00 + h11 * q01 + h12 * q02 + var
            det = s11 * s22 - s12 * s12
            nis[n, s] = (s22 * z1 * z1 - 2.0 * s12 * z1 * z2 + s11 * z2 * z2) / det


@njit(cache=True)
def subset_nis_kernel(pred, innov, sig, used, Ptt, out):
    """Joint NIS of all used sensors and of every leave-one-out subset (solution separation).

    For the m used sensors of a step, ``z`` (2m) stacks the tangent-plane residuals ``Tᵢᵀ rᵢ`` and ``H``
    (2m × 3) the rows ``Tᵢᵀ[bᵢ×]``; ``S = H P⁻_θθ Hᵀ + diag(σᵢ² I₂)``; the joint NIS ``zᵀ S⁻¹ z`` has 2m dof
    (the residuals share the prior error, so it is not the sum of the individual NIS). ``out (N, S+1)``:
    column s = the joint NIS with sensor s left out (NaN if s is not used; 0 if nothing is left), column S =
    the joint NIS of all used sensors.
    """
    N = pred.shape[0]
    Sn = pred.shape[1]
    z = np.zeros(2 * Sn)
    H = np.zeros((2 * Sn, 3))
    var = np.zeros(2 * Sn)
    owner = np.zeros(2 * Sn, dtype=np.int64)
    for n in range(N):
        m = 0
        for s in range(Sn):
            if not used[n, s]:
                continue
            b0, b1, b2 = pred[n, s, 0], pred[n, s, 1], pred[n, s, 2]
            u0, u1, u2, w0, w1, w2 = tangent_basis(b0, b1, b2)
            r0, r1, r2 = innov[n, s, 0], innov[n, s, 1], innov[n, s, 2]
            fs = sphere_residual(u0 * r0 + u1 * r1 + u2 * r2, w0 * r0 + w1 * r1 + w2 * r2,
                                 1.0 + b0 * r0 + b1 * r1 + b2 * r2)
            z[2 * m] = fs[0]
            z[2 * m + 1] = fs[1]
            H[2 * m, 0], H[2 * m, 1], H[2 * m, 2] = -w0, -w1, -w2
            H[2 * m + 1, 0], H[2 * m + 1, 1], H[2 * m + 1, 2] = u0, u1, u2
            var[2 * m] = sig[n, s] * sig[n, s]
            var[2 * m + 1] = var[2 * m]
            owner[2 * m] = s
            owner[2 * m + 1] = s
            m += 1
        for s in range(Sn + 1):
            if s < Sn and not used[n, s]:
                out[n, s] = np.nan
                continue
            rows = np.zeros(2 * m, dtype=np.int64)
            q = 0
            for i in range(2 * m):
                if owner[i] != s:
                    rows[q] = i
                    q += 1
            if q == 0:
                out[n, s] = 0.0
                continue
            Sm = np.empty((q, q))
            zz = np.empty(q)
            for a in range(q):
                ia = rows[a]
                zz[a] = z[ia]
                for c in range(q):
                    ic = rows[c]
                    acc = 0.0
                    for i in range(3):
                        for j in range(3):
                            acc += H[ia, i] * Ptt[n, i, j] * H[ic, j]
                    Sm[a, c] = acc
                Sm[a, a] += var[ia]
            x = np.linalg.solve(Sm, zz)
            acc = 0.0
            for a in range(q):
                acc += zz[a] * x[a]
            out[n, s] = acc
