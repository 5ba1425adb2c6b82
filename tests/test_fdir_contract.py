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
    if "estimator" in det.get_params(deep=False):  # a meta-detector preset: the fitted model is a clone
        assert det.estimator_ is not det.estimator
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
    if "estimator" in iso.get_params(deep=False):
        assert iso.estimator_ is not iso.estimator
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


# ---------------------------------------------------------------------------------------------- meta-estimators
#: Presets whose online ``update`` must use a compiled per-sample form (DESIGN.md budget: sklearn's one-row
#: ``predict_proba``/``score_samples`` costs 0.3–90 ms; the compiled form microseconds).
COMPILED_PRESETS = ("dt-5", "dt-10", "dt-20", "dt-100", "rf", "iforest", "lof")


@pytest.mark.parametrize("name", COMPILED_PRESETS)
def test_presets_with_a_compiled_form_use_it(name, data):
    X, y, tgt, _fx = data
    det = _make("detector", name, y, tgt).fit(X, y)
    compiled = det.compiled_.values() if isinstance(det.compiled_, dict) else [det.compiled_]
    assert all(c is not None for c in compiled)
    assert det.estimator_ is not det.estimator  # cloned in fit
    if name in ("dt-10", "rf"):
        iso = ISOLATORS[name.split("-")[0]](max_train=400).fit(X, tgt)
        assert iso.compiled_ is not None


def _check_plugged(comp, X, fit_y, kind):
    """A model given as ``estimator=`` is cloned (the given one stays unfitted), fitted as ``estimator_``, and
    the online form gives the batch decision."""
    def fitted_attrs(model):  # scikit-learn's convention: fitted state ends in "_"
        return [a for a in vars(fdir._base.final_step(model)) if a.endswith("_") and not a.startswith("_")]

    assert comp.fit(X, fit_y) is comp
    assert fitted_attrs(comp.estimator) == [] and fitted_attrs(comp.estimator_) != []
    pred = comp.predict(X)
    arr = X.to_numpy()
    for k in ONLINE_ROWS:
        expect = bool(pred[k]) if kind == "detector" else (None if pred[k] == NOMINAL else pred[k])
        assert comp.update(arr[k], k) == expect
    twin = clone(comp).fit(X, fit_y)
    np.testing.assert_array_equal(twin.predict(X), pred)
    return pred


@pytest.mark.parametrize("model", ["extra-trees", "knn"])
def test_any_sklearn_classifier_plugs_in(model, data):
    """Classifiers not in the registry: ExtraTrees (compiled like the forests) and k-nearest neighbours (batch
    path). On this run's bias windows (a 0.02 / 0.05 bias against direction noise of a few mrad, see the fixture)
    a supervised model separates the steps it was trained on: point-wise F1 > 0.8 on the training rows, the same
    sanity bound as ``test_learned_detectors_find_the_bias``."""
    from sklearn.ensemble import ExtraTreesClassifier
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from fdir.detectors import ClassifierDetector
    from fdir.isolators import ClassifierIsolator

    X, y, tgt, _fx = data
    est = (ExtraTreesClassifier(n_estimators=20) if model == "extra-trees"
           else make_pipeline(StandardScaler(), KNeighborsClassifier(n_neighbors=5)))
    det = ClassifierDetector(estimator=est)
    pred = _check_plugged(det, X, y, "detector")
    assert (det.compiled_ is not None) == (model == "extra-trees")
    assert fdir.metrics.pointwise(y, pred)["f1"] > 0.8
    iso = ClassifierIsolator(estimator=est)
    pred_i = _check_plugged(iso, X, tgt, "isolator")
    anom = y == 1
    assert np.mean(pred_i[anom] == tgt[anom]) > 0.8


class _MahalanobisNovelty:
    """A duck-typed outlier model outside scikit-learn: only ``fit`` and ``score_samples`` (higher = more normal,
    the negative squared Mahalanobis distance to the training mean)."""

    def __init__(self, ridge: float = 1e-9) -> None:
        self.ridge = ridge

    def get_params(self, deep: bool = True) -> dict:
        return {"ridge": self.ridge}

    def set_params(self, **p):
        self.ridge = p.get("ridge", self.ridge)
        return self

    def fit(self, X, y=None):
        self.mean_ = X.mean(axis=0)
        C = np.cov(X, rowvar=False) + self.ridge * np.eye(X.shape[1])
        self.chol_ = np.linalg.cholesky(C)
        return self

    def score_samples(self, X):
        from scipy.linalg import solve_triangular

        z = solve_triangular(self.chol_, (X - self.mean_).T, lower=True)
        return -np.sum(z * z, axis=0)


class _PyodLike(_MahalanobisNovelty):
    """PyOD's contract: ``decision_function`` higher = more anomalous, ``decision_scores_`` set by ``fit``."""

    def fit(self, X, y=None):
        super().fit(X)
        self.decision_scores_ = self.decision_function(X)
        return self

    def decision_function(self, X):
        return -_MahalanobisNovelty.score_samples(self, X)

    score_samples = None  # PyOD models have no score_samples


def test_outlier_detector_with_only_score_samples(data):
    """A model with only ``score_samples`` (and a PyOD-style one with only ``decision_function``) works; the
    threshold is the 99 % quantile of held-out nominal scores, so the flagged share of this run's nominal rows is
    near α = 1 %: with ~500 nominal rows, ≤ 5 % (a binomial(500, 0.01) exceeds 25 with probability < 1e-8; the
    fitted rows score lower than held-out ones, which only lowers it)."""
    from fdir.detectors import OutlierDetector

    X, y, _tgt, _fx = data
    cols = ["innov_sun_fine_*", "innov_mag_*"]  # nominal innovations: zero-mean sensor noise
    det = OutlierDetector(estimator=_MahalanobisNovelty(), higher_is_anomalous=False, columns=cols,
                          split_phase=False)
    pred = _check_plugged(det, X, y, "detector")
    assert det.compiled_ == {0: None}  # no compiled form: the batch method on one row
    assert np.mean(pred[y == 0]) <= 0.05
    pyod = OutlierDetector(estimator=_PyodLike(), columns=cols, split_phase=False).fit(X, y)
    assert pyod.method_ == "decision_function" and pyod.sign_ == 1.0  # sign read from decision_scores_
    np.testing.assert_allclose(pyod.score_samples(X), det.score_samples(X), rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="higher_is_anomalous"):
        OutlierDetector(estimator=_MahalanobisNovelty(), columns=cols, split_phase=False).fit(X, y)


def test_meta_estimator_errors_name_the_field(data):
    from fdir.detectors import ClassifierDetector, OutlierDetector

    X, y, _tgt, _fx = data
    with pytest.raises(ValueError, match=r"ClassifierDetector\.estimator"):
        ClassifierDetector().fit(X, y)
    with pytest.raises(TypeError, match=r"OutlierDetector\.estimator"):
        OutlierDetector(estimator=object()).fit(X, y)
    with pytest.raises(TypeError, match="not parameters"):
        DETECTORS["rf"](estimator=object(), n_estimators=3)
    # keyword overrides reach the wrapped model or the meta class by name
    det = DETECTORS["rf"](n_estimators=7, max_train=123)
    assert det.estimator.n_estimators == 7 and det.max_train == 123
