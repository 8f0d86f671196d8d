"""Tracking speed at 1920x1080 grayscale on one core.

Renders a synthetic insertion (dark curved needle advancing over a textured,
unevenly lit background with noise), tracks it with ``cv2.setNumThreads(1)`` and
prints the median frames per second over the sequence and the median per-frame cost
of each step (segmentation = region-of-interest reduction, normalisation and line filter;
band tracing; centreline fit; sub-pixel tip, of which the band resampling and edge stations,
the blur measurement and the end model fit; "other" = the rest of the tracker).

Each figure is given twice: wall time, and the CPU time of the tracking thread
(``time.thread_time``), which leaves out the time the thread waits for a core on a loaded
machine; on an idle core the two agree.  The last lines are
``track_1080p_fps=<wall>`` and ``track_1080p_fps_cpu=<cpu>``.
Run: ``python benchmarks/bench_tracking.py``.

``--stage [EXPERIMENT]`` instead times one tracking stage of ``needle-id fit`` on the bundled
``datasets/demo-gelatin`` (default ``ins-v05-r1``) as the pipeline runs it (``track()`` with the
calibration and the manifest's entry point and direction): the median over 5 runs of the stage's
CPU time and per step (tracker core, of which the sub-pixel tip; the files and QA pictures;
the rest = frame decoding, clock offset, result assembly), last line ``track_stage_cpu_s=``.
For old against new, run it from both trees in one session (``PYTHONPATH``).
"""

from __future__ import annotations

import time
from collections import defaultdict

import cv2
import numpy as np

import needle_id.tracking.tip as tip_mod
import needle_id.tracking.tracker as tracker_mod
from needle_id.tracking import TipTracker, TrackerSettings

_COST: dict[str, list[float]] = defaultdict(list)
_CPU: dict[str, list[float]] = defaultdict(list)


def _timed(module: object, name: str, label: str) -> None:
    """Wrap ``module.name`` so each call adds its wall and CPU time to ``_COST[label]`` / ``_CPU[label]``."""
    fn = getattr(module, name, None)
    if fn is None:  # a step this version of the tracker does not have
        return

    def wrapper(*a, **k):  # type: ignore[no-untyped-def]
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return fn(*a, **k)
        finally:
            _COST[label].append(time.perf_counter() - t0)
            _CPU[label].append(time.thread_time() - c0)

    setattr(module, name, wrapper)


def render(n_frames: int = 120, h: int = 1080, w: int = 1920, seed: int = 0) -> list[np.ndarray]:
    """Needle entering from the top, advancing 10 px per frame, with a slight curve."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    bg = 150 + 40 * np.sin(xx / 400) * np.cos(yy / 300) + cv2.GaussianBlur(
        rng.normal(0, 20, (h, w)).astype(np.float32), (0, 0), 6)
    frames = []
    for k in range(n_frames):
        img = bg.copy()
        tip = 20 + 8 * max(0, k - 5)
        if k >= 5:
            s = np.arange(0, min(tip, h - 5), 1.0)
            x = 900 + 2e-4 * s ** 2
            pts = np.round(np.c_[x, s] * 16).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, 60.0, 6, cv2.LINE_AA, shift=4)
        img += rng.normal(0, 3, img.shape).astype(np.float32)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames


def _run(frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, int]:
    tr = TipTracker(frames[0].shape, TrackerSettings(axis="+y", needle_width_px=6.0))
    dt, dc = [], []
    found = 0
    for i, g in enumerate(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        r = tr.process(i, g)
        dt.append(time.perf_counter() - t0)
        dc.append(time.thread_time() - c0)
        found += r.found
    return np.array(dt[5:]), np.array(dc[5:]), found


def main() -> None:
    cv2.setNumThreads(1)
    frames = render()
    _run(frames[:20])  # warm-up (imports, caches)
    dt, dc, found = _run(frames)  # untimed steps: the figures that count
    print(f"frames={len(frames)} found={found} median_ms={1e3 * np.median(dt):.2f} "
          f"p90_ms={1e3 * np.percentile(dt, 90):.2f} max_ms={1e3 * dt.max():.2f} "
          f"cpu_median_ms={1e3 * np.median(dc):.2f} cpu_p90_ms={1e3 * np.percentile(dc, 90):.2f}")
    # per-step cost (a second run with the steps wrapped in timers; medians per frame)
    _timed(tracker_mod.TipTracker, "_response", "segmentation")
    _timed(tracker_mod, "trace_band", "band trace")
    _timed(tracker_mod, "fit_centerline", "centreline fit")
    _timed(tracker_mod, "refine_tip", "sub-pixel tip (total)")
    _timed(tip_mod, "_stations", "  band + edge stations")
    _timed(tip_mod, "cross_blur", "  blur across")
    _timed(tip_mod, "fit_end_local", "  end model fit")
    _timed(tracker_mod.TipTracker, "process", "frame (total)")
    _run(frames)
    frame = np.array(_CPU["frame (total)"][5:])
    top = ("segmentation", "band trace", "centreline fit", "sub-pixel tip (total)")
    other = frame - sum(np.array(_CPU[k][-len(frame):]) for k in top if len(_CPU[k]) >= len(frame))
    for label in _COST:
        print(f"step {label:24s} median_ms={1e3 * np.median(_COST[label][5:]):.2f} "
              f"cpu_median_ms={1e3 * np.median(_CPU[label][5:]):.2f} calls={len(_COST[label])}")
    print(f"step {'other (tracker)':24s} cpu_median_ms={1e3 * np.median(other):.2f}")
    print(f"track_1080p_fps={1.0 / np.median(dt):.1f}")
    print(f"track_1080p_fps_cpu={1.0 / np.median(dc):.1f}")


def stage(exp_id: str = "ins-v05-r1", n_runs: int = 5) -> None:
    """CPU time of one demo tracking stage and of its steps (module docstring)."""
    import tempfile
    import warnings
    from pathlib import Path

    import needle_id.tracking.driver as driver_mod
    from needle_id.data import open_dataset
    from needle_id.tracking import track
    from needle_id.tracking.calibration import calibrate_board

    import needle_id

    root = Path(needle_id.__file__).resolve().parents[1] / "datasets" / "demo-gelatin"  # the tree timed
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(root)
        cal = ds.calibration()
        st = cal.settings
        calib = calibrate_board(cal.images(), tuple(st["inner_corners"]), st["square_mm"], cal.plane_image())
    cam, exp = ds.manifest.camera, ds.experiment(exp_id)

    def once() -> float:
        c0 = time.thread_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            track(exp, Path(tempfile.mkdtemp()) / "track", calibration=calib, entry_mm=cam.entry_point_mm,
                  direction=cam.insertion_direction)
        return time.thread_time() - c0

    once()  # warm-up (imports, caches)
    _timed(tracker_mod.TipTracker, "process", "tracker core")
    _timed(tracker_mod, "refine_tip", "  sub-pixel tip")
    _timed(driver_mod, "_write", "files + QA pictures")
    total, steps = [], defaultdict(list)
    for _ in range(n_runs):
        _CPU.clear()
        total.append(once())
        for k, v in _CPU.items():
            steps[k].append(sum(v))
    rest = np.array(total) - np.array(steps["tracker core"]) - np.array(steps["files + QA pictures"])
    n = len(_CPU["tracker core"])
    print(f"stage {exp_id}: {n} frames, CPU per run " + " ".join(f"{t:.3f}" for t in total) + " s")
    for k, v in steps.items():
        print(f"step {k:24s} cpu_median_s={np.median(v):.3f} ({1e3 * np.median(v) / n:.2f} ms per frame)")
    print(f"step {'rest (decoding, sync)':24s} cpu_median_s={np.median(rest):.3f}")
    print(f"track_stage_cpu_s={np.median(total):.3f}")


if __name__ == "__main__":
    import sys

    cv2.setNumThreads(1)
    if "--stage" in sys.argv:
        rest_args = sys.argv[sys.argv.index("--stage") + 1:]
        stage(*rest_args[:1])
    else:
        main()
