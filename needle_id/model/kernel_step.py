"""One step of the simulator kernel: prescribed motion, Radau IIA stage equations.

See :mod:`needle_id.model.kernel` for the scheme and the step-size control.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernel_sls import sls_stage_terms, sls_table_views, sls_update, sls_wviews

__all__ = ["step", "motion", "herm", "herm2", "mode_values", "state_size"]

# Radau IIA, 2 stages
_C = np.array([1.0 / 3.0, 1.0])
_A = np.array([[5.0 / 12.0, -1.0 / 12.0], [3.0 / 4.0, 1.0 / 4.0]])


def state_size(n: int) -> int:
    """Length of the flat state vector: phi, dphi, ddphi, moments (4n), P0, P1, tip slope."""
    return 7 * n + 3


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
def _solve(a, b, m):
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


@njit(cache=True)
def _sls_path_moments(mot, t0, h, xi, wq, pd, pv, npath, wk, ms, P0s, P1s, mq):
    """Stage path moments P0, P1 of the step's new segment as (known, coefficient of W1, of W2).

    The same Gauss-Legendre sums over the collocation polynomial of the tip as
    the path moments of :func:`step` (no tissue weighting: the SLS springs are
    not combined with the depth-varying ones), for both stages (kernel_sls).
    """
    P0s[:] = 0.0
    P1s[:] = 0.0
    for s in range(2):
        Xst = ms[s, 0]
        for q in range(xi.shape[0]):
            tau = _C[s] * xi[q]
            motion(mot, t0 + tau * h, mq)
            om = _C[s] * wq[q] * h * mq[1]
            if om == 0.0:
                continue
            sd = Xst - mq[0]
            if mq[5] != 0.0:
                known = 3.0 * (tau - 1.0 / 3.0) * (tau - 1.0) * wk
                c1 = -4.5 * tau * (tau - 1.0)
                c2 = 1.5 * tau * (tau - 1.0 / 3.0)
            else:
                known = _interp_path(pd, pv, npath, mq[0])
                c1 = 0.0
                c2 = 0.0
            P0s[s, 0] += om * known
            P0s[s, 1] += om * c1
            P0s[s, 2] += om * c2
            P1s[s, 0] += om * sd * known
            P1s[s, 1] += om * sd * c1
            P1s[s, 2] += om * sd * c2


@njit(cache=True)
def step(S, t0, h, out, mats, tabs, mot, tmpl, xi, wq, pd, pv, npath, par, node, ws, ext, wsx, wsl):
    """One Radau IIA step from state ``S`` at ``t0`` over ``h`` into ``out``.

    ``ext`` = (clearance on, clearance, mode shape constants, tissue variation on,
    g, d_l, r, weighted tables (B, dB, b0, db0, b1, db1, step), base angle,
    pre-curvature force, dead-band nodes, weights, SLS data) of the model extensions
    (:mod:`needle_id.model.extensions`, :mod:`needle_id.model.kernel_sls`), ``wsx``
    and ``wsl`` their workspaces.

    ``node`` receives (append flag, depth, value) of the new path node and the
    stage-2 prescribed quantities (X, V, F_xi, F_eta, q_f).  Returns the slope
    iterations used.
    """
    M, K, Q0, dWl, ccoef, b, ebl = mats
    tA, tdA, tQ1, tdQ1, tE, tdE, tstep = tabs
    has_t, kdist, dist_t, len_t = tmpl
    length, Ks, Cs, material, tipcorr, max_iter, tol = par
    n = M.shape[0]
    Q = xi.shape[0]
    C = _C
    A = _A
    ph = S[0:n]
    vel = S[n:2 * n]
    p0 = S[7 * n]
    p1 = S[7 * n + 1]
    psi0 = S[7 * n + 2]
    (Amat, Q1m, Em, Tk, Keff, Lm, gk, G, segK, seg, segP, segP1, big, rhs, psi, Phi, Vst,
     tmpm, tmp2, mq, ms, fst, big0, rhs0, q0ph) = ws
    (clear_on, clr, mshape, tis_on, grad, dlay, rlay, wtabs, theta, fpre, tqx, tqw,
     bst, sqx, sqw, sl) = ext
    sls_on = sl[0] != 0.0
    tB, tdB, tb0, tdb0, tb1, tdb1, wstep = wtabs
    AK, Wt, dK, dF, chi, wtq, va, vb, Ws, wsw, rref, ffr = wsx
    NQ = tqx.shape[0]
    NS = sqx.shape[0]
    dead = clear_on and has_t
    stiff = bst != 0.0
    nonlin = dead or stiff
    seg[:] = 0.0
    segP[:] = 0.0
    segP1[:] = 0.0
    motion(mot, t0, mq)
    Xk = mq[0]
    wk = 0.0
    dpsi = 0.0
    for i in range(n):
        wk += ph[i]
        dpsi += dWl[i] * vel[i]
    fresh_last = False
    for s in range(2):
        motion(mot, t0 + C[s] * h, mq)
        for c in range(6):
            ms[s, c] = mq[c]
        Xst = mq[0]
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
                known = _interp_path(pd, pv, npath, mq[0])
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
        herm(tA, tdA, tstep, Xst, tmpm)
        Amat[s] = tmpm
        herm(tQ1, tdQ1, tstep, Xst, tmpm)
        Q1m[s] = tmpm
        if material:
            herm(tE, tdE, tstep, Xst, tmpm)
            Em[s] = tmpm
        if dead:
            lo = min(max(length - Xst - dist_t - len_t, 0.0), length)
            hi = min(max(length - Xst - dist_t, 0.0), length)
            for q in range(NQ):
                mode_values(mshape, lo + (hi - lo) * tqx[q], va)
                Wt[s, q, :] = va
                wtq[s, q] = kdist * (hi - lo) * tqw[q]
        elif has_t:
            lo = min(max(length - Xst - dist_t - len_t, 0.0), length)
            hi = min(max(length - Xst - dist_t, 0.0), length)
            herm(tA, tdA, tstep, length - lo, tmpm)
            herm(tA, tdA, tstep, length - hi, tmp2)
            for i in range(n):
                for j in range(n):
                    Tk[s, i, j] = kdist * (tmpm[i, j] - tmp2[i, j])
        if stiff:
            # strain-stiffening springs: nodes over the inserted part, spring reference there
            dlast = pd[npath - 1] if npath > 0 else 0.0
            vlast = pv[npath - 1] if npath > 0 else 0.0
            x0 = length - Xst
            for q in range(NS):
                dq = Xst * sqx[q]
                mode_values(mshape, x0 + dq, va)
                Ws[s, q, :] = va
                fw = Ks * bst * Xst * sqw[q]
                if tis_on:
                    fw *= np.exp(grad * dq) * (rlay if dq >= dlay else 1.0)
                wsw[s, q] = fw
                rb = theta * (Xst - dq)
                if npath > 0 and dq <= dlast:
                    rref[s, q] = _interp_path(pd, pv, npath, dq) + rb
                    ffr[s, q] = -1.0
                else:
                    fr = (dq - dlast) / (Xst - dlast) if Xst > dlast else 1.0
                    rref[s, q] = vlast * (1.0 - fr) + rb
                    ffr[s, q] = fr
        if tis_on:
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
        if theta != 0.0:
            # cut path carried sideways by theta (l - x): reference moment theta int f (l - x) W_i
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
    # ---- implicit stage equations, fixed-point in the tip slope --------------
    psi[0] = psi0 + C[0] * h * dpsi
    psi[1] = psi0 + C[1] * h * dpsi
    # slope-independent part of the stage system, assembled once per step
    AKm = AK if tis_on else Amat
    for s in range(2):
        for i in range(n):
            for j in range(n):
                val = K[i, j] + ms[s, 2] * Q0[i, j] + ms[s, 4] * Q1m[s, i, j] \
                    + Tk[s, i, j] + Ks * AKm[s, i, j]
                if material:
                    val -= Cs * ms[s, 1] * Em[s, i, j]
                Keff[s, i, j] = val
    for jj in range(2):
        for mm in range(2):
            for i in range(n):
                for j in range(n):
                    v = -Ks * G[jj, mm, i]
                    if jj == mm:
                        v += Keff[jj, i, j]
                    Lm[jj, mm, i, j] = v
    if sls_on:
        # Maxwell arms of the SLS path springs: cross-stage stiffness and a force F0 (wsl[3])
        tsB, tsdB, ta0, tda0, ta1, tda1 = sls_table_views(sl, n)
        wv = sls_wviews(wsl, n)
        for s in range(2):
            herm_rect(tsB, tsdB, sl[3], ms[s, 0], wv[0][s])
            herm2(ta0, tda0, sl[3], ms[s, 0], wv[4][s])
            herm2(ta1, tda1, sl[3], ms[s, 0], wv[9][s])
        sls_stage_terms(sl[1], sl[2], wv, S, n, h, Xk, ms, segK, seg, b, ccoef, Ks, A, Lm)
        _sls_path_moments(mot, t0, h, xi, wq, pd, pv, npath, wk, ms, wv[1], wv[2], mq)
    for i in range(n):
        r = 0.0
        for j in range(n):
            r += Q0[i, j] * ph[j]
        q0ph[i] = r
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
                    big0[ss * n + i, qq * n + j] = v
        for i in range(n):
            r = 0.0
            for j in range(n):
                r += M[i, j] * vel[j]
            acc = 0.0
            for jj in range(2):
                f = ms[jj, 3] + Ks * gk[jj, i] + fpre[i]
                for mm in range(2):
                    for j in range(n):
                        f -= Lm[jj, mm, i, j] * ph[j]
                acc += A[ss, jj] * f
            rhs0[ss * n + i] = r + h * acc
    if sls_on:
        F0 = sls_wviews(wsl, n)[3]
        for ss in range(2):
            for i in range(n):
                rhs0[ss * n + i] += h * (A[ss, 0] * F0[0, i] + A[ss, 1] * F0[1, i])
    psi_used = psi[1]
    if nonlin:
        for s in range(2):
            for i in range(n):
                Phi[s, i] = ph[i] + C[s] * h * vel[i]
            for q in range(NQ):
                chi[s, q] = 2.0
    it = 0
    # the dead-band active set and the Newton iteration of the stiffening springs
    # may need a few more passes than the slope alone
    n_iter = 3 * max_iter if nonlin else max_iter
    phi_change = 0.0
    for it in range(n_iter):
        # slope-dependent part: (F_xi + F_eta psi) Q0 in K_eff and the resolved tip force
        for ss in range(2):
            for qq in range(2):
                cq = 0.0
                for jj in range(2):
                    cq += A[ss, jj] * A[jj, qq] * ms[jj, 3] * psi[jj]
                cq *= h * h
                for i in range(n):
                    for j in range(n):
                        big[ss * n + i, qq * n + j] = big0[ss * n + i, qq * n + j] + cq * Q0[i, j]
            for i in range(n):
                acc = 0.0
                for jj in range(2):
                    acc += A[ss, jj] * psi[jj] * (tipcorr * ms[jj, 2] + ms[jj, 3] * q0ph[i])
                rhs[ss * n + i] = rhs0[ss * n + i] - h * acc
        set_changed = False
        if dead:
            # dead-band template: active set and linear law from the latest stage estimate
            for s in range(2):
                dK[s] = 0.0
                dF[s] = 0.0
                for q in range(NQ):
                    wv = 0.0
                    for i in range(n):
                        wv += Wt[s, q, i] * Phi[s, i]
                    sgn = 1.0 if wv > clr else (-1.0 if wv < -clr else 0.0)
                    if sgn != chi[s, q]:
                        set_changed = True
                        chi[s, q] = sgn
                    if sgn != 0.0:
                        for i in range(n):
                            wi = wtq[s, q] * Wt[s, q, i]
                            dF[s, i] += wi * clr * sgn
                            for j in range(n):
                                dK[s, i, j] += wi * Wt[s, q, j]
        if stiff:
            # K_s b u^3 per length, linearised at the latest stage estimate (Newton)
            for s in range(2):
                if not dead:
                    dK[s] = 0.0
                    dF[s] = 0.0
                wtip = 0.0
                for i in range(n):
                    wtip += Phi[s, i]
                for q in range(NS):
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
        if nonlin:
            for ss in range(2):
                for qq in range(2):
                    for jj in range(2):
                        cf = h * h * A[ss, jj] * A[jj, qq]
                        for i in range(n):
                            for j in range(n):
                                big[ss * n + i, qq * n + j] += cf * dK[jj, i, j]
                for i in range(n):
                    acc = 0.0
                    for jj in range(2):
                        f = dF[jj, i]
                        for j in range(n):
                            f -= dK[jj, i, j] * ph[j]
                        acc += A[ss, jj] * f
                    rhs[ss * n + i] += h * acc
        psi_used = psi[1]
        _solve(big, rhs, 2 * n)
        for s in range(2):
            for i in range(n):
                Vst[s, i] = rhs[s * n + i]
        change = 0.0
        phi_change = 0.0
        for s in range(2):
            ps = 0.0
            for i in range(n):
                pn = ph[i] + h * (A[s, 0] * Vst[0, i] + A[s, 1] * Vst[1, i])
                if stiff:
                    dd = abs(pn - Phi[s, i])
                    if dd > phi_change:
                        phi_change = dd
                Phi[s, i] = pn
                ps += dWl[i] * Phi[s, i]
            d = abs(ps - psi[s])
            if d > change:
                change = d
            psi[s] = ps
        if change <= tol and not set_changed and phi_change <= 1e-13:
            break
    # ---- new state: modal coordinates, moments, path integrals ---------------
    W1 = 0.0
    W2 = 0.0
    for i in range(n):
        W1 += Phi[0, i]
        W2 += Phi[1, i]
    for i in range(n):
        for kk in range(4):
            out[3 * n + 4 * i + kk] = segK[1, i, kk] + seg[1, 0, i, kk] * W1 + seg[1, 1, i, kk] * W2
    dX2 = ms[1, 0] - Xk
    out[7 * n + 1] = p1 + dX2 * p0 + segP1[0] + segP1[1] * W1 + segP1[2] * W2
    out[7 * n] = p0 + segP[0] + segP[1] * W1 + segP[2] * W2
    out[7 * n + 2] = psi[1]
    if sls_on:
        wv = sls_wviews(wsl, n)
        sls_update(sl[2], wv, S, out, n, Xk, ms, segK, seg, b, ccoef, Ks, Phi, W1, W2, p0, p1, length, wv[10])
    # stage-2 acceleration (stiffly accurate: stage 2 is the step end)
    for i in range(n):
        f = ms[1, 3] - tipcorr * ms[1, 2] * psi[1] + Ks * (gk[1, i] + G[1, 0, i] * W1 + G[1, 1, i] * W2) \
            + fpre[i]
        if nonlin:
            f += dF[1, i]
            for j in range(n):
                f -= dK[1, i, j] * Phi[1, j]
        for j in range(n):
            f -= ((Keff[1, i, j] + ms[1, 3] * psi_used * Q0[i, j]) * Phi[1, j]
                  + Cs * Amat[1, i, j] * Vst[1, j])
        fst[i] = f
    if sls_on:
        fs = sls_wviews(wsl, n)[10]
        for i in range(n):
            fst[i] += fs[i]
    for i in range(n):
        tmpm[i, :] = M[i, :]
    _solve(tmpm, fst, n)
    for i in range(n):
        out[i] = Phi[1, i]
        out[n + i] = Vst[1, i]
        out[2 * n + i] = fst[i]
    last = pd[npath - 1] if npath > 0 else 0.0
    node[0] = 1.0 if (fresh_last and ms[1, 0] > last) else 0.0
    node[1] = ms[1, 0]
    node[2] = W2
    for c in range(5):
        node[3 + c] = ms[1, c]
    return it + 1


