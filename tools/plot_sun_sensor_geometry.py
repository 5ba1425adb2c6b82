#!/usr/bin/env python3
"""Figure of the preset's sun sensors, panels and reflection geometry: ``docs/figures/sun_sensor_geometry.png``.

Three panels: (a) side view (x–z plane) with the body, the panels, both sun sensors with their boresights and
80° field-of-view cones, and the reflection of a sun tilted 34° toward +x from the +x panel onto the fine sensor;
(b) top view (x–y plane); (c) the sun directions (tilt from +z, azimuth from +x) for which a panel's reflection
reaches each sensor, from :func:`anomalies.reflection.reflection`.

Usage (from the repository root; matplotlib's Agg backend, no display needed)::

    python tools/plot_sun_sensor_geometry.py [--out docs/figures/sun_sensor_geometry.png]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon, Rectangle, Wedge

from anomalies.reflection import active_area_corners, reflection
from testbed.scenario import Scenario

SUN_TILT_DEG = 34.0  # inside the fine sensor's reflection window (30.0°–38.3°)


def _side_view(ax: plt.Axes, sc: Scenario) -> None:
    hx, _, hz = (0.5 * v for v in sc.spacecraft.body_size_m)
    ax.add_patch(Rectangle((-hx, -hz), 2 * hx, 2 * hz, facecolor="0.85", edgecolor="0.3", label="body"))
    for p in sc.spacecraft.panels:
        cx, _, cz = p.center_m
        a = p.size_m[0]
        ax.plot([cx - a / 2, cx + a / 2], [cz, cz], color="tab:blue", lw=4, solid_capstyle="butt")
        ax.text(cx, cz - 0.035, f"{p.name}\n(active face +z)", ha="center", va="top", fontsize=7, color="tab:blue")
    for name, sen, color in (("fine", sc.sensors.fine_sun, "tab:red"), ("coarse", sc.sensors.coarse_sun, "tab:green")):
        x, _, z = sen.position_m
        b = np.asarray(sen.boresight_b) / np.linalg.norm(sen.boresight_b)
        elev = math.degrees(math.atan2(b[2], b[0]))
        fov = sen.fov_half_deg
        ax.add_patch(Wedge((x, z), 0.28, elev - fov, elev + fov, facecolor=color, alpha=0.08, edgecolor=color,
                           lw=0.8, ls="--"))
        ax.annotate("", xy=(x + 0.2 * b[0], z + 0.2 * b[2]), xytext=(x, z),
                    arrowprops={"arrowstyle": "->", "color": color, "lw": 1.5})
        c = active_area_corners(sen)
        ax.plot(c[[1, 2], 0], c[[1, 2], 2], color=color, lw=3)  # the active area, edge-on
        up = math.degrees(math.atan2(b[2], abs(b[0])))
        ax.text(x + (0.01 if x > 0 else -0.01), z + 0.13, f"{name} sun sensor\nboresight {up:.0f}° above "
                f"{'+' if x > 0 else '−'}x, FOV ±{fov:.0f}°", ha="left" if x > 0 else "right", fontsize=7,
                color=color)
    # reflection at the chosen tilt: incoming rays onto the panel, reflected rays back up to the fine sensor
    t = math.radians(SUN_TILT_DEG)
    s = np.array([math.sin(t), 0.0, math.cos(t)])
    r = s * np.array([1.0, 1.0, -1.0])
    fine = sc.sensors.fine_sun
    for X in active_area_corners(fine)[[1, 2]]:
        tt = (X[2] + 0.2) / (s[2])
        P = X + tt * r
        ax.plot([P[0] + 0.35 * s[0], P[0]], [P[2] + 0.35 * s[2], P[2]], color="orange", lw=1)
        ax.annotate("", xy=(X[0], X[2]), xytext=(P[0], P[2]),
                    arrowprops={"arrowstyle": "->", "color": "darkorange", "lw": 1})
    ax.annotate("", xy=(0.32 + 0.12 * s[0], 0.42 + 0.12 * s[2]), xytext=(0.32, 0.42),
                arrowprops={"arrowstyle": "->", "color": "orange", "lw": 2})
    ax.text(0.36, 0.52, f"sun, {SUN_TILT_DEG:.0f}° from +z", color="darkorange", fontsize=7)
    ax.set(xlim=(-0.6, 0.6), ylim=(-0.35, 0.6), aspect="equal", xlabel="x_b (m)", ylabel="z_b (m)",
           title="(a) side view, x–z plane (y = 0)")
    ax.grid(alpha=0.3)


def _top_view(ax: plt.Axes, sc: Scenario) -> None:
    hx, hy, _ = (0.5 * v for v in sc.spacecraft.body_size_m)
    ax.add_patch(Rectangle((-hx, -hy), 2 * hx, 2 * hy, facecolor="0.85", edgecolor="0.3"))
    for p in sc.spacecraft.panels:
        cx, cy, _ = p.center_m
        a, b = p.size_m
        ax.add_patch(Rectangle((cx - a / 2, cy - b / 2), a, b, facecolor="tab:blue", alpha=0.35, edgecolor="tab:blue"))
    for sen, color in ((sc.sensors.fine_sun, "tab:red"), (sc.sensors.coarse_sun, "tab:green")):
        c = active_area_corners(sen)
        ax.add_patch(Polygon(c[:, :2], closed=True, facecolor=color, edgecolor=color))
        x, y, _ = sen.position_m
        ax.annotate("", xy=(x + 0.15 * np.sign(x), y), xytext=(x, y),
                    arrowprops={"arrowstyle": "->", "color": color, "lw": 1.5})
    mx, my, _ = sc.sensors.magnetometer.position_m
    ax.plot(mx, my, "k^", ms=5)
    ax.text(mx + 0.01, my + 0.01, "magnetometer", fontsize=7)
    ax.set(xlim=(-0.5, 0.5), ylim=(-0.3, 0.3), aspect="equal", xlabel="x_b (m)", ylabel="y_b (m)",
           title="(b) top view, x–y plane (from +z)")
    ax.grid(alpha=0.3)


def _window(ax: plt.Axes, sc: Scenario) -> None:
    tilt = np.radians(np.arange(20.0, 50.0, 0.05))
    az = np.radians(np.arange(-180.0, 180.0, 0.25))
    T, A = np.meshgrid(tilt, az, indexing="ij")
    S = np.stack([np.sin(T) * np.cos(A), np.sin(T) * np.sin(A), np.cos(T)], axis=-1).reshape(-1, 3)
    body, panels = sc.spacecraft.body_size_m, sc.spacecraft.panels
    for sen, color, label in ((sc.sensors.fine_sun, "tab:red", "fine (+x panel)"),
                              (sc.sensors.coarse_sun, "tab:green", "coarse (−x panel)")):
        act = reflection(S, sen, panels, body).active.reshape(T.shape).astype(float)
        ax.contourf(np.degrees(A), np.degrees(T), act, levels=[0.5, 1.5], colors=[color], alpha=0.6)
        ax.plot([], [], color=color, lw=6, alpha=0.6, label=label)
    ax.set(xlabel="sun azimuth from +x_b toward +y_b (deg)", ylabel="sun tilt from +z_b (deg)",
           title="(c) sun directions whose reflection reaches a sensor", xlim=(-180, 180), ylim=(20, 50))
    ax.axhline(30.0, color="0.4", lw=0.8, ls=":")
    ax.axhline(38.3, color="0.4", lw=0.8, ls=":")
    ax.text(-120, 34, "in the x–z plane: 30.0°–38.3°", fontsize=7, color="0.3")
    ax.set_xticks(range(-180, 181, 45))
    ax.legend(loc="upper center", fontsize=7)
    ax.grid(alpha=0.3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/figures/sun_sensor_geometry.png"))
    args = parser.parse_args()
    sc = Scenario()
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.2), gridspec_kw={"width_ratios": [1.25, 1.0, 1.1]})
    _side_view(axes[0], sc)
    _top_view(axes[1], sc)
    _window(axes[2], sc)
    fig.suptitle("Thesis preset: sun sensors, solar panels and the panel reflection (anomalies.reflection)")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=130)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
