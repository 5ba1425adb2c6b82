"""The Monte-Carlo runner: caching, resume, failure isolation, identical results across backends."""

import json
import os

import numpy as np
import pandas as pd
import pytest

from testbed import runner
from testbed.runner import Cell, PipelineSpec, StudyError, collect, run_study
from tests.study_helpers import evaluate, short_scenario, simulate_cell

PIPES = [PipelineSpec("x1", {"scale": 1.0}), PipelineSpec("x2", {"scale": 2.0})]
TIMING = ("wall_s", "cpu_s", "cpu_us_per_step", "versions", "traceback")


def cells(n=3):
    s = short_scenario()
    return [Cell("nominal", s, seed) for seed in range(n)]


def comparable(df):
    cols = [c for c in df.columns if c not in TIMING and c != "stale"]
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


def _log(monkeypatch, tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    monkeypatch.setenv("TESTBED_EVAL_LOG", str(log))
    return lambda: len(list(log.iterdir()))


def test_changed_configuration_recomputes_only_that_pipeline(tmp_path, monkeypatch):
    """The result key holds the configuration hash: a changed parameter recomputes (rows hold the new one), the
    unchanged pipeline is reused; ``reuse_stale`` keeps the old row and flags it."""
    n = _log(monkeypatch, tmp_path)
    out = tmp_path / "s"
    first = run_study(cells(2), PIPES, simulate_cell, evaluate, out, progress=False)
    assert n() == 4
    changed = [PipelineSpec("x1", {"scale": 3.0}), PIPES[1]]
    kept = run_study(cells(2), changed, simulate_cell, evaluate, out, progress=False, reuse_stale=True)
    assert n() == 4 and kept[kept["pipeline"] == "x1"]["stale"].all() and not kept[kept["pipeline"] == "x2"][
        "stale"].any()
    again = run_study(cells(2), changed, simulate_cell, evaluate, out, progress=False)
    assert n() == 6  # the two x1 runs, not the x2 ones
    x1_old = first[first["pipeline"] == "x1"]["rms_deg"].to_numpy()
    x1_new = again[again["pipeline"] == "x1"]["rms_deg"].to_numpy()
    # the toy metric scales with the parameter (rtol: round-off of the RMS of 3·e versus 3·RMS of e)
    np.testing.assert_allclose(x1_new, 3.0 * x1_old, rtol=1e-12)
    assert (again[again["pipeline"] == "x1"]["params"] == '{"scale": 3.0}').all()
    assert not again["stale"].any()


def test_changed_code_recomputes(tmp_path, monkeypatch):
    """A module named in ``code`` (or as a plug-in) is part of the code fingerprint: editing it recomputes."""
    n = _log(monkeypatch, tmp_path)
    mod = tmp_path / "code_dep_mod.py"
    mod.write_text("VERSION = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "s"
    run_study(cells(1), PIPES, simulate_cell, evaluate, out, progress=False, code=["code_dep_mod"])
    run_study(cells(1), PIPES, simulate_cell, evaluate, out, progress=False, code=["code_dep_mod"])
    assert n() == 2
    mod.write_text("VERSION = 2\n")
    df = run_study(cells(1), PIPES, simulate_cell, evaluate, out, progress=False, code=["code_dep_mod"])
    assert n() == 4 and len(set(df["code_fingerprint"])) == 1


def test_code_fingerprint_covers_the_packages_and_versions():
    fp = runner.code_fingerprint()
    assert fp == runner.code_fingerprint() and len(fp) == 16
    assert runner.code_fingerprint(["testbed"]) != fp
    prov = runner.provenance()
    for k in ("gtsam", "numba", "filterpy", "scikit-learn", "numpy", "scipy", "sgp4", "ppigrf", "pandas", "python",
              "testbed", "commit", "dirty"):
        assert k in prov


def test_failed_runs_recorded_retried_unless_keep_failed(tmp_path, monkeypatch):
    n = _log(monkeypatch, tmp_path)
    out = tmp_path / "s"
    monkeypatch.setenv("TESTBED_EVAL_FAIL", "x2")
    df = run_study(cells(2), PIPES, simulate_cell, evaluate, out, progress=False)
    bad = df[df["pipeline"] == "x2"]
    assert (bad["status"] == "error").all() and bad["failed"].all()
    assert bad["traceback"].str.contains("Traceback").all() and bad["traceback"].str.contains("TESTBED_EVAL_FAIL").all()
    text = runner.failure_summary(df)
    assert text.startswith("2 of 4 run(s) failed: nominal/seed 0/x2, nominal/seed 1/x2")
    monkeypatch.delenv("TESTBED_EVAL_FAIL")
    before = n()
    run_study(cells(2), PIPES, simulate_cell, evaluate, out, progress=False, keep_failed=True)
    assert n() == before  # kept
    fixed = run_study(cells(2), PIPES, simulate_cell, evaluate, out, progress=False)
    assert n() == before + 2 and (fixed["status"] == "ok").all() and runner.failure_summary(fixed) is None


def test_rows_keep_their_run_time_and_versions(tmp_path):
    out = tmp_path / "s"
    first = run_study(cells(1), PIPES, simulate_cell, evaluate, out, progress=False)
    again = run_study(cells(1), PIPES, simulate_cell, evaluate, out, progress=False)
    assert (first["wall_s"] > 0).all() and (first["cpu_s"] > 0).all()
    pd.testing.assert_series_equal(first["wall_s"], again["wall_s"])  # a rerun does not make them 0
    v = json.loads(first["versions"].iloc[0])
    assert v == runner.provenance() and {"gtsam", "numba", "commit", "dirty"} <= set(v)


PLUGIN_SRC = "VALUE = 42.0\n"


@pytest.mark.parametrize("backend", ["loky", "dask"])
def test_plugin_modules_reach_every_worker(tmp_path, monkeypatch, backend):
    """A module outside the repository named as a plug-in is imported in every worker before its runs (loky and a
    loopback Dask LocalCluster); without it the workers fail by name."""
    folder = tmp_path / "elsewhere"
    folder.mkdir()
    (folder / "outside_plugin_mod.py").write_text(PLUGIN_SRC)
    monkeypatch.syspath_prepend(str(folder))
    pipes = [PipelineSpec("p", {"needs_module": "outside_plugin_mod"})]
    kw: dict = {"plugins": ["outside_plugin_mod"]}

    def go(out, **extra):
        if backend == "loky":
            return run_study(cells(4), pipes, simulate_cell, evaluate, out, jobs=2, progress=False, **extra)
        from dask.distributed import Client, LocalCluster

        with LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            return run_study(cells(4), pipes, simulate_cell, evaluate, out, client=client, progress=False, **extra)

    without = go(tmp_path / "without")  # first: fresh workers have never imported it
    assert (without["status"] == "error").all()
    assert without["error"].str.contains("not imported in this worker").all()
    df = go(tmp_path / "with", **kw)
    assert (df["status"] == "ok").all() and (df["rms_deg"] == 42.0).all()
    assert os.getpid() not in set(df["worker_pid"])  # computed in the workers


def test_warm_up_runs_once_in_the_parent_before_the_workers(tmp_path, capsys):
    calls = []
    run_study(cells(1), PIPES, simulate_cell, evaluate, tmp_path, progress=False, warm=lambda: calls.append(1))
    assert calls == [1] and "compiling the numba kernels once" in capsys.readouterr().err
    run_study(cells(1), PIPES, simulate_cell, evaluate, tmp_path, progress=False, warm=lambda: calls.append(1))
    assert calls == [1]  # nothing to do: no warm-up
