"""Module-level (picklable) callables for the runner tests."""

import dataclasses
import os
from pathlib import Path

import numpy as np

from testbed.attitude import angle_between_attitudes_deg
from testbed.scenario import Scenario
from testbed.simulator import simulate


def short_scenario(duration_s: float = 40.0) -> Scenario:
    s = Scenario()
    return s.replace(time=dataclasses.replace(s.time, duration_s=duration_s))


def simulate_cell(cell):
    return simulate(cell.scenario.replace(seed=cell.seed))


def evaluate(cell, pipeline, tel):
    """A toy pipeline: the pointing error of the reference loop, scaled by a pipeline parameter."""
    log = os.environ.get("TESTBED_EVAL_LOG")
    if log:
        Path(log, f"{cell.key}_{pipeline.name}_{os.getpid()}_{np.random.default_rng().integers(1 << 60)}").touch()
    if pipeline.params.get("fail"):
        raise RuntimeError("this pipeline always fails")
    if os.environ.get("TESTBED_EVAL_FAIL") == pipeline.name:  # a failure that a later run no longer has
        raise RuntimeError(f"{pipeline.name} fails while TESTBED_EVAL_FAIL names it")
    need = pipeline.params.get("needs_module")
    if need:  # a pipeline whose code lives in a plug-in module: the worker must have imported it
        import sys

        if need not in sys.modules:
            raise RuntimeError(f"unknown estimator: plug-in module {need} not imported in this worker")
        return {"rms_deg": float(sys.modules[need].VALUE), "worker_pid": os.getpid()}
    err = angle_between_attitudes_deg(tel["q_bo"], tel["q_c"]) * pipeline.params.get("scale", 1.0)
    return {"rms_deg": float(np.sqrt(np.mean(err**2))), "mag_mean": float(np.nanmean(tel["meas_mag"][:, 0])),
            "cpu_us_per_step": 1.0}
