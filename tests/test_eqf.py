"""A second outside data set and a peer estimator: gtsam's ``Data/EqFdata.csv`` (Fornasier et al., "Overcoming
bias: equivariant filter design for biased attitude estimation with online calibration", IEEE RA-L 2022;
12,001 steps at 200 Hz: biased gyro, two direction sensors, one of them uncalibrated, ground truth), imported
through :func:`testbed.telemetry_import.from_eqf_csv`, replayed through the gyro-form MEKF, and compared with the
example equivariant filter ``gtsam/examples/EqF.py`` run from the installed package (not copied).
"""

import math

import numpy as np
import pytest

from studies.author_telemetry import EQF_BURN_IN_S, eqf_comparison, eqf_telemetry
from testbed import metrics as M
from testbed.attitude import quat_to_dcm

# single-measurement angular error of the more precise sensor (σ = 0.1 per axis on a unit vector): RMS σ√2 rad
SINGLE_MEASUREMENT_RMS_DEG = math.degrees(0.1 * math.sqrt(2.0))  # 8.1°


@pytest.fixture(scope="module")
def tel():
    return eqf_telemetry()


def test_eqf_data_conventions(tel):
    """The importer's mapping (Hamilton active R → scalar-last q_bo with A_bo = Rᵀ; sensor 0 rotated back by the
    calibration S): each sensor then agrees with A(q_bo) d to its own noise. Expected median angle of
    normalise(v + N(0, σ²I)) is about σ√(2 ln 2)·… ≈ 1.18 σ rad (13.5° at σ = 0.2, 6.7° at 0.1); a wrong
    convention or a missing calibration (a 38° rotation) is off by tens of degrees."""
    A = quat_to_dcm(tel["q_bo"])
    for s, ref, sigma in (("sun_fine", "ref_sun_o", 0.2), ("mag", "ref_mag_o", 0.1)):
        v = tel[f"valid_{s}"]
        pred = np.einsum("nij,nj->ni", A[v], tel[ref][v])
        ang = np.degrees(np.arccos(np.clip(np.sum(pred * tel[f"meas_{s}"][v], axis=1), -1.0, 1.0)))
        # measured: 13.3° (σ 0.2) and 9.0° (σ 0.1; this sensor's noise is not isotropic): bound 1.5 × 1.18 σ
        assert np.median(ang) < 1.5 * math.degrees(1.18 * sigma), (s, np.median(ang))
    assert tel.meta["gyro_enabled"] and tel.n_steps == 12001 and math.isclose(tel.dt_s, 0.005, rel_tol=1e-9)


def test_gyro_mekf_beside_the_example_eqf(tel):
    table = eqf_comparison(("mekf",)).set_index("filter")
    mekf = table.loc["mekf (known calibration)", "rms_deg"]
    eqf = table.loc["gtsam EqF (estimates the calibration)", "rms_deg"]
    # Both fuse ~4,900 direction measurements over 60 s with the gyro: far better than one measurement (a
    # factor 4, i.e. at least 16 independent measurements per filter memory, is a loose floor).
    assert mekf < SINGLE_MEASUREMENT_RMS_DEG / 4, table
    assert eqf < SINGLE_MEASUREMENT_RMS_DEG / 4, table
    # The MEKF is given the calibration the EqF has to estimate (38°, from σ = 1 rad): with more information and
    # the same noise model it must not be worse than the peer by more than 25 % (linearisation differences).
    assert mekf <= 1.25 * eqf, table


def test_gyro_mekf_covariance_covers_its_error(tel):
    """The MEKF's published attitude covariance covers its error on outside data: |δθ| ≤ 3 √tr(P_θθ) after the
    burn-in on ≥ 97 % of the steps (a consistent 3-D Gaussian error exceeds it on < 1 %; margin for the
    non-Gaussian start and the data's non-isotropic sensor noise)."""
    from estimators import make
    from studies.author_telemetry import EQF_P0_ATT_DEG, EQF_P0_BIAS_RAD_S, replay_external

    est = make("mekf", model="gyro", gyro_sigma_rad_s=tel.meta["gyro_sigma_rad_s"],
               gyro_bias_walk_rad_s_sqrt_s=tel.meta["gyro_bias_walk_rad_s_sqrt_s"],
               gyro_bias_sigma0_rad_s=EQF_P0_BIAS_RAD_S)
    P0 = np.diag([math.radians(EQF_P0_ATT_DEG) ** 2] * 3 + [EQF_P0_BIAS_RAD_S**2] * 3)
    h = replay_external(tel, est, P0=P0)
    after = tel["t_s"] >= tel["t_s"][0] + EQF_BURN_IN_S
    err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
    assert np.all(np.isfinite(err))
    sig = np.sqrt(np.einsum("nii->ni", h.P[:, :3, :3]).sum(axis=1))  # rad, total attitude σ
    inside = np.radians(err[after]) <= 3.0 * sig[after]
    assert inside.mean() >= 0.97, inside.mean()
