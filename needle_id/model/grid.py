"""Time grids for the simulator: uniform in insertion depth, graded after events."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["graded_time_grid"]


def _graded_interval(length: float, h_nom: float, first: float, growth: float) -> NDArray:
    """Step sizes covering ``length``: geometric from ``first`` up to ``h_nom``, then uniform."""
    steps = []
    h = min(first, h_nom)
    total = 0.0
    while h < h_nom and total + h < length:
        steps.append(h)
        total += h
        h *= growth
    rest = length - total
    if rest > 1e-12 * length:
        n_u = max(int(np.ceil(rest / h_nom - 1e-9)), 1)
        steps.extend([rest / n_u] * n_u)
    elif steps:
        steps[-1] += rest
    return np.asarray(steps)


def graded_time_grid(duration_s: float, events_s: NDArray, h_nom_s: float,
                     first_fraction: float, growth: float) -> NDArray:
    """Grid over ``[0, duration_s]`` that contains every event time as a node.

    After ``t = 0`` and after every event the step starts at
    ``first_fraction * h_nom_s`` and grows by ``growth`` up to ``h_nom_s``.
    """
    ev = np.unique(np.concatenate([[0.0], np.asarray(events_s, float), [duration_s]]))
    ev = ev[(ev >= 0) & (ev <= duration_s)]
    # drop events closer than a tiny fraction of the step to the previous node
    keep = np.concatenate([[True], np.diff(ev) > 1e-9 * h_nom_s])
    ev = ev[keep]
    ev[-1] = duration_s
    pieces = [np.array([0.0])]
    for a, b in zip(ev[:-1], ev[1:]):
        steps = _graded_interval(b - a, h_nom_s, first_fraction * h_nom_s, growth)
        nodes = a + np.cumsum(steps)
        nodes[-1] = b
        pieces.append(nodes)
    return np.concatenate(pieces)
