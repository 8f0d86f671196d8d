"""The sub-pixel tip read against a needle-free reference (``TipTracker.ref_gray``).

Rendered frames with known truth: a straight needle (blurred, sharp end) advancing from the
left over a textured, slowly brightening background, with a large static dark disc whose
upper edge runs just below the needle -- the band's lower background columns lie on the disc
while its upper ones do not, as with the target disc behind the real video's tip.  The
supersampled rendering is not the end model's own profile (no inverse crime).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from needle_id.tracking import TipTracker, TrackerSettings

H, W = 240, 480
Y0 = 120.0  # needle centre line
HALF = 2.5  # needle half width [px]


def _render(n: int = 40, seed: int = 3) -> tuple[list[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    texture = cv2.GaussianBlur(rng.normal(0, 14, (H, W)).astype(np.float32), (0, 0), 1.5)
    base = 170 + 20 * np.sin(xx / 90.0) + texture
    disc = ((xx - 300) ** 2 + (yy - (Y0 + HALF + 1.5 + 60)) ** 2 <= 60 ** 2).astype(np.float32)
    base = base * (1.0 - 0.55 * cv2.GaussianBlur(disc, (0, 0), 1.0))
    ss = 4  # supersampling of the needle's footprint
    yf, xf = np.mgrid[0:H * ss, 0:W * ss].astype(np.float32)
    xf, yf = (xf + 0.5) / ss - 0.5, (yf + 0.5) / ss - 0.5
    frames, tips = [], []
    for k in range(n):
        tip = -20.0 if k < 6 else 20.0 + 9.3 * (k - 6)
        mask = ((xf <= tip) & (np.abs(yf - Y0) <= HALF)).astype(np.float32)
        cover = cv2.resize(mask, (W, H), interpolation=cv2.INTER_AREA)
        img = (base * (1.0 + 0.003 * k)) * (1.0 - 0.6 * cover)
        img = cv2.GaussianBlur(img, (0, 0), 1.0) + rng.normal(0, 2.0, (H, W))
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        tips.append(tip if tip > 0 else np.nan)
    return frames, np.array(tips)


def _track(frames: list[np.ndarray], reference: bool) -> np.ndarray:
    tr = TipTracker((H, W), TrackerSettings(axis="+x", background="leading", reference=reference))
    x = []
    for i, f in enumerate(frames):
        t = tr.process(i, f)
        x.append(t.x if t.found else np.nan)
    if reference:
        assert tr.ref_gray is not None and tr.ref_gray.shape == (H, W)
    return np.array(x)


@pytest.mark.parametrize("seed", [0, 3])
def test_reference_keeps_the_end_over_a_dark_disc(seed):
    frames, truth = _render(seed=seed)
    over = (truth > 250) & (truth < 350)  # tips above the disc's upper edge
    assert over.sum() >= 8
    x_ref = _track(frames, True)
    x_raw = _track(frames, False)
    e_ref = x_ref[over] - truth[over]
    e_raw = x_raw[over] - truth[over]
    assert np.isfinite(e_ref).all()
    rms_ref = float(np.sqrt(np.mean(e_ref ** 2)))
    rms_raw = float(np.sqrt(np.nanmean(e_raw ** 2)))
    print(f"tip over the disc: RMS {rms_ref:.2f} px with the reference, {rms_raw:.2f} px without")
    assert rms_ref <= 0.5
    assert rms_raw >= 3.0 * rms_ref  # the disc pulls the raw per-row background (measured 1.1 px)
    # everywhere else the reference does no harm
    rest = np.isfinite(truth) & ~over & (truth < W - 40)
    assert np.sqrt(np.nanmean((x_ref[rest] - truth[rest]) ** 2)) <= 0.5


def test_first_frame_reference_only_beyond_its_tip():
    """``none`` mode: the first needle frame is the reference, only for bands beyond its tip."""
    frames, _ = _render(16)
    tr = TipTracker((H, W), TrackerSettings(axis="+x", background="none"))
    for i, f in enumerate(frames[6:]):
        tr.process(i, f)
    assert tr.ref_gray is not None and tr._first_tip_s is not None
    g = frames[-1]
    assert tr._reference(g, tr._first_tip_s - 1.0) is None
    assert tr._reference(g, tr._first_tip_s + 3.0 * 5.0) is tr.ref_gray
    assert tr._reference(g[:-2], tr._first_tip_s + 50.0) is None  # another frame size: no reference
