"""The main study end to end: on the thesis preset, a short run that contains the reflection (sunrise of the
thesis orbit); on the dispersed preset (the default), paired runs with their drawn values recorded."""

import json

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
])
def test_bad_arguments_named(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit):
        study.main([*args, "--out", str(tmp_path)])
    assert message in capsys.readouterr().err


def test_dispersed_runs_are_paired_recorded_and_judged(tmp_path):
    """The default preset: a seed is one drawn run, the same for every case and pipeline (paired), its draws are
    columns of runs.csv, the cells carry a CI and n, and the verdict tables exist."""
    out = tmp_path / "disp"
    df = study.main(["--orbits", "0.1", "--seeds", "6", "--estimators", "mekf,mekf-huber", "--anomalies",
                     "nominal,spikes_sun_fine", "--pairs", "mekf-huber:mekf", "--jobs", "1", "--no-progress",
                     "--out", str(out)])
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
