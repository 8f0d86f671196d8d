"""Camera tip tracking of the needle: calibration, segmentation, tip, sync, QA.

Main entry point :func:`track` (video, image folder or ``insertion`` experiment
to ``tip_track.csv`` + QA pictures).  See ``docs/tracking.md``.
"""

from .calibration import Calibration, calibrate_board, grid_period_px, scale_from_grid, scale_from_points
from .io import FrameSource, open_frame_source
from .driver import TrackingWarning, decide_axis, state_counts, track, track_frames
from .qa import contact_sheet, deflection_plot, run_real
from .sync import ClockSync, TrackResult, build_result, circle_curvature, estimate_clock_offset
from .tracker import STATES, FrameTip, TipTracker, TrackerSettings

__all__ = [
    "track", "track_frames", "decide_axis", "state_counts", "TrackingWarning", "STATES", "TrackResult", "TrackerSettings", "TipTracker", "FrameTip",
    "Calibration", "calibrate_board", "scale_from_points", "scale_from_grid", "grid_period_px",
    "ClockSync", "estimate_clock_offset", "build_result", "circle_curvature",
    "open_frame_source", "FrameSource",
    "contact_sheet", "deflection_plot", "run_real",
]
