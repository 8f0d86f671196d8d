"""Data of the model extensions (``ModelOptions`` fields beyond the paper's model).

Each extension has a null value at which the simulator runs the base model's
code path unchanged.  This module prepares what the kernel needs when one is on:

* depth-varying path springs ``K_s f(d)``, ``f(d) = exp(g d) (1 + (r - 1) H(d - d_l))``:
  tables of ``B(Y) = int_{l-Y}^l exp(g (x - l)) W_i W_j dx`` (and the weighted
  ``int W_j``, ``int x W_j``), so that ``int_{l-X}^l f W_i W_j dx =
  exp(g X) [B(X) + (r - 1) H(X - d_l) B(X - d_l)]``;
* the dead-band template: Gauss nodes over the template span;
* pre-curvature: the generalised force ``E I kappa W_i'(l)`` and the rest state;
* the torsion lag: depths of the rotation commands and the event times of the
  ends of every turn.
See ``docs/model.md``, "Model extensions".
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from .modes import mode_set

__all__ = ["tissue_factor", "weighted_tables", "deadband_nodes", "pre_curvature_force",
           "lag_event_times", "base_angle_integrals", "stiffening_base_loads"]

_GL_X, _GL_W = np.polynomial.legendre.leggauss(10)


def tissue_factor(d: NDArray, gradient_1_m: float, layer_depth_m: float, layer_ratio: float) -> NDArray:
    """``f(d) = exp(g d) (1 + (r - 1) H(d - d_l))`` (``K_s(d) = K_s f(d)``)."""
    d = np.asarray(d, float)
    return np.exp(gradient_1_m * d) * np.where(d >= layer_depth_m, layer_ratio, 1.0)


@lru_cache(maxsize=32)
def weighted_tables(n: int, length_m: float, step_m: float, gradient_1_m: float) -> tuple:
    """Tables (values, X-derivatives) of the ``exp(g (x - l))``-weighted integrals.

    Returns ``(B, dB, b0, db0, b1, db1, step)`` on the grid of
    :func:`~needle_id.model.tables.galerkin_tables`: ``B(Y) = int_{l-Y}^l e W_i W_j``,
    ``b0(Y) = int e W_j``, ``b1(Y) = int e x W_j`` with ``e = exp(g (x - l))``.
    """
    modes = mode_set(n, length_m)
    l = length_m
    nodes = max(int(np.ceil(l / step_m)), 8)
    Y = np.linspace(0.0, l, nodes + 1)
    lo, hi = l - Y[1:], l - Y[:-1]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = mid[:, None] + half[:, None] * _GL_X[None, :]
    w = half[:, None] * _GL_W[None, :] * np.exp(gradient_1_m * (x - l))
    W = modes.W(x)
    parts = (np.einsum("kq,kqi,kqj->kij", w, W, W), np.einsum("kq,kqj->kj", w, W),
             np.einsum("kq,kq,kqj->kj", w, x, W))
    B, b0, b1 = (np.concatenate([np.zeros((1,) + p.shape[1:]), np.cumsum(p, axis=0)]) for p in parts)
    xs = l - Y
    e = np.exp(-gradient_1_m * Y)
    Wb = modes.W(xs)
    dB = e[:, None, None] * np.einsum("ki,kj->kij", Wb, Wb)
    db0 = e[:, None] * Wb
    db1 = (e * xs)[:, None] * Wb
    return B, dB, b0, db0, b1, db1, float(Y[1] - Y[0])


@lru_cache(maxsize=8)
def deadband_nodes(sub: int = 24) -> tuple[NDArray, NDArray]:
    """Composite 2-point Gauss nodes and weights on [0, 1] (``sub`` sub-intervals)."""
    g = np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)])
    x = ((np.arange(sub)[:, None] + g[None, :]) / sub).ravel()
    return x, np.full(x.size, 0.5 / sub)


def pre_curvature_force(n: int, length_m: float, EI: float, kappa: float) -> tuple[NDArray, NDArray]:
    """Generalised force ``E I kappa W_i'(l)`` of a rest curvature, and the rest state ``K^-1`` of it."""
    modes = mode_set(n, length_m)
    f = EI * kappa * modes.dW(length_m)
    k = EI * (length_m / 4.0) * modes.wavenumber_1_m**4
    return f, f / k


def lag_event_times(time_s: NDArray, position_m: NDArray, rot_t: NDArray, delay_m: float,
                    span_m: float) -> tuple[NDArray, NDArray]:
    """Depths of the rotation commands and the first times the tip reaches the turn ends.

    A turn end never reached in the profile gives no event.
    """
    rot_d = np.interp(rot_t, time_s, position_m)
    ev = []
    for tr, dr in zip(rot_t, rot_d):
        for target in (dr + delay_m, dr + delay_m + span_m):
            j = np.searchsorted(time_s, tr, side="right")
            tt = np.concatenate([[tr], time_s[j:]])
            xx = np.concatenate([[dr], position_m[j:]])
            hit = np.flatnonzero(xx >= target)
            if target <= dr or hit.size == 0:
                continue
            k = int(hit[0])
            if k == 0:
                continue
            t_hit = tt[k - 1] + (target - xx[k - 1]) / (xx[k] - xx[k - 1]) * (tt[k] - tt[k - 1])
            ev.append(t_hit)
    return np.ascontiguousarray(rot_d, dtype=float), np.array(ev, dtype=float)


def base_angle_integrals(X: NDArray, length_m: float, gradient_1_m: float, layer_depth_m: float,
                         layer_ratio: float) -> tuple[NDArray, NDArray]:
    """``int f(d) (l - x) dx`` and ``int f(d) x (l - x) dx`` over the inserted part, per depth X."""
    X = np.asarray(X, float)
    xq, wq = np.polynomial.legendre.leggauss(40)
    out0, out1 = np.zeros(X.size), np.zeros(X.size)
    l = length_m
    for k, Xk in enumerate(X):
        if Xk <= 0:
            continue
        edges = [0.0, Xk]
        if 0.0 < layer_depth_m < Xk and layer_ratio != 1.0:
            edges = [0.0, layer_depth_m, Xk]
        for a, b in zip(edges[:-1], edges[1:]):
            d = 0.5 * (a + b) + 0.5 * (b - a) * xq
            w = 0.5 * (b - a) * wq * tissue_factor(d, gradient_1_m, layer_depth_m, layer_ratio)
            x = d + l - Xk
            out0[k] += np.sum(w * (l - x))
            out1[k] += np.sum(w * x * (l - x))
    return out0, out1


def stiffening_base_loads(X: NDArray, phi: NDArray, modes, path_depth: NDArray, path_value: NDArray,
                          Ks: float, b: float, theta: float, gradient_1_m: float, layer_depth_m: float,
                          layer_ratio: float, nodes: tuple[NDArray, NDArray]) -> tuple[NDArray, NDArray]:
    """Lateral force and moment about the clamp of the cubic spring term ``K_s b f(d) u^3`` per node.

    Returns ``(int K_s b f u^3 dx, int K_s b f x u^3 dx)`` over the inserted part (the load on the
    needle is minus these), with the kernel's nodes and the stored path (linear interpolation).
    """
    xq, wq = nodes
    l = modes.length_m
    F = np.zeros(X.size)
    M = np.zeros(X.size)
    pd, pv = path_depth, path_value
    if pd.size == 0 or pd[0] > 0:          # the kernel's path starts from 0 at the surface
        pd, pv = np.concatenate([[0.0], pd]), np.concatenate([[0.0], pv])
    for k, Xk in enumerate(X):
        if Xk <= 0:
            continue
        d = Xk * xq
        x = l - Xk + d
        w = modes.W(x) @ phi[k]
        ref = np.interp(d, pd, pv) + theta * (Xk - d)
        u = w - ref
        g = Ks * b * Xk * wq * tissue_factor(d, gradient_1_m, layer_depth_m, layer_ratio) * u**3
        F[k] = g.sum()
        M[k] = (g * x).sum()
    return F, M
