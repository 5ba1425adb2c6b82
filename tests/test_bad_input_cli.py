"""Bad input at the command line, in result files, plug-in names and entry points: each probe asserts the named
error and exit status 2 (usage errors, before anything is created), or the documented recovery (corrupt result
files moved aside and recomputed, failed runs retried, a broken entry point reported while the others load).

Also the end-to-end walk-through of ``docs/plugging-in.md`` (a module outside the repository, ``--plugin``,
``--jobs 2``, the contract check), run as printed, and the proof that a changed estimator parameter recomputes.
"""

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from studies import _common as sc
from studies import estimator_vs_anomaly as eva
from studies import exclusion_vs_robust as evr
from studies import nees_vs_seeds as nvs
from studies import orbit_summary as osum
from testbed.runner import Cell, PipelineSpec, collect, run_study
from tests.study_helpers import evaluate, short_scenario, simulate_cell

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--orbits", "0.05", "--seeds", "1", "--anomalies", "nominal", "--estimators", "mekf", "--jobs", "1",
        "--no-progress"]


def usage_error(main, argv, out: Path, capsys) -> str:
    """Run a study's ``main``; assert exit status 2, a one-line message and that ``out`` was not created."""
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("usage:") and ": error: " in err[-1]
    assert not out.exists(), "a usage error must come before anything is created"
    return err[-1]


# ------------------------------------------------------------------------------------- numeric options
@pytest.mark.parametrize(("option", "value"), [
    ("--jobs", "0"), ("--jobs", "-1"), ("--jobs", "two"), ("--orbits", "inf"), ("--orbits", "nan"),
    ("--orbits", "-1"), ("--orbits", "0"), ("--seeds", "0"), ("--seeds", "1.5"), ("--start-s", "-5"),
    ("--start-s", "nan"),
])
def test_bad_number_is_a_usage_error_naming_the_option(tmp_path, capsys, option, value):
    argv = [a for a in TINY]
    if option in argv:
        i = argv.index(option)
        argv[i + 1] = value
    else:
        argv += [option, value]
    msg = usage_error(eva.main, argv, tmp_path / "out", capsys)
    assert option in msg and value in msg


# ------------------------------------------------------------------------------------- name lists
@pytest.mark.parametrize(("option", "value", "message"), [
    ("--estimators", "mekf,mekf", "named twice: mekf"),
    ("--anomalies", "nominal,bias_mag,nominal", "named twice: nominal"),
    ("--estimators", "kalman9000", "unknown estimators ['kalman9000']"),
    ("--anomalies", "glare", "unknown anomalies ['glare']"),
    ("--estimators", ",", "--estimators: empty list"),
])
def test_bad_name_list_is_a_usage_error(tmp_path, capsys, option, value, message):
    argv = [a for a in TINY]
    argv[argv.index(option) + 1] = value
    assert message in usage_error(eva.main, argv, tmp_path / "out", capsys)


def test_fdir_study_options_checked_before_training(tmp_path, capsys):
    """The FDIR studies share the checks (and train nothing before them)."""
    assert "--jobs" in usage_error(evr.main, ["--jobs", "0"], tmp_path / "a", capsys)
    assert "--train-seeds" in usage_error(evr.main, ["--train-seeds", "0"], tmp_path / "b", capsys)
    assert "named twice" in usage_error(evr.main, ["--pipelines", "mekf.l2,mekf.l2"], tmp_path / "c", capsys)
    assert "--orbits" in usage_error(evr.main, ["--orbits", "inf"], tmp_path / "d", capsys)


def test_nees_study_options(tmp_path, capsys):
    assert "named twice: mekf" in usage_error(nvs.main, ["--estimators", "mekf,mekf"], tmp_path / "a", capsys)
    assert "unknown estimators" in usage_error(nvs.main, ["--estimators", "nope"], tmp_path / "b", capsys)
    assert "--seeds" in usage_error(nvs.main, ["--seeds", "0"], tmp_path / "c", capsys)


def test_missing_and_invalid_scenario_file(tmp_path, capsys):
    missing = tmp_path / "nope.toml"
    assert f"no such file: {missing}" in usage_error(osum.main, ["--scenario", str(missing)], tmp_path / "a", capsys)
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml\n")
    assert "--scenario" in usage_error(osum.main, ["--scenario", str(bad)], tmp_path / "b", capsys)


def test_out_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(SystemExit) as exc:
        eva.main([*TINY, "--out", str(f)])
    assert exc.value.code == 2 and "is not a directory" in capsys.readouterr().err


# ------------------------------------------------------------------------------------- plug-in names
@pytest.mark.parametrize(("value", "message"), [
    ("no_such_module_xyz", "--plugin no_such_module_xyz: cannot import (ModuleNotFoundError"),
    ("a,,b", "empty module name"),
    ("my/plugin.py", "not a module name: my/plugin.py"),
    ("json,json", "module named twice: json"),
])
def test_bad_plugin_name(tmp_path, capsys, value, message):
    assert message in usage_error(eva.main, [*TINY, "--plugin", value], tmp_path / "out", capsys)


def test_plugin_that_raises_on_import_is_named(tmp_path, capsys, monkeypatch):
    (tmp_path / "explodes_plugin.py").write_text("raise RuntimeError('boom at import')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    msg = usage_error(eva.main, [*TINY, "--plugin", "explodes_plugin"], tmp_path / "out", capsys)
    assert "explodes_plugin" in msg and "RuntimeError: boom at import" in msg


def test_plugin_name_becomes_valid_with_plugin(tmp_path, capsys, monkeypatch):
    """Without ``--plugin`` the plug-in's estimator is unknown (exit 2); with it the name is accepted."""
    (tmp_path / "alias_plugin.py").write_text(
        "import estimators\nfrom estimators.mekf import MEKF\n"
        "estimators.register('alias-mekf', (MEKF, {}), replace=True)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import estimators

    argv = [a if a != "mekf" else "alias-mekf" for a in TINY]
    if "alias-mekf" not in estimators.ESTIMATORS:
        assert "unknown estimators" in usage_error(eva.main, argv, tmp_path / "a", capsys)
    df = eva.main([*argv, "--plugin", "alias_plugin", "--out", str(tmp_path / "b")])
    assert list(df["pipeline"]) == ["alias-mekf"] and (df["status"] == "ok").all()


def test_check_cli_bad_param(tmp_path):
    out = subprocess.run([sys.executable, "-m", "estimators.check", "mekf", "--param", "oops"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "--param: expected NAME=VALUE" in out.stderr
    out = subprocess.run([sys.executable, "-m", "estimators.check", "not-registered"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "not-registered: unknown estimator" in out.stderr


# ------------------------------------------------------------------------------------- entry points
def _dist(site: Path, name: str, group: str, value: str) -> None:
    d = site / f"{name}-1.0.dist-info"
    d.mkdir(parents=True)
    (d / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (d / "entry_points.txt").write_text(f"[{group}]\n{name} = {value}\n")


def test_broken_entry_point_is_reported_and_the_others_load(tmp_path):
    """One entry point naming a missing module, one raising: each a RuntimeWarning naming it and its
    distribution; a good one in the same group still registers."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "good_ep.py").write_text(
        "import estimators\nfrom estimators.mekf import MEKF\n"
        "estimators.register('ep-good', (MEKF, {}), replace=True)\n")
    (site / "bad_ep.py").write_text("def register():\n    raise RuntimeError('cannot register')\n")
    _dist(site, "good-ep", "attitude_fdir_testbed.estimators", "good_ep")
    _dist(site, "missing-ep", "attitude_fdir_testbed.estimators", "no_such_ep_module")
    _dist(site, "bad-ep", "attitude_fdir_testbed.estimators", "bad_ep:register")
    _dist(site, "det-ep", "attitude_fdir_testbed.detectors", "no_such_detector_module")
    code = ("import warnings, estimators\nwarnings.simplefilter('always')\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    ok = 'ep-good' in estimators.ESTIMATORS\n"
            "print(ok)\nfor x in w: print('W', x.message)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "True"
    warned = "\n".join(lines[1:])
    assert "missing-ep = no_such_ep_module" in warned and "distribution missing-ep" in warned
    assert "bad-ep = bad_ep:register" in warned and "RuntimeError: cannot register" in warned
    det = subprocess.run([sys.executable, "-W", "always", "-c",
                          "from fdir.registry import DETECTORS\nprint('chi2' in DETECTORS)"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert det.stdout.strip() == "True" and "no_such_detector_module" in det.stderr


# ------------------------------------------------------------------------------------- result files
def _cells(n=1):
    return [Cell("nominal", short_scenario(), s) for s in range(n)]


PIPE = [PipelineSpec("x1", {"scale": 1.0})]


@pytest.mark.parametrize("content", ["{not json", "", "[1, 2]", '{"case": "nominal"}', "\udcff"])
def test_corrupt_result_file_is_named_moved_aside_and_recomputed(tmp_path, capsys, content):
    run_study(_cells(), PIPE, simulate_cell, evaluate, tmp_path, progress=False)
    (path,) = (tmp_path / "runs").glob("*.json")
    good = json.loads(path.read_text())
    path.write_text(content, errors="surrogateescape")
    df = run_study(_cells(), PIPE, simulate_cell, evaluate, tmp_path, progress=False)
    err = capsys.readouterr().err
    assert f"corrupt result file {path}" in err and "recomputing" in err
    assert path.with_name(path.name + ".corrupt").exists()
    assert df["rms_deg"].iloc[0] == good["rms_deg"] and (df["status"] == "ok").all()


def test_failed_runs_exit_1_listed_and_retried(tmp_path):
    """A plug-in estimator that raises: exit status 1, the summary names the runs, the rows hold the traceback;
    the next run retries them, ``--keep-failed`` does not."""
    (tmp_path / "raising_plugin.py").write_text(textwrap.dedent('''
        import estimators
        from estimators.mekf import MEKF

        class RaisingMEKF(MEKF):
            def step(self, k, meas, ctrl):
                raise FloatingPointError("plug-in blew up at step %d" % k)

        estimators.register("raising-mekf", RaisingMEKF, replace=True)
        '''))
    args = ["-m", "studies.estimator_vs_anomaly", "--plugin", "raising_plugin", "--estimators", "raising-mekf",
            *TINY[:6], "--jobs", "1", "--no-progress", "--out", "out"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}

    def study(*extra):
        return subprocess.run([sys.executable, *args, *extra], cwd=tmp_path, env=env, capture_output=True,
                              text=True, timeout=600)

    first = study()
    assert first.returncode == 1, first.stderr[-2000:]
    assert "FAILED: 1 of 1 run(s) failed: nominal/seed 0/raising-mekf" in first.stderr
    (row,) = [json.loads(p.read_text()) for p in (tmp_path / "out" / "runs").glob("*.json")]
    assert row["status"] == "error" and row["failed"] is True
    assert "FloatingPointError: plug-in blew up at step 0" in row["error"] and "Traceback" in row["traceback"]
    second = study()
    assert second.returncode == 1 and "retrying 1 failed run(s)" in second.stderr
    kept = study("--keep-failed")
    assert kept.returncode == 1 and "retrying" not in kept.stderr


# ------------------------------------------------------------------------------------- changed parameter
PARAM_PLUGIN = '''
import estimators
from estimators.mekf import MEKF

estimators.register("tuned-mekf", (MEKF, {{"torque_psd_Nm2s": {psd!r}}}), replace=True)
'''


def test_changed_parameter_recomputes_and_reuse_stale_reuses(tmp_path, monkeypatch, capsys):
    """Change the parameter a plug-in registers and rerun into the same --out: the row is recomputed and holds the
    new parameter; with --reuse-stale the old row is kept (and flagged stale)."""
    monkeypatch.syspath_prepend(str(tmp_path))
    mod = tmp_path / "tuned_plugin.py"
    argv = [a if a != "mekf" else "tuned-mekf" for a in TINY] + ["--orbits", "0.1", "--plugin", "tuned_plugin", "--out",
                                                                  str(tmp_path / "out")]

    def study(psd, *extra):
        mod.write_text(PARAM_PLUGIN.format(psd=psd))
        sys.modules.pop("tuned_plugin", None)  # a new process would import the edited file afresh
        df = eva.main([*argv, *extra])
        (path,) = (tmp_path / "out" / "runs").glob("*.json")
        return df, json.loads(path.read_text()), capsys.readouterr().err

    _, row1, _ = study(1e-16)
    assert json.loads(row1["params"])["torque_psd_Nm2s"] == 1e-16
    assert json.loads(row1["params"])["class"] == "estimators.mekf.MEKF"
    _, row2, err = study(1e-14)
    assert "1 stored result(s) are stale" in err
    assert json.loads(row2["params"])["torque_psd_Nm2s"] == 1e-14 and row2["result_key"] != row1["result_key"]
    assert row2["rms_deg"] != row1["rms_deg"]  # a 100× torque PSD changes the estimate
    df3, row3, err = study(1e-12, "--reuse-stale")
    assert "reusing 1 stale result(s)" in err
    assert row3 == row2 and bool(df3["stale"].iloc[0])
    # the tables header states the run time of the rows it shows, also on a rerun that computed nothing
    head = (tmp_path / "out" / "tables.md").read_text().splitlines()[0]
    assert re.search(r"\d+ s of run time", head) and "commit" in (tmp_path / "out" / "tables.md").read_text()
    assert f"{row2['wall_s']:.0f} s of run time" in head


# ------------------------------------------------------------------------------------- docs walk-through
def _doc_section():
    text = (ROOT / "docs" / "plugging-in.md").read_text()
    section = text[text.index("## Your own module, outside the repository, end to end"):]
    section = section[:section.index("\n## ", 5)]
    module = re.search(r"```python\n(.*?)```", section, flags=re.S).group(1)
    commands = re.search(r"```sh\n(.*?)```", section, flags=re.S).group(1).strip().splitlines()
    return module, commands


def test_docs_walkthrough_runs_as_printed(tmp_path):
    """docs/plugging-in.md's out-of-tree flow: the module written into an empty folder outside the repository, the
    contract check on the class and on the name, the main study with ``--plugin`` and ``--jobs 2``."""
    module, commands = _doc_section()
    (tmp_path / "my_estimators.py").write_text(module)
    assert len(commands) == 3 and "--jobs 2" in commands[2] and "--plugin my_estimators" in commands[2]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # the installed testbed; the plug-in is only in tmp_path
    outs = []
    for cmd in commands:
        argv = cmd.split()
        assert argv[0] == "python"
        outs.append(subprocess.run([sys.executable, *argv[1:]], cwd=tmp_path, env=env, capture_output=True,
                                   text=True, timeout=900))
    for out in outs[:2]:
        assert out.returncode == 0, out.stdout + out.stderr
        assert "5 of 5 contract checks passed" in out.stdout
    assert outs[2].returncode == 0, outs[2].stderr[-3000:]
    df = pd.read_csv(tmp_path / "out" / "my_study" / "runs.csv")
    mine = df[df["pipeline"] == "slow-torque-mekf"]
    assert len(mine) == 2 and (mine["status"] == "ok").all() and mine["rms_deg"].notna().all()
    params = json.loads(mine["params"].iloc[0])
    assert params["class"] == "my_estimators.SlowTorqueMEKF" and params["disturbance_tau_s"] == 2000.0
    assert "slow-torque-mekf" in (tmp_path / "out" / "my_study" / "tables.md").read_text()


# ------------------------------------------------------------------------------------- help
def test_help_lists_the_valid_names(capsys):
    with pytest.raises(SystemExit) as exc:
        eva.main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for name in ("fg-huber", "mekf-gm", "ekf-thesis", "spikes_sun_fine", "stuck_mag", "--plugin", "--reuse-stale",
                 "--keep-failed"):
        assert name in text


def test_help_does_not_import_the_heavy_modules():
    """``--help`` answers from cheap sources: no numba, gtsam, scikit-learn, filterpy or pandas imported."""
    code = ("import sys\nfrom studies import estimator_vs_anomaly as m\ntry:\n    m.main(['--help'])\n"
            "except SystemExit:\n    pass\n"
            "print(sorted(x for x in ('numba', 'gtsam', 'sklearn', 'filterpy', 'pandas') if x in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_collect_skips_and_names_a_corrupt_file(tmp_path, capsys):
    run_study(_cells(), PIPE, simulate_cell, evaluate, tmp_path, progress=False)
    (tmp_path / "runs" / "zz_extra.json").write_text("{")
    df = collect(tmp_path)
    assert len(df) == 1 and "zz_extra.json" in capsys.readouterr().err


def test_parse_list_unit():
    assert sc.parse_list(None, ["a", "b"], "x") == ["a", "b"]
    assert sc.parse_list(" b , a ", ["a", "b"], "x") == ["b", "a"]
    with pytest.raises(sc.StudyUsageError, match="named twice: a"):
        sc.parse_list("a,a", ["a"], "x")
