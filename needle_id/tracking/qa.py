"""The ``track`` driver, its QA pictures, and the real-footage QA run.

Regenerate the QA pictures of the public real recordings with::

    python -m needle_id.tracking.qa --real ../shared/real --out reports/tracking-real
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from ..errors import DatasetError
from ..io import atomic_output_dir, write_json
from .calibration import Calibration, scale_from_grid
from .io import open_frame_source
from .sync import TrackResult, build_result, estimate_clock_offset
from .tracker import TipTracker, TrackerSettings, parse_axis

__all__ = ["track", "track_frames", "contact_sheet", "deflection_plot", "run_real", "main",
           "PHANTOM_GRID_PITCH_MM"]

#: pitch of the grid paper behind the public phantom frames (1 mm squares: 14.2-14.7 px)
PHANTOM_GRID_PITCH_MM = 1.0


def contact_sheet(frames: dict[int, np.ndarray], result: TrackResult, path: str | os.PathLike,
                  columns: int = 6, width: int = 320) -> None:
    """Save frames with the detected centreline (green) and tip (red circle) drawn."""
    by_frame = {t.frame: t for t in result.tips}
    tiles = []
    for i in sorted(frames):
        im = cv2.cvtColor(frames[i], cv2.COLOR_GRAY2BGR)
        f = width / im.shape[1]
        im = cv2.resize(im, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        t = by_frame.get(i)
        if t is not None and t.found:
            pts = np.round(np.asarray(t.shape_xy) * f * 8).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(im, [pts], False, (0, 220, 0), 1, cv2.LINE_AA, shift=3)
            cv2.circle(im, (int(round(t.x * f * 8)), int(round(t.y * f * 8))), 48, (0, 0, 255), 1,
                       cv2.LINE_AA, shift=3)
        label = f"{i}: " + (f"q={t.quality:.2f}" if t is not None and t.found else (t.reason if t else ""))
        cv2.putText(im, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 60, 0), 1, cv2.LINE_AA)
        tiles.append(im)
    if not tiles:
        return
    h = max(t.shape[0] for t in tiles)
    tiles = [cv2.copyMakeBorder(t, 0, h - t.shape[0], 0, 0, cv2.BORDER_CONSTANT) for t in tiles]
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[k:k + columns]) for k in range(0, len(tiles), columns)]
    cv2.imwrite(str(path), np.vstack(rows))


def deflection_plot(result: TrackResult, path: str | os.PathLike, title: str = "") -> None:
    """Save the deflection-against-depth plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    result.plot(ax)
    if title:
        ax.set_title(f"{title}\n{ax.get_title()}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def track_frames(source: Any, settings: TrackerSettings, n_sheet: int = 18
                 ) -> tuple[list[Any], dict[int, np.ndarray], tuple[int, int], TipTracker | None]:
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
        Image direction the needle advances in (``+x``, ``-x``, ``+y``, ``-y``); default auto.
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
        source = open_frame_source(input)
        name = str(input)
    else:
        source = input.open_frames()
        name = str(getattr(input, "id", "experiment"))
        times = np.asarray(input.frame_times()["time_s"], float)
        robot = input.load_robot()
    auto = background == "auto"
    if auto:
        background = "none" if not getattr(source, "is_video", True) else "leading"
    st = settings or TrackerSettings()
    st = dataclasses.replace(st, axis=parse_axis(axis) if axis else st.axis, background=background)
    cal_path = None
    if isinstance(calibration, (str, os.PathLike)):
        cal_path = Path(calibration)
        calibration = Calibration.load(cal_path)
    tips, sheet, shape, tracker = track_frames(source, st)
    if auto and background == "leading" and sum(t.found for t in tips) < 0.5 * len(tips):
        # the needle is already in view in the leading frames (e.g. a template in front
        # of the phantom): those frames are no background, so model each frame on its own
        again = open_frame_source(input) if isinstance(input, (str, os.PathLike)) else input.open_frames()
        st2 = dataclasses.replace(st, background="none")
        tips2, sheet2, shape2, tracker2 = track_frames(again, st2)
        if sum(t.found for t in tips2) > sum(t.found for t in tips):
            tips, sheet, shape, tracker, st = tips2, sheet2, shape2, tracker2, st2
    if calibration is not None:
        calibration.check_image_size(shape, cal_path or name)
    elif grid_pitch_mm is not None:
        calibration = scale_from_grid(sheet[min(sheet)], grid_pitch_mm, path=name)
    if times is None:
        fps = float(getattr(source, "fps", 0.0) or 0.0)
        times = np.arange(len(tips)) / fps if fps > 0 else np.full(len(tips), np.nan)
    if times.size != len(tips):
        raise DatasetError(f"frame_times has {times.size} rows for {len(tips)} frames", path=name)
    res = build_result(tips, times, calibration, tracker.axis or "+y", entry_mm, direction,
                       info=dict(input=name, axis=tracker.axis, background=tracker.mode,
                                 downsample=tracker.f, settings=dataclasses.asdict(st)))
    if robot is not None:
        res = dataclasses.replace(res, sync=estimate_clock_offset(
            res.time_s, res.depth_mm, robot["time_s"].to_numpy(), robot["position_mm"].to_numpy()))
    with atomic_output_dir(out_dir) as tmp:
        res.to_pandas().to_csv(tmp / "tip_track.csv", index=False, float_format="%.6g")
        rows = [(t.frame, k, *res.shapes_mm[j][k], *t.shape_xy[k]) for j, t in enumerate(res.tips)
                for k in range(len(res.shapes_mm[j]))]
        import pandas as pd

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
    return res


def run_real(real: str | os.PathLike, out: str | os.PathLike) -> dict[str, dict[str, float]]:
    """Track every public real sequence and write its QA pictures under ``out``.

    Returns per-sequence summaries (frames, found, curvature, scale).
    """
    real, out = Path(real), Path(out)
    summary: dict[str, dict[str, float]] = {}
    for seq in sorted((real / "phantom-frames").iterdir()):
        if seq.is_dir():
            r = track(seq, out / seq.name, axis="+y", grid_pitch_mm=PHANTOM_GRID_PITCH_MM)
            summary[seq.name] = dict(frames=len(r.tips), found=int(r.found.sum()),
                                     curvature_per_mm=r.path_curvature_per_mm(),
                                     mm_per_px=r.calibration.mm_per_px if r.calibration else float("nan"))
    video = real / "gelatin-video" / "side_view.avi"
    r = track(video, out / "gelatin-video", axis="-x")
    xs = np.array([t.x for t in r.tips])
    summary["gelatin-video"] = dict(frames=len(r.tips), found=int(r.found.sum()),
                                    tip_x_min_px=float(np.nanmin(xs)), tip_x_max_px=float(np.nanmax(xs)))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m needle_id.tracking.qa --real DIR --out DIR``."""
    p = argparse.ArgumentParser(prog="python -m needle_id.tracking.qa", description=__doc__.splitlines()[0])
    p.add_argument("--real", required=True, help="folder with phantom-frames/ and gelatin-video/")
    p.add_argument("--out", required=True, help="output folder for the QA pictures")
    args = p.parse_args(argv)
    for name, s in run_real(args.real, args.out).items():
        print(name, ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items()))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
