"""QA pictures of a track (contact sheet, deflection plot) and the real-footage QA run.

Regenerate the QA pictures of the public real recordings with::

    python -m needle_id.tracking.qa --real ../shared/real --out reports/tracking-real
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .sync import TrackResult


__all__ = ["contact_sheet", "deflection_plot", "run_real", "main", "PHANTOM_GRID_PITCH_MM"]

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


def _nice_ticks(lo: float, hi: float, n: int = 6) -> np.ndarray:
    """Round tick values (1, 2, 2.5, 5 x 10^k steps) covering ``[lo, hi]`` with about ``n`` ticks."""
    span = hi - lo
    raw = span / max(1, n - 1)
    mag = 10.0 ** np.floor(np.log10(raw))
    step = mag * min((m for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw), default=10.0)
    first = np.ceil(lo / step - 1e-9) * step
    return np.arange(first, hi + 1e-9 * step, step)


def _tick_label(v: float, step: float) -> str:
    digits = max(0, int(-np.floor(np.log10(step) + 1e-9))) if step < 1 else 0
    return f"{0.0 if abs(v) < 1e-12 * max(1.0, step) else v:.{digits}f}"


def _limits(v: np.ndarray) -> tuple[float, float]:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    pad = 0.05 * (hi - lo) if hi > lo else max(0.5, 0.05 * abs(lo))
    return lo - pad, hi + pad


def deflection_plot(result: TrackResult, path: str | os.PathLike, title: str = "",
                    size: tuple[int, int] = (660, 440)) -> None:
    """Save the deflection-against-depth plot: tip path coloured by quality, every 4th needle shape grey.

    Drawn with OpenCV (a few milliseconds; a matplotlib figure cost ~0.4 s per tracking
    stage); the same content as :meth:`TrackResult.plot`, which stays for interactive use.
    """
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    font, small, black, grey = cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), (191, 191, 191)
    x0, x1, y0, y1 = 62, W - 92, 46 if title else 30, H - 44
    shapes = [s for s in result.shapes_mm[::4] if len(s)]
    xs = np.concatenate([result.depth_mm] + [s[:, 0] for s in shapes])
    ys = np.concatenate([result.deflection_mm] + [s[:, 1] for s in shapes])
    (xa, xb), (ya, yb) = _limits(xs), _limits(ys)

    def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = x0 + (np.asarray(x, float) - xa) / (xb - xa) * (x1 - x0)
        v = y1 - (np.asarray(y, float) - ya) / (yb - ya) * (y1 - y0)
        return np.round(np.c_[u, v] * 8).astype(np.int32)  # 3 bits of sub-pixel precision

    for ticks, horizontal in ((_nice_ticks(xa, xb), True), (_nice_ticks(ya, yb), False)):
        step = float(ticks[1] - ticks[0]) if ticks.size > 1 else 1.0
        for t in ticks:
            if horizontal:
                u = int(round(x0 + (t - xa) / (xb - xa) * (x1 - x0)))
                cv2.line(img, (u, y0), (u, y1), (235, 235, 235), 1)
                cv2.line(img, (u, y1), (u, y1 + 4), black, 1)
                lab = _tick_label(t, step)
                (tw, _), _ = cv2.getTextSize(lab, font, small, 1)
                cv2.putText(img, lab, (u - tw // 2, y1 + 17), font, small, black, 1, cv2.LINE_AA)
            else:
                v = int(round(y1 - (t - ya) / (yb - ya) * (y1 - y0)))
                cv2.line(img, (x0, v), (x1, v), (235, 235, 235), 1)
                cv2.line(img, (x0 - 4, v), (x0, v), black, 1)
                lab = _tick_label(t, step)
                (tw, th), _ = cv2.getTextSize(lab, font, small, 1)
                cv2.putText(img, lab, (x0 - 7 - tw, v + th // 2), font, small, black, 1, cv2.LINE_AA)
    for s in shapes:
        ok = np.all(np.isfinite(s), axis=1)
        if ok.sum() >= 2:
            cv2.polylines(img, [px(s[ok, 0], s[ok, 1]).reshape(-1, 1, 2)], False, grey, 1, cv2.LINE_AA, shift=3)
    q = np.clip(np.array([t.quality for t in result.tips], float), 0.0, 1.0)
    ok = np.isfinite(result.depth_mm) & np.isfinite(result.deflection_mm)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0]
    for (u, v), qq in zip(px(result.depth_mm[ok], result.deflection_mm[ok]), q[ok]):
        cv2.circle(img, (int(u), int(v)), 20, tuple(int(c) for c in lut[int(round(255 * qq))]), -1, cv2.LINE_AA,
                   shift=3)
    cv2.rectangle(img, (x0, y0), (x1, y1), black, 1)
    # colour bar of the quality
    bx0, bx1 = x1 + 14, x1 + 26
    bar = lut[np.linspace(255, 0, y1 - y0).round().astype(int)]
    img[y0:y1, bx0:bx1] = bar[:, None, :]
    cv2.rectangle(img, (bx0, y0), (bx1, y1), black, 1)
    for t in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0):
        v = int(round(y1 - t * (y1 - y0)))
        cv2.line(img, (bx1, v), (bx1 + 3, v), black, 1)
        cv2.putText(img, f"{t:.1f}", (bx1 + 5, v + 4), font, small, black, 1, cv2.LINE_AA)
    _vertical_text(img, "quality", bx1 + 34, (y0 + y1) // 2)
    _vertical_text(img, "tip deflection [mm]", 14, (y0 + y1) // 2)
    lab = "tip depth [mm]"
    (tw, _), _ = cv2.getTextSize(lab, font, 0.45, 1)
    cv2.putText(img, lab, ((x0 + x1 - tw) // 2, H - 10), font, 0.45, black, 1, cv2.LINE_AA)
    k = result.path_curvature_per_mm()
    head = f"tip path, curvature {k:.2e} 1/mm" if np.isfinite(k) else "tip path"
    for j, line in enumerate([title, head] if title else [head]):
        (tw, _), _ = cv2.getTextSize(line, font, 0.45, 1)
        cv2.putText(img, line, ((x0 + x1 - tw) // 2, 16 + 16 * j), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def _vertical_text(img: np.ndarray, text: str, x: int, y_mid: int, scale: float = 0.45) -> None:
    """Draw ``text`` rotated by 90 degrees (reading upwards) centred at ``(x, y_mid)``."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), base = cv2.getTextSize(text, font, scale, 1)
    tile = np.full((th + base + 4, tw + 4, 3), 255, np.uint8)
    cv2.putText(tile, text, (2, th + 2), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    tile = np.ascontiguousarray(np.rot90(tile))
    h, w = tile.shape[:2]
    r0, c0 = max(0, y_mid - h // 2), max(0, x - w // 2)
    r1, c1 = min(img.shape[0], r0 + h), min(img.shape[1], c0 + w)
    img[r0:r1, c0:c1] = np.minimum(img[r0:r1, c0:c1], tile[: r1 - r0, : c1 - c0])


def run_real(real: str | os.PathLike, out: str | os.PathLike) -> dict[str, dict[str, float]]:
    """Track every public real sequence and write its QA pictures under ``out``.

    Returns per-sequence summaries (frames, found, curvature, scale).
    """
    from .driver import track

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
