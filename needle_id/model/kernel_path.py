"""Path-spring terms of one kernel step: shifted path moments and the freshly cut segment.

The tissue term ``g_i = int_0^X p(d) W_i(d + l - X) dd`` is carried by the
moments of the path against the four kernels of ``W_i(l - s)`` (see
:mod:`needle_id.model.kernel`).  For one Radau stage, :func:`path_stage`
shifts the stored moments exactly to the stage depth and adds the step's new
segment by Gauss-Legendre quadrature of the collocation polynomial of the tip
deflection: the part known at the step start, and the coefficients of the two
unknown stage tip deflections ``W1, W2`` (so the new path is implicit).  The
plain and first path moments P0, P1 of the base forces get the same sums.
:func:`sls_path_moments` is the unweighted counterpart for both stages used by
the SLS springs (:mod:`needle_id.model.kernel_sls`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernel_motion import motion
from .kernel_util import RADAU_C, interp_path

__all__ = ["path_stage", "sls_path_moments"]


@njit(cache=True, inline="always")
def path_stage(s, S, t0, h, Xk, Xst, wk, mot, xi, wq, pd, pv, npath, b, ebl, ccoef,
               tis_on, grad, dlay, rlay, segK, seg, segP, segP1, gk, G, mq):
    """Path moments of stage ``s`` (depth ``Xst``) into ``segK``, ``seg``, ``gk``, ``G``.

    ``segK[s]`` = known part of the four moments per mode, ``seg[s, m]`` their
    coefficients of the stage-m tip deflection; ``gk[s]``, ``G[s, m]`` the
    same contracted with the mode coefficients ``ccoef``.  For the last stage
    the new segment's plain and first moments are added to ``segP``, ``segP1``
    (known, coefficient of W1, of W2).  ``mq`` is scratch for :func:`motion`.
    Returns whether the tip cuts fresh tissue at the last quadrature node.
    """
    n = b.shape[0]
    Q = xi.shape[0]
    C = RADAU_C
    dX = Xst - Xk
    for i in range(n):
        bi = b[i]
        cr = np.cos(bi * dX)
        sr = np.sin(bi * dX)
        m0 = S[3 * n + 4 * i]
        m1 = S[3 * n + 4 * i + 1]
        segK[s, i, 0] = m0 * cr - m1 * sr
        segK[s, i, 1] = m1 * cr + m0 * sr
        ed = np.exp(-bi * dX)
        segK[s, i, 2] = S[3 * n + 4 * i + 2] * ed
        segK[s, i, 3] = S[3 * n + 4 * i + 3] / ed
    fresh_last = False
    for q in range(Q):
        tau = C[s] * xi[q]
        motion(mot, t0 + tau * h, mq)
        om = C[s] * wq[q] * h * mq[1]
        if tis_on:
            om *= np.exp(grad * mq[0]) * (rlay if mq[0] >= dlay else 1.0)
        isfresh = mq[5] != 0.0
        if s == 1 and q == Q - 1:
            fresh_last = isfresh
        if om == 0.0:
            continue
        sd = Xst - mq[0]
        L0 = 3.0 * (tau - 1.0 / 3.0) * (tau - 1.0)
        L1 = -4.5 * tau * (tau - 1.0)
        L2 = 1.5 * tau * (tau - 1.0 / 3.0)
        if isfresh:
            known = L0 * wk
            c1 = L1
            c2 = L2
        else:
            known = interp_path(pd, pv, npath, mq[0])
            c1 = 0.0
            c2 = 0.0
        for i in range(n):
            bi = b[i]
            kc = om * np.cos(bi * sd)
            ks = om * np.sin(bi * sd)
            es = np.exp(-bi * sd)
            ke = om * es
            kf = om * ebl[i] / es
            segK[s, i, 0] += kc * known
            segK[s, i, 1] += ks * known
            segK[s, i, 2] += ke * known
            segK[s, i, 3] += kf * known
            if c1 != 0.0 or c2 != 0.0:
                seg[s, 0, i, 0] += kc * c1
                seg[s, 0, i, 1] += ks * c1
                seg[s, 0, i, 2] += ke * c1
                seg[s, 0, i, 3] += kf * c1
                seg[s, 1, i, 0] += kc * c2
                seg[s, 1, i, 1] += ks * c2
                seg[s, 1, i, 2] += ke * c2
                seg[s, 1, i, 3] += kf * c2
        if s == 1:
            segP[0] += om * known
            segP[1] += om * c1
            segP[2] += om * c2
            segP1[0] += om * sd * known
            segP1[1] += om * sd * c1
            segP1[2] += om * sd * c2
    for i in range(n):
        acc = 0.0
        a1 = 0.0
        a2 = 0.0
        for kk in range(4):
            acc += ccoef[i, kk] * segK[s, i, kk]
            a1 += ccoef[i, kk] * seg[s, 0, i, kk]
            a2 += ccoef[i, kk] * seg[s, 1, i, kk]
        gk[s, i] = acc
        G[s, 0, i] = a1
        G[s, 1, i] = a2
    return fresh_last


@njit(cache=True)
def sls_path_moments(mot, t0, h, xi, wq, pd, pv, npath, wk, ms, P0s, P1s, mq):
    """Stage path moments P0, P1 of the step's new segment as (known, coefficient of W1, of W2).

    The same Gauss-Legendre sums over the collocation polynomial of the tip as
    the path moments of :func:`path_stage` (no tissue weighting: the SLS springs are
    not combined with the depth-varying ones), for both stages (kernel_sls).
    """
    P0s[:] = 0.0
    P1s[:] = 0.0
    for s in range(2):
        Xst = ms[s, 0]
        for q in range(xi.shape[0]):
            tau = RADAU_C[s] * xi[q]
            motion(mot, t0 + tau * h, mq)
            om = RADAU_C[s] * wq[q] * h * mq[1]
            if om == 0.0:
                continue
            sd = Xst - mq[0]
            if mq[5] != 0.0:
                known = 3.0 * (tau - 1.0 / 3.0) * (tau - 1.0) * wk
                c1 = -4.5 * tau * (tau - 1.0)
                c2 = 1.5 * tau * (tau - 1.0 / 3.0)
            else:
                known = interp_path(pd, pv, npath, mq[0])
                c1 = 0.0
                c2 = 0.0
            P0s[s, 0] += om * known
            P0s[s, 1] += om * c1
            P0s[s, 2] += om * c2
            P1s[s, 0] += om * sd * known
            P1s[s, 1] += om * sd * c1
            P1s[s, 2] += om * sd * c2
