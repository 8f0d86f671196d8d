"""Tracking results in mm, path curvature, and clock synchronisation with the robot log.

:class:`TrackResult` holds the per-frame tips in pixels and in the insertion frame
(depth along the insertion axis, deflection across it, mm).  :func:`estimate_clock_offset`
finds the constant offset between the camera clock and the robot clock by matching
the tracked depth to the robot position.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import pandas as pd
from scipy.optimize import minimize_scalar

from .calibration import Calibration
from .tracker import AXES, FrameTip

__all__ = ["ClockSync", "estimate_clock_offset", "TrackResult", "build_result", "circle_curvature"]


@dataclass(frozen=True)
class ClockSync:
    """Camera-to-robot clock offset: ``t_robot = t_camera + offset_s``.

    Attributes
    ----------
    offset_s : float
    depth_offset_mm : float
        Tracked depth minus robot position (entry point vs. robot zero).
    rms_mm : float
        RMS depth mismatch after alignment.
    n_frames : int
        Frames used.
    """

    offset_s: float
    depth_offset_mm: float
    rms_mm: float
    n_frames: int


def estimate_clock_offset(time_s: np.ndarray, depth_mm: np.ndarray, robot_time_s: np.ndarray,
                          robot_position_mm: np.ndarray, max_offset_s: float = 5.0) -> ClockSync:
    """Offset minimising ``depth(t) - robot(t + offset) - b`` in the least-squares sense.

    A coarse grid (1/200 of the range) then a bounded scalar refinement; ``b`` is
    solved in closed form for each offset.  NaN depths are ignored.
    """
    ok = np.isfinite(depth_mm) & np.isfinite(time_s)
    t, d = np.asarray(time_s, float)[ok], np.asarray(depth_mm, float)[ok]
    rt, rp = np.asarray(robot_time_s, float), np.asarray(robot_position_mm, float)
    if t.size < 3:
        return ClockSync(float("nan"), float("nan"), float("nan"), int(t.size))

    def cost(off: float) -> float:
        r = d - np.interp(t + off, rt, rp)
        return float(np.mean((r - r.mean()) ** 2))

    grid = np.linspace(-max_offset_s, max_offset_s, 401)
    k = int(np.argmin([cost(o) for o in grid]))
    lo, hi = grid[max(0, k - 1)], grid[min(grid.size - 1, k + 1)]
    off = float(minimize_scalar(cost, bounds=(lo, hi), method="bounded", options=dict(xatol=1e-5)).x)
    r = d - np.interp(t + off, rt, rp)
    return ClockSync(off, float(r.mean()), float(np.sqrt(cost(off))), int(t.size))


def circle_curvature(x: np.ndarray, y: np.ndarray) -> float:
    """Signed-free curvature [1/unit] of the least-squares circle through points (Kasa fit).

    Returns 0 for (numerically) straight point sets.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size < 3:
        return float("nan")
    xm, ym = x.mean(), y.mean()
    u, v = x - xm, y - ym
    A = np.c_[u, v, np.ones_like(u)]
    b = u ** 2 + v ** 2
    (a0, a1, a2), *_ = np.linalg.lstsq(A, b, rcond=None)
    r2 = a2 + 0.25 * (a0 ** 2 + a1 ** 2)
    scale = np.ptp(np.r_[u, v]) + 1e-12
    if not np.isfinite(r2) or r2 <= 0 or np.sqrt(r2) > 1e4 * scale:
        return 0.0
    return float(1.0 / np.sqrt(r2))


@dataclass(frozen=True)
class TrackResult:
    """Per-frame tip track of one sequence.

    Attributes
    ----------
    tips : tuple of FrameTip
        Pixel results.
    time_s : ndarray
        Frame times (camera clock).
    depth_mm, deflection_mm : ndarray
        Tip in the insertion frame (NaN where no tip or no calibration).
    shapes_mm : tuple of ndarray
        Needle shape samples per frame, ``(n, 2)`` of (depth, deflection) in mm.
    calibration : Calibration or None
    entry_mm, direction : ndarray
        Insertion frame in plane coordinates (mm, unit vector).
    sync : ClockSync or None
    info : dict
    """

    tips: tuple[FrameTip, ...]
    time_s: np.ndarray
    depth_mm: np.ndarray
    deflection_mm: np.ndarray
    shapes_mm: tuple[np.ndarray, ...]
    calibration: Calibration | None
    entry_mm: np.ndarray
    direction: np.ndarray
    sync: ClockSync | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def found(self) -> np.ndarray:
        """Boolean mask of frames with a tip."""
        return np.array([t.found for t in self.tips], bool)

    def to_pandas(self) -> pd.DataFrame:
        """One row per frame: ``frame, time_s, tip_depth_mm, tip_deflection_mm, tip_x_px, tip_y_px,
        quality, reason, state, tip_sigma_px`` (plus ``robot_time_s`` when synchronised)."""
        df = pd.DataFrame(dict(
            frame=[t.frame for t in self.tips], time_s=self.time_s, tip_depth_mm=self.depth_mm,
            tip_deflection_mm=self.deflection_mm, tip_x_px=[t.x for t in self.tips],
            tip_y_px=[t.y for t in self.tips], quality=[t.quality for t in self.tips],
            reason=[t.reason for t in self.tips], state=[t.state for t in self.tips],
            tip_sigma_px=[t.sigma_px for t in self.tips]))
        if self.sync is not None and np.isfinite(self.sync.offset_s):
            df["robot_time_s"] = self.time_s + self.sync.offset_s
        return df

    def path_curvature_per_mm(self, min_quality: float = 0.2) -> float:
        """Curvature of the circle fitted to the tip path in mm [1/mm]."""
        q = np.array([t.quality for t in self.tips])
        ok = self.found & (q >= min_quality)
        return circle_curvature(self.depth_mm[ok], self.deflection_mm[ok])

    def shape_curvature_per_mm(self) -> float:
        """Curvature of the circle fitted to the last frame's needle shape [1/mm]."""
        for shp in reversed(self.shapes_mm):
            if len(shp) >= 3 and np.all(np.isfinite(shp)):
                return circle_curvature(shp[:, 0], shp[:, 1])
        return float("nan")

    def plot(self, ax: Any = None) -> Any:
        """Deflection against depth (tip path and the needle shape of every 4th frame)."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6, 4))
        for shp in self.shapes_mm[::4]:
            if len(shp):
                ax.plot(shp[:, 0], shp[:, 1], color="0.75", lw=0.8)
        sc = ax.scatter(self.depth_mm, self.deflection_mm, c=[t.quality for t in self.tips], s=12,
                        cmap="viridis", vmin=0, vmax=1, zorder=3)
        ax.figure.colorbar(sc, ax=ax, label="quality")
        ax.set_xlabel("tip depth [mm]")
        ax.set_ylabel("tip deflection [mm]")
        k = self.path_curvature_per_mm()
        ax.set_title(f"tip path, curvature {k:.2e} 1/mm" if np.isfinite(k) else "tip path")
        ax.grid(alpha=0.3)
        return ax


def build_result(tips: Sequence[FrameTip], time_s: np.ndarray, calibration: Calibration | None,
                 axis: str, entry_mm: Sequence[float] | None = None,
                 direction: Sequence[float] | None = None, info: dict[str, Any] | None = None) -> TrackResult:
    """Convert pixel tips to the insertion frame.

    Without ``entry_mm`` the entry point is the needle base (first shape sample) of
    the first frame with a tip; without ``direction`` the image axis the needle
    advances along, mapped into the plane.
    """
    tips = tuple(tips)
    n = len(tips)
    nan = np.full(n, np.nan)
    if calibration is None:
        return TrackResult(tips, np.asarray(time_s, float), nan, nan.copy(), tuple(np.zeros((0, 2)) for _ in tips),
                           None, np.full(2, np.nan), np.full(2, np.nan), info=dict(info or {}))
    first = next((t for t in tips if t.found and len(t.shape_xy)), None)
    if entry_mm is None:
        base = first.shape_xy[0] if first is not None else np.array(calibration.image_size) / 2
        e = calibration.image_to_plane(np.asarray(base)[None, :])[0]
    else:
        e = np.asarray(entry_mm, float)
    if direction is None:
        base = first.shape_xy[0] if first is not None else np.array(calibration.image_size) / 2
        step = np.asarray(AXES[axis], float) * 10.0
        p = calibration.image_to_plane(np.vstack([base, base + step]))
        d = p[1] - p[0]
    else:
        d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    nrm = np.array([-d[1], d[0]])

    def frame_of(xy: np.ndarray) -> np.ndarray:
        q = calibration.image_to_plane(xy) - e
        return np.c_[q @ d, q @ nrm]

    xy = np.array([[t.x, t.y] for t in tips], float).reshape(-1, 2)
    dd = np.full((n, 2), np.nan)
    ok = np.isfinite(xy[:, 0])
    if ok.any():
        dd[ok] = frame_of(xy[ok])
    shapes = tuple(frame_of(t.shape_xy) if len(t.shape_xy) else np.zeros((0, 2)) for t in tips)
    return TrackResult(tips, np.asarray(time_s, float), dd[:, 0], dd[:, 1], shapes, calibration, e, d,
                       info=dict(info or {}))
