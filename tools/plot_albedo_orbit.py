#!/usr/bin/env python3
"""Figure of the Earth albedo on the coarse sun sensor over one orbit: ``docs/figures/albedo_orbit.png``.

One orbit of the thesis preset (reference loop: nadir pointing in eclipse, sun following in sunlight) with the
coarse sun sensor noise-free, simulated with ``environment.albedo`` on at a = 0.30 (the mean) and at a = 0.60
(the ``albedo`` anomaly's bright cloud/ice scene). Panels: (a) the albedo irradiance on each of the head's four
diodes as a fraction of the solar irradiance (a = 0.30); (b) the coarse sensor's direction error caused by the
albedo, against its 1σ noise (3e-3 rad); eclipse shaded. Prints the figures quoted in docs/sun_sensors.md.

Usage (from the repository root; ~1 min with a cold numba cache)::

    python tools/plot_albedo_orbit.py [--out docs/figures/albedo_orbit.png]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from testbed.environment import precompute  # noqa: E402
from testbed.environment.albedo import R_EARTH_M, albedo_irradiance  # noqa: E402
from testbed.scenario import Scenario  # noqa: E402
from testbed.sensors import mount_face_normal, photodiode_head  # noqa: E402
from testbed.simulator import simulate  # noqa: E402


def _scenario(albedo: float) -> Scenario:
    base = Scenario()
    sens = dataclasses.replace(base.sensors, coarse_sun=dataclasses.replace(base.sensors.coarse_sun, noise_free=True))
    env = dataclasses.replace(base.environment, albedo=dataclasses.replace(base.environment.albedo, enabled=True,
                                                                           albedo=albedo))
    return base.replace(sensors=sens, environment=env)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/figures/albedo_orbit.png")
    args = ap.parse_args(argv)
    s = _scenario(0.30)
    env = precompute(s)
    tel = {a: simulate(_scenario(a), env=env) for a in (0.30, 0.60)}
    t = tel[0.30]
    sun, nadir, ecl = t["sun_true_b"], t["nadir_true_b"], t["eclipse"]
    cs = s.sensors.coarse_sun
    normals, _ = photodiode_head(cs.boresight_b, s.sensors.coarse_sun_head)
    face = mount_face_normal(cs.position_m, s.spacecraft.body_size_m)
    # the diodes' albedo currents over the orbit, in body axes (zenith = −nadir, r from the environment)
    r = np.linalg.norm(env.r_i_m, axis=1)
    cur = albedo_irradiance(-nadir * r[:, None], sun, np.broadcast_to(normals, (len(r), *normals.shape)), 0.30,
                            face=face, radius_m=R_EARTH_M)
    t_min = t["t_s"] / 60.0
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for i in range(cur.shape[1]):
        ax[0].plot(t_min, cur[:, i], lw=1, label=f"diode {i + 1}")
    ax[0].set_ylabel("albedo / solar irradiance")
    ax[0].set_title("(a) albedo on the coarse sun sensor's diodes, a = 0.30")
    ax[0].legend(ncol=4, fontsize=8)
    stats = {}
    for a, tl in tel.items():
        v = tl["valid_sun_coarse"]
        err = np.full(len(v), np.nan)
        err[v] = np.degrees(np.arccos(np.clip(np.sum(tl["meas_sun_coarse"][v] * tl["sun_true_b"][v], axis=1), -1, 1)))
        ax[1].plot(t_min, err, lw=1, label=f"a = {a:.2f}")
        stats[f"a={a:.2f}"] = {"max_deg": float(np.nanmax(err)), "median_deg": float(np.nanmedian(err)),
                               "frac_valid_above_1sigma": float(np.mean(err[v] > np.degrees(3e-3))),
                               "n_valid": int(v.sum())}
    ax[1].axhline(np.degrees(3e-3), color="k", ls="--", lw=0.8, label="1σ noise (3e-3 rad)")
    ax[1].set_ylabel("coarse sensor error from albedo (deg)")
    ax[1].set_xlabel("time from the TLE epoch (min)")
    ax[1].set_title("(b) direction error of the noise-free coarse sensor (valid steps)")
    ax[1].legend(fontsize=8)
    for axis in ax:
        e = ecl.astype(float)
        axis.fill_between(t_min, 0, 1, where=e > 0, color="0.85", transform=axis.get_xaxis_transform(), lw=0)
    stats["max_diode_current"] = float(cur.max())
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(json.dumps(stats))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
