"""Contract checks run on every registered estimator (and on the docs' example estimator).

The contract (DESIGN.md "Plug-in interfaces", docs/plugging-in.md): sklearn-style config (``get_params`` gives
back what ``__init__`` got, ``clone`` makes an equal fresh copy), ``reset`` validates (a non-symmetric or
singular ``P0`` is rejected naming ``P0``), ``step`` returns an Estimate with a unit quaternion, a (3,) rate and
a symmetric positive definite 6×6 covariance, is deterministic, survives a step without any valid
measurement, and — the bad-input policy of ``estimators._base`` — leaves out a measurement flagged valid but
NaN/Inf, naming it in ``Estimate.extra["rejected"]``.
"""

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from estimators import ESTIMATORS, MONITORED, clone, make, run
from estimators.examples.wahba_svd import SvdWahba
from testbed.interfaces import DIRECTION_SENSORS, Estimate, Estimator
from testbed.replay import initial_estimate
from testbed.scenario import Scenario
from testbed.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
N_STEPS = 60  # steps of each contract run: enough to cross propagation and updates, cheap
UNIT_TOL = 1e-12  # |q| − 1 after renormalisation (round-off)
SYM_TOL = 1e-12  # relative asymmetry of a published covariance (round-off of symmetric products)

FACTORIES = {name: (lambda n=name: make(n)) for name in ESTIMATORS}
FACTORIES["example-wahba-svd"] = SvdWahba


@pytest.fixture(scope="module")
def telemetry():
    s = Scenario()
    return simulate(s.replace(time=dataclasses.replace(s.time, duration_s=float(N_STEPS))))


@pytest.fixture(scope="module")
def start(telemetry):
    return initial_estimate(telemetry, np.random.default_rng(0), 5.0, 0.01)


def _reset(est, telemetry, start):
    q0, w0, P0 = start
    est.reset(float(telemetry["t_s"][0]), q0, w0, P0)


def _check_estimate(e, where):
    assert isinstance(e, Estimate), where
    assert e.q_bo.shape == (4,) and e.omega_bi_b.shape == (3,) and e.P.shape == (6, 6), where
    assert abs(np.linalg.norm(e.q_bo) - 1.0) < UNIT_TOL, where
    assert np.all(np.isfinite(e.q_bo)) and np.all(np.isfinite(e.omega_bi_b)) and np.all(np.isfinite(e.P)), where
    assert np.abs(e.P - e.P.T).max() <= SYM_TOL * np.abs(e.P).max(), where
    np.linalg.cholesky(e.P)  # positive definite
    for name, nis in e.nis.items():
        assert np.isfinite(nis) and nis >= 0.0, (where, name)
        assert e.innovations[name].shape == (3,) and e.S[name].shape == (3, 3), (where, name)
    for name, w in e.weights.items():
        assert 0.0 <= w <= 1.0, (where, name)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_protocol_and_params(name):
    est = FACTORIES[name]()
    assert isinstance(est, Estimator)
    params = est.get_params()
    twin = clone(est)
    assert type(twin) is type(est) and twin is not est
    assert repr(twin.get_params()) == repr(params)
    assert not any(k.endswith("_") for k in vars(est)), "running state must not exist before reset"


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_steps_shapes_covariance_and_determinism(name, telemetry, start):
    runs = []
    for _ in range(2):
        est = FACTORIES[name]()
        _reset(est, telemetry, start)
        out = [est.step(k, telemetry.measurements(k), telemetry.controls(k - 1) if k else telemetry.controls(0))
               for k in range(N_STEPS)]
        for k, e in enumerate(out):
            _check_estimate(e, f"{name} step {k}")
        runs.append(out)
    for a, b in zip(*runs, strict=True):  # same inputs -> identical outputs
        np.testing.assert_array_equal(a.q_bo, b.q_bo)
        np.testing.assert_array_equal(a.omega_bi_b, b.omega_bi_b)
        np.testing.assert_array_equal(a.P, b.P)
        assert a.nis == b.nis and a.weights == b.weights


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_step_without_valid_measurement(name, telemetry, start):
    est = FACTORIES[name]()
    _reset(est, telemetry, start)
    est.step(0, telemetry.measurements(0), telemetry.controls(0))
    meas = telemetry.measurements(1)
    meas.valid = {s: False for s in DIRECTION_SENSORS}
    e = est.step(1, meas, telemetry.controls(0))
    _check_estimate(e, f"{name} propagation only")
    assert e.nis == {}


@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_non_finite_measurement_is_rejected_and_named(name, bad, telemetry, start):
    est = FACTORIES[name]()
    _reset(est, telemetry, start)
    meas = telemetry.measurements(0)
    meas.vectors_b = dict(meas.vectors_b)
    meas.vectors_b["mag"] = np.array([bad, 0.0, 1.0])
    e = est.step(0, meas, telemetry.controls(0))
    _check_estimate(e, f"{name} with a bad magnetometer")
    assert "mag" in e.extra["rejected"] and "mag" not in e.nis


@pytest.mark.parametrize("radius", [np.nan, np.inf, 0.0, -6.9e6])
@pytest.mark.parametrize("name", ["mekf", "mekf-gm", "mekf-huber", "fg-l2"])
def test_bad_orbit_radius_raises_naming_the_field(name, radius, telemetry, start):
    """The MEKF family and the factor graph take the gravity-gradient coefficient μ/r³ from the onboard orbit
    radius: a radius that is not finite and positive is an onboard-model error, refused by name."""
    est = FACTORIES[name]()
    _reset(est, telemetry, start)
    est.step(0, telemetry.measurements(0), telemetry.controls(0))
    meas = telemetry.measurements(1)
    meas.orbit_radius_m = radius
    with pytest.raises(ValueError, match="orbit_radius_m"):
        est.step(1, meas, telemetry.controls(0))


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_bad_P0_rejected_naming_the_field(name, telemetry, start):
    q0, w0, P0 = start
    non_symmetric = P0.copy()
    non_symmetric[0, 1] = P0[0, 0]
    singular = P0.copy()
    singular[5, 5] = 0.0
    for P in (non_symmetric, singular, P0[:5, :5]):
        with pytest.raises(ValueError, match="P0"):
            FACTORIES[name]().reset(0.0, q0, w0, P)


def test_registry_names_and_unknown_name():
    assert {"ekf-thesis", "ekf-matched", "mekf", "mekf-huber", "mekf-cauchy"} <= set(ESTIMATORS)
    with pytest.raises(ValueError, match="nope"):
        make("nope")
    with pytest.raises(ValueError, match="tuning"):
        make("ekf-thesis", tuning="bogus").reset(0.0, [0, 0, 0, 1], np.zeros(3), np.eye(6))


def test_run_wrapper_history(telemetry):
    h = run(telemetry, make("mekf"), rng=np.random.default_rng(1))
    assert h.q_bo.shape == (N_STEPS, 4) and h.P.shape == (N_STEPS, 6, 6) and h.cpu_s.shape == (N_STEPS,)
    assert set(h.nis) <= {*DIRECTION_SENSORS, "star"} and h.nis
    df = h.to_dataframe()
    assert len(df) == N_STEPS and {"q_bo_0", "P_5_5", "cpu_s", "nis_mag"} <= set(df.columns)
    # the same Generator seed gives the same run; the estimator passed in is not modified
    est = make("mekf")
    h2 = run(telemetry, est, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(h.q_bo, h2.q_bo)
    assert not hasattr(est, "q_")


# ------------------------------------------------------------------------------- docs/plugging-in.md
def _doc_blocks():
    text = (ROOT / "docs" / "plugging-in.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_docs_example_is_the_shipped_file_and_runs():
    blocks = _doc_blocks()
    example = (ROOT / "estimators" / "examples" / "wahba_svd.py").read_text()
    assert blocks[0] == example, "docs/plugging-in.md must show estimators/examples/wahba_svd.py verbatim"
    namespace: dict = {}
    exec(compile(blocks[0], "docs/plugging-in.md", "exec"), namespace)  # the page's code, as printed
    est = namespace["SvdWahba"]()
    assert isinstance(est, Estimator)


def test_docs_registration_snippet_runs(telemetry):
    from estimators import ESTIMATORS as registry

    before = dict(registry)
    try:
        for block in _doc_blocks()[1:]:
            exec(compile(block, "docs/plugging-in.md", "exec"), {})
        assert "wahba-svd" in registry
        h = run(telemetry, make("wahba-svd"), rng=np.random.default_rng(2))
        assert np.all(np.isfinite(h.q_bo))
    finally:
        registry.clear()
        registry.update(before)


# ------------------------------------------------------------------------------- issue 14: new estimators
@pytest.mark.parametrize("name", sorted(n for n in ESTIMATORS if n in MONITORED or n.endswith("+mon")))
def test_monitored_estimators_publish_their_monitor_state(name, telemetry, start):
    """Every monitored registry entry publishes ``extra["monitor"]`` each step (detections, re-initialisation,
    counts); a clone owns its own copy of the wrapped estimator."""
    est = FACTORIES[name]()
    twin = clone(est)
    assert twin.estimator is not est.estimator
    _reset(est, telemetry, start)
    for k in range(5):
        e = est.step(k, telemetry.measurements(k), telemetry.controls(k - 1) if k else telemetry.controls(0))
        mon = e.extra["monitor"]
        assert isinstance(mon["detect"], tuple) and isinstance(mon["reinit"], bool)
        assert mon["n_reinit"] <= mon["n_detect"] <= k + 1
    assert not hasattr(est.estimator, "q_") and not hasattr(est.estimator, "smoother_")  # the configured one


def test_adaptive_mekf_publishes_its_psd(telemetry, start):
    """mekf-adaptive publishes the adapted torque PSD, within its bounds (α ∈ [1e-2, 1e4] × the default)."""
    est = make("mekf-adaptive")
    _reset(est, telemetry, start)
    for k in range(N_STEPS):
        e = est.step(k, telemetry.measurements(k), telemetry.controls(k - 1) if k else telemetry.controls(0))
    q0 = est.torque_psd_Nm2s
    assert 1e-2 * q0 <= e.extra["torque_psd_Nm2s"] <= 1e4 * q0
