"""The external telemetry format (docs/telemetry.md): validation, readers/writers, and the author adapter's mapping.

Data: the first 400 steps of the author's no-fault run (tests/data/author/) — an outside source whose every
convention the adapter must map (README there).
"""

import math

import numpy as np
import pytest

from estimators import make
from studies.author_telemetry import replay_external
from testbed.attitude import quat_to_dcm
from testbed.replay import replay
from testbed.telemetry_import import (
    from_arrays,
    from_author,
    initial_state,
    read,
    write_csv,
    write_npz,
    write_parquet,
)

N_SHORT = 400


@pytest.fixture(scope="module")
def author_short():
    with np.load("tests/data/author/author_telemetry_None.npz") as z:
        d = {k: (z[k][:N_SHORT] if z[k].ndim else z[k]) for k in z.files}
    return from_author(d)


def _minimal(n=20):
    t = np.arange(1, n + 1, dtype=float)
    v = np.tile([0.0, 0.0, 1.0], (n, 1))
    return {"t_s": t, "meas_mag": v, "valid_mag": np.ones(n), "ref_mag_o": v}, {"sigma": {"mag": 0.01}}


def test_minimal_arrays_are_filled_with_documented_defaults():
    arrays, meta = _minimal()
    tel = from_arrays(arrays, meta)
    assert tel.dt_s == 1.0
    for name in ("omega_o_ref", "r_ref_m", "A_oi_ref", "wheel_h_meas", "wheel_torque_cmd", "dipole_cmd_b", "gyro"):
        assert name in tel.meta["filled"], name
    m = tel.measurements(3)
    assert m.valid["mag"] and not m.valid["sun_fine"]
    assert m.omega_o_rad_s == 0.0 and m.orbit_radius_m == 1e15  # no orbit: no gravity gradient
    np.testing.assert_array_equal(m.A_oi, np.eye(3))  # ω_o = 0: ORC is inertial
    c = tel.controls(3)
    np.testing.assert_array_equal(c.wheel_torque_b, np.zeros(3))
    assert c.magnetic_torque_b is None


@pytest.mark.parametrize("change, field", [
    (lambda a, m: a.pop("t_s"), "t_s"),
    (lambda a, m: a.__setitem__("t_s", np.r_[1.0, 2.0, 4.0, np.arange(5, 22.0)]), "t_s"),
    (lambda a, m: a.__setitem__("meas_mag", np.zeros((20, 2))), "meas_mag"),
    (lambda a, m: a.pop("ref_mag_o"), "ref_mag_o"),
    (lambda a, m: m.__setitem__("sigma", {}), "meta['sigma']['mag']"),
    (lambda a, m: a.__setitem__("valid_mag", np.full(20, 0.5)), "valid_mag"),
    (lambda a, m: a.__setitem__("wheel_torque_cmd", np.full((20, 3), np.nan)), "wheel_torque_cmd"),
    (lambda a, m: m.__setitem__("dt_s", 2.0), "meta['dt_s']"),
    (lambda a, m: a.__setitem__("label_x", np.zeros(5)), "label_x"),
])
def test_bad_input_names_the_field(change, field):
    arrays, meta = _minimal()
    change(arrays, meta)
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        from_arrays(arrays, meta)


@pytest.mark.parametrize("suffix, writer", [(".npz", write_npz), (".csv", write_csv), (".parquet", write_parquet)])
def test_readers_round_trip_and_replay_identically(tmp_path, author_short, suffix, writer):
    path = tmp_path / f"tel{suffix}"
    writer(author_short, path)
    back = read(path)
    for name, arr in author_short.arrays.items():
        np.testing.assert_array_equal(np.asarray(back[name], dtype=float), np.asarray(arr, dtype=float), err_msg=name)
    assert back.meta["sigma"] == author_short.meta["sigma"]
    assert back.meta["initial"] == author_short.meta["initial"]
    # the same estimates from the file as from memory (a CSV at 17 significant digits is exact in float64)
    a = replay_external(author_short, make("ekf-thesis"))
    b = replay_external(back, make("ekf-thesis"))
    np.testing.assert_array_equal(a.q_bo, b.q_bo)


def test_unknown_suffix_is_refused(tmp_path):
    with pytest.raises(ValueError, match="suffix"):
        read(tmp_path / "x.h5")


def test_author_controls_are_those_of_step_k_minus_1(author_short):
    """The author's EKF model at step k used the control computed at k−1 (its README §3): the replay hands
    step k ``controls(k − 1)``, i.e. Nw_cmd[k−1] and the magnetic torque of k−1, zeros at the first step."""
    seen = []
    replay(author_short, lambda k, m, c: seen.append((c.wheel_torque_b.copy(), c.magnetic_torque_b)))
    assert np.all(seen[0][0] == 0.0) and seen[0][1] is None  # nothing commanded before the first step
    for k in (1, 57, N_SHORT - 1):
        np.testing.assert_array_equal(seen[k][0], author_short["wheel_torque_cmd"][k - 1])
        np.testing.assert_array_equal(seen[k][1], author_short["magnetic_torque_cmd_b"][k - 1])


def test_author_dipole_substitute_reproduces_the_cross_field_torque(author_short):
    # m = b × N / |b|² gives m × b = N − (N·b̂) b̂ exactly (the along-field part is what no dipole makes)
    A = quat_to_dcm(author_short["q_bo"])
    b = np.einsum("nij,nj->ni", A, author_short["mag_ref_o_T"])
    N = author_short["magnetic_torque_cmd_b"]
    bh = b / np.linalg.norm(b, axis=1)[:, None]
    perp = N - np.sum(N * bh, axis=1)[:, None] * bh
    np.testing.assert_allclose(np.cross(author_short["dipole_cmd_b"], b), perp, atol=1e-15 * np.abs(N).max() + 1e-20)
    assert any("dipole_cmd_b" in s for s in author_short.meta["substitutions"])


def test_author_validity_and_sun_heads(author_short):
    for s in ("mag", "nadir"):
        v = author_short[f"valid_{s}"]
        assert np.array_equal(v, np.any(author_short[f"meas_{s}"] != 0.0, axis=1) & v)  # zero vector = invalid
    both = author_short["valid_sun_fine"] & author_short["valid_sun_coarse"]
    assert not both.any()  # complementary half-spaces
    # the truth measurement model of the source: v_b = A(q_bo) v_o (mag noise σ = 0.01 per axis: 6σ bound)
    A = quat_to_dcm(author_short["q_bo"])
    pred = np.einsum("nij,nj->ni", A, author_short["ref_mag_o"])
    assert np.max(np.abs(author_short["meas_mag"] - pred)) < 6 * 0.01


def test_author_orc_rate_frame_matches_the_truth_kinematics(author_short):
    """A_oi_ref turns at [0, −ω_o, 0] (the rate the author's truth kinematics assume), so the truth's inertial
    attitude A_bo A_oi turns by ω_bi over a step: the rotation of one step equals ω_bi dt to the change of ω
    over the step (the truth holds ω_bo over the step; |Δω| dt ≤ 1e-5 rad here)."""
    A_bi = quat_to_dcm(author_short["q_bo"]) @ author_short["A_oi_ref"]
    R = A_bi[1:] @ np.transpose(A_bi[:-1], (0, 2, 1))
    rv = 0.5 * np.stack([R[:, 1, 2] - R[:, 2, 1], R[:, 2, 0] - R[:, 0, 2], R[:, 0, 1] - R[:, 1, 0]], axis=1)
    w = author_short["omega_bi_b"]
    dw = np.max(np.abs(np.diff(w, axis=0)))
    assert np.max(np.abs(rv - w[:-1])) < dw + 1e-9
    # and the wrong sign would be off by 2|ω|
    assert np.max(np.abs(rv + w[:-1])) > 1.5 * np.abs(w).max()


def test_initial_state_from_the_source(author_short):
    t0, q0, w0 = initial_state(author_short)
    assert t0 == 0.0 and np.array_equal(q0, [0.0, 0.0, 1.0, 0.0])
    assert math.isclose(w0[1], 0.0011079568257816503, rel_tol=0, abs_tol=0)


def test_fdir_pipeline_replays_imported_telemetry():
    """An FDIR pipeline runs on outside telemetry like on our own: the perfect oracle (detector + isolator, the
    author's reflection label; the reflected sensor is the sun sensor valid at those steps) with ``ignore`` in
    front of the MEKF, on the author's Reflection run. It excludes exactly the labelled steps, and the MEKF's
    estimation metric drops from the reflection's to within a factor of two of its nominal (None) run's: the
    exclusion removes ~5 % of one sensor's steps, which cannot double the nominal error."""
    import fdir
    from estimators import make
    from fdir.detectors import PerfectDetector
    from fdir.isolators import PerfectIsolator
    from fdir.recovery import Ignore
    from studies.author_telemetry import load
    from testbed import metrics as M

    tel = load("Reflection")
    lab = tel["label_Reflection"].astype(bool)
    tgt = np.where(lab, np.where(tel["valid_sun_fine"], "sun_fine", "sun_coarse"), "").astype(object)
    pipe = fdir.Pipeline(PerfectDetector(lab), PerfectIsolator(tgt), Ignore(), make("mekf"), reference=True)
    pipe.prepare(tel)
    h = replay_external(tel, pipe)
    fh = pipe.history()
    excluded = fh.excluded_mask("sun_fine") | fh.excluded_mask("sun_coarse")
    np.testing.assert_array_equal(excluded, lab)
    with_fdir = float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo)))
    without = float(np.mean(M.estimation_metric_deg(tel["q_bo"], replay_external(tel, make("mekf")).q_bo)))
    nominal_tel = load("None")
    nominal = float(np.mean(M.estimation_metric_deg(nominal_tel["q_bo"],
                                                    replay_external(nominal_tel, make("mekf")).q_bo)))
    assert with_fdir < without and with_fdir < 2.0 * nominal, (with_fdir, without, nominal)
