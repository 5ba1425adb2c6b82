"""The Wahba snapshot solver and the lock-out / divergence monitor (estimators.wahba, estimators.monitor)."""

import dataclasses

import numpy as np
import pytest
from scipy import stats

from anomalies.generic import Bias
from estimators import MONITORED, Monitored, make, run
from estimators import monitor as monitor_module
from estimators.run import HistoryRecorder
from estimators.wahba import rate_fit, solve_wahba
from testbed import metrics as M
from testbed.attitude import attitude_error, quat_mul, quat_normalize, quat_to_dcm, rotvec_to_quat
from testbed.replay import initial_estimate, replay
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


# ---------------------------------------------------------------------------------------------- block path
def _histories(tel, name, q0, w0, P0, stop=None, **overrides):
    """The same monitored replay through ``Monitored.replay_batch`` (blocks) and ``Monitored.step`` (per step):
    ``(monitor, EstimateHistory)`` of each."""
    stop = tel.n_steps if stop is None else stop
    out = []
    for block in (True, False):
        mon = make(name, **overrides)
        mon.reset(float(tel["t_s"][0]), q0, w0, P0)
        rec = HistoryRecorder(stop)
        if block:
            cpu = mon.replay_batch(tel, 0, stop, rec)
            assert cpu is not None and cpu.shape == (stop,)
        else:
            _, cpu = replay(tel, mon.step, stop=stop, collect=rec)
        out.append((mon, rec.history(np.arange(stop), tel["t_s"][:stop], cpu)))
    return out


def _assert_identical(a, b):
    """Every array of two histories (and the monitor's own state) equal bit for bit (NaN where NaN)."""
    (ma, ha), (mb, hb) = a, b
    for f in ("k", "t_s", "q_bo", "omega_bi_b", "P", "reinit"):
        np.testing.assert_array_equal(getattr(ha, f), getattr(hb, f), err_msg=f)
    for f in ("nis", "weights", "innovations", "S", "rejected"):
        da, db = getattr(ha, f), getattr(hb, f)
        assert list(da) == list(db), f
        for s in da:
            np.testing.assert_array_equal(da[s], db[s], err_msg=f"{f}[{s}]")
    assert (ma.n_detect_, ma.n_reinit_, ma.t_reinit_) == (mb.n_detect_, mb.n_reinit_, mb.t_reinit_)
    np.testing.assert_array_equal(ma.fs_, mb.fs_)
    np.testing.assert_array_equal(ma.ist_, mb.ist_)
    assert [e[0] for e in ma.snaps_] == [e[0] for e in mb.snaps_]


def _seeded(tel, seed):
    return initial_estimate(tel, np.random.default_rng(seed), 5.0, 0.1)


@pytest.fixture(scope="module")
def orbit_tel():
    return simulate(Scenario())  # the thesis scenario: one orbit at 1 s steps


def test_block_path_is_the_step_path_on_a_nominal_orbit(orbit_tel, monkeypatch):
    """Issue 16: the monitored MEKF replays in compiled blocks with the per-step history bit for bit (every
    array, the monitor's windows and counters); ``estimators.run`` takes that path (``step`` is never called)."""
    for name in ("mekf-huber", "mekf+mon"):
        _assert_identical(*_histories(orbit_tel, name, *_seeded(orbit_tel, 3)))
    h_step = _histories(orbit_tel, "mekf-huber", *_seeded(orbit_tel, 3))[1][1]

    def no_step(*args, **kwargs):
        raise AssertionError("Monitored.step called on the block path")

    monkeypatch.setattr(Monitored, "step", no_step)
    q0, w0, P0 = _seeded(orbit_tel, 3)
    h = run(orbit_tel, make("mekf-huber"), q0=q0, omega0=w0, P0=P0)
    np.testing.assert_array_equal(h.q_bo, h_step.q_bo)
    np.testing.assert_array_equal(h.P, h_step.P)


@pytest.fixture(scope="module")
def fault_tels():
    s = Scenario().replace(time=dataclasses.replace(Scenario().time, duration_s=900.0))
    return {tgt: simulate(s, anomalies=[Bias(target=tgt, magnitude=mag, onset_s=200.0)])
            for tgt, mag in (("mag", 0.3), ("sun_fine", 0.5))}


@pytest.mark.parametrize("case", ["lockout-huber", "lockout-cauchy", "sun_fine-bias", "mag-bias-l2"])
def test_block_path_is_the_step_path_when_the_monitor_acts(case, short_tel, fault_tels):
    """Faulted runs where the monitor detects, and acts: re-initialised after a lock-out (120° off, both robust
    losses) and after a 0.5 sun-sensor bias; detections with the hold-off elapsed but the snapshot agreeing with
    the estimate (0.3 magnetometer bias, L2 filter: the block goes on). Histories identical bit for bit."""
    if case.startswith("lockout"):
        tel = short_tel
        q0 = quat_mul(rotvec_to_quat(np.array([0.0, 0.0, np.deg2rad(120.0)])), tel["q_bo"][0])
        init = (q0, tel["omega_bi_b"][0] + np.deg2rad([3.0, -4.0, 2.0]),
                np.diag([np.deg2rad(0.5) ** 2] * 3 + [np.deg2rad(0.01) ** 2] * 3))
        name = "mekf-" + case.split("-")[1]
    else:
        tel = fault_tels[case.split("-")[0]]
        init = _seeded(tel, 3)
        name = "mekf+mon" if case.endswith("l2") else "mekf-huber"
    a, b = _histories(tel, name, *init)
    _assert_identical(a, b)
    mon, h = a
    assert mon.n_detect_ > 0
    if case == "mag-bias-l2":  # the case exercises an action without re-initialisation
        assert mon.n_reinit_ == 0 and mon.n_detect_ > 1
    else:
        assert mon.n_reinit_ >= 1 and h.reinit.sum() == mon.n_reinit_


def test_block_path_after_a_numerical_failure(short_tel):
    """A covariance of 1e200 rad² overflows the MEKF at its first step (a ``FloatingPointError``): the block path
    hands that step to ``Monitored.step`` ("failure", re-initialised from the snapshot) and resumes in blocks."""
    tel = short_tel
    init = (tel["q_bo"][0], tel["omega_bi_b"][0], np.eye(6) * 1e200)
    a, b = _histories(tel, "mekf-huber", *init, stop=120)
    _assert_identical(a, b)
    assert np.flatnonzero(a[1].reinit).tolist() == [0]
    mon = make("mekf-huber")
    mon.reset(0.0, *init)
    assert mon.step(0, tel.measurements(0), tel.controls(0)).extra["monitor"]["detect"] == ("failure",)


def test_block_path_declines_without_a_block_estimator(short_tel):
    """``None`` (the caller replays step by step) when the wrapped estimator has no block path."""
    for est in (Monitored(_Failing()), make("mekf-adaptive+mon")):
        est.reset(0.0, short_tel["q_bo"][0], short_tel["omega_bi_b"][0], np.eye(6) * 1e-4)
        assert est.replay_batch(short_tel, 0, 10, HistoryRecorder(10)) is None


def test_nis_gates_and_ring_buffer_growth(short_tel, monkeypatch):
    """The χ² gates computed once equal scipy's quantile per dof; windows longer than the initial ring (256 s at
    1 s steps: 257 rows > 128) grow the buffers, with the same history and window sums as buffers that never
    had to grow (and the block path the same as the step path)."""
    mon = make("mekf-huber")
    mon.reset(0.0, short_tel["q_bo"][0], short_tel["omega_bi_b"][0], np.eye(6) * 1e-4)
    for d in (2, 4, 120, 256):
        assert mon.gates_[d] == float(stats.chi2.isf(mon.nis_alpha, d))
    cap0 = mon.fbuf_.shape[0]
    long = {"nis_window_s": 2.0 * cap0, "momentum_window_s": 2.0 * cap0}
    init = _seeded(short_tel, 1)
    grown = _histories(short_tel, "mekf-huber", *init, **long)
    _assert_identical(*grown)
    assert grown[0][0].fbuf_.shape[0] > cap0 and grown[0][0].ist_[1] > cap0
    monkeypatch.setattr(monitor_module, "_CAPACITY", 8 * cap0)
    big = _histories(short_tel, "mekf-huber", *init, **long)
    assert big[0][0].fbuf_.shape[0] == 8 * cap0
    _assert_identical(grown[0], big[0])
