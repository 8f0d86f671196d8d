"""A fitted model of the needle's end: a blurred, possibly tapering (fading) tip.

Along the needle the darkness on its axis, ``p(x)``, is modelled near the end as

    p(x) = B + A * u_sigma(x),   u(x) = clip((e - x) / L, 0, 1)

the shaft at full contrast ``A`` over the background ``B``, fading linearly over
``L`` px to nothing at the **end** ``e`` (``L = 0``: a flat, sharp end), seen through
a Gaussian blur of width ``sigma``.  The blurred ramp has the closed form
``u_sigma = (psi(e - x) - psi(e - L - x)) / L`` with
``psi(z) = z Phi(z / sigma) + sigma phi(z / sigma)`` (``L -> 0``: ``Phi((e - x) / sigma)``).

``A`` and ``B`` are measured on the profile (the shaft far behind, the background far
ahead) and held, and only a window around the fall is fitted (:func:`fit_end_local`):
a real bevel tip's darkness falls along a curve over 20-40 px, which one straight ramp
through the whole fall would not follow to its end.  The blur is not fitted along the
needle (a short ramp and a blur look alike there): it is measured across it, where the
shaft profile is a box of the needle width seen through the same blur (:func:`cross_blur`).
``e`` and ``L`` come from a grid search refined by Gauss-Newton; the standard error from the
Jacobian, the residual scatter and the correlation of samples closer than 1 px.  The
*visible* end, where a given fraction of the shaft's darkness is left, is ``e - fraction L``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

__all__ = ["TAPER_EVIDENCE", "BRIGHT_LIMIT", "RISE_LIMIT", "RING_SIDE", "TipEnd", "fit_end_local", "cross_blur",
           "ramp_profile"]

_SQ2PI = np.sqrt(2.0 * np.pi)
#: drop of the residual sum of squares (in noise variances) a fading end must bring over a sharp one
TAPER_EVIDENCE = 30.0
#: a fading tip holds no spot brighter than the background by more than this fraction of the shaft contrast
BRIGHT_LIMIT = 0.15
#: ... nor darkens again after a dip by more than this fraction (smoothed over 1.5 px)
RISE_LIMIT = 0.12
#: ... unless the dip is a glint on the needle and, where the darkness returns, what lies beside the
#: needle is less than this fraction of the return (:func:`_fade_is_needle`)
RING_SIDE = 0.5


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
    fraction: float = 0.0

    @property
    def visible(self) -> float:
        """The visible end ``e - fraction * L``: where ``fraction`` of the shaft's darkness is left."""
        return self.end - self.fraction * self.taper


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


def _ramp_and_derivs(x: np.ndarray, e: float, L: float, sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``u``, ``du/de`` and ``du/dL`` of the blurred ramp (analytic)."""
    z = e - x
    if L <= 0.05 * sigma:
        u = ndtr(z / sigma)
        du_de = np.exp(-0.5 * (z / sigma) ** 2) / (_SQ2PI * sigma)
        return u, du_de, -0.5 * du_de
    u = (_psi(z, sigma) - _psi(z - L, sigma)) / L
    phi_lo = ndtr((z - L) / sigma)
    du_de = (ndtr(z / sigma) - phi_lo) / L
    return u, du_de, (phi_lo - u) / L


_LOCAL_TAPERS = np.array([0.0, 1.0, 2.0, 3.0, 4.5, 6.0, 8.0, 10.0, 13.0, 16.0, 20.0, 25.0, 32.0, 40.0, 50.0, 64.0])


def _fit_e_l(x: np.ndarray, y: np.ndarray, sigma: float, e: float, L: float, free_taper: bool,
             e_lo: float, e_hi: float, fraction: float = 0.0) -> tuple[float, float, float, float]:
    """Gauss-Newton on ``y ~ u_sigma(x; e, L)`` (``L`` held when not free).

    Returns e, L, SSE and the variance of ``e - fraction * L``.
    """
    n_iter = 8
    for it in range(n_iter):
        u, du_de, du_dl = _ramp_and_derivs(x, e, L, sigma)
        r = y - u
        J = np.c_[du_de, du_dl] if free_taper else du_de[:, None]
        if it == n_iter - 1:
            break
        H = J.T @ J
        try:
            step = np.linalg.solve(H + 1e-9 * np.eye(H.shape[0]), J.T @ r)
        except np.linalg.LinAlgError:
            break
        de = float(np.clip(step[0], -1.0, 1.0))
        dl = float(np.clip(step[1], -2.0, 2.0)) if free_taper else 0.0
        e = float(np.clip(e + de, e_lo - 2.0, e_hi + 2.0))
        L = float(np.clip(L + dl, 0.0, _LOCAL_TAPERS[-1] + 16.0))
        if abs(de) < 0.005 and abs(dl) < 0.01:
            u, du_de, du_dl = _ramp_and_derivs(x, e, L, sigma)
            r = y - u
            J = np.c_[du_de, du_dl] if free_taper else du_de[:, None]
            break
    sse = float(r @ r)
    g = np.array([1.0, -fraction]) if free_taper else np.array([1.0])
    try:
        var = float(g @ np.linalg.inv(J.T @ J) @ g) * sse / max(1, x.size - J.shape[1])
    except np.linalg.LinAlgError:
        var = float("inf")
    return e, L, sse, max(var, 0.0)


def fit_end_local(x: np.ndarray, p: np.ndarray, level: float, zero: float, sigma: float, e_lo: float,
                  e_hi: float, sample_px: float = 1.0, fraction: float = 0.0) -> TipEnd:
    """Fit the blurred, possibly fading end near the fall, with the shaft contrast held.

    ``p(x) = zero + (level - zero) u_sigma(x; e, L)``: the shaft darkness ``level`` and the
    level ahead ``zero`` come from the profile itself (far behind and ahead of the end), so
    only the end ``e`` and the fade length ``L`` are fitted, over a window around the fall
    (a tip whose darkness falls along a curve over 30 px or more is matched where it ends,
    not by one straight ramp through the whole fall).  Grid search over ``(e, L)``, then
    Gauss-Newton.  The sharp end (``L = 0``) is kept unless the fade lowers the residual sum
    of squares by more than :data:`TAPER_EVIDENCE` residual variances (counted per independent
    sample): noise alone must not grow a fade.

    Parameters
    ----------
    x, p : ndarray
        Arc positions [px] and darkness along the needle (the window to fit).
    level, zero : float
        Shaft darkness and darkness ahead of the needle.
    sigma : float
        Blur [px] (:func:`cross_blur`).
    e_lo, e_hi : float
        Range searched for the end.
    sample_px : float
        Spacing of the samples (samples closer than ~1 px are correlated).
    fraction : float
        The visible end is reported where this fraction of the shaft darkness is left,
        ``TipEnd.visible = e - fraction * L``; ``TipEnd.sd`` is its standard error.

    Returns
    -------
    TipEnd
        ``contrast = level - zero``, ``offset = zero``.
    """
    sigma = float(np.clip(sigma, 0.4, 6.0))
    A = float(level - zero)
    if not A > 0:
        return TipEnd(float("nan"), float("nan"), 0.0, A, float(zero), sigma, float("nan"), fraction)
    y = (np.asarray(p, float) - zero) / A
    # sharp end: a 0.5 px grid (Gauss-Newton refines); fading end: a 1 px x taper grid
    es = np.arange(e_lo, e_hi + 1e-9, 0.5)
    if es.size == 0:
        es = np.array([0.5 * (e_lo + e_hi)])
    sse_s = ((ndtr((es[:, None] - x[None, :]) / sigma) - y) ** 2).sum(-1)
    i0 = int(np.argmin(sse_s))
    e0, _, sse0, var0 = _fit_e_l(x, y, sigma, float(es[i0]), 0.0, False, e_lo, e_hi)
    ef_grid = es[::2]
    M = ramp_profile(x[None, None, :], ef_grid[:, None, None], _LOCAL_TAPERS[None, 1:, None], sigma)
    sse = ((M - y) ** 2).sum(-1)
    i, j = np.unravel_index(int(np.argmin(sse)), sse.shape)
    corr = max(1.0, 1.0 / sample_px)
    e, L, sse1, var1 = e0, 0.0, sse0, var0
    if _LOCAL_TAPERS[j + 1] >= 0.5 * sigma and sse[i, j] < sse0:
        ef, lf, ssef, varf = _fit_e_l(x, y, sigma, float(ef_grid[i]), float(_LOCAL_TAPERS[j + 1]), True, e_lo,
                                      e_hi, fraction)
        s2 = ssef / max(1, x.size - 2)
        if lf >= 0.5 * sigma and (sse0 - ssef) / max(s2 * corr, 1e-12) > TAPER_EVIDENCE:
            e, L, sse1, var1 = ef, lf, ssef, varf
    sd = float(np.sqrt(var1 * corr))
    return TipEnd(float(e), sd, float(L), A, float(zero), sigma, float(np.sqrt(sse1 / max(1, x.size - 2))) * A,
                  fraction)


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


def _fade_is_needle(prof: np.ndarray, side: np.ndarray, dark: np.ndarray, offs: np.ndarray,
                    lat: np.ndarray, width: float, contrast: float, axis_contrast: float) -> bool:
    """Whether a fade with a bright spot or a renewed darkening is still the needle (not a bubble ring).

    ``prof`` / ``side``: integrated darkness on / beside the needle over the fade rows (relative to
    the level ahead); ``dark``: the band's darkness there (rows x ``offs``); ``lat``: the local axis
    per row; ``contrast`` / ``axis_contrast``: the shaft's integrated / on-axis darkness.  A fade
    whose integrated darkness stays above ``-BRIGHT_LIMIT`` and rises again by less than
    ``RISE_LIMIT`` of ``contrast`` is needle-like.  Otherwise it is accepted only as a **glint** --
    a spot on the needle (within half its width of the axis) brighter than the background by more
    than ``BRIGHT_LIMIT`` of the shaft's darkness on the axis, a specular reflection on the polished
    bevel face -- with the darkness from the spot on staying within the needle's width (beside it
    less than ``RING_SIDE`` of the darkness that returns, or of ``BRIGHT_LIMIT`` x ``contrast`` for a
    spot at the very end): the needle's own point continues past the highlight, whereas a bubble's
    bright centre is held by a ring whose arc runs on beside the needle.
    """
    if prof.size < 3:       # too short to smooth or to place a glint: the plain checks
        return (float(prof.min()) > -BRIGHT_LIMIT * contrast
                and float(np.max(prof - np.minimum.accumulate(prof))) < RISE_LIMIT * contrast)
    box = np.ones(3) / 3.0
    pf = np.convolve(prof, box, mode="valid")
    rise = pf - np.minimum.accumulate(pf)
    k = int(np.argmax(rise))
    redark = rise[k] >= RISE_LIMIT * contrast
    bright = float(np.min(prof)) <= -BRIGHT_LIMIT * contrast
    if not (redark or bright):
        return True
    kb = int(np.argmin(pf))  # the brightest part (smoothed index: rows kb..kb+2)
    k_end = max(k if redark else 0, kb) + 3
    near = np.abs(offs[None, :] - lat[:k_end, None]) <= 0.5 * width
    glint = float(np.max(np.where(near, -dark[:k_end], -np.inf))) > BRIGHT_LIMIT * axis_contrast
    sf = np.convolve(side, box, mode="valid")
    ring = float(sf[k]) >= RING_SIDE * float(rise[k]) if redark else False
    if bright:
        ring |= float(np.max(sf[kb:])) >= RING_SIDE * max(float(rise[k]), BRIGHT_LIMIT * contrast)
    return glint and not ring


def _half_crossing(profile: np.ndarray, half_level: float, start: int, step: float,
                   subpixel: bool = False) -> float:
    """First index after ``start`` from which ``profile`` stays below ``half_level`` for >= 3 px."""
    below = profile < half_level
    run = max(2, int(3.0 / step))
    n = profile.size
    k_tip = n - 1
    if n - run + 1 > start:
        # windows of ``run`` samples all below: a running count from a cumulative sum
        cs = np.concatenate(([0], np.cumsum(below[start:], dtype=np.int64)))
        hit = np.nonzero(cs[run:] - cs[:-run] == run)[0]
        if hit.size:
            k_tip = start + int(hit[0])
    if not subpixel:
        return float(k_tip)
    if k_tip > 0:
        p0, p1 = profile[k_tip - 1], profile[k_tip]
        frac = (p0 - half_level) / (p0 - p1) if p0 != p1 else 0.0
        return (k_tip - 1) + float(np.clip(frac, 0.0, 1.0))
    return float(k_tip)
