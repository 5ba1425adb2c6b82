import dataclasses, sys, numpy as np
import anomalies, estimators, fdir
from fdir.detectors import PerfectDetector
from fdir.isolators import PerfectIsolator
from fdir.recovery import Inflate
from estimators.mekf import MEKF
from testbed.scenario import Scenario
from testbed.simulator import simulate
from testbed.metrics import attitude_error_deg, nees
from estimators.run import run as erun
dur = float(sys.argv[1]); seed = int(sys.argv[2])
sc = Scenario(seed=seed)
sc = sc.replace(time=dataclasses.replace(sc.time, n_orbits=None, duration_s=dur))
tel = simulate(sc, anomalies=[anomalies.make("panel_dipole")])
lab, tgt, _ = fdir.step_labels(tel)
def rep(name, hist, fd=None):
    e = attitude_error_deg(tel["q_bo"], hist.q_bo)
    n = nees(tel["q_bo"], tel["omega_bi_b"], hist.q_bo, hist.omega_bi_b, hist.P)
    burn = 300
    print(f"{name:28s} rms {np.sqrt(np.mean(e[burn:]**2)):.4f} p95 {np.percentile(e[burn:],95):.4f} anees {np.mean(n[burn:]):.2f}")
rng = lambda: np.random.default_rng(seed)
rep("mekf", erun(tel, estimators.make("mekf"), rng()))
for nm, fb in [("gm s1.5e-6 t500", MEKF(disturbance_tau_s=500.0, disturbance_sigma_Nm=1.5e-6, torque_psd_Nm2s=1e-17)),
               ("gm s1e-6 t1000", MEKF(disturbance_tau_s=1000.0, disturbance_sigma_Nm=1e-6, torque_psd_Nm2s=1e-17)),
               ("gm s3e-6 t300", MEKF(disturbance_tau_s=300.0, disturbance_sigma_Nm=3e-6, torque_psd_Nm2s=1e-17)),
               ("gm s1.5e-6 t500 +psd", MEKF(disturbance_tau_s=500.0, disturbance_sigma_Nm=1.5e-6)),
               ("inflate x4", None)]:
    pol = Inflate(fallback=fb) if fb is not None else Inflate(scale=4.0)
    pipe = fdir.Pipeline(PerfectDetector(lab), PerfectIsolator(tgt), pol, estimators.make("mekf"), reference=True)
    h, fd = fdir.run(tel, pipe, rng())
    rep(nm, h, fd)
