"""Plug-in loading shared by every registry: modules named by the user, entry points of installed packages.

Three ways fill a registry (DESIGN.md "Plug-ins"):

1. the package's own entries (written in its registry module);
2. **entry points** of installed distributions, one group per registry — ``attitude_fdir_testbed.estimators``,
   ``attitude_fdir_testbed.anomalies``, ``attitude_fdir_testbed.detectors``, ``attitude_fdir_testbed.isolators``.
   An entry point names a *module* (importing it registers its entries) or a *callable* taking no argument
   (calling it registers them). They are loaded when the registry is first used, in every process (so joblib and
   Dask workers see them without being told);
3. **modules named with** ``--plugin module[,module]`` on a study's command line: :func:`import_plugins` imports
   them in the parent and the runner imports them again in every worker before its first run.

``testbed`` knows no registry: :class:`Registry` is a ``dict`` that calls a loader once, on first use, and the
packages (``estimators``, ``anomalies``, ``fdir``) give it their group name.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import sys
import types
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any

__all__ = ["GROUPS", "PluginError", "Registry", "import_plugins", "load_entry_points", "parse_plugins",
           "plugin_paths"]

#: The entry-point group of each registry.
GROUPS = {
    "estimators": "attitude_fdir_testbed.estimators",
    "anomalies": "attitude_fdir_testbed.anomalies",
    "detectors": "attitude_fdir_testbed.detectors",
    "isolators": "attitude_fdir_testbed.isolators",
}


class PluginError(ImportError):
    """A plug-in module or entry point cannot be loaded (the message names it and the cause)."""


def parse_plugins(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """Module names from ``"a,b"`` (or a sequence of such strings): stripped, order kept, duplicates an error."""
    if text is None:
        return ()
    parts: list[str] = []
    for chunk in [text] if isinstance(text, str) else list(text):
        parts.extend(x.strip() for x in str(chunk).split(","))
    if any(not p for p in parts):
        raise PluginError(f"--plugin: empty module name in {text!r}")
    dup = sorted({p for p in parts if parts.count(p) > 1})
    if dup:
        raise PluginError(f"--plugin: module named twice: {', '.join(dup)}")
    bad = [p for p in parts if not all(s.isidentifier() for s in p.split("."))]
    if bad:
        raise PluginError(f"--plugin: not a module name: {', '.join(bad)} (give dotted module names, not paths)")
    return tuple(parts)


def import_plugins(modules: Iterable[str], paths: Iterable[str] = ()) -> list[types.ModuleType]:
    """Import each named module (once per process; importing registers its entries).

    Parameters
    ----------
    modules : iterable of str
        Dotted module names.
    paths : iterable of str
        Folders put on ``sys.path`` first if missing (the parent's location of each plug-in, so a worker started
        elsewhere finds a module that lives outside the repository).

    Raises
    ------
    PluginError
        Naming the module and the error its import raised.
    """
    for p in paths:
        if p and p not in sys.path:
            sys.path.append(p)
    out = []
    for name in modules:
        try:
            out.append(importlib.import_module(name))
        except Exception as exc:  # ModuleNotFoundError, or the plug-in's own import-time error
            raise PluginError(f"--plugin {name}: cannot import ({type(exc).__name__}: {exc})") from exc
    return out


def plugin_paths(modules: Iterable[str]) -> tuple[str, ...]:
    """The ``sys.path`` folder each imported plug-in module was found under (for the workers)."""
    out: list[str] = []
    for name in modules:
        mod = sys.modules.get(name)
        f = getattr(mod, "__file__", None)
        if not f:
            continue
        folder = os.path.dirname(os.path.abspath(f))
        for _ in range(name.count(".") + (1 if os.path.basename(f) == "__init__.py" else 0)):
            folder = os.path.dirname(folder)
        if folder not in out:
            out.append(folder)
    return tuple(out)


def load_entry_points(group: str) -> list[str]:
    """Load every entry point of ``group``: import a module, or call a callable with no argument.

    A broken entry point does not stop the others: it is reported with a ``RuntimeWarning`` naming the entry point,
    its distribution and the error. Returns the names of the entry points loaded.
    """
    loaded = []
    for ep in importlib.metadata.entry_points(group=group):
        dist = getattr(getattr(ep, "dist", None), "name", "?")
        try:
            obj = ep.load()
            if not isinstance(obj, types.ModuleType):
                if not callable(obj):
                    raise TypeError(f"{ep.value} is neither a module nor a callable")
                obj()
        except Exception as exc:
            warnings.warn(f"entry point {ep.name} = {ep.value} (group {group}, distribution {dist}) failed to load: "
                          f"{type(exc).__name__}: {exc}", RuntimeWarning, stacklevel=2)
            continue
        loaded.append(ep.name)
    return loaded


class Registry(dict):
    """A name → factory ``dict`` that runs ``loader`` once, the first time it is read.

    The loader (typically ``lambda: load_entry_points(group)``) may itself register entries: reads made while it
    runs see the entries present so far. Writes never trigger it. Reading methods (``[]``, ``in``, iteration,
    ``len``, ``keys``/``values``/``items``, ``get``, ``copy``) all load first.
    """

    def __init__(self, data: Any = (), *, loader: Callable[[], Any] | None = None, group: str | None = None) -> None:
        super().__init__(data)
        self.group = group
        self._loader = loader
        self._state = "new" if loader is not None else "done"

    def ensure_loaded(self) -> None:
        """Run the loader now (once per process)."""
        if self._state != "new":
            return
        self._state = "loading"
        try:
            self._loader()
        finally:
            self._state = "done"

    def builtin_names(self) -> list[str]:
        """The names present without loading any entry point (cheap: for ``--help``)."""
        return list(dict.keys(self))

    def __getitem__(self, key: Any) -> Any:
        self.ensure_loaded()
        return super().__getitem__(key)

    def __contains__(self, key: object) -> bool:
        self.ensure_loaded()
        return super().__contains__(key)

    def __iter__(self):
        self.ensure_loaded()
        return super().__iter__()

    def __len__(self) -> int:
        self.ensure_loaded()
        return super().__len__()

    def keys(self):
        self.ensure_loaded()
        return super().keys()

    def values(self):
        self.ensure_loaded()
        return super().values()

    def items(self):
        self.ensure_loaded()
        return super().items()

    def get(self, key: Any, default: Any = None) -> Any:
        self.ensure_loaded()
        return super().get(key, default)

    def copy(self) -> dict:
        self.ensure_loaded()
        return dict(super().items())

    def __reduce__(self):  # pickles as a plain dict (a worker loads its own entry points)
        return (dict, (dict(super().items()),))
