"""Small compiled numerics of the simulator kernel: Hermite tables, mode shapes, path, solve.

Leaf functions called by :func:`needle_id.model.kernel_step.step` and its
stage-term modules (and by :mod:`needle_id.model.base_forces`): cubic Hermite
interpolation of the Galerkin tables, the mode shapes ``W_i(x)``, linear
interpolation of the stored nodal cutting path, a small dense solve, and the
Radau IIA (2 stages) coefficients.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["RADAU_C", "RADAU_A", "herm", "herm_rect", "herm2", "mode_values", "interp_path", "solve"]

# Radau IIA, 2 stages
RADAU_C = np.array([1.0 / 3.0, 1.0])
RADAU_A = np.array([[5.0 / 12.0, -1.0 / 12.0], [3.0 / 4.0, 1.0 / 4.0]])


@njit(cache=True, inline="always")
def _hermite_cell(nmax, step, x):
    """Cell index k of ``x`` on a grid of ``nmax + 1`` nodes and the cubic Hermite weights."""
    k = int(x / step)
    if k < 0:
        k = 0
    if k > nmax - 1:
        k = nmax - 1
    t = (x - k * step) / step
    return (k, (1 + 2 * t) * (1 - t) ** 2, t * (1 - t) ** 2 * step, t * t * (3 - 2 * t),
            t * t * (t - 1) * step)


@njit(cache=True, inline="always")
def herm(vals, ders, step, x, out):
    """Cubic Hermite interpolation of a table of square matrices (first axis = grid)."""
    k, h00, h10, h01, h11 = _hermite_cell(vals.shape[0] - 1, step, x)
    n = vals.shape[1]
    for i in range(n):
        for j in range(n):
            out[i, j] = (h00 * vals[k, i, j] + h10 * ders[k, i, j]
                         + h01 * vals[k + 1, i, j] + h11 * ders[k + 1, i, j])


@njit(cache=True)
def herm_rect(vals, ders, step, x, out):
    """Cubic Hermite interpolation of a table of rectangular matrices (the SLS table B)."""
    k, h00, h10, h01, h11 = _hermite_cell(vals.shape[0] - 1, step, x)
    for i in range(vals.shape[1]):
        for j in range(vals.shape[2]):
            out[i, j] = (h00 * vals[k, i, j] + h10 * ders[k, i, j]
                         + h01 * vals[k + 1, i, j] + h11 * ders[k + 1, i, j])


@njit(cache=True, inline="always")
def herm2(vals, ders, step, x, out):
    """Cubic Hermite interpolation of a table of vectors (first axis = grid)."""
    k, h00, h10, h01, h11 = _hermite_cell(vals.shape[0] - 1, step, x)
    for i in range(vals.shape[1]):
        out[i] = h00 * vals[k, i] + h10 * ders[k, i] + h01 * vals[k + 1, i] + h11 * ders[k + 1, i]


@njit(cache=True)
def mode_values(shape, x, out):
    """Mode shapes W_i(x) into ``out``; ``shape`` = (beta, b, gamma, kappa, (gamma-1) e^beta)."""
    beta, b, gam, kap, gm1 = shape
    for i in range(out.shape[0]):
        z = b[i] * x
        out[i] = (-gam[i] * np.cos(z) + np.sin(z)
                  + 0.5 * (gm1[i] * np.exp(z - beta[i]) + (gam[i] + 1.0) * np.exp(-z))) / kap[i]


@njit(cache=True)
def interp_path(pd, pv, npath, x):
    """Stored cutting path at depth ``x`` (linear between nodes, linear from 0 before the first)."""
    if npath == 0:
        return 0.0
    if x <= pd[0]:
        return pv[0] * (x / pd[0]) if pd[0] > 0 else pv[0]
    if x >= pd[npath - 1]:
        return pv[npath - 1]
    lo, hi = 0, npath - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if pd[mid] <= x:
            lo = mid
        else:
            hi = mid
    f = (x - pd[lo]) / (pd[hi] - pd[lo])
    return pv[lo] + f * (pv[hi] - pv[lo])


@njit(cache=True)
def solve(a, b, m):
    """Solve ``a x = b`` in place (Gaussian elimination, partial pivoting); x in b."""
    for c in range(m):
        p = c
        big = abs(a[c, c])
        for r in range(c + 1, m):
            v = abs(a[r, c])
            if v > big:
                big = v
                p = r
        if p != c:
            for j in range(m):
                tmp = a[c, j]
                a[c, j] = a[p, j]
                a[p, j] = tmp
            tmp = b[c]
            b[c] = b[p]
            b[p] = tmp
        inv = 1.0 / a[c, c]
        for r in range(c + 1, m):
            f = a[r, c] * inv
            if f != 0.0:
                for j in range(c + 1, m):
                    a[r, j] -= f * a[c, j]
                b[r] -= f * b[c]
    for c in range(m - 1, -1, -1):
        s = b[c]
        for j in range(c + 1, m):
            s -= a[c, j] * b[j]
        b[c] = s / a[c, c]
