"""Template terms of one kernel step: linear template span and the dead-band (clearance) template.

The template guides the needle over ``[l - X - d_t - L_t, l - X - d_t]``
(clipped to the needle) with distributed stiffness ``k_t``.  Without clearance
its stiffness matrix is a difference of the Galerkin table ``A``
(:func:`template_stiffness`).  With clearance ``c`` (``ModelOptions``
``template_clearance``) the spring acts only where ``|w| > c``: the span's
Gauss nodes and weights are set per stage (:func:`deadband_nodes`) and the
active set and linear law are updated at every pass of the stage iteration
(:func:`deadband_linearise`).  The load the step applied (that set, at the
step-end state) is passed on to the base forces (:func:`deadband_load`).
"""

from __future__ import annotations

from numba import njit

from .kernel_util import herm, mode_values

__all__ = ["template_span", "template_stiffness", "deadband_nodes", "deadband_linearise", "deadband_load"]


@njit(cache=True, inline="always")
def template_span(length, Xst, dist_t, len_t):
    """Needle coordinates (lo, hi) of the template span at tip depth ``Xst``, clipped to [0, l]."""
    lo = min(max(length - Xst - dist_t - len_t, 0.0), length)
    hi = min(max(length - Xst - dist_t, 0.0), length)
    return lo, hi


@njit(cache=True, inline="always")
def template_stiffness(s, tA, tdA, tstep, length, Xst, kdist, dist_t, len_t, tmpm, tmp2, Tk):
    """Stiffness ``k_t int_span W_i W_j`` of the (linear) template at stage ``s`` into ``Tk[s]``."""
    lo, hi = template_span(length, Xst, dist_t, len_t)
    herm(tA, tdA, tstep, length - lo, tmpm)
    herm(tA, tdA, tstep, length - hi, tmp2)
    n = Tk.shape[1]
    for i in range(n):
        for j in range(n):
            Tk[s, i, j] = kdist * (tmpm[i, j] - tmp2[i, j])


@njit(cache=True, inline="always")
def deadband_nodes(s, mshape, length, Xst, kdist, dist_t, len_t, tqx, tqw, va, Wt, wtq):
    """Mode values ``Wt[s, q]`` and weights ``wtq[s, q]`` at the template's Gauss nodes, stage ``s``."""
    lo, hi = template_span(length, Xst, dist_t, len_t)
    for q in range(tqx.shape[0]):
        mode_values(mshape, lo + (hi - lo) * tqx[q], va)
        Wt[s, q, :] = va
        wtq[s, q] = kdist * (hi - lo) * tqw[q]


@njit(cache=True, inline="always")
def deadband_linearise(Wt, wtq, clr, Phi, chi, dK, dF):
    """Active set and linear law of the dead-band template from the stage estimate ``Phi``.

    A node with ``|w| > c`` pushes with ``k_t (w - c sgn w)``: stiffness into
    ``dK[s]`` and ``k_t c sgn w`` into ``dF[s]`` (both reset).  ``chi`` holds
    the active set (sign per node); returns whether it changed.
    """
    n = Phi.shape[1]
    set_changed = False
    for s in range(2):
        dK[s] = 0.0
        dF[s] = 0.0
        for q in range(Wt.shape[1]):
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
    return set_changed


@njit(cache=True, inline="always")
def deadband_load(Wt, wtq, clr, Phi, chi, length, Xst, dist_t, len_t, tqx):
    """Lateral force and moment about the base of the dead-band template on the needle, stage 2.

    With the active set ``chi`` the stage system was solved with (not re-evaluated from
    ``Phi``): ``-sum_q w_q (w(x_q) - c chi_q)`` over the active nodes, and the same times ``x_q``.
    """
    lo, hi = template_span(length, Xst, dist_t, len_t)
    n = Phi.shape[1]
    fy = 0.0
    mz = 0.0
    for q in range(Wt.shape[1]):
        sg = chi[1, q]
        if sg != 1.0 and sg != -1.0:
            continue
        wv = 0.0
        for i in range(n):
            wv += Wt[1, q, i] * Phi[1, i]
        dev = wv - clr * sg
        fy -= wtq[1, q] * dev
        mz -= wtq[1, q] * (lo + (hi - lo) * tqx[q]) * dev
    return fy, mz
