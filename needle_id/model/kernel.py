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

Everything that depends only on the prescribed motion (positions, velocities,
cutting and friction forces at the stage and quadrature times) is computed
beforehand in NumPy by :mod:`needle_id.model.simulator`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["run_kernel", "N_MOMENTS"]

#: kernels per mode (cos, sin, e-, e+) and the two mode-independent moments
N_MOMENTS = 4

# Radau IIA, 2 stages
_C = np.array([1.0 / 3.0, 1.0])
_A = np.array([[5.0 / 12.0, -1.0 / 12.0], [3.0 / 4.0, 1.0 / 4.0]])


@njit(cache=True, inline="always")
def _herm(vals, ders, step, x, out):
    nmax = vals.shape[0] - 1
    k = int(x / step)
    if k < 0:
        k = 0
    if k > nmax - 1:
        k = nmax - 1
    t = (x - k * step) / step
    h00 = (1 + 2 * t) * (1 - t) ** 2
    h10 = t * (1 - t) ** 2 * step
    h01 = t * t * (3 - 2 * t)
    h11 = t * t * (t - 1) * step
    n = vals.shape[1]
    for i in range(n):
        for j in range(n):
            out[i, j] = (h00 * vals[k, i, j] + h10 * ders[k, i, j]
                         + h01 * vals[k + 1, i, j] + h11 * ders[k + 1, i, j])


@njit(cache=True)
def _interp_path(pd, pv, npath, x):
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
def run_kernel(M, K, Q0, dWl, ccoef, b, length,
               tA, tdA, tQ1, tdQ1, tE, tdE, tstep,
               t, X, Xs, Vs, Feta, Fxi, qf, Tk,
               Xq, Vq, fresh, xi, wq,
               Ks, Cs, material, tipcorr, max_iter, tol):
    """Integrate the needle model over the prescribed grid.

    Returns ``phi, dphi, ddphi, moments, P0, P1, path_depth, path_value, npath, iters``
    with one row per grid time (``len(t)``).
    """
    n = M.shape[0]
    N = t.shape[0] - 1
    Q = xi.shape[0]
    C = _C
    A = _A
    # outputs
    phi = np.zeros((N + 1, n))
    dphi = np.zeros((N + 1, n))
    ddphi = np.zeros((N + 1, n))
    mom_out = np.zeros((N + 1, n, 4))
    P0 = np.zeros(N + 1)
    P1 = np.zeros(N + 1)
    pd = np.zeros(N + 2)
    pv = np.zeros(N + 2)
    npath = 0
    iters = np.zeros(N, np.int64)
    # state
    ph = np.zeros(n)
    vel = np.zeros(n)
    mom = np.zeros((n, 4))
    p0 = 0.0
    p1 = 0.0
    # work arrays
    Amat = np.zeros((2, n, n))
    Q1m = np.zeros((2, n, n))
    Em = np.zeros((2, n, n))
    Keff = np.zeros((2, n, n))
    gk = np.zeros((2, n))
    G = np.zeros((2, 2, n))       # coefficient of stage tip value W_m in g_s
    segK = np.zeros((2, n, 4))
    seg = np.zeros((2, 2, n, 4))
    segP = np.zeros(3)            # stage-2 P0 contributions: known, W1, W2 (P0)
    segP1 = np.zeros(3)
    big = np.zeros((2 * n, 2 * n))
    rhs = np.zeros(2 * n)
    psi = np.zeros(2)
    Phi = np.zeros((2, n))
    Vst = np.zeros((2, n))
    Lm = np.zeros((2, 2, n, n))
    tmpm = np.zeros((n, n))
    Fst = np.zeros((2, n))
    psi0 = 0.0
    for i in range(n):
        psi0 += dWl[i] * ph[i]
    for k in range(N):
        h = t[k + 1] - t[k]
        Xk = X[k]
        wk = 0.0
        for i in range(n):
            wk += ph[i]
        # ---- path contributions of the step, per stage ----------------------
        segP[:] = 0.0
        segP1[:] = 0.0
        for s in range(2):
            Xst = Xs[k, s]
            dX = Xst - Xk
            for i in range(n):
                bi = b[i]
                cr = np.cos(bi * dX)
                sr = np.sin(bi * dX)
                mc = mom[i, 0] * cr - mom[i, 1] * sr
                ms = mom[i, 1] * cr + mom[i, 0] * sr
                me = mom[i, 2] * np.exp(-bi * dX)
                mf = mom[i, 3] * np.exp(bi * dX)
                segK[s, i, 0] = mc
                segK[s, i, 1] = ms
                segK[s, i, 2] = me
                segK[s, i, 3] = mf
                for m in range(2):
                    for kk in range(4):
                        seg[s, m, i, kk] = 0.0
            for q in range(Q):
                tau = C[s] * xi[q]
                om = C[s] * wq[q] * h * Vq[k, s, q]
                if om == 0.0:
                    continue
                sd = Xst - Xq[k, s, q]
                # Lagrange basis of the collocation polynomial at nodes 0, 1/3, 1
                L0 = 3.0 * (tau - 1.0 / 3.0) * (tau - 1.0)
                L1 = -4.5 * tau * (tau - 1.0)
                L2 = 1.5 * tau * (tau - 1.0 / 3.0)
                if fresh[k, s, q]:
                    known = L0 * wk
                    c1 = L1
                    c2 = L2
                else:
                    known = _interp_path(pd, pv, npath, Xq[k, s, q])
                    c1 = 0.0
                    c2 = 0.0
                for i in range(n):
                    bi = b[i]
                    kc = om * np.cos(bi * sd)
                    ks = om * np.sin(bi * sd)
                    ke = om * np.exp(-bi * sd)
                    kf = om * np.exp(-bi * (length - sd))
                    segK[s, i, 0] += kc * known
                    segK[s, i, 1] += ks * known
                    segK[s, i, 2] += ke * known
                    segK[s, i, 3] += kf * known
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
            _herm(tA, tdA, tstep, Xst, tmpm)
            Amat[s] = tmpm
            _herm(tQ1, tdQ1, tstep, Xst, tmpm)
            Q1m[s] = tmpm
            if material:
                _herm(tE, tdE, tstep, Xst, tmpm)
                Em[s] = tmpm
        # ---- implicit stage equations, fixed-point in the tip slope ----------
        psi[0] = psi0
        psi[1] = psi0
        it = 0
        for it in range(max_iter):
            for s in range(2):
                ntip = Fxi[k, s] + Feta[k, s] * psi[s]
                for i in range(n):
                    for j in range(n):
                        val = K[i, j] + ntip * Q0[i, j] + qf[k, s] * Q1m[s, i, j] \
                            + Tk[k, s, i, j] + Ks * Amat[s, i, j]
                        if material:
                            val -= Cs * Vs[k, s] * Em[s, i, j]
                        Keff[s, i, j] = val
            # L[j, m] = delta_jm Keff_j - Ks G[j, m] e^T
            for jj in range(2):
                for mm in range(2):
                    for i in range(n):
                        for j in range(n):
                            v = -Ks * G[jj, mm, i]
                            if jj == mm:
                                v += Keff[jj, i, j]
                            Lm[jj, mm, i, j] = v
            # assemble
            for ss in range(2):
                for qq in range(2):
                    for i in range(n):
                        for j in range(n):
                            v = 0.0
                            if ss == qq:
                                v += M[i, j]
                            v += h * A[ss, qq] * Cs * Amat[qq, i, j]
                            acc = 0.0
                            for jj in range(2):
                                for mm in range(2):
                                    acc += A[ss, jj] * Lm[jj, mm, i, j] * A[mm, qq]
                            v += h * h * acc
                            big[ss * n + i, qq * n + j] = v
                for i in range(n):
                    r = 0.0
                    for j in range(n):
                        r += M[i, j] * vel[j]
                    acc = 0.0
                    for jj in range(2):
                        f = Feta[k, jj] - tipcorr * Fxi[k, jj] * psi[jj] + Ks * gk[jj, i]
                        for mm in range(2):
                            for j in range(n):
                                f -= Lm[jj, mm, i, j] * ph[j]
                        acc += A[ss, jj] * f
                    rhs[ss * n + i] = r + h * acc
            z = np.linalg.solve(big, rhs)
            for s in range(2):
                for i in range(n):
                    Vst[s, i] = z[s * n + i]
            change = 0.0
            for s in range(2):
                ps = 0.0
                for i in range(n):
                    Phi[s, i] = ph[i] + h * (A[s, 0] * Vst[0, i] + A[s, 1] * Vst[1, i])
                    ps += dWl[i] * Phi[s, i]
                d = abs(ps - psi[s])
                if d > change:
                    change = d
                psi[s] = ps
            if change <= tol:
                break
        iters[k] = it + 1
        # ---- accept: state, moments, path ------------------------------------
        W1 = 0.0
        W2 = 0.0
        for i in range(n):
            W1 += Phi[0, i]
            W2 += Phi[1, i]
        for i in range(n):
            for kk in range(4):
                mom[i, kk] = segK[1, i, kk] + seg[1, 0, i, kk] * W1 + seg[1, 1, i, kk] * W2
        dX2 = Xs[k, 1] - Xk
        p1 = p1 + dX2 * p0 + segP1[0] + segP1[1] * W1 + segP1[2] * W2
        p0 = p0 + segP[0] + segP[1] * W1 + segP[2] * W2
        # stage-2 acceleration (stiffly accurate: stage 2 is the step end)
        for i in range(n):
            f = Feta[k, 1] - tipcorr * Fxi[k, 1] * psi[1] + Ks * (gk[1, i] + G[1, 0, i] * W1 + G[1, 1, i] * W2)
            for j in range(n):
                f -= Keff[1, i, j] * Phi[1, j] + Cs * Amat[1, i, j] * Vst[1, j]
            Fst[1, i] = f
        acc_end = np.linalg.solve(M, Fst[1].copy())
        for i in range(n):
            ph[i] = Phi[1, i]
            vel[i] = Vst[1, i]
        psi0 = psi[1]
        if fresh[k, 1, Q - 1] and Xs[k, 1] > (pd[npath - 1] if npath > 0 else 0.0):
            pd[npath] = Xs[k, 1]
            pv[npath] = W2
            npath += 1
        phi[k + 1] = ph
        dphi[k + 1] = vel
        ddphi[k + 1] = acc_end
        for i in range(n):
            for kk in range(4):
                mom_out[k + 1, i, kk] = mom[i, kk]
        P0[k + 1] = p0
        P1[k + 1] = p1
    return phi, dphi, ddphi, mom_out, P0, P1, pd[:npath], pv[:npath], iters
