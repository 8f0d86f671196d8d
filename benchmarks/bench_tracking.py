"""Tracking speed at 1920x1080 grayscale on one core.

Renders a synthetic insertion (dark curved needle advancing over a textured,
unevenly lit background with noise), tracks it with ``cv2.setNumThreads(1)`` and
prints the median frames per second over the sequence; the last line is
``track_1080p_fps=<number>``.  Run: ``python benchmarks/bench_tracking.py``.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from needle_id.tracking import TipTracker, TrackerSettings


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


def main() -> None:
    cv2.setNumThreads(1)
    frames = render()
    tr = TipTracker(frames[0].shape, TrackerSettings(axis="+y", needle_width_px=6.0))
    dt = []
    found = 0
    for i, g in enumerate(frames):
        t0 = time.perf_counter()
        r = tr.process(i, g)
        dt.append(time.perf_counter() - t0)
        found += r.found
    dt = np.array(dt[5:])
    print(f"frames={len(frames)} found={found} median_ms={1e3 * np.median(dt):.2f} "
          f"p90_ms={1e3 * np.percentile(dt, 90):.2f} max_ms={1e3 * dt.max():.2f}")
    print(f"track_1080p_fps={1.0 / np.median(dt):.1f}")


if __name__ == "__main__":
    main()
