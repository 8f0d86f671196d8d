"""Needle centreline in canonical coordinates: detection, tracing and curve fit.

Canonical coordinates (of the working image) put the insertion axis along the
rows: ``s`` (row, increasing with depth) and ``c`` (column, lateral).  The
centreline is a polynomial ``c(s)`` between the entry row ``s0`` and the tip row
``s1``.  Beyond the tip the prediction continues along the tip tangent.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Centerline", "fit_centerline", "detect_initial", "trace_band", "tip_from_profile"]


@dataclass(frozen=True)
class Centerline:
    """Polynomial centreline ``c(s)`` valid on ``[s0, s1]`` (canonical working pixels).

    Attributes
    ----------
    coeffs : ndarray
        ``numpy.polyval`` coefficients of ``c(s)`` (highest power first).
    s0, s1 : float
        Entry-side end and tip-side end of the traced needle.
    rms_px : float
        RMS residual of the fit.
    """

    coeffs: np.ndarray
    s0: float
    s1: float
    rms_px: float = 0.0

    def __post_init__(self) -> None:
        # the derivative and the end slopes, once (the curve is evaluated many times per frame)
        d = np.polyder(self.coeffs) if len(self.coeffs) > 1 else np.zeros(1)
        object.__setattr__(self, "_deriv", d)
        object.__setattr__(self, "_slope_ends", (float(np.polyval(d, self.s0)), float(np.polyval(d, self.s1))))

    def __call__(self, s: np.ndarray | float) -> np.ndarray:
        """Lateral position at ``s``; linear continuation of the tip tangent beyond ``s1``."""
        s = np.asarray(s, dtype=np.float64)
        c = np.polyval(self.coeffs, np.clip(s, self.s0, self.s1))
        slope_start, slope_end = self._slope_ends
        return c + (np.maximum(s - self.s1, 0.0) * slope_end + np.minimum(s - self.s0, 0.0) * slope_start)

    def slope(self, s: np.ndarray | float) -> np.ndarray:
        """``dc/ds`` (clamped to the tip slope beyond ``s1``)."""
        s = np.clip(np.asarray(s, dtype=np.float64), self.s0, self.s1)
        return np.polyval(self._deriv, s)

    def scaled(self, f: float) -> "Centerline":
        """The same curve in coordinates multiplied by ``f``."""
        n = len(self.coeffs) - 1
        coeffs = np.array([a * f ** (1 - (n - i)) for i, a in enumerate(self.coeffs)])
        return Centerline(coeffs, self.s0 * f, self.s1 * f, self.rms_px * f)


def _shift(p: np.ndarray, sm: float) -> np.ndarray:
    """Coefficients of ``q(s) = p(s - sm)`` (Horner's scheme on coefficient arrays)."""
    q = np.array([float(p[0])])
    for a in p[1:]:
        q = np.convolve(q, [1.0, -sm])
        q[-1] += a
    return q


def _degree_for(length: float) -> int:
    return 1 if length < 25 else (2 if length < 80 else 3)


def fit_centerline(s: np.ndarray, c: np.ndarray, w: np.ndarray | None = None,
                   degree: int | None = None, n_iter: int = 2) -> Centerline:
    """Weighted, outlier-resistant polynomial fit ``c(s)``.

    Parameters
    ----------
    s, c : ndarray
        Sample rows and lateral positions.
    w : ndarray, optional
        Weights (e.g. the line response).
    degree : int, optional
        Polynomial degree; default 1, 2 or 3 by traced length.
    n_iter : int
        Reweighting passes rejecting samples off by more than 3 robust sigmas.
    """
    s = np.asarray(s, float)
    c = np.asarray(c, float)
    w = np.ones_like(s) if w is None else np.asarray(w, float)
    length = float(s.max() - s.min()) if s.size else 0.0
    deg = _degree_for(length) if degree is None else degree
    deg = max(0, min(deg, s.size - 1))
    # centre s for conditioning, then convert back
    sm = float(s.mean())
    keep = np.ones(s.size, bool)
    p = np.zeros(deg + 1)
    for _ in range(n_iter + 1):
        p = np.polyfit(s[keep] - sm, c[keep], deg, w=np.sqrt(w[keep]))
        res = c - np.polyval(p, s - sm)
        sig = 1.4826 * np.median(np.abs(res[keep])) + 0.3
        new = np.abs(res) < 3.0 * sig
        if new.sum() <= deg + 1 or np.array_equal(new, keep):
            break
        keep = new
    # shift polynomial from (s - sm) to s
    coeffs = _shift(p, sm) if deg > 0 else np.atleast_1d(np.asarray(p, float))
    if coeffs.size < deg + 1:
        coeffs = np.concatenate([np.zeros(deg + 1 - coeffs.size), coeffs])
    rms = float(np.sqrt(np.mean(res[keep] ** 2))) if keep.any() else 0.0
    return Centerline(coeffs, float(s[keep].min()), float(s[keep].max()), rms)


def detect_initial(resp: np.ndarray, thr: float, min_length: float,
                   max_entry_row: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """Find the needle without a prior: the strongest elongated component from the entry side.

    Parameters
    ----------
    resp : ndarray
        Line response (canonical orientation).
    thr : float
        Response threshold.
    min_length : float
        Minimum extent along ``s`` [px].
    max_entry_row : float
        The component must start at a row ``<= max_entry_row`` (the needle comes
        in from the top of the canonical image).

    Returns
    -------
    (s, c, w, score) or None
        Per-row centroids of the chosen component, their weights and the
        component's score (summed response x extent / area).
    """
    mask = (resp > thr).astype(np.uint8)
    mask = cv2.dilate(mask, np.ones((5, 3), np.uint8))  # bridge small gaps along the needle
    # keep structures running along the axis (drops edges across it, e.g. a box or a bar)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((7, 1), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    best, best_score = -1, 0.0
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if h < min_length or y > max_entry_row or w > 0.6 * h + 10:
            continue
        score = float(resp[labels == k].sum()) * h / max(area, 1)
        if score > best_score:
            best, best_score = k, score
    if best < 0:
        return None
    sel = (labels == best) & (resp > thr)
    rows, cols = np.nonzero(sel)
    wts = resp[rows, cols].astype(np.float64)
    n_rows = resp.shape[0]
    sw = np.bincount(rows, wts, n_rows)
    sc = np.bincount(rows, wts * cols, n_rows)
    have = sw > 0
    s = np.nonzero(have)[0].astype(float)
    return s, sc[have] / sw[have], sw[have], best_score


def trace_band(resp: np.ndarray, line: Centerline, s_start: int, s_end: int,
               half_width: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample the response in a band around the predicted centreline, row by row.

    Returns
    -------
    s : ndarray
        Rows ``s_start .. s_end - 1``.
    peak : ndarray
        Peak response per row within the band.
    c : ndarray
        Sub-pixel lateral position per row (weighted centroid of 3 px around the peak).
    """
    h, w = resp.shape
    s_start, s_end = max(0, int(s_start)), min(h, int(s_end))
    s = np.arange(s_start, s_end)
    if s.size == 0:
        return s.astype(float), np.zeros(0), np.zeros(0)
    hw = np.broadcast_to(np.asarray(half_width, float), s.shape)
    wmax = int(np.ceil(hw.max()))
    offs = np.arange(-wmax, wmax + 1)
    centre = np.rint(line(s.astype(float))).astype(int)
    cols = centre[:, None] + offs[None, :]
    valid = (cols >= 0) & (cols < w) & (np.abs(offs)[None, :] <= hw[:, None])
    band = np.where(valid, resp[s[:, None], np.clip(cols, 0, w - 1)], 0.0)
    j = np.argmax(band, axis=1)
    peak = band[np.arange(s.size), j]
    jj = np.clip(j[:, None] + np.array([-1, 0, 1])[None, :], 0, band.shape[1] - 1)
    vals = band[np.arange(s.size)[:, None], jj]
    wsum = vals.sum(axis=1) + 1e-12
    c = (cols[np.arange(s.size)[:, None], jj] * vals).sum(axis=1) / wsum
    return s.astype(float), peak, c


def tip_from_profile(valid: np.ndarray, max_gap: int, start: int = 0) -> int:
    """Index of the last valid sample before the first gap longer than ``max_gap``.

    Returns ``-1`` when no sample at or after ``start`` is valid.
    """
    idx = np.nonzero(valid[start:])[0] + start
    if idx.size == 0:
        return -1
    gaps = np.nonzero(np.diff(idx) > max_gap + 1)[0]
    return int(idx[gaps[0]]) if gaps.size else int(idx[-1])
