"""Contract checks over every registered detector and isolator (sklearn style), on a short real run.

The run: 900 s of the thesis preset with a magnetometer bias and a fine-sun-sensor bias in two windows,
replayed through the MEKF; features = raw vectors + prior innovations (``default_extractor``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
from sklearn.base import clone

import anomalies
import estimators
import fdir
import fdir.metrics
from fdir.features import RunData, default_extractor
from fdir.labels import NOMINAL
from fdir.registry import DETECTORS, ISOLATORS, REFERENCE
from testbed.scenario import Scenario
from testbed.simulator import simulate

# Online ``update`` and batch ``predict`` run the same arithmetic on the same row (compiled tree traversal
# and per-step sums against sklearn / numpy); they agree exactly except where a score sits within round-off
# of its threshold, which these rows never do.
ONLINE_ROWS = (0, 120, 399, 420, 470, 700, 899)


@pytest.fixture(scope="module")
def data():
    sc = Scenario(seed=7)
    sc = sc.replace(time=dataclasses.replace(sc.time, duration_s=900.0))
    anoms = [anomalies.make("bias", target="sun_fine", onset_s=400.0, duration_s=200.0, magnitude=0.02,
                            label="bias_sun"),
             anomalies.make("bias", target="mag", onset_s=650.0, duration_s=200.0, magnitude=0.05, label="bias_mag")]
    tel = simulate(sc, anomalies=anoms)
    hist = estimators.run(tel, estimators.make("mekf"), np.random.default_rng(0))
    fx = default_extractor()
    X = pd.DataFrame(fx.transform(RunData(tel, hist)), columns=fx.names_)
    lab, tgt, _ = fdir.step_labels(tel)
    assert lab.sum() > 100 and {"sun_fine", "mag"} <= set(tgt)
    return X, lab.astype(int), tgt, fx


def _make(kind: str, name: str, lab, tgt, **kw):
    reg = DETECTORS if kind == "detector" else ISOLATORS
    if name in REFERENCE:
        return reg[name](lab if kind == "detector" else tgt, **kw)
    obj = reg[name](**kw)
    if "max_train" in obj.get_params():
        obj.set_params(max_train=400)  # keep the quadratic fits (SVMs) fast
    return obj


@pytest.mark.parametrize("name", sorted(DETECTORS))
def test_detector_contract(name, data):
    X, y, tgt, _fx = data
    det = _make("detector", name, y, tgt)
    assert det.fit(X, y) is det
    pred = det.predict(X)
    assert pred.shape == (len(X),) and set(np.unique(pred)) <= {0, 1}
    dec = det.decision_function(X)
    sc = det.score_samples(X)
    assert dec.shape == sc.shape == (len(X),) and not np.any(np.isnan(sc))
    np.testing.assert_array_equal(pred, (dec > 0).astype(int))
    # determinism: a second fit of a clone with the same random_state gives the same decisions and scores
    twin = clone(det)
    assert twin.get_params().keys() == det.get_params().keys()
    assert not hasattr(twin, "columns_idx_")  # a clone is unfitted
    twin.fit(X, y)
    np.testing.assert_array_equal(twin.predict(X), pred)
    np.testing.assert_array_equal(twin.score_samples(X), sc)
    # the online form gives the batch decision
    arr = X.to_numpy()
    for k in ONLINE_ROWS:
        assert det.update(arr[k], k) == bool(pred[k]), f"{name}: online differs from batch at row {k}"
    # ndarray input in the training layout gives the same as the DataFrame
    np.testing.assert_array_equal(det.predict(arr), pred)


@pytest.mark.parametrize("name", sorted(ISOLATORS))
def test_isolator_contract(name, data):
    X, y, tgt, _fx = data
    iso = _make("isolator", name, y, tgt)
    assert iso.fit(X, tgt) is iso
    pred = iso.predict(X)
    assert pred.shape == (len(X),)
    allowed = set(tgt) | set(fdir.labels.TARGET_CLASSES) | {NOMINAL}
    assert set(pred) <= allowed
    twin = clone(iso).fit(X, tgt)
    np.testing.assert_array_equal(twin.predict(X), pred)
    arr = X.to_numpy()
    for k in ONLINE_ROWS:
        expect = None if pred[k] == NOMINAL else pred[k]
        assert iso.update(arr[k], k) == expect, f"{name}: online differs from batch at row {k}"


def test_learned_detectors_find_the_bias(data):
    """A sanity check on the data (not an accuracy claim): a depth-5 tree separates this run's bias steps."""
    X, y, _tgt, _fx = data
    det = DETECTORS["dt-5"]().fit(X, y)
    assert fdir.metrics.pointwise(y, det.predict(X))["f1"] > 0.8


def test_composes_with_sklearn_pipeline(data):
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    X, y, _tgt, _fx = data
    pipe = make_pipeline(StandardScaler().set_output(transform="pandas"), DETECTORS["dt-5"]())
    pipe.fit(X, y)
    assert pipe.predict(X).shape == (len(X),)
    pipe2 = make_pipeline(StandardScaler().set_output(transform="pandas"), DETECTORS["lof"](max_train=300))
    pipe2.fit(X, y)
    assert set(np.unique(pipe2.predict(X))) <= {0, 1}


def test_unfitted_and_bad_inputs(data):
    X, y, _tgt, _fx = data
    with pytest.raises(fdir._base.NotFittedError):
        DETECTORS["dt-5"]().predict(X)
    with pytest.raises(ValueError, match="supervised"):
        DETECTORS["rf"]().fit(X)
    with pytest.raises(ValueError, match="false_alarm_rate"):
        DETECTORS["chi2"](false_alarm_rate=1.5).fit(X)
    with pytest.raises(fdir.FeatureMismatchError, match="nis_w7"):
        DETECTORS["chi2"](window=7).fit(X)  # the features have windows of 20 only
    det = DETECTORS["dt-5"]().fit(X, y)
    with pytest.raises(fdir.FeatureMismatchError, match="columns"):
        det.predict(X.to_numpy()[:, :10])


def test_eif_needs_isotree_or_says_how(monkeypatch, data):
    """Without isotree the EIF detector fails with an instruction, not an obscure import error."""
    import builtins

    X, y, _tgt, _fx = data
    real_import = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "isotree":
            raise ImportError("no isotree")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ImportError, match="pip install"):
        DETECTORS["eif"]().fit(X, y)
