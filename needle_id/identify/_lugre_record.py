"""LuGre friction along a whole sampled record, compiled (the friction fit's dynamic stage).

The bristle ODE ``dz/dt = v - sigma0 |v| z / g(v)`` is linear in ``z`` at constant
``v``; with the position piecewise linear between samples it is integrated exactly
on each piece (as :func:`needle_id.model.forces.lugre_response` does for a
piecewise-constant velocity).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["lugre_record"]


@njit(cache=True)
def _g(v: float, fc: float, fs: float, vs: float) -> float:
    return max(fc + (fs - fc) * math.exp(-(v / vs) ** 2), 1e-12)


@njit(cache=True)
def _record(xs: NDArray, v: NDArray, dt: float, fc: float, fs: float, vs: float, s2: float,
            s0: float, s1: float) -> NDArray:
    n = xs.size
    q = np.empty(n)
    g0 = _g(v[0], fc, fs, vs)
    z = math.copysign(g0 / s0, v[0]) if v[0] != 0.0 else 0.0
    for k in range(n):
        if k > 0:
            vseg = (xs[k] - xs[k - 1]) / dt
            if vseg != 0.0:
                gseg = _g(vseg, fc, fs, vs)
                zss = math.copysign(gseg / s0, vseg)
                z = zss + (z - zss) * math.exp(-s0 * abs(vseg) * dt / gseg)
        g = _g(v[k], fc, fs, vs)
        zdot = v[k] - s0 * abs(v[k]) * z / g
        q[k] = s0 * z + s1 * zdot + s2 * v[k]
    return q


def lugre_record(xs: NDArray, v: NDArray, dt: float, fc: float, fs: float, vs: float, s2: float,
                 s0: float, s1: float) -> NDArray:
    """LuGre friction per unit length [N/m] at every sample of a uniform record.

    Parameters
    ----------
    xs, v : ndarray
        Position [m] (piecewise linear between samples) and velocity [m/s] at the samples.
    dt : float
        Sample interval [s].
    fc, fs, vs, s2, s0, s1 : float
        Coulomb and static level [N/m], Stribeck velocity [m/s], viscous coefficient
        [N s/m^2], bristle stiffness [N/m^2] and damping [N s/m^2].

    Returns
    -------
    ndarray
        ``sigma0 z + sigma1 dz/dt + sigma2 v``; the bristle state starts in steady
        sliding at the first sample's velocity (at rest: zero).
    """
    return _record(np.ascontiguousarray(xs, dtype=float), np.ascontiguousarray(v, dtype=float),
                   float(dt), float(fc), float(fs), float(vs), float(s2), float(s0), float(s1))
