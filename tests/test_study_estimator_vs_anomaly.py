"""The main study end to end: on the thesis preset, a short run that contains the reflection (sunrise of the
thesis orbit); on the dispersed preset (the default), paired runs with their drawn values recorded."""

import json

import numpy as np
import pandas as pd
import pytest

from studies import estimator_vs_anomaly as study

ARGS = ["--scenario", "thesis", "--orbits", "0.125", "--seeds", "2", "--start-s", "4700",
        "--estimators", "mekf,mekf-huber,fg-l2,fg-huber",
        "--anomalies", "nominal,reflection,spikes_sun_fine", "--jobs", "1", "--no-progress"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("evs")
    df = study.main([*ARGS, "--out", str(out)])
    return out, df


def test_every_cell_filled(result):
    out, df = result
    assert len(df) == 3 * 2 * 4 and (df["status"] == "ok").all()
    tab = study.table(df, "rms_deg", ["nominal", "reflection", "spikes_sun_fine"],
                      ["mekf", "mekf-huber", "fg-l2", "fg-huber"])
    assert not tab.isin(["–", "error"]).any().any()
    text = (out / "tables.md").read_text()
    assert "Attitude error RMS" in text and "fg-huber" in text and "reflection" in text
    assert (out / "figures" / "heatmap_rms.png").stat().st_size > 1000
    assert (out / "figures" / "error_reflection.png").stat().st_size > 1000
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 24
    params = json.loads(runs.loc[runs["pipeline"] == "fg-huber", "params"].iloc[0])
    assert params["loss"] == "huber"  # each row records its configuration


def test_expected_ordering_on_clear_cases(result):
    _, df = result
    med = df.groupby(["case", "pipeline"])["during_rms_deg"].median()
    rms = df.groupby(["case", "pipeline"])["rms_deg"].median()
    refl = df[df["case"] == "reflection"]
    assert (refl["active_fraction"] > 0).all()  # the short run contains the reflection
    for l2 in ("mekf", "fg-l2"):
        assert rms["reflection", l2] > 3 * rms["nominal", l2]
    for robust, l2 in (("mekf-huber", "mekf"), ("fg-huber", "fg-l2")):
        assert med["reflection", robust] < 0.2 * med["reflection", l2]
        assert rms["spikes_sun_fine", robust] < rms["spikes_sun_fine", l2]


def test_resume_does_no_rework(result, monkeypatch):
    out, df = result
    called = []
    monkeypatch.setattr(study, "evaluate", lambda *a, **k: called.append(1) or {})
    again = study.main([*ARGS, "--out", str(out)])
    assert not called
    cols = ["case", "seed", "pipeline", "rms_deg", "during_rms_deg", "anees"]
    pd.testing.assert_frame_equal(again[cols].reset_index(drop=True), df[cols].reset_index(drop=True))


@pytest.mark.parametrize(("args", "message"), [
    (["--estimators", "kalman9000"], "unknown estimators"),
    (["--anomalies", "glare"], "unknown anomalies"),
    (["--seeds", "0"], "--seeds"),
    (["--orbits", "-1"], "--orbits"),
    (["--start-s", "4700"], "--start-s"),  # the dispersed default draws the start; a fixed one would undo it
])
def test_bad_arguments_named(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit):
        study.main([*args, "--out", str(tmp_path)])
    assert message in capsys.readouterr().err


@pytest.fixture(scope="module")
def dispersed(tmp_path_factory):
    out = tmp_path_factory.mktemp("evs_disp")
    df = study.main(["--orbits", "0.1", "--seeds", "6", "--estimators", "mekf,mekf-huber", "--anomalies",
                     "nominal,spikes_sun_fine", "--pairs", "mekf-huber:mekf", "--jobs", "1", "--no-progress",
                     "--out", str(out)])
    return out, df


def test_dispersed_runs_are_paired_recorded_and_judged(dispersed):
    """The default preset: a seed is one drawn run, the same for every case and pipeline (paired), its draws are
    columns of runs.csv, the cells carry a CI and n, and the verdict tables exist."""
    out, df = dispersed
    assert (df["status"] == "ok").all() and len(df) == 2 * 6 * 2
    runs = pd.read_csv(out / "runs.csv")
    disp = [c for c in runs.columns if c.startswith("disp_")]
    assert {"disp_epoch_shift_days", "disp_raan_deg", "disp_mag_residual_x_nT", "disp_inertia_00_kg_m2"} <= set(disp)
    # six seeds, six different geometries; within a seed every case and pipeline flies the same one
    per_seed = runs.groupby("seed")["disp_raan_deg"].nunique()
    assert (per_seed == 1).all() and runs["disp_raan_deg"].nunique() == 6
    assert runs.groupby(["seed", "pipeline"])["disp_epoch_shift_days"].nunique().eq(1).all()
    text = (out / "tables.md").read_text()
    assert "n = 6 run(s) per cell" in text and "95 % CI of the median" in text
    assert "### Paired verdicts, RMS error after the burn-in: mekf-huber − mekf" in text
    assert "| nominal | mekf-huber − mekf | 6 |" in text


def _series(out, row):
    return np.load(out / "series" / f"{row['cell_key']}__{row['pipeline']}.npz")


def _recovered(t, err, end_s, threshold, hold_s):
    """Brute-force recount: some step at or after ``end_s`` from which every step of the next ``hold_s`` seconds
    (inside the run) has an error below ``threshold``."""
    for i in np.flatnonzero(t >= end_s):
        window = (t >= t[i]) & (t <= t[i] + hold_s)
        if t[i] + hold_s <= t[-1] and np.all(err[window] < threshold):
            return True
    return False


def test_reviewer_metrics_recount_from_the_series(dispersed):
    """Issue 13 item 5: sunlit / eclipse RMS, events per run, time to recover, divergence and lock-out rates and
    the share of steps with fewer than two directions, each recounted here from the saved error series (float32
    errors: relative tolerance 1e-5) or from their definition, not read back from the study."""
    out, _ = dispersed
    runs = pd.read_csv(out / "runs.csv")
    ok = runs[runs["status"] == "ok"]
    nominal = ok[ok["case"] == "nominal"].groupby("pipeline")["rms_deg"].median()
    recount: dict[tuple[str, str], list[float]] = {}
    for _, r in ok.iterrows():
        d = _series(out, r)
        t, err, ecl, active = d["t_s"], d["err_deg"].astype(float), d["eclipse"].astype(bool), d["active"]
        after = t >= study.BURN_IN_S
        for name, sel in (("sunlit_rms_deg", after & ~ecl), ("eclipse_rms_deg", after & ecl)):
            if sel.any():
                assert r[name] == pytest.approx(np.sqrt(np.mean(err[sel] ** 2)), rel=1e-5)
            else:
                assert np.isnan(r[name])
        starts = [i for i in range(len(t)) if active[i] and (i == 0 or not active[i - 1])]
        ends = [i for i in range(len(t)) if active[i] and (i == len(t) - 1 or not active[i + 1])]
        assert r["n_events"] == sum(after[s:e + 1].any() for s, e in zip(starts, ends, strict=True))
        assert 0.0 <= r["under_two_vectors_fraction"] <= 1.0
        assert r["diverged_run"] in (0.0, 1.0)
        if r["case"] == "nominal" or not active.any():
            assert np.isnan(r["locked_out"]) and np.isnan(r["time_to_recover_s"])
            continue
        # lock-out: never again 60 s below 3× the pipeline's median nominal RMS (metrics.RECOVERY_*)
        thr = 3.0 * nominal[r["pipeline"]]
        rec = _recovered(t, err, r["anomaly_end_s"], thr, 60.0)
        observed = t[-1] + 1.0 - r["anomaly_end_s"]  # dt = 1 s
        assert r["observed_after_s"] == pytest.approx(observed)
        if (not rec and observed < study.JUDGE_AFTER_S) or r["anomaly_end_s"] < study.BURN_IN_S:  # not judged
            assert np.isnan(r["locked_out"]) and np.isnan(r["time_to_recover_s"])
            continue
        assert r["locked_out"] == (0.0 if rec else 1.0)
        assert np.isinf(r["time_to_recover_s"]) == (not rec)
        if rec:
            t_rec = r["anomaly_end_s"] + r["time_to_recover_s"]
            assert r["time_to_recover_s"] >= 0.0
            assert np.all(err[(t >= t_rec) & (t <= t_rec + 60.0)] < thr)
        recount.setdefault((r["case"], r["pipeline"]), []).append(0.0 if rec else 1.0)
    # the telemetry decides the count of measured directions: the same for every estimator of a run
    assert ok.groupby("cell_key")["under_two_vectors_fraction"].nunique().eq(1).all()
    rates = pd.read_csv(out / "rates.csv")
    assert ((rates["locked_out_share"].dropna() >= 0) & (rates["locked_out_share"].dropna() <= 1)).all()
    assert ((rates["diverged_share"] >= 0) & (rates["diverged_share"] <= 1)).all()
    for (case, pipe), flags in recount.items():
        r = rates[(rates["case"] == case) & (rates["pipeline"] == pipe)].iloc[0]
        assert r["n_locked_out"] == len(flags) and r["locked_out_share"] == pytest.approx(np.mean(flags))
    div = ok.groupby(["case", "pipeline"])["diverged"].mean()
    for _, r in rates.iterrows():
        assert r["diverged_share"] == pytest.approx(div[r["case"], r["pipeline"]])
    text = (out / "tables.md").read_text()
    for title in ("Attitude error RMS in sunlight", "Attitude error RMS in eclipse", "Anomaly events per run",
                  "Time to recover (s)", "Share of steps after the burn-in with fewer than two", "Divergence rate",
                  "Attitude error RMS per anomaly event"):
        assert f"### {title}" in text
    assert recount and "### Lock-out rate" in text  # these seeds have judged runs (deterministic draws)
