"""The pipeline end to end on a tiny database: build, train, save, load, replay; batch shortcut = online."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import anomalies
import estimators
import fdir
from fdir import dataset as fds
from fdir.detectors import Chi2Gate
from fdir.features import FeatureExtractor, RawVectors, RunData, default_extractor
from fdir.isolators import SolutionSeparation
from fdir.persistence import DataMismatchError, load_model, save_model
from fdir.recovery import Ignore
from fdir.train import fit_component, train
from testbed.replay import replay
from testbed.scenario import Scenario
from testbed.simulator import simulate

DURATION_S = 700.0  # the fine sun sensor becomes valid ~340 s into a run of the preset (after the first slew)


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    out = tmp_path_factory.mktemp("fdir_db")
    m = fds.build(out, seeds=(0,), fit_seeds=(0,), names=("nominal", "bias", "spikes"), n_jobs=1,
                  duration_s=DURATION_S)
    return out, m


@pytest.fixture(scope="module")
def models(db, tmp_path_factory):
    out, _ = db
    mdir = tmp_path_factory.mktemp("fdir_models")
    report = train(out, mdir, detectors=("chi2-window", "dt-5", "iforest"), isolators=("dt", "solution-separation"),
                   verbose=False)
    return mdir, report


@pytest.fixture(scope="module")
def bias_run():
    sc = Scenario(seed=3)
    sc = sc.replace(time=dataclasses.replace(sc.time, duration_s=DURATION_S))
    return simulate(sc, anomalies=[anomalies.make("bias", target="sun_fine", onset_s=420.0, duration_s=150.0,
                                                  magnitude=0.02)])


def test_database_layout(db):
    out, m = db
    ds = fds.load(out)
    assert set(fds.META_COLUMNS) <= set(ds.frame.columns)
    assert all(s >= fds.TRAIN_SEED_OFFSET for s in ds.frame["seed"].unique())  # disjoint from evaluation seeds
    assert len(m["runs"]) == 1 + 4 + 4  # nominal, bias and spikes on each direction sensor
    assert ds.frame["label"].sum() > 0 and set(ds.frame["target"]) >= {"nominal", "mag"}
    # every row carries its channel set twice: as the target class and as the chan_<channel> indicator
    from fdir.labels import channel_indicator

    np.testing.assert_array_equal(ds.channels(), channel_indicator(list(ds.frame["target"])))
    np.testing.assert_array_equal(ds.channels().any(axis=1), ds.frame["label"].to_numpy(dtype=bool))
    assert ds.manifest["version"] == fds.DATASET_VERSION == 2
    assert ds.extractor.definition_hash == m["feature_hash"] and ds.data_hash == m["data_hash"]
    assert len(ds.frame) == len(m["runs"]) * DURATION_S
    # a changed file is refused
    f = out / m["runs"][1]["file"]
    blob = f.read_bytes()
    try:
        f.write_bytes(blob[:-8] + b"\0" * 8)
        with pytest.raises(ValueError, match="sha256"):
            fds.load(out)
    finally:
        f.write_bytes(blob)
    # resuming with the same features recomputes nothing and gives the same data hash
    m2 = fds.build(out, seeds=(0,), fit_seeds=(0,), names=("nominal", "bias", "spikes"), n_jobs=1,
                   duration_s=DURATION_S, extractor=ds.extractor)
    assert m2["data_hash"] == m["data_hash"] and m2["build_seconds"]["runs"] == 0.0


def test_saved_model_gives_identical_decisions(db, models, bias_run):
    out, _ = db
    mdir, report = models
    ds = fds.load(out)
    assert set(report["name"]) == {"chi2-window", "dt-5", "iforest", "dt", "solution-separation"}
    for kind, name in (("detector", "dt-5"), ("detector", "iforest"), ("isolator", "dt")):
        fresh, _ = fit_component(kind, name, ds, np.ones(len(ds.frame), bool))
        path = mdir / f"{kind}-{name}-again.joblib"
        save_model(fresh, path, ds.extractor, name, ds.data_hash)
        loaded = load_model(path, features=ds.extractor, data_hash=ds.data_hash)
        X = ds.X()
        np.testing.assert_array_equal(loaded.predict(X), fresh.predict(X))
    # and in a replay: the loaded detector + isolator in a pipeline decide exactly as the in-memory ones
    det = load_model(mdir / "detector-dt-5.joblib", features=ds.extractor)
    iso = load_model(mdir / "isolator-dt.joblib", features=ds.extractor)
    est = estimators.make("mekf")
    h1, f1 = fdir.run(bias_run, fdir.Pipeline(det, iso, Ignore(), est), np.random.default_rng(0))
    import joblib

    raw_det = joblib.load(mdir / "detector-dt-5.joblib")["component"]
    raw_iso = joblib.load(mdir / "isolator-dt.joblib")["component"]
    h2, f2 = fdir.run(bias_run, fdir.Pipeline(raw_det, raw_iso, Ignore(), est, features=ds.extractor),
                      np.random.default_rng(0))
    np.testing.assert_array_equal(f1.detected, f2.detected)
    np.testing.assert_array_equal(f1.target, f2.target)
    np.testing.assert_array_equal(h1.q_bo, h2.q_bo)


def test_model_trained_on_other_features_is_refused(db, models):
    out, _ = db
    mdir, _ = models
    ds = fds.load(out)
    path = mdir / "detector-dt-5.joblib"
    other = FeatureExtractor([RawVectors()])
    with pytest.raises(fdir.FeatureMismatchError, match="trained on features"):
        load_model(path, features=other)
    with pytest.raises(fdir.FeatureMismatchError, match="parameters differ"):
        refit = fds.load(out).extractor
        refit.block("dmd").set_params(gain=0.01)
        load_model(path, features=refit.definition())
    with pytest.raises(DataMismatchError):
        load_model(path, data_hash="0" * 16)
    det = load_model(path)
    with pytest.raises(fdir.FeatureMismatchError):
        fdir.Pipeline(det, None, Ignore(), estimators.make("mekf"), features=default_extractor()).reset(
            0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6))
    # innovation features defined for the MEKF are refused for another estimator
    with pytest.raises(fdir.FeatureMismatchError, match="estimator"):
        fdir.Pipeline(det, None, Ignore(), estimators.make("ekf-thesis"), features=ds.extractor).reset(
            0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6))
    assert json.loads((out / "manifest.json").read_text())["estimator_class"] == "MEKF"


def test_prepared_replay_equals_step_by_step(db, models, bias_run):
    """The batch shortcut (estimator-independent features and decisions in one call) changes nothing."""
    mdir, _ = models
    det = load_model(mdir / "detector-dt-5.joblib")
    iso = load_model(mdir / "isolator-solution-separation.joblib")
    pipe = fdir.Pipeline(det, iso, Ignore(), estimators.make("mekf"))
    h1, f1 = fdir.run(bias_run, pipe, np.random.default_rng(2), prepare=True)
    h2, f2 = fdir.run(bias_run, pipe, np.random.default_rng(2), prepare=False)
    np.testing.assert_array_equal(f1.detected, f2.detected)
    np.testing.assert_array_equal(f1.target, f2.target)
    np.testing.assert_array_equal(h1.q_bo, h2.q_bo)
    assert f1.detected.any()


def test_decisions_are_recorded_and_replay_drives_the_pipeline(bias_run):
    tel = bias_run
    lab, _tgt, _ = fdir.step_labels(tel)
    est = estimators.make("mekf")
    h0 = estimators.run(tel, est, np.random.default_rng(0))
    fx = default_extractor()
    X = fx.transform(RunData(tel, h0))
    import pandas as pd

    Xf = pd.DataFrame(X, columns=fx.names_)
    pipe = fdir.Pipeline(Chi2Gate(window=20).fit(Xf), SolutionSeparation().fit(Xf), Ignore(), est)
    pipe.reset(0.0, h0.q_bo[0], h0.omega_bi_b[0], np.eye(6) * 1e-4)
    outputs, _ = replay(tel, pipe.step)  # the one replay loop drives it like an estimator
    hist = pipe.history()
    assert hist.n_steps == tel.n_steps
    for k in (0, 450, 500):
        rec = outputs[k].extra["fdir"]
        assert rec["detected"] == hist.detected[k] and rec["target"] == hist.target[k]
        assert rec["excluded"] == hist.excluded[k]
    assert hist.detected[lab].mean() > 0.5  # the 0.02 bias on the fine sun sensor is seen
    flagged = hist.target[hist.detected & lab]
    assert np.mean(flagged == "sun_fine") > 0.5
    assert (hist.excluded_mask("sun_fine") == (hist.detected & (hist.target == "sun_fine"))).all()
    df = hist.to_dataframe()
    assert {"k", "detected", "target", "reset", "fdir_s"} <= set(df.columns)
    assert np.median(hist.fdir_s) < 5e-3  # a loose sanity bound (the benchmark measures the real cost)


def test_robust_estimator_scored_as_a_detector(bias_run):
    """A robust-cost estimator meets the detectors on the same metrics through score = 1 − weight."""
    from fdir import metrics

    lab, _, _ = fdir.step_labels(bias_run)
    h = estimators.run(bias_run, estimators.make("mekf-huber"), np.random.default_rng(0))
    score = metrics.robust_weight_score(h.weights)
    assert score.shape == (bias_run.n_steps,) and np.all((score >= 0) & (score <= 1))
    # Huber's threshold (1.345 σ, 95% Gaussian efficiency) also down-weights a share of nominal residuals, so
    # the score is a weak detector here; it must still rank the biased steps above chance (the base rate)
    assert score[lab].mean() > score[~lab].mean()
    assert metrics.auc_pr(lab, score) > lab.mean()
    rep = metrics.detection_report(lab, score > 0.5, score)
    assert 0.0 <= rep["recall_e"] <= 1.0
