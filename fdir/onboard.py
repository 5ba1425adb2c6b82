"""The onboard software of the closed loop: FDIR + estimator + controller, driven by measurements only.

:class:`OnboardPipeline` implements :class:`testbed.interfaces.Onboard`: ``testbed.simulator.simulate(scenario,
onboard=OnboardPipeline(...))`` calls its ``step(k, meas, ctrl)`` once per step with that step's
:class:`~testbed.interfaces.Measurements` and the previous step's :class:`~testbed.interfaces.Controls`, and
applies the :class:`~testbed.interfaces.Commands` it returns. Each step:

1. at ``k = 0``, the estimator is reset to the initial estimate (the scenario's configured initial state plus a
   seeded error, as :func:`testbed.replay.initial_estimate` draws it in replay mode, or one given explicitly);
2. the estimator steps on the measurements — a bare :class:`~testbed.interfaces.Estimator` or an
   :class:`fdir.pipeline.Pipeline` (detector → isolator → recovery → estimator);
3. the controller (:class:`testbed.controller.Controller`, thesis §4.3) commands from the **estimate**
   (attitude, rate), the tachometer wheel momenta and the onboard references (modelled eclipse, sun, field,
   orbit rate), so an estimation error moves the true attitude;
4. the body wheel torque is distributed over the wheels (:class:`testbed.actuators.ReactionWheels`).

Nothing here reads the truth: the step sees ``Measurements`` (sensor outputs and onboard models) only, and the
constructor takes the scenario's configuration (controller tuning, onboard inertia, wheel geometry, the
configured initial state), never telemetry. :meth:`OnboardPipeline.history` stacks what it produced
(:class:`OnboardHistory`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimators.run import EstimateHistory
from fdir.pipeline import FdirHistory, Pipeline
from testbed.actuators import ReactionWheels
from testbed.attitude import quat_normalize, quat_to_dcm
from testbed.controller import Controller
from testbed.interfaces import Commands, Controls, Estimate, Measurements
from testbed.replay import initial_estimate
from testbed.scenario import Scenario

__all__ = ["OnboardHistory", "OnboardPipeline"]


@dataclass
class OnboardHistory:
    """What the onboard software produced over one closed-loop run (first axis N = number of steps).

    Attributes
    ----------
    estimates : EstimateHistory
        The estimator's outputs (its ``cpu_s`` is the CPU time of the whole onboard step: FDIR, estimator and
        controller).
    fdir : FdirHistory or None
        The FDIR decisions when the estimator is an :class:`fdir.pipeline.Pipeline`.
    mode : ndarray (N,) of int
        Controller mode (:data:`testbed.controller.MODE_NADIR` / ``MODE_SUN``).
    q_c : ndarray (N, 4)
        Commanded attitude ``q_bo`` (scalar last).
    wheel_torque_Nm : ndarray (N, n_w)
        Commanded motor torque per wheel (N m).
    dipole_b_Am2 : ndarray (N, 3)
        Commanded magnetorquer dipole (A m², body).
    """

    estimates: EstimateHistory
    fdir: FdirHistory | None
    mode: np.ndarray
    q_c: np.ndarray
    wheel_torque_Nm: np.ndarray
    dipole_b_Am2: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(self.mode.shape[0])


class OnboardPipeline:
    """Onboard loop for :func:`testbed.simulator.simulate`: (FDIR +) estimator → controller on the estimate.

    Parameters
    ----------
    estimator : Estimator or fdir.Pipeline
        Anything with ``reset(t_s, q_bo, omega_bi_b, P0)`` and ``step(k, meas, ctrl) -> Estimate``; used as given
        (clone a shared pipeline first, :meth:`fdir.pipeline.Pipeline.clone`).
    scenario : Scenario
        The run's configuration: controller tuning, onboard inertia, wheel geometry, the configured initial
        state and the initial error sizes.
    rng : numpy.random.Generator or None
        Draws the initial estimation error (as :func:`testbed.replay.initial_estimate`); required unless
        ``initial`` is given.
    initial : tuple (q_bo (4,), omega_bi_b (3,), P0 (6, 6)) or None
        An explicit initial estimate instead of the drawn one (rad/s, common covariance convention).

    Attributes
    ----------
    controller : Controller
    wheels : ReactionWheels
    """

    def __init__(self, estimator: Any, scenario: Scenario, rng: np.random.Generator | None = None,
                 initial: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        if not (callable(getattr(estimator, "reset", None)) and callable(getattr(estimator, "step", None))):
            raise TypeError(f"OnboardPipeline.estimator: {type(estimator).__name__} has no reset() and step()")
        if rng is None and initial is None:
            raise ValueError("OnboardPipeline.rng: required to draw the initial estimate (or give initial=)")
        self.estimator = estimator
        self.scenario = scenario
        self.rng = rng
        self.initial = initial
        dt = scenario.time.dt_s
        self.controller = Controller(scenario.controller, scenario.spacecraft.onboard_inertia, dt)
        self.wheels = ReactionWheels(scenario.actuators.wheels, dt)
        self._k: list[int] = []
        self._t: list[float] = []
        self._est: list[Estimate] = []
        self._cmd: list[Commands] = []
        self._cpu: list[float] = []

    def initial_estimate(self, meas: Measurements) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The initial ``(q_bo, omega_bi_b, P0)``: ``initial`` if given, else the configured initial state (ORC
        rate from the onboard orbit rate ``meas.omega_o_rad_s``) with a seeded error of the configured size."""
        if self.initial is not None:
            q, w, P = (np.asarray(a, dtype=float) for a in self.initial)
            if q.shape != (4,) or w.shape != (3,) or P.shape != (6, 6):
                raise ValueError(f"OnboardPipeline.initial: shapes (4,), (3,), (6, 6), got {q.shape}, {w.shape}, "
                                 f"{P.shape}")
            return q, w, P
        init = self.scenario.initial
        q0 = quat_normalize(np.asarray(init.q_bo, dtype=float))
        # ω_bi = ω_bo + A_bo ω_oi with ω_oi = [0, −ω_o, 0] in ORC
        w0 = np.asarray(init.omega_bo_b_rad_s, dtype=float) - quat_to_dcm(q0)[:, 1] * meas.omega_o_rad_s
        return initial_estimate({"q_bo": q0[None], "omega_bi_b": w0[None]}, self.rng,  # type: ignore[arg-type]
                                init.estimate_attitude_error_deg, init.estimate_rate_error_deg_s)

    def step(self, k: int, meas: Measurements, ctrl: Controls) -> Commands:
        """Commands for step ``k``: estimate (with FDIR if the estimator is a pipeline), then control from it."""
        clock = time.process_time
        t0 = clock()
        if not self._k:
            self.estimator.reset(meas.t_s, *self.initial_estimate(meas))
        est = self.estimator.step(k, meas, ctrl)
        out = self.controller.command(k, est.q_bo, est.omega_bi_b, self.wheels.to_body(meas.wheel_h_Nms),
                                      meas.eclipse, meas.refs_o["sun_fine"], meas.omega_o_rad_s, meas.mag_ref_o_T)
        cmd = Commands(self.wheels.distribute(out.wheel_torque_b), out.dipole_b, out.mode, out.q_c)
        self._cpu.append(clock() - t0)
        self._k.append(k)
        self._t.append(meas.t_s)
        self._est.append(est)
        self._cmd.append(cmd)
        return cmd

    def history(self) -> OnboardHistory:
        """Stack the steps run so far (:class:`OnboardHistory`)."""
        if not self._k:
            raise ValueError("OnboardPipeline.history: no step has run")
        inner = self.estimator.estimator if isinstance(self.estimator, Pipeline) else self.estimator
        params = inner.get_params() if hasattr(inner, "get_params") else {}
        est = EstimateHistory.from_estimates(np.asarray(self._k), np.asarray(self._t), self._est,
                                             np.asarray(self._cpu), params, type(inner).__name__)
        fh = self.estimator.history() if isinstance(self.estimator, Pipeline) else None
        return OnboardHistory(
            estimates=est, fdir=fh,
            mode=np.asarray([c.mode for c in self._cmd], dtype=np.int64),
            q_c=np.asarray([c.q_c for c in self._cmd], dtype=float),
            wheel_torque_Nm=np.asarray([c.wheel_torque_Nm for c in self._cmd], dtype=float),
            dipole_b_Am2=np.asarray([c.dipole_b_Am2 for c in self._cmd], dtype=float))

