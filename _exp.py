import dataclasses, sys, numpy as np
import anomalies, estimators, fdir
from fdir.detectors import PerfectDetector
from fdir.isolators import PerfectIsolator
from fdir.recovery import Ignore, Inflate
from testbed.scenario import Scenario
from testbed.simulator import simulate
from testbed.metrics import attitude_error_deg, nees, anees
from estimators.run import run as erun
dur = float(sys.argv[1]) if len(sys.argv) > 1 else 1500.0
seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
sc = Scenario(seed=seed)
sc = sc.replace(time=dataclasses.replace(sc.time, n_orbits=None, duration_s=dur))
tel = simulate(sc, anomalies=[anomalies.make("panel_dipole")])
lab, tgt, _ = fdir.step_labels(tel)
print("labelled", lab.mean(), set(tgt))
def rep(name, hist, fd=None):
    e = attitude_error_deg(tel["q_bo"], hist.q_bo)
    n = nees(tel["q_bo"], tel["omega_bi_b"], hist.q_bo, hist.omega_bi_b, hist.P)
    burn = 300
    x = f"{name:28s} rms {np.sqrt(np.mean(e[burn:]**2)):.4f} p95 {np.percentile(e[burn:],95):.4f} max {e[burn:].max():.3f} anees {np.mean(n[burn:]):.2f}"
    if fd is not None:
        x += f" mag_excl {fd.excluded_mask('mag').sum()} fb {fd.fallback.sum()}"
    print(x)
rng = lambda: np.random.default_rng(seed)
rep("mekf", erun(tel, estimators.make("mekf"), rng()))
rep("mekf-adaptive", erun(tel, estimators.make("mekf-adaptive"), rng()))
rep("mekf-gm", erun(tel, estimators.make("mekf-gm"), rng()))
old_tgt = np.where(lab, "mag", "nominal").astype(object)
for nm, iso, pol in [("old-label ignore mag", PerfectIsolator(old_tgt), Ignore()),
                     ("ignore (torque)", PerfectIsolator(tgt), Ignore()),
                     ("inflate x100", PerfectIsolator(tgt), Inflate()),
                     ("inflate x25", PerfectIsolator(tgt), Inflate(scale=25.0)),
                     ("inflate x400", PerfectIsolator(tgt), Inflate(scale=400.0)),
                     ("inflate adaptive", PerfectIsolator(tgt), Inflate(fallback=estimators.make("mekf-adaptive"))),
                     ("inflate gm", PerfectIsolator(tgt), Inflate(fallback=estimators.make("mekf-gm"))),
                     ]:
    pipe = fdir.Pipeline(PerfectDetector(lab), iso, pol, estimators.make("mekf"), reference=True)
    h, fd = fdir.run(tel, pipe, rng())
    rep(nm, h, fd)
