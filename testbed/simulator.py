"""The closed-loop simulator: the one per-step loop of the truth side (DESIGN.md "Data flow").

Each step ``k``:

1. truth ``q_bi, ω_bi_b, h_w`` → ``q_bo`` with the ORC frame of the step;
2. sensors: true body vectors → physical anomaly hooks (``truth_side``) → noise and validity → generic
   anomaly hooks (``measurement_side``);
3. onboard software: the reference loop (controller on the *true* state, the default for replay
   comparisons) or an :class:`testbed.interfaces.Onboard` pipeline that sees measurements only;
4. actuators: wheel torque and momentum limits, coil dipole limits → plant anomaly hooks
   (``plant_side``) → torques;
5. dynamics: RK4 (:mod:`testbed.dynamics`) to step ``k + 1`` with gravity gradient at every stage.

Everything an environment model can give is precomputed for all N steps first
(:func:`testbed.environment.precompute`), so the loop is lean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from testbed import __version__ as testbed_version
from testbed.actuators import Magnetorquers, ReactionWheels
from testbed.attitude import dcm_to_quat, quat_conj, quat_mul, quat_normalize, quat_to_dcm
from testbed.controller import Controller
from testbed.disturbances import OMEGA_EARTH_RAD_S, aerodynamic_torque, gravity_gradient_torque, surfaces_of
from testbed.dynamics import MU_EARTH_M3_S2, rk4_step, wheel_radial_axes
from testbed.environment import Environment, precompute
from testbed.interfaces import DIRECTION_SENSORS, Commands, Controls, Measurements, PlantInput, StepState
from testbed.kernels import dcm_from_quat, quat_product
from testbed.scenario import Scenario, dumps
from testbed.sensors import DirectionSensor, SensorNoise, mount_face_normal, star_tracker_measurement
from testbed.telemetry import FORMAT as TELEMETRY_FORMAT
from testbed.telemetry import Telemetry
from testbed.vec3 import angle_between

__all__ = ["R_EARTH_M", "R_MOON_M", "SimContext", "simulate"]

R_EARTH_M = 6378137.0
R_MOON_M = 1737400.0


@dataclass
class SimContext:
    """What an anomaly hook gets once before the run (``AnomalyHook.bind``)."""

    scenario: Scenario
    env: Environment
    n_steps: int
    dt_s: float
    rng: np.random.Generator
    wheel_axes_b: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)


def _check_state(q: np.ndarray, w: np.ndarray, h: np.ndarray, k: int) -> None:
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(w)) and np.all(np.isfinite(h))):
        raise FloatingPointError(f"simulator: non-finite truth state at step {k} (q_bi={q}, omega_bi_b={w}, h_w={h})")


def simulate(scenario: Scenario, anomalies: tuple[Any, ...] | list[Any] = (), onboard: Any = None,
             env: Environment | None = None) -> Telemetry:
    """Simulate one run of ``scenario`` and return its telemetry.

    Parameters
    ----------
    scenario : Scenario
    anomalies : sequence of AnomalyHook
        Injected anomalies (see :class:`testbed.interfaces.AnomalyHook`); each gets a label column.
    onboard : Onboard or None
        ``None``: the reference loop (controller on the true state). Otherwise a pipeline whose ``step``
        returns :class:`testbed.interfaces.Commands` from measurements only (closed-loop mode).
    env : Environment or None
        A precomputed environment of this scenario (computed when ``None``).

    Returns
    -------
    Telemetry
    """
    env = precompute(scenario) if env is None else env
    N = env.t_s.shape[0]
    dt = scenario.time.dt_s
    sc = scenario.spacecraft
    J = sc.inertia
    Jinv = np.linalg.inv(J)
    wheels = ReactionWheels(scenario.actuators.wheels, dt)
    mtq = Magnetorquers(scenario.actuators.magnetorquers)
    W = wheels.n
    wcfg = scenario.actuators.wheels
    e1, e2 = wheel_radial_axes(wheels.axes_b)
    wheel_pos = np.asarray(wcfg.positions_m, dtype=float)
    dist = scenario.disturbances
    surfaces = surfaces_of(sc)
    controller = Controller(scenario.controller, J, dt)

    root = np.random.SeedSequence(scenario.seed)
    ss_sensors, ss_anomalies = root.spawn(2)
    noise = SensorNoise(scenario.sensors, N, W, ss_sensors, dt)
    scfg = scenario.sensors
    sensors = {
        "sun_fine": DirectionSensor("sun_fine", scfg.fine_sun,
                                    mount_face_normal(scfg.fine_sun.position_m, sc.body_size_m)),
        "sun_coarse": DirectionSensor("sun_coarse", scfg.coarse_sun,
                                      mount_face_normal(scfg.coarse_sun.position_m, sc.body_size_m)),
        "nadir": DirectionSensor("nadir", scfg.nadir),
        "mag": DirectionSensor("mag", scfg.magnetometer),
    }
    enabled = {"sun_fine": scfg.fine_sun.enabled, "sun_coarse": scfg.coarse_sun.enabled,
               "nadir": scfg.nadir.enabled, "mag": scfg.magnetometer.enabled}
    st_cfg = scfg.star_tracker
    st_bore = np.asarray(st_cfg.boresight_b, float) / np.linalg.norm(st_cfg.boresight_b)
    gyro_on = scfg.gyro.enabled

    # ---------------------------------------------------------------- precomputed over all steps
    A_oi = env.A_oi
    A_io = np.ascontiguousarray(np.swapaxes(A_oi, 1, 2))
    q_oi = dcm_to_quat(A_oi)
    q_io = quat_conj(q_oi)
    sun_o = env.sun_o
    mag_o_T = env.mag_o_T
    moon_rel_i = env.moon_i_m - env.r_i_m
    moon_dist = np.linalg.norm(moon_rel_i, axis=1)
    moon_o = np.einsum("nij,nj->ni", A_oi, moon_rel_i / moon_dist[:, None])
    moon_radius = np.arcsin(R_MOON_M / moon_dist)
    r_norm = np.linalg.norm(env.r_i_m, axis=1)
    earth_radius = np.arcsin(np.minimum(R_EARTH_M / r_norm, 1.0))
    omega_e = np.array([0.0, 0.0, OMEGA_EARTH_RAD_S])
    v_rel_i = np.cross(omega_e, env.r_i_m) - env.v_i_m_s  # atmosphere relative to spacecraft, Eq 3.22
    eclipse = np.asarray(env.eclipse, dtype=bool)
    # Hermite interpolation at RK4 stages needs the derivative of the SGP4 position; SGP4's own velocity differs
    # from it by up to a few cm/s (sub-mm interpolation only with the derivative, testbed.environment)
    rdot = env.rdot_i_m_s
    eclipse_ref = eclipse  # modelled flag: same sun model and (by default) the same TLE onboard
    refs = {"ref_sun_o": env.sun_o_ref, "ref_nadir_o": np.tile([0.0, 0.0, 1.0], (N, 1)),
            "ref_mag_o": env.mag_o_ref_T / np.linalg.norm(env.mag_o_ref_T, axis=1, keepdims=True)}

    # ---------------------------------------------------------------- telemetry arrays
    def z(*shape: int, fill: float = 0.0) -> np.ndarray:
        return np.full((N, *shape), fill)

    a: dict[str, np.ndarray] = {
        "t_s": np.arange(N) * dt,
        "q_bo": z(4), "q_bi": z(4), "omega_bi_b": z(3), "h_w": z(W),
        "eclipse": eclipse.copy(),
        "sun_true_b": z(3), "nadir_true_b": z(3), "mag_true_b_T": z(3),
        **{f"meas_{s}": z(3, fill=np.nan) for s in DIRECTION_SENSORS},
        **{f"valid_{s}": np.zeros(N, dtype=bool) for s in DIRECTION_SENSORS},
        **refs,
        "mag_ref_o_T": np.asarray(env.mag_o_ref_T, dtype=float),
        "omega_o_ref": np.asarray(env.omega_o_ref_rad_s, dtype=float),
        "r_ref_m": np.sqrt(np.einsum("ij,ij->i", env.r_i_ref_m, env.r_i_ref_m)),
        "eclipse_ref": eclipse_ref.copy(),
        "A_oi_ref": np.asarray(env.A_oi_ref, dtype=float),
        "star_q_bi": z(4, fill=np.nan), "star_valid": np.zeros(N, dtype=bool),
        "gyro": z(3, fill=np.nan),
        "wheel_h_meas": z(W),
        "wheel_torque_cmd": z(W), "wheel_torque_applied": z(W),
        "dipole_cmd_b": z(3), "dipole_applied_b": z(3), "dipole_extra_b": z(3),
        "magnetic_torque_b": z(3), "aero_torque_b": z(3),
        "gg_torque_b": z(3),
        "mode": np.zeros(N, dtype=np.int8), "q_c": z(4),
    }
    hooks = list(anomalies)
    labels = [np.zeros(N, dtype=bool) for _ in hooks]
    arng = [np.random.default_rng(s) for s in ss_anomalies.spawn(max(1, len(hooks)))]
    for i, hk in enumerate(hooks):
        hk.bind(SimContext(scenario, env, N, dt, arng[i], wheels.axes_b))
    truth_hooks = [h for h in hooks if hasattr(h, "truth_side")]
    meas_hooks = [h for h in hooks if hasattr(h, "measurement_side")]
    plant_hooks = [h for h in hooks if hasattr(h, "plant_side")]
    need_meas_obj = onboard is not None or bool(meas_hooks)

    # ---------------------------------------------------------------- initial state
    q_bo0 = quat_normalize(np.asarray(scenario.initial.q_bo, dtype=float))
    q_bi = quat_mul(q_bo0, q_oi[0])  # q_bi = q_bo ⊗ q_oi
    A_bo0 = quat_to_dcm(q_bo0)
    w = np.asarray(scenario.initial.omega_bo_b_rad_s, dtype=float) + A_bo0[:, 1] * (-env.omega_o_rad_s[0])
    h_w = np.asarray(scenario.initial.wheel_momentum_Nms, dtype=float).copy()
    theta_w = np.zeros(W)
    sigma = {s: sensors[s].sigma for s in DIRECTION_SENSORS}
    ctrl_prev = Controls(np.zeros(3), np.zeros(3), np.zeros(3))
    torque_w = np.zeros(W)

    for k in range(N):
        A_bi = dcm_from_quat(q_bi)
        A_bo = A_bi @ A_io[k]
        sun_b = A_bo @ sun_o[k]
        nadir_b = A_bo[:, 2].copy()
        mag_b = A_bo @ mag_o_T[k]
        ecl = bool(eclipse[k])
        a["q_bi"][k] = q_bi
        a["omega_bi_b"][k] = w
        a["h_w"][k] = h_w
        a["sun_true_b"][k] = sun_b
        a["nadir_true_b"][k] = nadir_b
        a["mag_true_b_T"][k] = mag_b

        # ---------------- sensors
        truth_b = {"sun_fine": sun_b, "sun_coarse": sun_b, "nadir": nadir_b, "mag": mag_b}
        if truth_hooks:
            state = StepState(k, A_bo, q_bi, w, h_w, sun_b, nadir_b, A_bo @ moon_o[k], mag_b, ecl,
                              float(env.sunlit_fraction[k]), float(earth_radius[k]), float(moon_radius[k]))
            truth_b = dict(truth_b)
            for hk in truth_hooks:
                hk.truth_side(k, state, truth_b)
        for s in DIRECTION_SENSORS:
            if not enabled[s]:
                continue
            sen = sensors[s]
            v = truth_b[s]
            if s in ("sun_fine", "sun_coarse"):
                ok = (not ecl) and sen.in_fov(v)
            elif s == "nadir":
                ok = sen.in_fov(v) and (ecl or not sen.in_fov(sun_b))
            else:
                ok = True
            if ok:
                a[f"meas_{s}"][k] = sen.noisy(v, noise.direction[s][k])
                a[f"valid_{s}"][k] = True
        if st_cfg.enabled:
            sun_ok = ecl or angle_between(st_bore, sun_b) > math.radians(st_cfg.sun_exclusion_deg)
            earth_ok = angle_between(st_bore, nadir_b) > earth_radius[k] + math.radians(st_cfg.earth_exclusion_deg)
            if sun_ok and earth_ok:
                a["star_q_bi"][k] = star_tracker_measurement(q_bi, noise.star[k])
                a["star_valid"][k] = True
        if gyro_on:
            a["gyro"][k] = w + noise.gyro_bias[k] + noise.gyro_white[k]
        a["wheel_h_meas"][k] = h_w + noise.tacho[k]

        meas = None
        if need_meas_obj:
            meas = Measurements(
                k=k, t_s=float(a["t_s"][k]),
                vectors_b={s: a[f"meas_{s}"][k] for s in DIRECTION_SENSORS},
                valid={s: bool(a[f"valid_{s}"][k]) for s in DIRECTION_SENSORS},
                refs_o={"sun_fine": refs["ref_sun_o"][k], "sun_coarse": refs["ref_sun_o"][k],
                        "nadir": refs["ref_nadir_o"][k], "mag": refs["ref_mag_o"][k]},
                sigma=sigma, mag_ref_o_T=a["mag_ref_o_T"][k], omega_o_rad_s=float(a["omega_o_ref"][k]),
                orbit_radius_m=float(a["r_ref_m"][k]), eclipse=bool(eclipse_ref[k]), wheel_h_Nms=a["wheel_h_meas"][k],
                A_oi=a["A_oi_ref"][k],
                star_q_bi=a["star_q_bi"][k] if st_cfg.enabled else None, star_valid=bool(a["star_valid"][k]),
                star_sigma=st_cfg.sigma, gyro_rad_s=a["gyro"][k] if gyro_on else None,
            )
            for hk in meas_hooks:
                hk.measurement_side(k, meas)
            # hooks may replace vectors or flags: write back what the onboard software will see
            for s in DIRECTION_SENSORS:
                ok = bool(meas.valid[s])
                a[f"valid_{s}"][k] = ok
                a[f"meas_{s}"][k] = meas.vectors_b[s] if ok else np.nan

        # ---------------- onboard software
        q_bo = quat_product(q_bi, q_io[k])
        a["q_bo"][k] = q_bo
        if onboard is None:
            h_meas_b = wheels.to_body(a["wheel_h_meas"][k])
            out = controller.command(k, q_bo, w, h_meas_b, bool(eclipse_ref[k]), refs["ref_sun_o"][k],
                                     float(a["omega_o_ref"][k]), a["mag_ref_o_T"][k])
            cmd = Commands(wheels.distribute(out.wheel_torque_b), out.dipole_b, out.mode, out.q_c)
        else:
            cmd = onboard.step(k, meas, ctrl_prev)
        tau_cmd = np.asarray(cmd.wheel_torque_Nm, dtype=float)
        dip = mtq.saturate(np.asarray(cmd.dipole_b_Am2, dtype=float))
        a["wheel_torque_cmd"][k] = tau_cmd
        a["dipole_cmd_b"][k] = dip
        a["mode"][k] = cmd.mode
        if cmd.q_c is not None:
            a["q_c"][k] = cmd.q_c
        ctrl_prev = Controls(wheels.to_body(tau_cmd), dip, wheels.to_body(a["wheel_h_meas"][k]))

        # ---------------- actuators and plant-side anomalies
        torque_w = wheels.saturate(tau_cmd, h_w)
        plant = PlantInput(torque_w, dip, np.zeros(3), np.zeros(3))
        if plant_hooks:
            st = state if truth_hooks else StepState(
                k, A_bo, q_bi, w, h_w, sun_b, nadir_b, A_bo @ moon_o[k], mag_b, ecl,
                float(env.sunlit_fraction[k]), float(earth_radius[k]), float(moon_radius[k]))
            for hk in plant_hooks:
                hk.plant_side(k, st, plant)
        torque_w = np.asarray(plant.wheel_torque_Nm, dtype=float)
        dip = np.asarray(plant.coil_dipole_b_Am2, dtype=float)
        a["wheel_torque_applied"][k] = torque_w
        a["dipole_applied_b"][k] = dip
        a["dipole_extra_b"][k] = plant.extra_dipole_b_Am2
        n_mag = Magnetorquers.torque(dip + plant.extra_dipole_b_Am2, mag_b)
        a["magnetic_torque_b"][k] = n_mag
        n_ext = n_mag + plant.extra_torque_b_Nm
        if dist.aerodynamic:
            n_aero = aerodynamic_torque(A_bi @ v_rel_i[k], float(env.density_kg_m3[k]), surfaces, dist.sigma_t,
                                        dist.sigma_n, dist.exit_velocity_ratio)
            a["aero_torque_b"][k] = n_aero
            n_ext = n_ext + n_aero
        for i, hk in enumerate(hooks):
            labels[i][k] = bool(hk.active(k))

        # ---------------- dynamics to k + 1
        if k + 1 < N:
            rk4_step(q_bi, w, h_w, theta_w, dt, scenario.time.substeps, J, Jinv, wheels.axes_b, torque_w,
                     n_ext, env.r_i_m[k], rdot[k], env.r_i_m[k + 1], rdot[k + 1], MU_EARTH_M3_S2,
                     dist.gravity_gradient, dist.gyroscopic,
                     dist.wheel_imbalance, wcfg.inertia_kg_m2, wcfg.static_imbalance_kg_m,
                     wcfg.dynamic_imbalance_kg_m2, wheel_pos, e1, e2)
            if k % 256 == 0:
                _check_state(q_bi, w, h_w, k + 1)
    _check_state(q_bi, w, h_w, N)

    if dist.gravity_gradient:
        a["gg_torque_b"] = gravity_gradient_torque(a["nadir_true_b"], J, r_norm)
    label_meta = {}
    for i, hk in enumerate(hooks):
        lab = getattr(hk, "label", "") or hk.name
        if f"label_{lab}" in a:
            raise ValueError(f"anomalies: two anomalies share the label {lab!r}; give one a distinct 'label'")
        a[f"label_{lab}"] = labels[i]
        label_meta[lab] = {"target": getattr(hk, "target", ""), "kind": getattr(hk, "kind", ""),
                           "name": hk.name}
    meta = {
        "format": TELEMETRY_FORMAT,
        "scenario_toml": dumps(scenario),
        "scenario_hash": scenario.content_hash(),
        "seed": scenario.seed,
        "dt_s": dt,
        "sigma": sigma,
        "wheel_axes_b": wheels.axes_b.tolist(),
        "star_enabled": bool(st_cfg.enabled),
        "star_sigma": st_cfg.sigma,
        "gyro_enabled": bool(gyro_on),
        "labels": label_meta,
        "closed_loop": onboard is not None,
        "versions": {"testbed": testbed_version, "numpy": np.__version__},
    }
    return Telemetry(a, meta)
