"""A glint on a fading bevel tip is the needle, a bubble ring's far arc is not.

The real video's retraction (frames 280-282 of ``gelatin-video``) shows a specular highlight on
the bevel face inside the fade; past it the point continues, faint, on the axis.  The end model
had refused such a fade as "darkens again" (the far side of a bubble ring) and reported the
half-level point before the glint, 8-13 px short.  Rendered frames (supersampled, blurred, noisy;
not the end model's own profile) with the same fading tip with and without a glint: the glint
must not move the reported end.  The rule itself (:func:`needle_id.tracking.tipmodel._fade_is_needle`)
is checked on constructed profiles: a re-darkening with darkness beside the needle stays refused.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from needle_id.tracking import TipTracker, TrackerSettings
from needle_id.tracking.tipmodel import RISE_LIMIT, _fade_is_needle

H, W = 200, 400
Y0 = 100.0
HALF = 3.0
TAPER = 18.0


def _render(glint: bool, seed: int, n: int = 30) -> tuple[list[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.normal(0, 10, (H, W)).astype(np.float32), (0, 0), 1.5)
    base = 175 + texture
    ss = 4
    yf, xf = np.mgrid[0:H * ss, 0:W * ss].astype(np.float32)
    xf, yf = (xf + 0.5) / ss - 0.5, (yf + 0.5) / ss - 0.5
    frames, ends = [], []
    for k in range(n):
        end = -30.0 if k < 6 else 60.0 + 8.7 * (k - 6)
        fade = np.clip((end - xf) / TAPER, 0.0, 1.0)
        # a bevel: the point lies at the upper edge, the shaft narrows towards it
        upper = Y0 - HALF
        lower = upper + 2 * HALF * fade
        cover = cv2.resize(((yf >= upper) & (yf <= lower) & (xf <= end)).astype(np.float32), (W, H),
                           interpolation=cv2.INTER_AREA)
        img = base * (1.0 - 0.55 * cover)
        if glint and end > 0:
            # specular highlight on the bevel face, 40 % into the fade, peak ~0.45 of the shaft's darkness
            # (frame 282 of the real video: 0.43; from ~0.65 on the end model still falls back)
            xg, yg = end - 0.6 * TAPER, Y0 - 1.0
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            img = img + 45.0 * np.exp(-0.5 * (((xx - xg) / 2.0) ** 2 + ((yy - yg) / 1.6) ** 2))
        img = cv2.GaussianBlur(img, (0, 0), 0.9) + rng.normal(0, 1.5, (H, W))
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        ends.append(end if end > 0 else np.nan)
    return frames, np.array(ends)


def _track(frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    tr = TipTracker((H, W), TrackerSettings(axis="+x", background="leading", needle_width_px=6.0))
    x, sd = [], []
    for i, f in enumerate(frames):
        t = tr.process(i, f)
        x.append(t.x if t.found else np.nan)
        sd.append(t.sigma_px)
    return np.array(x), np.array(sd)


@pytest.mark.parametrize("seed", [1, 2])
def test_glint_on_the_bevel_does_not_cut_the_end_short(seed):
    plain, ends = _render(False, seed)
    shiny, _ = _render(True, seed)
    x0, _ = _track(plain)
    x1, sd1 = _track(shiny)
    sel = np.isfinite(ends) & (ends > 90) & (ends < W - 50)
    assert sel.sum() >= 10
    assert np.isfinite(x0[sel]).all() and np.isfinite(x1[sel]).all()
    d = x1[sel] - x0[sel]
    print(f"glint - plain: median {np.median(d):+.2f} px, max |d| {np.abs(d).max():.2f} px; "
          f"end model kept on {np.isfinite(sd1[sel]).mean():.0%} of the glint frames")
    # the glint sits 0.6 TAPER = 11 px behind the end: reported there, the tip would be ~8 px short
    assert np.abs(np.median(d)) <= 1.0
    assert np.abs(d).max() <= 2.5
    assert np.isfinite(sd1[sel]).mean() >= 0.8  # the fade model is kept, with its uncertainty


def _fade_rows(n: int = 24, glint: bool = True, ring_side: float = 0.0):
    """Constructed fade rows: integrated profile with a dip and a return; band darkness."""
    offs = np.arange(-6.0, 6.01, 0.5)
    lat = np.zeros(n)
    dark = np.tile(np.where(np.abs(offs) <= 2.5, 20.0, 0.0), (n, 1)) * np.linspace(1.0, 0.1, n)[:, None]
    dark[8:11] *= 0.2  # the dip
    if glint:
        dark[9, np.abs(offs) <= 1.0] = -15.0  # brighter than the background on the needle
    prof = dark.clip(0, None).sum(axis=1) * 0.5
    side = np.zeros(n)
    side[10:16] = ring_side * prof[10:16]
    return prof, side, dark, offs, lat


def test_redarkening_rule():
    prof, side, dark, offs, lat = _fade_rows()
    contrast = 100.0
    pf = np.convolve(prof, np.ones(3) / 3, mode="valid")
    assert np.max(pf - np.minimum.accumulate(pf)) > RISE_LIMIT * contrast  # a real re-darkening
    assert _fade_is_needle(prof, side, dark, offs, lat, 6.0, contrast, 20.0)
    # no glint in the dip: the far side of a ring (or clutter), refused
    prof2, side2, dark2, *_ = _fade_rows(glint=False)
    assert not _fade_is_needle(prof2, side2, dark2, offs, lat, 6.0, contrast, 20.0)
    # a glint, but the returning darkness spreads beside the needle (a ring's arc): refused
    prof3, side3, dark3, *_ = _fade_rows(ring_side=1.0)
    assert not _fade_is_needle(prof3, side3, dark3, offs, lat, 6.0, contrast, 20.0)
    # a monotone fade is always fine
    mono = np.linspace(50, 0, 20)
    assert _fade_is_needle(mono, np.zeros(20), np.zeros((20, offs.size)), offs, np.zeros(20), 6.0,
                                  contrast, 20.0)
