"""Generic versus practical training end to end on the dispersed preset, with a small training database.

Issue 13 item 4: the training runs (database and feature-fit runs) are drawn in the training stream, so none
shares a (TLE, epoch, anomaly onset) with an evaluation run. The check reads the runs themselves: the training
database's manifest (the scenario hash each simulated telemetry recorded, the onset of each run) with the scenario
TOML the study recorded for it (which must hash to the manifest's value), and the evaluation telemetry files'
own scenario TOML.
"""

import json
import re

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from studies import generic_vs_practical as study
from testbed.environment import start_time
from testbed.scenario import loads

CASES = ["nominal", "wheel_failure", "bias_mag"]  # both windowed: the anomaly occurs in every dispersed run
PIPES = ["mekf", "dt-10-generic", "dt-10-practical", "dt-10-both"]
SEEDS = 2


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("gvp")
    models = tmp_path_factory.mktemp("gvp_models")
    df = study.main(["--orbits", "0.125", "--seeds", str(SEEDS), "--anomalies", ",".join(CASES),
                     "--pipelines", ",".join(PIPES), "--train-duration-s", "700", "--train-rows", "5000",
                     "--models-dir", str(models), "--jobs", "2", "--no-progress", "--out", str(out)])
    return out, models, df


def _geometry(s):
    jd, fr = start_time(s)
    return s.orbit.tle_line1, s.orbit.tle_line2, round(jd + fr, 9)


def test_no_training_run_shares_a_geometry_with_an_evaluation_run(result):
    out, models, df = result
    # training side: the database the study trained on (its folder is named by the base scenario's hash)
    (data_dir,) = list(models.glob("dataset-*"))
    manifest = json.loads((data_dir / "manifest.json").read_text())
    recorded = pd.read_csv(out / "training_runs.csv").set_index("run_id")
    train = []
    for r in manifest["runs"]:
        s = loads(recorded.loc[r["run_id"], "scenario_toml"])
        assert s.content_hash() == r["scenario_hash"]  # the recorded scenario is the one simulated
        stored = pd.read_parquet(data_dir / r["file"], columns=["scenario_hash"])["scenario_hash"].unique()
        assert list(stored) == [r["scenario_hash"]]
        train.append((*_geometry(s), float(r["onset_s"])))
    fit = [loads(recorded.loc[f"fit{seed}", "scenario_toml"]) for seed in manifest["fit_seeds"]]
    train += [(*_geometry(s), None) for s in fit]
    assert len(train) == len(manifest["runs"]) + len(manifest["fit_seeds"]) > 40
    # evaluation side: every telemetry the study replayed, from the file's own metadata
    files = {p.name.split("-")[0]: p for p in (out / "telemetry").glob("*.parquet")}
    assert set(df["cell_key"]) <= set(files)
    evaluation = []
    for key in sorted(set(df["cell_key"])):
        meta = json.loads(pq.read_schema(files[key]).metadata[b"testbed"])
        s = loads(meta["scenario_toml"])
        onset = float(s.anomalies[0].as_dict().get("onset_s", 0.0)) if s.anomalies else None
        evaluation.append((*_geometry(s), onset))
    assert len(evaluation) == len(CASES) * SEEDS
    assert not set(train) & set(evaluation)
    # stronger: not even an orbit (TLE and start) is shared
    assert not {g[:3] for g in train} & {g[:3] for g in evaluation}
    # the study states the same
    assert f"Held-out check: 0 of the {len(train)} training runs" in (out / "tables.md").read_text()


def test_the_check_finds_a_shared_geometry():
    """``shared_geometry`` flags a training run with an evaluation run's TLE, start and onset (and only that)."""
    ev = pd.DataFrame([{"case": "bias_mag", "seed": 0, "tle_line1": "a", "tle_line2": "b", "start_jd": 2.4e6 + 0.5,
                        "onset_s": 120.0},
                       {"case": "nominal", "seed": 0, "tle_line1": "a", "tle_line2": "b", "start_jd": 2.4e6 + 0.5,
                        "onset_s": np.nan}])
    tr = pd.DataFrame([{"run_id": "same", "tle_line1": "a", "tle_line2": "b", "start_jd": 2.4e6 + 0.5,
                        "onset_s": 120.0},
                       {"run_id": "later", "tle_line1": "a", "tle_line2": "b", "start_jd": 2.4e6 + 0.5,
                        "onset_s": 121.0},
                       {"run_id": "nominal", "tle_line1": "a", "tle_line2": "b", "start_jd": 2.4e6 + 0.5,
                        "onset_s": np.nan},
                       {"run_id": "other orbit", "tle_line1": "c", "tle_line2": "b", "start_jd": 2.4e6 + 0.5,
                        "onset_s": 120.0}])
    hits = study.shared_geometry(tr, ev)
    assert sorted(zip(hits["run_id"], hits["case"], strict=True)) == [("nominal", "nominal"), ("same", "bias_mag")]
    orbit = study.shared_geometry(tr, ev, ("tle_line1", "tle_line2", "start_jd"))
    assert set(orbit["run_id"]) == {"same", "later", "nominal"}


def test_transfer_matrices_and_verdicts(result):
    out, _, df = result
    assert len(df) == len(CASES) * len(PIPES) * SEEDS and (df["status"] == "ok").all()
    ok = df[df["case"] != "nominal"]
    # with n = 2 runs per family the interval is the sample range, marked * (testbed.statistics.format_cell)
    cell = re.compile(r"^-?\d+\.\d{2} \[-?\d+\.\d{2}–-?\d+\.\d{2}\]\*$")
    for col in ("f05_e", "rms_deg"):
        m = pd.read_csv(out / f"transfer_{col}.csv", index_col=0)
        assert list(m.columns) == ["practical", "n practical", "generic", "n generic"]
        for p in ("dt-10-generic", "dt-10-practical", "dt-10-both"):
            for fam in ("practical", "generic"):
                sel = ok[(ok["pipeline"] == p) & (ok["anomaly_family"] == fam)]
                assert m.loc[p, f"n {fam}"] == sel[col].notna().sum() == SEEDS
                assert cell.match(m.loc[p, fam]), m.loc[p, fam]
                lo, hi = (float(x) for x in re.findall(r"-?\d+\.\d+", m.loc[p, fam])[1:3])
                assert lo == pytest.approx(sel[col].min(), abs=0.005) and hi == pytest.approx(sel[col].max(),
                                                                                              abs=0.005)
        v = pd.read_csv(out / f"verdicts_{col}.csv")
        # each single-family subset against "both", per test family; at n = 2 no verdict can be drawn
        assert sorted(zip(v["row"], v["a"], v["b"], strict=True)) == sorted(
            (fam, f"dt-10-{s}", "dt-10-both") for fam in ("practical", "generic") for s in ("generic", "practical"))
        assert (v["n"] == SEEDS).all() and v["verdict"].str.startswith("no difference detected at n = 2").all()
        assert (v["p_holm"] >= v["p"]).all()
    text = (out / "tables.md").read_text()
    assert "### Transfer matrix: event-wise F0.5" in text and "### Paired verdicts, attitude error RMS" in text
    assert "scenario `dispersed`" in text
    # each training subset is recorded in the rows
    assert set(df.loc[df["pipeline"] != "mekf", "params"].map(lambda s: s.split('"training_set": "')[1][:4])) == {
        "gene", "prac", "both"}


def test_a_fixed_start_is_refused_on_the_dispersed_preset(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        study.main(["--start-s", "4700", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2 and "--start-s" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
