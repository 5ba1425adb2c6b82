import numpy as np, anomalies
from testbed.scenario import Scenario
from testbed.environment import precompute
from testbed.simulator import simulate
import fdir
s = Scenario(); env = precompute(s)
for name, kw in [("panel_dipole", {}), ("reflection", {}), ("moon_horizon", {}), ("wheel_failure", {"target": "wheel_y"})]:
    tel = simulate(s, env=env, anomalies=[anomalies.make(name, **kw)])
    act, names = fdir.labels.step_channels(tel)
    eff = {k: tel[k] for k in tel.arrays if k.startswith("effect_")}
    print(name, "label", tel[f"label_{name}"].mean(), {n: act[:, i].mean() for i, n in enumerate(names) if act[:, i].any()},
          {k: (float(np.max(v[np.isfinite(v)])) if np.isfinite(v).any() else None, float(np.median(v[v > 0])) if (v > 0).any() else 0) for k, v in eff.items()},
          "sunlit", (~tel["eclipse"]).mean())
