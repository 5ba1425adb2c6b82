"""The estimator contract checks, runnable on any estimator: ``python -m estimators.check module:Class``.

One implementation, used twice: ``tests/test_common.py`` runs every check on every registered estimator (built-in,
plug-in module or entry point), and the command line runs them on a user's class::

    python -m estimators.check my_package.my_module:MyEstimator [--param name=value ...] [--steps 60]
    python -m estimators.check mekf                          # a registered name
    python -m estimators.check my-name --plugin my_module      # a name a plug-in module registers

It prints one line per check (``PASS`` / ``FAIL`` with the reason) and exits with status 0 when all pass, 1 when
one fails, 2 for a usage error (a spec that does not import, a bad ``--param``).

The contract (DESIGN.md "Plug-in interfaces", docs/plugging-in.md): sklearn-style configuration (``get_params``
gives back what ``__init__`` got, ``clone`` makes an equal fresh copy, no running state before ``reset``), ``reset``
validates ``P0`` (a non-symmetric, singular or wrongly shaped ``P0`` is rejected with a ``ValueError`` naming
``P0``), ``step`` returns an :class:`~testbed.interfaces.Estimate` with a unit quaternion, a (3,) rate and a
symmetric positive definite 6×6 covariance, finite NIS ≥ 0, weights in [0, 1], is deterministic, survives a step
without any valid measurement, and leaves out a measurement flagged valid but NaN/Inf, naming it in
``Estimate.extra["rejected"]``.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from testbed.interfaces import DIRECTION_SENSORS, Estimate, Estimator

__all__ = [
    "CHECKS",
    "N_STEPS",
    "CheckResult",
    "ContractError",
    "check_bad_P0",
    "check_estimate",
    "check_non_finite_measurement",
    "check_protocol",
    "check_steps",
    "check_without_measurement",
    "contract_start",
    "contract_telemetry",
    "main",
    "run_checks",
]

N_STEPS = 60  # steps of each contract run: enough to cross propagation and updates, cheap
UNIT_TOL = 1e-12  # |q| − 1 after renormalisation (round-off)
SYM_TOL = 1e-12  # relative asymmetry of a published covariance (round-off of symmetric products)

Factory = Callable[[], Any]


class ContractError(AssertionError):
    """An estimator breaks the contract (the message names the check, the step and the field)."""


def _require(cond: Any, message: str) -> None:
    if not cond:
        raise ContractError(message)


def contract_telemetry(n_steps: int = N_STEPS) -> Any:
    """A short telemetry of the thesis scenario (reference loop): the input of every check."""
    from testbed.scenario import Scenario
    from testbed.simulator import simulate

    s = Scenario()
    return simulate(s.replace(time=dataclasses.replace(s.time, duration_s=float(n_steps))))


def contract_start(telemetry: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The seeded initial estimate (5°, 0.01°/s from the truth) every check starts from."""
    from testbed.replay import initial_estimate

    return initial_estimate(telemetry, np.random.default_rng(0), 5.0, 0.01)


def _reset(est: Any, telemetry: Any, start: tuple) -> None:
    q0, w0, P0 = start
    est.reset(float(telemetry["t_s"][0]), q0, w0, P0)


def _n(telemetry: Any) -> int:
    return len(telemetry["t_s"])


def check_estimate(e: Any, where: str) -> None:
    """One published estimate against the contract (shapes, unit quaternion, SPD covariance, NIS, weights)."""
    _require(isinstance(e, Estimate), f"{where}: step must return a testbed.interfaces.Estimate, got {type(e)}")
    _require(np.shape(e.q_bo) == (4,) and np.shape(e.omega_bi_b) == (3,) and np.shape(e.P) == (6, 6),
             f"{where}: shapes q_bo {np.shape(e.q_bo)} (want (4,)), omega_bi_b {np.shape(e.omega_bi_b)} (want (3,)),"
             f" P {np.shape(e.P)} (want (6, 6))")
    _require(np.all(np.isfinite(e.q_bo)) and np.all(np.isfinite(e.omega_bi_b)) and np.all(np.isfinite(e.P)),
             f"{where}: non-finite q_bo, omega_bi_b or P")
    _require(abs(np.linalg.norm(e.q_bo) - 1.0) < UNIT_TOL, f"{where}: q_bo not unit (|q| = {np.linalg.norm(e.q_bo)!r})")
    P = np.asarray(e.P, dtype=float)
    _require(np.abs(P - P.T).max() <= SYM_TOL * np.abs(P).max(), f"{where}: P not symmetric")
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        raise ContractError(f"{where}: P not positive definite") from None
    for name, nis in e.nis.items():
        _require(np.isfinite(nis) and nis >= 0.0, f"{where}: nis[{name!r}] = {nis!r} (want finite and >= 0)")
        _require(np.shape(e.innovations[name]) == (3,) and np.shape(e.S[name]) == (3, 3),
                 f"{where}: innovations[{name!r}] must be (3,) and S[{name!r}] (3, 3)")
    for name, w in e.weights.items():
        _require(0.0 <= w <= 1.0, f"{where}: weights[{name!r}] = {w!r} outside [0, 1]")


def check_protocol(factory: Factory, telemetry: Any = None, start: Any = None) -> None:
    """The Estimator protocol and the sklearn-style configuration (get_params, clone, no state before reset)."""
    from estimators._base import clone

    est = factory()
    _require(isinstance(est, Estimator), f"protocol: {type(est).__name__} lacks reset/step of testbed.interfaces."
             "Estimator")
    _require(hasattr(est, "get_params"), "protocol: no get_params() (derive from estimators.EstimatorBase)")
    params = est.get_params()
    twin = clone(est)
    _require(type(twin) is type(est) and twin is not est, "protocol: clone() must make a new object of the same class")
    _require(repr(twin.get_params()) == repr(params), "protocol: clone() changed the configuration")
    running = [k for k in vars(est) if k.endswith("_")] if hasattr(est, "__dict__") else []
    _require(not running, f"protocol: running state {running} exists before reset (set it in reset)")


def check_steps(factory: Factory, telemetry: Any, start: Any) -> None:
    """Every step's estimate is valid, and two runs on the same inputs are identical."""
    runs = []
    n = _n(telemetry)
    for _ in range(2):
        est = factory()
        _reset(est, telemetry, start)
        out = [est.step(k, telemetry.measurements(k), telemetry.controls(k - 1) if k else telemetry.controls(0))
               for k in range(n)]
        for k, e in enumerate(out):
            check_estimate(e, f"steps: step {k}")
        runs.append(out)
    for k, (a, b) in enumerate(zip(*runs, strict=True)):
        same = (np.array_equal(a.q_bo, b.q_bo) and np.array_equal(a.omega_bi_b, b.omega_bi_b)
                and np.array_equal(a.P, b.P) and a.nis == b.nis and a.weights == b.weights)
        _require(same, f"determinism: step {k} differs between two runs on the same inputs")


def check_without_measurement(factory: Factory, telemetry: Any, start: Any) -> None:
    """A step without any valid measurement still returns a propagated estimate (and no NIS)."""
    est = factory()
    _reset(est, telemetry, start)
    est.step(0, telemetry.measurements(0), telemetry.controls(0))
    meas = dataclasses.replace(telemetry.measurements(1), valid=dict.fromkeys(DIRECTION_SENSORS, False))
    e = est.step(1, meas, telemetry.controls(0))
    check_estimate(e, "no measurement: step 1")
    _require(e.nis == {}, f"no measurement: NIS published without a valid measurement: {sorted(e.nis)}")


def check_non_finite_measurement(factory: Factory, telemetry: Any, start: Any) -> None:
    """A magnetometer vector flagged valid but NaN or Inf is left out and named in ``extra["rejected"]``."""
    for bad in (np.nan, np.inf):
        est = factory()
        _reset(est, telemetry, start)
        meas = telemetry.measurements(0)
        vectors = dict(meas.vectors_b)
        vectors["mag"] = np.array([bad, 0.0, 1.0])
        e = est.step(0, dataclasses.replace(meas, vectors_b=vectors), telemetry.controls(0))
        check_estimate(e, f"non-finite measurement ({bad})")
        _require("mag" in e.extra.get("rejected", ()), f"non-finite measurement ({bad}): 'mag' not named in "
                 "Estimate.extra['rejected']")
        _require("mag" not in e.nis, f"non-finite measurement ({bad}): the rejected 'mag' has a NIS")


def check_bad_P0(factory: Factory, telemetry: Any, start: Any) -> None:
    """``reset`` rejects a non-symmetric, a singular and a 5×5 ``P0`` with a ValueError naming ``P0``."""
    q0, w0, P0 = start
    non_symmetric = P0.copy()
    non_symmetric[0, 1] = P0[0, 0]
    singular = P0.copy()
    singular[5, 5] = 0.0
    for what, P in (("non-symmetric", non_symmetric), ("singular", singular), ("5x5", P0[:5, :5])):
        try:
            factory().reset(0.0, q0, w0, P)
        except ValueError as exc:
            _require("P0" in str(exc), f"bad P0 ({what}): the ValueError does not name P0: {exc}")
        else:
            raise ContractError(f"bad P0 ({what}): reset accepted it (must raise ValueError naming P0)")


#: name -> check(factory, telemetry, start); each raises :class:`ContractError` naming what broke.
CHECKS: dict[str, Callable[[Factory, Any, Any], None]] = {
    "protocol": check_protocol,
    "steps": check_steps,
    "no-measurement": check_without_measurement,
    "non-finite-measurement": check_non_finite_measurement,
    "bad-P0": check_bad_P0,
}


@dataclass(frozen=True)
class CheckResult:
    """Outcome of one check."""

    check: str
    passed: bool
    message: str = ""


def run_checks(factory: Factory, telemetry: Any = None, checks: Sequence[str] | None = None) -> list[CheckResult]:
    """Run the contract checks (all, or the named ones) on ``factory`` (a zero-argument callable returning a new
    estimator); an exception other than :class:`ContractError` counts as a failure too."""
    telemetry = contract_telemetry() if telemetry is None else telemetry
    start = contract_start(telemetry)
    out = []
    for name in checks or list(CHECKS):
        try:
            CHECKS[name](factory, telemetry, start)
            out.append(CheckResult(name, True))
        except ContractError as exc:
            out.append(CheckResult(name, False, str(exc)))
        except Exception as exc:
            out.append(CheckResult(name, False, f"{name}: raised {type(exc).__name__}: {exc}"))
    return out


def _value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _factory(spec: str, params: dict[str, Any]) -> Factory:
    """``module:attr`` (a class or a factory, called with ``params``) or a registered estimator name."""
    import estimators

    if ":" in spec:
        mod_name, _, attr = spec.partition(":")
        try:
            obj = getattr(importlib.import_module(mod_name), attr)
        except (ImportError, AttributeError) as exc:
            raise ValueError(f"{spec}: cannot load ({type(exc).__name__}: {exc})") from exc
        if not callable(obj):
            raise ValueError(f"{spec}: not a class or callable")
        return lambda: obj(**params)
    if spec not in estimators.ESTIMATORS:
        raise ValueError(f"{spec}: unknown estimator (give module:Class, or one of {', '.join(estimators.ESTIMATORS)})")
    return lambda: estimators.make(spec, **params)


def main(argv: list[str] | None = None) -> int:
    """Command line: run the contract checks; returns the exit status (0 pass, 1 fail; usage errors exit 2)."""
    from testbed.plugins import PluginError, import_plugins, parse_plugins

    ap = argparse.ArgumentParser(prog="python -m estimators.check",
                                 description="Run the estimator contract checks on a class or registered name.")
    ap.add_argument("spec", help="module:Class (or module:factory), or a registered estimator name")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="constructor keyword argument (Python literal or string); repeatable")
    ap.add_argument("--plugin", action="append", default=None, metavar="MODULE[,MODULE]",
                    help="import these modules first (they may register the estimator)")
    ap.add_argument("--steps", type=int, default=N_STEPS, help=f"steps of the check runs (default {N_STEPS})")
    ap.add_argument("--check", action="append", default=None, choices=list(CHECKS), help="run only these checks")
    args = ap.parse_args(argv)
    if args.steps < 2:
        ap.error(f"--steps: must be >= 2, got {args.steps}")
    params: dict[str, Any] = {}
    for item in args.param:
        name, eq, text = item.partition("=")
        if not eq or not name.strip().isidentifier():
            ap.error(f"--param: expected NAME=VALUE, got {item!r}")
        params[name.strip()] = _value(text)
    try:
        import_plugins(parse_plugins(args.plugin))
        factory = _factory(args.spec, params)
        factory()  # a constructor that rejects the parameters is a usage error
    except (PluginError, ValueError, TypeError) as exc:
        ap.error(str(exc).splitlines()[0])
    results = run_checks(factory, contract_telemetry(args.steps), args.check)
    for r in results:
        print(f"{'PASS' if r.passed else 'FAIL'}  {r.check}" + (f": {r.message}" if r.message else ""))
    failed = [r.check for r in results if not r.passed]
    print(f"{args.spec}: {len(results) - len(failed)} of {len(results)} contract checks passed"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
