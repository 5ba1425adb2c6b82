"""Every recovery policy changes exactly the measurements (and controls) it should, and nothing else."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import anomalies
import fdir
from fdir.detectors import PerfectDetector
from fdir.isolators import PerfectIsolator
from fdir.recovery import Combination, Ignore, NoRecovery, Reset, Top2, exclusion_of, remove_wheel
from fdir.registry import RECOVERY_POLICIES
from testbed.attitude import quat_to_dcm
from testbed.interfaces import DIRECTION_SENSORS, Controls, Estimate, Measurements
from testbed.replay import replay
from testbed.scenario import Scenario
from testbed.simulator import simulate

Q_TRUE = np.array([0.1, -0.2, 0.3, 0.9])
Q_TRUE = Q_TRUE / np.linalg.norm(Q_TRUE)


def _meas(corrupt: str | None = None) -> Measurements:
    rng = np.random.default_rng(3)
    A = quat_to_dcm(Q_TRUE)
    refs = {s: v / np.linalg.norm(v) for s, v in zip(DIRECTION_SENSORS, rng.standard_normal((4, 3)), strict=True)}
    vec = {s: A @ refs[s] for s in DIRECTION_SENSORS}
    if corrupt:
        v = vec[corrupt] + np.array([0.3, -0.2, 0.1])
        vec[corrupt] = v / np.linalg.norm(v)
    return Measurements(k=5, t_s=5.0, vectors_b=vec, valid=dict.fromkeys(DIRECTION_SENSORS, True), refs_o=refs,
                        sigma=dict.fromkeys(DIRECTION_SENSORS, 1e-3), mag_ref_o_T=np.array([2e-5, 0, 3e-5]),
                        omega_o_rad_s=1.1e-3, orbit_radius_m=6.9e6, eclipse=False, wheel_h_Nms=np.zeros(3),
                        A_oi=np.eye(3))


CTRL = Controls(np.array([1e-4, -2e-4, 3e-4]), np.array([0.01, 0.02, -0.03]), np.zeros(3))
PREV = Estimate(Q_TRUE, np.zeros(3), np.eye(6) * 1e-6)


def _valid(m: Measurements) -> dict[str, bool]:
    return dict(m.valid)


def test_registry_names():
    assert set(RECOVERY_POLICIES) == {"none", "ignore", "combination", "reset", "top2", "inflate"}


@pytest.mark.parametrize("name", sorted(RECOVERY_POLICIES))
def test_no_detection_changes_nothing(name):
    pol = RECOVERY_POLICIES[name]()
    pol.reset(np.eye(6), np.eye(3))
    m = _meas()
    act = pol.apply(5, m, CTRL, False, None, PREV)
    assert act.meas is m and act.ctrl is CTRL and not act.reset and act.excluded == ()


@pytest.mark.parametrize("target", [*DIRECTION_SENSORS, "sun_both"])
def test_ignore_excludes_exactly_the_isolated_sensor(target):
    pol = Ignore()
    pol.reset(np.eye(6), np.eye(3))
    m = _meas()
    before = _valid(m)
    act = pol.apply(5, m, CTRL, True, target, PREV)
    gone = set(exclusion_of(target))
    assert act.excluded == tuple(exclusion_of(target))
    assert {s for s, v in act.meas.valid.items() if not v} == gone
    assert _valid(m) == before  # the original measurements are untouched (a copy was edited)
    for s in DIRECTION_SENSORS:
        assert act.meas.vectors_b[s] is m.vectors_b[s]
    assert act.ctrl is CTRL and not act.reset


@pytest.mark.parametrize("wheel", [0, 1, 2])
def test_ignore_models_an_isolated_wheel_as_dead(wheel):
    pol = Ignore()
    pol.reset(np.eye(6), np.eye(3))
    m = _meas()
    act = pol.apply(5, m, CTRL, True, f"wheel_{'xyz'[wheel]}", PREV)
    expect = CTRL.wheel_torque_b.copy()
    expect[wheel] = 0.0
    np.testing.assert_allclose(act.ctrl.wheel_torque_b, expect, atol=1e-18)
    np.testing.assert_array_equal(act.ctrl.dipole_b, CTRL.dipole_b)
    np.testing.assert_array_equal(CTRL.wheel_torque_b, [1e-4, -2e-4, 3e-4])  # original untouched
    assert act.meas is m


def test_remove_wheel_with_skewed_axes():
    W = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1, 1, 1] / np.sqrt(3)])
    tau = np.array([1e-4, 2e-4, -1e-4, 5e-5])
    c = Controls(W.T @ tau, np.zeros(3), np.zeros(3))
    out = remove_wheel(c, 3, W)
    # the minimum-norm distribution of N_w over 4 wheels, with the skew wheel's share removed
    tau_mn = np.linalg.pinv(W.T) @ (W.T @ tau)
    tau_mn[3] = 0.0
    np.testing.assert_allclose(out.wheel_torque_b, W.T @ tau_mn, atol=1e-18)


def test_ignore_magnetorquers_zeroes_the_dipole():
    pol = Ignore()
    pol.reset(np.eye(6), np.eye(3))
    act = pol.apply(5, _meas(), CTRL, True, "magnetorquers", PREV)
    np.testing.assert_array_equal(act.ctrl.dipole_b, np.zeros(3))
    np.testing.assert_array_equal(act.ctrl.wheel_torque_b, CTRL.wheel_torque_b)


def _sequence(pol, seq):
    pol.reset(np.eye(6) * 2.0, np.eye(3))
    return [pol.apply(k, _meas(), CTRL, d, t, PREV).reset for k, (d, t) in enumerate(seq)]


SEQ = [(False, None), (True, "mag"), (True, "mag"), (True, "nadir"), (False, None), (True, "mag"), (False, None)]
# isolated target per step: None, mag, mag, nadir, None, mag, None -> changes at steps 1, 3, 4, 5, 6


def test_reset_on_every_change_of_the_isolated_target():
    pol = Reset()
    assert _sequence(pol, SEQ) == [False, True, False, True, True, True, True]
    np.testing.assert_array_equal(pol.reset_covariance(), np.eye(6) * 2.0)  # the initial P0
    assert np.array_equal(Reset(P0="identity").reset_covariance(), np.eye(6))


def test_combination_resets_every_nth_change():
    pol = Combination(every=2)
    # changes 1..5 at steps 1, 3, 4, 5, 6: re-initialise at the 2nd and 4th (steps 3 and 5)
    assert _sequence(pol, SEQ) == [False, False, False, True, False, True, False]
    assert Combination().every == 20  # the author's value


def test_top2_drops_the_worst_until_two_remain():
    pol = Top2()
    pol.reset(np.eye(6), np.eye(3))
    m = _meas(corrupt="nadir")
    act = pol.apply(5, m, CTRL, True, None, PREV)
    assert len(act.excluded) == 2 and "nadir" in act.excluded
    assert sum(act.meas.valid.values()) == 2
    assert all(m.valid.values())
    # two valid sensors: nothing to drop
    m2 = _meas(corrupt="nadir")
    m2.valid["sun_fine"] = m2.valid["sun_coarse"] = False
    assert pol.apply(5, m2, CTRL, True, None, PREV).excluded == ()
    sc = pol.scores(m, PREV)
    assert max(sc, key=sc.get) == "nadir"


class SpyEstimator:
    """Records what the pipeline passes; publishes the reset state unchanged."""

    def reset(self, t_s, q_bo, omega_bi_b, P0):
        self.q = np.asarray(q_bo, float)
        self.w = np.asarray(omega_bi_b, float)
        self.P0 = np.asarray(P0, float)
        self.resets = getattr(self, "resets", [])
        self.resets.append((t_s, self.P0.copy()))
        self.seen = getattr(self, "seen", [])

    def step(self, k, meas, ctrl):
        self.seen.append((k, dict(meas.valid), ctrl.wheel_torque_b.copy()))
        return Estimate(self.q.copy(), self.w.copy(), np.eye(6) * 1e-6)


@pytest.fixture(scope="module")
def short_run():
    sc = Scenario(seed=11)
    sc = sc.replace(time=dataclasses.replace(sc.time, duration_s=200.0))
    return simulate(sc, anomalies=[anomalies.make("bias", target="mag", onset_s=50.0, duration_s=60.0)])


@pytest.mark.parametrize("name", ["none", "ignore", "reset", "combination"])
def test_pipeline_passes_exactly_what_the_policy_decides(name, short_run):
    tel = short_run
    lab, tgt, _ = fdir.step_labels(tel)
    spy = SpyEstimator()
    pipe = fdir.Pipeline(PerfectDetector(lab), PerfectIsolator(tgt), RECOVERY_POLICIES[name](), spy, reference=True)
    P0 = np.eye(6) * 3.0
    pipe.reset(0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), P0)
    replay(tel, pipe.step)
    hist = pipe.history()
    for k, valid, _ in spy.seen:
        for s in DIRECTION_SENSORS:
            recorded = bool(tel[f"valid_{s}"][k])
            excluded = name != "none" and s == "mag" and lab[k]
            assert valid[s] == (recorded and not excluded), (name, k, s)
    n_changes = int(np.sum(np.diff(np.r_[0, lab.astype(int)]) != 0))  # onset and end of the one event
    expect_resets = {"none": 0, "ignore": 0, "reset": n_changes, "combination": 0}[name]
    assert hist.reset.sum() == expect_resets
    assert len(spy.resets) == 1 + expect_resets  # the initial reset, then the policy's
    for _, P in spy.resets[1:]:
        np.testing.assert_array_equal(P, P0)
    assert np.array_equal(hist.detected, lab)
    # the telemetry itself is never edited
    assert tel["valid_mag"][lab].all()


def test_pipeline_refuses_oracles_without_reference(short_run):
    lab, _tgt, _ = fdir.step_labels(short_run)
    with pytest.raises(ValueError, match="reference=True"):
        fdir.Pipeline(PerfectDetector(lab), None, Ignore(), SpyEstimator()).reset(
            0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6))
    with pytest.raises(TypeError):
        PerfectDetector()  # the labels must be passed explicitly
    assert NoRecovery().name == "none"


@pytest.mark.parametrize("name", sorted(__import__("estimators").ESTIMATORS))
def test_ignore_works_with_every_registered_estimator(name, short_run):
    """Exclusion is the measurement not being passed: no estimator uses (or publishes an innovation of) the
    excluded sensor, for filters and factor graphs alike (a factor graph adds no factor for it)."""
    import estimators

    tel = short_run
    lab, tgt, _ = fdir.step_labels(tel)
    pipe = fdir.Pipeline(PerfectDetector(lab), PerfectIsolator(tgt), Ignore(), estimators.make(name), reference=True)
    hist, fd = fdir.run(tel, pipe, np.random.default_rng(0), stop=140)
    used_mag = np.isfinite(hist.nis["mag"]) if "mag" in hist.nis else np.zeros(hist.n_steps, bool)
    assert not used_mag[lab[:140]].any()
    assert used_mag[~lab[:140]].all()  # the magnetometer is valid on every step of the preset
    assert np.all(np.isfinite(hist.q_bo))
    np.testing.assert_array_equal(fd.excluded_mask("mag"), lab[:140])
