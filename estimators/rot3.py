"""The one conversion between the project's attitude quaternion and GTSAM's ``Rot3``.

GTSAM's ``Rot3`` is an active rotation ``nRb`` (``v_n = R v_b``), Hamilton convention. The project's
``q_bo`` (scalar last) gives the passive attitude matrix ``A_bo`` (thesis Eq 3.10, ``v_b = A_bo v_o``), so
``R_ob = A_boᵀ``. The body-frame error ``δθ`` of :func:`testbed.attitude.attitude_error` is GTSAM's right
perturbation: ``R_true = R_est · Exp(δθ)``. Everything crosses between the two conventions here only,
through the matrix form (no quaternion-component shuffling, so no Hamilton/JPL sign slips).
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from testbed.attitude import dcm_to_quat, quat_to_dcm

__all__ = ["quat_to_rot3", "rot3_to_quat"]


def quat_to_rot3(q_bo: ArrayLike) -> gtsam.Rot3:
    """``gtsam.Rot3`` ``R_ob`` (body → reference, active) of a unit quaternion ``q_bo`` of shape (4,)."""
    return gtsam.Rot3(np.ascontiguousarray(quat_to_dcm(q_bo).T))


def rot3_to_quat(R_ob: gtsam.Rot3) -> np.ndarray:
    """Unit quaternion ``q_bo`` (scalar last, ``q4 >= 0``), shape (4,), of a ``gtsam.Rot3`` ``R_ob``."""
    return dcm_to_quat(R_ob.matrix().T)
