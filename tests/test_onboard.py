"""The library's closed-loop onboard software (:class:`fdir.onboard.OnboardPipeline`) flown by ``simulate``.

Scenario: the thesis preset, 2000 s from its epoch (sunlit throughout: one controller mode), seed 3; the same
scenario flown twice — the reference loop (controller on the true state, ``onboard=None``) and the closed loop
(the MEKF's estimate drives the controller).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

import estimators
import fdir
from fdir.features import default_extractor
from fdir.onboard import OnboardHistory, OnboardPipeline
from fdir.recovery import Ignore
from fdir.registry import DETECTORS, ISOLATORS
from testbed import metrics
from testbed.interfaces import Controls, Measurements
from testbed.scenario import Scenario
from testbed.simulator import simulate
from testbed.telemetry import Telemetry

DURATION_S = 2000.0
#: Start of the scored window: the initial slew from the configured attitude to the sun-following command
#: (~30°) and the 5° initial estimation error decay with the loop's time constant 1/(ζ ωn) = 150 s; after
#: 900 s = 6 time constants they are below e⁻⁶ ≈ 0.25 % of their size.
T0_S = 900.0
#: The estimation error that drives the difference at T0 began up to 4 time constants (600 s) earlier.
MEMORY_S = 600.0


@pytest.fixture(scope="module")
def flights():
    sc = Scenario(seed=3)
    sc = sc.replace(time=dataclasses.replace(sc.time, duration_s=DURATION_S))
    ref = simulate(sc)
    onboard = OnboardPipeline(estimators.make("mekf"), sc, np.random.default_rng(1))
    seen: list[tuple[object, object]] = []

    class Spy:
        """Records the argument types the onboard software is given."""

        def step(self, k, meas, ctrl):
            seen.append((meas, ctrl))
            return onboard.step(k, meas, ctrl)

    cl = simulate(sc, onboard=Spy())
    return sc, ref, cl, onboard, seen


def _loop_gains(omega_n: float, zeta: float) -> tuple[float, float]:
    """H∞ norms of the linearised attitude loop from the estimation errors to the true attitude.

    The controller (thesis Eq 4.13–4.14) applies ``−Kp J q_err,vec − Kd J (ω − ω_ref)`` with ``Kp = 2 ωn²``,
    ``Kd = 2 ζ ωn`` and ``q_err,vec ≈ θ/2``, so on the estimate ``θ + e_θ``, ``ω + e_ω`` the small-angle error
    obeys ``θ'' + 2ζωn θ' + ωn² θ = −ωn² e_θ − 2ζωn e_ω``: ``G_θ(s) = ωn²/D(s)``, ``G_ω(s) = 2ζωn/D(s)`` with
    ``D(s) = s² + 2ζωn s + ωn²``; their peak gains over frequency (rad/rad and rad per rad/s)."""
    w = np.logspace(-6, 1, 200_000)
    D = np.abs(-(w**2) + 2j * zeta * omega_n * w + omega_n**2)
    return float(np.max(omega_n**2 / D)), float(np.max(2 * zeta * omega_n / D))


def _rms(x: np.ndarray, m: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x)[m] ** 2)))


def test_pointing_error_within_the_bound_from_estimator_accuracy_and_gains(flights):
    """The closed loop's true attitude departs from the truth-fed loop's by the estimation error filtered by
    the loop: RMS(θ_cl − θ_ref) ≤ ‖G_θ‖∞ RMS(e_θ) + ‖G_ω‖∞ RMS(e_ω) (Parseval: a stable LTI system scales the RMS
    of a stationary input by at most its H∞ norm). Tolerance ×1.25 for the finite window, the linearisation and
    the mode-dependent rate reference. The pointing error (true versus commanded) is bounded by the
    reference loop's plus the same bound (triangle inequality)."""
    sc, ref, cl, onboard, _ = flights
    hist = onboard.history()
    assert isinstance(hist, OnboardHistory) and hist.n_steps == cl.n_steps and hist.fdir is None
    t = np.asarray(cl["t_s"])
    scored, memory = t >= T0_S, t >= T0_S - MEMORY_S
    e_th = np.radians(metrics.attitude_error_deg(cl["q_bo"], hist.estimates.q_bo))
    e_w = np.linalg.norm(cl["omega_bi_b"] - hist.estimates.omega_bi_b, axis=1)
    # the estimator's accuracy: its error is what its own covariance claims (3σ of √trace P_θθ)
    sigma = np.sqrt(np.trace(hist.estimates.P[:, :3, :3], axis1=1, axis2=2))
    assert _rms(e_th, memory) < 3.0 * _rms(sigma, memory)
    g_th, g_w = _loop_gains(sc.controller.omega_n_rad_s, sc.controller.zeta)
    assert g_th == pytest.approx(1.0, abs=1e-3)  # ζ = 0.707: no resonance peak
    bound_deg = 1.25 * np.degrees(g_th * _rms(e_th, memory) + g_w * _rms(e_w, memory))
    d = metrics.attitude_error_deg(cl["q_bo"], ref["q_bo"])
    assert _rms(d, scored) <= bound_deg
    point_cl = metrics.attitude_error_deg(cl["q_bo"], cl["q_c"])
    point_ref = metrics.attitude_error_deg(ref["q_bo"], ref["q_c"])
    assert _rms(point_cl, scored) <= _rms(point_ref, scored) + bound_deg
    # the estimate flies the satellite: the closed loop's truth is not the reference loop's
    assert _rms(d, scored) > 0.0
    np.testing.assert_array_equal(hist.q_c, cl["q_c"])


def test_pipeline_sees_measurements_only(flights):
    """The onboard software is given a ``Measurements`` (sensor outputs and onboard models, no truth field) and
    the previous ``Controls`` per step, and holds no telemetry; its commands are a function of that stream alone:
    a fresh pipeline with the same seed fed the recorded measurements (truth columns of the telemetry replaced
    by NaN) commands bit-identically."""
    sc, _ref, cl, onboard, seen = flights
    assert len(seen) == cl.n_steps
    assert all(type(m) is Measurements and type(c) is Controls for m, c in seen)
    truth_names = {"q_bo", "q_bi", "omega_bi_b", "h_w", "A_bo", "sun_b", "nadir_b", "mag_b_T"}
    assert not truth_names & {f.name for f in dataclasses.fields(Measurements)}

    def holds_telemetry(obj, depth=0) -> bool:
        if isinstance(obj, Telemetry):
            return True
        if depth > 3 or not hasattr(obj, "__dict__"):
            return False
        return any(holds_telemetry(v, depth + 1) for v in vars(obj).values())

    assert not holds_telemetry(onboard)
    blind = OnboardPipeline(estimators.make("mekf"), sc, np.random.default_rng(1))
    hist = onboard.history()
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    for k in range(0, cl.n_steps, 1):
        cmd = blind.step(k, cl.measurements(k), ctrl)
        ctrl = cl.controls(k)
        if k % 250 == 0 or k == cl.n_steps - 1:
            np.testing.assert_array_equal(cmd.wheel_torque_Nm, hist.wheel_torque_Nm[k])
            np.testing.assert_array_equal(cmd.dipole_b_Am2, hist.dipole_b_Am2[k])
    np.testing.assert_array_equal(blind.history().estimates.q_bo, hist.estimates.q_bo)


def test_fdir_pipeline_flies_and_records_its_decisions():
    """With an FDIR pipeline inside, the history carries its decisions; bad construction names the field."""
    sc = Scenario(seed=4)
    sc = sc.replace(time=dataclasses.replace(sc.time, duration_s=300.0))
    fx = default_extractor()
    X = pd.DataFrame(np.zeros((1, len(fx.names_))), columns=fx.names_)
    pipe = fdir.Pipeline(DETECTORS["chi2-window"]().fit(X), ISOLATORS["solution-separation"]().fit(X), Ignore(),
                         estimators.make("mekf"), features=fx)
    onboard = OnboardPipeline(pipe, sc, np.random.default_rng(0))
    cl = simulate(sc, onboard=onboard)
    hist = onboard.history()
    assert hist.fdir is not None and hist.fdir.n_steps == cl.n_steps == hist.estimates.n_steps
    assert hist.estimates.name == "MEKF"
    with pytest.raises(TypeError, match=r"OnboardPipeline\.estimator"):
        OnboardPipeline(object(), sc, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"OnboardPipeline\.rng"):
        OnboardPipeline(estimators.make("mekf"), sc)
