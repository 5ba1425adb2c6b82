"""The replay harness (issue 16 item 3, issue 17 item 4): read-only inputs, and estimates identical to calling
``Estimator.step`` directly on the inputs the pre-change harness built (plain dicts, per-step ``@``)."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from estimators import make, run
from estimators.run import EstimateHistory, HistoryRecorder
from testbed.interfaces import DIRECTION_SENSORS, Controls, Measurements
from testbed.replay import ReplayInputs, initial_estimate, replay
from testbed.scenario import Scenario
from testbed.simulator import simulate
from testbed.telemetry import REF_OF

N_STEPS = 400  # includes the fine sun sensor's first valid steps (from 343) and the sensor switch-overs


@pytest.fixture(scope="module")
def tel():
    s = Scenario()
    return simulate(s.replace(time=dataclasses.replace(s.time, duration_s=float(N_STEPS))))


@pytest.fixture(scope="module")
def tel_star_gyro():
    s = Scenario()
    sens = dataclasses.replace(s.sensors, star_tracker=dataclasses.replace(s.sensors.star_tracker, enabled=True),
                               gyro=dataclasses.replace(s.sensors.gyro, enabled=True))
    return simulate(s.replace(sensors=sens, time=dataclasses.replace(s.time, duration_s=60.0)))


def _reference_measurements(tel, k: int) -> Measurements:
    """The pre-change ``Telemetry.measurements``: plain dicts of views into the telemetry (the reference)."""
    a = tel.arrays
    return Measurements(
        k=k, t_s=float(a["t_s"][k]), vectors_b={s: a[f"meas_{s}"][k] for s in DIRECTION_SENSORS},
        valid={s: bool(a[f"valid_{s}"][k]) for s in DIRECTION_SENSORS},
        refs_o={s: a[REF_OF[s]][k] for s in DIRECTION_SENSORS}, sigma=tel.meta["sigma"],
        mag_ref_o_T=a["mag_ref_o_T"][k], omega_o_rad_s=float(a["omega_o_ref"][k]),
        orbit_radius_m=float(a["r_ref_m"][k]), eclipse=bool(a["eclipse_ref"][k]), wheel_h_Nms=a["wheel_h_meas"][k],
        A_oi=a["A_oi_ref"][k], star_q_bi=a["star_q_bi"][k] if tel.meta.get("star_enabled") else None,
        star_valid=bool(a["star_valid"][k]), star_sigma=float(tel.meta.get("star_sigma", 0.0)),
        gyro_rad_s=a["gyro"][k] if tel.meta.get("gyro_enabled") else None)


def _reference_controls(tel, k: int) -> Controls:
    a = tel.arrays
    axes = np.asarray(tel.meta["wheel_axes_b"], dtype=float)
    return Controls(a["wheel_torque_cmd"][k] @ axes, a["dipole_cmd_b"][k], a["wheel_h_meas"][k] @ axes)


@pytest.mark.parametrize(("start", "chunk"), [(0, ReplayInputs.CHUNK), (0, 7), (5, 7), (13, 1)])
def test_inputs_equal_the_reference_bit_for_bit(tel_star_gyro, start, chunk):
    # chunk 7 and 1: every chunk boundary of the read-only copies is crossed (in order, as a replay does)
    t = tel_star_gyro
    inp = ReplayInputs(t, start=start, chunk=chunk)
    if start:
        np.testing.assert_array_equal(inp.initial_controls().dipole_b, _reference_controls(t, start - 1).dipole_b)
    for k in range(start, t.n_steps):
        m, r = inp.measurements(k), _reference_measurements(t, k)
        for f in dataclasses.fields(Measurements):
            a, b = getattr(m, f.name), getattr(r, f.name)
            if isinstance(b, dict):
                assert set(a) == set(b), f.name
                for s in b:
                    np.testing.assert_array_equal(a[s], b[s], err_msg=f"{f.name}[{s}] step {k}")
            elif b is None:
                assert a is None, f.name
            else:
                np.testing.assert_array_equal(a, b, err_msg=f"{f.name} step {k}")
        c, rc = inp.controls(k), _reference_controls(t, k)
        for f in ("wheel_torque_b", "dipole_b", "wheel_h_b"):  # the batched @ is bit-identical per row
            np.testing.assert_array_equal(getattr(c, f), getattr(rc, f), err_msg=f"{f} step {k}")


@pytest.mark.parametrize("name", ["mekf", "mekf-gm", "mekf-huber", "ekf-thesis", "fg-l2"])
def test_run_equals_direct_steps_on_the_reference_inputs(tel, name):
    """``estimators.run`` (read-only inputs, preallocated history) against a plain loop of ``step`` on the
    pre-change inputs with the pre-change stacking (``from_estimates`` of a list): identical to 1e-12
    (the same floating-point operations: equality is expected, 1e-12 leaves room for nothing but rounding)."""
    rng = np.random.default_rng(7)
    h = run(tel, make(name), rng=np.random.default_rng(7))
    q0, w0, P0 = initial_estimate(tel, rng, 5.0, 0.01)
    est = make(name, inertia_kg_m2=tel.scenario().spacecraft.inertia_kg_m2)
    est.reset(0.0, q0, w0, P0)
    ctrl = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    outs = []
    for k in range(tel.n_steps):
        outs.append(est.step(k, _reference_measurements(tel, k), ctrl))
        ctrl = _reference_controls(tel, k)
    ref = EstimateHistory.from_estimates(np.arange(tel.n_steps), tel["t_s"], outs, np.zeros(tel.n_steps))
    for f in ("q_bo", "omega_bi_b", "P"):
        np.testing.assert_allclose(getattr(h, f), getattr(ref, f), rtol=0, atol=1e-12, err_msg=f)
    for f in ("nis", "weights", "innovations", "S"):
        assert list(getattr(h, f)) == list(getattr(ref, f)), f
        for s in getattr(ref, f):
            np.testing.assert_allclose(getattr(h, f)[s], getattr(ref, f)[s], rtol=0, atol=1e-12, err_msg=f)
    assert list(h.rejected) == list(ref.rejected)
    df, dref = h.to_dataframe(), ref.to_dataframe()
    assert list(df.columns) == list(dref.columns)


def test_recorder_chunks_equal_one_stack(tel):
    """The recorder's chunked copies (chunk 7 here: many boundaries) against stacking the whole list at once."""
    est = make("mekf-huber", inertia_kg_m2=tel.scenario().spacecraft.inertia_kg_m2)
    q0, w0, P0 = initial_estimate(tel, np.random.default_rng(3), 5.0, 0.01)
    est.reset(0.0, q0, w0, P0)
    outs, _ = replay(tel, est.step)
    rec = HistoryRecorder(len(outs), chunk=7)
    for i, e in enumerate(outs):
        rec(i, e)
    h = rec.history(np.arange(len(outs)), tel["t_s"], np.zeros(len(outs)))
    np.testing.assert_array_equal(h.P, np.stack([e.P for e in outs]))
    np.testing.assert_array_equal(h.q_bo, np.stack([e.q_bo for e in outs]))
    # sun_fine first appears after step 343: its columns are NaN before, as the list stacking gave
    assert np.isnan(h.nis["sun_fine"][:343]).all() and np.isfinite(h.nis["sun_fine"]).any()
    for s in h.nis:
        for i, e in enumerate(outs):
            if s in e.nis:
                assert h.nis[s][i] == e.nis[s] and h.weights[s][i] == e.weights[s]
                np.testing.assert_array_equal(h.S[s][i], e.S[s])
            else:
                assert np.isnan(h.nis[s][i]) and np.isnan(h.innovations[s][i]).all()


class _Vandal:
    """A plug-in that tries to write into every field of its inputs (and records whether each write failed)."""

    def __init__(self) -> None:
        self.attempts = 0
        self.blocked = 0

    def _try(self, fn) -> None:
        self.attempts += 1
        try:
            fn()
        except (ValueError, TypeError, AttributeError):  # read-only array / mapping, or no mutator at all
            self.blocked += 1

    def step(self, k, meas, ctrl):
        def setitem(mapping, key, value):
            mapping[key] = value

        def delitem(mapping, key):
            del mapping[key]

        def writeable(a):
            a.flags.writeable = True

        for s in DIRECTION_SENSORS:
            self._try(lambda s=s: meas.vectors_b[s].__setitem__(0, 123.0))
            self._try(lambda s=s: meas.vectors_b[s].fill(0.0))
            self._try(lambda s=s: writeable(meas.vectors_b[s]))
            self._try(lambda s=s: setitem(meas.vectors_b, s, np.zeros(3)))
            self._try(lambda s=s: delitem(meas.vectors_b, s))
            self._try(lambda s=s: setitem(meas.valid, s, not meas.valid[s]))
            self._try(lambda s=s: meas.refs_o[s].__setitem__(slice(None), 0.0))
            self._try(lambda s=s: setitem(meas.refs_o, s, np.ones(3)))
            self._try(lambda s=s: setitem(meas.sigma, s, 0.0))
        self._try(lambda: meas.valid.clear())
        self._try(lambda: meas.sigma.update(mag=1.0))
        for arr in (meas.mag_ref_o_T, meas.wheel_h_Nms, meas.A_oi, meas.star_q_bi, meas.gyro_rad_s,
                    ctrl.wheel_torque_b, ctrl.dipole_b, ctrl.wheel_h_b):
            self._try(lambda arr=arr: np.copyto(arr, 7.0))
            self._try(lambda arr=arr: writeable(arr))
        # rebinding attributes changes this step's own object only (built per step and pipeline)
        meas.k = -1
        meas.vectors_b = {}
        ctrl.dipole_b = np.full(3, 9.0)
        return None


def test_a_plugin_cannot_change_what_the_next_pipeline_sees(tel_star_gyro):
    t = tel_star_gyro
    before = {k: v.copy() for k, v in t.arrays.items()}
    seen_before, _ = replay(t, lambda k, m, c: (m.vectors_b["mag"].copy(), m.valid["mag"], c.dipole_b.copy()))
    vandal = _Vandal()
    replay(t, vandal.step)
    assert vandal.attempts > 0 and vandal.blocked == vandal.attempts, (vandal.blocked, vandal.attempts)
    for k, v in before.items():
        np.testing.assert_array_equal(t.arrays[k], v, err_msg=k)
    seen_after, _ = replay(t, lambda k, m, c: (m.vectors_b["mag"].copy(), m.valid["mag"], c.dipole_b.copy()))
    for a, b in zip(seen_before, seen_after, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1]
        np.testing.assert_array_equal(a[2], b[2])
    # the single-step accessor gives the same read-only inputs
    m = t.measurements(3)
    with pytest.raises(ValueError):
        m.vectors_b["sun_fine"][0] = 0.0
    with pytest.raises(TypeError):
        m.valid["mag"] = False  # type: ignore[index]


def test_read_only_copy_of_a_plain_measurements(tel):
    from testbed.interfaces import read_only

    ref = _reference_measurements(tel, 5)  # views into the fixture's arrays: copied before editing
    plain = dataclasses.replace(ref, vectors_b={s: v.copy() for s, v in ref.vectors_b.items()})
    ro = read_only(plain)
    for s in DIRECTION_SENSORS:
        np.testing.assert_array_equal(ro.vectors_b[s], plain.vectors_b[s])
        with pytest.raises(ValueError):
            ro.vectors_b[s][0] = 0.0
        with pytest.raises(ValueError):
            ro.vectors_b[s].flags.writeable = True
        with pytest.raises(TypeError):
            ro.sigma[s] = 0.0  # type: ignore[index]
    ro_vec = ro.vectors_b["mag"]
    plain.vectors_b["mag"][0] += 1.0  # the copy does not follow later edits of the source (and vice versa)
    assert ro_vec[0] != plain.vectors_b["mag"][0]


# ------------------------------------------------------------------------------------------ block replay
def _stepwise(tel, est, start=0, stop=None):
    """The per-step path: ``replay`` calling ``est.step`` (fresh ``Measurements`` per step), recorded per step."""
    stop = tel.n_steps if stop is None else stop
    rec = HistoryRecorder(stop - start)
    replay(tel, est.step, start=start, stop=stop, collect=rec)
    return rec.history(np.arange(start, stop), tel["t_s"][start:stop], np.zeros(stop - start))


def _assert_same_history(h, ref):
    # tolerance 0: the block path runs the same compiled kernel (mekf_step) on the same input values in the same
    # order, so every output is the same double (NaN where a sensor was not used, in both)
    for f in ("q_bo", "omega_bi_b", "P"):
        np.testing.assert_array_equal(getattr(h, f), getattr(ref, f), err_msg=f)
    for f in ("nis", "weights", "innovations", "S", "rejected"):
        assert list(getattr(h, f)) == list(getattr(ref, f)), f
        for s in getattr(ref, f):
            np.testing.assert_array_equal(getattr(h, f)[s], getattr(ref, f)[s], err_msg=f"{f}[{s}]")
    np.testing.assert_array_equal(h.reinit, ref.reinit)


def _block_and_steps(tel, make_est, start=0, stop=None):
    from estimators.run import _fill_spacecraft, scenario_of

    q0, w0, P0 = initial_estimate(tel, np.random.default_rng(11), 5.0, 0.01, k=start)
    t0 = float(tel["t_s"][start])
    a = _fill_spacecraft(make_est(), scenario_of(tel))
    a.reset(t0, q0, w0, P0)
    stop_ = tel.n_steps if stop is None else stop
    rec = HistoryRecorder(stop_ - start)
    cpu = a.replay_batch(tel, start, stop_, rec)
    assert cpu is not None and cpu.shape == (stop_ - start,) and np.all(cpu >= 0.0)
    h = rec.history(np.arange(start, stop_), tel["t_s"][start:stop_], cpu)
    b = _fill_spacecraft(make_est(), scenario_of(tel))
    b.reset(t0, q0, w0, P0)
    ref = _stepwise(tel, b, start, stop)
    # the estimator's state after the replay is the per-step one too (a later step() continues from it)
    np.testing.assert_array_equal(a.q_, b.q_)
    np.testing.assert_array_equal(a.P_, b.P_)
    np.testing.assert_array_equal(a.g_prev_, b.g_prev_)
    assert a.t_ == b.t_ and a.n_gg_ == b.n_gg_
    return h, ref


def _mekf(**kw):
    from estimators.mekf import MEKF

    return lambda: MEKF(**kw)


@pytest.mark.parametrize(("kw", "chunk"), [({}, ReplayInputs.CHUNK), ({}, 7), ({"disturbance_tau_s": 500.0}, 13),
                                           ({"loss": "huber"}, 7), ({"loss": "cauchy"}, ReplayInputs.CHUNK)])
def test_block_replay_equals_step_by_step(tel, monkeypatch, kw, chunk):
    """``MEKF.replay_batch`` (issue 16 item 3: one compiled call per chunk, outputs into arrays) against ``step``
    on every step, across chunk boundaries (chunk 7, 13) and for the dynamics form, the Gauss–Markov 9-state
    form and the robust losses (weights recorded)."""
    monkeypatch.setattr(ReplayInputs, "CHUNK", chunk)
    from estimators.robust_mekf import RobustMEKF

    mk = (lambda: RobustMEKF(**kw)) if "loss" in kw else _mekf(**kw)
    h, ref = _block_and_steps(tel, mk)
    _assert_same_history(h, ref)
    assert "sun_fine" in h.nis  # first used at step 343: allocated mid-run in the same order as step by step
    used = np.isfinite(h.nis["mag"])
    # robust: a weight in (0, 1] wherever the sensor was used; L2: no weights (NaN)
    w = h.weights["mag"][used]
    assert (np.all((w > 0.0) & (w <= 1.0)) if "loss" in kw else np.isnan(w).all()) and used.any()


@pytest.mark.parametrize("model", ["auto", "dynamics"])
def test_block_replay_gyro_and_star_equal_step_by_step(tel_star_gyro, monkeypatch, model):
    """With a star tracker and a gyro: the gyro form (``auto``; published [δθ, δω] from [δθ, δβ]) and the
    dynamics form that ignores the gyro, the star tracker's rows included; a non-finite gyro reading and a
    zero star quaternion are rejected the same way (``rejected["gyro"]``, ``rejected["star"]``)."""
    monkeypatch.setattr(ReplayInputs, "CHUNK", 16)
    arrays = {k: v.copy() for k, v in tel_star_gyro.arrays.items()}
    arrays["gyro"][20] = [np.nan, 0.0, 0.0]
    k_star = int(np.flatnonzero(arrays["star_valid"])[5])
    arrays["star_q_bi"][k_star] = 0.0
    t = dataclasses.replace(tel_star_gyro, arrays=arrays)
    h, ref = _block_and_steps(t, _mekf(model=model))
    _assert_same_history(h, ref)
    assert "star" in h.nis and h.rejected["star"][k_star]
    assert h.rejected["gyro"][20] if model == "auto" else "gyro" not in h.rejected


def test_block_replay_of_a_step_range(tel, monkeypatch):
    """``start``/``stop`` inside the run: the first step receives the commands of step ``start − 1``."""
    monkeypatch.setattr(ReplayInputs, "CHUNK", 10)
    h, ref = _block_and_steps(tel, _mekf(), start=37, stop=301)
    _assert_same_history(h, ref)
    assert h.n_steps == 264


def test_block_replay_rejects_bad_vectors_and_raises_named_errors(tel):
    """Bad measurements are rejected as by ``step``; a bad onboard input mid-run raises ``step``'s error
    (the block stops before that step and repeats it with ``step``)."""
    arrays = {k: v.copy() for k, v in tel.arrays.items()}
    arrays["meas_mag"][40] = [1e200, 1e200, -1e200]
    arrays["meas_nadir"][41] = np.nan
    arrays["valid_nadir"][41] = True
    h, ref = _block_and_steps(dataclasses.replace(tel, arrays=arrays), _mekf())
    _assert_same_history(h, ref)
    assert h.n_rejected == {"mag": 1, "nadir": 1}
    assert tel["valid_mag"][150]
    for field, value, message in (("ref_mag_o", np.nan, "meas.refs_o['mag']"),
                                  ("mag_ref_o_T", np.nan, "meas.mag_ref_o_T"),
                                  ("r_ref_m", -1.0, "meas.orbit_radius_m"),
                                  ("dipole_cmd_b", np.inf, "ctrl.dipole_b")):
        bad = {k: v.copy() for k, v in tel.arrays.items()}
        bad[field][150] = value
        with pytest.raises(ValueError, match=re.escape(message)):
            run(dataclasses.replace(tel, arrays=bad), make("mekf"), rng=np.random.default_rng(0))


def test_subclass_with_its_own_step_replays_step_by_step(tel):
    """The adaptive MEKF changes ``step``: it declines the block path (``None``) and ``run`` uses ``step``."""
    est = make("mekf-adaptive")
    est.reset(0.0, *initial_estimate(tel, np.random.default_rng(0), 5.0, 0.01))
    assert est.replay_batch(tel, 0, tel.n_steps, HistoryRecorder(tel.n_steps)) is None
