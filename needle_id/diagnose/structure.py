"""Residual structure, as identification toolboxes report it (cf. MATLAB ``resid``).

Autocorrelation of the residuals over depth, with the whiteness band
``+-z/sqrt(N)``, and cross-correlation with the inputs: depth, the bevel
orientation sign (flips at every rotation event) and, across conditions, the
insertion velocity.  A systematic misfit shows as autocorrelation far outside
the band; what it follows shows as a large cross-correlation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from .table import bevel_sign

__all__ = ["autocorrelation", "cross_correlation", "ResidualStructure", "residual_structure",
           "effective_sample_size"]


def autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised autocorrelation of ``x`` (mean removed) at lags 0..max_lag."""
    x = np.asarray(x, float) - np.mean(x)
    n = x.size
    den = float(x @ x)
    if n < 2 or den == 0:
        return np.r_[1.0, np.zeros(max_lag)]
    return np.array([float(x[: n - k] @ x[k:]) / den if k < n else 0.0 for k in range(max_lag + 1)])


def cross_correlation(x: np.ndarray, u: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised cross-correlation of residual ``x`` with input ``u`` at lags -max_lag..max_lag.

    Positive lag k correlates ``x[i + k]`` with ``u[i]`` (the residual following the input).
    Zero when either series is constant.
    """
    x = np.asarray(x, float) - np.mean(x)
    u = np.asarray(u, float) - np.mean(u)
    n = x.size
    den = float(np.sqrt((x @ x) * (u @ u)))
    out = np.zeros(2 * max_lag + 1)
    if den == 0:
        return out
    for j, k in enumerate(range(-max_lag, max_lag + 1)):
        if abs(k) >= n:
            continue
        out[j] = float(x[k:] @ u[: n - k]) / den if k >= 0 else float(x[: n + k] @ u[-k:]) / den
    return out


def effective_sample_size(x: np.ndarray) -> float:
    """AR(1) effective number of independent residuals, ``n (1 - rho1) / (1 + rho1)`` (>= 2)."""
    x = np.asarray(x, float)
    if x.size < 3:
        return float(x.size)
    r1 = float(np.clip(autocorrelation(x, 1)[1], -0.99, 0.99))
    return float(max(2.0, x.size * (1 - r1) / (1 + r1)))


@dataclass(frozen=True, eq=False)
class ResidualStructure:
    """Whiteness and input correlation of one residual set.

    Attributes
    ----------
    acf : DataFrame
        ``lag_m, acf, band`` pooled over conditions (n-weighted mean of the per-condition ACF).
    white : bool
        True when at most 5 % of lags 1..max_lag lie outside the 99 % band (MATLAB's test).
    fraction_outside : float
    ccf : DataFrame
        ``input, lag_m, ccf, band`` for the inputs depth and bevel sign.
    ccf_peak : dict
        Largest |ccf| per input, with the lag [m] where it occurs.
    velocity_correlation : dict
        Pearson r and p of the per-condition bias against velocity.
    """

    acf: pd.DataFrame
    white: bool
    fraction_outside: float
    ccf: pd.DataFrame
    ccf_peak: dict
    velocity_correlation: dict


def residual_structure(table: pd.DataFrame, max_lag: int = 25, role: str | None = None) -> ResidualStructure:
    """Autocorrelation and cross-correlation of the mean-curve residuals of ``table``.

    Lags are in grid points; ``lag_m`` converts with the median depth step.
    """
    df = table[table["repeat"] == -1] if (table["repeat"] == -1).any() else table
    if role is not None:
        df = df[df["role"] == role]
    groups = [g.sort_values("depth_m") for _, g in df.groupby("condition", sort=False)]
    groups = [g for g in groups if len(g) > max_lag + 2] or groups
    step = float(np.median(np.concatenate([np.diff(g["depth_m"].to_numpy()) for g in groups if len(g) > 1]
                                          or [np.array([1e-3])])))
    n_tot = sum(len(g) for g in groups)
    L = int(min(max_lag, max(1, min(len(g) for g in groups) - 2))) if groups else 1
    acf = sum(len(g) * autocorrelation(g["residual_m"].to_numpy(), L) for g in groups) / max(n_tot, 1)
    band = stats.norm.ppf(0.995) / np.sqrt(max(n_tot, 1))   # 99 % band of the pooled ACF
    frac = float(np.mean(np.abs(acf[1:]) > band)) if L >= 1 else 0.0
    rows, peak = [], {}
    for name in ("depth", "bevel_sign"):
        cc = np.zeros(2 * L + 1)
        w_tot = 0
        for g in groups:
            d = g["depth_m"].to_numpy()
            u = d if name == "depth" else bevel_sign(d, g["rotation_depths_m"].iloc[0])
            if np.ptp(u) == 0:
                continue
            cc += len(g) * cross_correlation(g["residual_m"].to_numpy(), u, L)
            w_tot += len(g)
        cc = cc / w_tot if w_tot else cc
        lags = np.arange(-L, L + 1)
        bd = stats.norm.ppf(0.995) / np.sqrt(max(w_tot, 1))
        rows += [dict(input=name, lag_m=step * k, ccf=c, band=bd) for k, c in zip(lags, cc)]
        j = int(np.argmax(np.abs(cc)))
        peak[name] = dict(ccf=float(cc[j]), lag_m=float(step * lags[j]), band=float(bd), n=int(w_tot),
                          significant=bool(w_tot and abs(cc[j]) > bd))
    bias = df.groupby("condition")["residual_m"].mean()
    vel = df.groupby("condition")["velocity_m_s"].first()
    if bias.size >= 3 and np.ptp(vel.to_numpy()) > 0:
        r, p = stats.pearsonr(vel.to_numpy(), bias.to_numpy())
        vc = dict(r=float(r), p=float(p), n_conditions=int(bias.size))
    else:
        vc = dict(r=float("nan"), p=float("nan"), n_conditions=int(bias.size))
    acf_df = pd.DataFrame(dict(lag_m=step * np.arange(L + 1), acf=acf, band=band))
    return ResidualStructure(acf=acf_df, white=bool(frac <= 0.05), fraction_outside=frac,
                             ccf=pd.DataFrame(rows), ccf_peak=peak, velocity_correlation=vc)
