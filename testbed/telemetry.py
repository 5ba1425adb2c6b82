"""Telemetry: per-step arrays of one run (truth, measurements, references, actuation, labels).

A :class:`Telemetry` is a dict of arrays over steps (first axis N) plus metadata (the scenario as TOML, its
hash, the anomaly labels' targets). It round-trips through a pandas DataFrame (one column per array
component, e.g. ``q_bo_0 … q_bo_3``, ``A_oi_ref_0_0``) and Parquet (metadata in the file's schema).
:meth:`Telemetry.measurements` and :meth:`Telemetry.controls` rebuild exactly what the onboard software saw
at a step, so every replay sees identical inputs. Telemetry from elsewhere (another simulator, a mission) enters through
the documented external format of :mod:`testbed.telemetry_import` (docs/telemetry.md).

Array names (W = number of wheels):

=====================  ===========  =====================================================================
name                   shape        meaning
=====================  ===========  =====================================================================
t_s                    (N,)         time since epoch (s)
q_bo, q_bi             (N, 4)       true attitude (scalar last)
omega_bi_b             (N, 3)       true body rate (rad/s)
h_w                    (N, W)       true wheel momenta (N·m·s)
eclipse                (N,)         truth eclipse flag
sun_true_b             (N, 3)       true unit sun direction in body
nadir_true_b           (N, 3)       true unit nadir in body
mag_true_b_T           (N, 3)       true Earth field in body (T)
meas_<s>, valid_<s>    (N, 3), (N,) direction sensor ``s`` (NaN where invalid)
ref_<s>_o              (N, 3)       onboard reference unit vector in ORC for sensor ``s``
mag_ref_o_T            (N, 3)       onboard model field in ORC (T)
omega_o_ref            (N,)         onboard orbit rate (rad/s)
r_ref_m                (N,)         onboard orbit radius |r| (m)
eclipse_ref            (N,)         modelled eclipse flag
A_oi_ref               (N, 3, 3)    onboard EIC → ORC matrix
star_q_bi, star_valid  (N, 4), (N,) star tracker
gyro                   (N, 3)       gyro output (NaN when there is none)
wheel_h_meas           (N, W)       tachometer
wheel_torque_cmd       (N, W)       commanded motor torques (N·m)
wheel_torque_applied   (N, W)       applied motor torques after saturation and anomalies
dipole_cmd_b           (N, 3)       commanded dipole after coil saturation (A·m²)
dipole_applied_b       (N, 3)       coil dipole reaching the plant (after plant-side anomalies)
dipole_extra_b         (N, 3)       anomaly dipole (A·m²)
magnetic_torque_cmd_b  (N, 3)       optional: commanded magnetic *torque* (N·m) of outside telemetry whose
                                    actuator is a torque (:mod:`testbed.telemetry_import`); absent otherwise
magnetic_torque_b      (N, 3)       applied magnetic torque (N·m)
aero_torque_b          (N, 3)       aerodynamic torque (N·m)
gg_torque_b            (N, 3)       gravity-gradient torque at the step start (N·m)
mode                   (N,)         controller mode (0 nadir, 1 sun following)
q_c                    (N, 4)       commanded q_bo
label_<anomaly>        (N,)         ground-truth label of each injected anomaly
effect_<anomaly>__<c>  (N,)         effect ratio of that anomaly on channel ``c`` (``anomalies.base``)
=====================  ===========  =====================================================================
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.interfaces import Controls, Measurements

__all__ = ["FORMAT", "Telemetry"]

# Version of the array set above: raised whenever an array is added, removed or changes meaning, so telemetry
# written by an older testbed (a study's cache, a saved Parquet file) is refused by name instead of replayed
# with a missing input. 2: ``r_ref_m`` (onboard orbit radius) added.
FORMAT = 2


REF_OF = {"sun_fine": "ref_sun_o", "sun_coarse": "ref_sun_o", "nadir": "ref_nadir_o", "mag": "ref_mag_o"}


def flatten_columns(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One column per array component: ``name`` for (N,) arrays, ``name_i_j…`` for (N, …) arrays (row-major)."""
    cols: dict[str, np.ndarray] = {}
    for name, arr in arrays.items():
        arr = np.asarray(arr)
        if arr.ndim == 1:
            cols[name] = arr
        else:
            flat = arr.reshape(arr.shape[0], -1)
            for j, idx in enumerate(np.ndindex(*arr.shape[1:])):
                cols[name + "_" + "_".join(map(str, idx))] = flat[:, j]
    return cols


@dataclass
class Telemetry:
    """Arrays over steps and run metadata.

    Attributes
    ----------
    arrays : dict[str, ndarray]
        Every array has first dimension ``n_steps`` (see the module table).
    meta : dict
        ``scenario_toml``, ``scenario_hash``, ``dt_s``, ``sigma`` (per direction sensor), ``wheel_axes_b``,
        ``star_sigma``, ``labels`` (anomaly name → {"target", "kind"}), ``versions``.
    """

    arrays: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    @property
    def n_steps(self) -> int:
        """Number of steps N."""
        return int(self.arrays["t_s"].shape[0])

    @property
    def dt_s(self) -> float:
        """Step (s)."""
        return float(self.meta["dt_s"])

    @property
    def label_names(self) -> list[str]:
        """Names of the anomaly label columns (without the ``label_`` prefix)."""
        return [k[6:] for k in self.arrays if k.startswith("label_")]

    def scenario(self):
        """The :class:`testbed.scenario.Scenario` this telemetry was simulated from."""
        from testbed.scenario import loads

        return loads(self.meta["scenario_toml"])

    # ------------------------------------------------------------------------------------------ replay
    def measurements(self, k: int) -> Measurements:
        """What the onboard software saw at step ``k``: read-only arrays and mappings
        (:class:`testbed.replay.ReplayInputs`, the one builder of replay inputs; a replay builds it once)."""
        from testbed.replay import ReplayInputs

        return ReplayInputs(self, k, k + 1).measurements(k)

    def controls(self, k: int) -> Controls:
        """The commanded actuation of step ``k`` (what the onboard dynamics model may use; read-only)."""
        from testbed.replay import ReplayInputs

        return ReplayInputs(self, k, k + 1).controls(k)

    # ------------------------------------------------------------------------------------------ I/O
    def to_dataframe(self) -> pd.DataFrame:
        """One row per step, one column per array component; ``attrs["testbed"]`` holds the metadata."""
        shapes = {name: list(arr.shape[1:]) for name, arr in self.arrays.items()}
        df = pd.DataFrame(flatten_columns(self.arrays))
        df.attrs["testbed"] = {**self.meta, "shapes": shapes}
        return df

    @classmethod
    def from_dataframe(cls, df: pd.DataFrame, meta: dict[str, Any] | None = None) -> Telemetry:
        """Inverse of :meth:`to_dataframe` (``meta`` defaults to ``df.attrs["testbed"]``).

        Raises ``ValueError`` naming ``meta["format"]`` if the telemetry was written in another
        :data:`FORMAT` (simulate it again)."""
        meta = dict(meta if meta is not None else df.attrs["testbed"])
        if meta.get("format") != FORMAT:
            raise ValueError(f"meta['format']: telemetry format {meta.get('format')!r}, this testbed reads "
                             f"{FORMAT} (written by another testbed version: simulate it again)")
        shapes = meta.pop("shapes")
        arrays = {}
        for name, tail in shapes.items():
            if not tail:
                arrays[name] = df[name].to_numpy()
            else:
                names = [name + "_" + "_".join(map(str, idx)) for idx in np.ndindex(*tail)]
                arrays[name] = df[names].to_numpy().reshape(len(df), *tail)
        return cls(arrays, meta)

    def to_parquet(self, path: str | Path) -> None:
        """Write to Parquet; metadata (scenario TOML, hash, shapes) goes into the file's schema metadata."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        df = self.to_dataframe()
        meta = df.attrs.pop("testbed")
        table = pa.Table.from_pandas(df, preserve_index=False)
        table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                               b"testbed": json.dumps(meta).encode()})
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        pq.write_table(table, tmp)
        tmp.replace(path)  # atomic: an interrupted write never leaves a half file

    @classmethod
    def from_parquet(cls, path: str | Path) -> Telemetry:
        """Read a file written by :meth:`to_parquet`."""
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        meta = json.loads(table.schema.metadata[b"testbed"])
        df = table.to_pandas()
        return cls.from_dataframe(df, meta)
