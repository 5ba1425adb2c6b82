"""Telemetry from outside the testbed: the external format, its readers and writers, and two source adapters.

The **external format** (docs/telemetry.md) is the subset of :mod:`testbed.telemetry`'s arrays an onboard
pipeline needs, with the rest optional. :func:`from_arrays` validates a dict of arrays against it (naming the
field on every error), fills each optional array it lacks with a documented default (listed in
``meta["filled"]``) and returns a :class:`testbed.telemetry.Telemetry` that replays through every estimator,
FDIR pipeline and metric exactly like simulated telemetry. Readers: :func:`read_npz`, :func:`read_csv`,
:func:`read_parquet` (and :func:`read` by suffix); writers :func:`write_npz`, :func:`write_csv`,
:func:`write_parquet`.

Column layout (CSV and Parquet): one column per array component, ``name`` for (N,), ``name_i`` for (N, m),
``name_i_j`` for (N, m, n), as :meth:`Telemetry.to_dataframe`. Metadata: NPZ key ``meta_json``, Parquet
schema key ``testbed``, CSV a sidecar ``<file>.meta.json``.

Adapters:

* :func:`from_author` — the thesis author's simulator (``author_telemetry_<fault>.npz``, README of
  ``tests/data/author/``): their ORC matrix as saved, scalar-last ``q_orc2b`` (= our ``q_bo`` with their ORC),
  zero vectors = invalid, the controls of step k−1 in the EKF, a magnetic *torque* instead of a dipole.
* :func:`from_eqf_csv` — gtsam's ``Data/EqFdata.csv`` (biased gyro, two direction sensors, ground truth).

Every substitution an adapter makes for an input the source lacks is written to ``meta["substitutions"]``
(and logged), so a results table can state it.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.interfaces import DIRECTION_SENSORS
from testbed.telemetry import FORMAT, REF_OF, Telemetry, flatten_columns

__all__ = ["EXTERNAL_FORMAT", "OPTIONAL", "REQUIRED", "from_arrays", "from_author", "from_eqf_csv",
           "initial_state", "read", "read_csv", "read_npz", "read_parquet", "write_csv", "write_npz",
           "write_parquet"]

log = logging.getLogger(__name__)

EXTERNAL_FORMAT = 1  # version of the external format of docs/telemetry.md
MU_EARTH_M3_S2 = 3.986004418e14
# radius standing for "no orbit" (gravity-gradient rate sqrt(μ/r³) ≈ 2e-16 rad/s: no gravity gradient)
NO_ORBIT_RADIUS_M = 1e15

# name -> (trailing shape, meaning); "W" = number of wheels
REQUIRED: dict[str, tuple[tuple[Any, ...], str]] = {
    "t_s": ((), "time since the epoch (s), uniform step"),
}
PER_SENSOR = {"meas_{s}": ((3,), "measured unit vector in body (any value where invalid)"),
              "valid_{s}": ((), "validity flag 0/1")}
OPTIONAL: dict[str, tuple[tuple[Any, ...], str]] = {
    "ref_sun_o": ((3,), "onboard sun unit vector in ORC"),
    "ref_nadir_o": ((3,), "onboard nadir (earth-sensor) unit vector in ORC"),
    "ref_mag_o": ((3,), "onboard field unit vector in ORC"),
    "mag_ref_o_T": ((3,), "onboard field in ORC (T); default zeros (no magnetic torque model)"),
    "omega_o_ref": ((), "orbit rate of ORC about −y_o (rad/s); default 0 (ORC inertial)"),
    "r_ref_m": ((), "orbit radius (m); default from ω_o (μ/r³ = ω_o²) or 1e15 (no gravity gradient)"),
    "eclipse_ref": ((), "modelled eclipse flag; default 0"),
    "A_oi_ref": ((3, 3), "EIC → ORC matrix; default: ORC turning at [0, −ω_o, 0] from the identity"),
    "gyro": ((3,), "rate gyro (rad/s); NaN where absent"),
    "star_q_bi": ((4,), "star tracker q_bi (scalar last)"),
    "star_valid": ((), "star tracker flag; default 0"),
    "wheel_h_meas": (("W",), "tachometer (N·m·s); default zeros"),
    "wheel_torque_cmd": (("W",), "commanded wheel motor torque (N·m) of the step; default zeros"),
    "dipole_cmd_b": ((3,), "commanded dipole (A·m²); default zeros"),
    "magnetic_torque_cmd_b": ((3,), "commanded magnetic torque (N·m), for torque-actuator sources"),
    "q_bo": ((4,), "truth attitude (scalar last), for the metrics"),
    "omega_bi_b": ((3,), "truth body rate (rad/s)"),
}


def _as(name: str, a: Any, n: int | None, tail: tuple[Any, ...]) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 1 + len(tail) or (n is not None and arr.shape[0] != n):
        raise ValueError(f"{name}: expected shape ({n if n is not None else 'N'}, "
                         f"{', '.join(map(str, tail))}), got {arr.shape}")
    for got, want in zip(arr.shape[1:], tail, strict=True):
        if want != "W" and got != want:
            raise ValueError(f"{name}: expected trailing shape {tail}, got {arr.shape[1:]}")
    return arr


def _rotating_orc(t_s: np.ndarray, omega_o: np.ndarray) -> np.ndarray:
    """EIC → ORC matrices (N, 3, 3) of a frame turning at ``[0, −ω_o, 0]`` (in ORC) from the identity at t_0."""
    ang = np.concatenate([[0.0], np.cumsum(0.5 * (omega_o[1:] + omega_o[:-1]) * np.diff(t_s))])
    c, s = np.cos(ang), np.sin(ang)
    A = np.zeros((t_s.size, 3, 3))
    # Ȧ = −[ω×] A with ω = [0, −ω_o, 0]: a rotation about y of the ORC by −angle (passive)
    A[:, 0, 0], A[:, 0, 2], A[:, 1, 1], A[:, 2, 0], A[:, 2, 2] = c, s, 1.0, -s, c
    return A


def from_arrays(arrays: Mapping[str, Any], meta: Mapping[str, Any] | None = None) -> Telemetry:
    """Validate arrays of the external format and return replayable :class:`Telemetry`.

    Parameters
    ----------
    arrays : mapping of str to array_like
        ``t_s`` (N,) and, for each direction sensor present (``sun_fine``, ``sun_coarse``, ``nadir``,
        ``mag``), ``meas_<s>`` (N, 3), ``valid_<s>`` (N,) and its reference (``ref_sun_o``, ``ref_nadir_o`` or
        ``ref_mag_o``, (N, 3)); the optional arrays of :data:`OPTIONAL`; any further array (truth, labels
        ``label_<name>``) is carried as given.
    meta : mapping
        ``sigma`` (per present sensor, unit-vector σ; required), and optionally ``dt_s`` (checked against
        ``t_s``), ``wheel_axes_b`` (W, 3), ``gyro_sigma_rad_s``, ``star_sigma``, ``source``, ``substitutions``
        (list of str), ``initial`` ({"t_s", "q_bo", "omega_bi_b"}: the state an estimator starts from).

    Returns
    -------
    Telemetry
        ``meta["filled"]`` lists the optional arrays filled with defaults; ``meta["external_format"]`` = 1.

    Raises
    ------
    ValueError
        Naming the array or meta field that is missing, misshaped, non-finite where it must be finite, or
        a ``t_s`` that is not uniformly increasing.
    """
    meta = dict(meta or {})
    a: dict[str, np.ndarray] = {}
    if "t_s" not in arrays:
        raise ValueError("t_s: required array missing")
    t = _as("t_s", arrays["t_s"], None, ())
    n = t.shape[0]
    if n < 2:
        raise ValueError(f"t_s: at least 2 steps required, got {n}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s: must be finite")
    d = np.diff(t)
    dt = float(np.median(d))
    if not (dt > 0.0 and np.all(np.abs(d - dt) <= 1e-6 * dt)):
        raise ValueError(f"t_s: must increase by a uniform step (median {dt!r} s, spread {np.ptp(d)!r} s)")
    if "dt_s" in meta and not math.isclose(float(meta["dt_s"]), dt, rel_tol=1e-6):
        raise ValueError(f"meta['dt_s']: {meta['dt_s']!r} disagrees with the step of t_s ({dt!r} s)")
    a["t_s"] = t
    filled: list[str] = []
    present = [s for s in DIRECTION_SENSORS if f"meas_{s}" in arrays or f"valid_{s}" in arrays]
    if not present and "gyro" not in arrays and "star_q_bi" not in arrays:
        raise ValueError("meas_<sensor>: no sensor in the arrays (need at least one direction sensor, "
                         f"one of {DIRECTION_SENSORS}, or a gyro / star tracker)")
    sigma_in = dict(meta.get("sigma", {}))
    sigma: dict[str, float] = {}
    for s in DIRECTION_SENSORS:
        ref = REF_OF[s]
        if s in present:
            for key in (f"meas_{s}", f"valid_{s}"):
                if key not in arrays:
                    raise ValueError(f"{key}: required when {s} is present")
            if ref not in arrays:
                raise ValueError(f"{ref}: required reference of sensor {s}")
            a[f"meas_{s}"] = _as(f"meas_{s}", arrays[f"meas_{s}"], n, (3,))
            v = _as(f"valid_{s}", arrays[f"valid_{s}"], n, ())
            if not np.all((v == 0.0) | (v == 1.0)):
                raise ValueError(f"valid_{s}: must be 0/1")
            a[f"valid_{s}"] = v.astype(bool)
            r = _as(ref, arrays[ref], n, (3,))
            if not np.all(np.isfinite(r[a[f"valid_{s}"]])):
                raise ValueError(f"{ref}: must be finite where valid_{s} is set")
            a[ref] = r
            if s not in sigma_in:
                raise ValueError(f"meta['sigma'][{s!r}]: noise σ of a present sensor is required")
            sv = float(sigma_in[s])
            if not (math.isfinite(sv) and sv > 0.0):
                raise ValueError(f"meta['sigma'][{s!r}]: must be finite and > 0, got {sv!r}")
            sigma[s] = sv
        else:
            a[f"meas_{s}"] = np.full((n, 3), np.nan)
            a[f"valid_{s}"] = np.zeros(n, dtype=bool)
            if ref not in a:
                a[ref] = np.asarray(arrays[ref], dtype=float) if ref in arrays else np.full((n, 3), np.nan)
            sigma[s] = float(sigma_in.get(s, 1.0))
    for name, (tail, _) in OPTIONAL.items():
        if name in a or name not in arrays:
            continue
        a[name] = _as(name, arrays[name], n, tail)
    if "omega_o_ref" not in a:
        a["omega_o_ref"] = np.zeros(n)
        filled.append("omega_o_ref")
    wo = a["omega_o_ref"]
    if not np.all(np.isfinite(wo)):
        raise ValueError("omega_o_ref: must be finite")
    if "r_ref_m" not in a:
        with np.errstate(divide="ignore"):
            a["r_ref_m"] = np.where(wo > 0.0, np.cbrt(MU_EARTH_M3_S2 / np.maximum(wo, 1e-300) ** 2),
                                    NO_ORBIT_RADIUS_M)
        filled.append("r_ref_m")
    if not np.all(np.isfinite(a["r_ref_m"]) & (a["r_ref_m"] > 0.0)):
        raise ValueError("r_ref_m: must be finite and > 0")
    if "A_oi_ref" not in a:
        a["A_oi_ref"] = _rotating_orc(t, wo)
        filled.append("A_oi_ref")
    defaults = {"mag_ref_o_T": np.zeros((n, 3)), "eclipse_ref": np.zeros(n), "star_valid": np.zeros(n),
                "star_q_bi": np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), "gyro": np.full((n, 3), np.nan),
                "dipole_cmd_b": np.zeros((n, 3))}
    for name, value in defaults.items():
        if name not in a:
            a[name] = value
            filled.append(name)
    if not np.all(np.isfinite(a["mag_ref_o_T"])):
        raise ValueError("mag_ref_o_T: must be finite")
    n_w = None
    for name in ("wheel_h_meas", "wheel_torque_cmd"):
        if name in a:
            n_w = a[name].shape[1]
    axes = np.asarray(meta.get("wheel_axes_b", np.eye(3 if n_w is None else n_w, 3)), dtype=float)
    if axes.ndim != 2 or axes.shape[1] != 3 or (n_w is not None and axes.shape[0] != n_w):
        raise ValueError(f"meta['wheel_axes_b']: expected shape ({n_w or 'W'}, 3), got {axes.shape}")
    for name in ("wheel_h_meas", "wheel_torque_cmd"):
        if name not in a:
            a[name] = np.zeros((n, axes.shape[0]))
            filled.append(name)
    for name in ("wheel_h_meas", "wheel_torque_cmd", "dipole_cmd_b", "magnetic_torque_cmd_b"):
        if name in a and not np.all(np.isfinite(a[name])):
            raise ValueError(f"{name}: must be finite")
    a["eclipse_ref"] = a["eclipse_ref"].astype(bool)
    a["star_valid"] = a["star_valid"].astype(bool)
    gyro_on = bool(np.any(np.isfinite(a["gyro"])))
    for name, value in arrays.items():  # truth, labels and anything else: carried as given
        if name not in a and name != "meta_json":
            arr = np.asarray(value)
            if arr.ndim == 0 or arr.shape[0] != n:
                raise ValueError(f"{name}: first dimension must be N = {n}, got shape {arr.shape}")
            a[name] = arr
    for name in ("q_bo", "omega_bi_b"):
        if name in a:
            _as(name, a[name], n, OPTIONAL[name][0])
    out_meta = {**meta, "format": FORMAT, "external_format": EXTERNAL_FORMAT, "dt_s": dt, "sigma": sigma,
                "wheel_axes_b": axes.tolist(), "star_enabled": bool(meta.get("star_enabled", False)),
                "gyro_enabled": bool(meta.get("gyro_enabled", gyro_on)), "filled": sorted(filled),
                "substitutions": list(meta.get("substitutions", [])),
                "labels": dict(meta.get("labels", {k[6:]: {"target": "", "kind": "external"}
                                                   for k in a if k.startswith("label_")}))}
    return Telemetry(a, out_meta)


def initial_state(tel: Telemetry) -> tuple[float, np.ndarray, np.ndarray]:
    """``(t_s, q_bo (4,), omega_bi_b (3,))`` an estimator starts from: ``meta["initial"]`` if the source gives
    one (e.g. the author's EKF start at t = 0), else the truth at the first step (``ValueError`` if neither)."""
    init = tel.meta.get("initial")
    if init is not None:
        return float(init["t_s"]), np.asarray(init["q_bo"], dtype=float), np.asarray(init["omega_bi_b"], dtype=float)
    if "q_bo" not in tel.arrays or "omega_bi_b" not in tel.arrays:
        raise ValueError("meta['initial']: no initial state and no truth q_bo / omega_bi_b to start from")
    return float(tel["t_s"][0]), np.asarray(tel["q_bo"][0], dtype=float), np.asarray(tel["omega_bi_b"][0], dtype=float)


# ---------------------------------------------------------------------------------------------- file I/O
def _group_columns(df: pd.DataFrame) -> dict[str, np.ndarray]:
    """Columns ``name``, ``name_i``, ``name_i_j`` → arrays (N,), (N, m), (N, m, n)."""
    groups: dict[str, dict[tuple[int, ...], str]] = {}
    for col in df.columns:
        parts = str(col).split("_")
        idx: list[int] = []
        while len(parts) > 1 and len(idx) < 2 and parts[-1].isdigit():
            idx.insert(0, int(parts.pop()))
        groups.setdefault("_".join(parts), {})[tuple(idx)] = col
    out: dict[str, np.ndarray] = {}
    for name, cols in groups.items():
        if list(cols) == [()]:
            out[name] = df[cols[()]].to_numpy()
            continue
        dims = len(next(iter(cols)))
        if any(len(i) != dims for i in cols):
            raise ValueError(f"{name}: columns mix index depths ({sorted(cols.values())})")
        shape = tuple(max(i[d] for i in cols) + 1 for d in range(dims))
        arr = np.full((len(df), *shape), np.nan)
        for i, c in cols.items():
            arr[(slice(None), *i)] = df[c].to_numpy(dtype=float)
        out[name] = arr
    return out


def _flatten(arrays: Mapping[str, np.ndarray]) -> pd.DataFrame:
    return pd.DataFrame(flatten_columns(arrays))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"meta: {type(o).__name__} is not JSON serialisable")


def _meta_for_file(tel: Telemetry) -> dict[str, Any]:
    return {k: v for k, v in tel.meta.items() if k not in ("format", "filled", "external_format")}


def read_npz(path: str | Path, meta: Mapping[str, Any] | None = None) -> Telemetry:
    """Read an ``.npz`` of external-format arrays (metadata from its ``meta_json`` key, or ``meta``)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    m = dict(json.loads(str(arrays.pop("meta_json")))) if "meta_json" in arrays else {}
    return from_arrays(arrays, {**m, **(meta or {})})


def write_npz(tel: Telemetry, path: str | Path) -> None:
    """Write ``tel`` as an external-format ``.npz`` (compressed; metadata as ``meta_json``)."""
    np.savez_compressed(path, **{k: np.asarray(v) for k, v in tel.arrays.items()},
                        meta_json=np.array(json.dumps(_meta_for_file(tel), default=_json_default)))


def read_csv(path: str | Path, meta: Mapping[str, Any] | None = None) -> Telemetry:
    """Read a CSV of external-format columns; metadata from ``<path>.meta.json`` when it exists, or ``meta``."""
    path = Path(path)
    side = path.with_name(path.name + ".meta.json")
    m = json.loads(side.read_text()) if side.exists() else {}
    return from_arrays(_group_columns(pd.read_csv(path)), {**m, **(meta or {})})


def write_csv(tel: Telemetry, path: str | Path) -> None:
    """Write ``tel`` as an external-format CSV plus its ``<path>.meta.json`` sidecar."""
    path = Path(path)
    _flatten(tel.arrays).to_csv(path, index=False, float_format="%.17g")
    path.with_name(path.name + ".meta.json").write_text(json.dumps(_meta_for_file(tel), default=_json_default))


def read_parquet(path: str | Path, meta: Mapping[str, Any] | None = None) -> Telemetry:
    """Read a Parquet file of external-format columns (metadata from the schema key ``testbed``, or ``meta``)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    raw = (table.schema.metadata or {}).get(b"testbed")
    m = dict(json.loads(raw)) if raw else {}
    m.pop("shapes", None)
    return from_arrays(_group_columns(table.to_pandas()), {**m, **(meta or {})})


def write_parquet(tel: Telemetry, path: str | Path) -> None:
    """Write ``tel`` as external-format Parquet (metadata in the schema key ``testbed``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(_flatten(tel.arrays), preserve_index=False)
    table = table.replace_schema_metadata({b"testbed": json.dumps(_meta_for_file(tel), default=_json_default)})
    pq.write_table(table, path)


def read(path: str | Path, meta: Mapping[str, Any] | None = None) -> Telemetry:
    """Read external-format telemetry by file suffix (``.npz``, ``.csv``, ``.parquet`` / ``.pq``)."""
    suffix = Path(path).suffix.lower()
    readers = {".npz": read_npz, ".csv": read_csv, ".parquet": read_parquet, ".pq": read_parquet}
    if suffix not in readers:
        raise ValueError(f"path: unknown telemetry suffix {suffix!r} (known: {sorted(readers)})")
    return readers[suffix](path, meta)


# ---------------------------------------------------------------------------------------------- adapters
# the author's sensor noise as applied (its README §5 / meta_json "noise_as_applied"); the fine sun sensor's
# effective σ is 0 (noise overwritten), its declared 1e-3 is given here because σ must be > 0
AUTHOR_SIGMA = {"mag": 0.01, "nadir": 0.007, "sun_fine": 1e-3, "sun_coarse": 3e-3}
# nominal field magnitude (T) given to the author's unit field direction: the author's field carries no
# physical magnitude (its README, quirk 8); only the dipole substitute below uses it, and it cancels there
AUTHOR_FIELD_T = 3e-5
AUTHOR_KEYS = ("t_s", "q_true_orc2b_scalar_last", "w_bi_true_b_rad_s", "h_wheels_meas_b_Nms", "mag_meas_b",
               "mag_ref_orc", "earth_meas_b", "earth_ref_orc", "sun_meas_b", "sun_ref_orc", "sun_head",
               "sun_in_view", "Nw_cmd_b_Nm", "Nm_magnetic_b_Nm", "fault_active", "meta_json")
# optional arrays of the author's files, carried under our names when present (the author's EKF and metric)
AUTHOR_OPTIONAL = {"q_est_prior_orc2b_scalar_last": "author_q_prior", "q_est_post_orc2b_scalar_last": "author_q_post",
                   "w_bi_est_post_b_rad_s": "author_omega_post", "est_metric_author_deg": "author_metric_deg",
                   "q_ref_orc2b_scalar_last": "q_c"}


def from_author(source: str | Path | Mapping[str, Any]) -> Telemetry:
    """The thesis author's telemetry (``author_telemetry_<fault>.npz`` or a mapping of its arrays) as ours.

    Mapping (author → ours; row ``i`` = the author's step ``k = i + 1``, ``t_s = k``):

    * ``q_true_orc2b_scalar_last`` → ``q_bo`` (scalar last; "ORC" is the author's frame, whose matrix is used as
      saved: every reference vector is the author's ``*_ref_orc``, so the problem is the one their EKF saw);
      ``w_bi_true_b_rad_s`` → ``omega_bi_b``.
    * ``mag_*`` → ``mag``; ``earth_*`` → ``nadir`` (the author's vector is the **zenith**, measured and referenced
      alike: an honest direction pair, named ``nadir`` only because that is our sensor slot); ``sun_meas_b`` →
      ``sun_fine`` where ``sun_head == 1`` and ``sun_coarse`` where ``sun_head == 2``; validity = the author's
      "not the zero vector"; measurements are **not** re-normalised (the author's EKF used them raw).
    * controls: ``Nw_cmd_b_Nm[k]`` → ``wheel_torque_cmd[k]`` (wheel axes = body axes), ``Nm_magnetic_b_Nm[k]`` →
      ``magnetic_torque_cmd_b[k]``; the replay hands step k the controls of k − 1, exactly the author's
      ``ekf_in_*``.
    * ``omega_o_ref`` = ``meta_json.sim_constants.wo_rad_s`` (full precision), ``r_ref_m`` = |r_eic|,
      ``eclipse_ref`` = not ``sun_in_view``, ``wheel_h_meas`` = ``h_wheels_meas_b_Nms`` (noise-free).
    * truth extras: ``sun_true_b`` = ``A_true @ sun_ref_orc`` where sunlit (for the noise-free ablation),
      ``label_<fault>`` = ``fault_active``, ``q_c`` = ``q_ref``; the author's EKF in ``author_q_prior``,
      ``author_q_post``, ``author_omega_post``, ``author_metric_deg``.

    Substitutions (in ``meta["substitutions"]``): the magnetic torque has no dipole → ``dipole_cmd_b`` is the
    dipole ``b × N / |b|²`` with the noise-free body field the author's controller used (it reproduces the
    torque's component across the field; the along-field part, which no dipole can make, is lost — its RMS
    fraction is recorded); filters that take ``Controls.magnetic_torque_b`` (the thesis EKF) use the torque
    itself. ``mag_ref_o_T`` = the unit field × 3e-5 T (no physical magnitude in the source). ``A_oi_ref`` =
    a frame turning at ``[0, −ω_o, 0]`` (the rate the author's kinematics assume) instead of the saved matrix,
    whose rows turn differently. The fine sun σ is the declared 1e-3 (effective 0). Initial estimate = the
    author's ``q0 = [0, 0, 1, 0]``, ``ω = [0, ω_o, 0]`` at t = 0.
    """
    if isinstance(source, str | Path):
        with np.load(source, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    else:
        d = dict(source)
    missing = [k for k in AUTHOR_KEYS if k not in d]
    if missing:
        raise ValueError(f"{missing[0]}: array of the author's telemetry missing (also missing: {missing[1:]})")
    am = json.loads(str(d["meta_json"]))
    wo = float(am["sim_constants"]["wo_rad_s"])
    n = d["t_s"].shape[0]
    q = np.asarray(d["q_true_orc2b_scalar_last"], dtype=float)
    from testbed.attitude import quat_to_dcm

    A_true = quat_to_dcm(q)
    head = np.asarray(d["sun_head"])
    sun = np.asarray(d["sun_meas_b"], dtype=float)
    sun_ok = np.any(sun != 0.0, axis=1)
    if not np.array_equal(sun_ok, head > 0):
        raise ValueError("sun_head: disagrees with the non-zero sun measurements")
    arrays: dict[str, Any] = {"t_s": np.asarray(d["t_s"], dtype=float)}
    for ours, meas, ref in (("mag", "mag_meas_b", "mag_ref_orc"), ("nadir", "earth_meas_b", "earth_ref_orc")):
        v = np.asarray(d[meas], dtype=float)
        arrays[f"meas_{ours}"] = v
        arrays[f"valid_{ours}"] = np.any(v != 0.0, axis=1).astype(float)
        arrays[REF_OF[ours]] = np.asarray(d[ref], dtype=float)
    arrays["meas_sun_fine"] = np.where((head == 1)[:, None], sun, np.nan)
    arrays["meas_sun_coarse"] = np.where((head == 2)[:, None], sun, np.nan)
    arrays["valid_sun_fine"] = (head == 1).astype(float)
    arrays["valid_sun_coarse"] = (head == 2).astype(float)
    arrays["ref_sun_o"] = np.asarray(d["sun_ref_orc"], dtype=float)
    arrays["mag_ref_o_T"] = arrays["ref_mag_o"] * AUTHOR_FIELD_T
    arrays["omega_o_ref"] = np.full(n, wo)
    if "r_eic_m" in d:
        arrays["r_ref_m"] = np.linalg.norm(np.asarray(d["r_eic_m"], dtype=float), axis=1)
    elif "r_norm_m" in d:
        arrays["r_ref_m"] = np.asarray(d["r_norm_m"], dtype=float)
    else:
        raise ValueError("r_eic_m: array of the author's telemetry missing (or r_norm_m)")
    arrays["eclipse_ref"] = 1.0 - np.asarray(d["sun_in_view"], dtype=float)
    arrays["wheel_h_meas"] = np.asarray(d["h_wheels_meas_b_Nms"], dtype=float)
    arrays["wheel_torque_cmd"] = np.asarray(d["Nw_cmd_b_Nm"], dtype=float)
    Nm = np.asarray(d["Nm_magnetic_b_Nm"], dtype=float)
    arrays["magnetic_torque_cmd_b"] = Nm
    # the noise-free body field the author's controller used (B_sbc = A_true @ mag_ref_orc, its README §4)
    b_unit = d["mag_author_true_sbc_b"] if "mag_author_true_sbc_b" in d else np.einsum(
        "nij,nj->ni", A_true, np.asarray(d["mag_ref_orc"], dtype=float))
    b = np.asarray(b_unit, dtype=float) * AUTHOR_FIELD_T
    arrays["dipole_cmd_b"] = np.cross(b, Nm) / np.sum(b * b, axis=1)[:, None]
    along = np.sum(Nm * b, axis=1) / np.linalg.norm(b, axis=1)
    lost = float(np.sqrt(np.mean(along**2)) / max(np.sqrt(np.mean(np.sum(Nm**2, axis=1))), 1e-300))
    arrays["q_bo"] = q
    arrays["omega_bi_b"] = np.asarray(d["w_bi_true_b_rad_s"], dtype=float)
    sun_ref = np.asarray(d["sun_ref_orc"], dtype=float)
    arrays["sun_true_b"] = np.einsum("nij,nj->ni", A_true, sun_ref)
    arrays["eclipse"] = arrays["eclipse_ref"].copy()
    fault = str(am.get("fault", "None"))
    arrays[f"label_{fault}"] = np.asarray(d["fault_active"], dtype=float).astype(bool)
    for theirs, ours in AUTHOR_OPTIONAL.items():
        if theirs in d:
            arrays[ours] = np.asarray(d[theirs], dtype=float)
    subs = [
        "dipole_cmd_b: dipole b×N/|b|² from the author's magnetic torque N and the noise-free body field b its "
        f"controller used (along-field torque lost, RMS fraction {lost:.3f}); estimators reading "
        "Controls.magnetic_torque_b (the thesis EKF) use the torque itself",
        f"mag_ref_o_T: the author's unit field direction x {AUTHOR_FIELD_T} T (the source has no field magnitude)",
        "A_oi_ref: a frame turning at [0, -omega_o, 0] from the identity (the rate the author's kinematics assume), "
        "not the saved A_eic2orc",
        "sigma['sun_fine']: the declared 1e-3 (the author's effective fine-sun noise is 0)",
        "nadir: the author's earth sensor measures the zenith; measurement and reference are both zenith",
        "initial: the author's EKF start q0 = [0, 0, 1, 0], omega = [0, omega_o, 0] at t = 0",
    ]
    for s in subs:
        log.info("author telemetry (%s): %s", fault, s)
    meta = {"source": f"author simulator {am.get('author_repo', '')} @ {str(am.get('author_commit', ''))[:7]}, "
                      f"fault {fault}, seed {am.get('seed')}",
            "author_fault": fault, "sigma": AUTHOR_SIGMA, "dt_s": float(am.get("dt_s", 1.0)),
            "substitutions": subs, "inertia_kg_m2": np.diag(am["sim_constants"]["Inertia_kgm2"]).tolist(),
            "dipole_lost_fraction": lost,
            "initial": {"t_s": 0.0, "q_bo": [0.0, 0.0, 1.0, 0.0], "omega_bi_b": [0.0, wo, 0.0]},
            "labels": {fault: {"target": "", "kind": "author"}}}
    if "author_metric_mean_deg" in am:  # the mean of the author's own per-step metric (trimmed copies)
        meta["author_metric_mean_deg"] = float(am["author_metric_mean_deg"])
    elif "author_metric_deg" in arrays:
        meta["author_metric_mean_deg"] = float(np.mean(arrays["author_metric_deg"]))
    return from_arrays(arrays, meta)


def from_eqf_csv(path: str | Path) -> Telemetry:
    """gtsam's ``Data/EqFdata.csv`` (Fornasier et al. 2022's ABC-EqF data, 200 Hz) in the external format.

    Columns: ``t``; truth ``q_w, q_x, q_y, q_z`` (a Hamilton, active ``R = gRb``: ``v_g = R v_b``), gyro bias
    ``b_*``; the calibration of sensor 0 ``cq_*_0`` (active ``S``: ``y₀ = Sᵀ Rᵀ d₀``); gyro ``w_*`` with σ
    ``std_w_*``; direction measurements ``y_*_0``, ``y_*_1`` (NaN when absent) with σ ``std_y_*_i`` and their
    global references ``d_*_0``, ``d_*_1``.

    Mapping: ORC = the data's global frame, not rotating (``omega_o_ref = 0``, ``A_oi_ref = I``); ``q_bo`` =
    the scalar-last quaternion of ``A_bo = Rᵀ`` (testbed convention, DESIGN.md); gyro = ``w`` (bias included);
    sensor 1 → ``mag`` slot, sensor 0 → ``sun_fine`` slot (names are slots; σ from the file's per-axis σ, first
    component). Substitution: sensor 0 is rotated back to body by the file's **known** calibration
    (``y_b = S y₀``) — our estimators have no calibration state; the EqF estimates ``S`` online.
    Truth extras: ``gyro_bias_true``, ``calibration_q_bo`` (scalar-last ``Sᵀ``).
    """
    df = pd.read_csv(path)
    need = ["t", "q_w", "q_x", "q_y", "q_z", "w_x", "w_y", "w_z", "y_x_0", "y_x_1", "d_x_0", "d_x_1", "cq_w_0"]
    for c in need:
        if c not in df.columns:
            raise ValueError(f"{c}: column of EqFdata.csv missing")
    from testbed.attitude import quat_to_dcm

    def hamilton_active_to_A(w: np.ndarray, xyz: np.ndarray) -> np.ndarray:
        # active R (v_g = R v_b) of a Hamilton quaternion [w, x, y, z]; A_bo = Rᵀ is the scalar-last
        # quaternion [x, y, z, w] under the testbed's A(q) (Eq 3.10: A([e, q4]) = R([q4, e])ᵀ)
        return np.column_stack([xyz, w])

    t = df["t"].to_numpy(dtype=float)
    q_bo = hamilton_active_to_A(df["q_w"].to_numpy(), df[["q_x", "q_y", "q_z"]].to_numpy())
    cq = hamilton_active_to_A(df["cq_w_0"].to_numpy(), df[["cq_x_0", "cq_y_0", "cq_z_0"]].to_numpy())
    S_T = quat_to_dcm(cq)  # A(cq) = Sᵀ
    y0 = df[["y_x_0", "y_y_0", "y_z_0"]].to_numpy(dtype=float)
    y1 = df[["y_x_1", "y_y_1", "y_z_1"]].to_numpy(dtype=float)
    y0_b = np.einsum("nji,nj->ni", S_T, y0)  # S y₀
    v0 = np.all(np.isfinite(y0), axis=1)
    v1 = np.all(np.isfinite(y1), axis=1)
    sig0 = float(np.nanmedian(df["std_y_x_0"].to_numpy(dtype=float)))
    sig1 = float(np.nanmedian(df["std_y_x_1"].to_numpy(dtype=float)))
    n = t.size
    arrays = {
        "t_s": t, "q_bo": q_bo, "gyro": df[["w_x", "w_y", "w_z"]].to_numpy(dtype=float),
        "meas_mag": y1, "valid_mag": v1.astype(float), "ref_mag_o": df[["d_x_1", "d_y_1", "d_z_1"]].to_numpy(float),
        "meas_sun_fine": y0_b, "valid_sun_fine": v0.astype(float),
        "ref_sun_o": df[["d_x_0", "d_y_0", "d_z_0"]].to_numpy(float),
        "A_oi_ref": np.tile(np.eye(3), (n, 1, 1)), "omega_o_ref": np.zeros(n),
        "gyro_bias_true": df[["b_x", "b_y", "b_z"]].to_numpy(dtype=float), "calibration_q_bo": cq,
        "eqf_y0_sensor": y0,
    }
    # the truth body rate: the gyro minus the true bias (the file gives no noise-free rate)
    arrays["omega_bi_b"] = arrays["gyro"] - arrays["gyro_bias_true"]
    subs = ["meas_sun_fine: EqF sensor 0 rotated to body by the file's known calibration S (no calibration "
            "state in our estimators; the EqF estimates S)",
            "omega_bi_b (truth): gyro minus the true bias (the file has no noise-free rate)",
            "sensor slots: EqF sensor 1 -> 'mag', sensor 0 -> 'sun_fine' (names only)"]
    meta = {"source": f"gtsam Data/EqFdata.csv ({n} rows)", "sigma": {"mag": sig1, "sun_fine": sig0},
            "gyro_enabled": True, "gyro_sigma_rad_s": float(df["std_w_x"].median()),
            "gyro_bias_walk_rad_s_sqrt_s": float(df["std_b_x"].median()), "substitutions": subs,
            "initial": {"t_s": float(t[0]), "q_bo": [0.0, 0.0, 0.0, 1.0], "omega_bi_b": [0.0, 0.0, 0.0]}}
    for s in subs:
        log.info("EqF data: %s", s)
    return from_arrays(arrays, meta)
