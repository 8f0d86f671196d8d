"""Figures in the spirit of the paper's Figs. 5-7: measured spread and prediction per condition."""

from __future__ import annotations

import math
from typing import Any, Sequence

from .tables import ConditionPrediction

__all__ = ["deflection_panels"]


def deflection_panels(predictions: Sequence[ConditionPrediction], ncols: int = 3) -> Any:
    """One panel per condition: mean +- std of repeats (dashed, band) and prediction (solid)."""
    import matplotlib.pyplot as plt

    n = max(len(predictions), 1)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, min(ncols, n), figsize=(4.2 * min(ncols, n), 3.2 * nrows),
                             squeeze=False, constrained_layout=True)
    for ax, p in zip(axes.flat, predictions):
        m = p.measurement
        d = 1e3 * m.depth_m
        ax.fill_between(d, 1e3 * (m.deflection_m - m.std_m), 1e3 * (m.deflection_m + m.std_m),
                        color="0.8", label="measured ± std")
        ax.plot(d, 1e3 * m.deflection_m, "k--", lw=1.2, label="measured mean")
        ax.plot(d, 1e3 * p.simulated_m, "C3-", lw=1.5, label="model")
        ax.set_title(f"{m.condition.label} ({p.role}), RMSE {1e3 * p.rmse_m:.2f} mm", fontsize=9)
        ax.set_xlabel("depth [mm]")
        ax.set_ylabel("tip deflection [mm]")
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[len(predictions):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    return fig
