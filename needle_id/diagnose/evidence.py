"""Streams of evidence beyond tip deflection, for the joint likelihood of a candidate.

A recording holds more than the tracked tip deflection: the camera also measures
the tip *depth* (its insertion length in pixels -> mm), which against the robot's
logged depth at the frame times is a direct check of the camera scale and the
camera-robot clock; the force/torque sensor measures the base force Fx, Fy and
torque Mz during the insertion.  A :class:`StreamSeries` is one such stream of one
condition: mean and repeat spread on a depth grid.

Streams (``STREAMS``):

``depth_error_m``  camera tip depth minus the robot's depth at the frame's time
                   stamp [m], on the deflection's depth grid (the tracker's depth);
``Fx_N``, ``Fy_N``, ``Mz_Nm``  base force and torque against the robot's depth.

The model side (what a candidate predicts for a stream) is
:meth:`needle_id.diagnose.model_adapter.ExtendedModel.predict_stream`; the joint
scoring is in :mod:`needle_id.diagnose.attribution` (docs/diagnosis.md, section 3).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from ..errors import ParameterError
from ..identify.problem import InsertionCondition

__all__ = ["STREAMS", "FORCE_STREAMS", "StreamSeries", "pooled_floor", "by_stream", "recorded_streams"]

#: stream name -> SI unit
STREAMS: dict[str, str] = {"depth_error_m": "m", "Fx_N": "N", "Fy_N": "N", "Mz_Nm": "N m"}
FORCE_STREAMS = ("Fx_N", "Fy_N", "Mz_Nm")


@dataclass(frozen=True, eq=False)
class StreamSeries:
    """One stream of one condition: mean over repeats and repeat spread on a depth grid.

    Attributes
    ----------
    stream : str
        One of :data:`STREAMS`.
    condition : InsertionCondition
    grid_m : ndarray
        Depth grid [m] (tracker depth for ``depth_error_m``, robot depth for forces).
    mean, std : ndarray
        Mean over the repeats and their sample standard deviation (SI unit of the stream).
    n_repeats : int
    """

    stream: str
    condition: InsertionCondition
    grid_m: NDArray
    mean: NDArray
    std: NDArray
    n_repeats: int
    repeats: NDArray = field(repr=False, default_factory=lambda: np.empty((0, 0)))

    def __post_init__(self) -> None:
        if self.stream not in STREAMS:
            raise ParameterError(f"unknown stream {self.stream!r}; known: {', '.join(STREAMS)}")
        if not (np.shape(self.grid_m) == np.shape(self.mean) == np.shape(self.std)):
            raise ParameterError(f"stream {self.stream!r} of {self.condition.name!r}: grid, mean and std differ in shape")

    @classmethod
    def from_repeats(cls, stream: str, condition: InsertionCondition,
                     repeats: Sequence[tuple[ArrayLike, ArrayLike]], grid_m: ArrayLike) -> "StreamSeries":
        """Resample repeated (depth, value) records on ``grid_m`` (clipped to their common range) and average."""
        curves = []
        for d, v in repeats:
            d, v = np.asarray(d, float), np.asarray(v, float)
            ok = np.isfinite(d) & np.isfinite(v)
            o = np.argsort(d[ok])
            curves.append((d[ok][o], v[ok][o]))
        if not curves:
            raise ParameterError(f"stream {stream!r} of {condition.name!r}: no repeats")
        lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
        g = np.asarray(grid_m, float)
        g = g[(g >= lo) & (g <= hi)]
        if g.size < 3:
            raise ParameterError(f"stream {stream!r} of {condition.name!r}: fewer than 3 grid points in range")
        rep = np.array([np.interp(g, d, v) for d, v in curves])
        std = rep.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros_like(g)
        return cls(stream, condition, g, rep.mean(axis=0), std, len(curves), rep)


def pooled_floor(series: Sequence[StreamSeries], names: set[str] | None = None) -> float:
    """RMS repeat spread of ``series`` (restricted to conditions ``names``); 0 when empty."""
    s = [x.std for x in series if names is None or x.condition.name in names]
    return float(np.sqrt(np.mean(np.concatenate(s) ** 2))) if s else 0.0


def by_stream(series: Sequence[StreamSeries]) -> Mapping[str, list[StreamSeries]]:
    """Group ``series`` by stream name (insertion order)."""
    out: dict[str, list[StreamSeries]] = {}
    for x in series:
        out.setdefault(x.stream, []).append(x)
    return out


def recorded_streams(dataset: Any, fit_dir: Path, measurements: Sequence[Any]) -> tuple[list[StreamSeries], list[str]]:
    """The other streams of a recorded dataset: the depth stream and the base forces, per condition.

    * ``depth_error_m``: from each insertion's tracked tip path of ``needle-id fit``
      (``stages/track-<id>/track/tip_track.csv``): the camera's tip depth minus the robot's
      position at the frame's robot time, on the condition's deflection grid;
    * ``Fx_N``, ``Fy_N``, ``Mz_Nm``: the force/torque record against the robot's depth
      (advancing part) on a 1 mm grid from 3 mm to 3 mm short of the final depth.

    Returns the series and messages for streams that could not be built (the
    diagnosis then scores without them).
    """
    from ..pipeline.insertions import condition_of
    from ..reports.validation import measured_forces

    by_cond: dict[str, list] = {}
    for exp in dataset.experiments(kind="insertion"):
        by_cond.setdefault(condition_of(exp).name, []).append(exp)
    out: list[StreamSeries] = []
    msgs: list[str] = []
    for m in measurements:
        c, exps = m.condition, by_cond.get(m.condition.name, [])
        if not exps:
            continue
        grid = np.arange(3e-3, c.depth_m - 3e-3 + 1e-12, 1e-3)
        try:
            rec = [measured_forces(e, grid) for e in exps]
            for col in FORCE_STREAMS:
                out.append(StreamSeries.from_repeats(col, c, [(grid, r[col]) for r in rec], grid))
        except Exception as exc:  # a missing or bad force file: score without it
            msgs.append(f"force stream of {c.name!r} left out: {type(exc).__name__}: {exc}")
        reps = []
        for e in exps:
            p = Path(fit_dir) / "stages" / f"track-{e.id}" / "track" / "tip_track.csv"
            if not p.exists():
                continue
            tr = pd.read_csv(p)
            tr = tr[tr["state"] == "found"] if "state" in tr else tr
            if "robot_time_s" not in tr or len(tr) < 3:
                continue
            rb = e.load_robot()
            x = 1e-3 * np.interp(tr["robot_time_s"].to_numpy(float), rb["time_s"].to_numpy(float),
                                 rb["position_mm"].to_numpy(float))
            d = 1e-3 * tr["tip_depth_mm"].to_numpy(float)
            reps.append((d, d - x))
        if len(reps) >= 2:
            try:
                out.append(StreamSeries.from_repeats("depth_error_m", c, reps, m.depth_m))
            except ParameterError as exc:
                msgs.append(f"depth stream of {c.name!r} left out: {exc}")
    return out, msgs
