"""The opt-in temporal smoother of the tip track (``needle_id.tracking.smooth``).

Synthetic tracks with known truth (no tracker involved): a carrier that advances, stops and
retracts along a curved path, measured with seeded noise of known per-frame sigma plus a few
isolated bad frames (a glint cutting the end short by 8-12 px).
"""

from __future__ import annotations

import numpy as np
import pytest

from needle_id.tracking.smooth import SmoothSettings, smooth_along, smooth_tips
from needle_id.tracking.tracker import FrameTip


def _truth(n: int = 120) -> np.ndarray:
    """Arc position [px] of the tip: advance 3 px/frame, a smooth stop, retraction 3 px/frame."""
    t = np.arange(n, dtype=float)
    v = 3.0 * np.tanh((60.0 - t) / 4.0)  # +3 -> -3 px/frame through a turnaround
    return np.cumsum(v)


def _path(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents of a circular path (radius 800 px) at arc ``u``."""
    R = 800.0
    a = u / R
    p = np.c_[100.0 + R * np.sin(a), 50.0 + R * (1.0 - np.cos(a))]
    d = np.c_[np.cos(a), np.sin(a)]
    return p, d


def _tips(u_meas: np.ndarray, u_true: np.ndarray, sd: np.ndarray) -> list[FrameTip]:
    out = []
    for k, (um, ut, s) in enumerate(zip(u_meas, u_true, sd)):
        p, _ = _path(np.array([um]))
        sh, _ = _path(np.linspace(um - 60.0, um, 20))  # the shape ends at the measured tip
        out.append(FrameTip(k, float(p[0, 0]), float(p[0, 1]), 0.9, "", sh, "found", float(s)))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_is_reduced_and_isolated_glints_are_flagged(seed):
    rng = np.random.default_rng(seed)
    u = _truth()
    sd = rng.uniform(0.5, 2.0, u.size)
    meas = u + rng.normal(0.0, sd)
    bad = np.sort(rng.choice(np.arange(10, u.size - 10, 12), 4, replace=False))  # isolated frames
    meas[bad] -= rng.uniform(8.0, 12.0, bad.size)  # the end cut short at a glint
    tips = smooth_tips(_tips(meas, u, sd))
    p_true, d_true = _path(u)
    xy = np.array([[t.x, t.y] for t in tips])
    along = np.einsum("ij,ij->i", xy - p_true, d_true)
    good = np.setdiff1d(np.arange(u.size), bad)
    raw = meas - u
    # a robust smoother: noise reduced on the good frames, the glint frames pulled onto the track
    assert np.sqrt(np.mean(along[good] ** 2)) < 0.7 * np.sqrt(np.mean(raw[good] ** 2))
    assert np.max(np.abs(along[bad])) < 3.0, along[bad]
    flagged = {t.frame for t in tips if t.reason}
    assert set(bad.tolist()) <= flagged, (sorted(bad), sorted(flagged))
    assert len(flagged - set(bad.tolist())) <= 2
    assert all("off the smoothed track" in tips[k].reason for k in bad)
    # the posterior sigma is an honest error bar on the good frames (independent noise here)
    sig = np.array([t.sigma_px for t in tips])[good]
    assert 0.85 <= np.mean(np.abs(along[good]) <= 1.96 * sig) <= 1.0


def test_outliers_only_mode_leaves_good_frames_alone():
    rng = np.random.default_rng(5)
    u = _truth(80)
    sd = np.full(u.size, 1.0)
    meas = u + rng.normal(0.0, sd)
    meas[30] -= 10.0
    tips0 = _tips(meas, u, sd)
    tips = smooth_tips(tips0, SmoothSettings(move="outliers"))
    moved = [k for k in range(u.size) if (tips[k].x, tips[k].y) != (tips0[k].x, tips0[k].y)]
    assert moved == [30]


def test_gaps_split_the_track_and_other_states_are_untouched():
    u = _truth(60)
    sd = np.full(u.size, 1.0)
    tips = _tips(u, u, sd)
    for k in range(20, 30):  # a long occlusion
        tips[k] = FrameTip(k, np.nan, np.nan, 0.0, "needle not seen in its band", state="occluded")
    out = smooth_tips(tips)
    assert all(out[k] is tips[k] for k in range(20, 30))
    assert all(out[k].found for k in list(range(20)) + list(range(30, 60)))


def test_smooth_along_follows_a_constant_velocity_exactly():
    t = np.arange(30.0)
    u = 2.5 * t + 7.0
    res = smooth_along(t, u, np.full(t.size, np.nan))
    assert np.allclose(res.u, u, atol=1e-6)
    assert np.all(res.weight == 1.0)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="move"):
        SmoothSettings(move="some")
    with pytest.raises(ValueError, match="accel_px"):
        SmoothSettings(accel_px=0.0)
