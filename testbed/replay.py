"""The one replay loop: feed recorded telemetry to an onboard pipeline step by step.

Every pipeline compared in a study sees the same measurements: they come from :class:`ReplayInputs` (also
behind :meth:`testbed.telemetry.Telemetry.measurements`), and the controls from the *previous* step's
commands (:meth:`~testbed.telemetry.Telemetry.controls`), exactly as in the closed loop. Helpers such as
``estimators.run`` are thin wrappers over :func:`replay`.

**Read-only inputs.** A pipeline cannot change what the next pipeline sees: :class:`ReplayInputs` copies the
arrays it serves (chunk by chunk) and marks the copies read-only (``flags.writeable = False``; a row view of a
read-only array cannot be made writeable again), and every mapping of a :class:`~testbed.interfaces.Measurements`
is a ``types.MappingProxyType``. A ``Measurements`` object is built fresh for each step and pipeline, so
rebinding one of its attributes changes that object only.

**Cost.** Built once per chunk of :data:`ReplayInputs.CHUNK` steps (so the copies stay small for a 30-orbit
run): the read-only copies, the body-frame controls (one batched ``@``, bit-identical to the closed loop's
per-step ``per_wheel @ axes_b``), Python lists of the per-step scalars; once per replay the 16 read-only
``valid`` mappings (one per combination of flags) and the σ mapping. A step then costs a handful of row views,
two small dicts and the ``Measurements`` constructor. A pipeline that replays whole chunks in one compiled call
(``MEKF.replay_batch``, through ``estimators.run``) reads the same read-only chunk arrays at once
(:meth:`ReplayInputs.block`, a :class:`ReplayBlock`) and builds no per-step objects.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from testbed.attitude import quat_mul, rotvec_to_quat
from testbed.interfaces import DIRECTION_SENSORS, Controls, Measurements
from testbed.telemetry import REF_OF, Telemetry

__all__ = ["ReplayBlock", "ReplayInputs", "initial_estimate", "read_only_copy", "replay"]


def read_only_copy(a: np.ndarray, dtype: Any = float) -> np.ndarray:
    """A C-contiguous copy of ``a`` that cannot be written; its row views (what a step receives) cannot be
    made writeable again either (numpy refuses while their base is read-only)."""
    out = np.array(a, dtype=dtype, order="C", copy=True)
    out.flags.writeable = False
    return out


def _check_shapes(a: dict[str, np.ndarray], n: int, n_wheels: int) -> None:
    # once per replay: a telemetry file with a wrong-shaped array is refused by name, never indexed past its end
    want = {"t_s": (n,), "omega_o_ref": (n,), "r_ref_m": (n,), "eclipse_ref": (n,), "star_valid": (n,),
            "mag_ref_o_T": (n, 3), "A_oi_ref": (n, 3, 3), "star_q_bi": (n, 4), "gyro": (n, 3),
            "wheel_h_meas": (n, n_wheels), "wheel_torque_cmd": (n, n_wheels), "dipole_cmd_b": (n, 3)}
    for s in DIRECTION_SENSORS:
        want[f"meas_{s}"] = (n, 3)
        want[f"valid_{s}"] = (n,)
        want[REF_OF[s]] = (n, 3)
    for name, shape in want.items():
        if name not in a:
            raise ValueError(f"telemetry[{name!r}]: missing (a replay needs it)")
        if np.shape(a[name]) != shape:
            raise ValueError(f"telemetry[{name!r}]: must have shape {shape}, got {np.shape(a[name])}")


class ReplayInputs:
    """The read-only inputs of steps ``start … stop − 1`` of a telemetry, prepared for a replay.

    Parameters
    ----------
    telemetry : Telemetry
    start, stop : int
        Step range (``stop`` exclusive; default the whole run). The controls of step ``start − 1`` are
        included (the first step's inputs).
    chunk : int
        Steps copied at a time: the read-only copies cover one chunk (:data:`CHUNK` steps, ~2 MB), so a
        30-orbit replay does not hold a second copy of the telemetry.

    Notes
    -----
    :meth:`measurements` and :meth:`controls` take the telemetry's step index ``k``; a replay asks for them in
    increasing ``k``, and any ``k`` in the range works (a step outside the current chunk loads its chunk).
    """

    CHUNK = 4096

    def __init__(self, telemetry: Telemetry, start: int = 0, stop: int | None = None, chunk: int = CHUNK) -> None:
        n = telemetry.n_steps
        stop = n if stop is None else stop
        if not 0 <= start <= stop <= n:
            raise ValueError(f"start/stop: need 0 <= start <= stop <= {n}, got start={start}, stop={stop}")
        if not (isinstance(chunk, int) and chunk >= 1):
            raise ValueError(f"chunk: must be an integer >= 1, got {chunk!r}")
        self.start, self.stop, self.chunk = start, stop, chunk
        self.lo = max(start - 1, 0)
        a = telemetry.arrays
        meta = telemetry.meta
        _check_shapes(a, n, len(meta["wheel_axes_b"]))
        self._a = a
        self._star_on = bool(meta.get("star_enabled"))
        self._gyro_on = bool(meta.get("gyro_enabled"))
        self._axes = np.asarray(meta["wheel_axes_b"], dtype=float)
        self._valid_maps = tuple(
            MappingProxyType({s: bool(code >> j & 1) for j, s in enumerate(DIRECTION_SENSORS)})
            for code in range(1 << len(DIRECTION_SENSORS)))
        self.sigma = MappingProxyType({s: float(v) for s, v in meta["sigma"].items()})
        self.star_sigma = float(meta.get("star_sigma", 0.0))
        self._zero3 = read_only_copy(np.zeros((1, 3)))[0]  # a view of a read-only array: cannot be made writeable
        self._c0 = self._c1 = -1
        self._load(self.lo)

    def _load(self, k: int) -> None:
        """Copy the chunk holding step ``k`` (read-only arrays, Python lists of the per-step scalars)."""
        if not self.lo <= k < max(self.stop, self.lo + 1):
            raise IndexError(f"k: step {k} outside this replay's steps {self.lo}..{self.stop - 1}")
        c0 = self.lo + (k - self.lo) // self.chunk * self.chunk
        c1 = min(c0 + self.chunk, max(self.stop, self.lo + 1))
        a = self._a
        sl = slice(c0, c1)
        ro = read_only_copy
        self._vec = tuple(ro(a[f"meas_{s}"][sl]) for s in DIRECTION_SENSORS)
        refs: dict[str, np.ndarray] = {}
        for s in DIRECTION_SENSORS:  # sensors that share a reference (both sun sensors) share one copy
            if REF_OF[s] not in refs:
                refs[REF_OF[s]] = ro(a[REF_OF[s]][sl])
        self._ref = tuple(refs[REF_OF[s]] for s in DIRECTION_SENSORS)
        valid = ro(np.stack([np.asarray(a[f"valid_{s}"][sl], dtype=bool) for s in DIRECTION_SENSORS], axis=1),
                   dtype=bool)
        self._valid = valid
        self._valid_code = (valid.astype(np.int64) @ (1 << np.arange(len(DIRECTION_SENSORS)))).tolist()
        self._t_arr = ro(a["t_s"][sl])
        self._radius_arr = ro(a["r_ref_m"][sl])
        self._star_valid_arr = ro(a["star_valid"][sl], dtype=bool)
        self._t = self._t_arr.tolist()
        self._omega_o = np.asarray(a["omega_o_ref"][sl], dtype=float).tolist()
        self._radius = self._radius_arr.tolist()
        self._eclipse = np.asarray(a["eclipse_ref"][sl], dtype=bool).tolist()
        self._star_valid = self._star_valid_arr.tolist()
        self._mag_ref = ro(a["mag_ref_o_T"][sl])
        self._wheel_h = ro(a["wheel_h_meas"][sl])
        self._A_oi = ro(a["A_oi_ref"][sl])
        self._star = ro(a["star_q_bi"][sl]) if self._star_on else None
        self._gyro = ro(a["gyro"][sl]) if self._gyro_on else None
        # body-frame controls: the batched (n, 1, W) @ (W, 3) does each row exactly as ``per_wheel @ axes``
        axes = self._axes
        self._tau_b = ro((np.asarray(a["wheel_torque_cmd"][sl], dtype=float)[:, None, :] @ axes)[:, 0, :])
        self._h_b = ro((np.asarray(a["wheel_h_meas"][sl], dtype=float)[:, None, :] @ axes)[:, 0, :])
        self._dip = ro(a["dipole_cmd_b"][sl])
        # a commanded magnetic torque (outside telemetry whose actuator model is a torque: telemetry_import)
        self._tau_m = ro(a["magnetic_torque_cmd_b"][sl]) if "magnetic_torque_cmd_b" in a else None
        self._c0, self._c1 = c0, c1

    def measurements(self, k: int) -> Measurements:
        """What the onboard software saw at step ``k`` (read-only arrays and mappings)."""
        if not self._c0 <= k < self._c1:
            self._load(k)
        i = k - self._c0
        vf, vc, vn, vm = self._vec
        rf, rc, rn, rm = self._ref
        names = DIRECTION_SENSORS
        star = self._star
        gyro = self._gyro
        return Measurements(
            k, self._t[i],
            MappingProxyType({names[0]: vf[i], names[1]: vc[i], names[2]: vn[i], names[3]: vm[i]}),
            self._valid_maps[self._valid_code[i]],
            MappingProxyType({names[0]: rf[i], names[1]: rc[i], names[2]: rn[i], names[3]: rm[i]}),
            self.sigma, self._mag_ref[i], self._omega_o[i], self._radius[i], self._eclipse[i], self._wheel_h[i],
            self._A_oi[i], None if star is None else star[i], self._star_valid[i], self.star_sigma,
            None if gyro is None else gyro[i],
        )

    def block(self, k: int) -> ReplayBlock:
        """The read-only arrays of the chunk holding step ``k`` (what :meth:`measurements` and :meth:`controls`
        serve row by row), for a pipeline that replays a block of steps in one compiled call
        (``MEKF.replay_batch``). Rows are the telemetry's steps ``c0 … c1 − 1`` (:class:`ReplayBlock`)."""
        if not self._c0 <= k < self._c1:
            self._load(k)
        vec = dict(zip(DIRECTION_SENSORS, self._vec, strict=True))
        ref = dict(zip(DIRECTION_SENSORS, self._ref, strict=True))
        return ReplayBlock(self._c0, self._c1, self._t_arr, vec, self._valid, ref, self._mag_ref,
                           self._radius_arr, self._A_oi, self._star, self._star_valid_arr, self._gyro, self._tau_b,
                           self._dip, self._h_b)

    def controls(self, k: int) -> Controls:
        """The commanded actuation of step ``k`` in body (read-only arrays)."""
        if not self._c0 <= k < self._c1:
            self._load(k)
        i = k - self._c0
        tau_m = self._tau_m
        return Controls(self._tau_b[i], self._dip[i], self._h_b[i], None if tau_m is None else tau_m[i])

    def initial_controls(self) -> Controls:
        """The controls the first step ``start`` receives: zeros at step 0 (nothing commanded before), else
        those of step ``start − 1``."""
        if self.start == 0:
            z = self._zero3
            return Controls(z, z, z)
        return self.controls(self.start - 1)


@dataclass(frozen=True)
class ReplayBlock:
    """One chunk of a replay's read-only inputs as arrays (:meth:`ReplayInputs.block`); row ``i`` is step
    ``c0 + i``. Same values as the per-step :class:`~testbed.interfaces.Measurements` and
    :class:`~testbed.interfaces.Controls` (those are row views of these arrays).

    Attributes
    ----------
    c0, c1 : int
        Steps ``c0 … c1 − 1`` of the telemetry.
    t_s : ndarray (m,)
        Time since the epoch (s).
    vectors_b, refs_o : dict[str, ndarray (m, 3)]
        Measured (body) and onboard reference (ORC) vectors per direction sensor.
    valid : ndarray (m, 4) of bool
        Valid flags, columns in the order of ``DIRECTION_SENSORS``.
    mag_ref_o_T (m, 3), orbit_radius_m (m,), A_oi (m, 3, 3)
        Onboard field (T, ORC), orbit radius (m), EIC → ORC matrix.
    star_q_bi (m, 4) or None, star_valid (m,) of bool, gyro_rad_s (m, 3) or None
        Star tracker and rate gyro (``None`` when the telemetry has none).
    wheel_torque_b, dipole_b, wheel_h_b : ndarray (m, 3)
        The commands *of* each step (body frame); step ``k`` of a replay receives those of step ``k − 1``.
    """

    c0: int
    c1: int
    t_s: np.ndarray
    vectors_b: dict[str, np.ndarray]
    valid: np.ndarray
    refs_o: dict[str, np.ndarray]
    mag_ref_o_T: np.ndarray
    orbit_radius_m: np.ndarray
    A_oi: np.ndarray
    star_q_bi: np.ndarray | None
    star_valid: np.ndarray
    gyro_rad_s: np.ndarray | None
    wheel_torque_b: np.ndarray
    dipole_b: np.ndarray
    wheel_h_b: np.ndarray


def replay(telemetry: Telemetry, step: Callable[[int, Any, Controls], Any], start: int = 0,
           stop: int | None = None, collect: Callable[[int, Any], None] | None = None
           ) -> tuple[list[Any], np.ndarray]:
    """Call ``step(k, meas_k, ctrl_{k−1})`` for every step and collect its outputs.

    Parameters
    ----------
    telemetry : Telemetry
    step : callable
        ``step(k, Measurements, Controls) -> output`` (e.g. an estimator's or FDIR pipeline's ``step``).
        At the first step the controls are zeros (nothing was commanded before). The inputs are read-only
        (module docstring).
    start, stop : int
        Step range (``stop`` exclusive; default the whole run).
    collect : callable or None
        ``collect(i, output)`` called with each output (``i = k − start``) instead of keeping it: a history
        written into preallocated arrays keeps no per-step objects alive.

    Returns
    -------
    outputs : list
        One output per step (empty when ``collect`` is given).
    cpu_s : ndarray of shape (n,)
        Process CPU time spent in each ``step`` call (s).
    """
    inputs = ReplayInputs(telemetry, start, stop)
    stop = inputs.stop
    meas_at = inputs.measurements
    ctrl_at = inputs.controls
    ctrl = inputs.initial_controls()
    outputs: list[Any] = []
    keep = outputs.append if collect is None else None
    cpu: list[float] = []  # a list append is ~10x cheaper than a numpy item assignment
    tick = cpu.append
    clock = time.process_time
    for i, k in enumerate(range(start, stop)):
        meas = meas_at(k)
        t0 = clock()
        out = step(k, meas, ctrl)
        tick(clock() - t0)
        if keep is None:
            collect(i, out)
        else:
            keep(out)
        ctrl = ctrl_at(k)
    return outputs, np.array(cpu, dtype=float)


def initial_estimate(telemetry: Telemetry, rng: np.random.Generator, attitude_error_deg: float,
                     rate_error_deg_s: float, k: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The truth at step ``k`` perturbed by a seeded rotation and rate error, with a matching covariance.

    The rotation has a uniformly random axis and exactly ``attitude_error_deg``; the rate error a random
    direction and ``rate_error_deg_s``. ``P0`` (6×6, common convention) is diagonal with per-axis standard
    deviations ``err/√3``, so that the expected squared error magnitude equals the drawn one (floored at
    1e-6 rad and 1e-8 rad/s to stay positive definite).

    Returns
    -------
    q_bo0 : ndarray (4,), omega0 : ndarray (3,), P0 : ndarray (6, 6)
    """
    q_true = telemetry["q_bo"][k]
    w_true = telemetry["omega_bi_b"][k]
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    dtheta = np.radians(attitude_error_deg) * axis
    q0 = quat_mul(rotvec_to_quat(dtheta), q_true)
    wdir = rng.standard_normal(3)
    wdir /= np.linalg.norm(wdir)
    w0 = w_true + np.radians(rate_error_deg_s) * wdir
    s_att = max(np.radians(attitude_error_deg) / np.sqrt(3.0), 1e-6)
    s_rate = max(np.radians(rate_error_deg_s) / np.sqrt(3.0), 1e-8)
    P0 = np.diag([s_att**2] * 3 + [s_rate**2] * 3)
    return q0, w0, P0
