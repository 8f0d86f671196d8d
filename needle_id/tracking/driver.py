"""The ``track`` driver: frames in, ``tip_track.csv`` + ``track.json`` + QA pictures out.

The image axis the needle advances along is decided from evidence over the whole
sequence (:func:`decide_axis`), not from the first frame; every frame gets one of the
states of :data:`needle_id.tracking.tracker.STATES` with a reason, and ``track.json``
counts them and lists the warnings (ambiguous axis, a tip that does not advance,
mostly implausible frames).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import DatasetError
from ..io import atomic_output_dir, write_json
from .calibration import Calibration, scale_from_grid
from .io import open_frame_source
from .qa import contact_sheet, deflection_plot
from .sync import TrackResult, build_result, estimate_clock_offset
from .tracker import AXES, STATES, FrameTip, TipTracker, TrackerSettings, parse_axis

__all__ = ["track", "track_frames", "decide_axis", "AxisEvidence", "state_counts", "TrackingWarning",
           "AMBIGUOUS_RATIO", "MIN_ADVANCE_WIDTHS"]

#: the runner-up axis is "as likely" when its evidence is at least this fraction of the best
AMBIGUOUS_RATIO = 0.6
#: a track whose tip moves less than this many needle widths along its axis does not advance
MIN_ADVANCE_WIDTHS = 4.0


class TrackingWarning(UserWarning):
    """A tracking result that needs the user's attention (ambiguous axis, static tip, ...)."""


def track_frames(source: Any, settings: TrackerSettings, n_sheet: int = 18
                 ) -> tuple[list[FrameTip], dict[int, np.ndarray], tuple[int, int], TipTracker | None]:
    """Run the tracker over a frame source; returns tips, sheet frames, frame shape, tracker."""
    n = max(1, len(source))
    pick = set(np.linspace(0, n - 1, min(n, n_sheet)).round().astype(int).tolist())
    tracker: TipTracker | None = None
    tips, sheet = [], {}
    shape: tuple[int, int] = (0, 0)
    for i, gray in source:
        if tracker is None:
            shape = gray.shape[:2]
            tracker = TipTracker(shape, settings)
        elif gray.shape[:2] != shape:
            raise DatasetError(f"frame {i} is {gray.shape[1]}x{gray.shape[0]}, frame 0 {shape[1]}x{shape[0]}",
                               path=getattr(source, "path", None))
        tips.append(tracker.process(i, gray))
        if i in pick:
            sheet[i] = gray
    if tracker is None:
        raise DatasetError("no frames", path=getattr(source, "path", None))
    return tips, sheet, shape, tracker


def _depth_px(tips: Sequence[FrameTip], axis: str, shape: tuple[int, int]) -> np.ndarray:
    """Tip position along ``axis`` (increasing with insertion) per frame, NaN without a tip."""
    x = np.array([t.x if t.found else np.nan for t in tips])
    y = np.array([t.y if t.found else np.nan for t in tips])
    h, w = shape
    return {"+y": y, "-y": h - 1 - y, "+x": x, "-x": w - 1 - x}[axis]


@dataclasses.dataclass(frozen=True)
class AxisEvidence:
    """How well a track along one axis behaves like an advancing needle.

    ``score = found fraction x advance span [px] x path efficiency`` where the span is
    the range of the tip's position along the axis and the efficiency is
    ``span / (total |step| / 2)`` capped at 1 (an advance then a retraction is fully
    efficient; a tip jumping back and forth along a static edge is not).
    """

    axis: str
    found: int
    span_px: float
    efficiency: float
    score: float


def _evidence(tips: Sequence[FrameTip], axis: str, shape: tuple[int, int]) -> AxisEvidence:
    d = _depth_px(tips, axis, shape)
    ok = np.isfinite(d)
    n = int(ok.sum())
    if n < 2:
        return AxisEvidence(axis, n, 0.0, 0.0, 0.0)
    dd = d[ok]
    span = float(dd.max() - dd.min())
    tv = float(np.abs(np.diff(dd)).sum())
    eff = float(min(1.0, span / max(0.5 * tv, 1e-9)))
    return AxisEvidence(axis, n, span, eff, n / len(tips) * span * eff)


def decide_axis(open_source: Callable[[], Any], settings: TrackerSettings
                ) -> tuple[str, list[AxisEvidence], list[FrameTip], dict[int, np.ndarray], tuple[int, int],
                           TipTracker]:
    """Track the sequence along each of the four image axes and keep the best-evidenced one.

    Returns the axis, the evidence of every axis (best first) and the chosen run's
    tips, sheet frames, shape and tracker.
    """
    runs = {}
    for a in AXES:
        tips, sheet, shape, tracker = track_frames(open_source(), dataclasses.replace(settings, axis=a))
        runs[a] = (tips, sheet, shape, tracker)
    ev = sorted((_evidence(r[0], a, r[2]) for a, r in runs.items()), key=lambda e: -e.score)
    best = ev[0].axis
    return (best, ev, *runs[best])


def state_counts(tips: Sequence[FrameTip]) -> dict[str, int]:
    """Number of frames in each state (every state listed, zeros included)."""
    c = Counter(t.state for t in tips)
    return {s: int(c.get(s, 0)) for s in STATES}


def _mark_static(tips: list[FrameTip], axis: str, shape: tuple[int, int], width_px: float,
                 robot_travel_px: float | None) -> tuple[list[FrameTip], str | None]:
    """Flag the found frames ``implausible`` when the tip does not advance along its axis."""
    d = _depth_px(tips, axis, shape)
    ok = np.isfinite(d)
    if ok.sum() < 5:
        return tips, None
    span = float(np.nanmax(d) - np.nanmin(d))
    need = MIN_ADVANCE_WIDTHS * width_px
    if robot_travel_px is not None:
        need = max(need, 0.2 * robot_travel_px)
    if span >= need:
        return tips, None
    msg = (f"the tip does not advance along the axis {axis}: it moves {span:.1f} px over {int(ok.sum())} "
           f"frames (at least {need:.0f} px expected{' from the robot travel' if robot_travel_px else ''}); "
           "a static edge, not the needle? Give --axis if the needle advances another way")
    out = [dataclasses.replace(t, x=np.nan, y=np.nan, state="implausible", reason="tip does not advance along "
                               "the axis (static edge?)") if t.found else t for t in tips]
    return out, msg


def track(input: Any, out_dir: str | os.PathLike, calibration: Calibration | str | os.PathLike | None = None,
          axis: str | None = None, *, grid_pitch_mm: float | None = None, background: str = "auto",
          settings: TrackerSettings | None = None, entry_mm: Sequence[float] | None = None,
          direction: Sequence[float] | None = None) -> TrackResult:
    """Track the needle tip in a video, an image folder or an ``insertion`` experiment.

    Parameters
    ----------
    input : path or experiment
        Video file, folder of images, or an object with ``open_frames()``,
        ``frame_times()`` and ``load_robot()``.
    out_dir : path
        Result folder, written atomically: ``tip_track.csv``, ``shapes.csv``,
        ``track.json``, ``calibration.json`` (if calibrated), ``contact_sheet.png``,
        ``deflection.png``.
    calibration : Calibration or path to its JSON, optional
    axis : str, optional
        Image direction the needle advances in (``+x``, ``-x``, ``+y``, ``-y``); default:
        decided from the whole sequence (:func:`decide_axis`); an ambiguous decision
        gives a :class:`TrackingWarning` naming the ``--axis`` to give.
    grid_pitch_mm : float, optional
        Without ``calibration``: calibrate the scale from the grid behind the phantom.
    background : {"auto", "leading", "none"}
        ``auto``: ``none`` for image folders, ``leading`` otherwise.
    settings : TrackerSettings, optional
    entry_mm, direction : sequence of float, optional
        Insertion frame in plane mm (e.g. the manifest's ``[camera]`` section).

    Raises
    ------
    DatasetError
        Unreadable or truncated input, mixed frame sizes, empty folder, or a
        calibration made for another resolution (each naming the file).
    """
    robot = times = None
    if isinstance(input, (str, os.PathLike)):
        def reopen() -> Any:
            return open_frame_source(input)
        name = str(input)
    else:
        reopen = input.open_frames
        name = str(getattr(input, "id", "experiment"))
        times = np.asarray(input.frame_times()["time_s"], float)
        robot = input.load_robot()
    source = reopen()
    auto = background == "auto"
    if auto:
        background = "none" if not getattr(source, "is_video", True) else "leading"
    st = settings or TrackerSettings()
    st = dataclasses.replace(st, axis=parse_axis(axis) if axis else st.axis, background=background)
    cal_path = None
    if isinstance(calibration, (str, os.PathLike)):
        cal_path = Path(calibration)
        calibration = Calibration.load(cal_path)
    notes: list[str] = []

    def run(s: TrackerSettings) -> tuple[Any, ...]:
        if parse_axis(s.axis) != "auto":
            tips, sheet, shape, tracker = track_frames(reopen(), s)
            return tips, sheet, shape, tracker, None
        a, ev, tips, sheet, shape, tracker = decide_axis(reopen, s)
        return tips, sheet, shape, tracker, ev

    tips, sheet, shape, tracker, evidence = run(st)
    if auto and background == "leading" and sum(t.found for t in tips) < 0.5 * len(tips):
        # the needle is already in view in the leading frames (e.g. a template in front
        # of the phantom): those frames are no background, so model each frame on its own
        st2 = dataclasses.replace(st, background="none")
        again = run(st2)
        if sum(t.found for t in again[0]) > sum(t.found for t in tips):
            (tips, sheet, shape, tracker, evidence), st = again, st2
    assert tracker is not None
    if evidence is not None:
        best, second = evidence[0], evidence[1]
        if best.score <= 0.0:
            notes.append("axis undecided: no axis shows an advancing needle; give --axis (+x, -x, +y or -y)")
        elif second.score >= AMBIGUOUS_RATIO * best.score:
            notes.append(f"axis ambiguous: {best.axis} (evidence {best.score:.0f}) vs {second.axis} "
                         f"({second.score:.0f}); chose {best.axis}; give --axis {best.axis} or --axis "
                         f"{second.axis} to decide")
    if calibration is not None:
        calibration.check_image_size(shape, cal_path or name)
    elif grid_pitch_mm is not None:
        calibration = scale_from_grid(sheet[min(sheet)], grid_pitch_mm, path=name)
    travel_px = None
    if robot is not None and calibration is not None:
        pos = robot["position_mm"].to_numpy(float)
        travel_px = float(np.nanmax(pos) - np.nanmin(pos)) / calibration.mm_per_px
    tips, static = _mark_static(tips, tracker.axis or "+y", shape, st.needle_width_px, travel_px)
    if static:
        notes.append(static)
    counts = state_counts(tips)
    if counts["implausible"] > 0.5 * len(tips):
        notes.append(f"most frames are implausible ({counts['implausible']} of {len(tips)}): the track is not "
                     "trustworthy (needle-id track exits with status 3)")
    for n in notes:
        warnings.warn(TrackingWarning(f"{name}: {n}"), stacklevel=2)
    if times is None:
        fps = float(getattr(source, "fps", 0.0) or 0.0)
        times = np.arange(len(tips)) / fps if fps > 0 else np.full(len(tips), np.nan)
    if times.size != len(tips):
        raise DatasetError(f"frame_times has {times.size} rows for {len(tips)} frames", path=name)
    info = dict(input=name, axis=tracker.axis, background=tracker.mode, downsample=tracker.f,
                settings=dataclasses.asdict(st), states=counts, warnings=notes,
                axis_evidence=None if evidence is None else [dataclasses.asdict(e) for e in evidence])
    res = build_result(tips, times, calibration, tracker.axis or "+y", entry_mm, direction, info=info)
    if robot is not None:
        res = dataclasses.replace(res, sync=estimate_clock_offset(
            res.time_s, res.depth_mm, robot["time_s"].to_numpy(), robot["position_mm"].to_numpy()))
    _write(res, out_dir, calibration, sheet, name)
    return res


def _write(res: TrackResult, out_dir: str | os.PathLike, calibration: Calibration | None,
           sheet: dict[int, np.ndarray], name: str) -> None:
    import pandas as pd

    tips = res.tips
    with atomic_output_dir(out_dir) as tmp:
        res.to_pandas().to_csv(tmp / "tip_track.csv", index=False, float_format="%.6g")
        rows = [(t.frame, k, *res.shapes_mm[j][k], *t.shape_xy[k]) for j, t in enumerate(tips)
                for k in range(len(res.shapes_mm[j]))]
        pd.DataFrame(rows, columns=["frame", "sample", "depth_mm", "deflection_mm", "x_px", "y_px"]).to_csv(
            tmp / "shapes.csv", index=False, float_format="%.6g")
        if calibration is not None:
            calibration.save(tmp / "calibration.json")
        found = res.found
        write_json(tmp / "track.json", dict(
            res.info, n_frames=len(tips), n_found=int(found.sum()),
            first_found=int(np.argmax(found)) if found.any() else None,
            path_curvature_per_mm=res.path_curvature_per_mm(), shape_curvature_per_mm=res.shape_curvature_per_mm(),
            mm_per_px=None if calibration is None else calibration.mm_per_px,
            clock_sync=None if res.sync is None else dataclasses.asdict(res.sync)))
        contact_sheet(sheet, res, tmp / "contact_sheet.png")
        deflection_plot(res, tmp / "deflection.png", title=Path(name).name)
