"""The main study end to end on a short run that contains the reflection (sunrise of the thesis orbit)."""

import json

import pandas as pd
import pytest

from studies import estimator_vs_anomaly as study

ARGS = ["--orbits", "0.125", "--seeds", "2", "--start-s", "4700", "--estimators", "mekf,mekf-huber,fg-l2,fg-huber",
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
