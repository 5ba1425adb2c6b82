"""Per-run dispersions: draw a concrete scenario from a scenario with a ``[dispersions]`` table.

DESIGN.md "Version 2: what a run varies": a seed draws the sensor noise *and* the run's dispersions (epoch and
RAAN, orbit phase, initial state and estimation error, aerodynamic model, truth-versus-onboard inertia, sensor
misalignment and bias, actuator errors, anomaly onset, duration and size). :func:`disperse` applies them
*before* the simulation: the result is an ordinary scenario (``dispersions = None``) whose every drawn value is
an explicit field, so its content hash — and so the telemetry cache key — covers the draw, and the run can be
re-simulated from its TOML alone.

Streams. Every quantity is drawn from its own generator, seeded by (run seed, stream, quantity name)
(``numpy.random.SeedSequence`` with a stable spawn key), so (a) switching one dispersion on or off leaves the
draws of the others unchanged and (b) the same seed in the ``training``, ``tuning`` and ``evaluation`` streams
gives independent geometries (DESIGN.md: run sets split by generator stream, never by reusing a geometry).

The distributions and the sources of the dispersed preset's widths are in docs/studies.md ("Dispersions").
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from testbed.attitude import quat_normalize, quat_to_dcm, rotvec_to_quat
from testbed.environment.albedo import ALBEDO_RANGE
from testbed.environment.orbit import tle_checksum
from testbed.scenario import (
    AnomalySpec,
    DispersionsConfig,
    Scenario,
    ScenarioError,
    SensorDispersion,
    SensorsDispersion,
)

__all__ = ["DISPERSED", "STREAMS", "SizeParameter", "disperse", "dispersed", "quantity_rng", "shifted_tle"]

#: Stream numbers of the run sets; part of every dispersion generator's entropy.
STREAMS = {"evaluation": 0, "tuning": 1, "training": 2}

#: ``(anomaly name) -> (size parameter, its default value)`` or ``None`` for an anomaly without a size
#: (supplied by :func:`anomalies.registry.size_parameter`; testbed knows no anomaly).
SizeParameter = Callable[[str], "tuple[str, float] | None"]


def _stable_key(name: str) -> int:
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little")


def quantity_rng(seed: int, stream: str, name: str) -> np.random.Generator:
    """The generator of one dispersed quantity of run ``seed`` in ``stream``.

    Parameters
    ----------
    seed : int
        The run's seed (``Scenario.seed``).
    stream : {"evaluation", "tuning", "training"}
    name : str
        The quantity (e.g. ``"epoch"``, ``"sensors.mag.misalignment"``).
    """
    if stream not in STREAMS:
        raise ValueError(f"dispersions.stream: unknown stream {stream!r} (known: {', '.join(STREAMS)})")
    ss = np.random.SeedSequence(entropy=(int(seed), STREAMS[stream]), spawn_key=(_stable_key(name),))
    return np.random.default_rng(ss)


# ------------------------------------------------------------------------------------------------ orbit
def _tle_epoch(line1: str) -> dt.datetime:
    yy = int(line1[18:20])
    day = float(line1[20:32])
    year = 2000 + yy if yy < 57 else 1900 + yy
    return dt.datetime(year, 1, 1, tzinfo=dt.UTC) + dt.timedelta(days=day - 1.0)


def _with_checksum(body: str) -> str:
    return body + str(tle_checksum(body + "0"))


def shifted_tle(line1: str, line2: str, epoch_shift_days: float = 0.0, raan_deg: float | None = None,
                mean_anomaly_deg: float | None = None) -> tuple[str, str]:
    """The TLE with its epoch moved and RAAN / mean anomaly replaced (other elements kept), checksums redone.

    Parameters
    ----------
    line1, line2 : str
        A valid TLE (69 columns each).
    epoch_shift_days : float
        Added to the epoch (columns 19–32 of line 1).
    raan_deg, mean_anomaly_deg : float or None
        New values in [0, 360) for columns 18–25 and 44–51 of line 2 (``None``: kept).

    Returns
    -------
    (str, str)
    """
    epoch = _tle_epoch(line1) + dt.timedelta(days=float(epoch_shift_days))
    start = dt.datetime(epoch.year, 1, 1, tzinfo=epoch.tzinfo)
    doy = (epoch - start).total_seconds() / 86400.0 + 1.0
    l1 = f"{line1[:18]}{epoch.year % 100:02d}{doy:012.8f}{line1[32:68]}"
    l2 = line2[:68]
    if raan_deg is not None:
        l2 = f"{l2[:17]}{math.fmod(raan_deg, 360.0) % 360.0:8.4f}{l2[25:]}"
    if mean_anomaly_deg is not None:
        l2 = f"{l2[:43]}{math.fmod(mean_anomaly_deg, 360.0) % 360.0:8.4f}{l2[51:]}"
    return _with_checksum(l1), _with_checksum(l2)


# ------------------------------------------------------------------------------------------------ helpers
def _uniform_rotation(rng: np.random.Generator) -> np.ndarray:
    """A quaternion uniform on SO(3) (normalised 4-D Gaussian; scalar last, sign fixed to q4 ≥ 0)."""
    q = quat_normalize(rng.standard_normal(4))
    return q if q[3] >= 0.0 else -q


def _small_rotation(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    return rng.standard_normal(3) * math.radians(sigma_deg)


def _replace(obj: Any, where: str, **changes: Any) -> Any:
    names = {f.name for f in dataclasses.fields(obj)}
    missing = sorted(set(changes) - names)
    if missing:
        raise ScenarioError(f"{where}.{missing[0]}: this testbed version has no such field to disperse into")
    return dataclasses.replace(obj, **changes)


def _axis_misalignments(g: np.random.Generator, sigma_deg: float, n: int, what: str,
                        rec: dict[str, float]) -> tuple[tuple[float, float, float], ...]:
    """``n`` axis rotation vectors N(0, σ²) per component; their angles recorded as ``<what><i>_misalignment_deg``."""
    mis = [_small_rotation(g, sigma_deg) for _ in range(n)]
    rec.update({f"{what}{i}_misalignment_deg": math.degrees(float(np.linalg.norm(m))) for i, m in enumerate(mis)})
    return tuple(_tuple3(m) for m in mis)


def _tuple3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _sym(J: np.ndarray) -> tuple[tuple[float, float, float], ...]:
    J = 0.5 * (J + J.T)
    return tuple(_tuple3(row) for row in J)


# ------------------------------------------------------------------------------------------------ draw
def disperse(scenario: Scenario, size_parameter: SizeParameter | None = None,
             geometric: Callable[[str], bool] | None = None) -> tuple[Scenario, dict[str, float]]:
    """Draw the run's dispersions and apply them.

    Parameters
    ----------
    scenario : Scenario
        With ``dispersions`` set (``None`` or ``enabled = false``: returned unchanged with an empty record).
    size_parameter : callable or None
        Names each anomaly's size parameter and its default (``anomalies.registry.size_parameter``); needed
        only when ``dispersions.anomaly_size_scale`` is set.
    geometric : callable or None
        Whether anomaly ``name`` is active where its physical geometry holds (``anomalies.registry.geometric``:
        reflection, moon on the horizon, panel dipole, bright albedo). Such an anomaly keeps its schedule (by
        default the whole run): when it acts is decided by the drawn orbit, epoch and attitude, and a drawn
        window would only cut its geometric window short. ``None``: every anomaly's onset and duration drawn.

    Returns
    -------
    scenario : Scenario
        The concrete run scenario, ``dispersions = None``.
    record : dict of str to float
        Every drawn value by a flat name (a column per dispersed quantity in a study's ``runs.csv``).
    """
    d = scenario.dispersions
    if d is None or not d.enabled:
        return scenario.replace(dispersions=None), {}
    if not isinstance(d, DispersionsConfig):
        raise ScenarioError(f"dispersions: expected a DispersionsConfig, got {type(d).__name__}")

    def rng(name: str) -> np.random.Generator:
        return quantity_rng(scenario.seed, d.stream, name)

    rec: dict[str, float] = {}
    s = scenario

    # orbit: epoch, RAAN, argument of latitude (TLE rewritten; the onboard TLE, if separate, moves alike)
    if d.epoch_span_days > 0 or d.raan_span_deg > 0 or d.arg_latitude:
        shift = float(rng("epoch").uniform(0.0, d.epoch_span_days)) if d.epoch_span_days > 0 else 0.0
        raan0 = float(s.orbit.tle_line2[17:25])
        raan = raan0 + float(rng("raan").uniform(-0.5, 0.5)) * d.raan_span_deg if d.raan_span_deg > 0 else None
        ma = float(rng("arg_latitude").uniform(0.0, 360.0)) if d.arg_latitude else None
        l1, l2 = shifted_tle(s.orbit.tle_line1, s.orbit.tle_line2, shift, raan, ma)
        changes: dict[str, Any] = {"tle_line1": l1, "tle_line2": l2}
        if s.orbit.onboard_tle_line1 is not None:
            o1, o2 = shifted_tle(s.orbit.onboard_tle_line1, s.orbit.onboard_tle_line2, shift, raan, ma)
            changes.update(onboard_tle_line1=o1, onboard_tle_line2=o2)
        s = s.replace(orbit=_replace(s.orbit, "orbit", **changes))
        rec["epoch_shift_days"] = shift
        if raan is not None:
            rec["raan_deg"] = raan % 360.0
        if ma is not None:
            rec["mean_anomaly_deg"] = ma % 360.0

    # initial truth state and estimation error
    init: dict[str, Any] = {}
    if d.initial_attitude:
        q = _uniform_rotation(rng("initial_attitude"))
        init["q_bo"] = tuple(float(c) for c in q)
        rec.update({f"q_bo0_{i + 1}": float(c) for i, c in enumerate(q)})
    if d.initial_rate_deg_s > 0:
        w = rng("initial_rate").standard_normal(3) * math.radians(d.initial_rate_deg_s)
        init["omega_bo_b_rad_s"] = _tuple3(w)
        rec.update({f"omega_bo0_{a}_deg_s": math.degrees(float(c)) for a, c in zip("xyz", w, strict=True)})
    if d.estimate_attitude_error_deg is not None:
        e = float(rng("estimate_attitude_error").uniform(*d.estimate_attitude_error_deg))
        init["estimate_attitude_error_deg"] = e
        rec["estimate_attitude_error_deg"] = e
    if d.estimate_rate_error_deg_s is not None:
        e = float(rng("estimate_rate_error").uniform(*d.estimate_rate_error_deg_s))
        init["estimate_rate_error_deg_s"] = e
        rec["estimate_rate_error_deg_s"] = e
    if init:
        s = s.replace(initial=_replace(s.initial, "initial", **init))

    # aerodynamic model
    if d.density_scale_ln_sigma > 0:
        f = float(np.exp(rng("density_scale").normal(0.0, d.density_scale_ln_sigma)))
        s = s.replace(environment=_replace(s.environment, "environment",
                                           density_scale=s.environment.density_scale * f))
        rec["density_scale"] = f
    dist: dict[str, Any] = {}
    if d.cp_offset_m > 0:
        off = rng("cp_offset").standard_normal(3) * d.cp_offset_m
        dist["cp_offset_m"] = _tuple3(np.asarray(s.disturbances.cp_offset_m) + off)
        rec.update({f"cp_offset_{a}_m": float(c) for a, c in zip("xyz", off, strict=True)})
    if d.accommodation is not None:
        g = rng("accommodation")
        dist["sigma_t"] = float(g.uniform(*d.accommodation))
        dist["sigma_n"] = float(g.uniform(*d.accommodation))
        rec["sigma_t"], rec["sigma_n"] = dist["sigma_t"], dist["sigma_n"]
    if dist:
        s = s.replace(disturbances=_replace(s.disturbances, "disturbances", **dist))

    # Earth albedo on the coarse sun sensor (zonal/cloud range; only when the scenario has it on)
    if d.albedo is not None and s.environment.albedo.enabled:
        a = float(rng("albedo").uniform(*d.albedo))
        s = s.replace(environment=_replace(s.environment, "environment", albedo=_replace(
            s.environment.albedo, "environment.albedo", albedo=a)))
        rec["albedo"] = a

    # truth inertia against the onboard model
    if d.inertia_principal_frac > 0 or d.inertia_axes_deg > 0:
        J0 = s.spacecraft.inertia
        lam, V = np.linalg.eigh(J0)
        g = rng("inertia")
        for _ in range(100):  # redraw until physical (triangle inequality); rare at the allowed σ < 0.3
            lam1 = lam * (1.0 + g.standard_normal(3) * d.inertia_principal_frac)
            if np.all(lam1 > 0) and np.all(lam1 <= lam1.sum() - lam1):
                break
        else:  # pragma: no cover - needs σ near the 0.3 limit
            raise ScenarioError("dispersions.inertia_principal_frac: no physical inertia in 100 draws")
        R = quat_to_dcm(rotvec_to_quat(_small_rotation(g, d.inertia_axes_deg))) if d.inertia_axes_deg > 0 else np.eye(3)
        J1 = R @ V @ np.diag(lam1) @ V.T @ R.T
        onboard = s.spacecraft.onboard_inertia_kg_m2 or s.spacecraft.inertia_kg_m2
        s = s.replace(spacecraft=_replace(s.spacecraft, "spacecraft", inertia_kg_m2=_sym(J1),
                                          onboard_inertia_kg_m2=onboard))
        rec.update({f"inertia_{i}{j}_kg_m2": float(J1[i, j]) for i in range(3) for j in range(i, 3)})

    # sensors: misalignment, bias, magnetometer residual field (fields of DirectionSensorConfig)
    sens = s.sensors
    for attr in ("fine_sun", "coarse_sun", "nadir", "magnetometer"):
        sd = getattr(d.sensors, attr)
        ch: dict[str, Any] = {}
        cfg = getattr(sens, attr)
        if sd.misalignment_deg > 0:
            m = _small_rotation(rng(f"sensors.{attr}.misalignment"), sd.misalignment_deg)
            ch["misalignment_rad"] = _tuple3(m)
            rec[f"{attr}_misalignment_deg"] = math.degrees(float(np.linalg.norm(m)))
        if sd.bias > 0:
            b = rng(f"sensors.{attr}.bias").standard_normal(3) * sd.bias
            ch["bias"] = _tuple3(b)
            rec.update({f"{attr}_bias_{a}": float(c) for a, c in zip("xyz", b, strict=True)})
        if attr == "magnetometer" and d.sensors.residual_field_nT > 0:
            f = rng("sensors.magnetometer.residual_field").standard_normal(3) * d.sensors.residual_field_nT * 1e-9
            ch["residual_field_b_T"] = _tuple3(f)
            rec.update({f"mag_residual_{a}_nT": float(c) * 1e9 for a, c in zip("xyz", f, strict=True)})
        if ch:
            sens = _replace(sens, "sensors", **{attr: _replace(cfg, f"sensors.{attr}", **ch)})
    s = s.replace(sensors=sens)

    # actuators: scale factors and axis misalignments (truth only; the onboard software keeps the nominal)
    wh, mt = s.actuators.wheels, s.actuators.magnetorquers
    wch: dict[str, Any] = {}
    if d.wheel_torque_scale > 0:
        sc = 1.0 + rng("wheels.torque_scale").standard_normal(len(wh.axes_b)) * d.wheel_torque_scale
        wch["torque_scale"] = tuple(float(c) for c in sc)
        rec.update({f"wheel{i}_torque_scale": float(c) for i, c in enumerate(sc)})
    if d.wheel_misalignment_deg > 0:
        wch["axis_misalignment_rad"] = _axis_misalignments(rng("wheels.misalignment"), d.wheel_misalignment_deg,
                                                           len(wh.axes_b), "wheel", rec)
    cch: dict[str, Any] = {}
    if d.coil_dipole_scale > 0:
        sc = 1.0 + rng("coils.dipole_scale").standard_normal(3) * d.coil_dipole_scale
        cch["dipole_scale"] = _tuple3(sc)
        rec.update({f"coil{i}_dipole_scale": float(c) for i, c in enumerate(sc)})
    if d.coil_misalignment_deg > 0:
        cch["axis_misalignment_rad"] = _axis_misalignments(rng("coils.misalignment"), d.coil_misalignment_deg,
                                                           len(mt.axes_b), "coil", rec)
    if wch or cch:
        s = s.replace(actuators=dataclasses.replace(
            s.actuators,
            wheels=_replace(wh, "actuators.wheels", **wch) if wch else wh,
            magnetorquers=_replace(mt, "actuators.magnetorquers", **cch) if cch else mt))

    # anomalies: onset, duration, size
    if s.anomalies and (d.anomaly_onset or d.anomaly_duration_frac is not None or d.anomaly_size_scale is not None):
        from testbed.environment import n_steps  # the run length the simulator will use

        T = n_steps(s) * s.time.dt_s
        specs = []
        for i, spec in enumerate(s.anomalies):
            p = spec.as_dict()
            g = rng(f"anomalies.{i}.{spec.name}")
            # the draws happen for every anomaly (the size draw below keeps its place in the stream); a
            # geometric one discards its window
            timed = geometric is None or not geometric(spec.name)
            window: dict[str, float] = {}
            if d.anomaly_duration_frac is not None:
                window["duration_s"] = float(round(g.uniform(*d.anomaly_duration_frac) * T))
            if d.anomaly_onset:
                dur = window.get("duration_s", p.get("duration_s"))
                span = T - (dur if dur is not None else 0.0)
                window["onset_s"] = float(round(g.uniform(0.0, max(span, 0.0))))
            if timed:
                p.update(window)
            if d.anomaly_size_scale is not None:
                if size_parameter is None:
                    raise ScenarioError("dispersions.anomaly_size_scale: needs the anomalies' size parameters "
                                        "(pass anomalies.registry.size_parameter)")
                sp = size_parameter(spec.name)
                if sp is not None:
                    key, default = sp
                    f = float(g.uniform(*d.anomaly_size_scale))
                    p[key] = float(p.get(key, default)) * f
                    rec[f"anomaly{i}_{spec.name}_{key}"] = p[key]
            for key in ("onset_s", "duration_s"):
                if key in p and p[key] is not None:
                    rec[f"anomaly{i}_{spec.name}_{key}"] = float(p[key])
            specs.append(AnomalySpec.from_mapping({"name": spec.name, **p}, f"anomalies[{i}]"))
        s = s.replace(anomalies=tuple(specs))
    return s.replace(dispersions=None), rec


#: The dispersed preset's widths (1σ unless a range; sources in docs/dispersions.md).
DISPERSED = DispersionsConfig(
    epoch_span_days=365.25, raan_span_deg=360.0, arg_latitude=True,
    initial_attitude=True, initial_rate_deg_s=0.1,
    estimate_attitude_error_deg=(1.0, 10.0), estimate_rate_error_deg_s=(0.005, 0.02),
    density_scale_ln_sigma=0.4, cp_offset_m=0.01, accommodation=(0.6, 1.0),
    inertia_principal_frac=0.05, inertia_axes_deg=2.0,
    sensors=SensorsDispersion(
        fine_sun=SensorDispersion(misalignment_deg=0.1),
        coarse_sun=SensorDispersion(misalignment_deg=0.5, bias=0.005),
        nadir=SensorDispersion(misalignment_deg=0.2),
        magnetometer=SensorDispersion(misalignment_deg=0.5),
        residual_field_nT=300.0,
    ),
    wheel_torque_scale=0.01, wheel_misalignment_deg=0.2, coil_dipole_scale=0.05, coil_misalignment_deg=1.0,
    anomaly_onset=True, anomaly_duration_frac=(0.1, 0.4), anomaly_size_scale=(0.5, 2.0),
    albedo=ALBEDO_RANGE,
)


def dispersed(**time_changes: Any) -> Scenario:
    """The dispersed preset: the thesis scenario with :data:`DISPERSED` (``scenarios/dispersed.toml``) and the
    Earth albedo on the coarse sun sensor switched on (drawn over :data:`ALBEDO_RANGE`); keyword arguments
    replace :class:`~testbed.scenario.TimeConfig` fields."""
    base = Scenario()
    env = dataclasses.replace(base.environment, albedo=dataclasses.replace(base.environment.albedo, enabled=True))
    s = Scenario(name="dispersed", environment=env, dispersions=DISPERSED)
    if time_changes:
        s = s.replace(time=dataclasses.replace(s.time, **time_changes))
    return s
