"""Tip tracking on the public real recordings in ``../shared/real`` (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from needle_id.tracking import TrackerSettings, build_result, open_frame_source, scale_from_grid
from needle_id.tracking import track_frames
from needle_id.tracking.qa import PHANTOM_GRID_PITCH_MM, run_real

from _real import REAL  # tests/_real.py

pytestmark = [
    pytest.mark.realdata,
    pytest.mark.skipif(not (REAL / "phantom-frames").is_dir() or not (REAL / "gelatin-video").is_dir(),
                       reason=f"real recordings not found at {REAL} (see ../shared/real/README.md)"),
]
SEQUENCES = sorted(p.name for p in (REAL / "phantom-frames").iterdir()) if (REAL / "phantom-frames").is_dir() else []


@pytest.fixture(scope="module")
def phantom():
    out = {}
    for name in SEQUENCES:
        src = open_frame_source(REAL / "phantom-frames" / name)
        tips, sheet, shape, tr = track_frames(src, TrackerSettings(axis="+y", background="none"))
        cal = scale_from_grid(sheet[min(sheet)], PHANTOM_GRID_PITCH_MM, path=name)
        out[name] = build_result(tips, np.arange(len(tips), dtype=float), cal, "+y")
    return out


@pytest.fixture(scope="module")
def video():
    src = open_frame_source(REAL / "gelatin-video" / "side_view.avi")
    tips, _, _, _ = track_frames(src, TrackerSettings(axis="-x", background="leading"))
    return tips


def _needle_visible(img: np.ndarray) -> bool:
    """Independent check: a dark run below the top bar, >= 30 px long (phantom frames)."""
    g = cv2.GaussianBlur(img, (0, 0), 2).astype(float)
    dark = g < np.median(g) - 25
    return bool(dark[60:110].any())


@pytest.mark.parametrize("name", SEQUENCES)
def test_phantom_tip_every_visible_frame(phantom, name):
    res = phantom[name]
    src = open_frame_source(REAL / "phantom-frames" / name)
    for (i, img), tip in zip(src, res.tips):
        if _needle_visible(img):
            assert tip.found, f"{name} frame {i}: needle visible but not found ({tip.reason})"
    y = np.array([t.y for t in res.tips])
    ok = np.isfinite(y)
    assert ok.sum() >= len(y) - 1
    assert np.all(np.diff(y[ok]) > 0), f"{name}: tip not advancing monotonically"


def test_phantom_curvature_order(phantom):
    k = {n: r.path_curvature_per_mm() for n, r in phantom.items()}
    print("path curvature [1/mm]:", {n: round(v, 5) for n, v in k.items()})
    scale = {n: r.calibration.mm_per_px for n, r in phantom.items()}
    assert all(0.05 < s < 0.1 for s in scale.values()), scale
    dc90 = [v for n, v in k.items() if n.startswith("DC_90")]
    dc0 = [v for n, v in k.items() if n.startswith("DC_0_")]
    assert dc90 and dc0
    assert max(dc90) < 0.6 * min(dc0)
    assert all(1 / 300 < v < 1 / 100 for v in dc0)  # natural radius ~178 mm upstream


def test_video_no_needle_first_frame(video):
    assert not video[0].found and video[0].state == "no needle yet"


def test_video_stays_on_needle(video):
    x = np.array([t.x for t in video])
    y = np.array([t.y for t in video])
    ok = np.isfinite(x)
    assert ok[80:260].all(), "needle visible but lost"
    # deepest labelled tip x = 263.5 px (tests/data/tip_labels.csv; the README's "about 281" is the shaft)
    assert np.nanmin(x) > 263.5 - 5 and np.nanmax(x) < 640
    assert np.all(np.abs(y[ok] - 290) < 8), "tip left the needle's row (old track at y~245, disc at y~230)"
    # never on the target disc (x ~ 230) nor the old track
    adv = x[70:200]
    # frames 100-106 pass a dark object below the tip: there the end model is rejected (sigma NaN)
    # and the coarse tip, up to ~9 px behind, is reported -- hence the tolerance
    assert np.all(np.diff(adv) < 10.0) and adv[-1] < adv[0] - 250, "tip path not monotone during advance"
    assert np.mean(np.diff(adv) < 3.0) > 0.95


@pytest.mark.slow
def test_real_qa_pictures(tmp_path):
    summary = run_real(REAL, tmp_path / "qa")
    for name in SEQUENCES:
        assert (tmp_path / "qa" / name / "contact_sheet.png").is_file()
        assert summary[name]["found"] >= summary[name]["frames"] - 1
    assert (tmp_path / "qa" / "gelatin-video" / "deflection.png").is_file()
