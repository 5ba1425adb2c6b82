"""Controlled families and their tuning: the search space, the trials and the selection rule.

The exclusion-versus-robust study (:mod:`studies.exclusion_vs_robust`) puts each base estimator in four forms:

=============  =====================================================================================
form           members (``fdir.registry`` / ``estimators`` names)
=============  =====================================================================================
``l2``         the base estimator with its L2 cost (``mekf``, ``fg-l2``), no FDIR
``excl``       L2 + detect–isolate–exclude (``ignore``): the χ² window gate + solution separation
               (``chi2w-ss``), the learned random-forest detector + isolator (``rf-rf``)
``robust``     a robust cost, no FDIR: ``mekf-huber``, ``mekf-cauchy``; ``fg-huber``, ``fg-cauchy``, ``fg-gnc``
``both``       a robust cost with exclusion in front of it (every robust member × every exclusion member)
=============  =====================================================================================

A *family* is (base estimator, form). Its configurations are the product of its members and the grids
:data:`Q_SCALES` (process noise: the torque-noise PSD ``torque_psd_Nm2s`` as a multiple of the estimator's
default, both bases), :data:`GATE_ALPHA` (the χ² window gate's design false-alarm rate α; the learned detector
has no such parameter) and :data:`THRESHOLDS` (the robust kernel's threshold: Huber k, Cauchy c, the GNC
truncated-least-squares threshold; in whitened residual units per degree of freedom). Every family gets the same
budget of ``trials`` configurations (:func:`trials`): first the default configuration of each member (in a seeded
random order, while the budget lasts), then configurations drawn uniformly without replacement from the rest of
the family's grid, by a generator seeded from the search seed and the family's name. Each trial is run on every
run of the **tuning set** (its own seeds, dispersions drawn in the ``tuning`` stream) and the family's winner is
chosen by :func:`select`: the lowest geometric mean over the cases of the median RMS error over the tuning runs
(each case counts by its relative change, whatever its error level); a trial with a failed run is not eligible.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["BASES", "EXCLUSION", "FORMS", "GATE_ALPHA", "Q_SCALES", "THRESHOLDS", "Config", "grid", "select",
           "trials"]

#: Base estimators: the L2 registry name, the robust kernels (kernel -> registry name) and the name of the
#: threshold parameter of the robust forms.
BASES: dict[str, dict[str, Any]] = {
    "mekf": {"l2": "mekf", "kernels": {"huber": "mekf-huber", "cauchy": "mekf-cauchy"}, "threshold": "gamma"},
    "fg": {"l2": "fg-l2", "kernels": {"huber": "fg-huber", "cauchy": "fg-cauchy", "gnc": "fg-gnc"},
           "threshold": "threshold"},
}
FORMS = ("l2", "excl", "robust", "both")
#: Exclusion members: name -> (detector, isolator) of ``fdir.registry``; recovery ``ignore``.
EXCLUSION: dict[str, tuple[str, str]] = {"chi2w-ss": ("chi2-window", "solution-separation"), "rf-rf": ("rf", "rf")}
#: Torque-noise PSD as a multiple of the estimator's default (``estimators.mekf.TORQUE_PSD_NM2S``, sized on the
#: thesis orbit's disturbance torque); 1 is the default.
Q_SCALES = (0.3, 1.0, 3.0, 10.0)
#: Design false-alarm rate α of the χ² window gate (``fdir.detectors.Chi2Gate``; default 0.01).
GATE_ALPHA = (1e-3, 1e-2, 5e-2)
#: Robust kernel thresholds (the default first: 95 % Gaussian efficiency for Huber 1.345 and Cauchy 2.3849,
#: ``estimators.robust_mekf``; the factor graph's GNC TLS default 2.5, ``estimators.factor_graph.robust``).
THRESHOLDS: dict[str, tuple[float, ...]] = {"huber": (1.345, 1.0, 2.0, 3.0), "cauchy": (2.3849, 1.5, 3.5),
                                           "gnc": (2.5, 1.5, 4.0)}


@dataclass(frozen=True)
class Config:
    """One configuration of a family: estimator, optional exclusion and the tuned values."""

    base: str
    form: str
    member: str
    estimator: str
    detector: str | None
    isolator: str | None
    q_scale: float
    alpha: float | None
    threshold: float | None
    kernel: str | None = None

    @property
    def family(self) -> str:
        """``<base>.<form>`` (the column of the evaluation tables)."""
        return f"{self.base}.{self.form}"

    def estimator_overrides(self) -> dict[str, float]:
        """Keyword overrides of :func:`estimators.make`."""
        from estimators.mekf import TORQUE_PSD_NM2S

        out: dict[str, float] = {}
        if self.q_scale != 1.0:
            out["torque_psd_Nm2s"] = float(self.q_scale * TORQUE_PSD_NM2S)
        if self.threshold is not None:
            out[BASES[self.base]["threshold"]] = float(self.threshold)
        return out

    def detector_overrides(self) -> dict[str, float]:
        """Keyword overrides of the (model-based) detector."""
        return {} if self.alpha is None else {"false_alarm_rate": float(self.alpha)}

    def values(self) -> str:
        """The tuned values as text, e.g. ``α = 0.01, k = 1.345, Q × 1``."""
        parts = []
        if self.alpha is not None:
            parts.append(f"α = {self.alpha:g}")
        if self.threshold is not None:
            sym = {"huber": "Huber k", "cauchy": "Cauchy c", "gnc": "GNC TLS threshold"}[str(self.kernel)]
            parts.append(f"{sym} = {self.threshold:g}")
        parts.append(f"Q × {self.q_scale:g}")
        return ", ".join(parts)

    def label(self) -> str:
        """Member and values, e.g. ``chi2w-ss.fg-huber (α = 0.01, k = 1.345, Q × 1)``."""
        return f"{self.member} ({self.values()})"


def _members(base: str, form: str, exclusion: Sequence[str]) -> list[tuple[str, str, str | None, str | None,
                                                                             str | None]]:
    """(member, estimator, detector, isolator, kernel) of a family."""
    b = BASES[base]
    if form == "l2":
        return [(b["l2"], b["l2"], None, None, None)]
    if form == "excl":
        return [(f"{e}.{b['l2']}", b["l2"], *EXCLUSION[e], None) for e in exclusion]
    if form == "robust":
        return [(name, name, None, None, k) for k, name in b["kernels"].items()]
    if form == "both":
        return [(f"{e}.{name}", name, *EXCLUSION[e], k) for k, name in b["kernels"].items() for e in exclusion]
    raise ValueError(f"form: one of {FORMS}, got {form!r}")


def grid(base: str, form: str, exclusion: Sequence[str] = tuple(EXCLUSION)) -> list[Config]:
    """Every configuration of family (``base``, ``form``); each member's default first, in member order.

    Parameters
    ----------
    base : {"mekf", "fg"}
    form : {"l2", "excl", "robust", "both"}
    exclusion : sequence of str
        Exclusion members (keys of :data:`EXCLUSION`) of the ``excl`` and ``both`` forms.
    """
    if base not in BASES:
        raise ValueError(f"base: one of {sorted(BASES)}, got {base!r}")
    bad = [e for e in exclusion if e not in EXCLUSION]
    if bad or not exclusion:
        raise ValueError(f"exclusion: a non-empty subset of {sorted(EXCLUSION)}, got {list(exclusion)}")
    defaults, rest = [], []
    for member, est, det, iso, kernel in _members(base, form, exclusion):
        alphas = GATE_ALPHA if det == "chi2-window" else (None,)
        thresholds = THRESHOLDS[kernel] if kernel else (None,)
        for i_t, thr in enumerate(thresholds):
            for a in alphas:
                for q in Q_SCALES:
                    c = Config(base, form, member, est, det, iso, q, a, thr, kernel)
                    is_default = q == 1.0 and i_t == 0 and a in (None, 1e-2)
                    (defaults if is_default else rest).append(c)
    return defaults + rest


def trials(base: str, form: str, budget: int, search_seed: int = 0,
           exclusion: Sequence[str] = tuple(EXCLUSION)) -> list[Config]:
    """The family's ``budget`` trial configurations (fewer when its grid is smaller).

    The members' default configurations first (in an order drawn by the family's generator), then a uniform
    draw without replacement from the remaining grid. The generator is
    ``default_rng([search_seed, crc32("<base>.<form>")])``: the same seed gives the same trials.
    """
    if budget < 1:
        raise ValueError(f"budget: trials per family must be >= 1, got {budget}")
    g = grid(base, form, exclusion)
    n_def = len(_members(base, form, exclusion))
    rng = np.random.default_rng([int(search_seed), zlib.crc32(f"{base}.{form}".encode())])
    defaults = [g[i] for i in rng.permutation(n_def)]
    rest = g[n_def:]
    picked = defaults[:budget]
    k = min(budget - len(picked), len(rest))
    if k > 0:
        picked += [rest[i] for i in rng.choice(len(rest), size=k, replace=False)]
    return picked


def select(df: pd.DataFrame, trial_of: dict[str, Config], cases: Sequence[str]) -> pd.DataFrame:
    """Score every trial on the tuning runs and mark each family's winner.

    Parameters
    ----------
    df : DataFrame
        Tuning rows (``pipeline`` = trial name, ``case``, ``status``, ``rms_deg``).
    trial_of : dict
        Trial name -> its configuration.
    cases : sequence of str
        The tuning cases (each must have runs for a trial to be eligible).

    Returns
    -------
    DataFrame
        One row per trial: ``family``, ``trial``, ``config``, ``n_runs``, ``failed``, ``score_deg`` (geometric mean
        over the cases of the median RMS over the tuning runs; ``inf`` when not eligible), one ``median_<case>``
        column per case and ``chosen`` (True for the lowest score of each family; ties: the earlier trial).
    """
    rows = []
    for name, cfg in trial_of.items():
        sel = df[df["pipeline"] == name]
        ok = sel[sel["status"] == "ok"]
        failed = int((sel["status"] != "ok").sum())
        meds = {}
        for c in cases:
            v = ok.loc[ok["case"] == c, "rms_deg"].astype(float).to_numpy()
            meds[c] = float(np.median(v)) if v.size and np.all(np.isfinite(v)) else float("nan")
        m = np.array(list(meds.values()))
        eligible = failed == 0 and m.size and np.all(np.isfinite(m)) and np.all(m > 0)
        score = float(np.exp(np.mean(np.log(m)))) if eligible else math.inf
        rows.append({"family": cfg.family, "trial": name, "config": cfg.label(), "n_runs": int(len(ok)),
                     "failed": failed, "score_deg": score, **{f"median_{c}": meds[c] for c in cases}})
    out = pd.DataFrame(rows)
    out["chosen"] = False
    for _fam, g in out.groupby("family", sort=False):
        if np.isfinite(g["score_deg"]).any():
            out.loc[g["score_deg"].idxmin(), "chosen"] = True
    return out
