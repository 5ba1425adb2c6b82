"""Rigid-body dynamics (testbed.dynamics) against Basilisk, conservation laws and closed forms."""

from pathlib import Path

import numpy as np
import pytest

from testbed.attitude import angle_between_attitudes_deg, dcm_to_quat, quat_normalize, quat_to_dcm
from testbed.disturbances import gravity_gradient_torque
from testbed.dynamics import MU_EARTH_M3_S2, propagate, rk4_step, wheel_radial_axes

DATA = Path(__file__).parent / "data"
J = np.diag([0.4, 0.45, 0.3])
AXES = np.eye(3)
E1, E2 = wheel_radial_axes(AXES)
POS = 0.05 * np.eye(3)


def circular_orbit(r0, v0, mu, t):
    """Exact circular two-body orbit through r0, v0 (v0 ⟂ r0, |v0| = sqrt(mu/|r0|))."""
    n = np.sqrt(mu / np.linalg.norm(r0) ** 3)
    c, s = np.cos(n * t)[:, None], np.sin(n * t)[:, None]
    return r0 * c + v0 / n * s, -r0 * n * s + v0 * c


def run(q, w, r, v, dt=1.0, substeps=10, mu=MU_EARTH_M3_S2, torque_w=None, h_w=None, n_ext=None,
        gg=True, gyro=True, imb=False, record_every=1, kernel=rk4_step, Jm=J):
    q, w = q.copy(), w.copy()
    h_w = np.zeros(3) if h_w is None else h_w.copy()
    th = np.zeros(3)
    torque_w = np.zeros(3) if torque_w is None else torque_w
    n_ext = np.zeros(3) if n_ext is None else n_ext
    Jinv = np.linalg.inv(Jm)
    out_q, out_w, out_h = [q.copy()], [w.copy()], [h_w.copy()]
    for k in range(len(r) - 1):
        kernel(q, w, h_w, th, dt, substeps, Jm, Jinv, AXES, torque_w, n_ext, r[k], v[k], r[k + 1], v[k + 1],
               mu, gg, gyro, imb, 88.1e-6, 2.08e-7, 2.08e-9, POS, E1, E2)
        if (k + 1) % record_every == 0:
            out_q.append(q.copy())
            out_w.append(w.copy())
            out_h.append(h_w.copy())
    return np.array(out_q), np.array(out_w), np.array(out_h)


@pytest.fixture(scope="module")
def basilisk():
    return np.load(DATA / "basilisk_gg_reference.npz")


def test_against_basilisk_gravity_gradient(basilisk):
    """Same inertia, circular orbit, gravity gradient only, 5,800 s at 0.1 s RK4 steps (tools/basilisk_reference.py)."""
    b = basilisk
    mu = float(b["mu_m3_s2"])
    np.testing.assert_allclose(b["inertia_kg_m2"], J)
    t = np.arange(0.0, float(b["duration_s"]) + 0.5, 1.0)
    r, v = circular_orbit(b["r0_N_m"], b["v0_N_m_s"], mu, t)
    # our orbit representation agrees with Basilisk's integrated one (µm level)
    assert np.abs(r[::10] - b["r_BN_N_m"]).max() < 1e-3
    q0 = dcm_to_quat(b["dcm_BN"][0])  # [BN] = A_bi
    qs, ws, _ = run(q0, b["omega0_BN_B"], r, v, dt=1.0, substeps=10, mu=mu, record_every=10)
    assert qs.shape[0] == b["t_s"].shape[0]
    err_deg = angle_between_attitudes_deg(qs, dcm_to_quat(b["dcm_BN"]))
    # DESIGN.md: an independent RK4 agreed with Basilisk to 2.5e-10 deg on this case; the issue asks 1e-6 deg
    assert err_deg.max() < 1e-6, err_deg.max()
    assert np.abs(ws - b["omega_BN_B"]).max() < 1e-9
    # and the case is not trivial: the gravity gradient moved the attitude by > 10 deg vs torque-free
    qs_free, _, _ = run(q0, b["omega0_BN_B"], r, v, mu=mu, gg=False, record_every=10)
    assert angle_between_attitudes_deg(qs_free[-1], qs[-1]) > 10.0


def test_gravity_gradient_closed_form(basilisk):
    """Kernel-independent closed form (Eq 3.18) equals Basilisk's own torque message."""
    b = basilisk
    r_b = np.einsum("nij,nj->ni", b["dcm_BN"], b["r_BN_N_m"])
    rn = np.linalg.norm(r_b, axis=1)
    tq = gravity_gradient_torque(-r_b / rn[:, None], J, rn, float(b["mu_m3_s2"]))
    np.testing.assert_allclose(tq, b["gg_torque_B_Nm"], rtol=1e-9, atol=1e-18)
    # order of magnitude for the thesis satellite: ~1e-7 N·m at 500 km for a 45° offset
    assert 1e-8 < np.abs(tq).max() < 1e-6


def test_torque_free_conservation():
    """No external torque, wheels spinning at constant momentum: energy and inertial momentum conserved."""
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 5672.0)
    r = np.tile([7e6, 0.0, 0.0], (len(t), 1))
    v = np.tile([0.0, 7.5e3, 0.0], (len(t), 1))
    q0 = quat_normalize(rng.normal(size=4))
    w0 = np.array([0.02, -0.015, 0.01])
    h0 = np.array([0.01, -0.02, 0.005])
    qs, ws, hs = run(q0, w0, r, v, gg=False, h_w=h0)
    energy = 0.5 * np.einsum("ni,ij,nj->n", ws, J, ws)
    H_b = ws @ J + hs
    H_i = np.einsum("nji,nj->ni", quat_to_dcm(qs), H_b)  # A_bi^T H_b
    # RK4 at 0.1 s with |ω| 0.03 rad/s: local error ~(ω h)^5 per step, far below the 1e-9 asked
    assert np.ptp(energy) / energy[0] < 1e-9
    assert np.abs(H_i - H_i[0]).max() / np.linalg.norm(H_i[0]) < 1e-9
    np.testing.assert_allclose(hs, np.tile(h0, (len(hs), 1)))


def test_wheel_torque_exchanges_momentum():
    """A wheel torque moves momentum between wheel and body; total inertial momentum stays."""
    t = np.arange(0.0, 200.0)
    r = np.tile([7e6, 0.0, 0.0], (len(t), 1))
    v = np.tile([0.0, 7.5e3, 0.0], (len(t), 1))
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    tau = np.array([1e-3, -2e-3, 5e-4])
    qs, ws, hs = run(q0, np.zeros(3), r, v, gg=False, torque_w=tau)
    np.testing.assert_allclose(hs[-1], tau * 199.0, rtol=1e-12)
    H_i = np.einsum("nji,nj->ni", quat_to_dcm(qs), ws @ J + hs)
    assert np.abs(H_i).max() < 1e-12


def test_imbalance_stage_average_does_not_alias():
    """A fast wheel's imbalance torque averages to ~0 over time: no fake low-frequency torque (SCENARIO.md)."""
    t = np.arange(0.0, 300.0)
    r = np.tile([7e6, 0.0, 0.0], (len(t), 1))
    v = np.tile([0.0, 7.5e3, 0.0], (len(t), 1))
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    h0 = np.array([0.05, 0.0, 0.0])  # 567.5 rad/s: sampled at 10 Hz this aliases badly
    _, ws, _ = run(q0, np.zeros(3), r, v, gg=False, gyro=False, h_w=h0, imb=True)
    om = 0.05 / 88.1e-6
    amp = (2.08e-7 * 0.05 + 2.08e-9) * om**2  # imbalance torque amplitude, ~3.9e-3 N·m
    # true response: a rate oscillation of amplitude amp/(J Ω) ≈ 2e-5 rad/s, no secular drift.
    bound = 2.0 * amp / (0.3 * om)
    assert np.abs(ws).max() < bound
    # a torque sampled at substep points instead would drift by ~amp*T/J; show the bound is meaningful
    assert amp * 300.0 / 0.45 > 1000 * bound


def test_jit_matches_pure_python():
    t = np.arange(0.0, 20.0)
    r = np.tile([7e6, 1e5, 0.0], (len(t), 1)) + t[:, None] * [0.0, 7.5e3, 0.0]
    v = np.tile([0.0, 7.5e3, 0.0], (len(t), 1))
    q0 = quat_normalize([0.1, 0.2, 0.3, 0.9])
    a = run(q0, np.array([1e-3, 2e-3, -1e-3]), r, v, h_w=np.array([0.01, 0.0, 0.02]), imb=True,
            torque_w=np.array([1e-4, 0, 0]))
    b = run(q0, np.array([1e-3, 2e-3, -1e-3]), r, v, h_w=np.array([0.01, 0.0, 0.02]), imb=True,
            torque_w=np.array([1e-4, 0, 0]), kernel=rk4_step.py_func)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-14)


# ----------------------------------------------------------------------------- propagate (keyword API)
DOC = Path(__file__).resolve().parents[1] / "docs" / "dynamics.md"
# the Basilisk oracle's bounds (test_against_basilisk_gravity_gradient): 1e-6 deg (the issue), 1e-9 rad/s
BASILISK_ATT_TOL_DEG = 1e-6
BASILISK_RATE_TOL = 1e-9


def _doc_example(tag):
    """The python code block that follows ``<!-- example: tag -->`` in docs/dynamics.md."""
    text = DOC.read_text()
    start = text.index(f"<!-- example: {tag} -->")
    block = text[start:].split("```python\n", 1)[1].split("```", 1)[0]
    return block


def test_docs_dynamics_examples_reproduce_basilisk(monkeypatch, basilisk, capsys):
    """docs/dynamics.md's examples, run as written (from the repository root), meet the Basilisk bounds."""
    monkeypatch.chdir(DOC.parents[1])
    ns: dict = {}
    code = _doc_example("basilisk-two-body")
    assert len([line for line in code.splitlines() if line.strip()]) <= 12  # "in about ten lines" (issue 20)
    exec(compile(code, "docs/dynamics.md", "exec"), ns)
    assert "max attitude difference to Basilisk" in capsys.readouterr().out
    b = basilisk
    for _ in range(2):
        out = ns["out"]
        assert out.q_bi.shape == (b["t_s"].shape[0], 4) and out.h_w.shape == (b["t_s"].shape[0], 0)
        assert ns["err_deg"].max() < BASILISK_ATT_TOL_DEG, ns["err_deg"].max()
        assert np.abs(out.omega_bi_b - b["omega_BN_B"]).max() < BASILISK_RATE_TOL
        exec(compile(_doc_example("basilisk-tabulated"), "docs/dynamics.md", "exec"), ns)


def test_propagate_matches_the_kernel_loop(basilisk):
    """propagate is the rk4_step loop: same numbers as the hand-written loop above, with wheels and torques."""
    t = np.arange(0.0, 301.0)
    r, v = circular_orbit(basilisk["r0_N_m"], basilisk["v0_N_m_s"], MU_EARTH_M3_S2, t)
    q0 = quat_normalize([0.1, -0.3, 0.2, 0.9])
    w0 = np.array([1e-3, -2e-3, 5e-4])
    tau_w = np.array([1e-4, -5e-5, 2e-5])
    h0 = np.array([0.01, 0.0, -0.02])
    ref = run(q0, w0, r, v, torque_w=tau_w, h_w=h0, n_ext=np.array([1e-6, 0.0, -2e-6]))
    out = propagate(t_s=t, q0_bi=q0, omega0_bi_b=w0, inertia_kg_m2=J, orbit=(t, r, v), wheel_axes_b=AXES,
                    h0_w=h0, wheel_torque=tau_w, torque_b=lambda k, tk, q, w, h: [1e-6, 0.0, -2e-6],
                    max_substep_s=0.1)
    for a, b in zip(ref, (out.q_bi, out.omega_bi_b, out.h_w), strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-15)


def test_propagate_without_wheels_torque_free_conserves():
    """No wheels, no orbit, no gravity gradient: energy and inertial angular momentum conserved."""
    t = np.arange(0.0, 2001.0, 5.0)  # 5 s outputs, 50 substeps each
    w0 = np.array([0.02, -0.015, 0.01])
    out = propagate(t_s=t, q0_bi=[0, 0, 0, 1], omega0_bi_b=w0, inertia_kg_m2=J, gravity_gradient=False)
    ws = out.omega_bi_b
    energy = 0.5 * np.einsum("ni,ij,nj->n", ws, J, ws)
    H_i = np.einsum("nji,nj->ni", quat_to_dcm(out.q_bi), ws @ J)
    # RK4 at 0.1 s, |ω| 0.03 rad/s: local error ~(ω h)^5, far below 1e-9 (as test_torque_free_conservation)
    assert np.ptp(energy) / energy[0] < 1e-9
    assert np.abs(H_i - H_i[0]).max() / np.linalg.norm(H_i[0]) < 1e-9


def test_propagate_torque_array_and_callback_agree():
    """A (N-1, 3) torque array and a callback returning the same values give the same trajectory."""
    t = np.arange(0.0, 51.0)
    rng = np.random.default_rng(3)
    tq = rng.normal(scale=1e-5, size=(50, 3))
    kw = dict(t_s=t, q0_bi=[0, 0, 0, 1], omega0_bi_b=[0.0, 0.0, 0.0], inertia_kg_m2=J, gravity_gradient=False)
    a = propagate(torque_b=tq, **kw)
    b = propagate(torque_b=lambda k, tk, q, w, h: tq[k], **kw)
    np.testing.assert_array_equal(a.q_bi, b.q_bi)
    # without the gyroscopic term ω̇ = J⁻¹τ is constant per interval (RK4 exact): ω(T) = J⁻¹ Σ τ_k Δt
    c = propagate(torque_b=tq, gyroscopic=False, **kw)
    np.testing.assert_allclose(c.omega_bi_b[-1], np.linalg.solve(J, tq.sum(axis=0)), rtol=1e-12, atol=0)


def test_propagate_rejects_bad_input_by_name():
    kw = dict(t_s=[0.0, 1.0], q0_bi=[0, 0, 0, 1], omega0_bi_b=[0, 0, 0], inertia_kg_m2=J, gravity_gradient=False)
    with pytest.raises(ValueError, match=r"propagate\.t_s"):
        propagate(**{**kw, "t_s": [0.0, 0.0]})
    with pytest.raises(ValueError, match=r"propagate\.q0_bi"):
        propagate(**{**kw, "q0_bi": [0, 0, 0, 0]})
    with pytest.raises(ValueError, match=r"propagate\.inertia_kg_m2"):
        propagate(**{**kw, "inertia_kg_m2": np.diag([1.0, -1.0, 1.0])})
    with pytest.raises(ValueError, match=r"propagate\.orbit"):
        propagate(**{**kw, "gravity_gradient": True})
    with pytest.raises(ValueError, match=r"propagate\.torque_b"):
        propagate(**{**kw, "torque_b": np.zeros((5, 3))})
    with pytest.raises(ValueError, match=r"propagate\.wheel_torque"):
        propagate(**kw, wheel_axes_b=AXES, wheel_torque=np.zeros(2))
