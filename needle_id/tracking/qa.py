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
