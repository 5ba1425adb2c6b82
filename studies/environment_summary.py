"""One orbit of the thesis scenario's environment: figures and a plot.

``python -m studies.environment_summary [--out DIR]`` prints the orbit period, mean altitude, beta angle,
eclipse fraction and durations, field-magnitude range, truncation error of the onboard field and density
range, and writes ``DIR/environment_summary.png`` (default ``out/``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from testbed.environment import Environment, precompute
from testbed.environment.orbit import orbit_period_s, parse_tle
from testbed.scenario import Scenario, thesis


def _runs(flag: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index pairs of the maximal runs of True in ``flag``."""
    d = np.diff(np.concatenate([[0], flag.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def summary(scenario: Scenario, env: Environment) -> dict[str, float | str]:
    """The study's figures as a flat dict (SI units unless the key says otherwise)."""
    period = orbit_period_s(parse_tle(scenario.orbit.tle_line1, scenario.orbit.tle_line2))
    h = np.cross(env.r_i_m, env.v_i_m_s)
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    s = env.sun_i_m / np.linalg.norm(env.sun_i_m, axis=1, keepdims=True)
    beta = np.degrees(np.arcsin(np.sum(h * s, axis=1)))
    b_nt = np.linalg.norm(env.B_i_T, axis=1) * 1e9
    trunc_nt = np.linalg.norm(env.mag_o_T - env.mag_o_ref_T, axis=1) * 1e9
    ecl = _runs(env.eclipse)
    pen = _runs((env.sunlit_fraction > 0.0) & (env.sunlit_fraction < 1.0))
    return {
        "start (UTC)": env.igrf_date.isoformat(sep=" ", timespec="seconds"),
        "steps": env.n,
        "period_s": period,
        "mean radius_km": float(np.linalg.norm(env.r_i_m, axis=1).mean() / 1e3),
        "mean altitude_km": float(env.altitude_m.mean() / 1e3),
        "altitude range_km": f"{env.altitude_m.min() / 1e3:.1f} to {env.altitude_m.max() / 1e3:.1f}",
        "beta angle_deg": float(beta.mean()),
        "eclipse model": env.eclipse_model,
        "eclipse fraction": float(env.eclipse.mean()),
        "eclipse durations_s": ", ".join(f"{(b - a) * env.dt_s:.0f}" for a, b in ecl) or "none",
        "penumbra durations_s": ", ".join(f"{(b - a) * env.dt_s:.0f}" for a, b in pen) or "none",
        "|B| range_nT": f"{b_nt.min():.0f} to {b_nt.max():.0f}",
        "onboard (deg 10) error median/max_nT": f"{np.median(trunc_nt):.1f} / {trunc_nt.max():.1f}",
        "density range_kg_m3": f"{env.density_kg_m3.min():.3e} to {env.density_kg_m3.max():.3e}",
        "mean orbit rate_rad_s": float(env.omega_o_rad_s.mean()),
    }


def plot(env: Environment, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_min = env.t_s / 60.0
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)

    def shade(a):
        for s, e in _runs(env.eclipse):
            a.axvspan(t_min[s], t_min[min(e, env.n - 1)], color="0.85", lw=0)

    shade(ax[0])
    ax[0].plot(t_min, env.altitude_m / 1e3)
    ax[0].set_ylabel("altitude [km]")
    shade(ax[1])
    for i, c in enumerate("xyz"):
        ax[1].plot(t_min, env.sun_o[:, i], label=f"sun_o {c}")
    ax[1].plot(t_min, env.sunlit_fraction, "k--", lw=0.8, label="sunlit fraction")
    ax[1].set_ylabel("sun (ORC, unit)")
    ax[1].legend(loc="upper right", fontsize=7, ncol=4)
    shade(ax[2])
    ax[2].plot(t_min, np.linalg.norm(env.B_i_T, axis=1) * 1e9, label="|B| truth (IGRF-14, deg 13)")
    ax[2].set_ylabel("|B| [nT]")
    ax2 = ax[2].twinx()
    ax2.plot(t_min, np.linalg.norm(env.mag_o_T - env.mag_o_ref_T, axis=1) * 1e9, "C3", lw=0.8)
    ax2.set_ylabel("onboard error [nT]", color="C3")
    ax[2].legend(loc="upper right", fontsize=7)
    shade(ax[3])
    ax[3].semilogy(t_min, env.density_kg_m3)
    ax[3].set_ylabel("density [kg/m³]")
    ax[3].set_xlabel("time from epoch [min] (grey: eclipse)")
    fig.suptitle("Thesis scenario environment, one orbit")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    from studies import _common as sc

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out"), help="output directory (default: out/)")
    parser.add_argument("--plugin", action="append", default=None, metavar="MODULE[,MODULE]",
                        help="import these modules first; repeatable")
    args = parser.parse_args(argv)
    sc.check_out(parser, args.out)
    sc.load_plugins(parser, args)
    scenario = thesis()
    env = precompute(scenario)
    for key, value in summary(scenario, env).items():
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"{key:40s} {text}")
    path = args.out / "environment_summary.png"
    plot(env, path)
    print(f"plot written to {path}")


if __name__ == "__main__":
    main()
