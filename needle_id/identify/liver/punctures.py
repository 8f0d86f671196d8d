"""Puncture detector: sudden force drops after a local peak (see the package docstring)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd
from scipy.ndimage import median_filter

from ...errors import ParameterError
from .settings import PunctureDetector

__all__ = ["detect_punctures"]


_PUNCTURE_COLUMNS = ["time_s", "depth_mm", "peak_force_N", "drop_N", "drop_duration_s",
                     "peak_index", "min_index"]


def _odd(n: int) -> int:
    return max(1, int(n) | 1)


def detect_punctures(time_s: Any, force_N: Any, position_m: Any = None, *,
                     detector: PunctureDetector | None = None, mask: Any = None) -> pd.DataFrame:
    """Detect punctures (sudden force drops after a local peak) in an insertion force.

    Parameters
    ----------
    time_s, force_N : array_like
        Uniformly sampled time [s] and force [N].
    position_m : array_like, optional
        Needle position [m] (gives the puncture depth); NaN depths without it.
    detector : PunctureDetector, optional
        Settings (package docstring).
    mask : array_like of bool, optional
        Samples that may hold a peak and its drop (e.g. the steady insertion).

    Returns
    -------
    pandas.DataFrame
        One row per puncture, sorted by time: ``time_s, depth_mm, peak_force_N,
        drop_N, drop_duration_s, peak_index, min_index``; ``attrs["threshold_N"]``
        and ``attrs["noise_N"]`` hold the threshold and noise level used.

    Raises
    ------
    ParameterError
        Bad series (not 1-D, unequal lengths, non-finite, too short).
    """
    d = detector or PunctureDetector()
    t = np.asarray(time_s, dtype=float)
    f = np.asarray(force_N, dtype=float)
    if t.ndim != 1 or f.shape != t.shape:
        raise ParameterError(f"detect_punctures: time and force must be 1-D of equal length, "
                             f"got {t.shape} and {f.shape}")
    if t.size < 10 or not (np.all(np.isfinite(t)) and np.all(np.isfinite(f))):
        raise ParameterError("detect_punctures: need >= 10 finite samples")
    x = None if position_m is None else np.asarray(position_m, dtype=float)
    m = np.ones(t.size, bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != t.shape or (x is not None and x.shape != t.shape):
        raise ParameterError("detect_punctures: mask/position must match the time series")
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise ParameterError("detect_punctures: time must be increasing")
    fs = median_filter(f, size=_odd(round(d.smooth_s / dt)), mode="nearest")
    noise = float(1.4826 * np.median(np.abs(f - fs)))
    thr = max(d.min_drop_N, d.noise_factor * noise)
    w = max(2, 2 * round(d.window_s / (2 * dt)))  # even: the filters below need it
    n = t.size
    # peak must be the running maximum over the preceding window (inclusive)
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    back_max = maximum_filter1d(fs, size=w + 1, origin=w // 2, mode="nearest")
    fwd_min = minimum_filter1d(fs, size=w + 1, origin=-(w // 2), mode="nearest")
    # back_max[i] = max(fs[i-w..i]); fwd_min[i] = min(fs[i..i+w]) (up to edge handling)
    cand = np.flatnonzero((fs >= back_max) & (fs - fwd_min >= thr) & m)
    events: list[tuple[float, int, int]] = []
    for i in cand:
        j_end = min(n, i + w + 1)
        if not m[i:j_end].all() or i < w or not m[i - w:i + 1].all():
            continue
        seg = fs[i:j_end]
        k = i + int(np.argmin(seg))
        events.append((float(fs[i] - fs[k]), int(i), k))
    # non-maximum suppression: overlapping events keep the largest drop
    events.sort(key=lambda e: -e[0])
    kept: list[tuple[float, int, int]] = []
    for ev in events:
        if all(ev[1] > k1 or ev[2] < p1 - w for _, p1, k1 in kept):
            kept.append(ev)
    kept.sort(key=lambda e: e[1])
    rows = [{"time_s": float(t[p]), "depth_mm": float(x[p] * 1e3) if x is not None else math.nan,
             "peak_force_N": float(fs[p]), "drop_N": drop,
             "drop_duration_s": float(t[k] - t[p]), "peak_index": p, "min_index": k}
            for drop, p, k in kept]
    out = pd.DataFrame(rows, columns=_PUNCTURE_COLUMNS)
    out.attrs.update(threshold_N=thr, noise_N=noise)
    return out
