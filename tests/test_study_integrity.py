"""studies.integrity end to end on a tiny setting: every cell filled, tables and Stanford diagrams written,
usage errors before anything runs."""

import pytest

from studies import integrity as study

ARGS = ["--orbits", "0.07", "--seeds", "1", "--anomalies", "nominal,drift_sun_fine", "--pipelines",
        "mekf,ss-mekf", "--no-progress", "--jobs", "1"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("integ")
    return out, study.main([*ARGS, "--out", str(out)])


def test_every_cell_filled_and_written(result):
    out, df = result
    assert len(df) == 2 * 2 and (df["status"] == "ok").all()
    # 0.07 orbit at dt = 1 s: 397 steps, 97 after the 300 s burn-in
    assert (df["n_epochs"] == 97).all()
    for col in ("available_rate", "mi_rate", "hmi_rate", "alert_rate", "pl_median_deg"):
        assert df[col].between(0, 180).all(), col
    ss = df[df["pipeline"] == "ss-mekf"]
    assert ss["fde_n_epochs"].notna().all()
    # the solution-separation PL bounds the all-in-view solution at least as far out as its covariance PL
    cov = df[df["pipeline"] == "mekf"].set_index("case")["pl_median_deg"]
    assert (ss.set_index("case")["pl_median_deg"] >= cov).all()
    text = (out / "tables.md").read_text()
    assert "Misleading information" in text and "Clopper–Pearson" in text and "Availability" in text
    figs = sorted(p.name for p in (out / "figures").iterdir())
    assert {"stanford_mekf_nominal.png", "stanford_ss-mekf_sensor_faults.png"} <= set(figs)
    assert all((out / "figures" / f).stat().st_size > 5000 for f in figs)
    # results written run by run, one file per replay: the bank's replay carries the mekf row (studies.integrity.
    # SHARED), whose estimate is the bank's all-in-view one
    assert len(list((out / "runs").glob("*.json"))) == 2
    assert (df.loc[df["pipeline"] == "mekf", "shared_replay"] == "ss-mekf").all()
    both = df.set_index(["case", "pipeline"])["rms_deg"]
    for case in ("nominal", "drift_sun_fine"):
        assert both[(case, "mekf")] == both[(case, "ss-mekf")]


@pytest.mark.parametrize(("args", "message"), [
    (["--pipelines", "kalman9000"], "unknown pipelines"),
    (["--anomalies", "glare"], "unknown anomalies"),
    (["--p-hmi", "2"], "--p-hmi"),
    (["--alert-limit-deg", "0"], "--alert-limit-deg"),
    (["--tune-separation", "--pipelines", "mekf"], "--tune-separation"),
])
def test_usage_errors(args, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        study.main([*args, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
