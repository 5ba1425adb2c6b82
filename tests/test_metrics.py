"""Hand-computed cases of every estimation metric (testbed.metrics)."""

import numpy as np
import pytest
from scipy import stats

from testbed import metrics as M
from testbed.attitude import quat_mul, rotvec_to_quat

TOL = 1e-9  # round-off of a few trigonometric evaluations, deg


def _rot(axis, deg):
    a = np.asarray(axis, dtype=float)
    return rotvec_to_quat(np.radians(deg) * a / np.linalg.norm(a))


def test_attitude_error_angle():
    q_est = _rot([1, 2, 3], 40.0)
    q_true = quat_mul(_rot([0, 0, 1], 30.0), q_est)
    assert M.attitude_error_deg(q_true, q_est) == pytest.approx(30.0, abs=TOL)
    # vectorised and symmetric; −q is the same attitude
    qs = np.stack([q_true, -q_true])
    np.testing.assert_allclose(M.attitude_error_deg(qs, q_est), [30.0, 30.0], atol=TOL)
    assert M.attitude_error_deg(q_est, q_true) == pytest.approx(30.0, abs=TOL)


def test_summary_rms_p95_max_and_mask():
    err = np.array([3.0, 4.0, 0.0, 100.0])
    s = M.summary(err, mask=[True, True, False, False])
    assert s["rms"] == pytest.approx(np.sqrt(12.5))
    assert s["max"] == 4.0 and s["n"] == 2
    assert s["p95"] == pytest.approx(3.0 + 0.95 * 1.0)  # linear interpolation between 3 and 4
    assert np.isnan(M.summary(err, mask=np.zeros(4, bool))["rms"])
    with pytest.raises(ValueError, match="mask"):
        M.summary(err, mask=[True])


def test_nees_hand_case():
    # attitude error 0.1 rad about x (body frame, q_true = δq ⊗ q_est), rate error 0.02 rad/s about z
    q_est = _rot([0, 1, 0], 20.0)
    q_true = quat_mul(rotvec_to_quat([0.1, 0.0, 0.0]), q_est)
    P = np.diag([0.01, 1.0, 1.0, 1.0, 1.0, 1e-4])
    n = M.nees(q_true, [0.0, 0.0, 0.02], q_est, [0.0, 0.0, 0.0], P)
    assert n == pytest.approx(0.1**2 / 0.01 + 0.02**2 / 1e-4, rel=1e-9)  # 1 + 4
    # a singular or non-finite P gives NaN, never a silent number
    P_bad = P.copy()
    P_bad[0, 0] = np.nan
    assert np.isnan(M.nees(q_true, np.zeros(3), q_est, np.zeros(3), P_bad))


def test_anees():
    assert M.anees([6.0, 12.0, np.nan]) == pytest.approx(1.5)


def test_chi2_band_and_band_fraction():
    lo, hi = M.chi2_band(1, 2)
    assert lo == pytest.approx(stats.chi2.ppf(0.025, 2)) and hi == pytest.approx(stats.chi2.ppf(0.975, 2))
    lo4, hi4 = M.chi2_band(4, 6)
    assert lo4 == pytest.approx(stats.chi2.ppf(0.025, 24) / 4) and hi4 == pytest.approx(stats.chi2.ppf(0.975, 24) / 4)
    # 2 seeds × 4 steps, 6 dof: band for 12 dof / 2 = [2.20, 11.7]
    nees = np.array([[6.0, 0.1, 30.0, 6.0],
                     [6.0, 0.1, 30.0, np.nan]])
    r = M.nees_band_fraction(nees)
    assert r["fraction"] == pytest.approx(0.5) and r["below"] == pytest.approx(0.25)
    assert r["above"] == pytest.approx(0.25) and r["n_steps"] == 4
    # a step used by one run only is judged with that run's band; steps no run used are left out
    nis = np.array([[np.nan, 2.0, np.nan], [np.nan, np.nan, 40.0]])
    r = M.nis_band_fraction(nis)
    assert r["n_steps"] == 2 and r["fraction"] == pytest.approx(0.5)


def test_thesis_estimation_and_pointing_metrics():
    q = _rot([0.3, -0.2, 0.9], 50.0)
    q_x = quat_mul(q, _rot([1, 0, 0], 10.0))  # differs by 10° about ORC x, which is ⊥ v = [0, .707, .707]
    q_v = quat_mul(q, _rot([0, 1, 1], 10.0))  # about v itself: v does not move
    assert M.estimation_metric_deg(q, q_x) == pytest.approx(10.0, abs=1e-7)
    assert M.estimation_metric_deg(q, q_v) == pytest.approx(0.0, abs=1e-6)
    assert M.pointing_metric_deg(q_x, q) == pytest.approx(10.0, abs=1e-7)


def test_diverged():
    dt = 1.0
    err = np.zeros(200)
    err[10:71] = 31.0  # 61 steps above 30°: 61 s > 60 s
    assert M.diverged(err, dt)
    err[70] = 0.0  # exactly 60 s is not "more than 60 s"
    assert not M.diverged(err, dt)
    assert M.diverged(np.zeros(5), dt, q_est=np.array([[0, 0, 0, np.nan]] * 5))
    assert M.diverged(np.array([0.0, np.inf]), dt)


def test_time_to_recover():
    t = np.arange(400.0)
    err = np.full(400, 0.1)
    err[100:150] = 5.0  # anomaly effect lasting until t = 150
    err[160] = 5.0  # one more spike after the anomaly's end at t = 120
    # nominal RMS 0.2 -> threshold 0.6: good from t = 161 on for ≥ 60 s
    assert M.time_to_recover_s(err, t, anomaly_end_s=120.0, nominal_rms_deg=0.2) == pytest.approx(41.0)
    # recovered already at the end of the anomaly
    assert M.time_to_recover_s(np.full(400, 0.1), t, 120.0, 0.2) == 0.0
    # a good stretch shorter than 60 s before the end of the run does not count
    err2 = np.full(400, 5.0)
    err2[360:] = 0.1
    assert M.time_to_recover_s(err2, t, 120.0, 0.2) == np.inf


def test_phase_rms_splits_sunlit_and_eclipse():
    from testbed.metrics import phase_rms_deg

    err = np.array([1.0, 1.0, 3.0, 3.0, 5.0])
    ecl = np.array([False, False, True, True, True])
    out = phase_rms_deg(err, ecl, mask=np.array([True, True, True, True, False]))
    assert out["sunlit_rms"] == 1.0 and out["eclipse_rms"] == 3.0
    assert (out["sunlit_n"], out["eclipse_n"]) == (2.0, 2.0)
    assert np.isnan(phase_rms_deg(err, np.zeros(5, bool))["eclipse_rms"])


def test_events_and_per_event_rms():
    from testbed.metrics import events, per_event_rms_deg

    act = np.array([0, 1, 1, 0, 0, 1, 0, 1, 1, 1], bool)
    assert events(act) == [(1, 3), (5, 6), (7, 10)]
    err = np.array([0, 3, 4, 0, 0, 2, 0, 1, 1, 1], float)
    np.testing.assert_allclose(per_event_rms_deg(err, act), [np.sqrt(12.5), 2.0, 1.0])
    # an event outside the mask is left out
    mask = np.ones(10, bool)
    mask[5] = False
    np.testing.assert_allclose(per_event_rms_deg(err, act, mask), [np.sqrt(12.5), 1.0])


def test_independent_directions_counts_the_sun_once():
    from testbed.metrics import independent_directions

    valid = {"sun_fine": [1, 1, 0, 0], "sun_coarse": [1, 0, 0, 0], "nadir": [0, 0, 1, 0], "mag": [1, 1, 1, 1]}
    np.testing.assert_array_equal(independent_directions(valid), [2, 2, 2, 1])
    np.testing.assert_array_equal(independent_directions(valid, star_valid=[0, 0, 0, 1]), [2, 2, 2, 3])
