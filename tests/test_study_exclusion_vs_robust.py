"""Exclusion versus robust cost end to end on a short run containing the reflection; backends agree."""

import pandas as pd
import pytest

from studies import exclusion_vs_robust as study

CASES = ["nominal", "reflection", "bias_mag_0.05"]
PIPES = ["mekf", "chi2w-ss.mekf", "ref-perfect.mekf", "mekf-huber", "fg-huber", "chi2w-ss.fg-huber"]
ARGS = ["--orbits", "0.125", "--seeds", "2", "--start-s", "4700", "--anomalies", ",".join(CASES),
        "--pipelines", ",".join(PIPES), "--no-progress"]
TIMING = {"cpu_us_per_step", "wall_us_per_step", "wall_s", "cpu_s", "traceback"}


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("evr")
    return out, study.main([*ARGS, "--jobs", "1", "--out", str(out)])


def test_every_cell_filled(result):
    out, df = result
    assert len(df) == len(CASES) * 2 * len(PIPES) and (df["status"] == "ok").all()
    tab = study.fc.sections(df, CASES, PIPES, study.TABLES[:1])
    assert "| error" not in tab and "| reflection |" in tab
    from studies.estimator_vs_anomaly import table

    assert not table(df, "rms_deg", CASES, PIPES).isin(["–", "error"]).any().any()
    # detection metrics for both families on the anomalous cases
    det = df[(df["case"] != "nominal") & (df["pipeline"] != "mekf")]
    assert det["f05_e"].notna().all() and det["isolation_accuracy"].notna().all()
    text = (out / "tables.md").read_text()
    assert "Summary (generated)" in text and "best robust" in text and "Time to recover" in text
    summ = pd.read_csv(out / "summary.csv", index_col=0)
    assert set(summ.index) == set(CASES) and summ["exclusion vs robust"].notna().all()
    assert (out / "figures" / "heatmap_rms.png").stat().st_size > 1000


def test_both_families_reject_the_reflection(result):
    _, df = result
    med = df.groupby(["case", "pipeline"])["during_rms_deg"].median()
    for p in ("chi2w-ss.mekf", "ref-perfect.mekf", "fg-huber", "mekf-huber"):
        assert med["reflection", p] < 0.2 * med["reflection", "mekf"]


def test_backends_agree(result, tmp_path):
    """jobs 1 and jobs 2 give identical rows (every column except timings)."""
    _out, df = result
    again = study.main([*ARGS, "--jobs", "2", "--out", str(tmp_path)])
    cols = [c for c in df.columns if c not in TIMING]
    a = df[cols].sort_values(["case", "seed", "pipeline"]).reset_index(drop=True)
    b = again[cols].sort_values(["case", "seed", "pipeline"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(a, b)


@pytest.mark.parametrize(("args", "message"), [
    (["--pipelines", "kalman9000"], "unknown pipelines"),
    (["--anomalies", "glare"], "unknown anomalies"),
    (["--seeds", "0"], "--seeds"),
    (["--orbits", "-1"], "--orbits"),
])
def test_bad_arguments_named(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit):
        study.main([*args, "--out", str(tmp_path)])
    assert message in capsys.readouterr().err
