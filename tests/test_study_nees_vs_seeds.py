"""The NEES-against-M study at a small size: output files, table shape, and the effect it documents."""

import numpy as np
import pandas as pd
import pytest

from studies import nees_vs_seeds as study


def test_group_sizes_and_table_on_synthetic_nees():
    assert study.group_sizes(1) == [1]
    assert study.group_sizes(6) == [1, 2, 4]
    rng = np.random.default_rng(0)
    nees = rng.chisquare(6, size=(8, 4000))  # a consistent filter: NEES ~ χ²(6) per seed and step
    rows = pd.DataFrame(study.nees_table(nees, np.ones(4000, bool)))
    assert sorted(rows["M"].unique()) == [1, 2, 4, 8]
    assert len(rows[rows["M"] == 2]) == 4 and len(rows[rows["M"] == 8]) == 1
    # two-sided 95% band: ~95% inside at every M (4000 independent steps: σ of the fraction ≈ 0.0035)
    assert np.all(np.abs(rows["in_band"] - 0.95) < 0.015), rows
    # a common bias bᵀP⁻¹b = 3 added to every seed: the fraction falls as M grows
    biased = pd.DataFrame(study.nees_table(nees + 3.0, np.ones(4000, bool)))
    by_m = biased.groupby("M")["in_band"].mean()
    assert by_m[1] > by_m[2] > by_m[4] > by_m[8], by_m


def test_study_runs_and_writes(tmp_path):
    df = study.main(["--seeds", "2", "--duration-s", "300", "--from-s", "120", "--estimators", "mekf",
                     "--out", str(tmp_path)])
    assert (tmp_path / "nees_vs_seeds.md").exists()
    csv = pd.read_csv(tmp_path / "nees_vs_seeds.csv")
    assert len(csv) == len(df) == 2 * 3  # 2 scenarios × (M = 1: 2 groups, M = 2: 1 group)
    assert set(csv["scenario"]) == {"thesis", "matched"}
    assert csv["in_band"].between(0, 1).all() and (csv["anees"] > 0).all()


def test_bad_arguments_are_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        study.main(["--scenarios", "nope", "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as exc:  # a usage error (exit 2), before any simulation
        study.main(["--estimators", "nope", "--seeds", "1", "--out", str(tmp_path)])
    assert exc.value.code == 2 and "unknown estimators ['nope']" in capsys.readouterr().err
