#!/usr/bin/env python3
"""Basilisk reference trajectory and speed benchmark for the dynamics oracle.

Runs ONLY in a separate Basilisk virtual environment (never the project's own
environment; ``bsk`` pins sgp4/numpy/pandas/tqdm versions) and imports no project
package::

    python3 -m venv /opt/bsk-venv && /opt/bsk-venv/bin/pip install bsk numpy
    /opt/bsk-venv/bin/python tools/basilisk_reference.py --out tests/data/basilisk_gg_reference.npz
    /opt/bsk-venv/bin/python tools/basilisk_reference.py --benchmark [--seconds 5671]

Reference case (default mode)
    Rigid body, J = diag(0.4, 0.45, 0.3) kg m^2, m = 20 kg, point-mass Earth
    (``gravBodyFactory().createEarth()``, mu read back from Basilisk), gravity-gradient
    effector only, RK4 (``svIntegratorRK4``) with a 0.1 s step, 5800 s, circular orbit
    a = 6,875,000 m, i = 97.4 deg, RAAN = 275 deg, argument of latitude 30 deg at t = 0,
    sigma_BN(0) = [0.1, -0.2, 0.3], omega_BN_B(0) = [1e-3, -2e-3, 1.5e-3] rad/s.
    Saved every 10 s: t_s, sigma_BN, dcm_BN, omega_BN_B, r_BN_N_m, v_BN_N_m_s.

    After the run the script checks the result independently (``--no-check`` skips):
    its own quaternion RK4 of the same equations, the MRP->DCM formula against
    Basilisk's ``RigidBodyKinematics.MRP2C``, the closed-form gravity-gradient torque,
    the circular-orbit closed form, and the conserved Jacobi integral of a rigid body
    on a circular orbit.  Check figures are stored in the file (``check_*``).

Benchmark (``--benchmark``)
    Same body + gravity gradient + three reaction wheels (spin axes body x, y, z,
    Js = 88.1e-6 kg m^2, ``simIncludeRW.rwFactory`` 'custom' wheels, balanced, no
    friction, no torque limit) with constant small motor torques.  Basilisk integrates
    a spacecraft with one fixed step per call of the task that holds it, so the
    spacecraft and the gravity-gradient effector sit in a 0.1 s task (0.1 s RK4 steps)
    and the reaction-wheel effector (which reads the motor-torque command message and
    writes the wheel-speed message) plus the state/wheel-speed recorders sit in a 1 s
    task of the same process.  Only ``ExecuteSimulation()`` is timed; one JSON line is
    printed.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import shlex
import sys
import time

import numpy as np
from Basilisk import __version__ as BSK_VERSION
from Basilisk.architecture import messaging
from Basilisk.simulation import (
    GravityGradientEffector,
    reactionWheelStateEffector,
    spacecraft,
    svIntegrators,
)
from Basilisk.utilities import SimulationBaseClass, macros, simIncludeGravBody, simIncludeRW

# ----------------------------------------------------------------------------- case
INERTIA = np.diag([0.4, 0.45, 0.3])  # kg m^2, about the centre of mass, body axes
MASS_KG = 20.0
A_M = 6_875_000.0
INC_DEG = 97.4
RAAN_DEG = 275.0
ARGLAT_DEG = 30.0
SIGMA0 = np.array([0.1, -0.2, 0.3])
OMEGA0 = np.array([1e-3, -2e-3, 1.5e-3])  # rad/s, body frame
DT_INTEG_S = 0.1
DURATION_S = 5800.0
DT_RECORD_S = 10.0

WHEEL_JS = 88.1e-6  # kg m^2 (benchmark)
WHEEL_TORQUE_NM = np.array([1e-6, -2e-6, 1.5e-6])  # constant benchmark motor torques
BENCH_TASK_S = 1.0


# ----------------------------------------------------------------------------- math
def circular_orbit_rv(mu: float, a: float, inc_deg: float, raan_deg: float, u_deg: float):
    """Inertial r, v of a circular orbit (own formula, independent of Basilisk)."""
    i, raan, u = np.radians([inc_deg, raan_deg, u_deg])
    cO, sO, ci, si, cu, su = np.cos(raan), np.sin(raan), np.cos(i), np.sin(i), np.cos(u), np.sin(u)
    p_hat = np.array([cO * cu - sO * su * ci, sO * cu + cO * su * ci, su * si])
    q_hat = np.array([-cO * su - sO * cu * ci, -sO * su + cO * cu * ci, cu * si])
    return a * p_hat, np.sqrt(mu / a) * q_hat


def skew(x):
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


def mrp_to_dcm(sigma):
    """[BN] from MRP sigma_BN (standard formula; invariant under the shadow-set switch).

    C = I + (8 [s]^2 - 4 (1 - s.s) [s]) / (1 + s.s)^2 ; maps N components to B components.
    Works on (3,) or (N, 3).
    """
    s = np.atleast_2d(np.asarray(sigma, dtype=float))
    ss = np.einsum("ij,ij->i", s, s)
    sk = np.zeros((len(s), 3, 3))
    sk[:, 0, 1], sk[:, 0, 2], sk[:, 1, 2] = -s[:, 2], s[:, 1], -s[:, 0]
    sk[:, 1, 0], sk[:, 2, 0], sk[:, 2, 1] = s[:, 2], -s[:, 1], s[:, 0]
    c = np.eye(3) + (8.0 * sk @ sk - 4.0 * (1.0 - ss)[:, None, None] * sk) / ((1.0 + ss) ** 2)[:, None, None]
    return c[0] if np.ndim(sigma) == 1 else c


def mrp_to_quat(sigma):
    """Scalar-first quaternion of the same rotation as MRP sigma (q = [1-s^2, 2 s]/(1+s^2))."""
    ss = float(sigma @ sigma)
    return np.concatenate([[1.0 - ss], 2.0 * sigma]) / (1.0 + ss)


def quat_to_dcm(q):
    """[BN] from a scalar-first quaternion (attitude of B relative to N)."""
    q0, q1, q2, q3 = q / np.linalg.norm(q)
    return np.array(
        [
            [q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 + q0 * q3), 2 * (q1 * q3 - q0 * q2)],
            [2 * (q1 * q2 - q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 + q0 * q1)],
            [2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3],
        ]
    )


def gg_torque_B(mu, r_N, dcm_BN, inertia):
    r_B = dcm_BN @ r_N
    rn = np.linalg.norm(r_B)
    return 3.0 * mu / rn**5 * np.cross(r_B, inertia @ r_B)


def rotation_angle_between(c1, c2):
    """Angle (rad) of c1 c2^T for stacks of DCMs, robust near zero."""
    d = np.einsum("nij,nkj->nik", c1, c2) - np.eye(3)
    # for small angles ||C - I||_F = 2 sqrt(2) sin(theta/2) ~ sqrt(2) theta
    return np.linalg.norm(d, axis=(1, 2)) / np.sqrt(2.0)


def own_rk4(mu, r0, v0, q0, w0, inertia, dt, n_steps, every, gravity_gradient=True):
    """Independent plain-float RK4: two-body orbit + quaternion kinematics + Euler's equations
    with the gravity-gradient torque (diagonal inertia).  State returned every `every` steps as
    rows [r(3), v(3), q(4, scalar first), w(3)]."""
    j1, j2, j3 = float(inertia[0, 0]), float(inertia[1, 1]), float(inertia[2, 2])
    k_gg = 3.0 * mu if gravity_gradient else 0.0

    def f(x):
        rx, ry, rz, vx, vy, vz, q0_, q1, q2, q3, wx, wy, wz = x
        rr = rx * rx + ry * ry + rz * rz
        rn = rr**0.5
        g = -mu / (rr * rn)
        # [BN] rows from the quaternion (same convention as quat_to_dcm)
        s0, s1, s2, s3 = q0_ * q0_, q1 * q1, q2 * q2, q3 * q3
        bx = (s0 + s1 - s2 - s3) * rx + 2 * (q1 * q2 + q0_ * q3) * ry + 2 * (q1 * q3 - q0_ * q2) * rz
        by = 2 * (q1 * q2 - q0_ * q3) * rx + (s0 - s1 + s2 - s3) * ry + 2 * (q2 * q3 + q0_ * q1) * rz
        bz = 2 * (q1 * q3 + q0_ * q2) * rx + 2 * (q2 * q3 - q0_ * q1) * ry + (s0 - s1 - s2 + s3) * rz
        c = k_gg / (rr * rr * rn)
        tx = c * (j3 - j2) * by * bz
        ty = c * (j1 - j3) * bz * bx
        tz = c * (j2 - j1) * bx * by
        return (
            vx,
            vy,
            vz,
            g * rx,
            g * ry,
            g * rz,
            0.5 * (-q1 * wx - q2 * wy - q3 * wz),
            0.5 * (q0_ * wx + q2 * wz - q3 * wy),
            0.5 * (q0_ * wy + q3 * wx - q1 * wz),
            0.5 * (q0_ * wz + q1 * wy - q2 * wx),
            (tx - (j3 - j2) * wy * wz) / j1,
            (ty - (j1 - j3) * wz * wx) / j2,
            (tz - (j2 - j1) * wx * wy) / j3,
        )

    x = tuple(float(v) for v in np.concatenate([r0, v0, q0, w0]))
    out = [x]
    h2, h6 = 0.5 * dt, dt / 6.0
    for k in range(1, n_steps + 1):
        k1 = f(x)
        k2 = f(tuple(a + h2 * b for a, b in zip(x, k1, strict=True)))
        k3 = f(tuple(a + h2 * b for a, b in zip(x, k2, strict=True)))
        k4 = f(tuple(a + dt * b for a, b in zip(x, k3, strict=True)))
        x = [a + h6 * (b + 2.0 * c_ + 2.0 * d + e) for a, b, c_, d, e in zip(x, k1, k2, k3, k4, strict=True)]
        qn = (x[6] ** 2 + x[7] ** 2 + x[8] ** 2 + x[9] ** 2) ** 0.5
        x[6:10] = [q / qn for q in x[6:10]]
        x = tuple(x)
        if k % every == 0:
            out.append(x)
    return np.array(out)


# ----------------------------------------------------------------------------- basilisk setup
def build_sim(dyn_dt_s: float, with_wheels: bool, msg_dt_s: float | None = None):
    """Return (sim, handles) for the rigid-body + gravity-gradient (+ 3 RW) case."""
    sim = SimulationBaseClass.SimBaseClass()
    proc = sim.CreateNewProcess("dynProcess")
    proc.addTask(sim.CreateNewTask("dynTask", macros.sec2nano(dyn_dt_s)))
    msg_task = "dynTask"
    if msg_dt_s is not None:
        proc.addTask(sim.CreateNewTask("msgTask", macros.sec2nano(msg_dt_s)))
        msg_task = "msgTask"

    sc = spacecraft.Spacecraft()
    sc.ModelTag = "bskSat"
    sc.hub.mHub = MASS_KG
    sc.hub.r_BcB_B = [[0.0], [0.0], [0.0]]
    sc.hub.IHubPntBc_B = INERTIA.tolist()

    grav = simIncludeGravBody.gravBodyFactory()
    earth = grav.createEarth()  # point mass, no data files, no SPICE: Earth sits at the origin of N
    earth.isCentralBody = True
    grav.addBodiesTo(sc)
    mu = float(earth.mu)

    integ = svIntegrators.svIntegratorRK4(sc)
    sc.setIntegrator(integ)
    sim.AddModelToTask("dynTask", sc, 10)

    gg = GravityGradientEffector.GravityGradientEffector()
    gg.ModelTag = "gravityGradient"
    gg.addPlanetName(earth.planetName)
    sc.addDynamicEffector(gg)
    sim.AddModelToTask("dynTask", gg, 9)

    r0, v0 = circular_orbit_rv(mu, A_M, INC_DEG, RAAN_DEG, ARGLAT_DEG)
    sc.hub.r_CN_NInit = r0.reshape(3, 1).tolist()
    sc.hub.v_CN_NInit = v0.reshape(3, 1).tolist()
    sc.hub.sigma_BNInit = SIGMA0.reshape(3, 1).tolist()
    sc.hub.omega_BN_BInit = OMEGA0.reshape(3, 1).tolist()

    h = dict(sc=sc, gg=gg, earth=earth, integ=integ, grav=grav, mu=mu, r0=r0, v0=v0, msg_task=msg_task)
    if with_wheels:
        rw_factory = simIncludeRW.rwFactory()
        for axis in np.eye(3):
            rw_factory.create(
                "custom",
                axis.tolist(),
                Js=WHEEL_JS,
                Omega=0.0,
                useMaxTorque=False,
                RWModel=messaging.BalancedWheels,
            )
        rw_eff = reactionWheelStateEffector.ReactionWheelStateEffector()
        rw_factory.addToSpacecraft("reactionWheels", rw_eff, sc)
        sim.AddModelToTask(msg_task, rw_eff, 20)
        cmd = messaging.ArrayMotorTorqueMsgPayload()
        cmd.motorTorque = WHEEL_TORQUE_NM.tolist()
        cmd_msg = messaging.ArrayMotorTorqueMsg().write(cmd)
        rw_eff.rwMotorCmdInMsg.subscribeTo(cmd_msg)
        h.update(rw_factory=rw_factory, rw_eff=rw_eff, cmd_msg=cmd_msg)
    return sim, h


# ----------------------------------------------------------------------------- reference
def run_reference(out_path: str, do_check: bool) -> None:
    sim, h = build_sim(DT_INTEG_S, with_wheels=False)
    sc, gg, mu = h["sc"], h["gg"], h["mu"]
    rec = sc.scStateOutMsg.recorder(macros.sec2nano(DT_RECORD_S))
    gg_rec = gg.gravityGradientOutMsg.recorder(macros.sec2nano(DT_RECORD_S))
    sim.AddModelToTask("dynTask", rec, 1)
    sim.AddModelToTask("dynTask", gg_rec, 1)
    sim.InitializeSimulation()
    sim.ConfigureStopTime(macros.sec2nano(DURATION_S))
    wall0 = time.perf_counter()
    sim.ExecuteSimulation()
    wall = time.perf_counter() - wall0

    t_ns = np.asarray(rec.times(), dtype=np.int64)
    t_s = t_ns * 1e-9
    n_expected = round(DURATION_S / DT_RECORD_S) + 1
    expected = np.arange(n_expected, dtype=np.int64) * macros.sec2nano(DT_RECORD_S)
    if len(t_ns) != n_expected or not np.array_equal(t_ns, expected):
        raise RuntimeError(f"unexpected record times: {len(t_ns)} samples, last {t_ns[-3:]}")
    sigma = np.asarray(rec.sigma_BN, dtype=float)
    omega = np.asarray(rec.omega_BN_B, dtype=float)
    r_N = np.asarray(rec.r_BN_N, dtype=float)
    v_N = np.asarray(rec.v_BN_N, dtype=float)
    dcm = mrp_to_dcm(sigma)
    gg_torque = np.asarray(gg_rec.gravityGradientTorque_B, dtype=float)
    sigma_norm = np.linalg.norm(sigma, axis=1)
    # Basilisk switches to the shadow set when |sigma| > 1; detect jumps between samples
    n_switch_samples = int(np.sum(np.linalg.norm(np.diff(sigma, axis=0), axis=1) > 0.5))

    if not (
        np.allclose(sigma[0], SIGMA0)
        and np.allclose(omega[0], OMEGA0)
        and np.allclose(r_N[0], h["r0"])
        and np.allclose(v_N[0], h["v0"])
    ):
        raise RuntimeError("first recorded sample is not the initial state")

    checks: dict[str, float] = {}
    if do_check:
        checks = check_reference(mu, t_s, sigma, dcm, omega, r_N, v_N, gg_torque, h["r0"], h["v0"])

    meta = {
        "bsk_version": BSK_VERSION,
        "numpy_version": np.__version__,
        "python_version": platform.python_version(),
        "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
        "date_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "description": (
            "Basilisk rigid body + point-mass Earth gravity + gravity-gradient torque only, RK4 0.1 s, "
            "5800 s, recorded every 10 s. sigma_BN is Basilisk's MRP (body B relative to inertial N); "
            "Basilisk switches to the shadow set when |sigma|>1, so sigma_BN may jump between samples; "
            "dcm_BN (from sigma, switch-invariant) maps N components to B components: x_B = dcm_BN @ x_N. "
            "N is Basilisk's inertial frame with the Earth point mass at its origin."
        ),
    }
    np.savez_compressed(
        out_path,
        t_s=t_s,
        sigma_BN=sigma,
        dcm_BN=dcm,
        omega_BN_B=omega,
        r_BN_N_m=r_N,
        v_BN_N_m_s=v_N,
        gg_torque_B_Nm=gg_torque,
        r0_N_m=h["r0"],
        v0_N_m_s=h["v0"],
        sigma0_BN=SIGMA0,
        omega0_BN_B=OMEGA0,
        mu_m3_s2=np.float64(mu),
        inertia_kg_m2=INERTIA,
        mass_kg=np.float64(MASS_KG),
        dt_integration_s=np.float64(DT_INTEG_S),
        dt_record_s=np.float64(DT_RECORD_S),
        duration_s=np.float64(DURATION_S),
        orbit_elements=np.array([A_M, INC_DEG, RAAN_DEG, ARGLAT_DEG]),
        orbit_elements_names=np.array("a_m, inclination_deg, raan_deg, arg_latitude_deg_at_t0"),
        integrator=np.array("svIntegratorRK4"),
        sigma_may_switch=np.array(True),
        n_sigma_switches_between_samples=np.int64(n_switch_samples),
        **{k: np.array(v) for k, v in meta.items()},
        **{f"check_{k}": np.float64(v) for k, v in checks.items()},
    )
    summary = {
        "out": out_path,
        "samples": len(t_s),
        "mu_m3_s2": mu,
        "bsk_version": BSK_VERSION,
        "execute_wall_s": round(wall, 3),
        "max_sigma_norm": float(sigma_norm.max()),
        "n_sigma_switches_between_samples": n_switch_samples,
        **{f"check_{k}": v for k, v in checks.items()},
    }
    print(json.dumps(summary))


def check_reference(mu, t_s, sigma, dcm, omega, r_N, v_N, gg_torque, r0, v0) -> dict[str, float]:
    from Basilisk.utilities import RigidBodyKinematics as rbk

    c: dict[str, float] = {}
    # 1. our MRP->DCM formula vs Basilisk's own, orthonormality
    c["dcm_vs_rbk_MRP2C_max_abs"] = float(
        max(np.abs(dcm[k] - np.array(rbk.MRP2C(sigma[k]))).max() for k in range(len(sigma)))
    )
    c["dcm_orthonormality_max_abs"] = float(np.abs(np.einsum("nij,nkj->nik", dcm, dcm) - np.eye(3)).max())
    # shadow-set invariance of the formula
    s_sh = -sigma / np.sum(sigma**2, axis=1, keepdims=True)
    c["dcm_shadow_set_invariance_max_abs"] = float(np.abs(mrp_to_dcm(s_sh) - dcm).max())

    # 2. circular orbit closed form
    n = np.sqrt(mu / A_M**3)
    p_hat, q_hat = r0 / A_M, v0 / np.linalg.norm(v0)
    ang = n * t_s
    r_cf = A_M * (np.cos(ang)[:, None] * p_hat + np.sin(ang)[:, None] * q_hat)
    c["orbit_vs_closed_form_max_m"] = float(np.linalg.norm(r_N - r_cf, axis=1).max())

    # 3. closed-form gravity-gradient torque 3mu/r^5 r_B x (J r_B) vs Basilisk's output message
    #    (also a check of the [BN] convention: r_B = dcm_BN @ r_N)
    tau_cf = np.array([gg_torque_B(mu, r_N[k], dcm[k], INERTIA) for k in range(len(t_s))])
    c["gg_torque_msg_vs_closed_form_max_rel"] = float(
        np.linalg.norm(gg_torque - tau_cf, axis=1).max() / np.linalg.norm(tau_cf, axis=1).max()
    )
    # continuity of the DCM across MRP shadow-set switches (sigma jumps, [BN] must not)
    c["max_rotation_between_samples_deg"] = float(np.degrees(rotation_angle_between(dcm[1:], dcm[:-1]).max()))

    # 4. energies: rotational KE + GG potential (not an invariant: the orbit turns r_hat), and the
    #    Jacobi integral of a rigid body on a circular Keplerian orbit (an exact invariant):
    #    J = 1/2 w.Iw + 3mu/(2r^3) rh_B.I.rh_B - n * h_hat_N . ([NB] I w)
    r_B = np.einsum("nij,nj->ni", dcm, r_N)
    rn = np.linalg.norm(r_N, axis=1)
    rh_B = r_B / rn[:, None]
    ke = 0.5 * np.einsum("ni,ij,nj->n", omega, INERTIA, omega)
    v_gg = 1.5 * mu / rn**3 * np.einsum("ni,ij,nj->n", rh_B, INERTIA, rh_B)
    h_hat = np.cross(r0, v0) / np.linalg.norm(np.cross(r0, v0))
    H_N = np.einsum("nji,nj->ni", dcm, omega @ INERTIA.T)  # [NB] = [BN]^T
    jac = ke + v_gg - n * H_N @ h_hat
    c["ke_plus_gg_potential_rel_variation"] = float(np.ptp(ke + v_gg) / np.mean(ke + v_gg))
    c["jacobi_integral_rel_drift"] = float(np.abs(jac - jac[0]).max() / np.abs(jac[0]))
    c["rotational_ke_rel_variation"] = float(np.ptp(ke) / np.mean(ke))
    c["angular_momentum_norm_rel_variation"] = float(
        np.ptp(np.linalg.norm(H_N, axis=1)) / np.linalg.norm(H_N[0])
    )
    c["orbit_energy_rel_drift"] = float(np.ptp(0.5 * np.sum(v_N**2, axis=1) - mu / rn) / (mu / (2 * A_M)))

    # 5. independent RK4 (quaternions, own formulas) of the same equations, same 0.1 s step
    every = round(DT_RECORD_S / DT_INTEG_S)
    n_steps = round(DURATION_S / DT_INTEG_S)
    x = own_rk4(mu, r0, v0, mrp_to_quat(SIGMA0), OMEGA0, INERTIA, DT_INTEG_S, n_steps, every)
    dcm_own = np.array([quat_to_dcm(q) for q in x[:, 6:10]])
    c["own_rk4_attitude_max_deg"] = float(np.degrees(rotation_angle_between(dcm, dcm_own).max()))
    c["own_rk4_omega_max_abs_rad_s"] = float(np.abs(omega - x[:, 10:13]).max())
    c["own_rk4_position_max_m"] = float(np.linalg.norm(r_N - x[:, 0:3], axis=1).max())
    # how much the gravity gradient matters: the same body propagated torque-free
    x_free = own_rk4(
        mu, r0, v0, mrp_to_quat(SIGMA0), OMEGA0, INERTIA, DT_INTEG_S, n_steps, every, gravity_gradient=False
    )
    dcm_free = np.array([quat_to_dcm(q) for q in x_free[:, 6:10]])
    c["torque_free_vs_reference_max_deg"] = float(
        np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", dcm, dcm_free) - 1.0) / 2.0, -1.0, 1.0)).max())
    )
    c["total_rotation_deg_vs_initial"] = float(
        np.degrees(np.arccos(np.clip((np.trace(dcm[-1] @ dcm[0].T) - 1.0) / 2.0, -1.0, 1.0)))
    )
    return c


# ----------------------------------------------------------------------------- benchmark
def run_benchmark(seconds: float) -> None:
    sim, h = build_sim(DT_INTEG_S, with_wheels=True, msg_dt_s=BENCH_TASK_S)
    sc, rw_eff = h["sc"], h["rw_eff"]
    rec = sc.scStateOutMsg.recorder(macros.sec2nano(BENCH_TASK_S))
    rw_rec = rw_eff.rwSpeedOutMsg.recorder(macros.sec2nano(BENCH_TASK_S))
    sim.AddModelToTask("msgTask", rec, 1)
    sim.AddModelToTask("msgTask", rw_rec, 1)
    sim.InitializeSimulation()
    sim.ConfigureStopTime(macros.sec2nano(seconds))
    t0 = time.perf_counter()
    sim.ExecuteSimulation()
    wall = time.perf_counter() - t0
    # sanity: wheel speed follows Omega_dot = u/Js - gs.omega_dot (small); just report the end value
    omega_rw_end = np.asarray(rw_rec.wheelSpeeds)[-1, :3]
    print(
        json.dumps(
            {
                "case": "basilisk_rigid_gg_3rw",
                "sim_seconds": seconds,
                "wall_s": round(wall, 4),
                "sim_s_per_wall_s": round(seconds / wall, 1),
                "dt_integration_s": DT_INTEG_S,
                "task_rate_msgs_s": BENCH_TASK_S,
                "samples_recorded": len(rec.times()),
                "wheel_speed_end_rad_s": [round(float(w), 6) for w in omega_rw_end],
                "bsk_version": BSK_VERSION,
                "python": platform.python_version(),
            }
        )
    )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="tests/data/basilisk_gg_reference.npz", help="reference .npz path")
    p.add_argument("--no-check", action="store_true", help="skip the independent checks of the reference")
    p.add_argument("--benchmark", action="store_true", help="time the rigid+GG+3RW case instead")
    p.add_argument("--seconds", type=float, default=5671.0, help="benchmark simulated seconds")
    a = p.parse_args(argv)
    if a.benchmark:
        run_benchmark(a.seconds)
    else:
        run_reference(a.out, not a.no_check)


if __name__ == "__main__":
    main()
