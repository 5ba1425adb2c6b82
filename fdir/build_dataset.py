"""``python -m fdir.build_dataset``: simulate the labelled runs and write the Parquet training database.

Defaults (one training seed, one orbit per run, every anomaly; ~50 runs) build in a few minutes on 2 cores;
``--seeds 0 1 2 ... --orbits N`` for thesis scale. Seeds are indices: the scenario seeds are 10,000 + i
(training) and 20,000 + i (the nominal runs that fit the DMD predictor and the LOF), disjoint from the
evaluation seeds of the studies (see :mod:`fdir.dataset`).
"""

from __future__ import annotations

import argparse
import time

from fdir.dataset import FIT_SEED_OFFSET, TRAIN_SEED_OFFSET, build


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m fdir.build_dataset", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/fdir/dataset", help="output directory (default %(default)s)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help=f"training seed indices (scenario seed = {TRAIN_SEED_OFFSET} + i; default 0)")
    p.add_argument("--fit-seeds", type=int, nargs="+", default=[0],
                   help=f"seed indices of the nominal runs fitting DMD/LOF (seed = {FIT_SEED_OFFSET} + i)")
    p.add_argument("--orbits", type=float, default=1.0, help="run length in orbits (default 1)")
    p.add_argument("--duration-s", type=float, default=None, help="run length in seconds (overrides --orbits)")
    p.add_argument("--anomalies", nargs="+", default=None,
                   help="anomaly registry names to include (default all; 'nominal' for the nominal run)")
    p.add_argument("--estimator", default="mekf", help="estimator of the innovation features (default mekf)")
    p.add_argument("--n-jobs", type=int, default=2, help="parallel workers (default 2)")
    p.add_argument("--no-resume", action="store_true", help="recompute runs already present")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    m = build(a.out, seeds=a.seeds, n_orbits=a.orbits, fit_seeds=a.fit_seeds, names=a.anomalies,
              estimator=a.estimator, n_jobs=a.n_jobs, duration_s=a.duration_s, resume=not a.no_resume)
    n_rows = sum(r["n_steps"] for r in m["runs"])
    n_anom = sum(r["n_anomalous"] for r in m["runs"])
    print(f"{len(m['runs'])} runs, {n_rows} rows ({n_anom} anomalous), {len(m['columns'])} features; "
          f"feature hash {m['feature_hash']}, data hash {m['data_hash']}; {time.perf_counter() - t0:.1f} s "
          f"-> {a.out}")
    return m


if __name__ == "__main__":
    main()
