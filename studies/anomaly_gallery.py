"""A figure per physical anomaly, as the thesis shows them: measured versus true vector over an orbit.

``python -m studies.anomaly_gallery [--orbits 1] [--out out/anomaly_gallery]``

For each of the thesis's physical anomalies (reflection on the fine sun sensor — graded, the default, and the
thesis's reported-ray worst case —, moon on the nadir sensor's horizon, the panels' magnetic dipole, the y-wheel
failure; and the graded reflection under nadir pointing with yaw steering) it simulates the thesis scenario with
the anomaly switched on from the first step (reference loop) beside the nominal run on the same seed, and plots the
affected signal with and without it, eclipse shaded and the anomaly's label marked. It prints the fraction of
the orbit each label is active and writes ``summary.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from testbed.attitude import angle_between_attitudes_deg

CASES = {
    "reflection": ("meas_sun_fine", "sun_true_b", "fine sun sensor, body frame (graded: centroid of sun and spot)"),
    "reflection_ray": ("meas_sun_fine", "sun_true_b", "fine sun sensor, body frame (worst case: reflected ray)"),
    "reflection_yaw": ("meas_sun_fine", "sun_true_b",
                       "fine sun sensor, body frame (graded, nadir pointing with yaw steering)"),
    "moon_horizon": ("meas_nadir", "nadir_true_b", "IR earth sensor (nadir), body frame"),
    "panel_dipole": ("meas_mag", "mag_true_b_T", "magnetometer (unit), body frame"),
    "wheel_failure": ("wheel_torque_applied", "wheel_torque_cmd", "wheel motor torque (N·m)"),
    "albedo": ("meas_sun_coarse", "sun_true_b", "coarse sun sensor, body frame"),
}


#: gallery case -> (registry name, parameters); the label column is ``label_<case>``
ANOMALY_OF = {"reflection_ray": ("reflection", {"mode": "reflected_ray"}), "reflection_yaw": ("reflection", {})}
#: gallery cases flown with the yaw-steering attitude profile (testbed.controller), started on its attitude
YAW_CASES = ("reflection_yaw",)


def yaw_steering_scenario(s):
    """``s`` with ``controller.attitude_profile = "nadir_yaw_steering"``, starting on the commanded attitude."""
    from testbed.attitude import dcm_to_quat
    from testbed.controller import yaw_steering_dcm
    from testbed.environment import precompute

    s = s.replace(controller=dataclasses.replace(s.controller, attitude_profile="nadir_yaw_steering"))
    env = precompute(s)
    c = s.controller
    q0 = dcm_to_quat(yaw_steering_dcm(env.sun_o[0], np.asarray(c.sun_axis_b, dtype=float),
                                      np.asarray(c.normal_axis_b, dtype=float)))
    s = s.replace(initial=dataclasses.replace(s.initial, q_bo=tuple(float(x) for x in q0)))
    return s, env


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def plot_case(name: str, tel, nominal, path: Path) -> dict[str, float]:
    from studies.plotting import plt, shade_eclipse

    meas_key, true_key, title = CASES[name]
    t = tel["t_s"] / 60.0
    lab = tel[f"label_{name}"]
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    if name == "wheel_failure":
        meas, ref = tel[meas_key], tel[true_key]
        labels = ("applied", "commanded")
    else:
        meas = tel[meas_key]
        ref = nominal[meas_key]
        labels = ("with anomaly", "nominal")
    for j, ax in enumerate(axes[:3]):
        shade_eclipse(ax, t, tel["eclipse"])
        ax.plot(t, ref[:, j], lw=0.9, color="tab:blue", label=labels[1])
        ax.plot(t, meas[:, j], lw=0.9, color="tab:red", ls="--", label=labels[0])
        ax.set_ylabel("xyz"[j])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    ax = axes[3]
    shade_eclipse(ax, t, tel["eclipse"])
    err = angle_between_attitudes_deg(tel["q_bo"], tel["q_c"])
    err0 = angle_between_attitudes_deg(nominal["q_bo"], nominal["q_c"])
    ax.semilogy(t, np.maximum(err0, 1e-3), lw=0.8, color="tab:blue", label="pointing error, nominal")
    ax.semilogy(t, np.maximum(err, 1e-3), lw=0.8, color="tab:red", ls="--", label="pointing error, with anomaly")
    ymin, ymax = ax.get_ylim()
    ax.fill_between(t, ymin, ymax, where=lab, color="orange", alpha=0.35, lw=0, label="label active")
    ax.set_ylim(ymin, ymax)
    ax.set_ylabel("deg")
    ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time (min); grey: eclipse")
    fig.suptitle(f"{name}: {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    if name == "wheel_failure":
        dev = float(np.abs(meas - ref).max())
    else:
        good = ~np.isnan(meas[:, 0]) & ~np.isnan(ref[:, 0])
        cos = np.clip(np.sum(meas[good] * ref[good], 1), -1, 1)
        dev = float(np.degrees(np.arccos(cos)).max()) if good.any() else 0.0
    return {"active_fraction": float(lab.mean()), "max_deviation": dev,
            "pointing_median_deg": float(np.median(err)), "pointing_median_nominal_deg": float(np.median(err0))}


def main(argv: list[str] | None = None) -> None:
    from studies import _common as sc

    ap = argparse.ArgumentParser(description="Figures of the thesis's physical anomalies.")
    ap.add_argument("--orbits", type=sc.positive_float, default=1.0)
    ap.add_argument("--plugin", action="append", default=None, metavar="MODULE[,MODULE]",
                    help="import these modules first; repeatable")
    ap.add_argument("--out", type=Path, default=Path("out/anomaly_gallery"))
    args = ap.parse_args(argv)
    sc.check_out(ap, args.out)
    sc.load_plugins(ap, args)
    import anomalies as an
    from testbed.environment import precompute
    from testbed.scenario import Scenario
    from testbed.simulator import simulate

    s = Scenario()
    s = s.replace(time=dataclasses.replace(s.time, n_orbits=args.orbits))
    env = precompute(s)
    nominal = simulate(s, env=env)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    yaw = None
    for name in CASES:
        reg, params = ANOMALY_OF.get(name, (name, {}))
        run_s, run_env, run_nominal = s, env, nominal
        if name in YAW_CASES:
            if yaw is None:
                ys, yenv = yaw_steering_scenario(s)
                yaw = (ys, yenv, simulate(ys, env=yenv))
            run_s, run_env, run_nominal = yaw
        tel = simulate(run_s, env=run_env, anomalies=[an.make(reg, label=name, **params)])
        r = plot_case(name, tel, run_nominal, args.out / f"{name}.png")
        unit = "N·m" if name == "wheel_failure" else "deg"
        rows.append(f"| {name} | {100 * r['active_fraction']:.2f} % | {r['max_deviation']:.3g} {unit} | "
                    f"{r['pointing_median_nominal_deg']:.2f} → {r['pointing_median_deg']:.2f} |")
    head = "| anomaly | label active | max deviation of the signal | median pointing error nominal → with (deg) |"
    table = "\n".join([head, "|---|---|---|---|", *rows])
    title = (f"# Physical anomalies, thesis scenario, {args.orbits:g} orbit(s) (`reflection_yaw`: the yaw-steering "
             "attitude profile)")
    (args.out / "summary.md").write_text(f"{title}\n\n{table}\n")
    print(table)
    print(f"\nwrote {len(CASES)} figures to {args.out}")


if __name__ == "__main__":
    main()
