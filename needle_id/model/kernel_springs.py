"""Path-spring extensions in one kernel step: depth-varying stiffness, base angle, strain stiffening.

See :mod:`needle_id.model.extensions` for the data.  Per Radau stage:

* :func:`tissue_stiffness`: ``K_s f(d)`` with ``f = exp(g d) (1 + (r - 1) H(d - d_l))``
  replaces the table ``A`` by ``exp(g X) [B(X) + (r - 1) H(X - d_l) B(X - d_l)]``;
* :func:`base_angle_force`: the cut path carried sideways by ``theta (l - x)``
  adds ``theta int f (l - x) W_i`` to the reference moment ``g``;
* :func:`stiffening_nodes` / :func:`stiffening_linearise`: the cubic springs
  ``K_s b u^3`` per length over the inserted part (Gauss nodes, spring
  reference from the stored path, linear over the newest cut), Newton-
  linearised at the latest stage estimate.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernel_util import herm, herm2, interp_path, mode_values

__all__ = ["tissue_stiffness", "base_angle_force", "stiffening_nodes", "stiffening_linearise"]


@njit(cache=True, inline="always")
def tissue_stiffness(s, tB, tdB, wstep, Xst, grad, dlay, rlay, tmpm, AK):
    """``int f W_i W_j`` over the inserted part at stage ``s`` into ``AK[s]``."""
    n = AK.shape[1]
    eg = np.exp(grad * Xst)
    herm(tB, tdB, wstep, Xst, tmpm)
    for i in range(n):
        for j in range(n):
            AK[s, i, j] = eg * tmpm[i, j]
    if rlay != 1.0 and Xst > dlay:
        herm(tB, tdB, wstep, Xst - dlay, tmpm)
        for i in range(n):
            for j in range(n):
                AK[s, i, j] += eg * (rlay - 1.0) * tmpm[i, j]


@njit(cache=True, inline="always")
def base_angle_force(s, tb0, tdb0, tb1, tdb1, wstep, Xst, length, theta, grad, dlay, rlay, va, vb, gk):
    """Reference moment ``theta int f (l - x) W_i`` of the tilted path added to ``gk[s]``."""
    n = gk.shape[1]
    eg = np.exp(grad * Xst)
    herm2(tb0, tdb0, wstep, Xst, va)
    herm2(tb1, tdb1, wstep, Xst, vb)
    for i in range(n):
        gk[s, i] += theta * eg * (length * va[i] - vb[i])
    if rlay != 1.0 and Xst > dlay:
        herm2(tb0, tdb0, wstep, Xst - dlay, va)
        herm2(tb1, tdb1, wstep, Xst - dlay, vb)
        for i in range(n):
            gk[s, i] += theta * eg * (rlay - 1.0) * (length * va[i] - vb[i])


@njit(cache=True, inline="always")
def stiffening_nodes(s, mshape, length, Xst, Ks, bst, theta, tis_on, grad, dlay, rlay, sqx, sqw,
                     pd, pv, npath, va, Ws, wsw, rref, ffr):
    """Gauss nodes of the stiffening springs at stage ``s``: mode values, weights, references.

    ``rref[s, q]`` is the spring reference (path plus base-angle offset); over
    the newest cut (beyond the last stored node) it is linear towards the
    unknown stage tip deflection, whose fraction is ``ffr[s, q]`` (-1 where
    the reference is fully known).
    """
    dlast = pd[npath - 1] if npath > 0 else 0.0
    vlast = pv[npath - 1] if npath > 0 else 0.0
    x0 = length - Xst
    for q in range(sqx.shape[0]):
        dq = Xst * sqx[q]
        mode_values(mshape, x0 + dq, va)
        Ws[s, q, :] = va
        fw = Ks * bst * Xst * sqw[q]
        if tis_on:
            fw *= np.exp(grad * dq) * (rlay if dq >= dlay else 1.0)
        wsw[s, q] = fw
        rb = theta * (Xst - dq)
        if npath > 0 and dq <= dlast:
            rref[s, q] = interp_path(pd, pv, npath, dq) + rb
            ffr[s, q] = -1.0
        else:
            fr = (dq - dlast) / (Xst - dlast) if Xst > dlast else 1.0
            rref[s, q] = vlast * (1.0 - fr) + rb
            ffr[s, q] = fr


@njit(cache=True, inline="always")
def stiffening_linearise(reset, Ws, wsw, rref, ffr, Phi, dK, dF):
    """Newton linearisation of ``K_s b u^3`` at the stage estimate ``Phi``, added to ``dK``, ``dF``.

    With ``reset`` (no dead-band template sharing the arrays) ``dK``, ``dF``
    are zeroed first.
    """
    n = Phi.shape[1]
    for s in range(2):
        if reset:
            dK[s] = 0.0
            dF[s] = 0.0
        wtip = 0.0
        for i in range(n):
            wtip += Phi[s, i]
        for q in range(Ws.shape[1]):
            w0 = 0.0
            for i in range(n):
                w0 += Ws[s, q, i] * Phi[s, i]
            ref = rref[s, q]
            if ffr[s, q] >= 0.0:
                ref += ffr[s, q] * wtip
            u = w0 - ref
            k3 = wsw[s, q] * 3.0 * u * u
            fq = -wsw[s, q] * (u * u * u - 3.0 * u * u * w0)
            for i in range(n):
                wi = Ws[s, q, i]
                dF[s, i] += fq * wi
                for j in range(n):
                    dK[s, i, j] += k3 * wi * Ws[s, q, j]
