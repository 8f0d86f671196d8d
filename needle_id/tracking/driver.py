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

__all__ = ["track", "track_frames", "decide_axis", "axis_from_direction", "AxisEvidence", "state_counts", "TrackingWarning",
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
    tips, sheet, shape, tracker, _ = _track_frames(source, settings, n_sheet)
    return tips, sheet, shape, tracker


def _track_frames(source: Any, settings: TrackerSettings, n_sheet: int = 18, give_up_below: float | None = None
                  ) -> tuple[list[FrameTip], dict[int, np.ndarray], tuple[int, int], TipTracker | None, int | None]:
    """:func:`track_frames`, stopping early once fewer than ``give_up_below`` frames can still be found.

    The last item is ``None`` for a complete run, else the largest number of found
    frames the complete run could have had (found so far plus the frames not tracked).
    """
    n = max(1, len(source))
    pick = set(np.linspace(0, n - 1, min(n, n_sheet)).round().astype(int).tolist())
    tracker: TipTracker | None = None
    tips, sheet = [], {}
    shape: tuple[int, int] = (0, 0)
    found = 0
    for i, gray in source:
        if tracker is None:
            shape = gray.shape[:2]
            tracker = TipTracker(shape, settings)
        elif gray.shape[:2] != shape:
            raise DatasetError(f"frame {i} is {gray.shape[1]}x{gray.shape[0]}, frame 0 {shape[1]}x{shape[0]}",
                               path=getattr(source, "path", None))
        tips.append(tracker.process(i, gray))
        found += tips[-1].found
        if i in pick:
            sheet[i] = gray
        if give_up_below is not None and found + (len(source) - len(tips)) < give_up_below:
            return tips, sheet, shape, tracker, found + len(source) - len(tips)
    if tracker is None:
        raise DatasetError("no frames", path=getattr(source, "path", None))
    return tips, sheet, shape, tracker, None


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


def axis_from_direction(calibration: Calibration, direction: Sequence[float], shape: tuple[int, int]) -> str | None:
    """Image axis of an insertion direction given in plane mm (the manifest's ``[camera]``).

    The direction is mapped to the image through the calibration's local Jacobian at the
    image centre; ``None`` when it runs diagonally (neither image axis dominates by 2:1).
    """
    h, w = shape
    c = np.array([[0.5 * w, 0.5 * h], [0.5 * w + 10.0, 0.5 * h], [0.5 * w, 0.5 * h + 10.0]])
    q = calibration.image_to_plane(c)
    J = np.c_[q[1] - q[0], q[2] - q[0]] / 10.0  # plane mm per image px (columns: d/dx, d/dy)
    try:
        d = np.linalg.solve(J, np.asarray(direction, float))
    except np.linalg.LinAlgError:
        return None
    ax, ay = abs(d[0]), abs(d[1])
    if max(ax, ay) < 2.0 * min(ax, ay):
        return None
    return ("+x" if d[0] > 0 else "-x") if ax > ay else ("+y" if d[1] > 0 else "-y")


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

    def run(s: TrackerSettings, give_up_below: float | None = None) -> tuple[Any, ...]:
        """Tips, sheet, shape, tracker, axis evidence and ``None`` (or, when the run gave up
        early, the largest number of found frames the complete run could have had)."""
        if parse_axis(s.axis) != "auto":
            tips, sheet, shape, tracker, bound = _track_frames(reopen(), s, give_up_below=give_up_below)
            return tips, sheet, shape, tracker, None, bound
        a, ev, tips, sheet, shape, tracker = decide_axis(reopen, s)
        return tips, sheet, shape, tracker, ev, None

    axis_source = "given" if parse_axis(st.axis) != "auto" else "evidence"
    if parse_axis(st.axis) == "auto" and isinstance(calibration, Calibration) and direction is not None \
            and getattr(source, "shape", None):
        # the manifest states the insertion direction: with a calibration that fixes the image axis
        known = axis_from_direction(calibration, direction, tuple(source.shape))
        if known is not None:
            st, axis_source = dataclasses.replace(st, axis=known), "insertion_direction"
    retry = auto and background == "leading"
    # a leading-background run that can no longer find half of the frames is retried below
    # anyway: stop it there (it is rerun in full only if the retry might not beat it)
    tips, sheet, shape, tracker, evidence, bound = run(st, 0.5 * len(source) if retry else None)
    if retry and (bound is not None or sum(t.found for t in tips) < 0.5 * len(tips)):
        # the needle is already in view in the leading frames (e.g. a template in front
        # of the phantom): those frames are no background, so model each frame on its own
        st2 = dataclasses.replace(st, background="none")
        again = run(st2)
        n_again = sum(t.found for t in again[0])
        if bound is not None and n_again <= bound:
            tips, sheet, shape, tracker, evidence, bound = run(st)   # the stopped run, in full
        if n_again > sum(t.found for t in tips):
            (tips, sheet, shape, tracker, evidence, _), st = again, st2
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
    info = dict(input=name, axis=tracker.axis, axis_source=axis_source, background=tracker.mode, downsample=tracker.f,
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
    tips = res.tips
    with atomic_output_dir(out_dir) as tmp:
        res.to_pandas().to_csv(tmp / "tip_track.csv", index=False, float_format="%.6g")
        _write_shapes(tmp / "shapes.csv", res)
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


def _g6(v: float) -> str:
    return "" if v != v else "%.6g" % v  # NaN as an empty field (pandas' na_rep)


def _write_shapes(path: Path, res: TrackResult) -> None:
    """``shapes.csv``: one row per shape sample, ``frame, sample, depth_mm, deflection_mm, x_px, y_px``.

    The bytes of ``pandas.DataFrame.to_csv(index=False, float_format="%.6g")`` of those
    rows, formatted directly (pandas' per-value formatter cost ~0.1 s per insertion).
    """
    lines = ["frame,sample,depth_mm,deflection_mm,x_px,y_px"]
    for j, t in enumerate(res.tips):
        mm = np.asarray(res.shapes_mm[j], float).reshape(-1, 2).tolist()
        px = np.asarray(t.shape_xy, float).reshape(-1, 2).tolist()
        lines.extend(f"{t.frame},{k},{_g6(a)},{_g6(b)},{_g6(x)},{_g6(y)}"
                     for k, ((a, b), (x, y)) in enumerate(zip(mm, px)))
    with open(path, "w", newline="") as f:
        f.write("\n".join(lines) + "\n")
