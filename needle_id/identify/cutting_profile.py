"""Profile-likelihood intervals of the cutting fit with the honest noise scale (issue 9).

The cutting fit (:func:`~needle_id.identify.cutting.fit_cutting`) is least
squares on the relative residuals of the per-velocity mean forces in the internal coordinates
``x = (K_I0, u, m)``, ``V_l = V_max (1 + e^u)``. Its noise variance is the larger of
the residual variance ``SSE / (n - 3)`` and the variance of a mean that the
trial-to-trial scatter shows (``mean(sd_v^2 / n_v)``: each trial has its own
K_I0 in the rig and in real tissue). A parameter's 95 % interval is the set of
values ``c`` whose profile ``min SSE(x | x_j = c)`` exceeds the minimum by at
most ``t^2 s^2`` (``t`` the 97.5 % Student quantile with the noise estimate's
degrees of freedom): the F-test profile interval, which follows the curved
V_l-m ridge where the local covariance does not. lmfit's ``conf_interval``
takes the residual scale alone, which can claim less noise than the trials show.

A profile that stays below the threshold up to the plausible limit of a
parameter (:data:`PLAUSIBLE`) is *open* there: the interval is one-sided and the
parameter is reported not identifiable, with the bound named.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq, least_squares
from scipy.stats import t as student_t

__all__ = ["PLAUSIBLE", "ProfileInterval", "noise_scale", "profile_interval", "threshold_sse"]

#: Plausible physical range per parameter, beyond which an open profile is reported:
#: V_l up to 5 m/s (about 20x the fastest Table I value, 0.28 m/s), m 0.1-10.
PLAUSIBLE: dict[str, tuple[float, float]] = {"K_I0_Pa_sqrt_m": (0.0, math.inf),
                                             "limiting_crack_speed_m_s": (0.0, 5.0),
                                             "crack_exponent_m": (0.1, 10.0)}


@dataclass(frozen=True)
class ProfileInterval:
    """A 95 % profile interval in the internal coordinate, with which ends are open."""

    low: float
    high: float
    open_low: bool
    open_high: bool


def noise_scale(sse: float, n_points: int, std_N: NDArray, n_trials: NDArray) -> tuple[float, float, str]:
    """Noise variance of a per-velocity mean, its degrees of freedom and its source.

    The larger of the residual variance ``sse / (n - 3)`` and the trial-based
    ``mean(sd_v^2 / n_v)`` (degrees of freedom ``sum(n_v - 1)``).
    """
    dof_r = max(n_points - 3, 1)
    s2_r = sse / dof_r
    sd, nt = np.asarray(std_N, float), np.asarray(n_trials, float)
    ok = np.isfinite(sd) & (nt > 1)
    if ok.any():
        s2_t = float(np.mean(sd[ok] ** 2 / nt[ok]))
        if s2_t > s2_r:
            return s2_t, float(np.sum(nt[ok] - 1)), "trial-to-trial scatter"
    return s2_r, float(dof_r), "residual scatter"


def profile_interval(residual: Callable[[NDArray], NDArray], x_hat: NDArray, j: int, step: float,
                     bounds: tuple[NDArray, NDArray], limits: tuple[float, float], threshold: float,
                     ) -> ProfileInterval:
    """95 % profile interval of coordinate ``j`` of a least-squares fit (residuals as given, weights included).

    Parameters
    ----------
    residual : callable
        ``residual(x)``, the fit's residual vector.
    x_hat : ndarray
        Best fit.
    j : int
        Coordinate profiled.
    step : float
        First step away from the estimate (e.g. the linear standard error).
    bounds : (ndarray, ndarray)
        Bounds of every coordinate for the inner minimisation.
    limits : (float, float)
        Plausible range of coordinate ``j``; the profile is open at a limit it
        reaches below the threshold.
    threshold : float
        Allowed increase of the sum of squares (``t^2 s^2``).
    """
    x_hat = np.asarray(x_hat, float)
    sse0 = float(np.sum(residual(x_hat) ** 2))
    free = [i for i in range(x_hat.size) if i != j]
    lb, ub = (np.asarray(b, float)[free] for b in bounds)
    start = {"x": x_hat[free].copy()}

    def excess(c: float) -> float:
        def r(y: NDArray) -> NDArray:
            x = x_hat.copy()
            x[j], x[free] = c, y
            return residual(x)
        best = None
        for y in (np.clip(start["x"], lb, ub), np.clip(x_hat[free], lb, ub)):
            o = least_squares(r, y, bounds=(lb, ub), x_scale="jac", xtol=1e-12, ftol=1e-12)
            if best is None or o.cost < best.cost:
                best = o
        start["x"] = best.x
        return 2.0 * float(best.cost) - sse0 - threshold

    # an estimate beyond a plausible limit: the profile is open on that side
    limits = (min(float(limits[0]), float(x_hat[j])), max(float(limits[1]), float(x_hat[j])))
    ends, opened = [], []
    step = abs(step) if math.isfinite(step) and step > 0 else 0.1 * max(abs(x_hat[j]), 1.0)
    for sign, limit in ((-1.0, limits[0]), (1.0, limits[1])):
        start["x"] = x_hat[free].copy()
        inside, h, found = float(x_hat[j]), step, None
        for _ in range(40):
            c = float(x_hat[j] + sign * h)
            if sign * (c - limit) >= 0:
                c = float(limit)
            if excess(c) > 0:
                found = c
                break
            inside = c
            if c == limit:
                break
            h *= 2.0
        if found is None:
            ends.append(float(limit))
            opened.append(True)
        else:
            start["x"] = x_hat[free].copy()
            ends.append(float(brentq(excess, inside, found, xtol=1e-3 * max(abs(step), 1e-12), rtol=1e-6))
                        if inside != found else found)
            opened.append(False)
    return ProfileInterval(ends[0], ends[1], opened[0], opened[1])


def threshold_sse(s2: float, dof: float, level: float = 0.95) -> float:
    """Allowed increase of the sum of squares for a ``level`` interval (F(1, dof) test)."""
    t = float(student_t.ppf(0.5 + level / 2, max(dof, 1.0)))
    return t * t * s2
