"""Carrier force and torque (eqs. 12a-c) at the output nodes, compiled.

The same formulas as ``docs/model.md``: cutting force at the tip resolved by the
tip slope, Kelvin-Voigt tissue reaction against the stored path (its plain and
first moments P0, P1 come from the kernel), template span, LuGre friction
collected along the inserted length, and the needle's own inertia.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernel_util import herm2

__all__ = ["base_forces"]


@njit(cache=True)
def base_forces(X, V, acc, phi, dphi, ddphi, P0, P1, Fxi, Feta, qf, dWl, shape, tabs, tmpl, par, bext):
    """Tip deflection, slope, friction force and carrier Fx, Fy, Mz per node.

    ``shape`` = (beta, b, gamma, kappa, (gamma-1) e^beta) of the modes,
    ``tabs`` = (a0, da0, a1, da1, step), ``tmpl`` = (on, K_t / l_t, d_t, l_t),
    ``par`` = (l, K_s, C_s, material, rho A, carrier mass, gravity),
    ``bext`` = (clearance on, tissue variation on, g, d_l, r, weighted tables, dead-band
    template force and moment per node) of the
    model extensions (P0, P1 then hold the stiffness-weighted path moments).  The
    dead-band template's load is the one the kernel applied in the step
    (:func:`~needle_id.model.kernel_template.deadband_load`): re-evaluating the dead band
    at the step-end state gave spikes of 10-2000 N where the active set had not settled
    (the template's stiffness times a few um).
    """
    clear_on, tis_on, grad, dlay, rlay, wtabs, tload_y, tload_m = bext
    tB, tdB, tb0, tdb0, tb1, tdb1, wstep = wtabs
    k0 = np.zeros(phi.shape[1])
    k1 = np.zeros(phi.shape[1])
    beta, b, gam, kap, gm1 = shape
    a0, da0, a1, da1, tstep = tabs
    has_t, kdist, dist_t, len_t = tmpl
    l, Ks, Cs, material, rhoA, mc, grav = par
    N, n = phi.shape
    w_tip = np.zeros(N)
    psi = np.zeros(N)
    fric = np.zeros(N)
    Fx = np.zeros(N)
    Fy = np.zeros(N)
    Mz = np.zeros(N)
    a0X = np.zeros(n)
    a1X = np.zeros(n)
    s0 = np.zeros(n)
    s1 = np.zeros(n)
    a0l = a0[a0.shape[0] - 1]
    a1l = a1[a1.shape[0] - 1]
    for k in range(N):
        x = X[k]
        wt = 0.0
        ps = 0.0
        we = 0.0
        for i in range(n):
            wt += phi[k, i]
            ps += dWl[i] * phi[k, i]
            z = b[i] * (l - x)
            Wi = (-gam[i] * np.cos(z) + np.sin(z)
                  + 0.5 * (gm1[i] * np.exp(z - beta[i]) + (gam[i] + 1.0) * np.exp(-z))) / kap[i]
            we += Wi * phi[k, i]
        herm2(a0, da0, tstep, x, a0X)
        herm2(a1, da1, tstep, x, a1X)
        a0p = 0.0
        a1p = 0.0
        a0v = 0.0
        a1v = 0.0
        dl0 = 0.0
        dd0 = 0.0
        dd1 = 0.0
        ph0 = 0.0
        for i in range(n):
            a0p += a0X[i] * phi[k, i]
            a1p += a1X[i] * phi[k, i]
            a0v += a0X[i] * dphi[k, i]
            a1v += a1X[i] * dphi[k, i]
            dl0 += a0l[i] * dphi[k, i]
            dd0 += a0l[i] * ddphi[k, i]
            dd1 += a1l[i] * ddphi[k, i]
            ph0 += a0l[i] * phi[k, i]
        v = V[k]
        tip_y = Feta[k] - Fxi[k] * ps
        tip_x = Fxi[k] + Feta[k] * ps
        damp_rate = a0v
        damp_mom = a1v
        if material:
            damp_rate -= v * (wt - we)
            damp_mom -= v * (l * wt - (l - x) * we - a0p)
        a0k = a0p
        a1k = a1p
        if tis_on:
            eg = np.exp(grad * x)
            herm2(tb0, tdb0, wstep, x, k0)
            herm2(tb1, tdb1, wstep, x, k1)
            a0k = 0.0
            a1k = 0.0
            for i in range(n):
                a0k += eg * k0[i] * phi[k, i]
                a1k += eg * k1[i] * phi[k, i]
            if rlay != 1.0 and x > dlay:
                herm2(tb0, tdb0, wstep, x - dlay, k0)
                herm2(tb1, tdb1, wstep, x - dlay, k1)
                for i in range(n):
                    a0k += eg * (rlay - 1.0) * k0[i] * phi[k, i]
                    a1k += eg * (rlay - 1.0) * k1[i] * phi[k, i]
        tissue_y = -(Ks * (a0k - P0[k]) + Cs * damp_rate)
        tissue_m = -(Ks * (a1k - (l * P0[k] - P1[k])) + Cs * damp_mom)
        templ_y = 0.0
        templ_m = 0.0
        if has_t and clear_on:
            templ_y = tload_y[k]
            templ_m = tload_m[k]
        elif has_t:
            lo = min(max(l - x - dist_t - len_t, 0.0), l)
            hi = min(max(l - x - dist_t, 0.0), l)
            herm2(a0, da0, tstep, l - lo, s0)
            herm2(a0, da0, tstep, l - hi, s1)
            for i in range(n):
                templ_y -= kdist * (s0[i] - s1[i]) * phi[k, i]
            herm2(a1, da1, tstep, l - lo, s0)
            herm2(a1, da1, tstep, l - hi, s1)
            for i in range(n):
                templ_m -= kdist * (s0[i] - s1[i]) * phi[k, i]
        q = qf[k]
        fric_y = -q * (wt - we)
        fric_m = -q * (l * wt - (l - x) * we) + q * a0p
        fy_total = tip_y + tissue_y + templ_y + fric_y
        w_tip[k] = wt
        psi[k] = ps
        fric[k] = q * x
        Fx[k] = mc * acc[k] + tip_x + q * x
        Fy[k] = mc * grav + rhoA * dd0 - fy_total
        Mz[k] = (-rhoA * (v * dl0 + acc[k] * ph0 + dd1) + wt * tip_x + q * a0p
                 + l * tip_y + tissue_m + templ_m + fric_m)
    return w_tip, psi, fric, Fx, Fy, Mz
