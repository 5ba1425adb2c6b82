"""Stored Basilisk reference for the Earth-albedo model (runs ONLY in the Basilisk venv, imports no project code).

Runs Basilisk's ``simulation.albedo`` module with its uniform-albedo option
(``addPlanetandAlbedoAverageModel(planet, ALB_avg, numLat, numLon)``) for a set of geometries — spacecraft
position (altitude, latitude), sun direction (phase angle from the sub-satellite point, including the
terminator and the night side) and instrument normal (nadir, tilted toward and away from the sun, horizontal,
zenith) — and writes ``albedoAtInstrument`` (albedo irradiance on the instrument as a fraction of the solar
irradiance) and ``albedoAtInstrumentMax`` to a small ``.npz`` with the tool, its version and the command.

The spacecraft attitude is the identity (``sigma_BN = 0``), the Earth at the origin with ``J20002Pfix = I``,
the sun at 1 AU; every instrument has a 90° half field of view (a flat cosine detector). The project's test
(``tests/test_albedo.py``) evaluates :func:`testbed.environment.albedo.albedo_irradiance` on the same geometry.

Usage (from the repository root, ~2 s)::

    /opt/bsk-venv/bin/python tools/basilisk_albedo_reference.py --out tests/data/albedo_reference.npz
"""

from __future__ import annotations

import argparse
import json
import platform
import sys

import numpy as np

AU_M = 1.495978707e11
R_EQ_M = 6378137.0  # only to place the spacecraft at an altitude; Basilisk uses its own Earth shape


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def geometries() -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Spacecraft positions (G, 3) m, sun unit vectors (G, 3), instrument normals (G, 3) and labels."""
    r_list, s_list, n_list, labels = [], [], [], []
    for alt_km in (400.0, 550.0, 800.0):
        for lat_deg in (0.0, 45.0, 85.0):
            lat = np.radians(lat_deg)
            up = np.array([np.cos(lat), 0.0, np.sin(lat)])
            east = np.array([0.0, 1.0, 0.0])
            north = np.cross(up, east)
            r = (R_EQ_M + alt_km * 1e3) * up
            for phase_deg in (0.0, 40.0, 80.0, 95.0, 110.0, 150.0):
                ph = np.radians(phase_deg)
                sun = _unit(np.cos(ph) * up + np.sin(ph) * east)
                normals = {
                    "nadir": -up,
                    "tilt45_sun": _unit(-up + east),
                    "tilt45_away": _unit(-up - east),
                    "tilt45_north": _unit(-up + north),
                    "horizontal_sun": east,
                    "tilt70_sun": _unit(-np.cos(np.radians(70.0)) * up + np.sin(np.radians(70.0)) * east),
                    "zenith": up,
                }
                for name, n in normals.items():
                    r_list.append(r)
                    s_list.append(sun)
                    n_list.append(n)
                    labels.append(f"alt{alt_km:.0f}km_lat{lat_deg:.0f}_phase{phase_deg:.0f}_{name}")
    return np.array(r_list), np.array(s_list), np.array(n_list), labels


def run_basilisk(r: np.ndarray, sun: np.ndarray, normal: np.ndarray, albedo_avg: float, n_lat: int,
                 n_lon: int) -> tuple[float, float]:
    """Basilisk's albedo (fraction of the solar irradiance) on one instrument: (at instrument, max)."""
    from Basilisk.architecture import messaging
    from Basilisk.simulation import albedo
    from Basilisk.utilities import SimulationBaseClass, macros

    sim = SimulationBaseClass.SimBaseClass()
    proc = sim.CreateNewProcess("proc")
    proc.addTask(sim.CreateNewTask("task", macros.sec2nano(1.0)))
    alb = albedo.Albedo()
    alb.ModelTag = "albedo"
    planet = messaging.SpicePlanetStateMsgPayload()
    planet.PositionVector = [0.0, 0.0, 0.0]
    planet.PlanetName = "earth"
    planet.J20002Pfix = np.eye(3).tolist()
    planet_msg = messaging.SpicePlanetStateMsg().write(planet)
    sun_pl = messaging.SpicePlanetStateMsgPayload()
    sun_pl.PositionVector = list(AU_M * sun)
    sun_pl.PlanetName = "sun"
    sun_msg = messaging.SpicePlanetStateMsg().write(sun_pl)
    sc = messaging.SCStatesMsgPayload()
    sc.r_BN_N = list(r)
    sc.sigma_BN = [0.0, 0.0, 0.0]
    sc_msg = messaging.SCStatesMsg().write(sc)
    alb.spacecraftStateInMsg.subscribeTo(sc_msg)
    alb.sunPositionInMsg.subscribeTo(sun_msg)
    alb.addPlanetandAlbedoAverageModel(planet_msg, albedo_avg, n_lat, n_lon)
    cfg = albedo.instConfig_t()
    cfg.fov = np.radians(90.0)
    cfg.nHat_B = list(normal)
    cfg.r_IB_B = [0.0, 0.0, 0.0]
    alb.addInstrumentConfig(cfg)
    sim.AddModelToTask("task", alb)
    rec = alb.albOutMsgs[0].recorder()
    sim.AddModelToTask("task", rec)
    sim.InitializeSimulation()
    sim.ConfigureStopTime(0)
    sim.ExecuteSimulation()
    return float(rec.albedoAtInstrument[0]), float(rec.albedoAtInstrumentMax[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="tests/data/albedo_reference.npz")
    ap.add_argument("--albedo", type=float, default=0.3)
    ap.add_argument("--n-lat", type=int, default=360)
    ap.add_argument("--n-lon", type=int, default=720)
    args = ap.parse_args(argv)
    import Basilisk

    r, s, n, labels = geometries()
    at = np.empty(len(labels))
    mx = np.empty(len(labels))
    for i in range(len(labels)):
        at[i], mx[i] = run_basilisk(r[i], s[i], n[i], args.albedo, args.n_lat, args.n_lon)
    meta = {
        "tool": "Basilisk simulation.albedo (uniform-albedo model, addPlanetandAlbedoAverageModel)",
        "basilisk_version": getattr(Basilisk, "__version__", "unknown"),
        "numpy_version": np.__version__,
        "python_version": platform.python_version(),
        "command": "/opt/bsk-venv/bin/python tools/basilisk_albedo_reference.py " + " ".join(sys.argv[1:]),
        "albedo": args.albedo, "n_lat": args.n_lat, "n_lon": args.n_lon, "fov_half_deg": 90.0,
        "frames": "inertial = body (sigma_BN = 0), Earth at the origin, J20002Pfix = identity, sun at 1 AU",
    }
    np.savez_compressed(args.out, r_sat_m=r, sun_dir=s, normal=n, labels=np.array(labels),
                        albedo_at_instrument=at, albedo_at_instrument_max=mx, meta=json.dumps(meta))
    print(json.dumps({"out": args.out, "n": len(labels), "max_albedo_at_instrument": float(at.max()), **meta}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
