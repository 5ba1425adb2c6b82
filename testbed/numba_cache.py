"""Where numba's on-disk compile cache lives: one directory per version of the testbed's source.

Numba's own cache (``@njit(cache=True)``) is invalidated when the *defining* file changes, not when a function it
calls (in another file) changes: a cached ``truth_loop`` stage keeps calling the old ``controller.control_law``
after an edit, and results silently come from the old code. The testbed therefore points
``numba.config.CACHE_DIR`` at a directory keyed by the hash of every ``.py`` file of its compiled packages
(``testbed``, ``anomalies``, ``estimators``, ``fdir``): any edit to any of them selects a fresh cache, so a
compiled kernel always matches the source it was compiled from (the same rule as a study's cached results:
keyed by everything that can change them, here the code). Numba's cache index adds its own version and the
CPU target.

Location: ``$TESTBED_NUMBA_CACHE`` if set, else ``$NUMBA_CACHE_DIR``, else ``~/.cache/attitude-fdir-testbed/numba``,
then ``/<source hash>``; ``TESTBED_NUMBA_CACHE=off`` leaves numba's default (next to the sources) untouched. The
:data:`KEEP` most recently used source versions are always kept; an older one is removed once unused for
:data:`MAX_IDLE_DAYS` days (so parallel checkouts never lose a cache they use).

:func:`configure` runs when ``testbed`` is imported (every compiled module of the four packages imports
``testbed`` first), i.e. before any ``@njit(cache=True)`` decorator looks the directory up.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
from pathlib import Path

__all__ = ["COMPILED_PACKAGES", "KEEP", "MAX_IDLE_DAYS", "cache_dir", "configure", "source_hash"]

#: Packages holding ``@njit(cache=True)`` kernels (their sources key the cache directory).
COMPILED_PACKAGES = ("testbed", "anomalies", "estimators", "fdir")
#: Source versions whose compiled caches are kept (most recently used first).
KEEP = 6
#: An older source version's cache is removed after this many days without use.
MAX_IDLE_DAYS = 7.0


def source_hash(root: Path | None = None, packages: tuple[str, ...] = COMPILED_PACKAGES) -> str:
    """SHA-256 (first 16 hex digits) of the relative paths and bytes of every ``.py`` file of ``packages``.

    Parameters
    ----------
    root : Path, optional
        The directory holding the packages (default: the parent of this package).
    packages : tuple of str
        Package directory names under ``root``; a missing one is skipped.
    """
    root = Path(__file__).resolve().parent.parent if root is None else Path(root)
    h = hashlib.sha256()
    for pkg in packages:
        d = root / pkg
        if not d.is_dir():
            continue
        for f in sorted(p for p in d.rglob("*.py") if "__pycache__" not in p.parts):
            h.update(str(f.relative_to(root)).encode())
            h.update(b"\0")
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path | None:
    """The compile-cache directory of this source version (None: ``TESTBED_NUMBA_CACHE=off``)."""
    base = os.environ.get("TESTBED_NUMBA_CACHE") or os.environ.get("NUMBA_CACHE_DIR")
    if base and Path(base).name == source_hash():  # inherited from a parent process that configured it
        return Path(base)
    if base is not None and base.strip().lower() == "off":
        return None
    if not base:
        base = str(Path.home() / ".cache" / "attitude-fdir-testbed" / "numba")
    return Path(base).expanduser() / source_hash()


def _prune(base: Path, current: Path) -> None:
    """Remove source-version directories under ``base`` beyond the :data:`KEEP` most recently used that have
    been idle for :data:`MAX_IDLE_DAYS` days."""
    try:
        dirs = [p for p in base.iterdir() if p.is_dir() and len(p.name) == 16 and p != current]
    except OSError:
        return
    dirs.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    cutoff = time.time() - MAX_IDLE_DAYS * 86400.0
    for p in dirs[KEEP - 1:]:
        if p.stat().st_mtime < cutoff:
            shutil.rmtree(p, ignore_errors=True)


def configure() -> Path | None:
    """Point numba's cache at :func:`cache_dir` (created; its mtime marks it used) and prune old versions."""
    d = cache_dir()
    if d is None:
        return None
    try:
        d.mkdir(parents=True, exist_ok=True)
        now = time.time()
        os.utime(d, (now, now))
    except OSError:  # read-only home: numba's default location
        return None
    import sys

    if "numba" in sys.modules:  # already configured from the environment: set its live value
        sys.modules["numba"].config.CACHE_DIR = str(d)
    else:  # numba reads it when first imported (no import here: ``import testbed`` stays cheap)
        os.environ["NUMBA_CACHE_DIR"] = str(d)
    _prune(d.parent, d)
    return d
