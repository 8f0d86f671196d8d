"""A fitted model of the needle's end: a blurred, possibly tapering (fading) tip.

Along the needle the darkness integrated across it, ``p(x)``, is modelled as

    p(x) = B + A * u_sigma(x),   u(x) = clip((e - x) / L, 0, 1)

the shaft at full contrast ``A`` over the background ``B``, fading linearly over
``L`` px to nothing at the **end** ``e`` (``L = 0``: a flat, sharp end), seen through
a Gaussian blur of width ``sigma``.  The blurred ramp has the closed form
``u_sigma = (psi(e - x) - psi(e - L - x)) / L`` with
``psi(z) = z Phi(z / sigma) + sigma phi(z / sigma)`` (``L -> 0``: ``Phi((e - x) / sigma)``).

The blur is not fitted along the needle (a short ramp and a blur look alike there,
which would bias ``e``): it is measured across the needle, where the shaft profile is
a box of the needle width seen through the same blur (:func:`cross_blur`).  ``e``
and ``L`` are found by a grid search (``A``, ``B`` solved linearly for each grid
point) refined by Gauss-Newton; the standard error of ``e`` comes from the
Jacobian, the residual scatter and the correlation of 0.5 px samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

__all__ = ["TAPER_EVIDENCE", "TipEnd", "fit_tip_end", "cross_blur", "ramp_profile"]

_SQ2PI = np.sqrt(2.0 * np.pi)
#: drop of the residual sum of squares (in noise variances) a fading end must bring over a sharp one
TAPER_EVIDENCE = 30.0
_TAPERS = np.array([0.0, 1.0, 2.0, 3.5, 5.0, 7.0, 10.0, 14.0, 19.0, 25.0, 32.0])


@dataclass(frozen=True)
class TipEnd:
    """Fitted end of the needle along its arc.

    Attributes
    ----------
    end : float
        End position ``e`` [px of arc, the profile's coordinate].
    sd : float
        Standard error of ``end`` [px] (statistical part: noise and fit).
    taper : float
        Length ``L`` over which the tip fades [px] (0: sharp end).
    contrast, offset : float
        ``A`` and ``B``.
    sigma : float
        Blur used [px].
    rms : float
        RMS residual of the fit.
    """

    end: float
    sd: float
    taper: float
    contrast: float
    offset: float
    sigma: float
    rms: float


def _psi(z: np.ndarray, sigma: float) -> np.ndarray:
    u = z / sigma
    return z * ndtr(u) + sigma * np.exp(-0.5 * u * u) / _SQ2PI


def ramp_profile(x: np.ndarray, end: np.ndarray | float, taper: np.ndarray | float, sigma: float) -> np.ndarray:
    """Blurred unit ramp ``u_sigma(x)`` (1 on the shaft, 0 beyond the end); broadcasts."""
    L = np.maximum(np.asarray(taper, float), 0.05 * sigma)
    z = np.asarray(end, float) - x
    return (_psi(z, sigma) - _psi(z - L, sigma)) / L


def _linear_ab(M: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares ``y ~ B + A * M`` along the last axis; returns A, B, SSE."""
    n = y.size
    sm, sy = M.sum(-1), y.sum()
    smm, smy = (M * M).sum(-1), (M * y).sum(-1)
    det = n * smm - sm * sm
    det = np.where(np.abs(det) > 1e-12, det, 1e-12)
    A = (n * smy - sm * sy) / det
    B = (sy - A * sm) / n
    sse = ((B[..., None] + A[..., None] * M - y) ** 2).sum(-1)
    return A, B, sse


def _gauss_newton(x: np.ndarray, p: np.ndarray, sigma: float, theta: np.ndarray, free_taper: bool,
                  e_lo: float, e_hi: float) -> tuple[np.ndarray, float, float]:
    """Refine ``(e, L, A, B)`` (``L`` held when not free); returns theta, SSE and the variance of ``e``."""
    cols = [0, 1, 2, 3] if free_taper else [0, 2, 3]
    J = np.zeros((x.size, 4))
    theta = theta.astype(float).copy()
    h = 0.05
    for _ in range(10):
        e, L, a, b = theta
        u = ramp_profile(x, e, L, sigma)
        r = p - (b + a * u)
        J[:, 0] = a * (ramp_profile(x, e + h, L, sigma) - ramp_profile(x, e - h, L, sigma)) / (2 * h)
        if free_taper:
            lo = max(L - h, 0.0)
            J[:, 1] = a * (ramp_profile(x, e, L + h, sigma) - ramp_profile(x, e, lo, sigma)) / (L + h - lo)
        J[:, 2], J[:, 3] = u, 1.0
        step, *_ = np.linalg.lstsq(J[:, cols], r, rcond=None)
        full = np.zeros(4)
        full[cols] = step
        full[:2] = np.clip(full[:2], -2.0, 2.0)
        theta = theta + full
        theta[1] = float(np.clip(theta[1], 0.0, _TAPERS[-1] + 8.0))
        theta[0] = float(np.clip(theta[0], e_lo - 2.0, e_hi + 2.0))
        if np.abs(full[:2]).max() < 0.01:
            break
    e, L, a, b = theta
    r = p - (b + a * ramp_profile(x, e, L, sigma))
    sse = float(r @ r)
    Jc = J[:, cols]
    try:
        var = float(np.linalg.inv(Jc.T @ Jc)[0, 0]) * sse / max(1, x.size - len(cols))
    except np.linalg.LinAlgError:
        var = float("inf")
    return theta, sse, max(var, 0.0)


def fit_tip_end(x: np.ndarray, p: np.ndarray, sigma: float, e_lo: float, e_hi: float,
                sample_px: float = 0.5) -> TipEnd:
    """Fit the blurred (possibly fading) end to the along-needle profile ``p(x)``.

    A sharp end (``L = 0``) is kept unless the fading end explains the profile clearly
    better (a drop of the residual sum of squares of more than :data:`TAPER_EVIDENCE`
    noise variances, counted per independent sample): a short ramp and a blur look
    alike, and a spurious ramp would push the end out.

    Parameters
    ----------
    x, p : ndarray
        Arc positions [px] (increasing towards the tip and beyond) and integrated darkness.
    sigma : float
        Blur [px] (from :func:`cross_blur`).
    e_lo, e_hi : float
        Range searched for the end.
    sample_px : float
        Spacing of the samples (their correlation enters the standard error).
    """
    sigma = float(np.clip(sigma, 0.4, 6.0))
    es = np.arange(e_lo, e_hi + 1e-9, 0.5)
    if es.size == 0:
        es = np.array([0.5 * (e_lo + e_hi)])
    M = ramp_profile(x[None, None, :], es[:, None, None], _TAPERS[None, :, None], sigma)
    A, B, sse = _linear_ab(M, p)
    sse = np.where(A > 0, sse, np.inf)
    i0 = int(np.argmin(sse[:, 0]))
    sharp, sse0, var0 = _gauss_newton(x, p, sigma, np.array([es[i0], 0.0, A[i0, 0], B[i0, 0]]), False, e_lo, e_hi)
    i, j = np.unravel_index(int(np.argmin(sse)), sse.shape)
    best, sse1, var1 = sharp, sse0, var0
    if j > 0:
        fade, sse_f, var_f = _gauss_newton(x, p, sigma, np.array([es[i], _TAPERS[j], A[i, j], B[i, j]]), True,
                                           e_lo, e_hi)
        corr = max(1.0, 1.0 / sample_px)  # samples closer than ~1 px are correlated (bilinear resampling)
        s2 = sse_f / max(1, x.size - 4)
        if fade[1] >= sigma and (sse0 - sse_f) / max(s2 * corr, 1e-12) > TAPER_EVIDENCE:
            best, sse1, var1 = fade, sse_f, var_f
    e, L, a, b = best
    sd = float(np.sqrt(var1 * max(1.0, 1.0 / sample_px)))
    return TipEnd(float(e), sd, float(L), float(a), float(b), sigma, float(np.sqrt(sse1 / max(1, x.size - 4))))


def cross_blur(offs: np.ndarray, profile: np.ndarray, width_px: float) -> float:
    """Blur [px] of the needle's side edges from a mean cross profile (darkness vs offset).

    The profile is modelled as a box of width ``w`` centred at ``c`` seen through a
    Gaussian of width ``sigma``: ``B + A (Phi((x - c + w/2) / sigma) - Phi((x - c - w/2) / sigma))``,
    fitted by a small grid search over ``(sigma, w)`` with ``c`` at the profile's centroid.
    """
    y = np.asarray(profile, float)
    pos = np.clip(y - np.median(y), 0.0, None)
    c = float((pos * offs).sum() / max(pos.sum(), 1e-9))
    sig = np.array([0.5, 0.7, 0.9, 1.1, 1.4, 1.7, 2.0, 2.5, 3.0, 3.7])
    ws = np.linspace(0.5 * width_px, 1.6 * width_px, 12)
    z = offs[None, None, :] - c
    M = ndtr((z + ws[None, :, None] / 2) / sig[:, None, None]) - ndtr((z - ws[None, :, None] / 2) / sig[:, None, None])
    A, B, sse = _linear_ab(M, y)
    sse = np.where(A > 0, sse, np.inf)
    i, _ = np.unravel_index(int(np.argmin(sse)), sse.shape)
    return float(sig[i])
