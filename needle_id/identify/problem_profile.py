"""Profile-likelihood intervals on frozen grids, warm-started along the ridge.

The same intervals as :func:`lmfit.conf_interval` with ``sigmas=[0.95]`` (its
default F test: the profile chi-square of parameter ``i`` rises to
``chi2_best (1 + F_{0.95}(1, nfree) / nfree)``), computed with far fewer
simulator runs: the profile is followed from the optimum with the linearised
ridge ``d theta_j / d theta_i = A^-1_ji / A^-1_ii`` (``A = J^T J``) as the
warm start of each inner Gauss-Newton fit of the other parameters, and the
outer root is found by the quadratic model of the profile (exact for a linear
model) safeguarded by regula falsi once the root is bracketed.  Everything
runs on the objective's frozen grids, so the profile is a smooth function.
Like lmfit's intervals these treat every depth point as independent (too
narrow with correlated residuals): they are kept for comparison only.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from .problem_grid import GridObjective

__all__ = ["profile_intervals"]


def _inner_fit(obj: GridObjective, x: NDArray, i: int, lo: NDArray, hi: NDArray,
               max_iter: int = 8, tol: float = 1e-7) -> tuple[float, NDArray]:
    """min over the parameters other than ``i`` (log values, Gauss-Newton, bounded by clipping)."""
    others = [j for j in range(x.size) if j != i]
    r = obj.residuals(np.exp(x))
    chi = float(r @ r)
    for _ in range(max_iter):
        if not others:
            break
        Jo = np.vstack(obj.curve_jacobian(np.exp(x), others))
        step = np.linalg.lstsq(Jo, -r, rcond=None)[0]
        if float(np.max(np.abs(step))) < tol:
            break
        for _half in range(6):                       # backtrack when a full step does not help
            xn = x.copy()
            xn[others] = np.clip(x[others] + step, lo[others], hi[others])
            rn = obj.residuals(np.exp(xn))
            chin = float(rn @ rn)
            if chin <= chi:
                break
            step = step / 2
        else:
            break
        moved = float(np.max(np.abs(xn - x)))
        x, r, chi = xn, rn, chin
        if moved < tol:
            break
    return chi, x


def profile_intervals(obj: GridObjective, best_log: Sequence[float], bounds_log: Sequence[tuple[float, float]],
                      level: float = 0.95, tol_log: float = 1e-4,
                      max_outer: int = 12) -> tuple[list[tuple[float, float] | None], int]:
    """Profile-likelihood intervals of every parameter, in log parameters.

    Parameters
    ----------
    obj : GridObjective
        The objective, frozen at (or next to) the optimum.
    best_log : sequence of float
        The optimum (log parameters).
    bounds_log : sequence of (float, float)
        Log bounds; an interval side that reaches its bound without the
        threshold is open (``None`` for that parameter).
    level : float
        Confidence level of lmfit's F test.
    tol_log : float
        Accuracy of the interval ends in log parameters (1e-4: 0.01 %).

    Returns
    -------
    intervals : list of (lo, hi) or None
        Per parameter, in log values.
    n_profile_points : int
        Inner fits made (for reporting).
    """
    best = np.asarray(best_log, float)
    lo_b = np.array([b[0] for b in bounds_log], float)
    hi_b = np.array([b[1] for b in bounds_log], float)
    r0 = obj.residuals(np.exp(best))
    chi0 = float(r0 @ r0)
    p = best.size
    nfree = max(r0.size - p, 1)
    rise = chi0 * stats.f.ppf(level, 1, nfree) / nfree           # chi2 rise at the interval end
    J = np.vstack(obj.curve_jacobian(np.exp(best)))
    A_inv = np.linalg.pinv(J.T @ J)
    out: list[tuple[float, float] | None] = []
    n_points = 0
    for i in range(p):
        ridge = A_inv[:, i] / A_inv[i, i] if A_inv[i, i] > 0 else np.eye(p)[i]
        ends = []
        for d in (-1.0, 1.0):
            dt = d * math.sqrt(rise * max(A_inv[i, i], 1e-300))   # quadratic guess
            below: tuple[float, float] | None = (0.0, -rise)       # (offset, g) with g < 0
            above: tuple[float, float] | None = None
            end = None
            for _ in range(max_outer):
                t = float(np.clip(best[i] + dt, lo_b[i], hi_b[i]))
                x0 = np.clip(best + (t - best[i]) * ridge, lo_b, hi_b)
                x0[i] = t
                chi, _x = _inner_fit(obj, x0, i, lo_b, hi_b)
                n_points += 1
                g = chi - chi0 - rise
                off = t - best[i]
                if g < 0:
                    below = (off, g)
                    if t in (lo_b[i], hi_b[i]):
                        break                                       # open at the bound
                else:
                    above = (off, g)
                if abs(g) <= 1e-6 * rise:
                    end = t
                    break
                if above is not None:                               # bracketed: regula falsi
                    (a, ga), (b, gb) = below, above
                    new = a - ga * (b - a) / (gb - ga)
                else:                                               # quadratic model through the optimum
                    curv = (chi - chi0) / off**2 if off != 0 and chi > chi0 else 0.0
                    new = d * math.sqrt(rise / curv) if curv > 0 else 2 * off
                    if abs(new) <= abs(off):
                        new = 1.5 * off
                if abs(new - off) < tol_log:
                    end = best[i] + new
                    break
                dt = new
            ends.append(end)
        out.append((ends[0], ends[1]) if None not in ends else None)
    return out, n_points
