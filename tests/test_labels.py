"""Effect-based channel labels (anomalies.base, fdir.labels), channel-set isolation, metrics and the torque
recovery (fdir.recovery.Inflate) on a panel-dipole run."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest
from sklearn.tree import DecisionTreeClassifier

import anomalies
import estimators
import fdir
from anomalies.base import CHANNELS, MODELLED_DISTURBANCE_NM
from anomalies.dipole import magnetometer_disturbance_T
from fdir.detectors import PerfectDetector
from fdir.isolators import ClassifierIsolator, PerfectIsolator
from fdir.labels import channel_indicator, channel_set, set_name, step_channels, step_labels
from fdir.metrics import channel_scores, isolation_accuracy, time_to_isolate_s, wrong_exclusion_rate
from fdir.recovery import Ignore, Inflate, exclusion_of
from testbed.environment import precompute
from testbed.interfaces import Controls, Estimate, Measurements
from testbed.metrics import attitude_error_deg, nees
from testbed.scenario import Scenario
from testbed.simulator import simulate
from testbed.telemetry import Telemetry

TAU_REF = math.sqrt(3.0) * MODELLED_DISTURBANCE_NM  # anomalies.base: RMS magnitude of the modelled disturbance


def _scenario(duration_s: float, seed: int = 0) -> Scenario:
    s = Scenario(seed=seed)
    return s.replace(time=dataclasses.replace(s.time, n_orbits=None, duration_s=duration_s))


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))


@pytest.fixture(scope="module")
def short():
    s = _scenario(400.0)
    env = precompute(s)
    return s, env, simulate(s, env=env)


@pytest.fixture(scope="module")
def dipole_run():
    return simulate(_scenario(1500.0), anomalies=[anomalies.make("panel_dipole")])


def test_modelled_disturbance_is_the_filters():
    """The torque reference of the labels is the disturbance the MEKF's process noise is tuned for."""
    from estimators.mekf import THESIS_DISTURBANCE_RMS_NM, TORQUE_PSD_NM2S, torque_psd_for

    assert MODELLED_DISTURBANCE_NM == THESIS_DISTURBANCE_RMS_NM
    assert TORQUE_PSD_NM2S == torque_psd_for(MODELLED_DISTURBANCE_NM)


def test_label_is_exactly_the_effect_threshold(short):
    """A small magnetometer bias: labelled exactly where the faulty measurement is more than label_fraction σ
    from the fault-free one of the same noise draw (recomputed from both outputs); re-thresholding the stored
    effects gives what a run with another label_fraction labels."""
    s, env, nominal = short
    # |b| = 0.012 > σ_mag = 0.01: the angle |b| sin∠(b, m) crosses 1 σ as the field turns, so some steps are
    # labelled and some not (the test is not trivially all-or-nothing)
    a = anomalies.make("bias", target="mag", magnitude=0.012, direction_b=(0.0, 1.0, 0.0))
    tel = simulate(s, env=env, anomalies=[a])
    ratio = _angle(nominal["meas_mag"], tel["meas_mag"]) / s.sensors.magnetometer.sigma
    lab = tel["label_bias"]
    np.testing.assert_allclose(tel["effect_bias__mag"], ratio, rtol=1e-9, atol=1e-12)
    near = np.abs(ratio - 1.0) < 1e-9
    np.testing.assert_array_equal(lab[~near], ratio[~near] > 1.0)
    assert 0 < lab.sum() < len(lab)
    # the stored ratios re-thresholded = a run with label_fraction 0.5
    half = simulate(s, env=env, anomalies=[anomalies.make("bias", target="mag", magnitude=0.012,
                                                          direction_b=(0.0, 1.0, 0.0), label_fraction=0.5)])
    act, names = step_channels(tel, fraction=0.5)
    np.testing.assert_array_equal(act[:, names.index("mag")], half["label_bias"])
    assert half["label_bias"].sum() > lab.sum()
    # the channel set of the steps: mag where labelled
    anomalous, target, anomaly = step_labels(tel)
    np.testing.assert_array_equal(anomalous, lab)
    assert set(target[lab]) == {"mag"} and set(target[~lab]) == {"nominal"}
    assert set(anomaly[lab]) == {"bias"}


@pytest.mark.parametrize(("name", "target"), [("bias", "sun_fine"), ("dropout", "nadir"), ("spikes", "sun_coarse")])
def test_generic_faults_label_their_sensor(short, name, target):
    s, env, _ = short
    tel = simulate(s, env=env, anomalies=[anomalies.make(name, target=target, onset_s=100.0)])
    lab, tgt, _ = step_labels(tel)
    assert lab.any() and not lab[:100].any()
    assert set(tgt[lab]) == {target}
    assert tel.meta["labels"][name]["channels"] == [target]


def test_panel_dipole_labels_torque_not_mag(dipole_run):
    """The panel dipole's main effect is a torque several times the modelled disturbance; its field at the
    magnetometer (~10² nT on ~3e4 nT, 0.1–0.2°) stays below σ_mag = 0.57°: torque is labelled, mag is not."""
    tel = dipole_run
    act, names = step_channels(tel)
    torque, mag = act[:, names.index("torque")], act[:, names.index("mag")]
    tq = np.linalg.norm(np.cross(tel["dipole_extra_b"], tel["mag_true_b_T"]), axis=1) / TAU_REF
    np.testing.assert_array_equal(torque, tq > 1.0)
    assert torque.any() and not torque[tel["eclipse"]].any()
    assert mag.sum() <= 0.01 * torque.sum()
    _, tgt, _ = step_labels(tel)
    assert set(tgt) <= {"nominal", "torque", "mag+torque"}


def test_panel_dipole_mag_channel_where_its_field_exceeds_sigma():
    """With the loop current ×30 (stress case) the field reaches ~3 µT: the mag channel is active exactly where
    the angle between the Earth field and Earth + loop field exceeds σ_mag (recomputed from Eq 5.16)."""
    s = _scenario(600.0)
    env = precompute(s)
    tel = simulate(s, env=env, anomalies=[anomalies.make("panel_dipole", current_scale=30.0)])
    B = tel["mag_true_b_T"]
    B_d = 30.0 * magnetometer_disturbance_T(tel["sun_true_b"], s.spacecraft.panels,
                                            s.sensors.magnetometer.position_m, s.spacecraft.body_size_m,
                                            eclipse=tel["eclipse"], sun_fraction=env.sunlit_fraction)
    ratio = _angle(B, B + B_d) / s.sensors.magnetometer.sigma
    act, names = step_channels(tel)
    mag = act[:, names.index("mag")]
    near = np.abs(ratio - 1.0) < 1e-6
    np.testing.assert_array_equal(mag[~near], ratio[~near] > 1.0)
    assert mag.any() and (~mag).any()


def test_wheel_failure_labels_the_wheel_channel(short):
    s, env, _ = short
    tel = simulate(s, env=env, anomalies=[anomalies.make("wheel_failure", target="wheel_y", onset_s=100.0)])
    lab, tgt, _ = step_labels(tel)
    assert lab[100:].any() and not lab[:100].any()
    assert set(tgt[lab]) == {"wheel_y"}
    sat = s.actuators.wheels.torque_max_Nm
    lost = np.abs(np.clip(tel["wheel_torque_cmd"][:, 1], -sat, sat) - tel["wheel_torque_applied"][:, 1])
    np.testing.assert_array_equal(lab, lost / TAU_REF > 1.0)


def test_legacy_telemetry_falls_back_to_the_target():
    """Telemetry without effect columns (older runs, outside data): the label column names its target."""
    lab = np.array([False, True, True, False])
    tel = Telemetry({"t_s": np.arange(4.0), "label_refl": lab},
                    {"dt_s": 1.0, "labels": {"refl": {"target": "sun_both"}}})
    anomalous, tgt, _ = step_labels(tel)
    np.testing.assert_array_equal(anomalous, lab)
    assert list(tgt) == ["nominal", "sun_fine+sun_coarse", "sun_fine+sun_coarse", "nominal"]


def test_channel_set_names():
    assert channel_set("torque+mag") == ("mag", "torque")
    assert set_name(["torque", "mag"]) == "mag+torque" and set_name([]) == "nominal"
    assert channel_set("sun_both") == ("sun_fine", "sun_coarse") and channel_set(None) == ()
    ind = channel_indicator(["mag+torque", "nominal", "wheel_y"])
    assert ind.shape == (3, len(CHANNELS))
    assert [CHANNELS[j] for j in np.flatnonzero(ind[0])] == ["mag", "torque"]
    assert not ind[1].any() and [CHANNELS[j] for j in np.flatnonzero(ind[2])] == ["wheel_y"]
    assert exclusion_of("mag+torque") == ("mag",) and exclusion_of("torque") == ()


def test_isolator_trains_and_predicts_channel_sets():
    """A learned isolator on channel-set targets (label powerset), given as class names or as an indicator."""
    rng = np.random.default_rng(0)
    classes = ["mag", "torque", "mag+torque", "wheel_y"]
    centres = np.array([[4.0, 0, 0], [0, 4.0, 0], [4.0, 4.0, 0], [0, 0, 4.0]])
    y = np.repeat(classes, 100)
    X = pd.DataFrame(np.repeat(centres, 100, axis=0) + 0.3 * rng.standard_normal((400, 3)), columns=["a", "b", "c"])
    Y = pd.DataFrame(channel_indicator(list(y)).astype(np.int8), columns=[f"chan_{c}" for c in CHANNELS])
    for target in (y, Y):
        iso = ClassifierIsolator(DecisionTreeClassifier(max_depth=4, random_state=0)).fit(X, target)
        assert set(iso.classes_) == set(classes)
        pred = iso.predict(X)
        sc = channel_scores(y, pred)
        assert sc["exact_match"] == 1.0 and sc["hamming_loss"] == 0.0  # separated by 13 σ
        np.testing.assert_array_equal(iso.predict_channels(X), channel_indicator(list(y)))
        assert iso.update(X.to_numpy()[150], 0) == "torque"


def test_channel_set_metrics():
    true = ["mag+torque", "mag+torque", "torque", "sun_both", "mag"]
    pred = ["mag", "torque+mag", "mag", "sun_coarse", None]
    # correct = a non-empty subset of the true set
    assert isolation_accuracy(true, pred) == pytest.approx(3 / 5)
    sc = channel_scores(true, pred, channels=["mag", "torque", "sun_fine", "sun_coarse"])
    assert sc["exact_match"] == pytest.approx(1 / 5)
    # Jaccard per row: 1/2, 1, 0, 1/2, 0
    assert sc["jaccard"] == pytest.approx((0.5 + 1 + 0 + 0.5 + 0) / 5)
    # wrong decisions over 5 × 4: torque missed (row 0), mag wrong and torque missed (row 2), sun_fine missed
    # (row 3), mag missed (row 4) = 5
    assert sc["hamming_loss"] == pytest.approx(5 / 20)
    per = sc["per_channel"]
    assert per.loc["mag", "precision"] == pytest.approx(2 / 3) and per.loc["mag", "recall"] == pytest.approx(2 / 3)
    assert per.loc["torque", "recall"] == pytest.approx(1 / 3) and per.loc["torque", "precision"] == 1.0
    # a torque fault answered by excluding the magnetometer is a wrong exclusion; the mag of mag+torque is not
    assert wrong_exclusion_rate([("mag",), ("mag",), ()], ["torque", "mag+torque", "torque"]) == pytest.approx(0.5)
    np.testing.assert_array_equal(time_to_isolate_s([1, 1, 0, 1], ["torque", "torque", "nominal", "mag"],
                                                    ["mag", "torque", None, "mag+torque"]), [1.0, np.inf])


def _meas(t_s: float) -> Measurements:
    v = {s: np.array([0.0, 0.0, 1.0]) for s in ("sun_fine", "sun_coarse", "nadir", "mag")}
    return Measurements(k=int(t_s), t_s=t_s, vectors_b=v, valid=dict.fromkeys(v, True), refs_o=v,
                        sigma=dict.fromkeys(v, 1e-3), mag_ref_o_T=np.array([2e-5, 0, 3e-5]), omega_o_rad_s=1.1e-3,
                        orbit_radius_m=6.9e6, eclipse=False, wheel_h_Nms=np.zeros(3), A_oi=np.eye(3))


def test_inflate_policy_acts_on_the_torque_channel():
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    prev = Estimate(np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6) * 1e-6)
    pol = Inflate(scale=100.0, hold_s=2.0)
    pol.reset(np.eye(6), np.eye(3))
    m = _meas(10.0)
    act = pol.apply(10, m, ctrl, True, "torque", prev)
    assert act.fallback and act.excluded == () and act.meas is m  # no sensor excluded for a torque fault
    act = pol.apply(11, _meas(11.0), ctrl, True, "mag+torque", prev)
    assert act.fallback and act.excluded == ("mag",) and not act.meas.valid["mag"]
    assert pol.apply(13, _meas(13.0), ctrl, False, None, prev).fallback  # held 2 s after the last flag
    assert not pol.apply(14, _meas(14.0), ctrl, False, None, prev).fallback
    assert not pol.apply(15, _meas(15.0), ctrl, True, "mag", prev).fallback
    fb = pol.make_fallback(estimators.make("mekf"))
    assert fb.torque_psd_Nm2s == pytest.approx(100.0 * estimators.make("mekf").torque_psd_Nm2s)
    with pytest.raises(ValueError, match=r"Inflate\.scale"):
        Inflate(scale=0.5).reset(np.eye(6), np.eye(3))


def test_torque_recovery_on_a_panel_dipole_run(dipole_run):
    """With channel labels, a torque fault excludes no sensor: the pipeline with the torque recovery keeps the
    magnetometer and its error stays at the bare MEKF's level, where the legacy label ("mag") made the same
    oracle pipeline exclude the healthy magnetometer and leave one vector in sun following (issue 15: 16.8°).

    Bound on the error (docs/fdir.md, "Torque recovery"): the fallback filter has the torque PSD ×``scale``. For
    the steady-state Kalman filter of a double integrator (white torque of PSD q → attitude, measured with noise
    PSD r) the Riccati equation gives the attitude variance ``√2 q^(1/4) r^(3/4)``, so the noise-driven error
    grows as ``scale^(1/8)`` (1.78 for ×100); the unmodelled torque only adds error to the bare MEKF. So
    RMS(pipeline) ≤ scale^(1/8) · RMS(MEKF) — the issue's "not by excluding a healthy sensor" with the price of
    the inflation bounded; and the inflated filter, whose process noise covers the torque, is more consistent
    than the bare MEKF (lower ANEES)."""
    tel = dipole_run
    lab, tgt, _ = step_labels(tel)
    burn = 300  # DESIGN.md: metrics after the 300 s burn-in of the initial 5° error

    def scores(hist):
        e = attitude_error_deg(tel["q_bo"], hist.q_bo)[burn:]
        n = nees(tel["q_bo"], tel["omega_bi_b"], hist.q_bo, hist.omega_bi_b, hist.P)[burn:]
        return float(np.sqrt(np.mean(e**2))), float(np.mean(n))

    bare = estimators.run(tel, estimators.make("mekf"), np.random.default_rng(0))
    rms_bare, anees_bare = scores(bare)
    pol = Inflate(scale=100.0)
    pipe = fdir.Pipeline(PerfectDetector(lab), PerfectIsolator(tgt), pol, estimators.make("mekf"), reference=True)
    hist, fd = fdir.run(tel, pipe, np.random.default_rng(0))
    rms, anees = scores(hist)
    assert not fd.excluded_mask("mag").any()
    np.testing.assert_array_equal(fd.fallback[lab], True)
    assert rms <= 100.0 ** (1 / 8) * rms_bare, (rms, rms_bare)
    assert anees < anees_bare, (anees, anees_bare)
    # the legacy label: the same oracle pipeline, told "mag", excludes the healthy magnetometer
    legacy = fdir.Pipeline(PerfectDetector(lab), PerfectIsolator(np.where(lab, "mag", "nominal").astype(object)),
                           Ignore(), estimators.make("mekf"), reference=True)
    h_old, fd_old = fdir.run(tel, legacy, np.random.default_rng(0))
    np.testing.assert_array_equal(fd_old.excluded_mask("mag"), lab)
    rms_old, _ = scores(h_old)
    assert rms_old > 10.0 * rms  # one vector left: the attitude about the sun line is unobservable


class _Spy:
    """An estimator that publishes its own torque PSD in ω[0] and records its resets."""

    def __init__(self, torque_psd_Nm2s: float = 1.0, inertia_kg_m2=None) -> None:
        self.torque_psd_Nm2s = torque_psd_Nm2s
        self.inertia_kg_m2 = inertia_kg_m2

    def get_params(self, deep: bool = True):
        return {"torque_psd_Nm2s": self.torque_psd_Nm2s, "inertia_kg_m2": self.inertia_kg_m2}

    def set_params(self, **p):
        for k, v in p.items():
            setattr(self, k, v)
        return self

    def reset(self, t_s, q_bo, omega_bi_b, P0):
        self.resets_ = [*getattr(self, "resets_", []), (t_s, np.asarray(P0).copy())]

    def step(self, k, meas, ctrl):
        P = np.eye(6) * (k + 1.0)
        return Estimate(np.array([0, 0, 0, 1.0]), np.array([self.torque_psd_Nm2s, 0, 0]), P)


def test_pipeline_switches_to_the_fallback_and_resyncs():
    """While the torque channel is isolated the fallback's estimate is published; when the mode ends the main
    estimator restarts from the last published estimate (its covariance included)."""
    lab = np.array([False, True, True, False, False])
    tgt = np.where(lab, "torque", "nominal").astype(object)
    main = _Spy(1.0)
    pipe = fdir.Pipeline(PerfectDetector(lab), PerfectIsolator(tgt), Inflate(scale=100.0, hold_s=0.0), main,
                         reference=True)
    pipe.reset(0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6))
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    out = [pipe.step(k, _meas(float(k)), ctrl) for k in range(5)]
    np.testing.assert_array_equal([e.omega_bi_b[0] for e in out], [1.0, 100.0, 100.0, 1.0, 1.0])
    np.testing.assert_array_equal(pipe.history().fallback, lab)
    assert [t for t, _ in main.resets_] == [0.0, 2.0]  # the initial reset, then the resync at the end of the mode
    np.testing.assert_array_equal(main.resets_[1][1], out[2].P)  # from the fallback's published covariance
    assert pipe.fallback_.torque_psd_Nm2s == 100.0 and len(pipe.fallback_.resets_) == 1
