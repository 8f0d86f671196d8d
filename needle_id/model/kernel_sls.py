"""Standard-linear-solid (SLS) path springs: tables and the kernel's stage terms.

Model extension ``ModelOptions(sls_tau_s=tau, sls_ratio=r)``.  Each spring of
the cutting path is a standard linear solid: an elastic arm ``(1 - r) K_s`` in
parallel with a Maxwell arm (spring ``r K_s`` in series with a dashpot of time
constant ``tau``), next to the Kelvin-Voigt damper ``C_s`` of the base model.
With ``u(d, t) = w(d + l - X, t) - p(d)`` the deformation of the spring at
depth d and ``v(d, t)`` the dashpot elongation of its Maxwell arm,

    tau dv/dt = u - v,   v = 0 where the tissue is freshly cut,
    force per length on the needle  -K_s (u - r v) - C_s dw/dt.

A spring held at ``u0`` relaxes from ``K_s u0`` to ``(1 - r) K_s u0`` with time
constant ``tau``; ``r = 0`` is the base model.

The internal field v(d) is carried *exactly in depth* by its moments against the
four kernels of ``W_i(l - s)`` (``s = X - d``), the same kernels the path p(d)
is stored with (:mod:`needle_id.model.kernel`): ``Mv_ik = int_0^X v K_ik(X - d) dd``
(4 n numbers) and the plain and first moments ``V0 = int v dd``, ``V1 = int v s dd``
for the base forces.  Shifted back to the step's start depth (the exact shift of
the path moments), each obeys ``dY/dt = (U(t) - Y) / tau`` with ``U`` the same
moment of u, linear in the modal coordinates through the tables
``B_ikj(X) = int_0^X W_j(l - s) K_ik(s) ds`` (and a0, a1) and affine in the
path moments.  The Radau IIA collocation of that linear equation is a 2 x 2
solve; its stage values enter the needle's stage equations as an extra
(cross-stage) stiffness and force, so the step stays one linear solve.

Limitation: the tip must not move back (retraction): the Maxwell state of
withdrawn tissue is not tracked, and :func:`~needle_id.model.simulate` refuses
such profiles with SLS springs on.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .modes import mode_set

__all__ = ["sls_tables", "sls_pack", "sls_workspace_size", "sls_table_views", "sls_wviews",
           "sls_stage_terms", "sls_update"]

_GL_X, _GL_W = np.polynomial.legendre.leggauss(10)


@lru_cache(maxsize=16)
def sls_tables(n: int, length_m: float, step_m: float) -> tuple[NDArray, NDArray, float]:
    """``B(X)`` of shape (grid, 4 n, n), its X-derivative, and the grid step.

    ``B[X, 4 i + k, j] = int_0^X W_j(l - s) K_ik(s) ds`` with the kernels
    ``cos(b_i s), sin(b_i s), exp(-b_i s), exp(-b_i (l - s))``, on the grid of
    :func:`~needle_id.model.tables.galerkin_tables` (10-point Gauss per cell).
    """
    modes = mode_set(n, length_m)
    l = length_m
    nodes = max(int(np.ceil(l / step_m)), 8)
    X = np.linspace(0.0, l, nodes + 1)
    lo, hi = X[:-1], X[1:]
    s = 0.5 * (lo + hi)[:, None] + 0.5 * (hi - lo)[:, None] * _GL_X[None, :]
    w = 0.5 * (hi - lo)[:, None] * _GL_W[None, :]

    def kern(sv: NDArray) -> NDArray:
        bs = sv[..., None] * modes.wavenumber_1_m            # (..., n)
        b = modes.wavenumber_1_m
        return np.stack([np.cos(bs), np.sin(bs), np.exp(-bs), np.exp(-(b * l - bs))], axis=-1)  # (..., n, 4)

    Wq = modes.W(l - s)                                       # (K, q, n_j)
    Kq = kern(s)                                              # (K, q, n_i, 4)
    cell = np.einsum("kq,kqia,kqj->kiaj", w, Kq, Wq)
    B = np.zeros((nodes + 1, n, 4, n))
    B[1:] = np.cumsum(cell, axis=0)
    dB = np.einsum("xia,xj->xiaj", kern(X), modes.W(l - X))
    B = np.ascontiguousarray(B.reshape(nodes + 1, 4 * n, n))
    dB = np.ascontiguousarray(dB.reshape(nodes + 1, 4 * n, n))
    B.setflags(write=False)
    dB.setflags(write=False)
    return B, dB, float(X[1] - X[0])


def sls_pack(n: int, length_m: float, step_m: float, tau_s: float, ratio: float) -> NDArray:
    """The kernel's SLS data as one flat array (the off case: ``[0, 0, 0, 0, 0]``).

    Layout: ``[on, 1/tau, ratio, grid step, G]``, then ``B`` and ``dB`` (2, G, 4 n, n),
    then ``a0, da0, a1, da1`` (each G, n) of :func:`~needle_id.model.tables.galerkin_tables`.
    One array, not a tuple of tables: the dispatcher types each tuple element in
    Python and a step call copies each array argument, so the base model pays
    nothing measurable for the option.
    """
    return _with_scalars(_packed(n, length_m, step_m), tau_s, ratio)


def _with_scalars(packed: NDArray, tau_s: float, ratio: float) -> NDArray:
    out = packed.copy()
    out[0], out[1], out[2] = 1.0, 1.0 / tau_s, ratio
    return out


@lru_cache(maxsize=16)
def _packed(n: int, length_m: float, step_m: float) -> NDArray:
    from .tables import galerkin_tables

    B, dB, step = sls_tables(n, length_m, step_m)
    t = galerkin_tables(n, length_m, step_m)
    G = B.shape[0]
    head = np.array([0.0, 0.0, 0.0, step, float(G)])
    out = np.concatenate([head, B.ravel(), dB.ravel(), t.a0.ravel(), t.da0.ravel(), t.a1.ravel(),
                          t.da1.ravel()])
    out.setflags(write=False)
    return out


def sls_workspace_size(n: int) -> int:
    """Length of the flat SLS workspace of the kernel (see :func:`sls_wviews`)."""
    return 2 * 4 * n * n + 6 + 6 + 2 * n + 2 * n + 4 + 2 + 8 + 4 + 2 * n + n


@njit(cache=True)
def sls_table_views(sl, n):
    """Views ``B, dB`` (G, 4 n, n) and ``a0, da0, a1, da1`` (G, n) into the packed data."""
    G = int(sl[4])
    o = 5
    m = G * 4 * n * n
    B = sl[o:o + m].reshape((G, 4 * n, n))
    dB = sl[o + m:o + 2 * m].reshape((G, 4 * n, n))
    o += 2 * m
    k = G * n
    return (B, dB, sl[o:o + k].reshape((G, n)), sl[o + k:o + 2 * k].reshape((G, n)),
            sl[o + 2 * k:o + 3 * k].reshape((G, n)), sl[o + 3 * k:o + 4 * k].reshape((G, n)))


@njit(cache=True)
def sls_wviews(w, n):
    """Views into the flat workspace: (Bq, P0s, P1s, F0, a0q, Hm, Gi0, U, u4, a1q, fs)."""
    o = 0
    m = 8 * n * n
    Bq = w[o:o + m].reshape((2, 4 * n, n))
    o += m
    P0s = w[o:o + 6].reshape((2, 3))
    P1s = w[o + 6:o + 12].reshape((2, 3))
    o += 12
    F0 = w[o:o + 2 * n].reshape((2, n))
    a0q = w[o + 2 * n:o + 4 * n].reshape((2, n))
    o += 4 * n
    Hm = w[o:o + 4].reshape((2, 2))
    Gi0 = w[o + 4:o + 6]
    U = w[o + 6:o + 14].reshape((2, 4))
    u4 = w[o + 14:o + 18]
    o += 18
    a1q = w[o:o + 2 * n].reshape((2, n))
    fs = w[o + 2 * n:o + 3 * n]
    return Bq, P0s, P1s, F0, a0q, Hm, Gi0, U, u4, a1q, fs


@njit(cache=True, inline="always")
def _shift_coef(c, bi, dX, out):
    """Row ``c`` of kernel coefficients composed with the exact shift by dX: ``c . T(dX)``."""
    cr = np.cos(bi * dX)
    sr = np.sin(bi * dX)
    e = np.exp(-bi * dX)
    out[0] = c[0] * cr + c[1] * sr
    out[1] = -c[0] * sr + c[1] * cr
    out[2] = c[2] * e
    out[3] = c[3] / e


@njit(cache=True, inline="always")
def _shift_vec(m, bi, dX, out):
    """The kernel moments ``m`` of one mode carried to a depth further by dX: ``T(dX) m``."""
    cr = np.cos(bi * dX)
    sr = np.sin(bi * dX)
    e = np.exp(-bi * dX)
    out[0] = m[0] * cr - m[1] * sr
    out[1] = m[1] * cr + m[0] * sr
    out[2] = m[2] * e
    out[3] = m[3] / e


@njit(cache=True)
def _collocation(h, rate, A, Gi0, Hm):
    """Radau IIA of ``dY/dt = rate (U - Y)``: ``Y_s = Gi0_s Y0 + sum_q Hm_sq U_q``."""
    kr = h * rate
    a00 = 1.0 + kr * A[0, 0]
    a01 = kr * A[0, 1]
    a10 = kr * A[1, 0]
    a11 = 1.0 + kr * A[1, 1]
    det = a00 * a11 - a01 * a10
    g00, g01, g10, g11 = a11 / det, -a01 / det, -a10 / det, a00 / det
    Gi0[0] = g00 + g01
    Gi0[1] = g10 + g11
    Hm[0, 0] = kr * (g00 * A[0, 0] + g01 * A[1, 0])
    Hm[0, 1] = kr * (g00 * A[0, 1] + g01 * A[1, 1])
    Hm[1, 0] = kr * (g10 * A[0, 0] + g11 * A[1, 0])
    Hm[1, 1] = kr * (g10 * A[0, 1] + g11 * A[1, 1])


@njit(cache=True)
def sls_stage_terms(rate, ratio, wsl, S, n, h, Xk, ms, segK, seg, b, ccoef, Ks, A, Lm):
    """Add the SLS Maxwell-arm terms to the stage stiffness ``Lm``; return nothing.

    ``wsl[0]`` holds the stage tables ``B(X_s)`` (and ``wsl[4]``, ``wsl[9]`` the
    stage a0, a1), filled by the caller; ``wsl[3]`` (2, n) receives the
    slope-independent stage force ``F0`` and ``wsl[5]``, ``wsl[6]`` the
    collocation weights for :func:`sls_update`.
    """
    Bq, F0, Hm, Gi0, ct = wsl[0], wsl[3], wsl[5], wsl[6], wsl[8]   # views of sls_wviews
    _collocation(h, rate, A, Gi0, Hm)
    rk = ratio * Ks
    base = 7 * n + 3
    tmp = np.zeros(4)
    for i in range(n):
        bi = b[i]
        for s in range(2):
            dXs = ms[s, 0] - Xk
            _shift_coef(ccoef[i], bi, dXs, ct)
            m0 = 0.0
            for k in range(4):
                m0 += ct[k] * S[base + 4 * i + k]
            F0[s, i] = rk * Gi0[s] * m0
            for q in range(2):
                hq = rk * Hm[s, q]
                if hq == 0.0:
                    continue
                _shift_coef(ccoef[i], bi, dXs - (ms[q, 0] - Xk), tmp)
                kk = 0.0
                g0 = 0.0
                g1 = 0.0
                for k in range(4):
                    kk += tmp[k] * segK[q, i, k]
                    g0 += tmp[k] * seg[q, 0, i, k]
                    g1 += tmp[k] * seg[q, 1, i, k]
                F0[s, i] -= hq * kk
                for j in range(n):
                    bb = 0.0
                    for k in range(4):
                        bb += tmp[k] * Bq[q, 4 * i + k, j]
                    Lm[s, q, i, j] -= hq * bb
                    Lm[s, 0, i, j] += hq * g0
                    Lm[s, 1, i, j] += hq * g1


@njit(cache=True)
def sls_update(ratio, wsl, S, out, n, Xk, ms, segK, seg, b, ccoef, Ks, Phi, W1, W2, p0, p1, length, fs):
    """New SLS state (moments, V0, V1) into ``out`` and the step-end Maxwell force into ``fs``.

    ``wsl[1]``, ``wsl[2]`` (2, 3) hold the stage path moments P0, P1 as (known,
    coefficient of W1, of W2) without the step-start part; ``wsl[4]``, ``wsl[9]``
    the stage a0, a1 (filled by the caller).
    """
    Bq, P0s, P1s, a0q, Hm, Gi0, U, u4 = wsl[0], wsl[1], wsl[2], wsl[4], wsl[5], wsl[6], wsl[7], wsl[8]
    a1q = wsl[9]
    base = 7 * n + 3
    dX0 = ms[0, 0] - Xk
    dX1 = ms[1, 0] - Xk
    tmp = np.zeros(4)
    for i in range(n):
        bi = b[i]
        for q in range(2):
            for k in range(4):
                val = 0.0
                for j in range(n):
                    val += Bq[q, 4 * i + k, j] * Phi[q, j]
                U[q, k] = val - (segK[q, i, k] + seg[q, 0, i, k] * W1 + seg[q, 1, i, k] * W2)
        for k in range(4):
            tmp[k] = S[base + 4 * i + k]
        _shift_vec(tmp, bi, dX1, u4)
        for k in range(4):
            tmp[k] = U[0, k]
        acc = np.zeros(4)
        _shift_vec(tmp, bi, dX1 - dX0, acc)
        f = 0.0
        for k in range(4):
            mv = Gi0[1] * u4[k] + Hm[1, 0] * acc[k] + Hm[1, 1] * U[1, k]
            out[base + 4 * i + k] = mv
            f += ccoef[i, k] * mv
        fs[i] = ratio * Ks * f
    # plain and first moments of v for the base forces
    u0 = np.zeros(2)
    u1 = np.zeros(2)
    for q in range(2):
        s0 = 0.0
        s1 = 0.0
        for j in range(n):
            s0 += a0q[q, j] * Phi[q, j]
            s1 += (length * a0q[q, j] - a1q[q, j]) * Phi[q, j]
        dXq = dX0 if q == 0 else dX1
        P0q = p0 + P0s[q, 0] + P0s[q, 1] * W1 + P0s[q, 2] * W2
        P1q = p1 + dXq * p0 + P1s[q, 0] + P1s[q, 1] * W1 + P1s[q, 2] * W2
        u0[q] = s0 - P0q
        u1[q] = s1 - P1q - dXq * u0[q]
    V0 = S[base + 4 * n]
    V1 = S[base + 4 * n + 1]
    V0n = Gi0[1] * V0 + Hm[1, 0] * u0[0] + Hm[1, 1] * u0[1]
    Y1 = Gi0[1] * V1 + Hm[1, 0] * u1[0] + Hm[1, 1] * u1[1]
    out[base + 4 * n] = V0n
    out[base + 4 * n + 1] = Y1 + dX1 * V0n

