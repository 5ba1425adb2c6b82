"""Example estimators (``docs/plugging-in.md``); not registered in ``estimators.ESTIMATORS``."""
