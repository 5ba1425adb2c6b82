"""Exclusion versus robust cost: controlled families, tuned on a tuning set, paired verdicts on the evaluation set.

A tiny setting (0.07 orbit: the 300 s burn-in plus ~100 s; 2 runs per set; 2 trials per family; the χ² window
gate as the only exclusion member so nothing is trained) checks the machinery, not the physics: the structure of
the tables, that tuning and evaluation runs share no seed and no geometry, that the chosen configuration is the
argmin of the stated criterion on the tuning runs and is printed, that the evaluation replays it, and that the
verdicts come from the paired statistics (no IQR rule).
"""

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from studies import _tuning as tu
from studies import exclusion_vs_robust as study

CASES = ["nominal", "bias_mag_0.05"]
FAMS = ["mekf.l2", "mekf.excl", "mekf.robust", "fg.excl", "fg.robust"]
TRIALS = 2
ARGS = ["--orbits", "0.07", "--seeds", "2", "--tuning-seeds", "2", "--tuning-trials", str(TRIALS),
        "--exclusion", "chi2w-ss", "--anomalies", ",".join(CASES), "--pipelines", ",".join(FAMS), "--no-progress",
        "--jobs", "1"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("evr")
    df = study.main([*ARGS, "--out", str(out)])
    return out, df, (out / "tables.md").read_text()


def test_tables_structure(result):
    _out, df, text = result
    assert (df["status"] == "ok").all() and len(df) == len(CASES) * 2 * len(FAMS)
    assert set(df["pipeline"]) == set(FAMS)
    header = "|  | " + " | ".join(FAMS) + " | n |"
    for title in ("### Attitude error RMS (deg), after the 300 s burn-in", "### Attitude error RMS in sunlight",
                  "### Attitude error RMS in eclipse", "### Time to recover", "### Detection: median delay",
                  "### Detection: corrected event-wise F0.5",
                  "### Detection: false alarms per hour on the fault-free (nominal) runs", "### Lock-out rate"):
        assert title in text, title
    rms = text.split("### Attitude error RMS (deg), after the 300 s burn-in")[1].split("###")[0]
    assert header in rms
    for case in CASES:
        row = next(ln for ln in rms.splitlines() if ln.startswith(f"| {case} |"))
        assert row.endswith("| 2 |")  # n stated: 2 evaluation runs per cell
    assert "n = 2 run(s) per cell" in text
    # lock-out: k/n over the anomalous runs only (nominal runs are the reference)
    lock = text.split("### Lock-out rate")[1].split("###")[0]
    assert "| bias_mag_0.05 |" in lock and "| nominal |" not in lock
    # FDIR and robust forms have detection metrics, the bare L2 form none
    anom = df[df["case"] == "bias_mag_0.05"]
    assert anom.loc[anom["pipeline"] != "mekf.l2", "f05_e"].notna().all()
    assert anom.loc[anom["pipeline"] == "mekf.l2", "f05_e"].isna().all()
    assert df["sunlit_rms_deg"].notna().any() or df["eclipse_rms_deg"].notna().any()


def test_tuning_and_evaluation_runs_are_disjoint(result):
    out, df, _ = result
    tdf = pd.read_csv(out / "tuning" / "runs.csv")
    assert set(tdf["seed"]) == {study.TUNING_SEED_OFFSET, study.TUNING_SEED_OFFSET + 1}
    assert set(df["seed"]) == {0, 1}
    assert not set(tdf["cell_key"]) & set(df["cell_key"])
    assert not set(tdf["scenario_hash"]) & set(df["scenario_hash"])
    # the geometry: no (epoch, RAAN, orbit phase) and no anomaly onset of a tuning run recurs in the evaluation
    geo = ["disp_epoch_shift_days", "disp_raan_deg", "disp_mean_anomaly_deg"]
    t_geo = set(map(tuple, tdf[geo].round(9).to_numpy()))
    e_geo = set(map(tuple, df[geo].round(9).to_numpy()))
    assert t_geo and e_geo and not t_geo & e_geo
    onset = "disp_anomaly0_bias_onset_s"
    t_on = set(tdf[tdf["case"] == "bias_mag_0.05"][onset])
    assert not t_on & set(df[df["case"] == "bias_mag_0.05"][onset])


def test_chosen_on_tuning_set_and_printed(result):
    out, df, text = result
    tdf = pd.read_csv(out / "tuning" / "runs.csv")
    tuning = pd.read_csv(out / "tuning.csv")
    # the same budget for every family
    assert tuning.groupby("family").size().to_dict() == dict.fromkeys(FAMS, TRIALS)
    chosen = pd.read_csv(out / "chosen.csv", index_col=0)
    for fam in FAMS:
        # recompute the stated criterion independently: geometric mean over cases of the median tuning RMS
        scores = {}
        for trial in tuning.loc[tuning["family"] == fam, "trial"]:
            sel = tdf[tdf["pipeline"] == trial]
            meds = [float(np.median(sel.loc[sel["case"] == c, "rms_deg"])) for c in CASES]
            scores[trial] = math.exp(np.mean(np.log(meds)))
        best = min(scores, key=scores.get)
        row = tuning[tuning["trial"] == best].iloc[0]
        assert bool(row["chosen"]) and tuning.loc[tuning["family"] == fam, "chosen"].sum() == 1
        assert row["score_deg"] == pytest.approx(scores[best], rel=1e-12)
        # printed with the table
        assert f"| {fam} | {chosen.loc[fam, 'member']} | {chosen.loc[fam, 'values']} |" in text
        assert chosen.loc[fam, "values"] in row["config"]
        # the evaluation replays exactly the chosen trial's configuration
        tparams = json.loads(tdf.loc[tdf["pipeline"] == best, "params"].iloc[0])
        eparams = json.loads(df.loc[df["pipeline"] == fam, "params"].iloc[0])
        for k in ("estimator", "detector", "isolator", "estimator_overrides", "detector_overrides"):
            assert eparams[k] == tparams[k], (fam, k)
    assert "### Tuning trials" in text


def test_paired_verdicts_not_iqr(result):
    out, _, text = result
    v = pd.read_csv(out / "verdicts.csv")
    # one comparison per (case, base estimator): best exclusion form − best robust form
    assert sorted(zip(v["row"], v["a"], v["b"], strict=True)) == sorted(
        (c, f"{b}.excl", f"{b}.robust") for c in CASES for b in ("mekf", "fg"))
    assert (v["n"] == 2).all() and (v["p_holm"] >= v["p"] - 1e-15).all()
    # n = 2 paired runs: the two-sided Wilcoxon test cannot reach p < 0.05 (smallest p = 2/2² = 0.5)
    assert v["verdict"].str.startswith("no difference detected at n = 2").all()
    assert "Holm-corrected over the 4 comparisons" in text and "Wilcoxon" in text
    assert "IQR" not in text
    assert "iqr_overlap" not in Path(study.__file__).read_text()


def test_trials_are_seeded_and_within_grid():
    a = tu.trials("fg", "both", 5, search_seed=3)
    assert a == tu.trials("fg", "both", 5, search_seed=3) and len(set(a)) == 5
    grid = tu.grid("fg", "both")
    assert set(a) <= set(grid) and len(grid) == len(set(grid))
    # budget larger than the grid: the whole grid, once
    assert sorted(map(repr, tu.trials("mekf", "l2", 50))) == sorted(map(repr, tu.grid("mekf", "l2")))
    # the members' defaults come first while the budget lasts
    first = tu.trials("fg", "robust", 3)
    assert {c.member for c in first} == {"fg-huber", "fg-cauchy", "fg-gnc"}
    assert all(c.q_scale == 1.0 and c.threshold == tu.THRESHOLDS[c.kernel][0] for c in first)
    with pytest.raises(ValueError, match="budget"):
        tu.trials("mekf", "l2", 0)


def test_learned_components_trained_on_the_dispersed_base(tmp_path, monkeypatch):
    """The rf detector + isolator are trained on the dispersed preset (drawn in the training stream by
    fdir.dataset), not on the thesis scenario of the evaluation's geometry."""
    seen = {}

    class Stop(Exception):
        pass

    def fake_train(*args, **kwargs):
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(study.fc, "train_models", fake_train)
    with pytest.raises(Stop):
        study.main(["--exclusion", "rf-rf", "--pipelines", "mekf.excl", "--out", str(tmp_path)])
    assert seen["base"] is not None and seen["base"].dispersions.enabled
    assert seen["base"].dispersions.stream == "evaluation"  # fdir.dataset._scenario redraws it in "training"
    assert list(seen["seeds"]) == [0]  # training seed 10,000 + 0


@pytest.mark.parametrize(("args", "message"), [
    (["--pipelines", "kalman9000"], "unknown pipelines"),
    (["--anomalies", "glare"], "unknown anomalies"),
    (["--exclusion", "oracle"], "unknown exclusion"),
    (["--seeds", "0"], "--seeds"),
    (["--tuning-trials", "0"], "--tuning-trials"),
    (["--orbits", "-1"], "--orbits"),
])
def test_bad_arguments_named(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit):
        study.main([*args, "--out", str(tmp_path)])
    assert message in capsys.readouterr().err
