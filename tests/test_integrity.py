"""Attitude integrity (fdir.integrity; issue 19): protection levels against closed forms and on a replay."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from fdir.integrity import (
    IntegrityBudget,
    SolutionSeparationBank,
    covariance_pl,
    integrity_state,
    snapshot_covariance,
    solution_separation_pl,
)


def test_covariance_pl_closed_form_and_coverage():
    sigma = 1e-3
    assert covariance_pl(sigma**2 * np.eye(3), 1e-3) == pytest.approx(sigma * math.sqrt(stats.chi2.isf(1e-3, 3)))
    # 6x6 input uses the attitude block; a non-finite covariance gives an infinite PL
    P6 = np.diag([sigma**2] * 3 + [1.0] * 3)
    assert covariance_pl(P6, 1e-3) == pytest.approx(covariance_pl(sigma**2 * np.eye(3), 1e-3))
    assert np.isinf(covariance_pl(np.full((3, 3), np.inf), 1e-3))
    # coverage on an anisotropic covariance: P(|dtheta| > PL) <= p; 40,000 draws, bound p + 4 binomial SE
    rng = np.random.default_rng(0)
    L = rng.standard_normal((3, 3))
    P = L @ L.T * 1e-6 + np.diag([1e-6, 1e-8, 1e-9])
    p = 0.01
    x = rng.multivariate_normal(np.zeros(3), P, size=40_000)
    rate = np.mean(np.linalg.norm(x, axis=1) > covariance_pl(P, p))
    assert rate <= p + 4 * math.sqrt(p * (1 - p) / 40_000)
    with pytest.raises(ValueError, match=r"covariance_pl\.p"):
        covariance_pl(P, 0.0)


def test_snapshot_covariance_of_perpendicular_vectors():
    s = 2e-3
    x, y, z = np.eye(3)
    # two perpendicular vectors: information diag(1, 1, 2)/σ² (each gives I − bbᵀ)
    np.testing.assert_allclose(snapshot_covariance([x, y], [s, s]), s**2 * np.diag([1.0, 1.0, 0.5]))
    np.testing.assert_allclose(snapshot_covariance([x, y, z], [s, s, s]), s**2 / 2 * np.eye(3))
    assert np.all(np.isinf(snapshot_covariance([x, -x], [s, s])))  # parallel: rotation about x unobservable


def test_solution_separation_pl_closed_form():
    """Three perpendicular vectors (σ each); excluding z leaves the two-perpendicular-vector sub-solution:
    P₀ = σ²/2 I, P_z = σ² diag(1, 1, 1/2), P_z − P₀ = diag(σ²/2, σ²/2, 0); by the formulas of the module
    PL_z = sqrt(σ²/2 · χ²₃⁻¹(1 − P_fa/3)) + sqrt(σ² · χ²₃⁻¹(1 − P_HMI/4 / P_fault))."""
    s = 1e-3
    b = IntegrityBudget(p_hmi=1e-6, p_fa=1e-4, p_fault=1e-3)
    x, y, z = np.eye(3)
    P0 = snapshot_covariance([x, y, z], [s] * 3)
    subs = [snapshot_covariance([y, z], [s] * 2), snapshot_covariance([x, z], [s] * 2),
            snapshot_covariance([x, y], [s] * 2)]
    pl, T, pl0 = solution_separation_pl(P0, subs, b)
    k_fa = math.sqrt(stats.chi2.isf(1e-4 / 3, 3))
    k_md = math.sqrt(stats.chi2.isf(1e-6 / 4 / 1e-3, 3))
    expected = math.sqrt(s**2 / 2) * k_fa + s * k_md
    np.testing.assert_allclose(T, math.sqrt(s**2 / 2) * k_fa)
    assert pl == pytest.approx(expected)
    assert pl0 == pytest.approx(math.sqrt(s**2 / 2 * stats.chi2.isf(1e-6 / 4, 3)))
    assert pl > pl0
    # two vectors only: every sub-solution is unobservable, so the PL is infinite (integrity unavailable)
    pl2, _, _ = solution_separation_pl(snapshot_covariance([x, y], [s] * 2),
                                       [snapshot_covariance([x], [s]), snapshot_covariance([y], [s])], b)
    assert math.isinf(pl2)


def test_integrity_state_definitions():
    al = math.radians(5.0)
    err = np.radians([1.0, 1.0, 6.0, 6.0, 6.0])
    pl = np.radians([2.0, 0.5, 4.0, 4.0, 7.0])
    alert = np.array([False, False, False, True, False])
    st = integrity_state(err, pl, alert, al)
    np.testing.assert_array_equal(st["available"], [True, True, True, True, False])
    np.testing.assert_array_equal(st["mi"], [False, True, True, True, False])
    np.testing.assert_array_equal(st["hmi"], [False, False, True, False, False])


def test_budget_fields_are_named():
    with pytest.raises(ValueError, match=r"IntegrityBudget\.p_hmi"):
        IntegrityBudget(p_hmi=0.0)
    with pytest.raises(ValueError, match=r"IntegrityBudget\.alert_limit_deg"):
        IntegrityBudget(alert_limit_deg=-1.0)


def _run(offset_s: float, anomaly: dict | None = None):
    """900 s of the thesis preset starting ``offset_s`` after its epoch (sunlit until 2882 s, then eclipse)."""
    import dataclasses

    import anomalies
    from testbed.environment import start_time
    from testbed.scenario import thesis
    from testbed.simulator import simulate

    base = thesis(duration_s=900.0)
    jd, fr = start_time(base)
    base = base.replace(time=dataclasses.replace(base.time, start_jd=jd + fr + offset_s / 86400.0))
    return simulate(base, anomalies=[anomalies.make(**anomaly)] if anomaly else [])


@pytest.fixture(scope="module")
def eclipse_run():
    """In eclipse (from 3000 s): earth sensor + magnetometer, two directions, no redundancy."""
    return _run(3000.0)


@pytest.fixture(scope="module")
def sunlit_runs():
    """In sun following (from 1500 s): fine + coarse sun sensor (one direction, measured twice) + magnetometer,
    with a 0.2 (≈ 11°) step bias and a 3e-4/s drift on the fine sun sensor from 300 s."""
    return (_run(1500.0, {"name": "bias", "target": "sun_fine", "magnitude": 0.2, "onset_s": 300.0}),
            _run(1500.0, {"name": "drift", "target": "sun_fine", "rate_per_s": 3e-4, "onset_s": 300.0}))


def _replay_bank(tel):
    import estimators
    from testbed.replay import initial_estimate, replay

    bank = SolutionSeparationBank(estimators.make("mekf"), sensors=("nadir", "mag", "sun_fine", "sun_coarse"),
                                  budget=IntegrityBudget(p_hmi=1e-5, p_fa=1e-3, p_fault=1e-3, alert_limit_deg=5.0))
    q0, w0, P0 = initial_estimate(tel, np.random.default_rng(1), 1.0, 0.01)
    bank.reset(0.0, q0, w0, P0)
    out, _ = replay(tel, bank.step)
    return out


def test_solution_separation_bank_on_a_replay(eclipse_run):
    """In eclipse two vectors are valid, so excluding either leaves a rotation observable only through the
    dynamics: the sub-filters' covariance grows and the solution-separation PL with it, while the covariance PL
    stays near the all-in-view accuracy; the covariance PL bounds the nominal error at every step after
    convergence (no misleading information at p_hmi = 1e-5)."""
    from testbed.metrics import attitude_error_deg

    nominal = eclipse_run
    assert nominal["eclipse"].all() and nominal["valid_nadir"].all() and nominal["valid_mag"].all()
    out = _replay_bank(nominal)
    err = np.radians(attitude_error_deg(nominal["q_bo"], np.array([e.q_bo for e in out])))
    pl_cov = np.array([e.extra["pl_cov_rad"] for e in out])
    pl_ss = np.array([e.extra["pl_ss_rad"] for e in out])
    alert = np.array([e.extra["ss_alert"] for e in out])
    conv = slice(200, None)
    assert np.all(err[conv] < pl_cov[conv])
    assert np.all(pl_ss >= pl_cov)  # the SS PL includes the fault-free term at a smaller risk share
    assert np.median(pl_ss[-100:]) > 3 * np.median(pl_cov[-100:])
    assert alert.dtype == bool


def test_solution_separation_alerts_on_a_fine_sun_sensor_fault(sunlit_runs):
    """In sunlight the coarse sun sensor measures the fine one's direction again, so the sub-filter without
    the fine sensor keeps the attitude: a fault on the fine sensor pulls the all-in-view solution away from it
    and the monitor alerts. A step that large moves the estimate past the alert limit within a few
    steps, faster than any test can (the stated fraction of such runs is a study result); a slowly growing
    fault (a 3e-4/s drift) is flagged before the error reaches the alert limit (5°)."""
    from testbed.metrics import attitude_error_deg

    step_fault, drift = sunlit_runs
    onset = 300
    for tel, must_precede in ((step_fault, False), (drift, True)):
        out = _replay_bank(tel)
        err = attitude_error_deg(tel["q_bo"], np.array([e.q_bo for e in out]))
        alert = np.array([e.extra["ss_alert"] for e in out])
        assert not alert[200:onset].any()
        assert alert[onset:].any()
        first_alert = onset + int(np.argmax(alert[onset:]))
        over = np.nonzero(err[onset:] > 5.0)[0]
        assert over.size  # the fault does reach the alert limit
        if must_precede:
            assert first_alert < onset + over[0]
