"""The thesis author's own telemetry replayed: reproduction, "the author's world, our estimators", and the ablation.

The study behind ``python -m studies.author_telemetry [--estimators a,b,…] [--faults None,Reflection,solarPanelDipole]
[--seed S] [--no-ablation] [--out DIR]``

1. **Reproduction.** ``ekf-author`` (the thesis EKF configured as the author's code runs,
   :data:`estimators.thesis_ekf.AUTHOR_OPTIONS`) on the author's telemetry of orbit 1 (``tests/data/author/``,
   imported by :func:`testbed.telemetry_import.from_author`), its estimation metric beside the author's own and
   the largest step-by-step difference of its prior and posterior from the author's EKF.
2. **The author's world, our estimators.** Every registered estimator on the same three files: estimation metric
   (mean over the orbit, of what each estimator publishes; ``ekf-author`` publishes the prior as the author's
   metric did) and attitude-error RMS.
3. **Ablation** of the thesis's 2.32° against our preset's 0.15–0.25°: from ``ekf-author`` on our preset's
   telemetry and from ``ekf-thesis`` on the author's telemetry, each difference switched one at a time
   (:data:`SWITCHES`); each cell is the estimation metric after that one switch, and its change.

Every estimator starts from the author's EKF start (``q = [0, 0, 1, 0]``, ``ω = [0, ω_o, 0]`` at t = 0) on the
author's files, and from the preset's seeded 5° / 0.01°/s error on ours; ``P0`` = diag((5°)²/3 ×3,
(0.01°/s)²/3 ×3) for the filters that take one (the thesis tuning ignores it and starts from ``P0 = I₇``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from estimators import make
from estimators.run import EstimateHistory
from estimators.run import run as run_estimator
from testbed import metrics as M
from testbed.replay import replay
from testbed.telemetry import Telemetry
from testbed.telemetry_import import from_arrays, from_author, initial_state

DATA_DIR = Path(__file__).resolve().parents[1] / "tests" / "data" / "author"
FAULTS = ("None", "Reflection", "solarPanelDipole")
THESIS_FIGURE_DEG = {"None": 2.32, "Reflection": 15.94, "solarPanelDipole": 7.50}  # thesis Table (orbit 1)
P0_DEFAULT = np.diag([math.radians(5.0) ** 2 / 3.0] * 3 + [math.radians(0.01) ** 2 / 3.0] * 3)

# the preset's fields of view (SCENARIO.md "Sensors") used to narrow the author's hemispheres, and the
# author's mounting vectors (its README quirk 6: each test is dot > 0 with these)
PRESET_FOV_DEG = {"sun_fine": 80.0, "sun_coarse": 80.0, "nadir": 75.0}
AUTHOR_MOUNT_B = {"sun_fine": (0.15, 0.0, 0.2), "sun_coarse": (-0.15, 0.0, -0.2), "nadir": (0.15, 0.0, -0.2)}
FINE_SUN_SIGMA = 1e-3  # the preset's fine sun sensor σ (SCENARIO.md)


def load(fault: str, data_dir: Path = DATA_DIR) -> Telemetry:
    """The author's orbit-1 telemetry of ``fault`` through the importer."""
    path = Path(data_dir) / f"author_telemetry_{fault}.npz"
    if not path.exists():
        raise ValueError(f"fault: no author telemetry {path} (known: {FAULTS})")
    return from_author(path)


def replay_external(tel: Telemetry, estimator: Any, P0: np.ndarray = P0_DEFAULT) -> EstimateHistory:
    """Replay outside telemetry through ``estimator`` from :func:`testbed.telemetry_import.initial_state`.

    The estimator is reset at the source's initial time (the author's t = 0, one step before the first row) and
    stepped over every row by :func:`testbed.replay.replay`; ``inertia_kg_m2`` comes from ``meta`` if given."""
    t0, q0, w0 = initial_state(tel)
    est = estimator
    params = est.get_params()
    if "inertia_kg_m2" in tel.meta and "inertia_kg_m2" in params and params["inertia_kg_m2"] is None:
        est.set_params(inertia_kg_m2=np.asarray(tel.meta["inertia_kg_m2"], dtype=float))
    est.reset(t0, q0, w0, P0)
    outs, cpu = replay(tel, est.step)
    return EstimateHistory.from_estimates(np.arange(tel.n_steps), tel["t_s"], outs, cpu, est.get_params(),
                                          type(est).__name__)


def metrics_of(tel: Telemetry, h: EstimateHistory) -> dict[str, float]:
    """Estimation metric (thesis, mean deg), attitude-error RMS (deg) and CPU per step (µs)."""
    err = M.attitude_error_deg(tel["q_bo"], h.q_bo)
    return {"estimation_metric_deg": float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo))),
            "rms_deg": float(np.sqrt(np.mean(err**2))), "cpu_us_per_step": float(np.median(h.cpu_s) * 1e6)}


def _angle_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return M.attitude_error_deg(qa / np.linalg.norm(qa, axis=1)[:, None], qb / np.linalg.norm(qb, axis=1)[:, None])


def reproduction(tel: Telemetry) -> dict[str, float]:
    """``ekf-author`` on the author's telemetry: metric beside the author's, and the step-by-step differences."""
    h = replay_external(tel, make("ekf-author"))
    author = float(np.mean(tel["author_metric_deg"])) if "author_metric_deg" in tel.arrays else float(
        np.mean(M.estimation_metric_deg(tel["q_bo"], tel["author_q_prior"])))
    ours = float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo)))
    return {"author_metric_deg": author, "ekf_author_metric_deg": ours, "abs_diff_deg": abs(ours - author),
            "prior_max_diff_deg": float(np.max(_angle_deg(h.q_bo, tel["author_q_prior"]))),
            "_history": h}  # type: ignore[dict-item]


# ------------------------------------------------------------------------------------------ telemetry switches
def with_arrays(tel: Telemetry, **changes: np.ndarray) -> Telemetry:
    """A copy of ``tel`` with some arrays replaced (everything else shared)."""
    arrays = dict(tel.arrays)
    arrays.update(changes)
    return Telemetry(arrays, dict(tel.meta))


def noise_free_fine_sun(tel: Telemetry) -> Telemetry:
    """The fine sun sensor replaced by the true sun vector where valid (the author's quirk 4)."""
    v = tel["valid_sun_fine"].astype(bool)
    return with_arrays(tel, meas_sun_fine=np.where(v[:, None], tel["sun_true_b"], tel["meas_sun_fine"]))


def noisy_fine_sun(tel: Telemetry, rng: np.random.Generator, sigma: float = FINE_SUN_SIGMA) -> Telemetry:
    """The author's noise-free fine sun sensor given the preset's noise: normalise(true + N(0, σ²I))."""
    v = tel["valid_sun_fine"].astype(bool)
    noisy = tel["sun_true_b"] + sigma * rng.standard_normal(tel["sun_true_b"].shape)
    noisy /= np.linalg.norm(noisy, axis=1)[:, None]
    return with_arrays(tel, meas_sun_fine=np.where(v[:, None], noisy, tel["meas_sun_fine"]))


def flip_earth_vector(tel: Telemetry) -> Telemetry:
    """Earth sensor: zenith ↔ nadir (both the measurement and its reference change sign)."""
    return with_arrays(tel, meas_nadir=-tel["meas_nadir"], ref_nadir_o=-tel["ref_nadir_o"])


def narrow_fov(tel: Telemetry) -> Telemetry:
    """The author's hemispherical sun and earth sensors narrowed to the preset's cones (80°, 80°, 75° about the
    author's mounting vectors): measurements whose true direction lies outside are invalidated. Only narrowing is
    possible on recorded telemetry (nothing was measured outside the hemispheres)."""
    changes: dict[str, np.ndarray] = {}
    A = None
    from testbed.attitude import quat_to_dcm

    A = quat_to_dcm(tel["q_bo"])
    truth = {"sun_fine": tel["sun_true_b"], "sun_coarse": tel["sun_true_b"],
             "nadir": np.einsum("nij,nj->ni", A, tel["ref_nadir_o"])}
    for s, fov in PRESET_FOV_DEG.items():
        b = np.asarray(AUTHOR_MOUNT_B[s]) / np.linalg.norm(AUTHOR_MOUNT_B[s])
        u = truth[s] / np.maximum(np.linalg.norm(truth[s], axis=1), 1e-300)[:, None]
        inside = u @ b > math.cos(math.radians(fov))
        changes[f"valid_{s}"] = tel[f"valid_{s}"].astype(bool) & inside
    return with_arrays(tel, **changes)


#: (name, what it switches, ekf-author option toward ours (baseline A), ekf-thesis option toward the author's
#: (baseline B)). R = 0.5 I is common to both filters (the thesis tuning): its row switches both to σ² I, to show
#: how much of the error R carries; it is not part of "all options".
SWITCHES: list[tuple[str, str, dict[str, Any], dict[str, Any]]] = [
    ("updates", "sequential updates: last valid sensor only (author) / chained", {"updates": "chained"},
     {"updates": "last-valid"}),
    ("R", "R = 0.5 I for every sensor (both) / R = σ² I (both switched)", {"r_from_sigma": True},
     {"r_from_sigma": True}),
    ("metric", "metric on the prior (author) / on the posterior", {"output": "posterior"}, {"output": "prior"}),
    ("model", "model update: Algorithm 4.2 as printed, q first with the old rate, gravity gradient from q⁻, own "
              "clipped wheel momentum (author) / true RK4, Eq 4.5 with the new rate", {"propagation": "rk4"},
     {"propagation": "author"}),
    ("model: ω integrator", "within the author's model update, ω by Algorithm 4.2 as printed (author) / by "
                            "true RK4", {"omega_integrator": "rk4"},
     {"propagation": "author", "omega_integrator": "algorithm-4.2", "wheel_momentum": "measured"}),
    ("model: wheel momentum", "within the author's model update, the filter's own clipped wheel momentum "
                              "(author) / the tachometer's", {"wheel_momentum": "measured"},
     {"propagation": "author", "omega_integrator": "rk4", "wheel_momentum": "internal"}),
    ("phi", "Φ with T³F³/3 (author) / Φ = I + TF + T²F²/2", {"phi": "taylor2"}, {"phi": "author3"}),
    ("normalise", "measurements used raw (author) / normalised", {"normalise_measurements": True},
     {"normalise_measurements": False}),
]
TELEMETRY_SWITCHES = ("fine sun noise-free (author) / σ = 1e-3", "fields of view: hemispheres (author) / the "
                      "preset's cones", "earth sensor: zenith (author) / nadir")


def preset_telemetry(seed: int, n_orbits: float = 1.0, hemispherical: bool = False) -> Telemetry:
    """Our thesis preset's telemetry of one orbit (``hemispherical``: sun and earth sensors with 90° half-angle)."""
    from testbed.scenario import Scenario
    from testbed.simulator import simulate

    sc = Scenario().replace(seed=seed)
    sc = sc.replace(time=dataclasses.replace(sc.time, n_orbits=n_orbits))
    if hemispherical:
        sen = sc.sensors
        sen = dataclasses.replace(sen, fine_sun=dataclasses.replace(sen.fine_sun, fov_half_deg=90.0),
                                  coarse_sun=dataclasses.replace(sen.coarse_sun, fov_half_deg=90.0),
                                  nadir=dataclasses.replace(sen.nadir, fov_half_deg=90.0))
        sc = sc.replace(sensors=sen)
    return simulate(sc)


def _ours(tel: Telemetry, est: Any, seed: int) -> float:
    h = run_estimator(tel, est, rng=np.random.default_rng(100 + seed))
    return float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo)))


def _authors(tel: Telemetry, est: Any) -> float:
    h = replay_external(tel, est)
    return float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo)))


def ablation(author_tel: Telemetry, seed: int = 0, n_orbits: float = 1.0) -> pd.DataFrame:
    """The ablation table: one row per difference, the metric after switching it alone from each baseline.

    Columns: ``A`` = ``ekf-author`` on our preset's telemetry with that one difference switched to ours
    (estimator options) or to the author's (telemetry), ``B`` = ``ekf-thesis`` on the author's telemetry with
    that one difference switched to the author's (options) or to ours (telemetry); ``dA``/``dB`` the changes."""
    from estimators.thesis_ekf import AUTHOR_OPTIONS

    ours_tel = preset_telemetry(seed, n_orbits)
    base_a = _ours(ours_tel, make("ekf-author"), seed)
    base_b = _authors(author_tel, make("ekf-thesis"))
    rows = [{"difference": "baseline", "A": base_a, "B": base_b}]
    for name, what, a_opts, b_opts in SWITCHES:
        a = _ours(ours_tel, make("ekf-author", **a_opts), seed)
        b = _authors(author_tel, make("ekf-thesis", **b_opts))
        rows.append({"difference": name, "what": what, "A": a, "B": b})
    rng = np.random.default_rng(1000 + seed)
    rows.append({"difference": "fine sun", "what": TELEMETRY_SWITCHES[0],
                 "A": _ours(noise_free_fine_sun(ours_tel), make("ekf-author"), seed),
                 "B": _authors(noisy_fine_sun(author_tel, rng), make("ekf-thesis"))})
    rows.append({"difference": "fov", "what": TELEMETRY_SWITCHES[1],
                 "A": _ours(preset_telemetry(seed, n_orbits, hemispherical=True), make("ekf-author"), seed),
                 "B": _authors(narrow_fov(author_tel), make("ekf-thesis"))})
    rows.append({"difference": "zenith", "what": TELEMETRY_SWITCHES[2],
                 "A": _ours(flip_earth_vector(ours_tel), make("ekf-author"), seed),
                 "B": _authors(flip_earth_vector(author_tel), make("ekf-thesis"))})
    all_ours = {k: v for name, _, to, _ in SWITCHES if name != "R" and not name.startswith("model:")
                for k, v in to.items()}
    rows.append({"difference": "all options", "what": "every estimator option but R switched together "
                                                      "(A: = ekf-thesis on ours; B: = ekf-author on the author's)",
                 "A": _ours(ours_tel, make("ekf-author", **all_ours), seed),
                 "B": _authors(author_tel, make("ekf-thesis", **AUTHOR_OPTIONS))})
    df = pd.DataFrame(rows)
    df["dA"] = df["A"] - base_a
    df["dB"] = df["B"] - base_b
    return df


def world_table(estimators: list[str], faults: tuple[str, ...] = FAULTS) -> pd.DataFrame:
    """Every estimator on the author's files: one row per (estimator, fault)."""
    rows = []
    for fault in faults:
        tel = load(fault)
        for name in estimators:
            t0 = time.perf_counter()
            try:
                m = metrics_of(tel, replay_external(tel, make(name)))
                status = "ok"
            except (FloatingPointError, ValueError, np.linalg.LinAlgError) as exc:
                m, status = {}, f"failed: {exc}"
            rows.append({"estimator": name, "fault": fault, **m, "status": status,
                         "wall_s": time.perf_counter() - t0})
    return pd.DataFrame(rows)


# ------------------------------------------------------------------------------------------ gtsam's EqF data
EQF_P0_ATT_DEG = 10.0  # initial attitude σ of both filters (the truth starts within 1° of the identity)
EQF_P0_BIAS_RAD_S = 0.01  # initial bias σ of both (the true bias is [4, 8, 1.9]e-3 rad/s)
EQF_P0_CAL_RAD = 1.0  # the EqF's initial calibration σ (the true calibration is a 38° rotation)
EQF_BURN_IN_S = 10.0  # errors are quoted after this


def eqf_telemetry() -> Telemetry:
    """gtsam's ``Data/EqFdata.csv`` through :func:`testbed.telemetry_import.from_eqf_csv`."""
    import os

    import gtsam

    from testbed.telemetry_import import from_eqf_csv

    return from_eqf_csv(os.path.join(os.path.dirname(gtsam.__file__), "Data", "EqFdata.csv"))


def run_eqf(tel: Telemetry) -> np.ndarray:
    """The equivariant filter of gtsam's example ``gtsam/examples/EqF.py`` (Fornasier et al. 2022), imported from
    the installed package (not copied), on the same telemetry: one calibration state (sensor 0), two sensors,
    gyro σ and bias walk from the file, propagation with the previous gyro sample, then the updates of the step.
    Returns its ``q_bo`` (N, 4) (``A_bo = Rᵀ`` of its ``R``)."""
    from gtsam.examples import EqF as eqf

    from testbed.attitude import dcm_to_quat

    sw, sb = tel.meta["gyro_sigma_rad_s"], tel.meta["gyro_bias_walk_rad_s_sqrt_s"]
    f = eqf.EqF(np.diag([math.radians(EQF_P0_ATT_DEG) ** 2] * 3 + [EQF_P0_BIAS_RAD_S**2] * 3
                        + [EQF_P0_CAL_RAD**2] * 3), 1, 2)
    Su = np.diag([sw**2] * 3 + [sb**2] * 3)
    R0 = np.eye(3) * tel.meta["sigma"]["sun_fine"] ** 2
    R1 = np.eye(3) * tel.meta["sigma"]["mag"] ** 2
    out = np.empty((tel.n_steps, 4))
    for k in range(tel.n_steps):
        if k > 0:
            f.propagation(eqf.Input(tel["gyro"][k - 1].copy(), Su), tel.dt_s)
        if tel["valid_sun_fine"][k]:
            f.update(eqf.Measurement(tel["eqf_y0_sensor"][k].copy(), tel["ref_sun_o"][k].copy(), R0, 0))
        if tel["valid_mag"][k]:
            f.update(eqf.Measurement(tel["meas_mag"][k].copy(), tel["ref_mag_o"][k].copy(), R1, -1))
        out[k] = dcm_to_quat(f.stateEstimate().R.matrix().T)
    return out


def eqf_comparison(estimators: tuple[str, ...] = ("mekf", "mekf-huber", "mekf-cauchy")) -> pd.DataFrame:
    """Attitude error (after :data:`EQF_BURN_IN_S`) of the gyro-form estimators and of gtsam's EqF on its data."""
    tel = eqf_telemetry()
    P0 = np.diag([math.radians(EQF_P0_ATT_DEG) ** 2] * 3 + [EQF_P0_BIAS_RAD_S**2] * 3)
    after = tel["t_s"] >= tel["t_s"][0] + EQF_BURN_IN_S
    rows = []
    for name in estimators:
        est = make(name, model="gyro", gyro_sigma_rad_s=tel.meta["gyro_sigma_rad_s"],
                   gyro_bias_walk_rad_s_sqrt_s=tel.meta["gyro_bias_walk_rad_s_sqrt_s"],
                   gyro_bias_sigma0_rad_s=EQF_P0_BIAS_RAD_S)
        rows.append((name + " (known calibration)", replay_external(tel, est, P0=P0).q_bo))
    rows.append(("gtsam EqF (estimates the calibration)", run_eqf(tel)))
    out = []
    for name, q in rows:
        err = M.attitude_error_deg(tel["q_bo"], q)
        out.append({"filter": name, "rms_deg": float(np.sqrt(np.mean(err[after] ** 2))),
                    "median_deg": float(np.median(err[after])), "p95_deg": float(np.percentile(err[after], 95))})
    return pd.DataFrame(out)


def _md(df: pd.DataFrame, digits: int = 3) -> str:
    """Markdown table, floats to ``digits`` decimals (small ones in scientific notation)."""
    from studies._common import to_markdown

    def fmt(v: Any) -> Any:
        if isinstance(v, float):
            return f"{v:.2e}" if v != 0.0 and abs(v) < 10.0 ** -digits else f"{v:.{digits}f}"
        return v

    return to_markdown(df.map(fmt), index=False)


__all__ = ["ablation", "from_arrays", "load", "replay_external", "reproduction", "run", "world_table"]


def run(estimator_names: list[str], faults: tuple[str, ...], seed: int, no_ablation: bool, eqf_only: bool,
        out_dir: Path) -> dict[str, pd.DataFrame]:
    """The study's tables; its command line (:mod:`studies.author_telemetry`) checks the arguments."""
    from types import SimpleNamespace

    args = SimpleNamespace(estimators=",".join(estimator_names), faults=",".join(faults), seed=seed,
                           no_ablation=no_ablation, eqf_only=eqf_only, out=out_dir)
    faults = tuple(args.faults.split(","))
    args.out.mkdir(parents=True, exist_ok=True)
    eqf = eqf_comparison()
    t_eqf = (f"## gtsam's EqF data (Fornasier et al. 2022; 12,001 steps at 200 Hz), error after {EQF_BURN_IN_S:g} s "
             "(deg)\n\n" + _md(eqf, 3) + "\n")
    print(t_eqf, flush=True)
    if args.eqf_only:
        return {"eqf": eqf}
    rep_rows = []
    for fault in faults:
        r = reproduction(load(fault))
        r.pop("_history")
        rep_rows.append({"fault": fault, "thesis_deg": THESIS_FIGURE_DEG.get(fault, math.nan), **r})
    rep = pd.DataFrame(rep_rows)
    out = {"reproduction": rep}
    text = "## The thesis EKF reproduced on the author's telemetry (orbit 1)\n\n" + _md(rep, 4) + "\n"
    print(text, flush=True)
    world = world_table(args.estimators.split(","), faults)
    out["world"] = world
    piv = world.pivot(index="estimator", columns="fault", values=["estimation_metric_deg", "rms_deg"])
    piv.columns = [f"{m.replace('_deg', '')} {f}" for m, f in piv.columns]
    t2 = "## The author's world, our estimators (deg)\n\n" + _md(piv.reset_index(), 3) + "\n"
    print(t2, flush=True)
    text += "\n" + t2 + "\n" + t_eqf
    out["eqf"] = eqf
    if not args.no_ablation:
        abl = ablation(load("None"), seed=args.seed)
        out["ablation"] = abl
        t3 = (f"## Ablation: 2.32° → ours (orbit 1; A = ekf-author on our preset, seed {args.seed}; "
              "B = ekf-thesis on the author's None run)\n\n" + _md(abl, 3) + "\n")
        print(t3, flush=True)
        text += "\n" + t3
    for k, v in out.items():
        v.to_csv(args.out / f"{k}.csv", index=False)
    (args.out / "tables.md").write_text(text)
    print(f"wrote {args.out}/tables.md", file=sys.stderr)
    return out


