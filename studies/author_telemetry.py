"""The thesis author's own telemetry replayed: reproduction, "the author's world, our estimators", and the ablation.

``python -m studies.author_telemetry [--estimators a,b,…] [--faults None,Reflection,solarPanelDipole]
[--seed S] [--no-ablation] [--eqf-only] [--plugin module,…] [--out DIR]``

The study itself (what each table is, how every estimator is started) is :mod:`studies._author_world`; this
module is its command line, which imports only the standard library before parsing (``--help`` answers at once)
and re-exports the study's functions (``from studies.author_telemetry import load, replay_external``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Any

from studies import _common as sc

FAULTS = ("None", "Reflection", "solarPanelDipole")


def parser() -> argparse.ArgumentParser:
    """The command line (no estimator module imported)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimators", default=None,
                    help="comma-separated registry names (default: all); " + sc.names_help(sc.estimator_names()))
    ap.add_argument("--faults", default=None, help="author runs (default: all); one or more of: " + ", ".join(FAULTS))
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of our preset's telemetry in the ablation")
    ap.add_argument("--no-ablation", action="store_true")
    ap.add_argument("--eqf-only", action="store_true", help="only the gtsam EqF data comparison")
    ap.add_argument("--plugin", action="append", default=None, metavar="MODULE[,MODULE]",
                    help="import these modules (which register estimators) first; repeatable")
    ap.add_argument("--out", type=Path, default=Path("out/author_telemetry"))
    return ap


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = parser()
    args = ap.parse_args(argv)
    sc.check_out(ap, args.out)
    sc.load_plugins(ap, args)
    import estimators

    try:
        names = sc.parse_list(args.estimators, list(estimators.ESTIMATORS), "estimators")
        faults = tuple(sc.parse_list(args.faults, list(FAULTS), "faults"))
    except sc.StudyUsageError as exc:
        ap.error(str(exc))
    from studies._author_world import run

    return run(names, faults, args.seed, args.no_ablation, args.eqf_only, args.out)


def __getattr__(name: str) -> Any:  # the study's functions and constants, imported on first use
    if name.startswith("__"):
        raise AttributeError(name)
    return getattr(importlib.import_module("studies._author_world"), name)


if __name__ == "__main__":
    main()
    sys.exit(0)
