"""Clamped-free Euler-Bernoulli mode shapes W_i(x) of eq. (16)-(17).

The paper prints beta_1 = 1.857; the root of ``cos(b) cosh(b) = -1`` is 1.8751
(MODEL-NOTES point 1).  The roots are computed to machine precision here.  With
the kappa_i normalisation of (16) every mode has ``W_i(l) = 1``, so the tip
deflection is ``sum(phi_i)``, and ``W_i'''' = (beta_i / l)^4 W_i``.

All hyperbolic terms are evaluated in the cancellation-free form
``gamma cosh z - sinh z = ((gamma - 1) e^z + (gamma + 1) e^-z) / 2`` with
``gamma - 1`` computed without subtraction of large numbers, so modes up to
n = 8 (and beyond) are accurate to round-off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["MAX_MODES", "ModeSet", "beta_roots", "mode_set"]

#: Largest number of Galerkin modes the simulator accepts.
MAX_MODES = 8


@lru_cache(maxsize=None)
def beta_roots(n: int) -> tuple[float, ...]:
    """First ``n`` roots of ``1 + cos(b) cosh(b) = 0`` (clamped-free beam)."""
    from scipy.optimize import brentq   # (here: reading settings need not import scipy.optimize)

    roots = []
    for i in range(1, n + 1):
        guess = (2 * i - 1) * math.pi / 2
        f = lambda b: math.cos(b) + 1.0 / math.cosh(b)  # same roots, no overflow
        roots.append(brentq(f, guess - 0.6, guess + 0.6, xtol=1e-15, rtol=1e-15, maxiter=200))
    return tuple(roots)


@dataclass(frozen=True)
class ModeSet:
    """The first ``n`` clamped-free modes of a beam of length ``length_m``.

    Attributes
    ----------
    n : int
        Number of modes.
    length_m : float
        Beam length l [m].
    beta, gamma, kappa : ndarray
        Mode constants of (16)-(17).
    gm1_exp_beta : ndarray
        ``(gamma - 1) exp(beta)``, O(1) for every mode, computed without cancellation.
    """

    n: int
    length_m: float
    beta: NDArray[np.float64]
    gamma: NDArray[np.float64]
    kappa: NDArray[np.float64]
    gm1_exp_beta: NDArray[np.float64]

    @property
    def wavenumber_1_m(self) -> NDArray[np.float64]:
        """beta_i / l [1/m]."""
        return self.beta / self.length_m

    def _parts(self, x: ArrayLike) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        x = np.asarray(x, dtype=float)
        z = np.multiply.outer(x, self.wavenumber_1_m)  # (..., n)
        # (gamma - 1) e^z is small for large beta: write it as
        # [(gamma - 1) e^beta] e^(z - beta), the bracket being O(1).
        ep = self.gm1_exp_beta * np.exp(z - self.beta)
        em = (self.gamma + 1.0) * np.exp(-z)
        return np.cos(z), np.sin(z), ep, em

    def W(self, x: ArrayLike) -> NDArray[np.float64]:
        """Mode shapes W_i(x), shape ``x.shape + (n,)``."""
        c, s, ep, em = self._parts(x)
        return (-self.gamma * c + s + 0.5 * (ep + em)) / self.kappa

    def dW(self, x: ArrayLike) -> NDArray[np.float64]:
        """First derivatives W_i'(x) [1/m]."""
        c, s, ep, em = self._parts(x)
        return self.wavenumber_1_m * (self.gamma * s + c + 0.5 * (ep - em)) / self.kappa

    def d2W(self, x: ArrayLike) -> NDArray[np.float64]:
        """Second derivatives W_i''(x) [1/m^2]."""
        c, s, ep, em = self._parts(x)
        return self.wavenumber_1_m**2 * (self.gamma * c - s + 0.5 * (ep + em)) / self.kappa

    def d3W(self, x: ArrayLike) -> NDArray[np.float64]:
        """Third derivatives W_i'''(x) [1/m^3]."""
        c, s, ep, em = self._parts(x)
        return self.wavenumber_1_m**3 * (-self.gamma * s - c + 0.5 * (ep - em)) / self.kappa

    def tip_kernel_coefficients(self) -> NDArray[np.float64]:
        """Coefficients expressing ``W_i(l - s)`` in the four kernels of the path moments.

        ``W_i(l - s) = c1 cos(b s) + c2 sin(b s) + c3 exp(-b s) + c4 exp(-b (l - s))``
        with ``b = beta_i / l``.  Returns an array of shape ``(n, 4)``.
        """
        b, g, k = self.beta, self.gamma, self.kappa
        c1 = (-g * np.cos(b) + np.sin(b)) / k
        c2 = (-g * np.sin(b) - np.cos(b)) / k
        c3 = 0.5 * self.gm1_exp_beta / k
        c4 = 0.5 * (g + 1.0) / k
        return np.stack([c1, c2, c3, c4], axis=1)


@lru_cache(maxsize=64)
def mode_set(n: int, length_m: float) -> ModeSet:
    """Build (and cache) the :class:`ModeSet` for ``n`` modes and length ``length_m``."""
    beta = np.array(beta_roots(n))
    gamma = (np.sin(beta) + np.sinh(beta)) / (np.cos(beta) + np.cosh(beta))
    gm1_eb = (np.sin(beta) - np.cos(beta) - np.exp(-beta)) / (
        np.cos(beta) * np.exp(-beta) + 0.5 * (1.0 + np.exp(-2 * beta)))
    kappa = -gamma * np.cos(beta) + np.sin(beta) + 0.5 * (gm1_eb + (gamma + 1.0) * np.exp(-beta))
    for arr in (beta, gamma, kappa, gm1_eb):
        arr.setflags(write=False)
    return ModeSet(n=n, length_m=float(length_m), beta=beta, gamma=gamma, kappa=kappa,
                   gm1_exp_beta=gm1_eb)
