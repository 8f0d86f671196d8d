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


if __name__ == "__main__":
    main()
