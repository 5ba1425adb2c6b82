"""Figure: the sun sensors' error from the panels' reflection against the sun's tilt (docs/anomalies.md).

``python tools/plot_reflection.py [--out docs/figures/reflection_error_vs_tilt.png]``

The sun is tilted from body +z toward +x (fine sensor, +x panel) or toward −x (coarse sensor, −x panel) in the
x–z plane of the thesis preset, and :func:`anomalies.reflection.graded_reflection` gives what each sensor
measures: (a) the angle between the measurement and the sun for the graded model (Fresnel cover glass, n = 1.5;
a constant reflectance of 0.1 for comparison) beside the reported-ray worst case on a log scale; (b) the reflected
spot's irradiance relative to the direct sun. It prints the window and the error range it plots.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anomalies.reflection import graded_reflection, reflection
from testbed.scenario import Scenario


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1)))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures/reflection_error_vs_tilt.png"))
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = Scenario()
    panels, body = s.spacecraft.panels, s.spacecraft.body_size_m
    tilt = np.arange(25.0, 42.0, 0.01)
    t = np.radians(tilt)
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for sensor, resp, sgn, colour, name in ((s.sensors.fine_sun, "pinhole", 1.0, "tab:red", "fine (pinhole)"),
                                            (s.sensors.coarse_sun, "diodes", -1.0, "tab:blue", "coarse (diodes)")):
        sun = np.column_stack([sgn * np.sin(t), 0.0 * t, np.cos(t)])
        g = graded_reflection(sun, sensor, panels, body, response=resp)
        c = graded_reflection(sun, sensor, panels, body, response=resp, specular_reflectance=0.1)
        r = reflection(sun, sensor, panels, body)
        err, err_c, err_r = (_angle_deg(x, sun) for x in (g.measured_b, c.measured_b, r.reflected_dir_b))
        ax.semilogy(tilt, np.where(err > 0, err, np.nan), color=colour, label=f"{name}: Fresnel, n = 1.5")
        ax.semilogy(tilt, np.where(err_c > 0, err_c, np.nan), color=colour, ls=":", label=f"{name}: ρ = 0.1")
        ax.semilogy(tilt, np.where(err_r > 0, err_r, np.nan), color=colour, ls="--", lw=0.8,
                    label=f"{name}: reflected ray (worst case)")
        bx.plot(tilt, g.reflected_irradiance.sum(axis=1), color=colour, label=name)
        on = g.active
        print(f"{name}: reflection for tilts {tilt[on].min():.2f}–{tilt[on].max():.2f}°; graded error "
              f"{err[on].min():.2f}–{err[on].max():.2f}° (median {np.median(err[on]):.2f}°), reflected ray "
              f"{err_r[r.active].min():.1f}–{err_r[r.active].max():.1f}°")
    ax.set_ylim(1e-2, 300.0)
    ax.set_ylabel("measured vs true sun (deg)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2, loc="center left")
    ax.set_title("Panel reflection on the sun sensors, thesis preset (sun in the body x–z plane)")
    bx.set_ylabel("reflected / direct irradiance")
    bx.set_xlabel("sun tilt from +z toward the sensor's side (deg)")
    bx.grid(alpha=0.3)
    bx.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
