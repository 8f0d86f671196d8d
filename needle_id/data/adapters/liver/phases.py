"""Phases of a liver trial (insertion, hold, retraction) from the displacement record."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

from ....errors import DatasetError, DataWarning, ParameterError

from ._files import _PHASE_TO_KIND

__all__ = ["LiverPhases", "Phase", "PhaseDetection", "detect_phases"]


# ---------------------------------------------------------------------------
# phases
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PhaseDetection:
    """Settings of the displacement-based phase detector.

    Attributes
    ----------
    smooth_window_s : float
        Length of the Savitzky--Golay window (quadratic) used to differentiate the
        position [s].  0.2 s takes the encoder quantisation noise (~0.02 mm rms)
        down to ~0.12 mm/s rms on the velocity.
    enter_fraction : float
        A motion segment must exceed this fraction of the cruise speed somewhere.
    exit_fraction : float
        A motion segment extends while the speed stays above this fraction of the
        cruise speed (hysteresis; ``exit_fraction < enter_fraction``).  It decides
        where the insertion ends (the plateau start) and the retraction ends.
    merge_gap_s : float
        Stalls shorter than this inside a motion are bridged [s].
    min_motion_s : float
        Motion segments shorter than this are ignored [s].
    min_hold_s : float
        The hold must last at least this long [s].
    cruise_speed_m_s : float or None
        Cruise speed [m/s]; ``None`` estimates it from the data (median speed over
        the samples faster than half the 99th-percentile speed).
    """

    smooth_window_s: float = 0.2
    enter_fraction: float = 0.5
    exit_fraction: float = 0.05
    merge_gap_s: float = 0.5
    min_motion_s: float = 1.0
    min_hold_s: float = 1.0
    cruise_speed_m_s: float | None = None

    def __post_init__(self) -> None:
        if not self.smooth_window_s > 0:
            raise ParameterError(f"smooth_window_s must be > 0, got {self.smooth_window_s}")
        if not 0 < self.exit_fraction < self.enter_fraction < 1.5:
            raise ParameterError("need 0 < exit_fraction < enter_fraction < 1.5, got "
                                 f"{self.exit_fraction}, {self.enter_fraction}")
        for name in ("merge_gap_s", "min_motion_s", "min_hold_s"):
            if getattr(self, name) < 0:
                raise ParameterError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.cruise_speed_m_s is not None and not self.cruise_speed_m_s > 0:
            raise ParameterError(f"cruise_speed_m_s must be > 0, got {self.cruise_speed_m_s}")


@dataclass(frozen=True)
class Phase:
    """One phase of a trial.

    Attributes
    ----------
    name : {"insertion", "hold", "retraction"}
        Phase name.
    start_index, end_index : int
        First and last sample of the phase (inclusive; adjacent phases share their
        boundary sample).
    start_s, end_s : float
        Start and end time [s].
    start_m, end_m : float
        Stage position at the start and end [m].
    velocity_m_s : float
        Mean velocity [m/s]: the median of the smoothed derivative over the phase
        (robust to the acceleration ramps and to encoder noise).
    """

    name: str
    start_index: int
    end_index: int
    start_s: float
    end_s: float
    start_m: float
    end_m: float
    velocity_m_s: float

    @property
    def duration_s(self) -> float:
        """Phase duration [s]."""
        return self.end_s - self.start_s

    @property
    def slice(self) -> slice:
        """Index slice of the phase samples (``end_index`` included)."""
        return slice(self.start_index, self.end_index + 1)


@dataclass(frozen=True)
class LiverPhases:
    """Insertion, hold and retraction of one trial.

    Attributes
    ----------
    trial : str
        Trial name (``"DataN"``) or a free label.
    insertion, hold, retraction : Phase
        The three phases, in this order in time.
    max_depth_m : float
        Depth of the max-depth plateau [m]: the median stage position over the hold.
    cruise_speed_m_s : float
        Cruise speed used for the thresholds [m/s] (estimated or given).
    retraction_truncated : bool
        True when the record ends while the needle is still retracting.
    extra_motions : int
        Number of motion segments other than the insertion and the retraction
        (e.g. a small forward move after the retraction).
    """

    trial: str
    insertion: Phase
    hold: Phase
    retraction: Phase
    max_depth_m: float
    cruise_speed_m_s: float
    retraction_truncated: bool = False
    extra_motions: int = 0

    def __iter__(self) -> Iterator[Phase]:
        return iter((self.insertion, self.hold, self.retraction))

    def phase(self, name: str) -> Phase:
        """Return the phase called ``name`` (``insertion``, ``hold``, ``retraction``)."""
        if name not in _PHASE_TO_KIND:
            raise ParameterError(f"unknown phase {name!r}; expected one of {list(_PHASE_TO_KIND)}")
        return getattr(self, name)

    def to_pandas(self) -> pd.DataFrame:
        """One row per phase.

        Returns
        -------
        pandas.DataFrame
            Indexed by phase name, columns ``start_s, end_s, duration_s, start_m,
            end_m, velocity_m_s, start_index, end_index, max_depth_m``
            (``max_depth_m`` is the same on every row); ``attrs`` holds ``trial``,
            ``cruise_speed_m_s``, ``retraction_truncated`` and ``extra_motions``.
        """
        rows = [{"phase": p.name, "start_s": p.start_s, "end_s": p.end_s,
                 "duration_s": p.duration_s, "start_m": p.start_m, "end_m": p.end_m,
                 "velocity_m_s": p.velocity_m_s, "start_index": p.start_index,
                 "end_index": p.end_index, "max_depth_m": self.max_depth_m} for p in self]
        df = pd.DataFrame(rows).set_index("phase")
        df.attrs.update(trial=self.trial, cruise_speed_m_s=self.cruise_speed_m_s,
                        retraction_truncated=self.retraction_truncated,
                        extra_motions=self.extra_motions)
        return df


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) index pairs of the True runs of ``mask``."""
    m = np.concatenate(([False], mask, [False])).astype(np.int8)
    d = np.diff(m)
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def _motion_segments(v: np.ndarray, on: float, off: float, gap_n: int, min_n: int
                     ) -> list[tuple[int, int]]:
    """Hysteresis segments of ``v > off`` containing ``v > on``, stalls bridged."""
    runs = [(a, b) for a, b in _runs(v > off) if np.max(v[a:b + 1]) > on]
    merged: list[tuple[int, int]] = []
    for a, b in runs:
        if merged and a - merged[-1][1] - 1 <= gap_n:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    return [(a, b) for a, b in merged if b - a + 1 >= min_n]


def detect_phases(time_s: np.ndarray, position_mm: np.ndarray, *,
                  settings: PhaseDetection | None = None, trial: str = "",
                  source: object = None) -> LiverPhases:
    """Detect the insertion, hold and retraction phases from the displacement.

    Parameters
    ----------
    time_s : numpy.ndarray
        Sample times [s], strictly increasing, uniformly sampled.
    position_mm : numpy.ndarray
        Stage position [mm] (the unit of the dataset).
    settings : PhaseDetection, optional
        Detector settings; defaults to ``PhaseDetection()``.
    trial : str, optional
        Label stored in the result.
    source : object, optional
        File named in error messages and warnings.

    Returns
    -------
    LiverPhases
        The three phases (SI units).

    Raises
    ------
    DatasetError
        If no insertion, no retraction after it, or no hold of at least
        ``settings.min_hold_s`` is found.

    Warns
    -----
    DataWarning
        If the stage moves during the hold, or the position drifts off the plateau.

    Notes
    -----
    The force plays no part: puncture peaks cannot disturb the detection.
    """
    cfg = settings or PhaseDetection()
    label = str(source or trial or "phase detection")
    t = np.asarray(time_s, dtype=np.float64)
    x = np.asarray(position_mm, dtype=np.float64)
    if t.ndim != 1 or t.shape != x.shape:
        raise DatasetError(f"time and position must be 1-D of equal length, got "
                           f"{t.shape} and {x.shape}", path=source)
    n = t.size
    if n < 10:
        raise DatasetError(f"too few samples ({n}) to detect phases", path=source)
    dt = float(np.median(np.diff(t)))
    win = max(5, round(cfg.smooth_window_s / dt) | 1)  # odd, > polyorder
    if win > n:
        win = n if n % 2 else n - 1
    v = savgol_filter(x, win, 2, deriv=1, delta=dt, mode="interp")  # mm/s

    if cfg.cruise_speed_m_s is not None:
        cruise = cfg.cruise_speed_m_s * 1e3
    else:
        speed = np.abs(v)
        q = float(np.quantile(speed, 0.99))
        if not q > 0:
            raise DatasetError("the stage never moves: cannot detect phases", path=source)
        cruise = float(np.median(speed[speed > 0.5 * q]))
    on, off = cfg.enter_fraction * cruise, cfg.exit_fraction * cruise
    gap_n = round(cfg.merge_gap_s / dt)
    min_n = max(1, round(cfg.min_motion_s / dt))
    fwd = _motion_segments(v, on, off, gap_n, min_n)
    bwd = _motion_segments(-v, on, off, gap_n, min_n)
    if not fwd:
        raise DatasetError(f"no insertion found (no forward motion faster than "
                           f"{on:.3g} mm/s for {cfg.min_motion_s} s)", path=source)
    ins = max(fwd, key=lambda s: x[s[1]] - x[s[0]])
    later = [s for s in bwd if s[0] >= ins[1]]
    if not later:
        raise DatasetError("no retraction found after the insertion", path=source)
    ret = max(later, key=lambda s: x[s[0]] - x[s[1]])
    i0, i1, i2, i3 = ins[0], ins[1], ret[0], ret[1]
    # the hysteresis segment includes the last/first sample above the exit threshold;
    # the plateau starts right after the insertion and ends right before the retraction
    i1 = min(i1 + 1, i2)
    i2 = max(i2 - 1, i1)
    if t[i2] - t[i1] < cfg.min_hold_s:
        raise DatasetError(f"hold between insertion and retraction lasts "
                           f"{t[i2] - t[i1]:.3g} s < {cfg.min_hold_s} s", path=source)
    others = [s for s in fwd + bwd if s not in (ins, ret)]
    inside = [s for s in others if s[0] > i1 and s[1] < i2]
    if inside:
        warnings.warn(f"{label}: {len(inside)} motion segment(s) during the hold "
                      f"(first at t = {t[inside[0][0]]:.3f} s)", DataWarning, stacklevel=2)
    hold_x = x[i1:i2 + 1]
    depth_mm = float(np.median(hold_x))
    drift = float(np.quantile(np.abs(hold_x - depth_mm), 0.99))  # robust to glitches
    if drift > 1.0:
        warnings.warn(f"{label}: position leaves the hold plateau by {drift:.3g} mm "
                      "(99th percentile)", DataWarning, stacklevel=2)
    truncated = bool(i3 == n - 1 and -v[-1] > off)

    def _phase(name: str, a: int, b: int) -> Phase:
        return Phase(name=name, start_index=int(a), end_index=int(b),
                     start_s=float(t[a]), end_s=float(t[b]),
                     start_m=float(x[a]) * 1e-3, end_m=float(x[b]) * 1e-3,
                     velocity_m_s=float(np.median(v[a:b + 1])) * 1e-3)

    return LiverPhases(
        trial=trial,
        insertion=_phase("insertion", i0, i1),
        hold=_phase("hold", i1, i2),
        retraction=_phase("retraction", i2, i3),
        max_depth_m=depth_mm * 1e-3,
        cruise_speed_m_s=cruise * 1e-3,
        retraction_truncated=truncated,
        extra_motions=len(others),
    )
