"""Sub-pixel tip localisation on the full-resolution frame.

Around the coarse tip, a band following the centreline is resampled (bilinear,
``cv2.remap``) from the full-resolution frame: one row per 0.5 px of arc length,
one column per pixel across.  The local background of every row is the mean of
the band's outer columns, so no full-resolution background image is needed.
The lateral darkness centroid refines the centreline, and the tip is where the
across-integrated darkness (proportional to the needle's coverage) falls to half
of its value along the shaft -- the edge position of a blurred flat end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

__all__ = ["TipEstimate", "refine_tip"]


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
    """

    s: float
    c: float
    contrast: float
    noise: float
    shaft_s: np.ndarray
    shaft_c: np.ndarray

    @property
    def snr(self) -> float:
        """Contrast-to-noise ratio of the shaft near the tip."""
        return self.contrast / max(self.noise, 1e-6)


def refine_tip(image: np.ndarray, to_image: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
               line_s: Callable[[np.ndarray], np.ndarray], slope_s: Callable[[np.ndarray], np.ndarray],
               s_tip: float, width_px: float, back_px: float = 30.0, ahead_px: float = 12.0) -> TipEstimate:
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
        Needle width [full-resolution px].
    back_px, ahead_px : float
        Band length behind and ahead of the coarse tip [px of arc].
    """
    step = 0.5
    slope_tip = float(slope_s(np.array([s_tip]))[0])
    ds = step / np.hypot(1.0, slope_tip)
    s = s_tip + np.arange(-back_px / step, ahead_px / step + 1) * ds
    c = line_s(s)
    g = slope_s(s)
    norm = np.hypot(1.0, g)
    ns, nc = -g / norm, 1.0 / norm  # unit normal in (s, c)
    half = int(np.ceil(width_px + 3))
    offs = np.arange(-half, half + 1, dtype=np.float64)
    S = s[:, None] + ns[:, None] * offs[None, :]
    C = c[:, None] + nc[:, None] * offs[None, :]
    X, Y = to_image(S, C)
    band = cv2.remap(np.asarray(image, np.float32), X.astype(np.float32), Y.astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    outer = np.abs(offs) >= half - 1.5
    bg = np.median(band[:, outer], axis=1)
    dark = bg[:, None] - band
    inner = np.abs(offs) <= max(1.0, 0.75 * width_px + 1.0)
    profile = dark[:, inner].sum(axis=1)
    # lateral refinement: darkness centroid across the needle
    wts = np.clip(dark[:, inner], 0, None)
    lat = (wts * offs[inner][None, :]).sum(axis=1) / (wts.sum(axis=1) + 1e-9)
    n_back = int(back_px / step)
    shaft = slice(0, max(4, n_back - int(2 * width_px / step)))
    level = float(np.median(profile[shaft]))
    resid = band[:, outer] - bg[:, None]
    noise = float(1.4826 * np.median(np.abs(resid))) * np.sqrt(inner.sum()) + 1e-6
    idx = np.arange(s.size)
    half_level = 0.5 * level
    below = profile < half_level
    # first index after the shaft from which the profile stays below half for >= 3 px
    start = shaft.stop
    run = max(2, int(3.0 / step))
    k_tip = s.size - 1
    for k in range(start, s.size - run + 1):  # short loop (< 100 samples)
        if below[k:k + run].all():
            k_tip = k
            break
    if k_tip > 0 and level > 0:
        p0, p1 = profile[k_tip - 1], profile[k_tip]
        frac = (p0 - half_level) / (p0 - p1) if p0 != p1 else 0.0
        t = (k_tip - 1) + float(np.clip(frac, 0.0, 1.0))
    else:
        t = float(k_tip)
    # tip position along the sampled curve, plus the refined lateral offset near it
    near = (idx > t - 2 * width_px / step) & (idx < t - 0.5 * width_px / step)
    lat_tip = float(np.median(lat[near])) if near.any() else 0.0
    s_t = float(np.interp(t, idx, s))
    c_t = float(np.interp(t, idx, c))
    ns_t, nc_t = float(np.interp(t, idx, ns)), float(np.interp(t, idx, nc))
    keep = idx < t
    return TipEstimate(s_t + ns_t * lat_tip, c_t + nc_t * lat_tip, level, noise,
                       (s + ns * lat)[keep], (c + nc * lat)[keep])
