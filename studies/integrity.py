"""The integrity study: protection levels, misleading information and Stanford diagrams per estimator and case.

``python -m studies.integrity [--scenario dispersed|thesis|FILE] [--orbits X] [--seeds N] [--epochs N]
[--pipelines a,b,…] [--anomalies a,b,…] [--alert-limit-deg AL] [--p-hmi P] [--p-fa P] [--p-fault P]
[--separation-tuning tuned|none] [--no-shared-replays] [--tune-separation [--tuning-seeds N]] [--jobs J]
[--plugin module,…] [--reuse-stale] [--keep-failed] [--out DIR]``

Every pipeline replays identical dispersed telemetry (one run per case and seed, :func:`studies._common.
build_cells`) from the same seeded initial error, and bounds its attitude error angle by a protection level
(fdir/integrity.py, docs/integrity.md):

* ``mekf``, ``fg-l2`` — covariance PL of the L2 estimator, ``sqrt(λ_max(P) χ²₃⁻¹(1 − P_HMI))``;
* ``mekf-huber``, ``fg-gnc`` — the same formula on the robust estimator's reweighted covariance (the alert is the
  lock-out monitor's re-initialisation);
* ``ss-mekf``, ``ss-mekf-huber`` — the solution-separation bank (all-in-view + one sub-filter per excluded
  sensor, exact cross-covariance) around the L2 and the Huber MEKF: PL_ss and the separation alert. Each row
  also scores the *exclusion* output (``fde_*`` columns): after an alert the bank publishes the sub-solution of
  the hypothesis with the largest normalised separation, bounded by its own covariance PL. The banks' sub-filter
  torque noise and separation inflation per hypothesis are :data:`SEPARATION_TUNED`, chosen on nominal runs of the
  *tuning* stream (``--tune-separation``, :func:`tune_separation`);
* ``ss-fg-l2`` — the factor graph's marginal-based solution separation over its 20 s window
  (:class:`fdir.window_separation.WindowSeparation`: one Gauss–Newton step per excluded sensor from the window's
  linear system; PL_ss and the separation alert; no exclusion output).

Every covariance carries the sensors' calibration uncertainty and the Earth's albedo on the coarse sun sensor
(:func:`fdir.integrity.systematic_of`). One bank replay also gives the rows of the pipelines it serves
(:data:`SHARED`: its all-in-view member is ``mekf``, and it is the companion MEKF of the covariance-PL pipelines).

Per run (after the 300 s burn-in): availability (PL < AL), misleading information (error > PL) and hazardous
misleading information (error > AL while PL < AL and no alert) counts and rates per epoch, the alert rate, the
time to alert after a fault's onset and whether the alert came before the error exceeded AL. Tables: pooled
counts over the runs with their Clopper–Pearson 95 % interval (rare events: a median over runs says nothing),
medians [95 % CI] of the per-run PL and availability, paired verdicts. Figures (``OUT/figures``): one Stanford
diagram (2-D histogram of error against PL, log colour, AL lines, MI/HMI regions labelled) per pipeline and
anomaly family. ``--epochs N`` sets one-orbit runs and enough seeds that every case holds N epochs after the
burn-in (1e6: 180 runs per case). Results are written run by run (``OUT/runs``), a failed run is listed at the
end and the exit status is 1.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from studies import _common as sc
from studies._common import BURN_IN_S, CASES, build_cells, simulate_cell, table, to_markdown

if TYPE_CHECKING:
    import pandas as pd

    from testbed.runner import Cell, PipelineSpec
    from testbed.telemetry import Telemetry

#: pipeline name -> (base estimator, solution separation?)
PIPELINES: dict[str, tuple[str, bool]] = {
    "mekf": ("mekf", False),
    "mekf-huber": ("mekf-huber", False),
    "fg-l2": ("fg-l2", False),
    "fg-huber": ("fg-huber", False),
    "fg-gnc": ("fg-gnc", False),
    "ss-mekf": ("mekf", True),
    "ss-mekf-huber": ("mekf-huber", True),
    # the factor graph's window: marginal-based sub-solutions (fdir.window_separation), no exclusion output
    "ss-fg-l2": ("fg-l2", True),
}
DEFAULT_PIPELINES = ("mekf", "mekf-huber", "fg-l2", "fg-gnc", "ss-mekf", "ss-mekf-huber", "ss-fg-l2")
#: nominal, single-sensor faults (a bias and a stuck magnetometer, a drifting and a spiking fine sun sensor) and
#: the practical anomalies (studies._common.CASES)
DEFAULT_CASES = ("nominal", "bias_mag", "stuck_mag", "drift_sun_fine", "spikes_sun_fine", "reflection",
                 "moon_horizon", "panel_dipole")
FAMILIES = {"nominal": ("nominal",),
            "sensor faults": ("bias_mag", "stuck_mag", "drift_sun_fine", "spikes_sun_fine", "noise_x5_nadir",
                              "dropout_sun_fine"),
            "practical": ("reflection", "moon_horizon", "panel_dipole", "wheel_failure")}
BANK_SENSORS = ("mag", "nadir", "sun_fine", "sun_coarse")
DEFAULT_SCENARIO = "dispersed"
#: The default size (measured: docs/integrity.md "Cost"): 4 runs per case of 0.2 orbit.
DEFAULT_SEEDS = 4
DEFAULT_ORBITS = 0.2
STEPS_PER_ORBIT = 5670  # the thesis orbit (≈ 94.5 min) at dt = 1 s


def budget_of(params: dict[str, Any]) -> Any:
    from fdir.integrity import IntegrityBudget

    return IntegrityBudget(p_hmi=params["p_hmi"], p_fa=params["p_fa"], p_fault=params["p_fault"],
                           alert_limit_deg=params["alert_limit_deg"])


#: the MEKF whose linearised sensitivity gives the systematic-error covariance of a covariance-PL pipeline (the
#: factor graphs' own gains are not exposed: the MEKF with the same cost stands in, docs/integrity.md)
COMPANION = {"mekf": "mekf", "mekf-huber": "mekf-huber", "fg-l2": "mekf", "fg-huber": "mekf-huber",
             "fg-gnc": "mekf-huber"}


#: c (1/rad) of the systematic part's second-order residual bound c·r² (fdir.integrity.SolutionSeparationBank
#: ``second_order_per_rad``), used by every bank and companion of the study. The oracles measure c ≈ 0.44 (albedo)
#: and ≈ 1.9 (misalignment), but c = 2 made the separation monitor worse on nominal and fault runs
#: (docs/integrity.md "second-order floor"), so the study uses the first-order model (0).
SECOND_ORDER_PER_RAD = 0.0

#: Replays that give several pipelines' rows (docs/integrity.md "Cost"): bank -> the pipelines it also serves.
#: The bank's all-in-view member is the L2 MEKF itself (same estimator, initial error and measurements), so
#: ``ss-mekf`` publishes the ``mekf`` pipeline's estimate and covariance PL (``pl_cov_rad``); and the companion MEKF
#: of a covariance-PL pipeline (:data:`COMPANION`) *is* the bank's all-in-view member (a bank strips the monitor,
#: as it does for its own members), so those pipelines take the systematic part from the bank and run only their own
#: estimator. Only pipelines whose companion is the bank's base are listed.
SHARED: dict[str, tuple[str, ...]] = {"ss-mekf": ("mekf", "fg-l2"),
                                      "ss-mekf-huber": ("mekf-huber", "fg-huber", "fg-gnc")}
#: the guest whose estimate is the bank's all-in-view estimate itself (no replay of its own)
ALL_IN_VIEW = {"ss-mekf": "mekf"}


#: The separation monitor's tuning per bank pipeline and excluded sensor: the sub-filter's torque-noise PSD as a
#: multiple of the base estimator's (``torque_scale``: a sub-filter coasting on the dynamics about one vector
#: needs more process noise to stay consistent) and the σ inflation of the separation that still remains needed
#: (``inflation``). Chosen on nominal runs of the *tuning* stream (dispersions drawn in ``stream = "tuning"``,
#: seeds TUNING_SEED_OFFSET + i: no geometry shared with the evaluation runs) by :func:`tune_separation`;
#: regenerate with ``python -m studies.integrity --tune-separation`` (docs/integrity.md "False alerts").
#: A bank or sensor not listed, or ``--separation-tuning none``: scale 1, inflation 1.
SEPARATION_TUNED: dict[str, dict[str, dict[str, float]]] = {
    # python -m studies.integrity --tune-separation --pipelines ss-mekf (and ss-mekf-huber) --orbits 0.2:
    # 8 tuning runs of 0.2 orbit (seeds 1000…1007, tuning stream), P_fa = 1e-3, scales (1, 10, 100),
    # SECOND_ORDER_PER_RAD = 0
    "ss-mekf": {"mag": {"torque_scale": 1.0, "inflation": 7.22}, "nadir": {"torque_scale": 1.0, "inflation": 2.61},
                "sun_fine": {"torque_scale": 10.0, "inflation": 1.0},
                "sun_coarse": {"torque_scale": 1.0, "inflation": 1.01}},
    "ss-mekf-huber": {"mag": {"torque_scale": 1.0, "inflation": 2.29},
                      "nadir": {"torque_scale": 1.0, "inflation": 1.0},
                      "sun_fine": {"torque_scale": 1.0, "inflation": 1.22},
                      "sun_coarse": {"torque_scale": 1.0, "inflation": 1.0}},
}
#: the grid of sub-filter torque-noise scales the tuning searches
SUB_TORQUE_SCALES = (1.0, 10.0, 100.0)
#: the tuning set: seeds TUNING_SEED_OFFSET + 0 … TUNING_SEEDS − 1 in the ``tuning`` stream, DEFAULT_ORBITS long
TUNING_SEED_OFFSET = 1000
TUNING_SEEDS = 8


def _torque_psd(estimator: str) -> float:
    import estimators

    return float(estimators.make(estimator).get_params()["torque_psd_Nm2s"])


def separation_config(pipeline: str, mode: str = "tuned",
                      table: dict[str, dict[str, dict[str, float]]] | None = None) -> dict[str, Any]:
    """The bank's ``inflation`` and ``sub_params`` (:class:`fdir.integrity.SolutionSeparationBank`) from
    :data:`SEPARATION_TUNED` (or ``table``) for ``mode = "tuned"``; none (``{}``, ``{}``) for ``"none"``."""
    if mode not in ("tuned", "none"):
        raise ValueError(f"separation_config.mode: 'tuned' or 'none', got {mode!r}")
    tab = (SEPARATION_TUNED if table is None else table).get(pipeline, {}) if mode == "tuned" else {}
    psd = _torque_psd(PIPELINES[pipeline][0]) if tab else 0.0
    return {"inflation": {s: float(v.get("inflation", 1.0)) for s, v in tab.items()},
            "sub_params": {s: {"torque_psd_Nm2s": psd * float(v["torque_scale"])} for s, v in tab.items()
                           if float(v.get("torque_scale", 1.0)) != 1.0}}


def inflation_from_statistics(q: dict[str, np.ndarray], p_fa: float, n: int | None = None) -> dict[str, float]:
    """The smallest σ inflation per hypothesis whose test meets its share of the false-alert budget on the given
    fault-free epochs: ``sⱼ = max(1, sqrt(Q_{1 − P_fa/n}(qⱼ) / g))`` with ``g = χ²₃⁻¹(1 − P_fa/n)`` the gate and
    ``Q`` the empirical quantile (``method = "higher"``: an observed value), so that at most a share P_fa/n of the
    epochs has ``qⱼ/sⱼ² > g`` (the inflation divides qⱼ by sⱼ²). Rounded up to 0.01.

    Parameters
    ----------
    q : dict of str to ndarray (N,)
        The separation statistic of each hypothesis (uninflated) on the fault-free epochs.
    p_fa : float
        The false-alert budget per epoch, split over the ``n`` hypotheses.
    n : int or None
        The bank's number of hypotheses (``None``: ``len(q)``).
    """
    from fdir.integrity import separation_gate

    n = len(q) if n is None else int(n)
    gate = separation_gate(p_fa, n)
    out = {}
    for s, x in q.items():
        x = np.asarray(x, float)
        if x.size == 0 or not np.all(np.isfinite(x)):
            raise ValueError(f"inflation_from_statistics.q[{s!r}]: need finite statistics, got {x.size} epochs")
        Q = float(np.quantile(x, 1.0 - p_fa / n, method="higher"))
        out[s] = max(1.0, math.ceil(100.0 * math.sqrt(Q / gate)) / 100.0)
    return out


def tuning_cells(base: Any, seeds: int = TUNING_SEEDS, orbits: float = DEFAULT_ORBITS) -> list[Cell]:
    """Nominal cells of the tuning set: dispersions drawn in the ``tuning`` stream, seeds offset by
    :data:`TUNING_SEED_OFFSET` (DESIGN.md "Version 2": run sets split by generator stream)."""
    import dataclasses

    if base.dispersions is None or not base.dispersions.enabled:
        raise ValueError("tuning_cells.base: the tuning set needs a dispersed scenario (a [dispersions] table)")
    tbase = base.replace(dispersions=dataclasses.replace(base.dispersions, stream="tuning"))
    return build_cells(["nominal"], seeds, orbits, base=tbase, seed_offset=TUNING_SEED_OFFSET)


def tune_separation(cells: list[Cell], banks: tuple[str, ...], budget: Any, systematic: dict[str, dict[str, float]],
                    scales: tuple[float, ...] = SUB_TORQUE_SCALES) -> tuple[dict[str, Any], pd.DataFrame]:
    """Choose each bank's sub-filter torque scale and residual inflation per hypothesis on nominal ``cells`` (the
    tuning set, :func:`tuning_cells`).

    For every scale of ``scales`` each bank is replayed with all its sub-filters at that scale and no inflation
    (a hypothesis's statistic qⱼ, bound Tⱼ and PL term depend on the all-in-view filter and sub-filter j only);
    per hypothesis the inflation sⱼ that meets P_fa/n on the tuning epochs is :func:`inflation_from_statistics`,
    and its PL term becomes ``sⱼ Tⱼ + (PLⱼ − Tⱼ)`` (the inflation scales Tⱼ). The chosen scale is the one of the
    lowest median PL term over the tuning epochs (the tightest protection at the false-alert budget; ties: the
    smaller scale). Returns ``({bank: {sensor: {"torque_scale", "inflation"}}}, every trial's row)``.
    """
    import pandas as pd

    rec: dict[tuple[str, float], dict[str, dict[str, list[np.ndarray]]]] = {}
    for cell in cells:
        if cell.case != "nominal":
            raise ValueError(f"tune_separation.cells: fault-free (nominal) runs only, got {cell.case!r}")
        tel = simulate_cell(cell)
        mask = tel["t_s"] >= BURN_IN_S
        for b in banks:
            psd = _torque_psd(PIPELINES[b][0])
            for sc_ in scales:
                cfg = {"inflation": {}, "sub_params": {s: {"torque_psd_Nm2s": psd * sc_} for s in BANK_SENSORS}
                       if sc_ != 1.0 else {}}
                o = _replay(tel, b, budget, systematic, np.random.default_rng([cell.seed, 0x5EED]), cfg)
                r = rec.setdefault((b, sc_), {s: {"q": [], "T": [], "pl": []} for s in BANK_SENSORS})
                for s in BANK_SENSORS:
                    for k, key in (("q", "q"), ("T", "T"), ("pl", "plj")):
                        r[s][k].append(o[f"{key}_{s}"][mask])
    rows, chosen = [], {}
    for (b, sc_), r in rec.items():
        infl = inflation_from_statistics({s: np.concatenate(v["q"]) for s, v in r.items()}, budget.p_fa)
        for s, v in r.items():
            T, pl = np.concatenate(v["T"]), np.concatenate(v["pl"])
            term = np.median(infl[s] * T + (pl - T))
            rows.append({"pipeline": b, "sensor": s, "torque_scale": sc_, "inflation": infl[s],
                         "median_pl_term_deg": float(np.degrees(term)), "epochs": int(T.size)})
    df = pd.DataFrame(rows)
    for (b, s), g in df.groupby(["pipeline", "sensor"], sort=False):
        g = g.sort_values("torque_scale")
        best = g.loc[g["median_pl_term_deg"].idxmin()]
        chosen.setdefault(b, {})[s] = {"torque_scale": float(best["torque_scale"]),
                                       "inflation": float(best["inflation"])}
    df["chosen"] = [chosen[r.pipeline][r.sensor]["torque_scale"] == r.torque_scale for r in df.itertuples()]
    return chosen, df


def replay_groups(pipes: list[str]) -> list[tuple[str, tuple[str, ...]]]:
    """``[(host, guests)]``: every pipeline of ``pipes`` exactly once, the guests of :data:`SHARED` with their bank
    when both are requested; the others alone (``guests = ()``)."""
    groups, taken = [], set()
    for host, gs in SHARED.items():
        if host in pipes:
            g = tuple(x for x in gs if x in pipes)
            groups.append((host, g))
            taken |= {host, *g}
    groups += [(p, ()) for p in pipes if p not in taken]
    return groups


def _replay(tel: Telemetry, name: str, budget: Any, systematic: dict[str, dict[str, float]],
            rng: np.random.Generator, separation: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Replay one pipeline (:func:`_replay_group` alone)."""
    return _replay_group(tel, name, (), budget, systematic, rng, separation)[name]


def _replay_group(tel: Telemetry, name: str, guests: tuple[str, ...], budget: Any,
                  systematic: dict[str, dict[str, float]], rng: np.random.Generator,
                  separation: dict[str, Any] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Replay pipeline ``name`` (and, for a bank, its ``guests``: :data:`SHARED`) in one pass; per pipeline and
    step the published attitude, PL and alert (for a bank also the separation statistics ``q_<sensor>`` and the
    exclusion output: after the first alert, the sub-solution of the hypothesis with the largest separation
    statistic, bounded by its own covariance PL). ``separation``: the bank's ``inflation`` and ``sub_params``
    (:func:`separation_config`; ``None``: none)."""
    import estimators
    from estimators.run import scenario_of
    from fdir.integrity import SolutionSeparationBank, albedo_head_of, covariance_pl
    from testbed.replay import initial_estimate, replay

    base, is_bank = PIPELINES[name]
    if guests and (not is_bank or any(g not in SHARED.get(name, ()) for g in guests)):
        raise ValueError(f"_replay_group.guests: {name!r} can serve {SHARED.get(name, ())}, got {guests}")
    scen = scenario_of(tel)
    inertia = scen.spacecraft.onboard_inertia_kg_m2 or scen.spacecraft.inertia_kg_m2
    init = scen.initial
    q0, w0, P0 = initial_estimate(tel, rng, init.estimate_attitude_error_deg, init.estimate_rate_error_deg_s)
    # the coarse sensor's head and the albedo grid are design data (the drawn albedo value is not read)
    head = albedo_head_of(scen) if any("albedo" in k for k in (systematic or {}).values()) else None
    t0 = float(tel["t_s"][0])
    n = tel.n_steps

    def series() -> dict[str, np.ndarray]:
        return {"q": np.empty((n, 4)), "pl": np.empty(n), "alert": np.zeros(n, bool)}

    def own(est_name: str) -> Any:
        est = estimators.make(est_name)
        if est.get_params().get("inertia_kg_m2", 0) is None:
            est.set_params(inertia_kg_m2=inertia)
        est.reset(t0, q0, w0, P0)
        return est

    def covariance_row(o: dict[str, np.ndarray], k: int, e: Any, S: Any) -> None:
        P = e.P[:3, :3] if S is None else e.P[:3, :3] + S
        o["q"][k], o["pl"][k] = e.q_bo, float(covariance_pl(P, budget.p_hmi))
        mon = e.extra.get("monitor") if isinstance(e.extra, dict) else None
        o["alert"][k] = bool(mon.get("reinit", False)) if isinstance(mon, dict) else False

    outs = {name: series()}
    if is_bank and base.startswith("fg"):
        from fdir.window_separation import WindowSeparation

        ws = WindowSeparation(estimators.make(base), sensors=BANK_SENSORS, budget=budget, inertia_kg_m2=inertia,
                              systematic=systematic or None, albedo_head=head)
        ws.reset(t0, q0, w0, P0)
        out = outs[name]
        out.update({f"q_{s}": np.empty(n) for s in BANK_SENSORS})

        def step(k: int, meas: Any, ctrl: Any) -> None:
            e = ws.step(k, meas, ctrl)
            x = e.extra
            out["q"][k], out["pl"][k], out["alert"][k] = e.q_bo, x["pl_ss_rad"], x["ss_alert"]
            for s in BANK_SENSORS:
                out[f"q_{s}"][k] = x[f"ss_q_{s}"]
    elif is_bank:
        bank = SolutionSeparationBank(estimators.make(base), sensors=BANK_SENSORS, budget=budget,
                                      inertia_kg_m2=inertia, systematic=systematic or None, albedo_head=head,
                                      second_order_per_rad=SECOND_ORDER_PER_RAD,
                                      inflation=dict((separation or {}).get("inflation") or {}),
                                      sub_params=dict((separation or {}).get("sub_params") or {}) or None)
        bank.reset(t0, q0, w0, P0)
        out = outs[name]
        out.update({"q_fde": np.empty((n, 4)), "pl_fde": np.empty(n), "excluded": np.full(n, -1),
                    **{f"{v}_{s}": np.empty(n) for s in BANK_SENSORS for v in ("q", "T", "plj")}})
        gest = {g: (None if ALL_IN_VIEW.get(name) == g else own(PIPELINES[g][0])) for g in guests}
        outs.update({g: series() for g in guests})
        excluded = -1  # once a hypothesis is excluded, its sub-solution is published from then on

        def step(k: int, meas: Any, ctrl: Any) -> None:
            nonlocal excluded
            e = bank.step(k, meas, ctrl)
            x = e.extra
            out["q"][k], out["pl"][k], out["alert"][k] = e.q_bo, x["pl_ss_rad"], x["ss_alert"]
            for s in BANK_SENSORS:
                out[f"q_{s}"][k], out[f"T_{s}"][k] = x[f"ss_q_{s}"], x[f"ss_bound_{s}_rad"]
                out[f"plj_{s}"][k] = x[f"ss_pl_{s}_rad"]
            if excluded < 0 and x["ss_alert"]:
                excluded = int(np.argmax([x[f"ss_q_{s}"] for s in BANK_SENSORS]))
            if excluded < 0:
                out["q_fde"][k], out["pl_fde"][k] = e.q_bo, x["pl_ss_rad"]
            else:
                out["q_fde"][k] = bank.subs_[excluded].q_
                out["pl_fde"][k] = float(covariance_pl(bank.P_int_[excluded + 1], budget.p_hmi))
            out["excluded"][k] = excluded
            if gest:
                S0 = bank.systematic_covariances()[0][:3, :3] if bank.sys_ else None
                for g, est in gest.items():
                    o = outs[g]
                    if est is None:  # the bank's all-in-view member is this pipeline
                        o["q"][k], o["pl"][k], o["alert"][k] = e.q_bo, x["pl_cov_rad"], False
                    else:
                        covariance_row(o, k, est.step(k, meas, ctrl), S0)
    else:
        est = own(base)
        comp = None
        if systematic:
            comp = SolutionSeparationBank(estimators.make(COMPANION[base]), sensors=(), budget=budget,
                                          inertia_kg_m2=inertia, systematic=systematic, albedo_head=head,
                                          second_order_per_rad=SECOND_ORDER_PER_RAD)
            comp.reset(t0, q0, w0, P0)

        def step(k: int, meas: Any, ctrl: Any) -> None:
            e = est.step(k, meas, ctrl)
            S = None
            if comp is not None:
                comp.step(k, meas, ctrl)
                S = comp.systematic_covariances()[0][:3, :3]
            covariance_row(outs[name], k, e, S)

    replay(tel, step)
    return outs


def _scores(err: np.ndarray, pl: np.ndarray, alert: np.ndarray, al: float, mask: np.ndarray, t: np.ndarray,
            onset_s: float | None, prefix: str = "") -> dict[str, Any]:
    from fdir.integrity import integrity_state

    st = integrity_state(err, pl, alert, al)
    n = int(mask.sum())
    row: dict[str, Any] = {f"{prefix}n_epochs": n}
    for key in ("available", "mi", "hmi"):
        k = int(st[key][mask].sum())
        row[f"{prefix}{key}_count"] = k
        row[f"{prefix}{key}_rate"] = k / n if n else float("nan")
    row[f"{prefix}alert_count"] = int(alert[mask].sum())
    row[f"{prefix}alert_rate"] = float(alert[mask].mean()) if n else float("nan")
    row[f"{prefix}pl_median_deg"] = float(np.degrees(np.median(pl[mask]))) if n else float("nan")
    if onset_s is not None:
        after = mask & (t >= onset_s)
        ia = np.flatnonzero(after & alert)
        ie = np.flatnonzero(after & (err > al))
        row[f"{prefix}time_to_alert_s"] = float(t[ia[0]] - onset_s) if ia.size else float("nan")
        row[f"{prefix}over_al_s"] = float(t[ie[0]] - onset_s) if ie.size else float("nan")
        # protected: the error never exceeds AL after the onset, or an alert comes no later than it does
        row[f"{prefix}alert_before_al"] = bool(ie.size == 0 or (ia.size and ia[0] <= ie[0]))
        row[f"{prefix}reaches_al"] = bool(ie.size)
    return row


def evaluate(cell: Cell, pipeline: PipelineSpec, tel: Telemetry, series_dir: Path | None = None) -> dict[str, Any]:
    """Replay one pipeline on one telemetry and score its integrity (one result row). A bank that serves other
    pipelines (``pipeline.params["guests"]``, :data:`SHARED`) scores them from the same replay: their rows are in
    ``row["guest_rows"]`` (:func:`explode_guests` makes them rows of their own)."""
    from testbed.metrics import attitude_error_deg

    budget = budget_of(pipeline.params)
    al = math.radians(budget.alert_limit_deg)
    rng = np.random.default_rng([cell.seed, 0x5EED])  # the same initial error for every pipeline of the cell
    t = tel["t_s"]
    mask = t >= BURN_IN_S
    win = sc.window(cell)
    onset = win[0] if win is not None else None
    guests = tuple(pipeline.params.get("guests") or ())
    outs = _replay_group(tel, pipeline.name, guests, budget, pipeline.params.get("systematic") or {}, rng,
                         {k: pipeline.params.get(k) for k in ("inflation", "sub_params")})
    labels = [tel[f"label_{n}"] for n in tel.label_names]
    active = np.any(labels, axis=0) if labels else np.zeros(len(t), bool)
    rows = {}
    for name, o in outs.items():
        err = np.radians(attitude_error_deg(tel["q_bo"], o["q"]))
        pl, alert = o["pl"], o["alert"]
        row = _scores(err, pl, alert, al, mask, t, onset)
        row.update({f"during_{k}": v for k, v in _scores(err, pl, alert, al, mask & active, t, None).items()
                    if k.endswith(("_count", "n_epochs"))})
        row["rms_deg"] = float(np.degrees(np.sqrt(np.mean(err[mask] ** 2)))) if mask.any() else float("nan")
        if "q_fde" in o:  # (a bank with an exclusion output: the MEKF banks)
            err_f = np.radians(attitude_error_deg(tel["q_bo"], o["q_fde"]))
            # the exclusion output's alert: only until it excludes (afterwards it publishes a fault-free solution)
            row.update(_scores(err_f, o["pl_fde"], o["alert"] & (o["excluded"] < 0), al, mask, t, onset, "fde_"))
            ex = o["excluded"][mask]
            row["fde_excluded"] = BANK_SENSORS[int(ex[-1])] if ex.size and ex[-1] >= 0 else ""
        if PIPELINES[name][1]:
            for s in BANK_SENSORS:  # the separation statistics' upper tail (the inflation tuning reads them)
                qs = o[f"q_{s}"][mask]
                row[f"q_max_{s}"] = float(qs.max()) if qs.size else float("nan")
        if series_dir is not None:
            series_dir.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(series_dir / f"{cell.key}__{name}.npz", err_deg=np.degrees(err).astype(np.float32),
                                pl_deg=np.degrees(pl).astype(np.float32), alert=alert, mask=mask, active=active)
        rows[name] = row
    row = rows.pop(pipeline.name)
    if guests:
        row["guest_rows"] = rows
    return row


#: the columns of a result row that belong to the cell and the run, not to one pipeline's scores (a guest row
#: of a shared replay takes these from its bank's row; :func:`testbed.runner.run_study`)
RUN_COLUMNS = ("case", "seed", "cell_key", "scenario_hash", "config_hash", "code_fingerprint", "result_key",
               "versions", "status", "failed", "error", "traceback", "wall_s", "cpu_s", "stale")


def explode_guests(df: pd.DataFrame, params: dict[str, dict[str, Any]]) -> pd.DataFrame:
    """One row per pipeline: the guest rows a shared replay carried (``guest_rows``) become rows of their own,
    with the cell's and the run's columns (:data:`RUN_COLUMNS`, ``disp_*``), their own ``params``, and the
    replay's wall and CPU time split equally over the pipelines it served (column ``shared_replay``: the bank
    whose replay gave the row). A failed shared replay gives a failed row for each of its guests."""
    import json

    import pandas as pd

    if df.empty or "params" not in df.columns:
        return df
    out = []
    for _, r in df.iterrows():
        row = r.to_dict()
        g = row.pop("guest_rows", None)
        g = json.loads(g) if isinstance(g, str) else g
        try:
            names = list(json.loads(str(row["params"])).get("guests") or {})
        except (TypeError, ValueError):
            names = []
        if not names:
            out.append(row)
            continue
        share = len(names) + 1
        for k in ("wall_s", "cpu_s"):
            if k in row and row[k] == row[k]:
                row[k] = row[k] / share
        row["shared_replay"] = row["pipeline"]
        out.append(row)
        run = {k: v for k, v in row.items() if k in RUN_COLUMNS or k.startswith("disp_") or k == "shared_replay"}
        for name in names:
            metrics = g.get(name, {}) if isinstance(g, dict) else {}
            out.append({**run, **metrics, "pipeline": name,
                        "params": json.dumps(params.get(name, {}), sort_keys=True, default=str)})
    return pd.DataFrame(out)


class _Evaluate:
    """Picklable evaluate bound to the study's output folder (writes the error and PL series)."""

    def __init__(self, series_dir: Path) -> None:
        self.series_dir = series_dir

    def __call__(self, cell: Cell, pipeline: PipelineSpec, tel: Telemetry) -> dict[str, Any]:
        return evaluate(cell, pipeline, tel, self.series_dir)


# ---------------------------------------------------------------------------------------------- tables
def pooled(df: pd.DataFrame, count: str, n_col: str, cases: list[str], pipes: list[str]) -> pd.DataFrame:
    """Case × pipeline table of a rare-event rate pooled over the runs: ``k/N (rate) [Clopper–Pearson 95 %]``."""
    import pandas as pd

    from fdir.integrity import rate_ci

    ok = df[df["status"] == "ok"]
    out = pd.DataFrame(index=cases, columns=pipes, dtype=object)
    for c in cases:
        for p in pipes:
            sel = ok[(ok["case"] == c) & (ok["pipeline"] == p)]
            if sel.empty or count not in sel:
                out.loc[c, p] = "–"
                continue
            k, n = int(sel[count].sum()), int(sel[n_col].sum())
            lo, hi = rate_ci(k, n)
            out.loc[c, p] = f"{k}/{n} [{lo:.1e}, {hi:.1e}]"
    return out


MEDIAN_TABLES = [
    ("available_rate", "Availability (share of epochs with PL < AL), median [95 % CI] over runs", 3),
    ("pl_median_deg", "Protection level (deg), median over the run; median [95 % CI] over runs", 2),
    ("rms_deg", "Attitude error RMS (deg), after the burn-in", 2),
    ("time_to_alert_s", "Time from the fault's onset to the first alert (s)", 0),
    ("fde_available_rate", "Exclusion output: availability, median [95 % CI] over runs", 3),
]
POOLED_TABLES = [
    ("mi_count", "n_epochs", "Misleading information (error > PL): epochs k/N pooled over runs [Clopper–Pearson 95 %]"),
    ("hmi_count", "n_epochs", "Hazardous misleading information (error > AL, PL < AL, no alert): k/N [CP 95 %]"),
    ("alert_count", "n_epochs", "Alerts (separation test or lock-out monitor): epochs k/N [CP 95 %]; on nominal "
                                "runs the false-alert rate"),
    ("fde_mi_count", "fde_n_epochs", "Exclusion output: misleading information k/N [CP 95 %]"),
    ("fde_hmi_count", "fde_n_epochs", "Exclusion output: hazardous misleading information k/N [CP 95 %]"),
]


def markdown_tables(df: pd.DataFrame, cases: list[str], pipes: list[str], header: str) -> str:
    parts = [header]
    for count, n_col, title in POOLED_TABLES:
        if count in df.columns:
            use = [p for p in pipes if count in df and df.loc[df["pipeline"] == p, count].notna().any()]
            parts.append(f"\n### {title}\n\n" + to_markdown(pooled(df, count, n_col, cases, use)))
    for col, title, digits in MEDIAN_TABLES:
        if col in df.columns and df[col].notna().any():
            use = [p for p in pipes if df.loc[df["pipeline"] == p, col].notna().any()]
            parts.append(f"\n### {title}\n\n" + to_markdown(table(df, col, cases, use, digits)))
    if "alert_before_al" in df.columns:
        parts.append("\n### Runs protected after a fault's onset (alert no later than the error first exceeds AL, "
                     "or it never does), k/n\n\n" + to_markdown(
                         sc.rate_table(df, "alert_before_al", cases, pipes, drop_empty=False)))
        parts.append("\n### Runs whose error exceeds AL after the onset, k/n\n\n"
                     + to_markdown(sc.rate_table(df, "reaches_al", cases, pipes, drop_empty=False)))
    parts.append(sc.paired_section(df, "pl_median_deg", cases, [("ss-mekf", "mekf"), ("fg-l2", "mekf"),
                                                                ("mekf-huber", "mekf"), ("fg-gnc", "fg-l2"),
                                                                ("ss-fg-l2", "ss-mekf")],
                                   "Paired verdicts, median protection level: A − B"))
    errors = df[df["status"] != "ok"]
    if not errors.empty:
        parts.append("\n### Failed runs\n\n" + to_markdown(errors[["case", "seed", "pipeline", "error"]], index=False))
    return "\n".join(parts) + "\n"


# ---------------------------------------------------------------------------------------------- figures
def stanford(err_deg: np.ndarray, pl_deg: np.ndarray, al_deg: float, title: str, path: Path) -> None:
    """Stanford diagram: 2-D histogram of the error (x) against the PL (y), log axes and log colour, the AL lines
    and the regions (nominal, MI, HMI, unavailable) labelled with their epoch counts."""
    from matplotlib.colors import LogNorm

    from studies.plotting import FLOOR_DEG, plt

    e = np.clip(np.asarray(err_deg, float), FLOOR_DEG, 180.0)
    p = np.clip(np.nan_to_num(np.asarray(pl_deg, float), nan=180.0, posinf=180.0), FLOOR_DEG, 180.0)
    edges = np.logspace(math.log10(FLOOR_DEG), math.log10(180.0), 121)
    fig, ax = plt.subplots(figsize=(7.0, 6.0))
    H, xe, ye = np.histogram2d(e, p, bins=[edges, edges])
    if H.max() > 0:
        m = ax.pcolormesh(xe, ye, np.ma.masked_equal(H.T, 0), norm=LogNorm(vmin=1, vmax=H.max()), cmap="viridis")
        fig.colorbar(m, ax=ax, label="epochs per bin")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.plot(edges, edges, "k-", lw=0.8)
    ax.axvline(al_deg, color="r", lw=1.0)
    ax.axhline(al_deg, color="r", lw=1.0)
    mi = e > p
    avail = p < al_deg
    hmi = (e > al_deg) & avail
    counts = {"nominal operation": int((~mi & avail).sum()), "MI": int((mi & ~hmi & avail).sum()),
              "HMI": int(hmi.sum()), "unavailable": int((~avail & ~mi).sum()),
              "unavailable MI": int((~avail & mi).sum())}
    lo, hi = FLOOR_DEG, 180.0
    g = math.sqrt
    pos = {"nominal operation": (g(lo * al_deg) / 3, g(al_deg * lo) * 3),
           "MI": (g(al_deg * lo) * 2, g(lo * al_deg) / 8),
           "HMI": (g(al_deg * hi), g(lo * al_deg)), "unavailable": (g(lo * al_deg), g(al_deg * hi) * 2),
           "unavailable MI": (g(al_deg * hi) * 1.5, g(al_deg * hi))}
    for k, (x, y) in pos.items():
        ax.text(x, y, f"{k}\n{counts[k]}", ha="center", va="center", fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.7, "lw": 0})
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_xlabel("attitude error (deg)")
    ax.set_ylabel("protection level (deg)")
    ax.set_title(title + f"\nAL = {al_deg:g}°, {len(e)} epochs", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figures(df: pd.DataFrame, cases: list[str], pipes: list[str], out: Path, al_deg: float) -> list[Path]:
    """One Stanford diagram per pipeline and anomaly family (from the saved series, after the burn-in)."""
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    ok = df[df["status"] == "ok"]
    made = []
    for fam, members in FAMILIES.items():
        fam_cases = [c for c in cases if c in members]
        if not fam_cases:
            continue
        for p in pipes:
            sel = ok[(ok["pipeline"] == p) & ok["case"].isin(fam_cases)]
            e, pl = [], []
            for key in sel["cell_key"]:
                f = out / "series" / f"{key}__{p}.npz"
                if f.exists():
                    d = np.load(f)
                    e.append(d["err_deg"][d["mask"]])
                    pl.append(d["pl_deg"][d["mask"]])
            if not e:
                continue
            path = fig_dir / f"stanford_{p}_{fam.replace(' ', '_')}.png"
            stanford(np.concatenate(e), np.concatenate(pl), al_deg,
                     f"{p}, {fam} ({', '.join(fam_cases)}), {len(e)} runs", path)
            made.append(path)
    return made


# ---------------------------------------------------------------------------------------------- main
def parser() -> argparse.ArgumentParser:
    """The command line (built without importing any estimator module, so ``--help`` is immediate)."""
    ap = argparse.ArgumentParser(description="Attitude integrity: PL, MI/HMI and Stanford diagrams per pipeline.")
    sc.add_size_args(ap, DEFAULT_SEEDS, DEFAULT_ORBITS)
    ap.add_argument("--epochs", type=sc.positive_float, default=None,
                    help="one-orbit runs, enough seeds that every case holds this many epochs after the burn-in "
                         "(1e6: 180 runs per case); overrides --orbits/--seeds")
    sc.add_scenario_arg(ap, DEFAULT_SCENARIO)
    sc.add_runner_args(ap)
    ap.add_argument("--pipelines", default=None,
                    help="comma-separated (default: " + ",".join(DEFAULT_PIPELINES) + "); one or more of: "
                         + ", ".join(PIPELINES))
    ap.add_argument("--anomalies", default=None,
                    help="comma-separated case names (default: " + ",".join(DEFAULT_CASES) + "); "
                         + sc.names_help(list(CASES), plugins=False))
    ap.add_argument("--alert-limit-deg", type=sc.positive_float, default=5.0, help="alert limit AL (deg; default 5)")
    ap.add_argument("--p-hmi", type=sc.positive_float, default=1e-5, help="integrity risk per epoch (default 1e-5)")
    ap.add_argument("--p-fa", type=sc.positive_float, default=1e-3, help="false-alert budget per epoch (default 1e-3)")
    ap.add_argument("--p-fault", type=sc.positive_float, default=1e-3,
                    help="a-priori fault probability per sensor and epoch (default 1e-3)")
    ap.add_argument("--no-systematic", action="store_true",
                    help="leave the sensors' calibration uncertainty (the [dispersions] σ of misalignment, bias, "
                         "residual field) out of the protection levels (default: in)")
    ap.add_argument("--separation-tuning", choices=("tuned", "none"), default="tuned",
                    help="the banks' sub-filter torque noise and separation inflation per excluded sensor: 'tuned' "
                         "(SEPARATION_TUNED, chosen on the tuning stream: docs/integrity.md) or 'none'")
    ap.add_argument("--tune-separation", action="store_true",
                    help="choose the banks' sub-filter torque scale and inflation on the tuning set (nominal runs "
                         "of --orbits in the tuning stream, --tuning-seeds of them) and print them (for "
                         "SEPARATION_TUNED); no study")
    ap.add_argument("--tuning-seeds", type=int, default=TUNING_SEEDS,
                    help=f"runs in the tuning set of --tune-separation (default {TUNING_SEEDS})")
    ap.add_argument("--no-shared-replays", action="store_true",
                    help="replay every pipeline on its own (default: a bank's replay also gives the rows of the "
                         "pipelines in SHARED)")
    ap.add_argument("--out", type=Path, default=Path("out/integrity"))
    return ap


def main(argv: list[str] | None = None) -> pd.DataFrame:
    ap = parser()
    args = ap.parse_args(argv)
    seeds, orbits = sc.sizes(args, DEFAULT_SEEDS, DEFAULT_ORBITS)
    if args.epochs is not None:
        orbits = 1.0
        seeds = max(1, math.ceil(args.epochs / (STEPS_PER_ORBIT - BURN_IN_S)))
    sc.check_out(ap, args.out)
    for name in ("p_hmi", "p_fa", "p_fault"):
        if not getattr(args, name) < 1.0:
            ap.error(f"--{name.replace('_', '-')}: must lie in (0, 1), got {getattr(args, name)!r}")
    base = sc.load_scenario(ap, args)
    sc.load_plugins(ap, args)
    try:
        pipes = sc.parse_list(args.pipelines, list(PIPELINES), "pipelines") if args.pipelines else list(
            DEFAULT_PIPELINES)
        cases = sc.parse_list(args.anomalies, list(CASES), "anomalies") if args.anomalies else list(DEFAULT_CASES)
    except sc.StudyUsageError as exc:
        ap.error(str(exc))
    from fdir.integrity import systematic_of
    from testbed.runner import PipelineSpec, run_study

    budget = {"p_hmi": args.p_hmi, "p_fa": args.p_fa, "p_fault": args.p_fault, "alert_limit_deg": args.alert_limit_deg}
    # the onboard calibration knowledge: the σ of the sensors' constant errors the dispersions draw
    systematic = {} if args.no_systematic else systematic_of(base)
    if args.tune_separation:
        banks = tuple(p for p in pipes if PIPELINES[p][1])
        if not banks or args.tuning_seeds < 1:
            ap.error("--tune-separation: needs a bank pipeline among --pipelines and --tuning-seeds >= 1")
        t0 = time.perf_counter()
        tuned, trials = tune_separation(tuning_cells(base, args.tuning_seeds, orbits), banks, budget_of(budget),
                                        systematic)
        args.out.mkdir(parents=True, exist_ok=True)
        trials.to_csv(args.out / "separation_tuning.csv", index=False)
        print(to_markdown(trials, index=False))
        print(f"\ntuned on {args.tuning_seeds} nominal run(s) of {orbits:g} orbit in the tuning stream (seeds "
              f"{TUNING_SEED_OFFSET}…{TUNING_SEED_OFFSET + args.tuning_seeds - 1}), P_fa = {args.p_fa:g}, "
              f"{time.perf_counter() - t0:.0f} s wall:\nSEPARATION_TUNED = {tuned!r}")
        return trials.assign(status="ok")
    cells = build_cells(cases, seeds, orbits, base=base)

    def params_of(p: str) -> dict[str, Any]:
        est, bank = PIPELINES[p]
        params = {**sc.estimator_params(est), **budget, "solution_separation": bank, "systematic": systematic,
                  "second_order_per_rad": SECOND_ORDER_PER_RAD}
        if bank:
            params.update({"bank_sensors": list(BANK_SENSORS), "separation": "cross",
                           **separation_config(p, args.separation_tuning)})
        return params

    own_params = {p: params_of(p) for p in pipes}
    pipelines = []
    for host, guests in (replay_groups(pipes) if not args.no_shared_replays else [(p, ()) for p in pipes]):
        params = dict(own_params[host])
        if guests:
            params["guests"] = {g: own_params[g] for g in guests}
        pipelines.append(PipelineSpec(host, params))
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    df = run_study(cells, pipelines, simulate_cell, _Evaluate(args.out / "series"), args.out,
                   warm=sc.warm_up(cells, pipelines, simulate_cell, evaluate), **sc.runner_kwargs(args))
    df = explode_guests(df, own_params)
    wall = time.perf_counter() - t0
    dispersed = base.dispersions is not None and base.dispersions.enabled
    guest = (df["shared_replay"].notna() & (df["pipeline"] != df["shared_replay"])) if "shared_replay" in df else []
    n_rep = len(df) - int(np.sum(guest))
    header = (f"## Attitude integrity, scenario `{base.name}`{' (dispersed runs)' if dispersed else ''}: "
              f"{orbits:g} orbit(s), n = {seeds} run(s) per case; {len(df)} rows from {n_rep} replays, "
              f"{sc.run_time(df, args.jobs)}; "
              f"this invocation {wall:.0f} s wall\n\n"
              f"Budget per epoch: P_HMI = {args.p_hmi:g}, P_fa = {args.p_fa:g}, P_fault = {args.p_fault:g} per "
              f"sensor, AL = {args.alert_limit_deg:g}°; epochs after the {BURN_IN_S:g} s burn-in. "
              f"Versions: {sc.versions_line(df)}.")
    text = markdown_tables(df, cases, pipes, header)
    sc.write_outputs(df, args.out, text)
    figures(df, cases, pipes, args.out, args.alert_limit_deg)
    print(text)
    print(f"wrote {args.out / 'tables.md'}, runs.csv/parquet and figures/ in {args.out}", file=sys.stderr)
    sc.report_failures(df)
    return df


if __name__ == "__main__":
    sys.exit(sc.exit_code(main()))
