"""Galerkin matrices (19) as functions of the insertion depth X.

Constant matrices: mass ``M = rho A int W_i W_j``, stiffness
``K = E I int W_i W_j''''`` (diagonal, since ``W'''' = (beta/l)^4 W``), and
``Q0 = int_0^l W_i W_j''`` (tip axial load).  Depth-dependent ones are tabulated
on a uniform grid of X in [0, l] together with their exact X-derivatives, and
evaluated by cubic Hermite interpolation (error ~ (b dX)^4 / 384, below 1e-9
relative for the default grid):

* ``A(X)  = int_{l-X}^l W_i W_j dx``           tissue spring/damper, template
* ``Q1(X) = int_0^l (l - max(x, l-X)) W_i W_j'' dx``  friction collected toward the tip
* ``E(X)  = int_{l-X}^l W_i W_j' dx``           material-frame damping extension
* ``a0(X) = int_{l-X}^l W_j dx``, ``a1(X) = int_{l-X}^l x W_j dx``  (base forces)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from .modes import ModeSet, mode_set

__all__ = ["GalerkinTables", "galerkin_tables", "hermite_eval", "mass_stiffness"]

_GL_X, _GL_W = np.polynomial.legendre.leggauss(10)


@dataclass(frozen=True, eq=False)
class GalerkinTables:
    """Tabulated Galerkin integrals for one mode set (dimensionless of material)."""

    modes: ModeSet
    step_m: float
    Q0: NDArray
    A: NDArray
    dA: NDArray
    Q1: NDArray
    dQ1: NDArray
    E: NDArray
    dE: NDArray
    a0: NDArray
    da0: NDArray
    a1: NDArray
    da1: NDArray

    @property
    def n(self) -> int:
        """Number of modes."""
        return self.modes.n


def _interval_integrals(modes: ModeSet, lo: NDArray, hi: NDArray):
    """Gauss-Legendre integrals over [lo_k, hi_k] of the products we need."""
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = mid[:, None] + half[:, None] * _GL_X[None, :]          # (K, q)
    w = half[:, None] * _GL_W[None, :]                          # (K, q)
    W, dW, d2W = modes.W(x), modes.dW(x), modes.d2W(x)          # (K, q, n)
    l = modes.length_m
    iWW = np.einsum("kq,kqi,kqj->kij", w, W, W)
    iWdW = np.einsum("kq,kqi,kqj->kij", w, W, dW)
    iWd2W = np.einsum("kq,kqi,kqj->kij", w, W, d2W)
    iWd2W_lx = np.einsum("kq,kq,kqi,kqj->kij", w, l - x, W, d2W)
    iW = np.einsum("kq,kqj->kj", w, W)
    ixW = np.einsum("kq,kq,kqj->kj", w, x, W)
    return iWW, iWdW, iWd2W, iWd2W_lx, iW, ixW


@lru_cache(maxsize=32)
def galerkin_tables(n: int, length_m: float, step_m: float = 2.5e-4) -> GalerkinTables:
    """Build (and cache) the tables for ``n`` modes of a needle of ``length_m``."""
    modes = mode_set(n, length_m)
    l = length_m
    nodes = max(int(np.ceil(l / step_m)), 8)
    X = np.linspace(0.0, l, nodes + 1)
    h = X[1] - X[0]
    # interval [l - X_{k+1}, l - X_k] for k = 0..nodes-1
    lo, hi = l - X[1:], l - X[:-1]
    parts = _interval_integrals(modes, lo, hi)

    def cum(arr: NDArray) -> NDArray:
        out = np.zeros((nodes + 1,) + arr.shape[1:])
        out[1:] = np.cumsum(arr, axis=0)
        return out

    A, E, J, Jx, a0, a1 = (cum(p) for p in (parts[0], parts[1], parts[2], parts[3], parts[4], parts[5]))
    Q0 = J[-1]
    Q1 = Jx + X[:, None, None] * (Q0[None] - J)
    xs = l - X
    Wb, dWb = modes.W(xs), modes.dW(xs)
    dA = np.einsum("ki,kj->kij", Wb, Wb)
    dE = np.einsum("ki,kj->kij", Wb, dWb)
    dQ1 = Q0[None] - J
    da0 = Wb
    da1 = xs[:, None] * Wb
    arrays = dict(Q0=Q0, A=A, dA=dA, Q1=Q1, dQ1=dQ1, E=E, dE=dE, a0=a0, da0=da0, a1=a1, da1=da1)
    for a in arrays.values():
        a.setflags(write=False)
    return GalerkinTables(modes=modes, step_m=h, **arrays)


def hermite_eval(values: NDArray, derivs: NDArray, step: float, x: NDArray) -> NDArray:
    """Cubic Hermite interpolation of tabulated ``values`` (first axis = grid) at ``x``."""
    x = np.asarray(x, float)
    nmax = values.shape[0] - 1
    k = np.clip(np.floor(x / step).astype(int), 0, nmax - 1)
    t = (x - k * step) / step
    t = t.reshape(t.shape + (1,) * (values.ndim - 1))
    h00 = (1 + 2 * t) * (1 - t) ** 2
    h10 = t * (1 - t) ** 2
    h01 = t**2 * (3 - 2 * t)
    h11 = t**2 * (t - 1)
    return (h00 * values[k] + h10 * step * derivs[k] + h01 * values[k + 1] + h11 * step * derivs[k + 1])


def mass_stiffness(mass_per_length_kg_m: float, bending_stiffness_Nm2: float,
                   modes: ModeSet) -> tuple[NDArray, NDArray]:
    """Mass ``M = rho A int W_i W_j`` and stiffness ``K = E I int W_i W_j''''`` of (19).

    Both are diagonal: the clamped-free modes are orthogonal with
    ``int_0^l W_i^2 dx = l / 4`` under the ``W_i(l) = 1`` normalisation, and
    ``W_i'''' = (beta_i / l)^4 W_i``.
    """
    l = modes.length_m
    M = mass_per_length_kg_m * (l / 4.0) * np.eye(modes.n)
    K = bending_stiffness_Nm2 * (l / 4.0) * np.diag(modes.wavenumber_1_m**4)
    return M, K
