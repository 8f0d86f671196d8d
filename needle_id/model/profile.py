"""Insertion profiles X(t) and schedules of 180-degree axial rotations."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ProfileError

__all__ = ["InsertionProfile", "RotationSchedule"]


def _readonly(a: ArrayLike) -> NDArray[np.float64]:
    arr = np.array(a, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class InsertionProfile:
    """Carrier position X(t): piecewise linear between knots, in SI units.

    The tip depth below the tissue surface equals X (the tip touches the surface
    at X = 0).  Build one with :meth:`constant_velocity` or :meth:`from_samples`.

    Attributes
    ----------
    time_s : ndarray
        Strictly increasing knot times [s], starting at 0.
    position_m : ndarray
        Carrier position at the knots [m], >= 0.
    """

    time_s: NDArray[np.float64]
    position_m: NDArray[np.float64]
    label: str = field(default="")

    def __post_init__(self) -> None:
        t, x = np.asarray(self.time_s, float), np.asarray(self.position_m, float)
        if t.ndim != 1 or x.ndim != 1 or t.size != x.size:
            raise ProfileError("profile time_s and position_m must be 1-D arrays of equal length")
        if t.size < 2:
            raise ProfileError("profile needs at least two samples")
        bad = ~np.isfinite(t) | ~np.isfinite(x)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ProfileError(f"profile sample {i} is not finite (time {t[i]!r}, position {x[i]!r})")
        dt = np.diff(t)
        if np.any(dt <= 0):
            i = int(np.flatnonzero(dt <= 0)[0]) + 1
            raise ProfileError(
                f"profile time is not strictly increasing at sample {i}: "
                f"t[{i - 1}] = {t[i - 1]!r} s, t[{i}] = {t[i]!r} s")
        if np.any(x < 0):
            i = int(np.flatnonzero(x < 0)[0])
            raise ProfileError(f"profile position at sample {i} is {x[i]!r} m; must be >= 0 "
                               "(0 = tip at the tissue surface)")
        object.__setattr__(self, "time_s", _readonly(t - t[0]))
        object.__setattr__(self, "position_m", _readonly(x))

    # ---- constructors --------------------------------------------------------
    @classmethod
    def constant_velocity(cls, velocity_m_s: float, depth_m: float) -> "InsertionProfile":
        """Insert at constant ``velocity_m_s`` from the surface to ``depth_m``."""
        if not (np.isfinite(velocity_m_s) and velocity_m_s > 0):
            raise ProfileError(f"velocity = {velocity_m_s!r} m/s: must be > 0")
        if not (np.isfinite(depth_m) and depth_m > 0):
            raise ProfileError(f"depth = {depth_m!r} m: must be > 0")
        return cls(np.array([0.0, depth_m / velocity_m_s]), np.array([0.0, depth_m]),
                   label=f"{1e3 * velocity_m_s:g} mm/s to {1e3 * depth_m:g} mm")

    @classmethod
    def from_samples(cls, time_s: ArrayLike, position_m: ArrayLike, label: str = "") -> "InsertionProfile":
        """Profile through sampled carrier positions (e.g. a robot log)."""
        return cls(np.asarray(time_s, float), np.asarray(position_m, float), label=label)

    @classmethod
    def piecewise(cls, segments: Sequence[tuple[float, float]]) -> "InsertionProfile":
        """Profile from ``(duration_s, velocity_m_s)`` segments; velocity 0 is a pause."""
        t, x = [0.0], [0.0]
        for dur, vel in segments:
            if not dur > 0:
                raise ProfileError(f"segment duration {dur!r} s: must be > 0")
            t.append(t[-1] + dur)
            x.append(x[-1] + dur * vel)
        return cls(np.array(t), np.array(x))

    # ---- queries -------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        """Total duration [s]."""
        return float(self.time_s[-1])

    @property
    def max_depth_m(self) -> float:
        """Deepest tip position [m]."""
        return float(self.position_m.max())

    @property
    def segment_velocity_m_s(self) -> NDArray[np.float64]:
        """Velocity on each knot interval [m/s]."""
        return np.diff(self.position_m) / np.diff(self.time_s)

    @property
    def max_speed_m_s(self) -> float:
        """Largest |velocity| [m/s]."""
        return float(np.abs(self.segment_velocity_m_s).max())

    def position(self, t: ArrayLike) -> NDArray[np.float64]:
        """X(t) [m]."""
        return np.interp(t, self.time_s, self.position_m)

    def velocity(self, t: ArrayLike) -> NDArray[np.float64]:
        """dX/dt [m/s]; at a knot the velocity of the interval *ending* there."""
        t = np.asarray(t, float)
        seg = np.clip(np.searchsorted(self.time_s, t, side="left") - 1, 0, self.time_s.size - 2)
        return self.segment_velocity_m_s[seg]

    def acceleration(self, t: ArrayLike) -> NDArray[np.float64]:
        """d2X/dt2 [m/s^2], finite-volume estimate from the knot velocities.

        A velocity change at a knot is spread over the half-intervals on both
        sides (so densely sampled ramps give their true acceleration and a
        single jump gives no spike), then interpolated linearly in time.
        """
        v = self.segment_velocity_m_s
        kt = self.time_s
        a = np.zeros(kt.size)
        if v.size > 1:
            dt = np.diff(kt)
            a[1:-1] = np.diff(v) / (0.5 * (dt[:-1] + dt[1:]))
        return np.interp(np.asarray(t, float), kt, a)

    def breakpoints_s(self, rel_change: float = 0.01) -> NDArray[np.float64]:
        """Interior knot times where the velocity jumps by more than ``rel_change`` of the max."""
        v = self.segment_velocity_m_s
        if v.size < 2:
            return np.empty(0)
        jump = np.abs(np.diff(v)) > rel_change * max(np.abs(v).max(), 1e-300)
        return self.time_s[1:-1][jump]

    def time_at_depth(self, depth_m: float) -> float:
        """First time the tip reaches ``depth_m`` [s]."""
        x = self.position_m
        idx = np.flatnonzero(x >= depth_m)
        if idx.size == 0:
            raise ProfileError(f"depth {1e3 * depth_m:g} mm is never reached (max {1e3 * x.max():g} mm)")
        j = int(idx[0])
        if j == 0:
            return 0.0
        x0, x1, t0, t1 = x[j - 1], x[j], self.time_s[j - 1], self.time_s[j]
        return float(t0 + (depth_m - x0) / (x1 - x0) * (t1 - t0))


@dataclass(frozen=True)
class RotationSchedule:
    """180-degree axial rotations, given by tip depth or by time (not both).

    Each rotation flips the sign of the transverse cutting force.  Rotations
    are instantaneous (the paper's robot turns in a fraction of a second).

    Attributes
    ----------
    depths_m : tuple of float
        Tip depths at which the needle is rotated [m].
    times_s : tuple of float
        Times at which the needle is rotated [s].
    initial_sign : int
        +1 (default) or -1: orientation of the bevel at entry.  -1 mirrors
        the whole insertion.
    """

    depths_m: tuple[float, ...] = ()
    times_s: tuple[float, ...] = ()
    initial_sign: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "depths_m", tuple(float(d) for d in self.depths_m))
        object.__setattr__(self, "times_s", tuple(float(d) for d in self.times_s))
        if self.depths_m and self.times_s:
            raise ProfileError("give rotations either by depth or by time, not both")
        if self.initial_sign not in (1, -1):
            raise ProfileError(f"initial_sign = {self.initial_sign!r}: must be +1 or -1")
        for name, vals in (("depth", self.depths_m), ("time", self.times_s)):
            if any(not np.isfinite(v) for v in vals):
                raise ProfileError(f"rotation {name}s must be finite")
            if any(b <= a for a, b in zip(vals, vals[1:])):
                raise ProfileError(f"rotation {name}s must be strictly increasing: {vals}")

    @classmethod
    def at_depths_mm(cls, *depths_mm: float, initial_sign: int = 1) -> "RotationSchedule":
        """Convenience constructor with depths in millimetres."""
        return cls(depths_m=tuple(1e-3 * d for d in depths_mm), initial_sign=initial_sign)

    def event_times_s(self, profile: InsertionProfile) -> NDArray[np.float64]:
        """Rotation times for ``profile``; validates that every rotation lies inside it."""
        if self.depths_m:
            out = []
            for d in self.depths_m:
                if not (0.0 < d < profile.max_depth_m):
                    raise ProfileError(
                        f"rotation depth {1e3 * d:g} mm lies outside the insertion "
                        f"(0, {1e3 * profile.max_depth_m:g}) mm")
                out.append(profile.time_at_depth(d))
            return np.array(out)
        for t in self.times_s:
            if not (0.0 < t < profile.duration_s):
                raise ProfileError(f"rotation time {t:g} s lies outside the insertion "
                                   f"(0, {profile.duration_s:g}) s")
        return np.array(self.times_s)

    def reversed(self) -> "RotationSchedule":
        """The mirrored schedule (initial bevel flipped)."""
        return RotationSchedule(self.depths_m, self.times_s, -self.initial_sign)
