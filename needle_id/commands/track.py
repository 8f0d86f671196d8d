"""Sub-command ``track``: camera tip tracking of a video, image folder or experiment."""

from __future__ import annotations

import argparse

from ._common import positive_float

__all__ = ["add_parsers"]


def _cmd_track(args: argparse.Namespace) -> int:
    from ..tracking import track
    from ..tracking.tracker import TrackerSettings

    from pathlib import Path

    settings = TrackerSettings(needle_width_px=args.needle_width)
    source, calibration, extra = args.input, args.calibration, {}
    if (Path(args.input) / "manifest.toml").exists():
        # an insertion experiment of a dataset: calibration and insertion frame from the manifest
        from ..data import open_dataset
        from ..errors import DatasetError
        from ..tracking.calibration import calibrate_board

        ds = open_dataset(args.input)
        if not args.experiment:
            ids = ", ".join(e.id for e in ds.experiments(kind="insertion"))
            raise DatasetError(f"give --experiment ID for a dataset; insertions: {ids}", path=ds.root)
        source = ds.experiment(args.experiment)
        if source.kind != "insertion":
            raise DatasetError(f"experiment '{source.id}' is a {source.kind} experiment, not an insertion",
                               path=ds.root)
        if calibration is None and ds.calibration() is not None:
            cal = ds.calibration()
            st = cal.settings
            calibration = calibrate_board(cal.images(), tuple(st["inner_corners"]), float(st["square_mm"]),
                                          cal.plane_image(), board=st.get("board", "checkerboard"))
        cam = ds.manifest.camera
        extra = dict(entry_mm=cam.entry_point_mm, direction=cam.insertion_direction)
    import sys
    import warnings

    from ..tracking import TrackingWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrackingWarning)  # printed below, once, from track.json's list
        res = track(source, args.out, calibration=calibration, axis=args.axis,
                    grid_pitch_mm=args.grid_pitch, background=args.background, settings=settings, **extra)
    n = int(res.found.sum())
    k = res.path_curvature_per_mm()
    counts = res.info.get("states", {})
    print(f"tracked {n} of {len(res.tips)} frames -> {args.out} (axis {res.info.get('axis')})"
          + (f"; path curvature {k:.3g} 1/mm" if k == k else ""))
    print("  " + ", ".join(f"{state}: {c}" for state, c in counts.items()))
    for note in res.info.get("warnings", []):
        print(f"needle-id: warning: {note}", file=sys.stderr)
    # most frames implausible: the track is not to be trusted (results are still written)
    return 3 if counts.get("implausible", 0) > 0.5 * len(res.tips) else 0


def add_parsers(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``track INPUT --out DIR [--calibration FILE] [--axis ...]``."""
    p = sub.add_parser("track", help="track the needle tip in camera frames",
                       description="Track the needle tip in a video file, a folder of images or an insertion experiment of a dataset; writes "
                                   "tip_track.csv, shapes.csv, track.json and QA pictures (atomically). Prints the count of "
                                   "each frame state; exits 3 (results still written) when most frames are implausible.")
    p.add_argument("input", metavar="INPUT",
                   help="video file, folder of images, or a dataset folder (with --experiment)")
    p.add_argument("--experiment", metavar="ID", default=None,
                   help="insertion experiment of the dataset INPUT (calibrated from its calibration images)")
    p.add_argument("--out", required=True, metavar="DIR", help="result folder (written atomically)")
    p.add_argument("--calibration", metavar="FILE", default=None, help="calibration JSON (needle-id format)")
    p.add_argument("--axis", default=None, choices=("auto", "+x", "-x", "+y", "-y", "right", "left", "down", "up"),
                   help="image direction the needle advances in (default: decided from the motion over the whole sequence)")
    p.add_argument("--grid-pitch", type=positive_float("grid-pitch"), default=None, metavar="MM",
                   help="without --calibration: scale from the grid behind the phantom, pitch in mm")
    p.add_argument("--background", choices=("auto", "leading", "none"), default="auto",
                   help="background model (default: none for image folders, leading frames otherwise)")
    p.add_argument("--needle-width", type=positive_float("needle-width"), default=5.0, metavar="PX",
                   help="approximate needle width in pixels (default 5)")
    p.set_defaults(func=_cmd_track)
