"""The Monte-Carlo runner: caching, resume, failure isolation, identical results across backends."""

import pandas as pd
import pytest

from testbed.runner import Cell, PipelineSpec, StudyError, collect, run_study
from tests.study_helpers import evaluate, short_scenario, simulate_cell

PIPES = [PipelineSpec("x1", {"scale": 1.0}), PipelineSpec("x2", {"scale": 2.0})]
TIMING = ("wall_s", "cpu_s", "cpu_us_per_step", "versions", "traceback")


def cells(n=3):
    s = short_scenario()
    return [Cell("nominal", s, seed) for seed in range(n)]


def comparable(df):
    cols = [c for c in df.columns if c not in TIMING]
    return df[cols].sort_values(["case", "seed", "pipeline"]).reset_index(drop=True)


def test_study_resume_and_no_rework(tmp_path, monkeypatch):
    log = tmp_path / "log"
    log.mkdir()
    monkeypatch.setenv("TESTBED_EVAL_LOG", str(log))
    out = tmp_path / "study"
    full = run_study(cells(), PIPES, simulate_cell, evaluate, out, progress=False)
    assert len(full) == 6 and (full["status"] == "ok").all()
    assert len(list(log.iterdir())) == 6
    assert len(list((out / "telemetry").glob("*.parquet"))) == 3  # simulated once per cell
    # a simulated interruption: two results never got written
    runs = sorted((out / "runs").glob("*.json"))
    for p in runs[:2]:
        p.unlink()
    mtimes = {p: p.stat().st_mtime_ns for p in runs[2:]}
    again = run_study(cells(), PIPES, simulate_cell, evaluate, out, progress=False)
    assert len(list(log.iterdir())) == 8  # only the two missing runs were redone
    assert all(p.stat().st_mtime_ns == t for p, t in mtimes.items())
    pd.testing.assert_frame_equal(comparable(again), comparable(full))
    pd.testing.assert_frame_equal(comparable(collect(out)), comparable(full))


def test_failing_pipeline_is_reported_not_fatal(tmp_path):
    pipes = [*PIPES, PipelineSpec("broken", {"fail": True})]
    df = run_study(cells(2), pipes, simulate_cell, evaluate, tmp_path, progress=False)
    bad = df[df["pipeline"] == "broken"]
    assert len(bad) == 2 and (bad["status"] == "error").all()
    assert bad["error"].str.contains("always fails").all()
    assert (df[df["pipeline"] != "broken"]["status"] == "ok").all()


def test_identical_across_backends(tmp_path):
    from dask.distributed import Client, LocalCluster

    one = run_study(cells(), PIPES, simulate_cell, evaluate, tmp_path / "j1", jobs=1, progress=False)
    two = run_study(cells(), PIPES, simulate_cell, evaluate, tmp_path / "j2", jobs=2, progress=False)
    # loopback only (DESIGN.md: tests never address anything but 127.0.0.1)
    with LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        dk = run_study(cells(), PIPES, simulate_cell, evaluate, tmp_path / "dask", client=client, progress=False)
    pd.testing.assert_frame_equal(comparable(one), comparable(two))
    pd.testing.assert_frame_equal(comparable(one), comparable(dk))
    assert (one["status"] == "ok").all()


def test_bad_arguments_named(tmp_path):
    with pytest.raises(StudyError, match="cells"):
        run_study([], PIPES, simulate_cell, evaluate, tmp_path)
    with pytest.raises(StudyError, match="pipelines"):
        run_study(cells(1), [], simulate_cell, evaluate, tmp_path)
    with pytest.raises(StudyError, match="jobs"):
        run_study(cells(1), PIPES, simulate_cell, evaluate, tmp_path, jobs=0)
    with pytest.raises(StudyError, match="unique"):
        run_study(cells(1), [PIPES[0], PIPES[0]], simulate_cell, evaluate, tmp_path)
