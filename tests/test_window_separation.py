"""Marginal-based solution separation of the factor graph's window (fdir.window_separation; issue 19).

Checks: the one-step sub-solution against a sub-graph solved to convergence without the sensor over the same
window with the same prior; the separation covariance against closed forms and the exact linear-window identity;
an injected magnetometer bias raises the alert; on nominal runs the separation statistic follows χ²(3).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

from fdir.integrity import IntegrityBudget, snapshot_covariance, solution_separation_pl
from fdir.window_separation import WindowSeparation, window_sub_solutions

SENSORS = ("mag", "nadir", "sun_fine", "sun_coarse")


def _run(offset_s: float, duration_s: float, anomaly: dict | None = None):
    """The thesis preset (no dispersions) from ``offset_s`` after its epoch: at 1500 s it is in sun following
    (fine sun sensor ~87 % of the steps, nadir sensor ~20 %, magnetometer always)."""
    import anomalies
    from testbed.environment import start_time
    from testbed.scenario import thesis
    from testbed.simulator import simulate

    base = thesis(duration_s=duration_s)
    jd, fr = start_time(base)
    base = base.replace(time=dataclasses.replace(base.time, start_jd=jd + fr + offset_s / 86400.0))
    return simulate(base, anomalies=[anomalies.make(**anomaly)] if anomaly else [])


def _start(tel):
    from testbed.replay import initial_estimate

    return initial_estimate(tel, np.random.default_rng(1), 1.0, 0.01)


@pytest.fixture(scope="module")
def fault_run():
    """360 s with a 0.05 (≈ 2.9°, about 5 σ of the magnetometer) bias on the magnetometer from 300 s."""
    return _run(1500.0, 360.0, {"name": "bias", "target": "mag", "magnitude": 0.05, "onset_s": 300.0})


def _subgraph_newest_attitude(fg, drop: tuple[str, ...]) -> np.ndarray:
    """Solve the window's factors less ``drop``'s with Levenberg–Marquardt to convergence, from the smoother's
    linearisation point θ_lin; return the newest attitude in local coordinates at θ_lin (rad).

    The marginalised prior iSAM2 holds is a Gaussian on the delta from θ_lin without a linearisation point of
    its own, so it is rebuilt as a ``LinearContainerFactor`` linearised at θ_lin: the same prior as a nonlinear
    factor (a quadratic in the local coordinates at θ_lin)."""
    import gtsam

    sm = fg.smoother_
    theta = sm.getLinearizationPoint()
    held = sm.getFactorsUnsafe()
    rows = fg.rows_
    skip = {int(rows.slot[i]) for i in range(rows.head, rows.tail) if rows.names[i] in drop and rows.slot[i] >= 0}
    graph = gtsam.NonlinearFactorGraph()
    for i in range(held.size()):
        f = held.at(i)
        if f is None or i in skip:
            continue
        if isinstance(f, gtsam.LinearContainerFactor):
            gf = f.linearize(theta)
            vals = gtsam.Values()
            for key in gf.keys():
                if gtsam.Symbol(key).chr() == ord("x"):
                    vals.insert(key, theta.atRot3(key))
                else:
                    vals.insert(key, theta.atVector(key))
            f = gtsam.LinearContainerFactor(gf, vals)
        graph.push_back(f)
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-12)
    p.setAbsoluteErrorTol(1e-15)
    p.setMaxIterations(50)
    lin = fg.lin_
    sol = gtsam.LevenbergMarquardtOptimizer(graph, theta, p).optimize()
    fg.lin_ = lin  # the process factors' callbacks record their Jacobians there
    kx = fg.window_[-1].kx
    return gtsam.Rot3.Logmap(theta.atRot3(kx).between(sol.atRot3(kx)))


def test_one_step_sub_solution_matches_the_solved_sub_graph(fault_run):
    """Δⱼ (one Gauss–Newton step, fdir.window_separation) against the sub-graph without sensor j solved to
    convergence, minus the all-in-view graph solved the same way, at a nominal step (299) and 60 s into a
    magnetometer bias (359). One GN step from a point at distance d of the optimum errs by the terms it
    neglects, the residuals' curvature and the second-order change of the Jacobians: ≲ (r_max + d)·d with
    r_max the largest direction residual (rad) in the window. Here r_max ≤ ~0.05 rad (3σ of the
    magnetometer, σ ≈ 0.01 rad; under the fault its 0.05 bias) and d ≤ |x̂ − θ_lin| + |Δⱼ| ≤ 0.01 + 0.01 rad
    (iSAM2's relinearisation threshold, the separations measured), so the bound is 0.07·|Δⱼ|: tolerance
    0.1·|Δⱼ| + 1e-6 rad (LM's own convergence, relative error 1e-12 of a cost of ~10²). The published
    estimate is the wrapped graph's, bit for bit."""
    import estimators
    from fdir.window_separation import _graph_of
    from testbed.replay import replay

    ws = WindowSeparation(estimators.make("fg-l2"), sensors=SENSORS)
    q0, w0, P0 = _start(fault_run)
    ws.reset(0.0, q0, w0, P0)
    checked = []

    def step(k, m, c):
        e = ws.step(k, m, c)
        if k in (299, 359):
            fg = _graph_of(ws.estimator_)
            names = {fg.rows_.names[i] for i in range(fg.rows_.head, fg.rows_.tail)}
            x0 = _subgraph_newest_attitude(fg, ())
            for j, s in enumerate(SENSORS):
                if s not in names:  # not in the window: no separation
                    assert np.all(ws.sub_.delta[j] == 0.0) and e.extra[f"ss_q_{s}"] == 0.0
                    continue
                d_lm = _subgraph_newest_attitude(fg, (s,)) - x0
                d_1 = ws.sub_.delta[j][:3]
                assert np.linalg.norm(d_lm) > 1e-4  # a real separation (0.1 σ of the fine sun sensor)
                assert np.linalg.norm(d_1 - d_lm) <= 0.1 * np.linalg.norm(d_lm) + 1e-6, (k, s)
                checked.append((k, s))
        return e

    out, _ = replay(fault_run, step)
    assert {(299, "mag"), (359, "mag"), (299, "sun_fine"), (359, "sun_fine")} <= set(checked)
    plain = estimators.make("fg-l2")
    plain.reset(0.0, q0, w0, P0)
    ref, _ = replay(fault_run, plain.step)
    np.testing.assert_array_equal(np.array([e.q_bo for e in out]), np.array([e.q_bo for e in ref]))
    np.testing.assert_array_equal(np.array([e.P for e in out]), np.array([e.P for e in ref]))


def test_separation_covariance_closed_form_three_perpendicular_vectors():
    """One state, three perpendicular unit vectors with σ (GTSAM's MagFactor1 linearised at the truth, the
    factor the graph uses): P₀ = σ²/2·I, without z the two-vector sub-solution P_z = σ² diag(1, 1, ½), so
    D_z = P_z − P₀ = diag(σ²/2, σ²/2, 0) and the PL is the snapshot case's (tests/test_integrity.py). The rate
    has a prior of its own (decoupled from the attitude here). Tolerance: round-off (1e-9 relative)."""
    import gtsam

    s = 2e-3
    kx, kv = gtsam.symbol("x", 0), gtsam.symbol("w", 0)
    theta = gtsam.Values()
    theta.insert(kx, gtsam.Rot3())
    theta.insert(kv, np.zeros(3))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorVector(kv, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    axes = np.eye(3)
    for v in axes:
        graph.add(gtsam.MagFactor1(kx, v, 1.0, gtsam.Unit3(v), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, s)))
    order = gtsam.Ordering()
    order.push_back(kx)
    order.push_back(kv)
    lin = graph.linearize(theta)
    Lam, eta = lin.hessian(order)
    parts = []
    for i in range(1, 4):
        A, b = lin.at(i).jacobian()
        L = np.zeros((6, 6))
        L[:3, :3] = A.T @ A
        e = np.zeros(6)
        e[:3] = A.T @ b
        parts.append((L, e))
    sub = window_sub_solutions(Lam, eta, parts)
    np.testing.assert_allclose(sub.P0[:3, :3], s**2 / 2 * np.eye(3), rtol=1e-9)
    np.testing.assert_allclose(sub.P[2][:3, :3], s**2 * np.diag([1.0, 1.0, 0.5]), rtol=1e-9)
    np.testing.assert_allclose(sub.D[2], np.diag([s**2 / 2, s**2 / 2, 0.0]), rtol=1e-9, atol=1e-9 * s**2)
    np.testing.assert_allclose(sub.D[2], snapshot_covariance(axes[:2], [s, s]) - snapshot_covariance(axes, [s] * 3),
                               rtol=1e-9, atol=1e-9 * s**2)
    assert np.all(np.abs(np.array(sub.delta)) < 1e-15)  # at the truth with exact measurements: no separation
    b = IntegrityBudget(p_hmi=1e-6, p_fa=1e-4, p_fault=1e-3)
    pl, T, _ = solution_separation_pl(sub.P0, sub.P, b, sub.D)
    k_fa = math.sqrt(stats.chi2.isf(1e-4 / 3, 3))
    k_md = math.sqrt(stats.chi2.isf(1e-6 / 4 / 1e-3, 3))
    np.testing.assert_allclose(T, s / math.sqrt(2) * k_fa, rtol=1e-9)
    assert pl == pytest.approx(s / math.sqrt(2) * k_fa + s * k_md, rel=1e-9)


def test_separation_covariance_is_exact_for_a_linear_window_with_a_common_prior():
    """A linear window (3 states × 6, a prior on the oldest, process factors between them, two rank-2 direction
    sensors on every state, a third on two of them; whitened rows b = A x + w, w ~ N(0, I)): the separation of
    the newest attitude is x̂ⱼ − x̂₀ = Kⱼ b (linear, independent of x since both are unbiased), so its covariance
    is Kⱼ Kⱼᵀ, which must equal Dⱼ = Pⱼ − P₀ (x̂₀ uses a superset of x̂ⱼ's data with the same prior) and the
    published Δⱼ must equal Kⱼ b. Tolerance: round-off of the 18-state solves (1e-8 relative)."""
    rng = np.random.default_rng(3)
    n = 18
    blocks = []  # (group, rows of A)

    def rows(m, cols):
        A = np.zeros((m, n))
        A[:, cols] = rng.standard_normal((m, len(cols)))
        return A

    blocks.append(("prior", rows(6, list(range(6)))))
    for k in (1, 2):
        A = np.zeros((6, n))
        A[:, 6 * k:6 * k + 6] = np.eye(6) * 30.0
        A[:, 6 * (k - 1):6 * k] = -30.0 * (np.eye(6) + 0.1 * rng.standard_normal((6, 6)))
        blocks.append(("process", A))
    for k in range(3):
        for s in ("a", "b") + (("c",) if k else ()):
            blocks.append((s, rows(2, list(range(6 * k, 6 * k + 3)))))
    A = np.vstack([a for _, a in blocks])
    group = np.concatenate([[g] * a.shape[0] for g, a in blocks])
    b = A @ rng.standard_normal(n) + rng.standard_normal(A.shape[0])
    Lam = A.T @ A
    parts = [((A[group == s].T @ A[group == s]), A[group == s].T @ b[group == s]) for s in ("a", "b", "c")]
    sub = window_sub_solutions(Lam, A.T @ b, parts)
    M0 = np.linalg.solve(Lam, A.T)
    for j, s in enumerate(("a", "b", "c")):
        keep = group != s
        Mj = np.zeros_like(M0)
        Mj[:, keep] = np.linalg.solve(A[keep].T @ A[keep], A[keep].T)
        K = (Mj - M0)[n - 6:n - 3]
        np.testing.assert_allclose(sub.D[j], K @ K.T, rtol=1e-8, atol=1e-8 * np.abs(sub.D[j]).max())
        np.testing.assert_allclose(sub.delta[j][:3], K @ b, rtol=1e-8, atol=1e-8 * np.abs(K @ b).max())
        assert np.linalg.eigvalsh(sub.D[j]).min() > -1e-8 * np.abs(sub.D[j]).max()


def test_window_sub_solutions_input_checks():
    with pytest.raises(ValueError, match="window_sub_solutions"):
        window_sub_solutions(np.eye(3), np.zeros(3), [])


def test_magnetometer_bias_raises_the_alert(fault_run):
    """A 0.05 (≈ 2.9°) magnetometer bias from 300 s: the alert comes within the window's lag (20 s, after which
    the fault starts to enter the common prior), the largest statistic at the first alert is the
    magnetometer's, and before the onset the alerts stay at the false-alert budget (P_fa = 1e-3 per epoch:
    0.2 expected in 200 epochs; ≤ 3 allowed, Poisson P(≥ 4) ≈ 6e-5)."""
    import estimators
    from testbed.replay import replay

    ws = WindowSeparation(estimators.make("fg-l2"), sensors=SENSORS, budget=IntegrityBudget())
    q0, w0, P0 = _start(fault_run)
    ws.reset(0.0, q0, w0, P0)
    out, _ = replay(fault_run, ws.step)
    alert = np.array([e.extra["ss_alert"] for e in out])
    assert alert[100:300].sum() <= 3
    assert alert[300:320].any()
    first = 300 + int(np.argmax(alert[300:]))
    q = {s: out[first].extra[f"ss_q_{s}"] for s in SENSORS}
    assert max(q, key=q.get) == "mag"
    assert q["mag"] > out[first].extra["ss_gate"]
    pl = np.array([e.extra["pl_ss_rad"] for e in out])
    pl_cov = np.array([e.extra["pl_cov_rad"] for e in out])
    assert np.all(pl[100:] >= pl_cov[100:])  # the SS PL holds the fault-free term at a smaller risk share


def test_nominal_separation_statistic_is_chi2_3():
    """NEES-style consistency of the separation: on 900 s of the nominal thesis preset (L2, no dispersions) the
    statistic qⱼ = Δⱼᵀ Dⱼ⁺ Δⱼ of the magnetometer and fine-sun hypotheses (3-dof separations while the sensor is
    in the window) must follow χ²(3): mean 3, 5 % above its 95 % quantile. Consecutive windows share 19 of 20
    s of data, so the ~800 epochs after 100 s hold ~40 independent values: the mean's σ is sqrt(6/40) = 0.39
    (3σ: [1.84, 4.16]) and the tail fraction's sqrt(0.05·0.95/40) = 0.034 (3σ: ≤ 0.153)."""
    import estimators
    from testbed.replay import replay

    tel = _run(1500.0, 900.0)
    ws = WindowSeparation(estimators.make("fg-l2"), sensors=SENSORS)
    q0, w0, P0 = _start(tel)
    ws.reset(0.0, q0, w0, P0)
    out, _ = replay(tel, ws.step)
    q95 = stats.chi2.isf(0.05, 3)
    for s in ("mag", "sun_fine"):
        q = np.array([e.extra[f"ss_q_{s}"] for e in out[100:]])
        q = q[q > 0.0]  # steps with the sensor in the window
        assert q.size >= 600, s
        assert 1.84 <= q.mean() <= 4.16, (s, q.mean())
        assert np.mean(q > q95) <= 0.153, (s, np.mean(q > q95))


def test_window_systematic_sensitivity_against_an_injected_misalignment():
    """Oracle for the systematic part: the same sunlit telemetry replayed with its magnetometer vectors turned by
    a 5e-4 rad misalignment θ (the same truth, noise and controls: an open-loop injection), against the
    unchanged replay. The all-in-view window's sensitivity E (fdir.window_separation: the window's linear
    system, with the companion MEKF's sensitivity standing in for the data in the prior) must predict the
    change of the smoothed error at every window state, −E θ, within 5 % of its size: the bound
    tests/test_integrity.py sets for the same first-order model (its neglected second-order terms are
    ~|Eθ|·|θ| here, far below; the rest is the companion's sensitivity standing in for the graph's own in
    the prior)."""
    from scipy.spatial.transform import Rotation

    import estimators
    from fdir.window_separation import _graph_of
    from testbed.attitude import attitude_error
    from testbed.replay import replay

    theta = np.array([5e-4, 0.0, 0.0])
    base = _run(1500.0, 260.0)
    arr = dict(base.arrays)
    arr["meas_mag"] = Rotation.from_rotvec(theta).apply(arr["meas_mag"])
    mis = dataclasses.replace(base, arrays=arr)
    sys_ = {"mag": {"misalignment_rad": 0.002}}
    rec = {}
    for name, tel in (("base", base), ("mis", mis)):
        ws = WindowSeparation(estimators.make("fg-l2"), sensors=SENSORS, systematic=sys_)
        q0, w0, P0 = _start(tel)
        ws.reset(0.0, q0, w0, P0)
        got = {}

        def step(k, m, c, ws=ws, got=got, tel=tel):
            e = ws.step(k, m, c)
            if k in (150, 259):
                fg = _graph_of(ws.estimator_)
                Lam, _, factors, prior = fg.window_information()
                E = ws._window_sensitivity(fg, Lam, {s: ws._rows(r) for s, r in factors.items()}, prior)
                err = np.array([attitude_error(tel["q_bo"][kk], q) for kk, q, _ in fg.window_estimates()])
                got[k] = (E, err)
            return e

        replay(tel, step)
        rec[name] = got
    for k in (150, 259):
        E, err_b = rec["base"][k]
        _, err_m = rec["mis"][k]
        for i in range(err_b.shape[0]):
            pred = -E[6 * i:6 * i + 3, 0:3] @ theta
            d = err_m[i] - err_b[i]
            assert np.linalg.norm(d) > 0.05 * theta[0]  # the misalignment does move the window
            assert np.linalg.norm(d - pred) < 0.05 * np.linalg.norm(d), (k, i)
