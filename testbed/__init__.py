"""Simulated world and machinery of the attitude-estimation and FDIR testbed (see docs/architecture.md)."""

__version__ = "0.1.0"

from testbed.numba_cache import configure as _configure_numba_cache

#: numba's compile cache for this source version (testbed.numba_cache); None: numba's default location
NUMBA_CACHE_DIR = _configure_numba_cache()
