"""Plot helpers shared by the study scripts (matplotlib, Agg backend)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["plt", "shade_eclipse"]


def shade_eclipse(ax: plt.Axes, t: np.ndarray, eclipse: np.ndarray) -> None:
    """Grey background where ``eclipse`` is true (the thesis's figure style); ``t`` in the axis' time unit."""
    edges = np.flatnonzero(np.diff(np.r_[0, np.asarray(eclipse, dtype=int), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.88", lw=0)
