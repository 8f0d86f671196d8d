"""Intervals of the final fit that respect the repeat-to-repeat scatter.

Why not the Jacobian covariance
-------------------------------
The final fit matches simulated to *mean* measured deflection on a 1 mm depth
grid. Per-trial scatter (each insertion cuts its own path; the tissue varies
from trial to trial) shifts a whole repeat curve, so the residuals are
strongly correlated along depth: 100 points of one condition carry roughly as
much information as a handful. The Jacobian covariance ``s^2 (J^T J)^-1``
treats every point as independent and is far too narrow.

Method: trial-clustered sandwich with a t quantile
--------------------------------------------------
Linearised at the optimum ``theta`` (log parameters), the estimate responds to
the measured means as ``d theta = A^-1 J^T d y`` with ``A = J^T J``. The noise of
condition ``c``'s mean curve has covariance ``S_c / n_c``, ``S_c`` the sample
covariance of its ``n_c`` repeats (full depth x depth matrix, so any
correlation along depth is included). Hence

    V = A^-1 [ sum_c J_c^T S_c J_c / n_c ] A^-1,

the cluster-robust ("sandwich") covariance with trials as clusters; it is the
linearised version of a bootstrap over trials within conditions. Intervals are
``theta +- t_{0.975, nu_i} sqrt(V_ii)`` with ``nu_i`` the Welch-Satterthwaite
degrees of freedom of ``V_ii`` (at most ``sum_c (n_c - 1)``; conditions contribute
unequally), mapped back to natural units (asymmetric). Two additions:

* lack of fit: if the RMS of the mean-curve residuals exceeds what the repeats
  alone explain, ``V`` is scaled by that ratio of mean squares (never shrunk);
* upstream parameters (cutting K_I0, V_l, m): their fitted covariance ``Sigma``
  is propagated by the implicit-function theorem,
  ``V += G Sigma G^T`` with ``G = -A^-1 J^T J_phi``.

The analytic check (tests/test_uncertainty.py) is a linear model with
per-trial random offsets and slopes, where the exact coverage is known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import stats

__all__ = ["SandwichResult", "trial_sandwich", "propagate", "finite_jacobian", "t_interval", "satterthwaite_dof"]


@dataclass(frozen=True, eq=False)
class SandwichResult:
    """Covariance of the fitted (log) parameters from :func:`trial_sandwich`.

    Attributes
    ----------
    covariance : ndarray
        Trial-clustered covariance (after the lack-of-fit factor).
    df : int
        Degrees of freedom of the repeat scatter, ``sum_c (n_c - 1)``.
    df_eff : ndarray
        Welch-Satterthwaite degrees of freedom per parameter: the conditions
        contribute unequally, so the variance estimate has fewer effective
        degrees of freedom than ``df``; the t quantile uses these.
    lack_of_fit : float
        Factor (>= 1) applied for residuals larger than the repeat noise.
    naive_covariance : ndarray
        ``s^2 (J^T J)^-1`` with independent points, for comparison.
    """

    covariance: NDArray
    df: int
    df_eff: NDArray
    lack_of_fit: float
    naive_covariance: NDArray


def satterthwaite_dof(parts: Sequence[tuple[NDArray, int]], df: int) -> NDArray:
    """Welch-Satterthwaite degrees of freedom of a sum of per-condition variance terms.

    Parameters
    ----------
    parts : sequence of (ndarray, int)
        Per condition, its variance contribution to each parameter and its degrees of freedom.
    df : int
        The total degrees of freedom (the upper limit).

    Returns
    -------
    ndarray
        Per parameter ``(sum w)^2 / sum(w^2 / nu)``, clipped to ``[1, df]`` (1 where undefined).
    """
    w = np.array([q for q, _ in parts])
    nu = np.array([float(d) for _, d in parts])
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.sum(w, axis=0) ** 2 / np.sum(w**2 / nu[:, None], axis=0)
    return np.where(np.isfinite(out), np.clip(out, 1.0, float(df)), 1.0)


def trial_sandwich(jacobians: Sequence[NDArray], deviations: Sequence[NDArray],
                   residuals: Sequence[NDArray]) -> SandwichResult:
    """Trial-clustered sandwich covariance (module docstring).

    Parameters
    ----------
    jacobians : sequence of ndarray, each (L_c, p)
        d(simulated mean curve)/d(parameters) per condition.
    deviations : sequence of ndarray, each (n_c, L_c)
        Repeats minus their mean, per condition.
    residuals : sequence of ndarray, each (L_c,)
        Simulated minus measured mean curve at the optimum.
    """
    J = np.vstack(jacobians)
    p = J.shape[1]
    A_inv = np.linalg.pinv(J.T @ J)
    B = np.zeros((p, p))
    parts: list[tuple[NDArray, int]] = []
    df, noise_ms, n_pts = 0, 0.0, 0
    for Jc, D in zip(jacobians, deviations):
        n = D.shape[0]
        n_pts += Jc.shape[0]
        if n < 2:
            continue
        g = D @ Jc                                   # (n, p): J_c^T d_r for every repeat
        Bc = g.T @ g / (n - 1) / n
        B += Bc
        parts.append((np.diag(A_inv @ Bc @ A_inv), n - 1))
        df += n - 1
        noise_ms += float(np.sum(D**2)) / (n - 1) / n   # trace(S_c) / n_c
    r = np.concatenate([np.asarray(x, float) for x in residuals])
    rms2 = float(np.mean(r**2))
    lof = max(1.0, rms2 / (noise_ms / max(n_pts, 1))) if noise_ms > 0 else math.inf
    dof = max(r.size - p, 1)
    naive = A_inv * float(np.sum(r**2)) / dof
    V = A_inv @ B @ A_inv * (lof if math.isfinite(lof) else 1.0)
    df_eff = satterthwaite_dof(parts, df) if parts else np.full(p, float(max(dof, 1)))
    if df == 0:                                     # no repeats: nothing better than the naive estimate
        V = naive
    return SandwichResult(covariance=V, df=df, df_eff=df_eff, lack_of_fit=lof, naive_covariance=naive)


def propagate(jacobians: Sequence[NDArray], nuisance_jacobians: Sequence[NDArray],
              nuisance_covariance: NDArray) -> NDArray:
    """Covariance added to the fitted parameters by uncertain fixed (upstream) parameters.

    ``G Sigma G^T`` with ``G = -(J^T J)^-1 J^T J_phi`` (implicit-function theorem,
    linearised), where ``J_phi`` is d(simulated curves)/d(upstream parameters).
    """
    J = np.vstack(jacobians)
    Jp = np.vstack(nuisance_jacobians)
    G = -np.linalg.pinv(J.T @ J) @ J.T @ Jp
    S = np.asarray(nuisance_covariance, float)
    return G @ S @ G.T


def finite_jacobian(f: Callable[[NDArray], NDArray], x: NDArray, h: float | NDArray = 0.02) -> NDArray:
    """Central-difference Jacobian of ``f`` at ``x`` (``h`` per coordinate; 2 p calls)."""
    x = np.asarray(x, float)
    hh = np.broadcast_to(np.asarray(h, float), x.shape)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = hh[i]
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * hh[i]))
    return np.column_stack(cols)


def t_interval(center: float, sd: float, df: float, level: float = 0.95) -> tuple[float, float]:
    """``center -+ t_{(1+level)/2, df} sd`` (normal quantile when ``df`` is 0 or huge)."""
    q = stats.t.ppf(0.5 + level / 2, df) if 0 < df < 10_000 else stats.norm.ppf(0.5 + level / 2)
    return center - q * sd, center + q * sd
