"""Temporal consistency of the tip track: a robust Kalman / Rauch-Tung-Striebel smoother.

The tip advances and retracts with the carrier, so its position along the needle changes
smoothly from frame to frame, while a single frame's end can be cut short by a glint or
run on over clutter.  Along the needle (the path coordinate ``u``, built from the frame-to-
frame tip steps projected on the tip direction) the track is modelled as constant velocity
with white-noise acceleration (``accel_px`` px/frame^2) and every frame's tip as a measurement
of ``u`` with variance ``sigma_px^2 + floor_px^2`` (its own end-model error, NaN -> ``nan_px``).
The smoother is made robust by iterated reweighting: a frame whose tip lies more than
``huber`` standard deviations off the smoothed track has its variance inflated in proportion
(Huber weights), and one beyond ``outlier`` standard deviations and ``min_outlier_px`` is
flagged (its reason says by how much its measured tip was off the track).  The reported tip
is moved along the needle to the smoothed position; across the needle nothing changes.
``sigma_px`` becomes the smoother's posterior standard deviation (which treats the frames'
errors as independent: an end-model bias shared by neighbouring frames is not in it).

**Opt-in, not part of** :func:`needle_id.tracking.track`: on the labelled real footage it made
the tip worse (docs/tracking.md, "Temporal smoothing"): the phantom's insertion steps are not
uniform (the last step of a sequence is often short), the video's carrier jumps back by ~25 px
for four frames during the retraction (the labels confirm it), and the remaining large errors
(a glint cutting the end short) persist over many frames, a bias a smoother follows.  It suits
footage with a steady carrier and isolated bad frames.

A track is split where frames without a tip last longer than ``max_gap`` frames; segments
shorter than ``min_frames`` are left as measured.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .tracker import FrameTip

__all__ = ["SmoothSettings", "SmoothedTrack", "smooth_along", "smooth_tips"]


@dataclass(frozen=True)
class SmoothSettings:
    """Tuning of :func:`smooth_tips` (all in px and frames).

    Attributes
    ----------
    accel_px : float
        Standard deviation of the tip's acceleration along the needle [px / frame^2].
    floor_px : float
        Added in quadrature to every frame's ``sigma_px`` (label-level scatter).
    nan_px : float
        Measurement error of a frame whose end model was refused (``sigma_px`` NaN).
    huber, outlier : float
        Standardised residual beyond which a frame is down-weighted / flagged.
    min_outlier_px : float
        A flagged frame is also at least this far off the track.
    max_gap, min_frames : int
        Split the track at gaps longer than ``max_gap`` frames; leave segments shorter
        than ``min_frames`` unsmoothed.
    n_iter : int
        Reweighting passes.
    move : {"all", "outliers"}
        Move every found tip onto the smoothed track, or only the flagged ones.
    """

    accel_px: float = 1.0
    floor_px: float = 0.5
    nan_px: float = 2.0
    huber: float = 2.0
    outlier: float = 4.0
    min_outlier_px: float = 3.0
    max_gap: int = 5
    min_frames: int = 5
    n_iter: int = 4
    move: str = "all"

    def __post_init__(self) -> None:
        if self.move not in ("all", "outliers"):
            raise ValueError(f"move must be 'all' or 'outliers', got {self.move!r}")
        if not (self.accel_px > 0 and self.floor_px >= 0 and self.nan_px > 0 and 0 < self.huber <= self.outlier):
            raise ValueError("SmoothSettings: need accel_px > 0, floor_px >= 0, nan_px > 0, 0 < huber <= outlier")


@dataclass(frozen=True)
class SmoothedTrack:
    """Result of :func:`smooth_along` for one segment.

    Attributes
    ----------
    u, sd : ndarray
        Smoothed path coordinate [px] and its posterior standard deviation.
    z : ndarray
        Standardised residual of each measurement (measured minus smoothed over its
        measurement standard deviation).
    weight : ndarray
        Final weight of each measurement (1 = fully used, ~0 = dropped as an outlier).
    outlier : ndarray
        Flagged frames: beyond ``outlier`` standard deviations and ``min_outlier_px`` off the track.
    """

    u: np.ndarray
    sd: np.ndarray
    z: np.ndarray
    weight: np.ndarray
    outlier: np.ndarray


def _rts(t: np.ndarray, y: np.ndarray, r: np.ndarray, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity Kalman filter + RTS smoother; returns smoothed position and variance."""
    n = t.size
    xs = np.zeros((n, 2))
    Ps = np.zeros((n, 2, 2))
    xp = np.zeros((n, 2))
    Pp = np.zeros((n, 2, 2))
    x = np.array([y[0], 0.0])
    P = np.diag([r[0], 1e6])
    H = np.array([1.0, 0.0])
    for k in range(n):
        if k > 0:
            dt = float(t[k] - t[k - 1])
            F = np.array([[1.0, dt], [0.0, 1.0]])
            Q = q * q * np.array([[dt ** 4 / 4.0, dt ** 3 / 2.0], [dt ** 3 / 2.0, dt * dt]])
            x = F @ x
            P = F @ P @ F.T + Q
        xp[k], Pp[k] = x, P
        s = float(H @ P @ H) + r[k]
        K = P @ H / s
        x = x + K * (y[k] - x[0])
        P = P - np.outer(K, H @ P)
        xs[k], Ps[k] = x, P
    for k in range(n - 2, -1, -1):
        dt = float(t[k + 1] - t[k])
        F = np.array([[1.0, dt], [0.0, 1.0]])
        C = Ps[k] @ F.T @ np.linalg.inv(Pp[k + 1])
        xs[k] = xs[k] + C @ (xs[k + 1] - xp[k + 1])
        Ps[k] = Ps[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
    return xs[:, 0], Ps[:, 0, 0]


def smooth_along(t: np.ndarray, u: np.ndarray, sd: np.ndarray, settings: SmoothSettings | None = None
                 ) -> SmoothedTrack:
    """Robust constant-velocity smoothing of a path coordinate ``u(t)``.

    Parameters
    ----------
    t : ndarray
        Frame numbers (increasing; gaps allowed).
    u : ndarray
        Measured position along the path [px].
    sd : ndarray
        Measurement standard deviations [px] (NaN: ``settings.nan_px``).

    Returns
    -------
    SmoothedTrack
    """
    st = settings or SmoothSettings()
    t = np.asarray(t, float)
    u = np.asarray(u, float)
    sd = np.asarray(sd, float)
    r0 = np.where(np.isfinite(sd), sd, st.nan_px) ** 2 + st.floor_px ** 2
    w = np.ones_like(u)
    for _ in range(max(1, st.n_iter)):
        us, ps = _rts(t, u, r0 / w, st.accel_px)
        z = (u - us) / np.sqrt(r0)
        w_new = np.where(np.abs(z) > st.huber, st.huber / np.maximum(np.abs(z), 1e-12), 1.0)
        if np.allclose(w_new, w, rtol=1e-3, atol=1e-4):
            break
        w = w_new
    # flagged frames are dropped (zero weight) for the final pass
    out = (np.abs(z) > st.outlier) & (np.abs(u - us) >= st.min_outlier_px)
    if out.any() and (~out).sum() >= 2:
        w = np.where(out, 1e-12, w)
        us, ps = _rts(t, u, r0 / w, st.accel_px)
        z = (u - us) / np.sqrt(r0)
        out = out | ((np.abs(z) > st.outlier) & (np.abs(u - us) >= st.min_outlier_px))
    return SmoothedTrack(us, np.sqrt(np.maximum(ps, 0.0)), z, w, out)


def _direction(tip: FrameTip) -> np.ndarray | None:
    sh = np.asarray(tip.shape_xy, float)
    if sh.shape[0] < 4:
        return None
    d = sh[-1] - sh[-4]
    n = float(np.hypot(*d))
    return d / n if n > 0 else None


def smooth_tips(tips: Sequence[FrameTip], settings: SmoothSettings | None = None) -> list[FrameTip]:
    """Move every found tip along its needle to the robust smoothed track (see the module doc).

    Frames that are not ``found`` are untouched; a found frame off the track by more than
    ``settings.outlier`` standard deviations keeps ``found`` with a reason naming the offset.
    """
    st = settings or SmoothSettings()
    out = list(tips)
    idx = [k for k, tp in enumerate(tips) if tp.found and _direction(tp) is not None]
    if len(idx) < st.min_frames:
        return out
    segs, cur = [], [idx[0]]
    for k in idx[1:]:
        if tips[k].frame - tips[cur[-1]].frame > st.max_gap + 1:
            segs.append(cur)
            cur = []
        cur.append(k)
    segs.append(cur)
    for seg in segs:
        if len(seg) < st.min_frames:
            continue
        p = np.array([[tips[k].x, tips[k].y] for k in seg])
        d = np.array([_direction(tips[k]) for k in seg])
        dm = d[1:] + d[:-1]
        dm /= np.maximum(np.linalg.norm(dm, axis=1, keepdims=True), 1e-12)
        u = np.r_[0.0, np.cumsum(np.einsum("ij,ij->i", np.diff(p, axis=0), dm))]
        t = np.array([tips[k].frame for k in seg], float)
        sd = np.array([tips[k].sigma_px for k in seg], float)
        res = smooth_along(t, u, sd, st)
        r_own = np.where(np.isfinite(sd), sd, st.nan_px)
        for j, k in enumerate(seg):
            shift = float(res.u[j] - u[j])
            tp = tips[k]
            reason = tp.reason
            flagged = bool(res.outlier[j])
            if st.move != "all" and not flagged:
                continue
            if flagged:
                reason = (f"tip {-shift:+.1f} px along the needle off the smoothed track "
                          f"({abs(res.z[j]):.1f} sd; glint or clutter?), moved onto it")
            sh = np.asarray(tp.shape_xy, float).copy()
            if sh.shape[0]:
                sh[-1] = sh[-1] + shift * d[j]
            out[k] = dataclasses.replace(tp, x=float(tp.x + shift * d[j, 0]), y=float(tp.y + shift * d[j, 1]),
                                         reason=reason, shape_xy=sh, sigma_px=float(res.sd[j]))
    return out
