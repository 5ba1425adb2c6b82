"""The Wahba snapshot solver and the lock-out / divergence monitor (estimators.wahba, estimators.monitor)."""

import dataclasses

import numpy as np
import pytest
from scipy import stats

from estimators import MONITORED, Monitored, make, run
from estimators.wahba import rate_fit, solve_wahba
from testbed import metrics as M
from testbed.attitude import attitude_error, quat_mul, quat_normalize, quat_to_dcm, rotvec_to_quat
from testbed.scenario import Scenario
from testbed.simulator import simulate

LOCKOUT_S = 30.0  # the monitor's default lock-out time


def test_wahba_exact_without_noise_and_chi2_with_noise():
    rng = np.random.default_rng(0)
    q = quat_normalize(rng.standard_normal(4))
    A = quat_to_dcm(q)
    Vo = rng.standard_normal((4, 3))
    Vo /= np.linalg.norm(Vo, axis=1, keepdims=True)
    sol = solve_wahba(Vo @ A.T, Vo, [0.01] * 4)
    # noise-free: the attitude exactly (round-off of the SVD: 1e-12 rad)
    assert np.linalg.norm(attitude_error(q, sol.q)) < 1e-12 and sol.chi2 < 1e-20 and sol.dof == 5
    # noisy: 2·loss is χ²(2m − 3); its mean over 400 draws within 4 standard errors (√(2·5/400) = 0.16)
    chi2 = []
    for _ in range(400):
        Vb = Vo @ A.T + rng.standard_normal((4, 3)) * 0.01
        Vb /= np.linalg.norm(Vb, axis=1, keepdims=True)
        chi2.append(solve_wahba(Vb, Vo, [0.01] * 4).chi2)
    assert abs(np.mean(chi2) - 5.0) < 4 * np.sqrt(2 * 5 / 400) * 1.05
    # parallel vectors or one vector: no attitude
    assert solve_wahba(Vo[:1], Vo[:1], [0.01]) is None
    assert solve_wahba([Vo[0], Vo[0]], [Vo[0], Vo[0]], [0.01, 0.01]) is None


def test_rate_fit_recovers_a_constant_rate():
    """q(t) = δq(ω t) ⊗ q₀ (Markley product, body-frame rate): the fitted slope is ω to round-off; its variance
    σ²/Σ(t − t̄)² (least squares)."""
    rng = np.random.default_rng(1)
    w = np.array([0.01, -0.02, 0.005])
    q0 = quat_normalize(rng.standard_normal(4))
    t = np.arange(10.0)
    qs = [quat_mul(rotvec_to_quat(w * ti), q0) for ti in t]
    omega, var = rate_fit(t, qs, 1e-3)
    np.testing.assert_allclose(omega, w, atol=1e-12)
    assert var == pytest.approx(1e-6 / np.sum((t - t.mean()) ** 2))
    assert rate_fit(t[:2], qs[:2], 1e-3) is None


@pytest.fixture(scope="module")
def short_tel():
    s = Scenario()
    return simulate(s.replace(time=dataclasses.replace(s.time, duration_s=300.0)))


@pytest.mark.parametrize("name", ["mekf-huber", "fg-huber"])
def test_monitor_recovers_a_locked_out_robust_estimator(name, short_tel):
    """Started 120° off with a 5.4°/s rate error, the robust estimator rejects every (correct) measurement and
    stays diverged (> 30°: DESIGN.md's divergence threshold) while the monitored one is re-initialised after
    the lock-out time and then meets the issue's 3° target, with the event published and counted."""
    tel = short_tel
    q0 = quat_mul(rotvec_to_quat(np.array([0.0, 0.0, np.deg2rad(120.0)])), tel["q_bo"][0])
    w0 = tel["omega_bi_b"][0] + np.deg2rad([3.0, -4.0, 2.0])
    P0 = np.diag([np.deg2rad(0.5) ** 2] * 3 + [np.deg2rad(0.01) ** 2] * 3)
    mon = make(name)
    assert isinstance(mon, Monitored)
    raw = run(tel, mon.estimator, q0=q0, omega0=w0, P0=P0)
    h = run(tel, mon, q0=q0, omega0=w0, P0=P0)
    late = slice(200, None)
    assert M.attitude_error_deg(tel["q_bo"], raw.q_bo)[late].min() > 30.0
    k = np.flatnonzero(h.reinit)
    assert len(k) >= 1 and LOCKOUT_S <= tel["t_s"][k[0]] - tel["t_s"][0] <= LOCKOUT_S + 5.0, k
    err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
    assert M.summary(err, np.arange(len(err)) >= k[0] + 30)["rms"] < 3.0


def test_monitor_is_silent_on_a_nominal_run(short_tel):
    """From the seeded 5° start, nominal telemetry: no re-initialisation (the snapshot agrees with the
    estimate within the 99.9 % gate), identical estimates to the unmonitored filter, events published."""
    mon = make("mekf-huber")
    h = run(short_tel, mon, rng=np.random.default_rng(3))
    raw = run(short_tel, mon.estimator, rng=np.random.default_rng(3))
    assert h.reinit.sum() == 0
    np.testing.assert_array_equal(h.q_bo, raw.q_bo)
    est = make("mekf-huber")
    est.reset(0.0, short_tel["q_bo"][0], short_tel["omega_bi_b"][0], np.eye(6) * 1e-4)
    e = est.step(0, short_tel.measurements(0), short_tel.controls(0))
    assert set(e.extra["monitor"]) == {"detect", "reinit", "locked_out", "n_detect", "n_reinit"}


def test_momentum_bound_and_params():
    """τ_ext = √3 m_max B_max + τ_d (thesis preset: 2.18e-5 N·m); parameters pass to the wrapped estimator."""
    mon = Monitored(make("mekf-huber").estimator)
    mon.reset(0.0, [0, 0, 0, 1], np.zeros(3), np.eye(6) * 1e-4)
    assert mon.tau_ext_ == pytest.approx(np.sqrt(3) * 0.2 * 6e-5 + 1e-6)
    m = make("mekf-huber", gamma=2.0, lockout_s=10.0)
    assert m.lockout_s == 10.0 and m.estimator.gamma == 2.0
    assert {"mekf-huber", "mekf-cauchy", "fg-l2", "fg-huber", "fg-cauchy", "fg-gnc"} <= set(MONITORED)
    with pytest.raises(ValueError, match="snapshot_steps"):
        Monitored(make("mekf").__class__(), snapshot_steps=1).reset(0.0, [0, 0, 0, 1], np.zeros(3), np.eye(6))
    assert float(stats.chi2.ppf(0.999, 3)) == pytest.approx(16.27, abs=0.01)


class _Failing:
    """An estimator that raises a numerical failure at step 4 (as GTSAM does after a divergence)."""

    def __init__(self):
        self.inner = make("mekf")

    def get_params(self, deep=True):
        return {}

    def reset(self, t_s, q_bo, omega_bi_b, P0):
        self.inner.reset(t_s, q_bo, omega_bi_b, P0)

    def step(self, k, meas, ctrl):
        if k == 4:
            raise RuntimeError("Indeterminate linear system")
        return self.inner.step(k, meas, ctrl)


def test_monitor_reinitialises_after_a_numerical_failure(short_tel):
    """A RuntimeError of the estimator is a detection ("failure"): re-initialised from the snapshot at once."""
    mon = Monitored(_Failing())
    h = run(short_tel, mon, rng=np.random.default_rng(0), stop=40)
    assert np.flatnonzero(h.reinit).tolist() == [4]
    # the snapshot of sun + mag (+ nadir) is within a few σ of the truth (σ ≈ 0.1–0.6°): 3° is the target
    assert M.attitude_error_deg(short_tel["q_bo"][:40], h.q_bo)[4:].max() < 3.0
