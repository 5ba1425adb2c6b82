"""Write a stored reference file (``.npz``) with the metadata that says how it was made.

Shared by the reference tools (``tools/fg_reference.py``, ``tools/thesis_ekf_reference.py``): the arrays and a
``meta`` entry, a JSON string with the git commit of the repository and whether ``estimators/`` had uncommitted
changes, the Python and numpy versions, any extra fields the tool gives (its parameters, other versions) and
the command that produced the file.
"""

from __future__ import annotations

import json
import platform
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["write_reference"]


def write_reference(out: Path, arrays: dict[str, np.ndarray], root: Path, command: str, **fields: Any) -> dict:
    """Save ``arrays`` and their ``meta`` to ``out`` (compressed ``.npz``), print the meta and the file size.

    Parameters
    ----------
    out : Path
        The file to write (its folder is created).
    arrays : dict of str to ndarray
        The reference arrays.
    root : Path
        The repository whose commit and ``estimators/`` state are recorded.
    command : str
        The command line that produced the file.
    **fields
        Further meta fields (the tool's parameters, library versions).

    Returns
    -------
    dict
        The meta written.
    """
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", str(root), "status", "--porcelain", "estimators"],
                                    capture_output=True, text=True, check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", True
    meta = {"commit": commit, "estimators_dirty": dirty, **fields, "python": platform.python_version(),
            "numpy": np.__version__, "command": command}
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, meta=np.array(json.dumps(meta)), **arrays)
    print(json.dumps(meta))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} kB, {len(arrays)} arrays)")
    return meta
