"""Attitude integrity (fdir.integrity; issue 19): protection levels against closed forms and on a replay."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from fdir.integrity import (
    IntegrityBudget,
    SolutionSeparationBank,
    covariance_pl,
    integrity_state,
    rate_ci,
    separation_covariance,
    snapshot_covariance,
    solution_separation_pl,
)


def test_covariance_pl_closed_form_and_coverage():
    sigma = 1e-3
    assert covariance_pl(sigma**2 * np.eye(3), 1e-3) == pytest.approx(sigma * math.sqrt(stats.chi2.isf(1e-3, 3)))
    # 6x6 input uses the attitude block; a non-finite covariance gives an infinite PL
    P6 = np.diag([sigma**2] * 3 + [1.0] * 3)
    assert covariance_pl(P6, 1e-3) == pytest.approx(covariance_pl(sigma**2 * np.eye(3), 1e-3))
    assert np.isinf(covariance_pl(np.full((3, 3), np.inf), 1e-3))
    # coverage on an anisotropic covariance: P(|dtheta| > PL) <= p; 40,000 draws, bound p + 4 binomial SE
    rng = np.random.default_rng(0)
    L = rng.standard_normal((3, 3))
    P = L @ L.T * 1e-6 + np.diag([1e-6, 1e-8, 1e-9])
    p = 0.01
    x = rng.multivariate_normal(np.zeros(3), P, size=40_000)
    rate = np.mean(np.linalg.norm(x, axis=1) > covariance_pl(P, p))
    assert rate <= p + 4 * math.sqrt(p * (1 - p) / 40_000)
    with pytest.raises(ValueError, match=r"covariance_pl\.p"):
        covariance_pl(P, 0.0)


def test_snapshot_covariance_of_perpendicular_vectors():
    s = 2e-3
    x, y, z = np.eye(3)
    # two perpendicular vectors: information diag(1, 1, 2)/σ² (each gives I − bbᵀ)
    np.testing.assert_allclose(snapshot_covariance([x, y], [s, s]), s**2 * np.diag([1.0, 1.0, 0.5]))
    np.testing.assert_allclose(snapshot_covariance([x, y, z], [s, s, s]), s**2 / 2 * np.eye(3))
    assert np.all(np.isinf(snapshot_covariance([x, -x], [s, s])))  # parallel: rotation about x unobservable


def test_solution_separation_pl_closed_form():
    """Three perpendicular vectors (σ each); excluding z leaves the two-perpendicular-vector sub-solution:
    P₀ = σ²/2 I, P_z = σ² diag(1, 1, 1/2), P_z − P₀ = diag(σ²/2, σ²/2, 0); by the formulas of the module
    PL_z = sqrt(σ²/2 · χ²₃⁻¹(1 − P_fa/3)) + sqrt(σ² · χ²₃⁻¹(1 − P_HMI/4 / P_fault))."""
    s = 1e-3
    b = IntegrityBudget(p_hmi=1e-6, p_fa=1e-4, p_fault=1e-3)
    x, y, z = np.eye(3)
    P0 = snapshot_covariance([x, y, z], [s] * 3)
    subs = [snapshot_covariance([y, z], [s] * 2), snapshot_covariance([x, z], [s] * 2),
            snapshot_covariance([x, y], [s] * 2)]
    pl, T, pl0 = solution_separation_pl(P0, subs, b)
    k_fa = math.sqrt(stats.chi2.isf(1e-4 / 3, 3))
    k_md = math.sqrt(stats.chi2.isf(1e-6 / 4 / 1e-3, 3))
    expected = math.sqrt(s**2 / 2) * k_fa + s * k_md
    np.testing.assert_allclose(T, math.sqrt(s**2 / 2) * k_fa)
    assert pl == pytest.approx(expected)
    assert pl0 == pytest.approx(math.sqrt(s**2 / 2 * stats.chi2.isf(1e-6 / 4, 3)))
    assert pl > pl0
    # two vectors only: every sub-solution is unobservable, so the PL is infinite (integrity unavailable)
    pl2, _, _ = solution_separation_pl(snapshot_covariance([x, y], [s] * 2),
                                       [snapshot_covariance([x], [s]), snapshot_covariance([y], [s])], b)
    assert math.isinf(pl2)


def test_integrity_state_definitions():
    al = math.radians(5.0)
    err = np.radians([1.0, 1.0, 6.0, 6.0, 6.0])
    pl = np.radians([2.0, 0.5, 4.0, 4.0, 7.0])
    alert = np.array([False, False, False, True, False])
    st = integrity_state(err, pl, alert, al)
    np.testing.assert_array_equal(st["available"], [True, True, True, True, False])
    np.testing.assert_array_equal(st["mi"], [False, True, True, True, False])
    np.testing.assert_array_equal(st["hmi"], [False, False, True, False, False])


def test_budget_fields_are_named():
    with pytest.raises(ValueError, match=r"IntegrityBudget\.p_hmi"):
        IntegrityBudget(p_hmi=0.0)
    with pytest.raises(ValueError, match=r"IntegrityBudget\.alert_limit_deg"):
        IntegrityBudget(alert_limit_deg=-1.0)


def _run(offset_s: float, anomaly: dict | None = None, duration_s: float = 900.0, mag_misalignment_rad=None):
    """900 s of the thesis preset starting ``offset_s`` after its epoch (sunlit until 2882 s, then eclipse)."""
    import dataclasses

    import anomalies
    from testbed.environment import start_time
    from testbed.scenario import thesis
    from testbed.simulator import simulate

    base = thesis(duration_s=duration_s)
    jd, fr = start_time(base)
    base = base.replace(time=dataclasses.replace(base.time, start_jd=jd + fr + offset_s / 86400.0))
    if mag_misalignment_rad is not None:
        sens = base.sensors
        mag = dataclasses.replace(sens.magnetometer, misalignment_rad=tuple(mag_misalignment_rad))
        base = base.replace(sensors=dataclasses.replace(sens, magnetometer=mag))
    return simulate(base, anomalies=[anomalies.make(**anomaly)] if anomaly else [])


@pytest.fixture(scope="module")
def eclipse_run():
    """In eclipse (from 3000 s): earth sensor + magnetometer, two directions, no redundancy."""
    return _run(3000.0)


@pytest.fixture(scope="module")
def sunlit_runs():
    """In sun following (from 1500 s): fine + coarse sun sensor (one direction, measured twice) + magnetometer,
    with a 0.2 (≈ 11°) step bias and a 3e-4/s drift on the fine sun sensor from 300 s."""
    return (_run(1500.0, {"name": "bias", "target": "sun_fine", "magnitude": 0.2, "onset_s": 300.0}),
            _run(1500.0, {"name": "drift", "target": "sun_fine", "rate_per_s": 3e-4, "onset_s": 300.0}))


def _replay_bank(tel, separation=None):
    import estimators
    from testbed.replay import initial_estimate, replay

    sep = separation or {}
    bank = SolutionSeparationBank(estimators.make("mekf"), sensors=("nadir", "mag", "sun_fine", "sun_coarse"),
                                  budget=IntegrityBudget(p_hmi=1e-5, p_fa=1e-3, p_fault=1e-3, alert_limit_deg=5.0),
                                  inflation=sep.get("inflation"), sub_params=sep.get("sub_params") or None)
    q0, w0, P0 = initial_estimate(tel, np.random.default_rng(1), 1.0, 0.01)
    bank.reset(0.0, q0, w0, P0)
    out, _ = replay(tel, bank.step)
    return out


def test_solution_separation_bank_on_a_replay(eclipse_run):
    """In eclipse two vectors are valid, so excluding either leaves a rotation observable only through the
    dynamics: the sub-filters' covariance grows and the solution-separation PL with it, while the covariance PL
    stays near the all-in-view accuracy; the covariance PL bounds the nominal error at every step after
    convergence (no misleading information at p_hmi = 1e-5)."""
    from testbed.metrics import attitude_error_deg

    nominal = eclipse_run
    assert nominal["eclipse"].all() and nominal["valid_nadir"].all() and nominal["valid_mag"].all()
    out = _replay_bank(nominal)
    err = np.radians(attitude_error_deg(nominal["q_bo"], np.array([e.q_bo for e in out])))
    pl_cov = np.array([e.extra["pl_cov_rad"] for e in out])
    pl_ss = np.array([e.extra["pl_ss_rad"] for e in out])
    alert = np.array([e.extra["ss_alert"] for e in out])
    conv = slice(200, None)
    assert np.all(err[conv] < pl_cov[conv])
    assert np.all(pl_ss >= pl_cov)  # the SS PL includes the fault-free term at a smaller risk share
    assert np.median(pl_ss[-100:]) > 3 * np.median(pl_cov[-100:])
    assert alert.dtype == bool


@pytest.mark.parametrize("tuning", ["none", "tuned"])
def test_solution_separation_alerts_on_a_fine_sun_sensor_fault(sunlit_runs, tuning):
    """In sunlight the coarse sun sensor measures the fine one's direction again, so the sub-filter without
    the fine sensor keeps the attitude: a fault on the fine sensor pulls the all-in-view solution away from it
    and the monitor alerts. A step that large moves the estimate past the alert limit within a few
    steps, faster than any test can (the stated fraction of such runs is a study result); a slowly growing
    fault (a 3e-4/s drift) is flagged before the error reaches the alert limit (5°). Both with the bare bank
    and with the study's tuning (studies.integrity.SEPARATION_TUNED: sub-filter torque noise and inflation)."""
    from studies.integrity import separation_config
    from testbed.metrics import attitude_error_deg

    step_fault, drift = sunlit_runs
    onset = 300
    sep = separation_config("ss-mekf", tuning)
    for tel, must_precede in ((step_fault, False), (drift, True)):
        out = _replay_bank(tel, sep)
        err = attitude_error_deg(tel["q_bo"], np.array([e.q_bo for e in out]))
        alert = np.array([e.extra["ss_alert"] for e in out])
        assert not alert[200:onset].any()
        assert alert[onset:].any()
        first_alert = onset + int(np.argmax(alert[onset:]))
        over = np.nonzero(err[onset:] > 5.0)[0]
        assert over.size  # the fault does reach the alert limit
        if must_precede:
            assert first_alert < onset + over[0]


def test_separation_covariance_forms():
    """Without a cross-covariance the snapshot form Pⱼ − P₀; with C₀ⱼ = P₀ (an optimal all-in-view solution) the
    general form P₀ + Pⱼ − C₀ⱼ − C₀ⱼᵀ is the same matrix; non-finite input: infinite."""
    x, y, z = np.eye(3)
    P0 = snapshot_covariance([x, y, z], [1e-3] * 3)
    Pj = snapshot_covariance([x, y], [1e-3] * 2)
    np.testing.assert_allclose(separation_covariance(P0, Pj), Pj - P0)
    np.testing.assert_allclose(separation_covariance(P0, Pj, P0), Pj - P0, atol=1e-18)
    assert np.all(np.isinf(separation_covariance(P0, np.full((3, 3), np.inf))))


def test_rate_ci_is_clopper_pearson():
    """0 events in n: the exact upper bound is 1 − (α/2)^(1/n); k = n: the lower bound (α/2)^(1/n)."""
    lo, hi = rate_ci(0, 1000)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 1000))
    lo, hi = rate_ci(50, 50)
    assert lo == pytest.approx(0.025 ** (1 / 50)) and hi == 1.0
    assert all(math.isnan(v) for v in rate_ci(0, 0))


def _bank_replay(tel, sensors, systematic=None, name="mekf"):
    import estimators
    from testbed.replay import initial_estimate, replay

    bank = SolutionSeparationBank(estimators.make(name), sensors=sensors, systematic=systematic)
    q0, w0, P0 = initial_estimate(tel, np.random.default_rng(1), 1.0, 0.01)
    bank.reset(0.0, q0, w0, P0)
    rec = []

    def step(k, m, c):
        e = bank.step(k, m, c)
        rec.append((e, [C.copy() for C in bank.C_], [[x.copy() for x in M] for M in bank.M_]))
        return e

    replay(tel, step)
    return bank, rec


def test_cross_covariance_recursion_reproduces_the_filter(eclipse_run):
    """A sub-filter that excludes a sensor that is never valid (the sun sensor in eclipse) runs on exactly the
    all-in-view data, so its cross-covariance with the main filter must stay the main filter's own covariance:
    C⁺ = A(ΦCΦᵀ + Q)Aᵀ + Σ G R Gᵀ with C = P is the Joseph update, so this checks the Φ, Q, A and G the bank
    recomputes from public state against the filter's own recursion. Tolerance 1e-3 of the largest element:
    the bank linearises the noise gain at the posterior attitude, the filter's sequential updates at the
    attitude before each update, which differ by the step's correction: up to the 1° initial error at the
    first steps (a few 1e-3 relative), ~1e-4 rad once converged (checked from step 100 on); the separation
    test is then silent."""
    assert not eclipse_run["valid_sun_fine"].any()
    _, rec = _bank_replay(eclipse_run, ("sun_fine", "mag"))
    for k in (100, 300, 899):
        e, C, _ = rec[k]
        np.testing.assert_allclose(C[0], e.P, rtol=0, atol=1e-3 * np.abs(e.P).max())
    assert all(r[0].extra["ss_q_sun_fine"] < 1e-6 for r in rec)


def test_systematic_sensitivity_against_an_injected_misalignment():
    """Oracle: the same eclipse run (same noise draws) with and without a 0.002 rad magnetometer misalignment
    θ; the estimate's error difference is the filter's response to θ, which the bank's linearised sensitivity
    M predicts as M θ. In this two-vector geometry the response is up to ~10 θ (≈ 1.2°), so the neglected
    second-order terms are a few % of it: tolerance 5 % of |Mθ| (at θ = 0.01 rad the response reaches 6° and
    the linearisation is off by ~20 %: the systematic part is a first-order model, docs/integrity.md)."""
    theta = np.array([0.002, 0.0, 0.0])
    base = _run(3000.0, duration_s=600.0)
    mis = _run(3000.0, duration_s=600.0, mag_misalignment_rad=theta)
    sys_ = {"mag": {"misalignment_rad": 0.002}}
    _, rec_b = _bank_replay(base, (), systematic=sys_)
    _, rec_m = _bank_replay(mis, (), systematic=sys_)
    from testbed.attitude import attitude_error

    for k in (50, 150, 300, 450, 599):
        d = attitude_error(mis["q_bo"][k], rec_m[k][0].q_bo) - attitude_error(base["q_bo"][k], rec_b[k][0].q_bo)
        pred = rec_b[k][2][0][0][:3] @ theta
        assert np.linalg.norm(pred) > theta[0]  # the misalignment does move the estimate (more than θ)
        assert np.linalg.norm(d - pred) < 0.05 * np.linalg.norm(pred)


def test_nominal_dispersed_mi_rate_within_budget():
    """Nominal dispersed runs (the preset's sensor misalignments, biases and residual field drawn per run): the
    covariance PL with the calibration uncertainty (systematic part) must bound the error with its design risk,
    i.e. the Clopper–Pearson 95 % interval of the MI rate per epoch must reach down to P_HMI (= 1e-5; with a few
    hundred epochs this requires no MI epoch at all). Two 10-min runs (300 s after the burn-in each)."""
    import dataclasses

    from fdir.integrity import systematic_of
    from studies._common import build_cells, simulate_cell
    from studies.integrity import _replay
    from testbed.dispersions import dispersed
    from testbed.metrics import attitude_error_deg

    base = dispersed()
    base = base.replace(time=dataclasses.replace(base.time, duration_s=600.0, n_orbits=None))
    budget = IntegrityBudget()
    sys_ = systematic_of(base)
    assert sys_["mag"]["residual_field_T"] == pytest.approx(300e-9)
    k = n = 0
    for cell in build_cells(["nominal"], 2, 600.0 / 5670.0, base=base):
        tel = simulate_cell(cell)
        o = _replay(tel, "mekf", budget, sys_, np.random.default_rng([cell.seed, 0x5EED]))
        m = tel["t_s"] >= 300.0
        err = np.radians(attitude_error_deg(tel["q_bo"], o["q"]))
        k += int(np.sum(err[m] > o["pl"][m]))
        n += int(m.sum())
    lo, _ = rate_ci(k, n)
    assert n >= 500 and lo <= budget.p_hmi, (k, n)


# ---------------------------------------------------------------------------------------------- Earth albedo
def _albedo_run(albedo: float | None, noise_free_coarse: bool, duration_s: float = 400.0):
    """The first ``duration_s`` of the thesis preset (the slew from the initial attitude: the coarse sun sensor is
    valid for steps 0–342 and its diodes face the sunlit Earth), with the Earth's albedo on at ``albedo`` or off
    (``None``); same seed, so the same noise draws either way."""
    import dataclasses

    from testbed.scenario import thesis
    from testbed.simulator import simulate

    s = thesis(duration_s=duration_s)
    alb = dataclasses.replace(s.environment.albedo, enabled=albedo is not None,
                              albedo=0.3 if albedo is None else albedo)
    s = s.replace(environment=dataclasses.replace(s.environment, albedo=alb))
    if noise_free_coarse:
        cs = dataclasses.replace(s.sensors.coarse_sun, noise_free=True)
        s = s.replace(sensors=dataclasses.replace(s.sensors, coarse_sun=cs))
    return s, simulate(s)


def test_albedo_jacobian_against_the_truth_sensor():
    """J_a (fdir.integrity.albedo_jacobian) against a finite difference of the truth sensor model: the same
    noise-free coarse sun sensor simulated with the albedo at a = 0.05 and off; on every valid step the measured
    direction changes by a·J_a (J_a at the true nadir, sun and radius) up to the second-order terms of the
    normalisation, |normalise(s + ε) − s − (I − ssᵀ)ε| ≤ 2|ε|² (ε = a N⁺ΔI, |ε| ≈ the measured change; the head
    solve N⁺ΔI itself is linear in a, so nothing else is neglected): tolerance 2.5|Δ|² + 1e-9."""
    from fdir.integrity import albedo_head_of, albedo_jacobian

    a = 0.05
    scen, on = _albedo_run(a, True)
    _, off = _albedo_run(None, True)
    v = on["valid_sun_coarse"]
    np.testing.assert_array_equal(v, off["valid_sun_coarse"])  # the albedo does not change validity
    assert v.sum() > 300
    head = albedo_head_of(scen)
    worst = 0.0
    for k in np.flatnonzero(v):
        J = albedo_jacobian(head, on["nadir_true_b"][k], on["sun_true_b"][k], float(on["r_ref_m"][k]))
        assert J.shape == (3, 1)
        d = on["meas_sun_coarse"][k] - off["meas_sun_coarse"][k]
        n = np.linalg.norm(d)
        assert np.linalg.norm(d - a * J[:, 0]) <= 2.5 * n * n + 1e-9, k
        worst = max(worst, n)
    assert worst > math.radians(1.0)  # the albedo does move the sensor (by more than 5σ of its 3e-3 noise)


def test_systematic_sensitivity_against_an_injected_albedo():
    """Oracle of the albedo term: the same run (same noise) with the albedo at a = 0.1 and off; the MEKF's error
    difference is its response to a, which the bank's sensitivity M (6×1, propagated with J_a at the estimated
    attitude and the onboard orbit and sun) predicts as M·a. The response reaches ~2.7° here, so the neglected
    second-order terms are a few % of it (measured 0.5–2.5 %; they scale as a²: at a = 0.3 the response reaches
    7.7° and the residual 6 %): tolerance 5 % of |M a| while the coarse sensor is valid."""
    from fdir.integrity import albedo_head_of
    from testbed.attitude import attitude_error

    a = 0.1
    scen, on = _albedo_run(a, False)
    _, off = _albedo_run(None, False)
    sys_ = {"sun_coarse": {"albedo": a}}
    head = albedo_head_of(scen)
    import estimators
    from testbed.replay import initial_estimate, replay

    def run(tel):
        bank = SolutionSeparationBank(estimators.make("mekf"), sensors=(), systematic=sys_, albedo_head=head)
        q0, w0, P0 = initial_estimate(tel, np.random.default_rng(1), 1.0, 0.01)
        bank.reset(0.0, q0, w0, P0)
        rec = []

        def step(k, m, c):
            e = bank.step(k, m, c)
            rec.append((e.q_bo, bank.M_[0][0].copy()))
            return e

        replay(tel, step)
        return rec

    rb, rm = run(off), run(on)
    assert rb[0][1].shape == (6, 1)
    for k in (50, 150, 250, 325):
        d = attitude_error(on["q_bo"][k], rm[k][0]) - attitude_error(off["q_bo"][k], rb[k][0])
        pred = rb[k][1][:3, 0] * a
        assert np.linalg.norm(pred) > math.radians(0.5)
        assert np.linalg.norm(d - pred) < 0.05 * np.linalg.norm(pred), k


def test_systematic_of_albedo_and_the_head_it_needs():
    """systematic_of: the dispersed preset draws a ~ U(0.25, 0.40), so the coarse sensor's albedo σ is a_max =
    0.40 (the second-moment bound); the thesis preset has no albedo; a fixed albedo gives its value. A bank
    with an albedo term and no head is refused by name."""
    import dataclasses

    import estimators
    from fdir.integrity import systematic_of
    from testbed.dispersions import dispersed
    from testbed.scenario import thesis

    assert systematic_of(dispersed())["sun_coarse"]["albedo"] == pytest.approx(0.40)
    assert systematic_of(thesis()) == {}
    t = thesis()
    t = t.replace(environment=dataclasses.replace(
        t.environment, albedo=dataclasses.replace(t.environment.albedo, enabled=True, albedo=0.3)))
    assert systematic_of(t) == {"sun_coarse": {"albedo": 0.3}}
    bank = SolutionSeparationBank(estimators.make("mekf"), sensors=(), systematic={"sun_coarse": {"albedo": 0.4}})
    with pytest.raises(ValueError, match=r"SolutionSeparationBank\.albedo_head"):
        bank.reset(0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6) * 1e-4)


# ---------------------------------------------------------------------------------------------- the study's replays
def _dispersed_nominal(seeds: int, duration_s: float, stream: str = "evaluation"):
    """Nominal dispersed cells of ``duration_s`` (the study's evaluation seeds 0…, or the tuning set)."""
    import dataclasses

    from studies._common import build_cells
    from studies.integrity import tuning_cells
    from testbed.dispersions import dispersed

    base = dispersed()
    base = base.replace(time=dataclasses.replace(base.time, duration_s=duration_s, n_orbits=None))
    if stream == "tuning":
        return base, tuning_cells(base, seeds, duration_s / 5670.0)
    return base, build_cells(["nominal"], seeds, duration_s / 5670.0, base=base)


def test_shared_replay_gives_the_standalone_rows():
    """One replay of a bank also gives the rows of the pipelines it serves (studies.integrity.SHARED): the L2
    bank's all-in-view member is the `mekf` pipeline (same estimator, initial error and measurements), and the
    companion MEKF that gives a covariance-PL pipeline its systematic part is the bank's all-in-view member; so
    the shared rows equal the pipelines replayed alone, to rounding (1e-12 rad: the same arithmetic in another
    order at most)."""
    from fdir.integrity import systematic_of
    from studies._common import simulate_cell
    from studies.integrity import _replay, _replay_group, replay_groups

    base, cells = _dispersed_nominal(1, 420.0)
    tel = simulate_cell(cells[0])
    budget, sys_ = IntegrityBudget(), systematic_of(base)
    assert "albedo" in sys_["sun_coarse"]

    def rng():
        return np.random.default_rng([cells[0].seed, 0x5EED])

    for host, guests in (("ss-mekf", ("mekf", "fg-l2")), ("ss-mekf-huber", ("mekf-huber",))):
        shared = _replay_group(tel, host, guests, budget, sys_, rng())
        for g in (host, *guests):
            alone = _replay(tel, g, budget, sys_, rng())
            np.testing.assert_allclose(shared[g]["q"], alone["q"], rtol=0, atol=1e-12, err_msg=g)
            np.testing.assert_allclose(shared[g]["pl"], alone["pl"], rtol=1e-12, atol=1e-15, err_msg=g)
            np.testing.assert_array_equal(shared[g]["alert"], alone["alert"], err_msg=g)
    assert replay_groups(["mekf", "fg-gnc", "ss-mekf", "fg-l2"]) == [("ss-mekf", ("mekf", "fg-l2")),
                                                                       ("fg-gnc", ())]
    with pytest.raises(ValueError, match=r"_replay_group\.guests"):
        _replay_group(tel, "ss-mekf", ("fg-gnc",), budget, sys_, rng())


def test_inflation_from_statistics_is_the_smallest_that_meets_the_budget():
    """On given fault-free statistics the chosen sⱼ leaves at most a share P_fa/n of epochs above the gate
    (qⱼ/sⱼ² > g), and 1 % less inflation would not (the minimality of the rule); statistics already within
    the budget get 1."""
    from studies.integrity import inflation_from_statistics

    rng = np.random.default_rng(3)
    p_fa, n = 1e-3, 2
    gate = stats.chi2.isf(p_fa / n, 3)
    q = {"a": 9.0 * rng.chisquare(3, 20_000), "b": 0.5 * rng.chisquare(3, 20_000)}
    s = inflation_from_statistics(q, p_fa)
    assert s["b"] == 1.0
    assert np.mean(q["a"] / s["a"] ** 2 > gate) <= p_fa / n
    # 0.01 less (the rounding step) lets more epochs through: no smaller inflation on the grid would do
    assert np.sum(q["a"] / (s["a"] - 0.01) ** 2 > gate) > np.sum(q["a"] / s["a"] ** 2 > gate)
    assert s["a"] == pytest.approx(3.0, rel=0.15)  # q = 9 χ²₃ needs s ≈ 3
    with pytest.raises(ValueError, match=r"inflation_from_statistics\.q"):
        inflation_from_statistics({"a": np.array([np.nan])}, p_fa)


def test_tuning_set_shares_no_run_with_the_evaluation():
    """The inflation's tuning set is nominal runs of its own seeds with the dispersions drawn in the `tuning`
    stream: no seed, scenario, epoch or albedo in common with the evaluation runs (DESIGN.md "Version 2")."""
    from testbed.dispersions import quantity_rng

    _, ev = _dispersed_nominal(8, 600.0)
    _, tu = _dispersed_nominal(8, 600.0, "tuning")
    for c in tu:  # the drawn albedo is the tuning stream's draw for that seed
        assert dict(c.extra)["albedo"] == quantity_rng(c.seed, "tuning", "albedo").uniform(0.25, 0.40)
    assert {c.seed for c in ev}.isdisjoint({c.seed for c in tu})
    assert {c.scenario.content_hash() for c in ev}.isdisjoint({c.scenario.content_hash() for c in tu})
    for key in ("albedo", "epoch_shift_days", "raan_deg", "mean_anomaly_deg"):
        assert {dict(c.extra)[key] for c in ev}.isdisjoint({dict(c.extra)[key] for c in tu}), key


def test_explode_guests_rows():
    """A shared replay's row becomes one row per pipeline: the guests get the cell's and the run's columns and
    their own scores only (no exclusion-output columns of the bank), the replay's time is split over the
    pipelines it served, and a failed replay gives a failed row for each guest."""
    import json

    import pandas as pd

    from studies.integrity import explode_guests

    params = {"ss-mekf": {"guests": {"mekf": {}, "fg-l2": {}}}, "mekf": {"estimator": "mekf"}, "fg-l2": {}}
    host = {"case": "nominal", "seed": 0, "pipeline": "ss-mekf", "cell_key": "k", "status": "ok", "cpu_s": 9.0,
            "wall_s": 3.0, "disp_albedo": 0.3, "params": json.dumps(params["ss-mekf"]), "mi_count": 1,
            "fde_mi_count": 5, "guest_rows": {"mekf": {"mi_count": 2}, "fg-l2": {"mi_count": 3}}}
    failed = {**host, "seed": 1, "status": "error", "error": "boom", "guest_rows": float("nan")}
    plain = {"case": "nominal", "seed": 0, "pipeline": "fg-gnc", "cell_key": "k", "status": "ok", "cpu_s": 2.0,
             "wall_s": 1.0, "params": "{}", "mi_count": 0}
    df = explode_guests(pd.DataFrame([host, failed, plain]), params)
    assert "guest_rows" not in df.columns and len(df) == 7
    ok = df[df["seed"] == 0].set_index("pipeline")
    assert ok.loc["mekf", "mi_count"] == 2 and ok.loc["fg-l2", "mi_count"] == 3 and ok.loc["ss-mekf", "mi_count"] == 1
    assert pd.isna(ok.loc["mekf", "fde_mi_count"]) and ok.loc["ss-mekf", "fde_mi_count"] == 5
    assert ok.loc["mekf", "disp_albedo"] == 0.3 and ok.loc["mekf", "cpu_s"] == pytest.approx(3.0)
    assert ok.loc["fg-gnc", "cpu_s"] == 2.0 and pd.isna(ok.loc["fg-gnc", "shared_replay"])
    bad = df[df["seed"] == 1]
    assert set(bad["pipeline"]) == {"ss-mekf", "mekf", "fg-l2"} and (bad["status"] == "error").all()


def test_second_order_floor_of_the_systematic_part():
    """With c = second_order_per_rad, each member's own systematic covariance gains the isotropic attitude variance
    (c r²)² per parameter (r² = σ²|M_att|², the bound c·r² of the first-order model's residual in any direction),
    and the cross terms do not (so the separation covariance only grows); c = 0 leaves σ² M Mᵀ."""
    import estimators

    c, sig = 2.0, 0.01
    for cc in (0.0, c):
        bank = SolutionSeparationBank(estimators.make("mekf"), sensors=("nadir",),
                                      systematic={"mag": {"misalignment_rad": sig}}, second_order_per_rad=cc)
        bank.reset(0.0, np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.eye(6) * 1e-4)
        M0 = np.arange(18, dtype=float).reshape(6, 3) / 10.0
        Mj = M0[::-1].copy()
        bank.M_ = [[M0], [Mj]]
        S0, Sj, Sc = bank.systematic_covariances()
        r2 = sig**2 * np.sum(M0[:3] ** 2)
        floor = np.zeros((6, 6))
        floor[:3, :3] = np.eye(3) * (cc * r2) ** 2
        np.testing.assert_allclose(S0, sig**2 * M0 @ M0.T + floor, rtol=1e-12)
        np.testing.assert_allclose(Sc[0], sig**2 * M0 @ Mj.T, rtol=1e-12)
        rj = sig**2 * np.sum(Mj[:3] ** 2)
        np.testing.assert_allclose(Sj[0][:3, :3] - sig**2 * (Mj @ Mj.T)[:3, :3], np.eye(3) * (cc * rj) ** 2,
                                   rtol=1e-12, atol=1e-18)
