"""Simulated world and machinery of the attitude-estimation and FDIR testbed (see docs/architecture.md)."""

__version__ = "0.1.0"
