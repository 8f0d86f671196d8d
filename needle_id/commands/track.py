"""Sub-command ``track``: camera tip tracking of a video, image folder or experiment."""

from __future__ import annotations

import argparse

from ._common import positive_float

__all__ = ["add_parsers"]


def _cmd_track(args: argparse.Namespace) -> int:
    from ..tracking import track
    from ..tracking.tracker import TrackerSettings

    settings = TrackerSettings(needle_width_px=args.needle_width)
    res = track(args.input, args.out, calibration=args.calibration, axis=args.axis,
                grid_pitch_mm=args.grid_pitch, background=args.background, settings=settings)
    n = int(res.found.sum())
    k = res.path_curvature_per_mm()
    print(f"tracked {n} of {len(res.tips)} frames -> {args.out}"
          + (f"; path curvature {k:.3g} 1/mm" if k == k else ""))
    return 0


def add_parsers(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``track INPUT --out DIR [--calibration FILE] [--axis ...]``."""
    p = sub.add_parser("track", help="track the needle tip in camera frames",
                       description="Track the needle tip in a video file or a folder of images; writes "
                                   "tip_track.csv, shapes.csv, track.json and QA pictures (atomically).")
    p.add_argument("input", metavar="INPUT", help="video file or folder of images")
    p.add_argument("--out", required=True, metavar="DIR", help="result folder (written atomically)")
    p.add_argument("--calibration", metavar="FILE", default=None, help="calibration JSON (needle-id format)")
    p.add_argument("--axis", default=None, choices=("auto", "+x", "-x", "+y", "-y", "right", "left", "down", "up"),
                   help="image direction the needle advances in (default: auto)")
    p.add_argument("--grid-pitch", type=positive_float("grid-pitch"), default=None, metavar="MM",
                   help="without --calibration: scale from the grid behind the phantom, pitch in mm")
    p.add_argument("--background", choices=("auto", "leading", "none"), default="auto",
                   help="background model (default: none for image folders, leading frames otherwise)")
    p.add_argument("--needle-width", type=positive_float("needle-width"), default=5.0, metavar="PX",
                   help="approximate needle width in pixels (default 5)")
    p.set_defaults(func=_cmd_track)
