"""Compiled time-stepping kernel of the depth-stored-path simulator.

Scheme: 2-stage Radau IIA collocation (order 3, L-stable, stiffly accurate) for
``M phi'' + K_eff(t) phi + D(t) phi' = F(t) + K_s g(t)``.  The tissue term
``g_i(t) = int_0^X p(d) W_i(d + l - X) dd`` couples the current state to the
cutting path p(d).  The path is stored as moments against the four kernels of
``W_i(l - s)`` (cos, sin, exp(-b s), exp(-b (l - s)), ``s = X - d``) plus the
plain and first moments used by the base forces.  Shifting the moments when X
advances is exact (a rotation and two scalings per mode); the freshly cut
segment of a step is integrated by Gauss-Legendre quadrature *of the Radau
collocation polynomial of the tip deflection*, so the newest part of the path
is implicit and consistent with the step: this is what makes the scheme
converge at practical steps (MODEL-NOTES, numerical section).  Where the tip
travels through an already cut path (retraction, re-insertion) the stored
nodal path is interpolated linearly.

The prescribed motion (piecewise-linear X(t)), the cutting force, the LuGre
friction, the rotations and the template are evaluated *inside* the kernel at
any time, from per-segment data prepared by :mod:`needle_id.model.simulator`,
so the step sizes can be chosen on the fly:

* ``stepping = fixed``: the steps of a given grid (the graded nominal-step grid);
* ``stepping = adaptive``: step doubling.  Each trial interval ``h`` is taken
  once whole and once as two halves; the difference of the modal coordinates,
  divided by ``2^3 - 1``, estimates the local error of the two-half result,
  which is accepted when that estimate is below the tolerance (both halves
  become output nodes).  The next interval is ``0.9 (tol/err)^(1/4)`` times the
  last (clipped to [0.2, 4]).  Step ends are forced onto every event (rotation,
  velocity change, end of the entry ramp, return of the tip to uncut tissue,
  template span reaching the needle ends).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernel_motion import motion
from .kernel_step import state_size, step

__all__ = ["run_kernel", "state_size"]


@njit(cache=True)
def _grow2(a, m):
    b = np.zeros((m, a.shape[1]))
    b[:a.shape[0]] = a
    return b


@njit(cache=True)
def _grow1(a, m):
    b = np.zeros(m)
    b[:a.shape[0]] = a
    return b


@njit(cache=True)
def run_kernel(mats, tabs, mot, tmpl, xi, wq, par, grid, events, adaptive, tol_err,
               h_max, h_first, max_steps, ext, phi0):
    """Integrate the needle model.

    Parameters are packed tuples (see :mod:`needle_id.model.simulator`).  With
    ``adaptive`` false the steps are those of ``grid``; otherwise ``grid`` holds
    only [0, T] and steps are chosen by step doubling against ``tol_err``,
    ending on every time of ``events`` (sorted, the last one is T).

    Returns
    -------
    t, state (rows = nodes, columns = flat state), prescribed (rows = nodes:
    X, V, F_xi, F_eta, q_f), path depth, path value, max slope iterations,
    number of step solves, number of rejected intervals, failure flag.
    """
    n = mats[0].shape[0]
    ns = 7 * n + 3
    if ext[15][0] != 0.0:
        ns += 4 * n + 2          # SLS path springs: Maxwell-arm moments, V0, V1 (kernel_sls)
    cap = grid.shape[0] if not adaptive else 256
    T_out = np.zeros(cap)
    S_out = np.zeros((cap, ns))
    P_out = np.zeros((cap, 7))
    pcap = cap + 2
    pd = np.zeros(pcap)
    pv = np.zeros(pcap)
    npath = np.int64(0)     # not Literal[int](0): one compiled signature of step, not two
    S = np.zeros(ns)
    node = np.zeros(10)
    node2 = np.zeros(10)
    mq = np.zeros(6)
    z2 = np.zeros((2, n, n))
    ws = (z2.copy(), z2.copy(), z2.copy(), z2.copy(), z2.copy(), np.zeros((2, 2, n, n)),
          np.zeros((2, n)), np.zeros((2, 2, n)), np.zeros((2, n, 4)), np.zeros((2, 2, n, 4)),
          np.zeros(3), np.zeros(3), np.zeros((2 * n, 2 * n)), np.zeros(2 * n), np.zeros(2),
          np.zeros((2, n)), np.zeros((2, n)), np.zeros((n, n)), np.zeros((n, n)), np.zeros(6),
          np.zeros((2, 6)), np.zeros(n), np.zeros((2 * n, 2 * n)), np.zeros(2 * n), np.zeros(n))
    NQ = ext[10].shape[0]
    NS = ext[13].shape[0]
    wsx = (np.zeros((2, n, n)), np.zeros((2, NQ, n)), np.zeros((2, n, n)), np.zeros((2, n)),
           np.zeros((2, NQ)), np.zeros((2, NQ)), np.zeros(n), np.zeros(n), np.zeros((2, NS, n)),
           np.zeros((2, NS)), np.zeros((2, NS)), np.zeros((2, NS)))
    # flat SLS workspace (kernel_sls.sls_wviews); one element when the option is off
    wsl = np.zeros(2 * 4 * n * n + 6 + 6 + 2 * n + 2 * n + 4 + 2 + 8 + 4 + 2 * n + n
                   if ext[15][0] != 0.0 else 1)
    # initial state: at rest (in the rest shape of a pre-curved needle; phi0 = 0 otherwise)
    dWl = mats[3]
    for i in range(n):
        S[i] = phi0[i]
        S[7 * n + 2] += dWl[i] * phi0[i]
    S_out[0] = S
    motion(mot, 0.0, mq)
    P_out[0, 0] = mq[0]
    P_out[0, 1] = mq[1]
    nout = 1
    itmax = 0
    itsum = 0
    solves = 0
    rejected = 0
    failed = False
    if not adaptive:
        Snew = np.zeros(ns)
        for k in range(grid.shape[0] - 1):
            it = step(S, grid[k], grid[k + 1] - grid[k], Snew, mats, tabs, mot, tmpl, xi, wq,
                       pd, pv, npath, par, node, ws, ext, wsx, wsl)
            solves += 1
            itsum += it
            if it > itmax:
                itmax = it
            if node[0] != 0.0:
                pd[npath] = node[1]
                pv[npath] = node[2]
                npath += 1
            S[:] = Snew
            T_out[nout] = grid[k + 1]
            S_out[nout] = S
            P_out[nout] = node[3:10]
            nout += 1
        return T_out, S_out, P_out, pd[:npath], pv[:npath], itmax, itsum, solves, rejected, failed
    Sb = np.zeros(ns)
    S1 = np.zeros(ns)
    S2 = np.zeros(ns)
    T = grid[grid.shape[0] - 1]
    t = 0.0
    h = h_first
    ie = 0
    while t < T and not failed:
        while ie < events.shape[0] - 1 and events[ie] <= t * (1 + 1e-13) + 1e-300:
            ie += 1
        t_ev = events[ie]
        hh = min(h, h_max)
        hit = False
        rem = t_ev - t
        if hh >= rem * (1.0 - 1e-9):
            hh = rem
            hit = True
        elif 2.0 * hh > rem:
            hh = 0.5 * rem
        # whole interval
        it = step(S, t, hh, Sb, mats, tabs, mot, tmpl, xi, wq, pd, pv, npath, par, node, ws, ext, wsx, wsl)
        itmax = max(itmax, it)
        itsum += it
        # two halves; the first half's path node is provisional
        it = step(S, t, 0.5 * hh, S1, mats, tabs, mot, tmpl, xi, wq, pd, pv, npath, par, node, ws, ext, wsx, wsl)
        itmax = max(itmax, it)
        itsum += it
        if npath + 2 >= pcap:
            pcap *= 2
            pd = _grow1(pd, pcap)
            pv = _grow1(pv, pcap)
        np_save = npath
        if node[0] != 0.0:
            pd[npath] = node[1]
            pv[npath] = node[2]
            npath += 1
        t_mid = t + 0.5 * hh
        it = step(S1, t_mid, 0.5 * hh, S2, mats, tabs, mot, tmpl, xi, wq, pd, pv, npath, par, node2, ws, ext, wsx, wsl)
        itmax = max(itmax, it)
        itsum += it
        solves += 3
        err = 0.0
        for i in range(n):
            e = abs(S2[i] - Sb[i])
            if e > err:
                err = e
        err /= 7.0
        ratio = err / tol_err
        if ratio <= 1.0 or hh <= 1e-12 * T:
            if nout + 2 >= cap:
                cap *= 2
                T_out = _grow1(T_out, cap)
                S_out = _grow2(S_out, cap)
                P_out = _grow2(P_out, cap)
            T_out[nout] = t_mid
            S_out[nout] = S1
            P_out[nout] = node[3:10]
            nout += 1
            if node2[0] != 0.0:
                pd[npath] = node2[1]
                pv[npath] = node2[2]
                npath += 1
            t = t_ev if hit else t + hh
            T_out[nout] = t
            S_out[nout] = S2
            P_out[nout] = node2[3:10]
            nout += 1
            S[:] = S2
            fac = 4.0 if ratio < 1e-8 else min(4.0, 0.9 * ratio ** -0.25)
            h = max(hh * fac, h) if hit and fac >= 1.0 else hh * fac
        else:
            npath = np_save
            rejected += 1
            h = hh * max(0.2, 0.9 * ratio ** -0.25)
        if solves > 3 * max_steps:
            failed = True
    return (T_out[:nout], S_out[:nout], P_out[:nout], pd[:npath], pv[:npath], itmax, itsum, solves,
            rejected, failed)
