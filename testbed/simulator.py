"""The closed-loop simulator: the one per-step loop of the truth side (DESIGN.md "Data flow").

Each step ``k`` runs the named stages of :mod:`testbed.truth_loop` (numba functions on plain arrays):

1. ``true_vectors``: truth ``q_bi`` → ``A_bo`` and the noise-free body vectors, then the physical anomaly hooks
   (``truth_side``);
2. ``sense``: misalignment, bias, noise, quantisation, saturation and validity (:mod:`testbed.sensors`), then the
   generic anomaly hooks (``measurement_side``);
3. ``decide``: the reference onboard loop (controller on the *true* state, the default for replay comparisons), no
   control (``control=False``), or an :class:`testbed.interfaces.Onboard` pipeline that sees measurements only;
4. ``saturate`` and ``actuate``: wheel torque and momentum limits, coil dipole limits, the actuators' truth errors
   → plant anomaly hooks (``plant_side``) → magnetic and aerodynamic torques;
5. ``integrate``: RK4 (:mod:`testbed.dynamics`) to step ``k + 1`` with gravity gradient at every stage.

Two paths run these stages. Without anomaly hooks and without an onboard pipeline (the reference loop),
:func:`testbed.truth_loop.run` runs all steps as one compiled loop; otherwise :class:`_ReadableLoop` runs the same
stage functions from Python with the hooks in between. Both give the same telemetry (``tests/test_simulation.py``).
Everything an environment model can give is precomputed for all N steps first
(:func:`testbed.environment.precompute`), so the loop is lean.

Memory (issue 16: a 30-orbit study worker ≤ 600 MB): the loop reads the environment's ``A_oi`` transposed and the
sensor noise where it was drawn (no (N, …) copies); an environment ``simulate`` computed itself is dropped before the
compiled loop (which reads only the plan's ``env`` tuple), the loop-only inputs before the telemetry is finished
(:meth:`Plan.drop_step_inputs`), and the freed heap is returned to the OS (:func:`release_freed_heap`). The peaks
of each stage are measured by ``python -m benchmarks.estimators --memory-only`` (docs/benchmarks.md "Estimators").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from testbed import __version__ as testbed_version
from testbed import truth_loop as stages
from testbed.actuators import Magnetorquers, ReactionWheels
from testbed.attitude import dcm_to_quat, quat_conj, quat_mul, quat_normalize, quat_to_dcm
from testbed.controller import Controller
from testbed.disturbances import OMEGA_EARTH_RAD_S, gravity_gradient_torque, surfaces_of
from testbed.dynamics import MU_EARTH_M3_S2, wheel_radial_axes
from testbed.environment import Environment, precompute
from testbed.interfaces import DIRECTION_SENSORS, Controls, Measurements, PlantInput, StepState, read_only
from testbed.kernels import quat_product
from testbed.magnetic_dipole import coil_coupling_matrix
from testbed.scenario import Scenario, dumps
from testbed.sensors import (
    DirectionSensor,
    SensorNoise,
    mount_face_normal,
    photodiode_head,
    star_tracker_measurement,
    star_tracker_valid,
)
from testbed.telemetry import FORMAT as TELEMETRY_FORMAT
from testbed.telemetry import Telemetry

__all__ = ["R_EARTH_M", "R_MOON_M", "Plan", "SimContext", "build_plan", "simulate"]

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


@dataclass
class Plan:
    """Everything a run needs before its first step: models, parameter tuples and per-step inputs.

    ``sens``, ``ctrl``, ``act``, ``dyn`` and ``env`` are the argument tuples of :mod:`testbed.truth_loop`.
    ``environment`` is ``None`` once :func:`simulate` has dropped an environment it computed itself (the
    compiled loop reads only ``env``), and :meth:`drop_step_inputs` frees the loop's own inputs after it ran.
    """

    scenario: Scenario
    environment: Environment | None
    n_steps: int
    dt_s: float
    wheels: ReactionWheels
    coils: Magnetorquers
    sensors: dict[str, DirectionSensor]
    noise: SensorNoise
    direction_noise: np.ndarray  # (4, N, 3)
    sens: tuple
    ctrl: tuple
    act: tuple
    dyn: tuple
    env: tuple
    controller: Controller
    control: bool
    moon_o: np.ndarray
    moon_radius: np.ndarray
    earth_radius: np.ndarray
    r_norm: np.ndarray
    refs: dict[str, np.ndarray]
    state0: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    anomaly_seeds: np.random.SeedSequence

    def drop_step_inputs(self) -> None:
        """Free the per-step inputs that only the loop reads, once it has run: the ``env`` tuple, the direction and
        tachometer noise and the moon geometry (~40 MB for 30 orbits), so that the telemetry is finished without
        them (issue 16: a 30-orbit worker's peak). What the telemetry still needs stays: the star-tracker and gyro
        noise, ``refs``, ``earth_radius``, ``r_norm``. The plan cannot run a loop afterwards."""
        self.env = ()
        self.direction_noise = self.noise.direction_stacked = np.empty((len(DIRECTION_SENSORS), 0, 3))
        self.noise.direction = {}
        self.noise.tacho = np.empty((0, self.wheels.n))
        self.moon_o = self.moon_radius = np.empty(0)


def build_plan(scenario: Scenario, env: Environment, control: bool = True) -> Plan:
    """Models, parameter tuples, per-step inputs and the initial state of a run (no step taken)."""
    N = env.t_s.shape[0]
    dt = scenario.time.dt_s
    sc = scenario.spacecraft
    J = np.ascontiguousarray(sc.inertia)
    wheels = ReactionWheels(scenario.actuators.wheels, dt)
    coils = Magnetorquers(scenario.actuators.magnetorquers)
    wcfg = scenario.actuators.wheels
    dist = scenario.disturbances
    surfaces = surfaces_of(sc)
    # the centre of pressure's offset from the centre of mass (a run's dispersion) shifts every moment arm
    cp_centres = np.ascontiguousarray(surfaces.centre_m + np.asarray(dist.cp_offset_m, dtype=float))
    # the controller is onboard software: it knows the design inertia, not the run's truth
    J_onboard = np.ascontiguousarray(sc.onboard_inertia)
    controller = Controller(scenario.controller, J_onboard, dt)
    root = np.random.SeedSequence(scenario.seed)
    ss_sensors, ss_anomalies = root.spawn(2)
    noise = SensorNoise(scenario.sensors, N, wheels.n, ss_sensors, dt)
    scfg = scenario.sensors
    cfgs = {"sun_fine": scfg.fine_sun, "sun_coarse": scfg.coarse_sun, "nadir": scfg.nadir, "mag": scfg.magnetometer}
    faces = {"sun_fine": mount_face_normal(scfg.fine_sun.position_m, sc.body_size_m),
             "sun_coarse": mount_face_normal(scfg.coarse_sun.position_m, sc.body_size_m)}
    sensors = {s: DirectionSensor(s, cfgs[s], faces.get(s)) for s in DIRECTION_SENSORS}
    sen = [sensors[s] for s in DIRECTION_SENSORS]
    sens = (np.array([cfgs[s].enabled for s in DIRECTION_SENSORS]), np.array([x.R for x in sen]),
            np.array([x.boresight_b for x in sen]), np.array([x.cos_fov for x in sen]),
            np.array([x.fov_limited for x in sen]), np.array([x.face for x in sen]),
            np.array([x.face_normal_b is not None for x in sen]), np.array([x.bias for x in sen]),
            np.array([x.sigma for x in sen], dtype=float),
            np.array([x.config.quantisation_bits for x in sen], dtype=np.int64),
            np.array([x.config.saturation for x in sen], dtype=float), sensors["mag"].residual_field_b_T,
            *_albedo_params(scenario), *_coupling_params(scenario, coils))
    ctrl = (controller.J, controller.kp, controller.kd, float(scenario.controller.k_w), controller.h_ref,
            controller.dump_delay_steps, controller.body_triad, bool(control),
            np.ascontiguousarray(wheels.axes_pinv), wheels.axes_b, controller.profile)
    act = (wheels.torque_scale, float(wcfg.torque_max_Nm), float(wcfg.h_max_Nms), float(dt), coils.axes_pinv,
           float(coils.m_max), coils.dipole_scale, coils.axes_b, coils.unit_scale, coils.true_axes_b,
           bool(dist.aerodynamic), surfaces.area_m2, surfaces.normal_b, cp_centres, float(dist.sigma_t),
           float(dist.sigma_n), float(dist.exit_velocity_ratio),
           1.0 - scenario.controller.blanking_duty if scenario.controller.mag_blanking else 1.0)
    e1, e2 = wheel_radial_axes(wheels.true_axes_b)
    dyn = (float(dt), int(scenario.time.substeps), J, np.linalg.inv(J), wheels.true_axes_b, MU_EARTH_M3_S2,
           bool(dist.gravity_gradient), bool(dist.gyroscopic), bool(dist.wheel_imbalance), float(wcfg.inertia_kg_m2),
           float(wcfg.static_imbalance_kg_m), float(wcfg.dynamic_imbalance_kg_m2),
           np.asarray(wcfg.positions_m, dtype=float), e1, e2)

    # per-step inputs, precomputed over all steps (the loop reads A_oi transposed: no (N, 3, 3) copy)
    A_oi = np.ascontiguousarray(env.A_oi, dtype=float)
    q_oi = dcm_to_quat(A_oi)
    q_oi0 = q_oi[0].copy()  # the initial state's; the loop takes q_io only
    q_io = quat_conj(q_oi)
    del q_oi
    moon_rel_i = env.moon_i_m - env.r_i_m
    moon_dist = np.linalg.norm(moon_rel_i, axis=1)
    moon_o = np.einsum("nij,nj->ni", A_oi, moon_rel_i / moon_dist[:, None])
    r_norm = np.linalg.norm(env.r_i_m, axis=1)
    omega_e = np.array([0.0, 0.0, OMEGA_EARTH_RAD_S])
    v_rel_i = np.cross(omega_e, env.r_i_m) - env.v_i_m_s  # atmosphere relative to spacecraft, Eq 3.22
    eclipse = np.asarray(env.eclipse, dtype=bool)
    # modelled eclipse flag: same sun model and (by default) the same TLE onboard
    refs = {"ref_sun_o": np.asarray(env.sun_o_ref, dtype=float), "ref_nadir_o": np.tile([0.0, 0.0, 1.0], (N, 1)),
            "ref_mag_o": env.mag_o_ref_T / np.linalg.norm(env.mag_o_ref_T, axis=1, keepdims=True)}
    c = np.ascontiguousarray
    # Hermite interpolation at RK4 stages needs the derivative of the SGP4 position (rdot, testbed.environment)
    env_t = (A_oi, c(q_io), c(env.sun_o, dtype=float), c(env.mag_o_T, dtype=float), eclipse, eclipse,
             refs["ref_sun_o"], c(env.omega_o_ref_rad_s, dtype=float), c(env.mag_o_ref_T, dtype=float), c(v_rel_i),
             c(env.density_kg_m3, dtype=float), c(env.r_i_m, dtype=float), c(env.rdot_i_m_s, dtype=float))
    direction_noise = noise.direction_stacked  # (4, N, 3), already in the order of DIRECTION_SENSORS

    # initial state: q_bi = q_bo ⊗ q_oi, ω_bi = ω_bo + ω_oi
    q_bo0 = quat_normalize(np.asarray(scenario.initial.q_bo, dtype=float))
    q_bi = quat_mul(q_bo0, q_oi0)
    w = np.asarray(scenario.initial.omega_bo_b_rad_s, dtype=float) + quat_to_dcm(q_bo0)[:, 1] * (-env.omega_o_rad_s[0])
    h_w = np.asarray(scenario.initial.wheel_momentum_Nms, dtype=float).copy()
    return Plan(scenario, env, N, dt, wheels, coils, sensors, noise, direction_noise, sens, ctrl, act, dyn, env_t,
                controller, bool(control), moon_o, np.arcsin(R_MOON_M / moon_dist),
                np.arcsin(np.minimum(R_EARTH_M / r_norm, 1.0)), r_norm, refs,
                (q_bi, w, h_w, np.zeros(wheels.n)), ss_anomalies)


def _albedo_params(scenario: Scenario) -> tuple:
    """The albedo entries of the ``sens`` tuple: ``(on, albedo, diode normals (K, 3), solve (3, K), R_E, n_rings,
    n_azimuth)`` (:mod:`testbed.sensors`, ``environment.albedo`` and ``sensors.coarse_sun_head``)."""
    cfg, head = scenario.environment.albedo, scenario.sensors.coarse_sun_head
    normals, solve = photodiode_head(scenario.sensors.coarse_sun.boresight_b, head)
    return (bool(cfg.enabled), float(cfg.albedo), normals, solve, float(R_EARTH_M), int(cfg.n_rings),
            int(cfg.n_azimuth))


def _coupling_params(scenario: Scenario, coils: Magnetorquers) -> tuple:
    """The coil-coupling entries of the ``sens`` tuple: ``(on, K (3, 3))``; on when the coils' field reaches the
    magnetometer and the onboard software does not blank it (``controller.mag_blanking``)."""
    mtq = scenario.actuators.magnetorquers
    on = bool(mtq.field_at_magnetometer) and not scenario.controller.mag_blanking
    if not mtq.field_at_magnetometer:
        return on, np.zeros((3, 3))
    pos = np.zeros((coils.axes_b.shape[0], 3)) if mtq.positions_m is None else np.asarray(mtq.positions_m, float)
    mag = np.asarray(scenario.sensors.magnetometer.position_m, dtype=float)
    if np.any(np.all(pos == mag, axis=1)):
        raise ValueError("actuators.magnetorquers.positions_m: a coil sits at sensors.magnetometer.position_m "
                         "(the dipole field is singular there)")
    return on, coil_coupling_matrix(mag, pos, coils.true_axes_b)


def _allocate(plan: Plan) -> tuple[dict[str, np.ndarray], tuple]:
    """The telemetry arrays (N rows each) and the output tuple of :func:`testbed.truth_loop.run` (views of them)."""
    N, W, env = plan.n_steps, plan.wheels.n, plan.environment

    def z(*shape: int, fill: float = 0.0) -> np.ndarray:
        return np.full((N, *shape), fill)

    meas = np.full((4, N, 3), np.nan)
    valid = np.zeros((4, N), dtype=bool)
    a: dict[str, np.ndarray] = {
        "t_s": np.arange(N) * plan.dt_s,
        "q_bo": z(4), "q_bi": z(4), "omega_bi_b": z(3), "h_w": z(W),
        "eclipse": plan.env[4].copy(),
        "sun_true_b": z(3), "nadir_true_b": z(3), "mag_true_b_T": z(3),
        **{f"meas_{s}": meas[i] for i, s in enumerate(DIRECTION_SENSORS)},
        **{f"valid_{s}": valid[i] for i, s in enumerate(DIRECTION_SENSORS)},
        **plan.refs,
        "mag_ref_o_T": np.asarray(env.mag_o_ref_T, dtype=float),
        "omega_o_ref": np.asarray(env.omega_o_ref_rad_s, dtype=float),
        "r_ref_m": np.sqrt(np.einsum("ij,ij->i", env.r_i_ref_m, env.r_i_ref_m)),
        "eclipse_ref": plan.env[5].copy(),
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
    out = (a["q_bi"], a["q_bo"], a["omega_bi_b"], a["h_w"], a["sun_true_b"], a["nadir_true_b"], a["mag_true_b_T"],
           meas, valid, a["wheel_h_meas"], a["wheel_torque_cmd"], a["wheel_torque_applied"], a["dipole_cmd_b"],
           a["dipole_applied_b"], a["magnetic_torque_b"], a["aero_torque_b"], a["mode"], a["q_c"])
    return a, out


def _non_finite(k: int, q: np.ndarray, w: np.ndarray, h: np.ndarray) -> FloatingPointError:
    return FloatingPointError(f"simulator: non-finite truth state at step {k} (q_bi={q}, omega_bi_b={w}, h_w={h})")


class _ReadableLoop:
    """The per-step loop in Python, with the anomaly hooks and the onboard pipeline between the stages."""

    def __init__(self, plan: Plan, a: dict[str, np.ndarray], out: tuple, hooks: list[Any], onboard: Any) -> None:
        self.plan, self.a, self.out, self.hooks, self.onboard = plan, a, out, hooks, onboard
        self.truth_hooks = [h for h in hooks if hasattr(h, "truth_side")]
        self.meas_hooks = [h for h in hooks if hasattr(h, "measurement_side")]
        self.plant_hooks = [h for h in hooks if hasattr(h, "plant_side")]
        self.labels = [np.zeros(plan.n_steps, dtype=bool) for _ in hooks]
        self.needs_measurements = onboard is not None or bool(self.meas_hooks)
        self.sigma = {s: plan.sensors[s].sigma for s in DIRECTION_SENSORS}
        self.ctrl_state = np.array([-2, 0], dtype=np.int64)
        self.ctrl_prev = Controls(np.zeros(3), np.zeros(3), np.zeros(3))

    def run(self) -> None:
        p, a = self.plan, self.a
        q_bi, w, h_w, theta_w = (x.copy() for x in p.state0)
        A_oi, q_io, sun_o, mag_o, ecl, _, _, _, _, v_rel, rho, r, rdot = p.env
        meas, valid = self.out[7], self.out[8]
        A_bi, A_bo, truth = np.empty((3, 3)), np.empty((3, 3)), np.empty((4, 3))
        for k in range(p.n_steps):
            a["q_bi"][k], a["omega_bi_b"][k], a["h_w"][k] = q_bi, w, h_w
            # 1. truth → body vectors, physical anomalies
            stages.true_vectors(q_bi, A_oi[k], sun_o[k], mag_o[k], A_bi, A_bo, truth)
            a["sun_true_b"][k], a["nadir_true_b"][k], a["mag_true_b_T"][k] = truth[0], truth[2], truth[3]
            state = self._step_state(k, A_bo, q_bi, w, h_w, truth) if self.truth_hooks or self.plant_hooks else None
            sensed = self._truth_side(k, state, truth) if self.truth_hooks else truth
            # 2. sensors, generic anomalies on the measurements
            stages.sense(k, sensed, truth[0].copy(), bool(ecl[k]), p.sens, p.direction_noise, meas, valid,
                         truth[2].copy(), r[k], a["dipole_applied_b"][k - 1] if k > 0 else np.zeros(3))
            a["wheel_h_meas"][k] = h_w + p.noise.tacho[k]
            m = self._measurements(k) if self.needs_measurements else None
            # 3. onboard software
            tau_cmd, dip_cmd = self._decide(k, q_bi, q_io[k], w, m)
            # 4. actuators, plant anomalies, torques
            tau_w, dip = np.empty(p.wheels.n), np.empty(3)
            stages.saturate(tau_cmd, dip_cmd, h_w, p.act, tau_w, a["dipole_cmd_b"][k], dip)
            self.ctrl_prev = Controls(p.wheels.to_body(tau_cmd), a["dipole_cmd_b"][k].copy(),
                                      p.wheels.to_body(a["wheel_h_meas"][k]))
            plant = PlantInput(tau_w, dip, np.zeros(3), np.zeros(3))
            for hk in self.plant_hooks:
                hk.plant_side(k, state, plant)
            tau_w = np.asarray(plant.wheel_torque_Nm, dtype=float)
            a["wheel_torque_applied"][k], a["dipole_applied_b"][k] = tau_w, plant.coil_dipole_b_Am2
            a["dipole_extra_b"][k] = plant.extra_dipole_b_Am2
            n_ext = stages.actuate(a["dipole_applied_b"][k], a["dipole_extra_b"][k],
                                   np.asarray(plant.extra_torque_b_Nm, dtype=float), truth[3].copy(), A_bi,
                                   v_rel[k], rho[k], p.act, a["magnetic_torque_b"][k], a["aero_torque_b"][k])
            for i, hk in enumerate(self.hooks):
                self.labels[i][k] = bool(hk.active(k))
            # 5. dynamics to k + 1
            if k + 1 < p.n_steps and not stages.integrate(q_bi, w, h_w, theta_w, tau_w, n_ext, r[k], rdot[k],
                                                          r[k + 1], rdot[k + 1], p.dyn):
                raise _non_finite(k + 1, q_bi, w, h_w)

    def _step_state(self, k: int, A_bo: np.ndarray, q_bi: np.ndarray, w: np.ndarray, h_w: np.ndarray,
                    truth: np.ndarray) -> StepState:
        p = self.plan
        return StepState(k, A_bo.copy(), q_bi, w, h_w, truth[0].copy(), truth[2].copy(), A_bo @ p.moon_o[k],
                         truth[3].copy(), bool(p.env[4][k]), float(p.environment.sunlit_fraction[k]),
                         float(p.earth_radius[k]), float(p.moon_radius[k]))

    def _truth_side(self, k: int, state: StepState, truth: np.ndarray) -> np.ndarray:
        """The physical anomalies change the noise-free vectors the sensors see (a copy of ``truth``)."""
        truth_b = {s: truth[i].copy() for i, s in enumerate(DIRECTION_SENSORS)}
        for hk in self.truth_hooks:
            hk.truth_side(k, state, truth_b)
        return np.array([np.asarray(truth_b[s], dtype=float) for s in DIRECTION_SENSORS])

    def _measurements(self, k: int) -> Measurements:
        """What the onboard software sees at step ``k``, after the measurement-side anomalies (written back)."""
        p, a = self.plan, self.a
        st = p.scenario.sensors.star_tracker
        if st.enabled:
            ok = star_tracker_valid(_unit(st.boresight_b), a["sun_true_b"][k:k + 1], a["nadir_true_b"][k:k + 1],
                                    p.env[4][k:k + 1], p.earth_radius[k:k + 1], st.sun_exclusion_deg,
                                    st.earth_exclusion_deg)[0]
            if ok:
                a["star_q_bi"][k] = star_tracker_measurement(a["q_bi"][k], p.noise.star[k])
                a["star_valid"][k] = True
        gyro_on = p.scenario.sensors.gyro.enabled
        if gyro_on:
            a["gyro"][k] = a["omega_bi_b"][k] + p.noise.gyro_bias[k] + p.noise.gyro_white[k]
        ref_sun = p.refs["ref_sun_o"][k]
        meas = Measurements(
            k=k, t_s=float(a["t_s"][k]),
            vectors_b={s: a[f"meas_{s}"][k] for s in DIRECTION_SENSORS},
            valid={s: bool(a[f"valid_{s}"][k]) for s in DIRECTION_SENSORS},
            refs_o={"sun_fine": ref_sun, "sun_coarse": ref_sun, "nadir": p.refs["ref_nadir_o"][k],
                    "mag": p.refs["ref_mag_o"][k]},
            sigma=self.sigma, mag_ref_o_T=a["mag_ref_o_T"][k], omega_o_rad_s=float(a["omega_o_ref"][k]),
            orbit_radius_m=float(a["r_ref_m"][k]), eclipse=bool(a["eclipse_ref"][k]),
            wheel_h_Nms=a["wheel_h_meas"][k], A_oi=a["A_oi_ref"][k],
            star_q_bi=a["star_q_bi"][k] if st.enabled else None, star_valid=bool(a["star_valid"][k]),
            star_sigma=st.sigma, gyro_rad_s=a["gyro"][k] if gyro_on else None,
        )
        for hk in self.meas_hooks:
            hk.measurement_side(k, meas)
        # hooks may replace vectors or flags: write back what the onboard software will see
        for s in DIRECTION_SENSORS:
            ok = bool(meas.valid[s])
            a[f"valid_{s}"][k] = ok
            a[f"meas_{s}"][k] = meas.vectors_b[s] if ok else np.nan
        return meas

    def _decide(self, k: int, q_bi: np.ndarray, q_io: np.ndarray, w: np.ndarray, m: Measurements | None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Per-wheel torque commands and the commanded dipole (before coil saturation) of step ``k``."""
        p, a = self.plan, self.a
        tau_cmd, dip_cmd = np.empty(p.wheels.n), np.empty(3)
        if self.onboard is None:
            a["mode"][k] = stages.decide(k, q_bi, q_io, w, a["wheel_h_meas"][k], bool(p.env[5][k]), p.env[6][k],
                                         float(p.env[7][k]), p.env[8][k], p.ctrl, self.ctrl_state, a["q_bo"][k],
                                         tau_cmd, dip_cmd, a["q_c"][k])
            a["wheel_torque_cmd"][k] = tau_cmd
            return tau_cmd, dip_cmd
        a["q_bo"][k] = quat_product(q_bi, q_io)
        cmd = self.onboard.step(k, read_only(m), self.ctrl_prev)  # no pipeline may change the telemetry
        tau_cmd = np.asarray(cmd.wheel_torque_Nm, dtype=float)
        a["wheel_torque_cmd"][k] = tau_cmd
        a["mode"][k] = cmd.mode
        a["q_c"][k] = 0.0 if cmd.q_c is None else cmd.q_c
        return tau_cmd, np.asarray(cmd.dipole_b_Am2, dtype=float)


def _unit(v: Any) -> np.ndarray:
    b = np.asarray(v, dtype=float)
    return b / np.linalg.norm(b)


def simulate(scenario: Scenario, anomalies: tuple[Any, ...] | list[Any] = (), onboard: Any = None,
             env: Environment | None = None, *, orbit: Any = None, control: bool = True,
             loop: Literal["auto", "compiled", "python"] = "auto") -> Telemetry:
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
    orbit : orbit source or None
        Passed to :func:`testbed.environment.precompute` as ``orbit=`` (an orbit given other than by the
        scenario's TLE); ``None``: the scenario's SGP4 orbit. Not together with ``env``.
    control : bool
        ``False`` switches the controller off (zero commands, ``mode = MODE_OFF``, ``q_c`` NaN): a dynamics-only
        run. Not together with ``onboard``.
    loop : {"auto", "compiled", "python"}
        ``"auto"``: the compiled reference loop when there are no anomaly hooks and no onboard pipeline, else the
        readable Python loop; ``"python"`` forces the readable loop (same telemetry, for reading and tests);
        ``"compiled"`` requires the compiled loop to apply.

    Returns
    -------
    Telemetry
    """
    hooks = list(anomalies)
    if onboard is not None and not control:
        raise ValueError("simulate: control=False switches the reference controller off; it cannot be combined "
                         "with an onboard pipeline (which issues its own commands)")
    if env is not None and orbit is not None:
        raise ValueError("simulate: give env (precomputed) or orbit (to precompute), not both")
    if loop not in ("auto", "compiled", "python"):
        raise ValueError(f"simulate: loop must be 'auto', 'compiled' or 'python', got {loop!r}")
    compiled = loop == "compiled" or (loop == "auto" and not hooks and onboard is None)
    if compiled and (hooks or onboard is not None):
        raise ValueError("simulate: loop='compiled' runs the reference loop only (no anomalies, no onboard)")
    own_env = env is None
    if env is None:
        env = precompute(scenario) if orbit is None else precompute(scenario, orbit=orbit)
    plan = build_plan(scenario, env, control)
    a, out = _allocate(plan)
    if compiled and own_env:
        # the compiled loop reads only the plan's ``env`` tuple: the environment's other arrays (times, velocity,
        # sun, moon, field in EIC, …; ~30 MB for 30 orbits) are freed before it runs (issue 16, memory)
        env = plan.environment = None
    N, dt = plan.n_steps, plan.dt_s
    arng = [np.random.default_rng(s) for s in plan.anomaly_seeds.spawn(max(1, len(hooks)))]
    for i, hk in enumerate(hooks):
        hk.bind(SimContext(scenario, env, N, dt, arng[i], plan.wheels.axes_b))

    if compiled:
        q_bi, w, h_w, theta_w = (x.copy() for x in plan.state0)
        bad = stages.run(q_bi, w, h_w, theta_w, plan.env, plan.sens, plan.ctrl, plan.act, plan.dyn,
                         plan.direction_noise, plan.noise.tacho, out)
        if bad >= 0:
            raise _non_finite(bad, q_bi, w, h_w)
        labels: list[np.ndarray] = []
        star_gyro_done = False
    else:
        rl = _ReadableLoop(plan, a, out, hooks, onboard)
        rl.run()
        labels, star_gyro_done = rl.labels, rl.needs_measurements
    del out
    plan.drop_step_inputs()
    _star_and_gyro(plan, a, star_gyro_done)
    tel = _telemetry(plan, a, hooks, labels, onboard is not None)
    del plan
    release_freed_heap()
    return tel


def release_freed_heap() -> None:
    """Return the heap a run freed (its environment precompute and scratch arrays) to the operating system.

    glibc keeps freed blocks for reuse, so a study worker's resident memory would stay at the simulation's peak
    while its replays run on top of it (issue 16: a 30-orbit worker then peaks above 600 MB). ``malloc_trim(0)``
    (glibc) gives them back; elsewhere this does nothing.
    """
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _star_and_gyro(plan: Plan, a: dict[str, np.ndarray], done: bool) -> None:
    """Star tracker and gyro over all steps at once (nothing in the reference loop depends on them)."""
    sc = plan.scenario.sensors
    if done:
        return
    st = sc.star_tracker
    if st.enabled:
        ok = star_tracker_valid(_unit(st.boresight_b), a["sun_true_b"], a["nadir_true_b"], a["eclipse"],
                                plan.earth_radius, st.sun_exclusion_deg, st.earth_exclusion_deg)
        a["star_q_bi"][ok] = star_tracker_measurement(a["q_bi"][ok], plan.noise.star[ok])
        a["star_valid"][:] = ok
    if sc.gyro.enabled:
        a["gyro"][:] = a["omega_bi_b"] + plan.noise.gyro_bias + plan.noise.gyro_white


def _telemetry(plan: Plan, a: dict[str, np.ndarray], hooks: list[Any], labels: list[np.ndarray],
               closed_loop: bool) -> Telemetry:
    scenario = plan.scenario
    if scenario.disturbances.gravity_gradient:
        a["gg_torque_b"] = gravity_gradient_torque(a["nadir_true_b"], plan.dyn[2], plan.r_norm)
    label_meta = {}
    for i, hk in enumerate(hooks):
        lab = getattr(hk, "label", "") or hk.name
        if f"label_{lab}" in a:
            raise ValueError(f"anomalies: two anomalies share the label {lab!r}; give one a distinct 'label'")
        a[f"label_{lab}"] = labels[i]
        label_meta[lab] = {"target": getattr(hk, "target", ""), "kind": getattr(hk, "kind", ""),
                           "name": hk.name}
        # effect-based channel labels (anomalies.base): the effect ratio of every channel the anomaly touched
        effects = getattr(hk, "effects_", None) or {}
        for ch, ratio in effects.items():
            a[f"effect_{lab}__{ch}"] = np.asarray(ratio, dtype=float)
        if effects:
            label_meta[lab]["channels"] = list(effects)
            label_meta[lab]["label_fraction"] = float(hk.label_fraction)
    st = scenario.sensors.star_tracker
    meta = {
        "format": TELEMETRY_FORMAT,
        "scenario_toml": dumps(scenario),
        "scenario_hash": scenario.content_hash(),
        "seed": scenario.seed,
        "dt_s": plan.dt_s,
        "sigma": {s: plan.sensors[s].sigma for s in DIRECTION_SENSORS},
        "wheel_axes_b": plan.wheels.axes_b.tolist(),
        "star_enabled": bool(st.enabled),
        "star_sigma": st.sigma,
        "gyro_enabled": bool(scenario.sensors.gyro.enabled),
        "labels": label_meta,
        "closed_loop": closed_loop,
        "control": plan.control,
        "versions": {"testbed": testbed_version, "numpy": np.__version__},
    }
    return Telemetry(a, meta)
