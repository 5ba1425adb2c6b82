"""One orbit of the thesis preset: the χ² gate's false-alarm rate, and perfect-oracle recovery from reflection.

Runs: the preset (seed 0) nominal and with ``anomalies.make("reflection", mode="reflected_ray")`` (the thesis's
worst case; identical noise streams: the anomaly draws from its own generator), replayed from the same seeded
initial error.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

import anomalies
import estimators
import fdir
from fdir.detectors import Chi2Gate, PerfectDetector
from fdir.features import FeatureExtractor, Innovations, RunData
from fdir.isolators import PerfectIsolator
from fdir.recovery import Combination, Ignore, Reset
from testbed.metrics import attitude_error_deg
from testbed.scenario import Scenario
from testbed.simulator import simulate

# The filter starts 5° off; NIS statistics exclude its convergence transient.
TRANSIENT_STEPS = 300
# False-alarm rate of the χ² gate per step: under H0 (a consistent filter, white innovations) the number of
# alarms in n steps is Binomial(n, α); its sd is √(α(1−α)/n) (≈ 0.0014 at α = 0.01, n ≈ 5,400). Tolerance
# 4 sd (a false failure once in ~16,000 runs if the MEKF is consistent).
BINOMIAL_SDS = 4.0
# The 20-step windowed gate: per-step alarms are still α marginally, but overlapping windows make them
# correlated over ~20 steps, so the effective sample is ~n/20: sd √(20 α(1−α)/n).
WINDOW_STEPS = 20
# Perfect detection + ignore brings the thesis EKF back to its nominal error: it drops the reflected fine-sun
# measurement on exactly the reflected steps, so what remains is the nominal run's information minus 30 steps
# of one sensor. Tolerance 10% of the nominal mean error (thesis: 1.88° with ignore vs 2.32° nominal).
IGNORE_REL_TOL = 0.10
# Re-initialising with P = I (the thesis tuning) at each change of the isolated sensor (the onset and the end
# of the one reflection event of this orbit) costs a transient the ignore policy does not have. The thesis
# measured ~50° over its runs, whose reflection was on 4–5% of steps (many resets, its own geometry); here
# one event per orbit: require the peak error to be at least 3× and the mean after the onset 1.5× ignore's.
RESET_PEAK_FACTOR = 3.0
RESET_AFTER_FACTOR = 1.5


@pytest.fixture(scope="module")
def orbit():
    sc = Scenario()
    nominal = simulate(sc)
    reflected = simulate(sc, anomalies=[anomalies.make("reflection", mode="reflected_ray")])
    return nominal, reflected


def _alarm_rate(nis: dict[str, np.ndarray], alpha: float, start: int) -> tuple[float, int]:
    """Per-step alarm rate of the instantaneous gate on an estimator's own NIS (2 dof per sensor used)."""
    frame = pd.DataFrame({f"nis_{s}": np.nan_to_num(v[start:]) for s, v in nis.items()})
    for s, v in nis.items():
        frame[f"used_{s}"] = np.isfinite(v[start:]).astype(float)
    sens = tuple(nis)
    gate = Chi2Gate(window=1, false_alarm_rate=alpha, sensors=sens).fit(frame)
    has = frame[[f"used_{s}" for s in sens]].sum(axis=1).to_numpy() > 0
    return float(gate.predict(frame)[has].mean()), int(has.sum())


@pytest.mark.parametrize("alpha", [0.01, 0.05])
def test_chi2_gate_false_alarm_rate_on_the_mekf(orbit, alpha):
    nominal, _ = orbit
    h = estimators.run(nominal, estimators.make("mekf"), np.random.default_rng(0))
    nis = {s: v for s, v in h.nis.items() if s != "star"}
    rate, n = _alarm_rate(nis, alpha, TRANSIENT_STEPS)
    sd = math.sqrt(alpha * (1 - alpha) / n)
    assert abs(rate - alpha) < BINOMIAL_SDS * sd, f"alarm rate {rate:.4f} vs design {alpha} (n={n}, sd={sd:.4f})"
    # the same gate on the FDIR's own a-priori innovations of the same filter, and the windowed gate
    fx = FeatureExtractor([Innovations(windows=(WINDOW_STEPS,))])
    X = pd.DataFrame(fx.transform(RunData(nominal, h)), columns=fx.names_).iloc[TRANSIENT_STEPS:]
    prior = Chi2Gate(window=1, false_alarm_rate=alpha).fit(X).predict(X).mean()
    assert abs(prior - alpha) < BINOMIAL_SDS * sd
    win = Chi2Gate(window=WINDOW_STEPS, false_alarm_rate=alpha).fit(X).predict(X).mean()
    assert abs(win - alpha) < BINOMIAL_SDS * math.sqrt(WINDOW_STEPS) * sd


def _mean_error(tel, hist, start: int = 0) -> tuple[float, float]:
    e = attitude_error_deg(tel["q_bo"], hist.q_bo)
    return float(e[start:].mean()), float(e.max())


def test_perfect_oracle_ignore_recovers_reflection_and_reset_does_worse(orbit):
    nominal, reflected = orbit
    lab, tgt, _ = fdir.step_labels(reflected)
    assert lab.any() and set(tgt[lab]) == {"sun_fine"}
    onset = int(np.flatnonzero(lab)[0])
    ekf = estimators.make("ekf-thesis")
    nom_mean, _ = _mean_error(nominal, estimators.run(nominal, ekf, np.random.default_rng(0)))
    raw_mean, raw_peak = _mean_error(reflected, estimators.run(reflected, ekf, np.random.default_rng(0)))

    def with_policy(policy):
        pipe = fdir.Pipeline(PerfectDetector(lab), PerfectIsolator(tgt), policy, ekf, reference=True)
        h, f = fdir.run(reflected, pipe, np.random.default_rng(0))
        return h, f

    h_ign, f_ign = with_policy(Ignore())
    ign_mean, ign_peak = _mean_error(reflected, h_ign)
    ign_after, _ = _mean_error(reflected, h_ign, onset)
    h_rst, f_rst = with_policy(Reset())
    rst_mean, rst_peak = _mean_error(reflected, h_rst)
    rst_after, _ = _mean_error(reflected, h_rst, onset)
    h_cmb, _f_cmb = with_policy(Combination())

    assert raw_mean > nom_mean * (1 + IGNORE_REL_TOL)  # the reflection hurts without FDIR
    assert abs(ign_mean - nom_mean) <= IGNORE_REL_TOL * nom_mean
    assert f_ign.excluded_mask("sun_fine").sum() == lab.sum() and not f_ign.reset.any()
    assert f_rst.reset.sum() == 2  # the onset and the end of the one event
    assert rst_peak > RESET_PEAK_FACTOR * ign_peak
    assert rst_after > RESET_AFTER_FACTOR * ign_after
    # fewer than 20 changes: the combination never re-initialises, so it equals ignore on this orbit
    np.testing.assert_array_equal(h_cmb.q_bo, h_ign.q_bo)
    del raw_peak, rst_mean
