"""One simulated orbit of the thesis scenario: a figure and a short printed summary.

``python -m studies.orbit_summary [--orbits 1] [--out out/orbit_summary]``

Runs the reference closed loop (controller on the true state; all default disturbances) and writes
``orbit.png`` (attitude error to command, body rates, wheel momenta, magnetic torque, with eclipse shaded)
and ``summary.md``. A ``--scenario`` file's ``[[anomalies]]`` are validated at load (the ``anomalies``
package's validator, the field named on error) and injected; the summary gives each one's active fraction.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import anomalies
from testbed.attitude import angle_between_attitudes_deg, dcm_to_euler, quat_to_dcm

if TYPE_CHECKING:  # the heavy modules are imported after the command line is parsed (``--help`` at once)
    import matplotlib.pyplot as plt

    from testbed.telemetry import Telemetry


def shade_eclipse(ax: plt.Axes, t_min: np.ndarray, eclipse: np.ndarray) -> None:
    """Grey background where ``eclipse`` is true (the thesis's figure style)."""
    edges = np.flatnonzero(np.diff(np.r_[0, eclipse.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t_min[a], t_min[min(b, len(t_min) - 1)], color="0.88", lw=0)


def summary(tel: Telemetry, wall_s: float) -> str:
    """Markdown summary of one run."""
    ecl = tel["eclipse"]
    err = angle_between_attitudes_deg(tel["q_bo"], tel["q_c"])
    sun_axis = np.degrees(np.arccos(np.clip(tel["sun_true_b"][:, 2], -1, 1)))
    n = tel.n_steps
    steady = np.zeros(n, bool)
    # steady state: 900 s after each mode change (600 s is the small-error 2 % settling time of the loop)
    change = np.flatnonzero(np.diff(tel["mode"]) != 0) + 1
    last = 0
    for c in [*change.tolist(), n]:
        steady[min(last + 900, c):c] = True
        last = c
    rows = [
        (f"steps (dt = {tel.dt_s:.1f} s)", f"{n}"),
        ("eclipse fraction", f"{ecl.mean():.3f}"),
        ("pointing error to command, steady, sun following: median / max (deg)",
         f"{np.median(err[steady & ~ecl]):.3f} / {err[steady & ~ecl].max():.3f}" if (steady & ~ecl).any() else "–"),
        ("pointing error to command, steady, nadir: median / max (deg)",
         f"{np.median(err[steady & ecl]):.3f} / {err[steady & ecl].max():.3f}" if (steady & ecl).any() else "–"),
        ("panel axis to sun, steady sunlit: max (deg)",
         f"{sun_axis[steady & ~ecl].max():.3f}" if (steady & ~ecl).any() else "–"),
        ("max |wheel momentum| (mN·m·s)", f"{1e3 * np.abs(tel['h_w']).max():.2f}"),
        ("max |body rate| (deg/s)", f"{np.degrees(np.abs(tel['omega_bi_b']).max()):.3f}"),
        ("max gravity-gradient / aero / magnetic torque (N·m)",
         f"{np.linalg.norm(tel['gg_torque_b'], axis=1).max():.2e} / "
         f"{np.linalg.norm(tel['aero_torque_b'], axis=1).max():.2e} / "
         f"{np.linalg.norm(tel['magnetic_torque_b'], axis=1).max():.2e}"),
        ("sensor availability sun fine / coarse / nadir / mag",
         " / ".join(f"{tel[f'valid_{s}'].mean():.2f}" for s in ("sun_fine", "sun_coarse", "nadir", "mag"))),
        *[(f"anomaly `{lab}` ({tel.meta['labels'][lab]['name']} on {tel.meta['labels'][lab]['target'] or '–'}): "
            "active fraction", f"{tel[f'label_{lab}'].mean():.3f}") for lab in tel.label_names],
        ("wall time (s), simulated s per wall s", f"{wall_s:.2f}, {n * tel.dt_s / wall_s:.0f}"),
    ]
    lines = ["| quantity | value |", "|---|---|", *[f"| {a} | {b} |" for a, b in rows]]
    return "\n".join(lines)


def figure(tel: Telemetry, path: Path) -> None:
    """Attitude, rates, wheel momenta and magnetic torque over the run, eclipse shaded."""
    from studies.plotting import plt

    t = tel["t_s"] / 60.0
    ecl = tel["eclipse"]
    psi, phi, theta = dcm_to_euler(quat_to_dcm(tel["q_bo"]))
    fig, axes = plt.subplots(5, 1, figsize=(10, 12), sharex=True)
    panels = [
        (np.degrees(np.c_[phi, theta, psi]), "Euler angles of q_bo (deg)", ["roll φ (x)", "pitch θ (y)", "yaw ψ (z)"]),
        (angle_between_attitudes_deg(tel["q_bo"], tel["q_c"])[:, None], "error to command (deg)", ["angle"]),
        (np.degrees(tel["omega_bi_b"]), "ω_bi_b (deg/s)", ["x", "y", "z"]),
        (1e3 * tel["h_w"], "wheel momentum (mN·m·s)", ["x", "y", "z"]),
        (1e6 * tel["magnetic_torque_b"], "magnetic torque (µN·m)", ["x", "y", "z"]),
    ]
    for ax, (y, label, names) in zip(axes, panels, strict=True):
        shade_eclipse(ax, t, ecl)
        for j in range(y.shape[1]):
            ax.plot(t, y[:, j], lw=0.8, label=names[j])
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
        ax.grid(alpha=0.3)
    axes[1].set_yscale("log")
    axes[-1].set_xlabel("time (min); grey: eclipse")
    fig.suptitle("Thesis scenario, reference closed loop (controller on the true state)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    from studies import _common as sc

    ap = argparse.ArgumentParser(description="Simulate one orbit of a scenario and summarise it.")
    ap.add_argument("--scenario", type=sc.existing_file, default=None,
                    help="scenario TOML (default: the thesis preset)")
    ap.add_argument("--orbits", type=sc.positive_float, default=1.0)
    ap.add_argument("--plugin", action="append", default=None, metavar="MODULE[,MODULE]",
                    help="import these modules (which register anomalies) first; repeatable")
    ap.add_argument("--out", type=Path, default=Path("out/orbit_summary"))
    args = ap.parse_args(argv)
    sc.check_out(ap, args.out)
    sc.load_plugins(ap, args)
    from testbed.environment import precompute
    from testbed.scenario import Scenario, load
    from testbed.simulator import simulate

    try:
        s = load(args.scenario) if args.scenario else Scenario()
    except (ValueError, OSError) as exc:  # a scenario that does not parse or validate: named, exit 2
        ap.error(f"--scenario {args.scenario}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
    s = s.replace(time=dataclasses.replace(s.time, n_orbits=args.orbits, duration_s=None))
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tel = simulate(s, anomalies=anomalies.from_scenario(s), env=precompute(s))
    wall = time.perf_counter() - t0
    text = summary(tel, wall)
    figure(tel, args.out / "orbit.png")
    (args.out / "summary.md").write_text(f"# One orbit of scenario `{s.name}` ({s.content_hash()})\n\n{text}\n")
    print(text)
    print(f"\nwrote {args.out / 'orbit.png'} and {args.out / 'summary.md'}")


if __name__ == "__main__":
    main()
