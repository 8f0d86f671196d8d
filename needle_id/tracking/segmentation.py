"""Needle segmentation: illumination normalisation, background model, line filter.

The needle is a thin structure darker than its surroundings.  Each (downsampled,
canonically oriented) frame is divided by a large-scale illumination estimate so
slow lighting changes cancel; the *darkness* is the normalised background minus
the normalised frame (static distractors such as an old insertion track, a target
marker or the box edges vanish).  When no needle-free frame exists, a morphological
closing of the frame itself serves as background (black-hat).  A Hessian line
filter then keeps elongated dark structures and suppresses blobs (bubbles).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["illumination", "normalise", "BackgroundModel", "darkness", "line_filter", "noise_level"]


def illumination(img: np.ndarray, scale_px: float = 40.0) -> np.ndarray:
    """Large-scale illumination estimate of a float32 image (blur at ~``scale_px``).

    Computed on a strongly downsampled copy, so it costs well under a millisecond.
    """
    h, w = img.shape
    f = max(1, int(scale_px // 4))
    small = cv2.resize(img, (max(2, w // f), max(2, h // f)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigmaX=max(1.0, scale_px / f))
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def normalise(img: np.ndarray, scale_px: float = 40.0) -> np.ndarray:
    """Frame divided by its illumination estimate (1.0 = local mean brightness)."""
    img = img.astype(np.float32, copy=False)
    return img / np.maximum(illumination(img, scale_px), 1.0)


@dataclass
class BackgroundModel:
    """Running background of the normalised frames seen before the needle entered.

    ``update`` keeps a running median approximation (the median of the first few
    frames, then an exponential update), robust to noise and slow changes.

    Parameters
    ----------
    scale_px : float
        Scale of the illumination normalisation [px of the working image].
    alpha : float
        Exponential update weight per needle-free frame.
    """

    scale_px: float = 40.0
    alpha: float = 0.1
    image: np.ndarray | None = None
    _stack: list[np.ndarray] | None = None

    def update(self, norm: np.ndarray) -> None:
        """Add a needle-free normalised frame."""
        if self._stack is None:
            self._stack = []
        if len(self._stack) < 5:
            self._stack.append(norm.copy())
            self.image = np.median(np.stack(self._stack), axis=0).astype(np.float32)
        else:
            assert self.image is not None
            cv2.accumulateWeighted(norm, self.image, self.alpha)

    @property
    def ready(self) -> bool:
        """True once at least one needle-free frame was added."""
        return self.image is not None


def darkness(norm: np.ndarray, background: np.ndarray | None, width_px: float) -> np.ndarray:
    """How much darker than the background each pixel is (float32, >= 0).

    Parameters
    ----------
    norm : ndarray
        Illumination-normalised frame.
    background : ndarray or None
        Normalised needle-free background; ``None`` uses a morphological closing
        of ``norm`` (removes dark structures thinner than ~3 needle widths).
    width_px : float
        Expected needle width in working pixels.
    """
    if background is None:
        k = int(2 * round(1.5 * width_px) + 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
        background = cv2.morphologyEx(norm, cv2.MORPH_CLOSE, kernel)
    d = background - norm
    np.maximum(d, 0.0, out=d)
    return d


def line_filter(d: np.ndarray, sigma_px: float) -> np.ndarray:
    """Hessian line response of a darkness map (bright ridges of ``d``), blobs suppressed.

    Returns ``max(0, -l1 - |l2|) * sigma**2`` with ``l1 <= l2`` the Hessian eigenvalues
    of ``d`` smoothed at ``sigma_px``: large across a line, ~0 for an isotropic blob.
    """
    s = cv2.GaussianBlur(d, (0, 0), sigmaX=sigma_px)
    dxx = cv2.Sobel(s, cv2.CV_32F, 2, 0, ksize=3)
    dyy = cv2.Sobel(s, cv2.CV_32F, 0, 2, ksize=3)
    dxy = cv2.Sobel(s, cv2.CV_32F, 1, 1, ksize=3)
    half_tr = 0.5 * (dxx + dyy)
    disc = cv2.sqrt(0.25 * (dxx - dyy) ** 2 + dxy ** 2)
    l1 = half_tr - disc
    l2 = half_tr + disc
    r = -l1 - np.abs(l2)
    np.maximum(r, 0.0, out=r)
    return r * np.float32(sigma_px ** 2)


def noise_level(r: np.ndarray, percentile: float = 98.0) -> float:
    """Background level of a response map: a high percentile of a pixel subsample.

    The response is clipped at zero, so a median/MAD estimate collapses; the needle
    covers far less than ``100 - percentile`` % of the image, so the percentile
    measures the clutter and noise the threshold must exceed.
    """
    return float(np.percentile(r[::3, ::3], percentile)) + 1e-6
