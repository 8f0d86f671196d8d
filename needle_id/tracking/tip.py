"""Sub-pixel tip localisation on the full-resolution frame.

Around the coarse tip, a band following the centreline is resampled (bilinear,
``cv2.remap``) from the full-resolution frame: one row per 0.5 px of arc length,
columns every 0.5 px across.  Each row's local background is taken from the
band's outer columns on *either side separately* (a lateral brightness gradient
does not shift the needle), so no full-resolution background image is needed.

Where a needle-free view of the same scene exists (``reference``: the leading frames of a
video, or the first needle frame beyond its tip for an image sequence), the band is read on
the frame relative to it, so static scenery behind a faint tip (a dark target, grid lines, an
old track) cancels and a glint stands out as brighter than the background.

Across the needle, every row behind the tip is a *station*: its two needle edges
are located where the darkness crosses half of the row's depth (each side
against its own background), and the station centre is their midpoint.  A
contrast-weighted, outlier-resistant low-order polynomial of the station centres
against arc length is extrapolated to the tip -- the lateral tip position then
rests on tens of stations instead of the few rows nearest the (blurred) end.

Along the needle, the darkness integrated across the measured width gives the shaft
contrast, the noise (quality) and the half-level point; the end itself is read on the
*local axis* (a strip of +-``CENTRE_HALF_PX`` on the station line, moved row by row up to
``POINT_HALF_PX`` off it where clearly darker: a bevel's point lies at one edge of the shaft):
its darkness profile is fitted near
the fall by a blurred, possibly fading end with the shaft level held
(:func:`~needle_id.tracking.tipmodel.fit_end_local`), and the tip reported where
``FADE_FRACTION`` of the shaft's darkness is left (the visible end of a fading bevel tip;
the end itself for a sharp one).  A fade that is not needle-like (darkness beside the
needle, a bright spot, darkening again: a bubble ring touching the tip) is refused and the
half-level point on the axis is reported, without a standard error -- unless the bright spot
is a glint on the bevel and the darkness around it stays within the needle's width
(:func:`~needle_id.tracking.tipmodel._fade_is_needle`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from .tipmodel import (BRIGHT_LIMIT, RING_SIDE, RISE_LIMIT, _fade_is_needle, _half_crossing, cross_blur,
                       fit_end_local)

__all__ = ["TipEstimate", "refine_tip", "BRIGHT_LIMIT", "RISE_LIMIT", "RING_SIDE", "FADE_FRACTION", "FRACTION_SD", "CENTRE_HALF_PX",
           "POINT_HALF_PX"]

#: the reported tip of a fading end is where this fraction of the shaft's darkness on the axis is
#: left, ``e - FADE_FRACTION * L`` of the fitted ramp (the end an observer sees).  Chosen on the
#: labelled real frames of DC_0 alvo1/alvo3, DC_25, DC_90 and the video's advance; checked on the
#: held-out DC_0 alvo2/alvo4, DC_50 and the video's retraction (docs/tracking.md); 0 would report ``e``
FADE_FRACTION = 0.15
#: scatter (standard deviation) of the fraction of the shaft's darkness left where the end of a fade
#: is seen: 0.11 on the labels FADE_FRACTION was chosen on; enters ``TipEstimate.sd`` as
#: ``FRACTION_SD * L`` beside the fit's statistical error (which alone covered 25-31 % of the
#: labels at 1.96 sd; with this term 84 % of the tuned-on and 96 % of the held-out ones, 89 % of all)
FRACTION_SD = 0.11
#: the along-needle profile is the mean darkness of a strip this far either side of its centre [px]
CENTRE_HALF_PX = 1.0
#: ... and its centre may move up to this far off the axis, row by row, to the darkest strip of that
#: width (a bevel's point lies at one edge of the shaft, or a glint covers the axis; 0: on the axis)
POINT_HALF_PX = 1.5
#: ... where it is darker than the on-axis strip by more than this many pixel noise levels (1-3 gave
#: the same label errors within 0.03 px; the larger keeps the maximum of noisy strips off clean ends)
POINT_NOISE_K = 3.0


@dataclass(frozen=True)
class TipEstimate:
    """Refined tip and the contrast measures behind its quality.

    Attributes
    ----------
    s, c : float
        Tip in canonical full-resolution coordinates.
    contrast : float
        Shaft darkness integrated across the needle (grey levels x px).
    noise : float
        Noise of the same quantity estimated from the background columns.
    shaft_s, shaft_c : ndarray
        Refined centreline samples behind the tip (canonical full resolution).
    width : float
        Needle width measured from the edges of the stations [px] (NaN if unknown).
    overrun : bool
        The coarse tip had run on beyond the needle's end (the end was searched within
        the assumed shaft); the refined tip may then lie far behind the coarse one.
    sd : float
        Standard error of the tip along the needle [px]: the end model's statistical error and,
        for a fading end, ``FRACTION_SD * taper`` (where along the fade the end is seen); NaN
        where the end model was refused.
    taper, blur : float
        Fitted length over which the tip fades and the blur measured across the shaft [px].
    band_half : float
        Half width of the cross band the stations were read on [px].
    """

    s: float
    c: float
    contrast: float
    noise: float
    shaft_s: np.ndarray
    shaft_c: np.ndarray
    width: float = float("nan")
    overrun: bool = False
    sd: float = float("nan")
    taper: float = 0.0
    blur: float = float("nan")
    band_half: float = float("nan")

    @property
    def snr(self) -> float:
        """Contrast-to-noise ratio of the shaft near the tip."""
        return self.contrast / max(self.noise, 1e-6)


def _med(a: np.ndarray) -> float:
    """Median of a small 1-D array (``np.median`` without its overhead; NaN when empty)."""
    a = np.asarray(a, float).ravel()
    n = a.size
    if n == 0:
        return float("nan")
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    q = np.partition(a, (k - 1, k))
    return 0.5 * float(q[k - 1] + q[k])


def _row_median(a: np.ndarray) -> np.ndarray:
    """Median of each row (three columns: sum minus extremes, no sort)."""
    if a.shape[1] == 3:
        return a.sum(axis=1) - a.max(axis=1) - a.min(axis=1)
    return np.median(a, axis=1)


def _band(image: np.ndarray, to_image: Callable, s: np.ndarray, c: np.ndarray, ns: np.ndarray,
          nc: np.ndarray, offs: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    S = s[:, None] + ns[:, None] * offs[None, :]
    C = c[:, None] + nc[:, None] * offs[None, :]
    X, Y = to_image(S, C)
    # only the band's bounding box is converted to float (a 1080p frame would cost more than the band)
    h, w = image.shape[:2]
    x0 = int(np.clip(np.floor(np.min(X)) - 2, 0, w - 1))
    x1 = int(np.clip(np.ceil(np.max(X)) + 3, x0 + 1, w))
    y0 = int(np.clip(np.floor(np.min(Y)) - 2, 0, h - 1))
    y1 = int(np.clip(np.ceil(np.max(Y)) + 3, y0 + 1, h))
    crop = np.asarray(image[y0:y1, x0:x1], np.float32)
    if reference is not None:
        # the frame relative to the needle-free scene (a ratio: the scene's texture cancels under
        # a lighting change too), times the scene's mean so grey levels keep their scale
        ref = reference[y0:y1, x0:x1]
        crop = crop * (np.float32(ref.mean()) / np.maximum(ref, np.float32(1.0)))
    return cv2.remap(crop, np.asarray(X - x0, np.float32), np.asarray(Y - y0, np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def _edges(dark_l: np.ndarray, dark_r: np.ndarray, offs: np.ndarray, core: slice
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-depth edge crossings of every row (left against left background, right against right).

    Returns left edge, right edge (in ``offs`` units) and the row depth (min of both sides).
    """
    n, m = dark_l.shape
    rows = np.arange(n)
    jc = np.arange(m)
    # the needle core: deepest point of the row inside the central window
    sub = dark_l[:, core] + dark_r[:, core]
    jmax = core.start + np.argmax(sub, axis=1)
    depth_l = dark_l[rows, jmax]
    depth_r = dark_r[rows, jmax]
    hl, hr = 0.5 * depth_l, 0.5 * depth_r
    # left edge: last column left of the core still below half depth, crossing to the next one
    above_l = (dark_l >= hl[:, None]) | (jc[None, :] > jmax[:, None])
    jl = np.argmax(above_l, axis=1)  # first column at/above half depth from the left
    jl = np.clip(jl, 1, m - 1)
    a0, a1 = dark_l[rows, jl - 1], dark_l[rows, jl]
    fl = np.clip((hl - a0) / np.where(a1 != a0, a1 - a0, 1.0), 0.0, 1.0)
    xl = np.interp(jl - 1 + fl, jc, offs)
    above_r = (dark_r >= hr[:, None]) | (jc[None, :] < jmax[:, None])
    jr = m - 1 - np.argmax(above_r[:, ::-1], axis=1)  # last column at/above half depth
    jr = np.clip(jr, 0, m - 2)
    b0, b1 = dark_r[rows, jr], dark_r[rows, jr + 1]
    fr = np.clip((b0 - hr) / np.where(b0 != b1, b0 - b1, 1.0), 0.0, 1.0)
    xr = np.interp(jr + fr, jc, offs)
    return xl, xr, np.minimum(depth_l, depth_r)


def _stations(img: np.ndarray, to_image: Callable, s: np.ndarray, c: np.ndarray, ns: np.ndarray,
              nc: np.ndarray, half: float, width_px: float, n_back: int, step: float,
              s_min: float | None, lstep: float = 0.5, reference: np.ndarray | None = None):
    """Cross profiles of every band row: edges, centre, depth; median width behind the tip."""
    offs = np.arange(-half, half + 1e-9, lstep)
    band = _band(img, to_image, s, c, ns, nc, offs, reference)
    n_out = max(2, int(round(1.5 / lstep)))
    bg_l = _row_median(band[:, :n_out])
    bg_r = _row_median(band[:, -n_out:])
    m = offs.size
    core = slice(n_out + 1, m - n_out - 1)
    xl, xr, depth = _edges(bg_l[:, None] - band, bg_r[:, None] - band, offs, core)
    centre, wid = 0.5 * (xl + xr), xr - xl
    shaft_depth = _med(depth[: max(4, n_back - int(2 * width_px / step))])
    ok = (depth > 0.5 * shaft_depth) & (wid > 0.3 * width_px) & (wid < 2 * half - 2.0) \
        & (xl > offs[0] + 1.0) & (xr < offs[-1] - 1.0)
    if s_min is not None:
        ok &= s > s_min + 2.0 * width_px
    w_meas = _med(wid[:n_back][ok[:n_back]]) if ok[:n_back].sum() >= 5 else float("nan")
    return offs, band, bg_l, bg_r, n_out, centre, wid, depth, ok, w_meas


def _robust_polyfit(x: np.ndarray, y: np.ndarray, w: np.ndarray, deg: int, n_iter: int = 3) -> np.ndarray:
    keep = w > 0
    p = np.zeros(deg + 1)
    for _ in range(n_iter + 1):
        if keep.sum() <= deg + 1:
            break
        p = np.polyfit(x[keep], y[keep], deg, w=np.sqrt(w[keep]))
        res = y - np.polyval(p, x)
        sig = 1.4826 * _med(np.abs(res[keep])) + 0.02
        new = (np.abs(res) < 3.0 * sig) & (w > 0)
        if np.array_equal(new, keep):
            break
        keep = new
    return p


def refine_tip(image: np.ndarray, to_image: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
               line_s: Callable[[np.ndarray], np.ndarray], slope_s: Callable[[np.ndarray], np.ndarray],
               s_tip: float, width_px: float, back_px: float = 30.0, ahead_px: float = 12.0,
               s_min: float | None = None, reference: np.ndarray | None = None,
               half_px: float | None = None) -> TipEstimate:
    """Refine the tip near ``s_tip`` on the full-resolution gray ``image``.

    Parameters
    ----------
    image : ndarray
        Full-resolution gray frame (uint8 or float32), original orientation.
    to_image : callable
        Maps canonical full-resolution ``(s, c)`` to image ``(x, y)``.
    line_s, slope_s : callable
        Centreline ``c(s)`` and ``dc/ds`` in canonical full-resolution coordinates.
    s_tip : float
        Coarse tip row.
    width_px : float
        Needle width [full-resolution px] (approximate; the stations measure it).
    back_px, ahead_px : float
        Band length behind and ahead of the coarse tip [px of arc].
    s_min : float, optional
        First row where the needle is visible (stations stay behind it).
    reference : ndarray, optional
        Needle-free frame of the same scene (full resolution, float32): subtracted from the
        band, so static scenery behind a faint tip (a dark target, an old track) cancels.
    half_px : float, optional
        Half width of the cross band to try first (``TipEstimate.band_half`` of the previous
        frame); by default ``ceil(width_px + 3)``, widened when the needle is wider.
    """
    img = np.asarray(image)
    step = 0.5
    slope_tip = float(slope_s(np.array([s_tip]))[0])
    ds = step / np.hypot(1.0, slope_tip)
    s = s_tip + np.arange(-back_px / step, ahead_px / step + 1) * ds
    c = line_s(s)
    g = slope_s(s)
    norm = np.hypot(1.0, g)
    ns, nc = -g / norm, 1.0 / norm  # unit normal in (s, c)
    idx = np.arange(s.size)
    n_back = int(round(back_px / step))
    # lateral stations: the band must hold the needle and some background on either side;
    # a needle wider than announced (edges reaching the band border) gets a wider band
    # (``half_px``: the previous frame's band half width, tried first -- kept when the rule gives
    # the same band for the width measured on it, which saves the second pass on every frame)
    half0 = float(np.ceil(width_px + 3.0))
    half = half0 if half_px is None else max(half0, float(half_px))
    for _ in range(2):
        st_ = _stations(img, to_image, s, c, ns, nc, half, width_px, n_back, step, s_min, reference=reference)
        w_meas = st_[-1]
        if not np.isfinite(w_meas):
            break
        want = half0 if 0.5 * w_meas + 5.0 <= half0 else float(np.ceil(0.5 * w_meas + 6.0))
        if half == want:
            break
        half = want
    offs, band, bg_l, bg_r, n_out, centre, wid, depth, ok, w_meas = st_
    m = offs.size
    if not np.isfinite(w_meas):
        w_meas = float(width_px)
    w_meas = float(np.clip(w_meas, 0.3 * width_px, 2.0 * half - 4.0))
    lstep = float(offs[1] - offs[0])
    # along: darkness integrated across the needle around the station centres
    inner = np.abs(offs[None, :] - np.where(ok, centre, 0.0)[:, None]) <= 0.5 * w_meas + 2.0
    bg = 0.5 * (bg_l + bg_r)
    dark = bg[:, None] - band
    profile = np.where(inner, dark, 0.0).sum(axis=1) * lstep
    shaft = slice(0, max(4, n_back - int(max(2 * width_px, 1.5 * w_meas) / step)))
    level = _med(profile[shaft])
    outer = np.zeros(m, bool)
    outer[:n_out], outer[-n_out:] = True, True
    resid = band[:, outer] - np.where(offs[outer] < 0, bg_l[:, None], bg_r[:, None])
    pix_noise = 1.4826 * _med(np.abs(resid))
    noise = pix_noise * np.sqrt(w_meas + 4.0) * np.sqrt(lstep) + 1e-6
    # the level ahead of the needle (compression and blur leave a small offset)
    start = shaft.stop
    k_t = _half_crossing(profile, 0.5 * level, start, step)
    ahead = idx > k_t + (0.75 * w_meas + 3.0) / step
    zero = _med(profile[ahead]) if ahead.sum() >= 4 else 0.0
    zero = float(np.clip(zero, -0.2 * level, 0.2 * level))
    t = _half_crossing(profile, 0.5 * (level + zero), start, step, subpixel=True)
    overrun = False
    search_from = start
    if t <= start and ok[:start].sum() >= 4:
        # already below half where the search starts: the coarse tip ran on over dark clutter
        # ahead of the needle, so the end lies within the assumed shaft -- search it from the
        # point where one needle width of shaft is behind
        n_need = max(4, int(w_meas / step))
        cum = np.cumsum(ok)
        early = int(np.searchsorted(cum, n_need)) + 1 if cum[-1] >= n_need else start
        if early < start:
            lev_e = _med(profile[:early][ok[:early]])
            t_e = _half_crossing(profile, 0.5 * (lev_e + zero), early, step, subpixel=True)
            gap = slice(int(t_e + 2.0 / step), start)
            # only a clean end counts: no needle-like cross profiles between it and the search
            # start (a dip of a thin, glinting needle is not an end)
            if gap.stop - gap.start >= 2.0 / step and ok[gap].mean() < 0.2 \
                    and (profile[gap] < 0.5 * (lev_e + zero)).mean() > 0.8:
                t, level, overrun, search_from = t_e, lev_e, True, early
    t_half = t
    # lateral: a line (or constant) through the station centres against arc, extrapolated to the
    # tip; near the tip it is the local axis along which the end is read
    st = ok & (idx < t_half - 1.0 / step) & (idx >= t_half - (back_px - 2.0) / step)
    p_lat = None
    if st.sum() >= 6:
        x_arc = (idx[st] - t_half) * step
        span = float(-x_arc.min())
        deg = 1 if span >= max(10.0, 2.0 * w_meas) else 0
        p_lat = _robust_polyfit(x_arc, centre[st], depth[st].clip(1e-3, None), deg)
    lat = np.polyval(p_lat, (idx - t_half) * step) if p_lat is not None else np.zeros(s.size)
    # along: the darkness on the local axis (+-1 px), whose end an observer follows; a fitted
    # blurred, possibly fading end with the blur measured across the shaft (tipmodel.py)
    rows = np.nonzero(ok[: max(4, int(t) - int(2 * w_meas / step))])[0]
    sigma = cross_blur(offs - _med(centre[rows]), np.median(dark[rows], axis=0),
                       w_meas) if rows.size >= 4 else 1.0
    if POINT_HALF_PX > 0:
        # the darkest strip (2 CENTRE_HALF_PX wide) within POINT_HALF_PX of the axis, row by row: a
        # bevel's point may lie at one edge of the shaft, off the extrapolated axis
        k = max(1, int(round(CENTRE_HALF_PX / lstep)))
        strip = cv2.blur(dark.astype(np.float32, copy=False), (2 * k + 1, 1), borderType=cv2.BORDER_REPLICATE)
        near = np.abs(offs[None, :] - lat[:, None]) <= POINT_HALF_PX
        best = np.where(near, strip, -np.inf).max(axis=1)
    on_axis = np.abs(offs[None, :] - lat[:, None]) <= CENTRE_HALF_PX
    prof_c = np.where(on_axis, dark, 0.0).sum(axis=1) / np.maximum(on_axis.sum(axis=1), 1)
    if POINT_HALF_PX > 0:
        # ... taken only where it is darker than the axis beyond the noise (the maximum of noisy
        # strips would otherwise lengthen every end a little)
        prof_c = np.where(best - prof_c > POINT_NOISE_K * pix_noise, best, prof_c)
    c_start = search_from
    lev_c = _med(prof_c[:c_start])
    kc = _half_crossing(prof_c, 0.5 * lev_c, c_start, step)
    ahead_c = idx > kc + (0.75 * w_meas + 3.0) / step
    zero_c = _med(prof_c[ahead_c]) if ahead_c.sum() >= 4 else 0.0
    zero_c = float(np.clip(zero_c, -0.2 * lev_c, 0.2 * lev_c))
    tc = _half_crossing(prof_c, 0.5 * (lev_c + zero_c), c_start, step, subpixel=True)
    # the fit window: from just before the half-level crossing to a little beyond where the
    # darkness has gone (the shaft and clutter further ahead stay out)
    ktc = int(tc)
    low = np.nonzero(prof_c[ktc:] <= zero_c + 0.1 * (lev_c - zero_c))[0]
    kz = ktc + int(low[0]) if low.size else idx[-1]
    k0 = max(0, ktc - int(1.0 / step))
    k1 = int(min(idx[-1], kz + (3.0 * sigma + 3.0) / step)) + 1
    sub = max(1, int(round(1.0 / step)))  # 1 px samples carry the information of the bilinear 0.5 px ones
    fit = fit_end_local(idx[k0:k1:sub] * step, prof_c[k0:k1:sub], lev_c, zero_c, sigma, tc * step - 2.0,
                        min(kz * step + 2.0 * sigma + 2.0, idx[-1] * step - 1.0), sample_px=step * sub,
                        fraction=FADE_FRACTION)
    clean = True
    if fit.taper > 0:
        # a fading tip is needle-like: its darkness stays within the needle's width (a bubble ring
        # or other clutter touching the end spreads beside it)
        fade = (idx >= (fit.end - fit.taper) / step) & (idx <= fit.end / step)
        dist = np.abs(offs[None, :] - lat[:, None])
        beside = (dist > 0.5 * w_meas + 2.0) & (dist <= w_meas + 4.0)
        side = np.where(beside, np.maximum(dark, 0.0), 0.0).sum(axis=1) * lstep
        clean = fade.sum() >= 2 and _med(side[fade]) < 0.35 * max(_med(profile[fade]) - zero, 1e-9)
        if clean:
            # ... and holds no spot brighter than the background (a bubble inside a dark ring) and
            # does not darken again after it has faded (the far side of such a ring) -- unless the
            # spot is a glint on the needle's own bevel and the darkness around it stays on the axis
            clean = _fade_is_needle(profile[fade] - zero, side[fade], dark[fade], offs, lat[fade], w_meas,
                                    level - zero, lev_c - zero_c)
    if np.isfinite(fit.end) and clean and abs(fit.end - 0.5 * fit.taper - tc * step) <= 2.0 * fit.sigma + 2.0:
        t = float(np.clip(fit.visible / step, 0.0, idx[-1]))
        # the fit's statistical error and the scatter of where along a fade the end is seen
        sd_tip = float(np.hypot(fit.sd, FRACTION_SD * fit.taper))
    else:
        # no clean end model (clutter such as a bubble ring touching the tip): the half-level point
        t, sd_tip = (tc if np.isfinite(tc) and abs(tc - t) <= (2.0 * w_meas + 2.0) / step else t), float("nan")
    lat_tip = float(np.polyval(p_lat, (t - t_half) * step)) if p_lat is not None else 0.0
    s_t = float(np.interp(t, idx, s))
    c_t = float(np.interp(t, idx, c))
    ns_t, nc_t = float(np.interp(t, idx, ns)), float(np.interp(t, idx, nc))
    keep = idx < t
    return TipEstimate(s_t + ns_t * lat_tip, c_t + nc_t * lat_tip, level, noise,
                       (s + ns * lat)[keep], (c + nc * lat)[keep], w_meas, overrun,
                       sd_tip, fit.taper if np.isfinite(sd_tip) else 0.0, fit.sigma, half)
