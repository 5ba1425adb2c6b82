"""Feature blocks: batch form = online form, the compiled kernel = its Python source, the conventions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import anomalies
import estimators
from fdir._kernels import subset_nis_kernel
from fdir.features import (
    DMDResidual,
    FeatureExtractor,
    Innovations,
    LOFScore,
    RawVectors,
    RunData,
    StepInputs,
    prior_residuals,
    thesis_extractor,
)
from testbed.attitude import quat_propagate, quat_to_dcm
from testbed.interfaces import DIRECTION_SENSORS, Controls, Estimate
from testbed.scenario import Scenario
from testbed.simulator import simulate

# Batch and online forms do the same arithmetic in the same order except the window sums (numpy reductions
# over differently laid-out buffers): agreement to a few ulps of the largest feature.
BATCH_ONLINE_RTOL = 1e-12
# The a-priori NIS against the previous estimate propagated one step (constant angular acceleration) versus
# the MEKF's own innovation NIS (its full dynamics model): the propagation error is ~1e-5 rad against
# sensor noise >= 1e-3, so the two agree to well under a percent in correlation.
NIS_CORRELATION_MIN = 0.999


@pytest.fixture(scope="module")
def runs():
    def sc(seed, dur):
        s = Scenario(seed=seed)
        return s.replace(time=dataclasses.replace(s.time, duration_s=dur))

    fit = simulate(sc(20_001, 900.0))
    tel = simulate(sc(5, 900.0), anomalies=[anomalies.make("bias", target="mag", onset_s=500.0, duration_s=200.0)])
    hist = estimators.run(tel, estimators.make("mekf"), np.random.default_rng(1))
    return fit, tel, hist


def _estimates(hist):
    out = []
    for i in range(hist.n_steps):
        nis = {s: float(v[i]) for s, v in hist.nis.items() if np.isfinite(v[i])}
        inn = {s: hist.innovations[s][i] for s in nis}
        out.append(Estimate(hist.q_bo[i], hist.omega_bi_b[i], hist.P[i], inn, {}, nis))
    return out


def _online(fx: FeatureExtractor, tel, hist) -> np.ndarray:
    ests = _estimates(hist)
    fx.reset()
    out = np.empty((tel.n_steps, fx.n_features))
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    for k in range(tel.n_steps):
        prev = ests[k - 1] if k else None
        out[k] = fx.update(StepInputs(k, tel.measurements(k), ctrl, prev, float(hist.t_s[k - 1]) if k else None))
        ctrl = tel.controls(k)
    return out


def test_batch_equals_online_for_every_block(runs):
    fit, tel, hist = runs
    fx = FeatureExtractor([RawVectors(), DMDResidual(), LOFScore(), Innovations(windows=(1, 20)),
                           ]).fit([RunData(fit)])
    assert fx.estimator_dependent
    batch = fx.transform(RunData(tel, hist))
    online = _online(fx, tel, hist)
    scale = np.abs(batch).max(axis=0) + 1e-300
    assert np.all(np.abs(batch - online) <= BATCH_ONLINE_RTOL * scale + 1e-300)
    # the estimator's own published innovations, one step late
    fx2 = FeatureExtractor([RawVectors(), Innovations(source="estimator")])
    b2 = fx2.transform(RunData(tel, hist))
    np.testing.assert_allclose(_online(fx2, tel, hist), b2, rtol=0, atol=1e-12)
    k = 400
    assert b2[k, fx2.names_.index("nis_mag")] == pytest.approx(hist.nis["mag"][k - 1], rel=1e-6)


def test_independent_columns_need_no_history(runs):
    fit, tel, hist = runs
    fx = thesis_extractor().fit([RunData(fit)])
    part = fx.transform(RunData(tel), only_independent=True)
    full = fx.transform(RunData(tel, hist))
    m = fx.independent_mask()
    np.testing.assert_array_equal(part[:, m], full[:, m])
    assert np.all(np.isnan(part[:, ~m]))


def test_invalid_sensor_encoding(runs):
    _fit, tel, _hist = runs
    X = RawVectors().transform(RunData(tel), np.zeros((tel.n_steps, 0)))
    names = RawVectors().columns()
    for s in DIRECTION_SENSORS:
        v = X[:, [names.index(f"meas_{s}_{j}") for j in range(3)]]
        flag = X[:, names.index(f"valid_{s}")]
        np.testing.assert_array_equal(flag, tel[f"valid_{s}"].astype(float))
        assert np.all(v[flag == 0] == 0.0)
        np.testing.assert_allclose(np.linalg.norm(v[flag == 1], axis=1), 1.0, atol=1e-12)


def test_prior_prediction_follows_the_kinematics():
    """With no orbit rate and no acceleration, the predicted direction is A(q⁺) v_o with q⁺ from Eq 4.5."""
    rng = np.random.default_rng(0)
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w = np.array([0.02, -0.01, 0.03])
    v = rng.standard_normal((1, 4, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    A = quat_to_dcm(q)[None]
    _, pred, _, _ = prior_residuals(A, w[None], np.zeros((1, 3)), np.zeros(1), np.array([2.0]),
                                    np.zeros((1, 6, 6)), v, v, np.full((1, 4), 1e-3), np.ones((1, 4), bool))
    A_next = quat_to_dcm(quat_propagate(q, w, 2.0))
    np.testing.assert_allclose(pred[0], v[0] @ A_next.T, atol=1e-12)


def test_compiled_kernels_equal_their_python_source():
    rng = np.random.default_rng(4)
    N, S = 7, 4
    q = rng.standard_normal((N, 4))
    A = quat_to_dcm(q / np.linalg.norm(q, axis=1, keepdims=True))
    L = rng.standard_normal((N, 6, 6)) * 1e-3
    P = L @ np.swapaxes(L, 1, 2)
    vm = rng.standard_normal((N, S, 3))
    vm /= np.linalg.norm(vm, axis=-1, keepdims=True)
    vr = rng.standard_normal((N, S, 3))
    vr /= np.linalg.norm(vr, axis=-1, keepdims=True)
    args = (A, rng.standard_normal((N, 3)) * 1e-3, rng.standard_normal((N, 3)) * 1e-5, np.full(N, 1.1e-3),
            np.ones(N), P, vm, vr, np.full((N, S), 3e-3), rng.random((N, S)) < 0.7)
    a = prior_residuals(*args)
    b = prior_residuals(*args, python=True)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-18)
    innov, pred, _nis, Ptt = a
    out_c = np.empty((N, S + 1))
    out_p = np.empty((N, S + 1))
    subset_nis_kernel(pred, innov, args[8], args[9], Ptt, out_c)
    subset_nis_kernel.py_func(pred, innov, args[8], args[9], Ptt, out_p)
    np.testing.assert_allclose(out_c, out_p, rtol=1e-12, equal_nan=True)
    # one used sensor: its joint NIS is its own NIS
    one = np.zeros((1, S), bool)
    one[0, 2] = True
    o = np.empty((1, S + 1))
    subset_nis_kernel(pred[:1], innov[:1], args[8][:1], one, Ptt[:1], o)
    _, _, nis1, _ = prior_residuals(*(x[:1] for x in args[:9]), one)
    assert o[0, S] == pytest.approx(nis1[0, 2], rel=1e-10)
    assert o[0, 2] == 0.0 and np.isnan(o[0, 0])


def test_prior_nis_matches_the_mekf_nis(runs):
    _fit, tel, hist = runs
    fx = FeatureExtractor([Innovations()])
    X = fx.transform(RunData(tel, hist))
    for s in ("mag", "sun_fine"):
        used = X[:, fx.names_.index(f"used_{s}")] > 0
        ours = X[used, fx.names_.index(f"nis_{s}")]
        theirs = hist.nis[s][used]
        ok = np.isfinite(theirs)
        assert np.corrcoef(ours[ok], theirs[ok])[0, 1] > NIS_CORRELATION_MIN


def test_definition_identifies_the_feature_space(runs):
    fit, tel, _hist = runs
    a = thesis_extractor().fit([RunData(fit)])
    b = a.copy()
    assert a.definition_hash == b.definition_hash
    c = FeatureExtractor([RawVectors(), DMDResidual(gain=0.01), LOFScore(), Innovations()]).fit([RunData(fit)])
    assert c.definition_hash != a.definition_hash  # another parameter
    d = thesis_extractor().fit([RunData(tel)])
    assert d.definition_hash != a.definition_hash  # same parameters, fitted on other data
    with pytest.raises(RuntimeError, match="fit"):
        thesis_extractor().transform(RunData(tel))


def test_closed_form_chi2_tail_matches_scipy():
    from scipy import stats

    from fdir._chi2 import chi2_logsf, chi2_logsf_scalar

    # where P ≈ 1 the closed form cancels −x/2 against ln Σ: exact to ~1e-14 absolute (a score near 0 flags nothing)
    atol = 1e-12
    x = np.array([0.1, 1.0, 3.0, 10.0, 50.0, 200.0, 700.0])
    for dof in (2, 4, 8, 40, 160):
        ref = stats.chi2.logsf(x, dof)
        ok = np.isfinite(ref) & (ref > -700)
        np.testing.assert_allclose(chi2_logsf(x, np.full(x.shape, dof))[ok], ref[ok], rtol=1e-10, atol=atol)
        np.testing.assert_allclose([chi2_logsf_scalar(v, dof) for v in x[ok]], ref[ok], rtol=1e-10, atol=atol)
    # finite far in the tail, where scipy's logsf underflows to -inf and would tie different statistics
    big = chi2_logsf(np.array([1e5, 2e5]), np.array([8, 8]))
    assert np.all(np.isfinite(big)) and big[1] < big[0]
