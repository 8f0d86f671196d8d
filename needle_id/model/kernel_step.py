"""One step of the simulator kernel: the Radau IIA stage equations and the new state.

See :mod:`needle_id.model.kernel` for the scheme and the step-size control.
:func:`step` sets up both stages (prescribed motion from
:mod:`~needle_id.model.kernel_motion`, path moments from
:mod:`~needle_id.model.kernel_path`, Galerkin tables, the template terms of
:mod:`~needle_id.model.kernel_template`, the spring extensions of
:mod:`~needle_id.model.kernel_springs` and the SLS terms of
:mod:`~needle_id.model.kernel_sls`), assembles the coupled 2-stage linear
system once, iterates it for the tip slope (and the active set / Newton
linearisation of the nonlinear springs), and writes the new state.  The
stage-term functions are inlined (``inline="always"``): as separately compiled
calls the reference case ran ~25 % slower (likely the array reference counting
at every call) and the cold compile time did not drop.
"""

from __future__ import annotations

from numba import njit

from .kernel_motion import motion
from .kernel_path import path_stage, sls_path_moments
from .kernel_sls import sls_stage_terms, sls_table_views, sls_update, sls_wviews
from .kernel_springs import base_angle_force, stiffening_linearise, stiffening_nodes, tissue_stiffness
from .kernel_template import deadband_linearise, deadband_load, deadband_nodes, template_stiffness
from .kernel_util import RADAU_A, RADAU_C, herm, herm2, herm_rect, mode_values, solve

__all__ = ["step", "state_size", "motion", "herm", "herm2", "mode_values"]


def state_size(n: int) -> int:
    """Length of the flat state vector: phi, dphi, ddphi, moments (4n), P0, P1, tip slope."""
    return 7 * n + 3


@njit(cache=True, inline="always")
def add_linearised(h, ph, dK, dF, big, rhs):
    """Add the linearised nonlinear-spring terms ``dK``, ``dF`` of both stages to the stage system."""
    A = RADAU_A
    n = ph.shape[0]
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
    C = RADAU_C
    A = RADAU_A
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
        fl = path_stage(s, S, t0, h, Xk, Xst, wk, mot, xi, wq, pd, pv, npath, b, ebl, ccoef,
                        tis_on, grad, dlay, rlay, segK, seg, segP, segP1, gk, G, mq)
        if s == 1:
            fresh_last = fl
        herm(tA, tdA, tstep, Xst, tmpm)
        Amat[s] = tmpm
        herm(tQ1, tdQ1, tstep, Xst, tmpm)
        Q1m[s] = tmpm
        if material:
            herm(tE, tdE, tstep, Xst, tmpm)
            Em[s] = tmpm
        if dead:
            deadband_nodes(s, mshape, length, Xst, kdist, dist_t, len_t, tqx, tqw, va, Wt, wtq)
        elif has_t:
            template_stiffness(s, tA, tdA, tstep, length, Xst, kdist, dist_t, len_t, tmpm, tmp2, Tk)
        if stiff:
            stiffening_nodes(s, mshape, length, Xst, Ks, bst, theta, tis_on, grad, dlay, rlay, sqx, sqw,
                             pd, pv, npath, va, Ws, wsw, rref, ffr)
        if tis_on:
            tissue_stiffness(s, tB, tdB, wstep, Xst, grad, dlay, rlay, tmpm, AK)
        if theta != 0.0:
            base_angle_force(s, tb0, tdb0, tb1, tdb1, wstep, Xst, length, theta, grad, dlay, rlay,
                             va, vb, gk)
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
        sls_path_moments(mot, t0, h, xi, wq, pd, pv, npath, wk, ms, wv[1], wv[2], mq)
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
            set_changed = deadband_linearise(Wt, wtq, clr, Phi, chi, dK, dF)
        if stiff:
            stiffening_linearise(not dead, Ws, wsw, rref, ffr, Phi, dK, dF)
        if nonlin:
            add_linearised(h, ph, dK, dF, big, rhs)
        psi_used = psi[1]
        solve(big, rhs, 2 * n)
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
    solve(tmpm, fst, n)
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
    if dead:
        # the dead-band template's force and moment on the needle as this step applied them (the active set
        # of the last solve, at the step-end state): the base forces take these, not the dead-band law
        # re-evaluated at the end state, which differs where the set did not settle within the passes
        # (an edge node flipping in and out of contact: times the template's stiffness a spike of 10-2000 N)
        node[8], node[9] = deadband_load(Wt, wtq, clr, Phi, chi, length, ms[1, 0], dist_t, len_t, tqx)
    else:
        node[8] = 0.0
        node[9] = 0.0
    return it + 1


