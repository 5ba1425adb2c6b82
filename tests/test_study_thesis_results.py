"""The thesis results chapter end to end on a short run containing the reflection (small training set)."""

import pandas as pd
import pytest

from studies import thesis_results as study

CASES = ["nominal", "reflection"]
PIPES = ["ekf", "perfect-none", "perfect-ignore", "perfect-combination", "perfect-reset", "perfect-top2",
         "dt+dt", "sim90"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("thr")
    models = tmp_path_factory.getbasetemp() / "fdir_models_short"
    df = study.main(["--orbits", "0.125", "--seeds", "1", "--start-s", "4700", "--anomalies", ",".join(CASES),
                     "--pipelines", ",".join(PIPES), "--train-duration-s", "700", "--train-rows", "5000",
                     "--models-dir", str(models), "--jobs", "2", "--no-progress", "--out", str(out)])
    return out, df


def test_every_cell_filled(result):
    out, df = result
    assert len(df) == len(CASES) * len(PIPES) and (df["status"] == "ok").all()
    from studies.estimator_vs_anomaly import table

    assert not table(df, "estimation_metric_mean_deg", CASES, PIPES).isin(["–", "error"]).any().any()
    comp = pd.read_csv(out / "comparison.csv")
    assert {"thesis", "testbed", "where and why the testbed differs"} <= set(comp.columns)
    row = comp[(comp["case"] == "reflection") & (comp["pipeline"] == "perfect-ignore")].iloc[0]
    assert row["thesis"] == "1.88" and row["testbed"] != "not run"
    assert "15.94" in (out / "tables.md").read_text()


def test_recovery_ordering(result):
    _, df = result
    m = df.set_index(["case", "pipeline"])["estimation_metric_mean_deg"]
    assert m["reflection", "perfect-ignore"] < m["reflection", "ekf"]
    assert m["reflection", "perfect-none"] == pytest.approx(m["reflection", "ekf"])  # detection alone changes nothing
    assert m["reflection", "perfect-combination"] == pytest.approx(m["reflection", "perfect-ignore"])  # < 20 changes
    acc = df.set_index(["case", "pipeline"])["accuracy"]
    assert 0.8 < acc["reflection", "sim90"] < 0.97
