"""Prescribed motion inside the kernel: tip depth, velocity, cutting force, rotations, friction.

:func:`motion` evaluates, at any time, the piecewise-linear insertion
``X(t)``, the cutting force (entry ramp, fresh tissue only), the bevel sign
after the rotations (or the torsion-lag bevel angle) and the LuGre friction
force, from the per-segment data prepared by :mod:`needle_id.model.simulator`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["motion"]


@njit(cache=True)
def _segment(kt, tau):
    """Index j of the knot interval with kt[j] < tau <= kt[j+1] (clipped)."""
    lo, hi = 0, kt.shape[0] - 1
    if tau <= kt[0]:
        return 0
    if tau >= kt[hi]:
        return hi - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if kt[mid] < tau:
            lo = mid
        else:
            hi = mid
    return lo


@njit(cache=True)
def motion(mot, tau, out):
    """Prescribed quantities at time tau: X, V, F_c_xi, F_c_eta, q_f, fresh (0/1).

    ``mot`` = (kt, kx, kv, cmax, fc_seg, lug (4, nseg): z0, zss, rate, g,
    lug_par (s0, s1, s2, on), rot_t, sign0, sin_a, cos_a, ramped, l_b, cut_tol,
    lag_on, rot_depth, lag_delay, lag_span).  With the torsion lag on, the bevel
    angle of each rotation ramps from 0 to pi over the tip depths
    ``[d_r + delay, d_r + delay + span]`` and the transverse force is scaled by
    ``cos(angle)``.
    """
    (kt, kx, kv, cmax, fcs, lug, lpar, rot_t, sign0, sa, ca, ramped, lb, ctol,
     lag_on, rot_d, lag_delay, lag_span) = mot
    j = _segment(kt, tau)
    v = kv[j]
    x = kx[j] + v * (tau - kt[j])
    fresh = v > 0.0 and x >= cmax[j] - ctol
    fc = 0.0
    if fresh:
        if ramped:
            e = x / lb
            if e > 1.0:
                e = 1.0
            if e < 0.0:
                e = 0.0
        else:
            e = 1.0 if x > 0.0 else 0.0
        fc = fcs[j] * e
    nrot = 0
    for r in range(rot_t.shape[0]):
        if rot_t[r] < tau:
            nrot += 1
    sg = sign0 if nrot % 2 == 0 else -sign0
    if lag_on:
        ang = 0.0
        for r in range(rot_t.shape[0]):
            if rot_t[r] < tau:
                u = x - rot_d[r] - lag_delay
                if lag_span > 0.0:
                    f = u / lag_span
                    if f > 1.0:
                        f = 1.0
                    if f < 0.0:
                        f = 0.0
                else:
                    f = 1.0 if u >= 0.0 else 0.0
                ang += f
        sg = sign0 * np.cos(np.pi * ang)
    q = 0.0
    if lpar[3] != 0.0:
        s0, s1, s2 = lpar[0], lpar[1], lpar[2]
        z0, zss, rate, g = lug[0, j], lug[1, j], lug[2, j], lug[3, j]
        z = zss + (z0 - zss) * np.exp(-rate * (tau - kt[j]))
        zdot = v - s0 * abs(v) * z / g
        q = s0 * z + s1 * zdot + s2 * v
    out[0] = x
    out[1] = v
    out[2] = fc * sa
    out[3] = sg * fc * ca
    out[4] = q
    out[5] = 1.0 if fresh else 0.0
