"""The numba compile cache is keyed by the testbed's source (testbed.numba_cache): an edit anywhere in the
compiled packages selects a fresh cache, so no kernel runs code older than its sources."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import testbed
from testbed import numba_cache


def _tree(root: Path, text: str) -> None:
    for pkg in ("testbed", "estimators"):
        (root / pkg).mkdir(parents=True, exist_ok=True)
        (root / pkg / "__init__.py").write_text("")
    (root / "estimators" / "kernels.py").write_text(text)


def test_source_hash_changes_with_any_file_of_any_compiled_package(tmp_path):
    _tree(tmp_path, "x = 1\n")
    h0 = numba_cache.source_hash(tmp_path)
    assert numba_cache.source_hash(tmp_path) == h0  # deterministic
    (tmp_path / "estimators" / "kernels.py").write_text("x = 2\n")
    h1 = numba_cache.source_hash(tmp_path)
    assert h1 != h0
    (tmp_path / "testbed" / "extra.py").write_text("")  # a new (empty) file changes it too
    assert numba_cache.source_hash(tmp_path) != h1
    (tmp_path / "docs").mkdir()
    h2 = numba_cache.source_hash(tmp_path)
    (tmp_path / "docs" / "notes.py").write_text("y = 3\n")  # outside the compiled packages: no change
    assert numba_cache.source_hash(tmp_path) == h2


def test_import_points_numba_at_the_current_source_version():
    import numba

    d = Path(numba.config.CACHE_DIR)
    assert testbed.NUMBA_CACHE_DIR is not None and d == testbed.NUMBA_CACHE_DIR
    assert d.name == numba_cache.source_hash() and d.is_dir()


def test_location_follows_the_environment_and_off_leaves_numba_alone(tmp_path):
    code = ("import os, testbed, numba; print(testbed.NUMBA_CACHE_DIR); "
            "print(numba.config.CACHE_DIR or '-')")
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "TESTBED_NUMBA_CACHE")}
    root = str(Path(testbed.__file__).resolve().parent.parent)
    out = subprocess.run([sys.executable, "-c", code], env={**env, "TESTBED_NUMBA_CACHE": str(tmp_path)},
                         capture_output=True, text=True, check=True, cwd=root).stdout.split()
    assert out[0] == out[1] == str(tmp_path / numba_cache.source_hash())
    # a child process inherits the configured directory and keeps it (no nested hash directory)
    out = subprocess.run([sys.executable, "-c", code], env={**env, "NUMBA_CACHE_DIR": out[0]},
                         capture_output=True, text=True, check=True, cwd=root).stdout.split()
    assert out[0] == out[1] == str(tmp_path / numba_cache.source_hash())
    out = subprocess.run([sys.executable, "-c", code], env={**env, "TESTBED_NUMBA_CACHE": "off"},
                         capture_output=True, text=True, check=True, cwd=root).stdout.split()
    assert out == ["None", "-"]


def test_old_idle_source_versions_are_pruned(tmp_path):
    import time

    for i in range(numba_cache.KEEP + 3):
        d = tmp_path / f"{i:016x}"
        d.mkdir()
        os.utime(d, (1_000_000 + i, 1_000_000 + i))  # idle since 1970
    recent = tmp_path / ("e" * 16)  # beyond KEEP but used an hour ago: kept
    recent.mkdir()
    os.utime(recent, (time.time() - 3600.0,) * 2)
    current = tmp_path / ("f" * 16)
    current.mkdir()
    (tmp_path / "not-a-version").mkdir()  # foreign directories are left alone
    numba_cache._prune(tmp_path, current)
    left = sorted(p.name for p in tmp_path.iterdir())
    # KEEP - 1 besides the current: the recent one and the KEEP - 2 newest of the idle ones
    newest = [f"{i:016x}" for i in range(numba_cache.KEEP + 3)][-(numba_cache.KEEP - 2):]
    assert left == sorted([*newest, "e" * 16, "f" * 16, "not-a-version"])
