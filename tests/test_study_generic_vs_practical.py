"""Generic versus practical training end to end with a small training database."""

import pandas as pd
import pytest

from studies import generic_vs_practical as study

CASES = ["nominal", "reflection", "bias_mag"]
PIPES = ["mekf", "dt-10-generic", "dt-10-practical", "dt-10-both"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("gvp")
    models = tmp_path_factory.getbasetemp() / "fdir_models_short"
    df = study.main(["--orbits", "0.125", "--seeds", "1", "--start-s", "4700", "--anomalies", ",".join(CASES),
                     "--pipelines", ",".join(PIPES), "--train-duration-s", "700", "--train-rows", "5000",
                     "--models-dir", str(models), "--jobs", "2", "--no-progress", "--out", str(out)])
    return out, df


def test_every_cell_and_transfer_matrix_filled(result):
    out, df = result
    assert len(df) == len(CASES) * len(PIPES) and (df["status"] == "ok").all()
    for col in ("f05_e", "rms_deg"):
        m = pd.read_csv(out / f"transfer_{col}.csv", index_col=0)
        learned = m.loc[["dt-10-generic", "dt-10-practical", "dt-10-both"]]
        assert not learned.isin(["–"]).any().any() and learned.notna().all().all()
    text = (out / "tables.md").read_text()
    assert "Transfer matrix" in text
    # each training subset is recorded in the rows
    assert set(df.loc[df["pipeline"] != "mekf", "params"].map(lambda s: s.split('"training_set": "')[1][:4])) == {
        "gene", "prac", "both"}
