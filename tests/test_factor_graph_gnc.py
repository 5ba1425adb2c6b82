"""The GNC factor graph's per-step shortcuts (issue 16) leave its outputs unchanged.

``fg-gnc`` computes its window pass from a linearisation point carried from step to step plus one delta read, and
its step solve in one compiled call; these tests check each shortcut against what it replaces (iSAM2's own
estimates and linearisation point, the former NumPy assembly, GTSAM's retraction) and the whole estimator against
outputs stored from the implementation before them (``tests/data/fg_gnc_reference.npz``; regenerate with
``python tests/test_factor_graph_gnc.py`` from a checkout of that implementation, see ``write_reference``).
Short runs (200–400 s) on faulted scenarios where GNC rejects rows.
"""

import dataclasses
import json
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

import anomalies
from estimators.factor_graph import FACTOR_GRAPH_CONFIGS, FactorGraphEstimator
from estimators.factor_graph import _kernels as fk
from estimators.factor_graph import estimator as fge
from estimators.run import run
from testbed.metrics import attitude_error_deg
from testbed.scenario import Scenario
from testbed.simulator import simulate

REFERENCE = Path(__file__).resolve().parent / "data" / "fg_gnc_reference.npz"
# The shortcuts change no model, only where a number is computed: the smoothed attitudes of the window pass
# differ from calculateEstimateRot3's in the last bits (another evaluation of R Exp(δ)), which moves a TLS weight
# only if a residual sits within ~1e-15 of its threshold and a GM weight by ~1e-14 (measured 4e-14, 1.4e-15 rad on
# the attitude). 1e-12 rad is the brief's bound, far below the sensors' 1e-3 rad; weights to the same 1e-12.
REF_ATT_RAD = 1e-12
REF_OMEGA_RAD_S = 1e-14  # 1e-12 rad of attitude over ~100 s of propagation
REF_REL = 1e-12  # covariance entries, relative to sqrt(P_ii P_jj); weights, absolute
# Two evaluations of R_lin Exp(δ) (|δ| ≲ 0.1 rad) in double precision: a few ulp of entries of order 1.
RETRACT_TOL = 1e-14


def _scenario(duration_s: float, seed: int, gyro_star: bool = False) -> Scenario:
    s = Scenario(seed=seed)
    s = s.replace(time=dataclasses.replace(s.time, duration_s=duration_s))
    if gyro_star:
        s = s.replace(sensors=dataclasses.replace(
            s.sensors, star_tracker=dataclasses.replace(s.sensors.star_tracker, enabled=True),
            gyro=dataclasses.replace(s.sensors.gyro, enabled=True)))
    return s


def cases() -> dict[str, tuple[object, dict]]:
    """Faulted runs where GNC rejects rows: (telemetry, keyword changes of fg-gnc) by name."""
    return {
        # a 0.05 magnetometer bias for 150 s (≫ σ_mag): the TLS graph rejects the magnetometer while it lasts
        "mag_bias": (simulate(_scenario(400.0, 5), anomalies=[anomalies.make(
            "bias", target="mag", onset_s=150.0, duration_s=150.0, magnitude=0.05)]), {}),
        # 30° spikes on the magnetometer in 10 % of its steps, the Geman–McClure surrogate (fractional weights)
        "spikes_gm": (simulate(_scenario(300.0, 2), anomalies=[anomalies.make(
            "spikes", target="mag", event_probability=0.1, angle_deg=30.0)]), {"gnc_surrogate": "gm"}),
        # the gyro form with the star tracker (3-dof rows), spikes on the magnetometer
        "gyro_star_spikes": (simulate(_scenario(200.0, 1, gyro_star=True), anomalies=[anomalies.make(
            "spikes", target="mag", event_probability=0.1, angle_deg=30.0)]), {}),
    }


def outputs(tel, changes: dict) -> dict[str, np.ndarray]:
    cls, kw = FACTOR_GRAPH_CONFIGS["fg-gnc"]
    h = run(tel, cls(**{**kw, **changes}), np.random.default_rng(1))
    out = {"q_bo": h.q_bo, "omega": h.omega_bi_b, "P": h.P}
    for name, w in h.weights.items():
        out[f"weight_{name}"] = w
    return out


def write_reference(path: Path = REFERENCE) -> None:
    """Store ``outputs`` of every case (run from the checkout whose outputs are the reference)."""
    import subprocess

    data = {f"{case}:{k}": v for case, (tel, ch) in cases().items() for k, v in outputs(tel, ch).items()}
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                            cwd=Path(fge.__file__).parent).stdout.strip()
    meta = {"commit": commit, "estimator": fge.__file__, "command": "python tests/test_factor_graph_gnc.py"}
    np.savez_compressed(path, meta=json.dumps(meta), **data)


@pytest.fixture(scope="module")
def faulted():
    return cases()


#: Runs whose stored outputs are comparable only up to the first row-buffer move: the stored implementation lost
#: the factor slots of the step that moved the buffer, so a later re-weighting of those rows added the new factor
#: without removing the old one (counted twice); the Geman-McClure surrogate re-weighs on most steps, so it
#: departs there (measured: first difference > 1e-12 rad at step 42, the first move; 5e-4 rad at most after it).
#: The TLS runs re-weigh those rows rarely and match over the whole run.
REWEIGHED_AT_MOVES = ("spikes_gm",)


def test_outputs_match_the_stored_reference(faulted):
    """Attitude, rate, covariance and every GNC weight of fg-gnc on the three faulted runs equal the outputs of the
    implementation before the shortcuts (tolerances above); the runs do reject rows (else the window pass would
    have nothing to re-weigh)."""
    stored = np.load(REFERENCE)
    for case, (tel, changes) in faulted.items():
        out = outputs(tel, changes)
        keys = sorted(k.split(":", 1)[1] for k in stored.files if k.startswith(f"{case}:"))
        ref = {f"{case}:{k}": stored[f"{case}:{k}"] for k in keys}
        assert sorted(out) == keys, case
        need = 10  # rows GNC must have rejected in the compared steps (else the window pass has nothing to re-weigh)
        if case in REWEIGHED_AT_MOVES:  # compare up to the first row-buffer move (see REWEIGHED_AT_MOVES)
            first = min(int(np.argmax(np.isnan(ref[f"{case}:{k}"]) & ~np.isnan(out[k])))
                        for k in keys if k.startswith("weight_"))
            assert first > 30, (case, first)  # a move leaves ≥ 32 free rows of ≥ 64
            ref = {f"{case}:{k}": ref[f"{case}:{k}"][:first] for k in keys}
            out = {k: v[:first] for k, v in out.items()}
            need = 1  # ~40 steps with spikes at 10 % per step and sensor
        att = np.deg2rad(attitude_error_deg(ref[f"{case}:q_bo"], out["q_bo"]))
        assert att.max() < REF_ATT_RAD, (case, att.max())
        assert np.abs(out["omega"] - ref[f"{case}:omega"]).max() < REF_OMEGA_RAD_S, case
        P0 = ref[f"{case}:P"]
        scale = np.sqrt(np.einsum("nii,njj->nij", P0, P0))
        assert (np.abs(out["P"] - P0) / scale).max() < REF_REL, case
        rejected = 0
        for k in (k for k in keys if k.startswith("weight_")):
            a, b = ref[f"{case}:{k}"], out[k]
            # the stored run (main at 0eed7fe) lost the weights of the steps whose rows moved the row buffer (a
            # stale row index, fixed since: tests/test_factor_graph.py::test_every_step_publishes_its_weights_when
            # _the_row_buffer_moves); there a weight in [0, 1] must be published now. A move leaves ≥ 32 free rows
            # (of ≥ 64) and a step adds ≤ 5: at most one such step in 6
            lost = np.isnan(a) & ~np.isnan(b)
            assert lost.sum() <= a.shape[0] // 6, (case, k)
            assert np.all((b[lost] >= 0.0) & (b[lost] <= 1.0)), (case, k)
            a = np.where(lost, b, a)
            assert np.array_equal(np.isnan(a), np.isnan(b)), (case, k)
            used = ~np.isnan(a)
            assert np.all(np.abs(b[used] - a[used]) < REF_REL), (case, k)
            rejected += int(np.sum(a[used] < 0.5))
        assert rejected >= need, (case, rejected)  # GNC rejected rows in this run


def test_window_pass_equals_isam2s_estimates(faulted, monkeypatch):
    """At every step of the faulted runs the linearisation point carried by the window pass equals iSAM2's
    (``getLinearizationPoint``) bit for bit and its smoothed attitudes equal ``calculateEstimateRot3`` to
    RETRACT_TOL (``_CHECK_GNC_WINDOW``: so the states re-read after an update that could relinearise are all those
    it relinearised), and every process factor's first linearisation taken from the
    prediction equals a fresh evaluation at iSAM2's point bit for bit (``_CHECK_CACHED_LINEARISATION``: GNC uses it
    unless the previous step's re-weighting update could relinearise); the runs exercise the re-read after a
    possible relinearisation (every state, or those whose delta reached half the threshold), the second
    (re-weighting) update and the cached linearisation."""
    monkeypatch.setattr(fge, "_CHECK_GNC_WINDOW", True)
    monkeypatch.setattr(fge, "_CHECK_CACHED_LINEARISATION", True)
    counts = {"stale": 0, "reweighted": 0, "checked": 0, "cached": 0}
    theta, window, check = (FactorGraphEstimator._gnc_theta, FactorGraphEstimator._gnc_window,
                            FactorGraphEstimator._gnc_check_window)
    predict = FactorGraphEstimator._predict

    def counted_predict(self, dt, ctrl, A_oi, g_now, n, lin):
        counts["cached"] += bool(lin)
        return predict(self, dt, ctrl, A_oi, g_now, n, lin)

    def counted_theta(self):
        counts["stale"] += bool(getattr(self, "gnc_stale_", True) or getattr(self, "gnc_refresh_", None))
        return theta(self)

    def counted_window(self):
        out = window(self)
        counts["reweighted"] += bool(out[1] or out[2])
        return out

    def counted_check(self, nw):
        counts["checked"] += 1
        return check(self, nw)

    monkeypatch.setattr(FactorGraphEstimator, "_gnc_theta", counted_theta)
    monkeypatch.setattr(FactorGraphEstimator, "_gnc_window", counted_window)
    monkeypatch.setattr(FactorGraphEstimator, "_gnc_check_window", counted_check)
    monkeypatch.setattr(FactorGraphEstimator, "_predict", counted_predict)
    steps = 0
    for tel, changes in faulted.values():
        outputs(tel, changes)
        steps += tel.n_steps
    assert counts["checked"] >= steps - 3 * 5  # every step but those without a row
    assert counts["stale"] >= 10 and counts["reweighted"] >= 10, counts
    assert counts["cached"] >= steps // 2, counts


def test_recursive_marginal_equals_isam2s_with_gnc(faulted):
    """fg-gnc's published covariance — the 6×6 recursion on the steps without a re-weighting update or a possible
    relinearisation, iSAM2's ``jointMarginalCovariance`` on the others — equals iSAM2's joint marginal at every
    step (``covariance="isam2"``) to REF_REL of sqrt(P_ii P_jj) (round-off of two eliminations of the same linear
    system; measured 2e-13), and the estimates that depend on it (through the next prediction and GNC solve)
    agree to REF_ATT_RAD (measured 1.5e-15 rad)."""
    cls, kw = FACTOR_GRAPH_CONFIGS["fg-gnc"]
    for case, (tel, changes) in faulted.items():
        a = run(tel, cls(**{**kw, **changes}), np.random.default_rng(1))
        b = run(tel, cls(**{**kw, **changes, "covariance": "isam2"}), np.random.default_rng(1))
        scale = np.sqrt(np.einsum("nii,njj->nij", b.P, b.P))
        assert (np.abs(a.P - b.P) / scale).max() < REF_REL, case
        assert np.deg2rad(attitude_error_deg(a.q_bo, b.q_bo)).max() < REF_ATT_RAD, case


def test_window_kernel_retraction_matches_gtsam():
    """``gnc_window_weights``'s ``R_lin Exp(δ)`` equals GTSAM's ``Rot3.retract`` (what ``calculateEstimate``
    returns) to RETRACT_TOL for random points and deltas up to 0.1 rad, and its residual norms and weights equal
    ``residual_norms`` + ``gnc_reweight`` on those attitudes."""
    rng = np.random.default_rng(0)
    n = 7
    R_lin = np.array([gtsam.Rot3.Expmap(rng.standard_normal(3)).matrix() for _ in range(n + 2)])
    k_lin = np.arange(n + 2, dtype=np.int64) + 10
    delta = rng.standard_normal(3 * n) * 10.0 ** rng.uniform(-8, -1, 3 * n)
    m = 2 * n
    row_k = np.repeat(k_lin[2:], 2)
    dof = np.tile([2, 3], n).astype(np.int64)
    vb = rng.standard_normal((m, 3))
    vb /= np.linalg.norm(vb, axis=1)[:, None]
    vo = rng.standard_normal((m, 3))
    vo /= np.linalg.norm(vo, axis=1)[:, None]
    Rm = np.array([gtsam.Rot3.Expmap(rng.standard_normal(3) * 0.01).matrix() for _ in range(m)])
    sig = np.full(m, 0.3)
    w = rng.uniform(0.0, 1.0, m)
    R_win, r, w_new = np.zeros((n, 3, 3)), np.zeros(m), np.zeros(m)
    n_changed = fk.gnc_window_weights(R_lin, k_lin, 2, n, delta, row_k, dof, vb, vo, Rm, sig, w, 0, m, 2.5**2,
                                      fk.GNC_GM, 0.05, R_win, r, w_new)
    for i in range(n):
        ref = gtsam.Rot3(R_lin[2 + i]).retract(delta[3 * i:3 * i + 3]).matrix()
        assert np.abs(R_win[i] - ref).max() < RETRACT_TOL, i
    r2, w2 = np.zeros(m), np.zeros(m)
    fk.residual_norms(R_win, k_lin[2:], row_k, dof, vb, vo, Rm, sig, 0, m, r2)
    assert n_changed == fk.gnc_reweight(r2, dof, w, 0, m, 2.5**2, fk.GNC_GM, 0.05, w2)
    assert np.array_equal(r, r2) and np.array_equal(w_new, w2)


@pytest.mark.parametrize("surrogate", [fk.GNC_TLS, fk.GNC_GM])
def test_step_kernel_matches_the_numpy_assembly(surrogate):
    """``gnc_step_weights`` (the step's problem assembled in the kernel, ``P⁻_θθ`` inverted by Cholesky) gives the
    weights of the former NumPy assembly (``np.linalg.inv`` + :func:`gnc_solve`) to 1e-9 on random problems with
    gross outliers (the two inverses differ by round-off, ~1e-16 relative, which moves a converged weight by far
    less); TLS weights end the same side of ½ (the same rows rejected)."""
    rng = np.random.default_rng(3)
    for trial in range(200):
        n = int(rng.integers(1, 5))
        star = bool(rng.integers(0, 2))
        A = rng.standard_normal((3, 3)) * 1e-2
        P = np.zeros((6, 6))
        P[:3, :3] = A @ A.T + np.eye(3) * 1e-6
        sig = np.zeros(5)
        sig[:n] = rng.uniform(1e-3, 1e-2, n)
        Y, H = np.zeros(11), np.zeros((11, 3))
        H[:2 * n] = rng.standard_normal((2 * n, 3))
        Y[:2 * n] = rng.standard_normal(2 * n) * np.repeat(sig[:n], 2) * np.where(rng.uniform(size=2 * n) < 0.3,
                                                                                     50.0, 1.0)
        y_star = rng.standard_normal(3) * 2e-3
        w, ok = fk.gnc_step_weights(P, Y, H, sig, n, star, y_star, (2e-3) ** 2, 2.5**2, surrogate, 1.4, 100, 0.05)
        assert ok
        rows = 2 * n + (3 if star else 0)
        Yr, Hr = np.concatenate([Y[:2 * n], y_star if star else []]), np.vstack([H[:2 * n]] + [np.eye(3)] * star)
        grp = np.concatenate([np.repeat(np.arange(n), 2), np.full(3 * star, n)]).astype(np.int64)
        dof = np.array([2.0] * n + [3.0] * star)
        sig2 = np.concatenate([sig[:n] ** 2, [(2e-3) ** 2] * star])
        Pinv = np.linalg.inv(P[:3, :3])
        w0, _, _ = fk.gnc_solve(0.5 * (Pinv + Pinv.T), Yr, Hr, grp, sig2, 2.5**2 * dof, rows, n + star, surrogate,
                                1.4, 100, 0.05)
        assert np.abs(w - w0).max() < 1e-9, trial
        if surrogate == fk.GNC_TLS:
            assert np.array_equal(w < 0.5, w0 < 0.5), trial


def test_step_rejects_a_covariance_that_is_not_positive_definite():
    """A predicted attitude covariance that is not positive definite is an error naming P, not NaN weights."""
    est = FactorGraphEstimator(loss="gnc")
    est.reset(0.0, np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.eye(6) * 1e-4)
    P = np.eye(6)
    P[0, 0] = -1.0
    est.Y_[:2] = 1e-3
    est.H_[:2] = np.eye(3)[:2]
    est.sig_[0] = 1e-3
    with pytest.raises(ValueError, match="P"):
        est._gnc_step(1, False, P, 1e-3, None)


if __name__ == "__main__":
    write_reference(Path(sys.argv[1]) if len(sys.argv) > 1 else REFERENCE)
    print(f"wrote {REFERENCE if len(sys.argv) == 1 else sys.argv[1]}")
