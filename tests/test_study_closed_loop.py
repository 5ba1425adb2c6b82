"""Closed loop end to end: the estimate drives the controller; replay figures beside it."""

import numpy as np
import pytest

from studies import closed_loop as study

CASES = ["nominal", "reflection"]
PIPES = ["mekf", "chi2w-ss.mekf", "mekf-huber"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("cl")
    df = study.main(["--orbits", "0.125", "--seeds", "1", "--start-s", "4700", "--anomalies", ",".join(CASES),
                     "--pipelines", ",".join(PIPES), "--jobs", "1", "--no-progress", "--out", str(out)])
    return out, df


def test_every_cell_filled(result):
    out, df = result
    assert len(df) == len(CASES) * len(PIPES) and (df["status"] == "ok").all()
    for col in ("pointing_metric_mean_deg", "replay_pointing_metric_mean_deg", "estimation_metric_mean_deg",
                "replay_estimation_metric_mean_deg"):
        assert np.isfinite(df[col].astype(float)).all()
    assert (out / "figures" / "closed_vs_replay.png").stat().st_size > 1000
    assert "pointing metric" in (out / "tables.md").read_text()


def test_closed_loop_differs_from_replay_and_fdir_helps(result):
    _, df = result
    m = df.set_index(["case", "pipeline"])
    # the estimate flies the satellite: the truth differs from the reference loop's
    assert (m["pointing_metric_mean_deg"] != m["replay_pointing_metric_mean_deg"]).all()
    assert m.loc[("reflection", "chi2w-ss.mekf"), "rms_deg"] < 0.2 * m.loc[("reflection", "mekf"), "rms_deg"]
