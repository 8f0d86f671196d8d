"""Tip tracking on rendered frames with known truth, calibration, sync and bad input."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from needle_id.errors import DatasetError
from needle_id.tracking import (Calibration, TipTracker, TrackerSettings, build_result, calibrate_board,
                                estimate_clock_offset, open_frame_source, scale_from_grid,
                                scale_from_points, track)

H_W = (480, 720)
MM_PER_PX = 0.15
CURV = 0.004  # deflection = 0.5 * CURV * depth^2 [mm]


def _plane_to_image() -> np.ndarray:
    """Known homography: plane mm -> image px (~0.15 mm/px, slight perspective)."""
    s = 1.0 / MM_PER_PX
    H = np.array([[s, 0.03 * s, 10.0], [-0.02 * s, s, 240.0], [2e-5, 1e-5, 1.0]])
    return H


def _to_img(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:3]


def render(n: int = 24, seed: int = 1) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Frames, true tips in px (NaN before entry) and true tips in mm (depth, deflection)."""
    rng = np.random.default_rng(seed)
    h, w = H_W
    H = _plane_to_image()
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    texture = cv2.GaussianBlur(rng.normal(0, 10, (h, w)).astype(np.float32), (0, 0), 3)
    base = 160 + 30 * np.sin(xx / 170.0) * np.cos(yy / 120.0) - 0.04 * yy + texture
    # old track: a faint static dark line; static bubbles: dark discs
    cv2.line(base, (30, 140), (700, 150), 135.0, 2, cv2.LINE_AA)
    for cx, cy, r in [(300, 330, 6), (520, 170, 5), (150, 300, 4)]:
        cv2.circle(base, (cx, cy), r, 120.0, -1, cv2.LINE_AA)
    frames, tips_px, tips_mm = [], [], []
    u_all = np.arange(-5.0, 90.0, 0.02)
    curve_mm = np.c_[u_all, 0.5 * CURV * u_all ** 2]
    curve_px = _to_img(H, curve_mm)
    for k in range(n):
        gain = 1.0 + 0.004 * k  # slow lighting change
        img = base * gain * (1 + 0.03 * k / n * (xx / w))
        u_tip = -10.0 if k < 3 else 3.0 + 3.1 * (k - 3)
        if u_tip > 0:
            sel = u_all <= u_tip
            pts = curve_px[sel]
            x0, x1 = int(max(0, pts[:, 0].min() - 8)), int(min(w, pts[:, 0].max() + 8))
            y0, y1 = int(max(0, pts[:, 1].min() - 8)), int(min(h, pts[:, 1].max() + 8))
            P = np.c_[xx[y0:y1, x0:x1].ravel(), yy[y0:y1, x0:x1].ravel()]
            dist, idx = cKDTree(pts).query(P)
            tip, prev = pts[-1], pts[-2]
            t = (tip - prev) / np.linalg.norm(tip - prev)
            along = np.where(idx == len(pts) - 1, (P - tip) @ t, -1.0)
            perp = np.where(idx == len(pts) - 1, np.abs((P - tip) @ np.array([-t[1], t[0]])), dist)
            cov = np.clip(2.5 + 0.5 - perp, 0, 1) * np.clip(0.5 - along, 0, 1)  # 5 px wide, flat end
            cov_img = np.zeros((h, w), np.float32)
            cov_img[y0:y1, x0:x1] = cov.reshape(y1 - y0, x1 - x0)
            cov_img = cv2.GaussianBlur(cov_img, (0, 0), 0.8)
            img = img * (1 - 0.55 * cov_img)
            tips_px.append(tip)
            tips_mm.append([u_tip, 0.5 * CURV * u_tip ** 2])
        else:
            tips_px.append([np.nan, np.nan])
            tips_mm.append([np.nan, np.nan])
        if k == 12:  # a bubble appears (not in the background) away from the path
            cv2.circle(img, (420, 400), 7, 100.0, -1, cv2.LINE_AA)
        img = img + rng.normal(0, 2.0, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames, np.array(tips_px, float), np.array(tips_mm, float)


@pytest.fixture(scope="module")
def rendered():
    return render()


@pytest.fixture(scope="module")
def tracked(rendered):
    frames, _, _ = rendered
    tr = TipTracker(frames[0].shape, TrackerSettings(axis="+x", background="leading"))
    return [tr.process(i, f) for i, f in enumerate(frames)]


def _calibration() -> Calibration:
    Hinv = np.linalg.inv(_plane_to_image())
    return Calibration((H_W[1], H_W[0]), Hinv / Hinv[2, 2], MM_PER_PX, "test")


def test_no_needle_before_entry(tracked):
    assert [t.state for t in tracked[:3]] == ["no needle yet"] * 3 and all(t.reason for t in tracked[:3])
    assert all(t.found for t in tracked[4:])


def test_tip_accuracy_px(rendered, tracked):
    _, tips_px, _ = rendered
    got = np.array([[t.x, t.y] for t in tracked])
    ok = np.isfinite(tips_px[:, 0]) & (np.arange(len(tracked)) >= 4)  # first entry frame: stub only
    err = np.linalg.norm(got[ok] - tips_px[ok], axis=1)
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"synthetic tip error: RMS {rms:.3f} px, max {err.max():.3f} px")
    assert rms <= 0.5


def test_tip_accuracy_mm(rendered, tracked):
    frames, _, tips_mm = rendered
    res = build_result(tracked, np.arange(len(frames)) / 10.0, _calibration(), "+x",
                       entry_mm=(0.0, 0.0), direction=(1.0, 0.0))
    ok = np.isfinite(tips_mm[:, 0]) & (np.arange(len(frames)) >= 4)
    e_defl = res.deflection_mm[ok] - tips_mm[ok, 1]
    e_depth = res.depth_mm[ok] - tips_mm[ok, 0]
    rms_defl, rms_depth = np.sqrt(np.mean(e_defl ** 2)), np.sqrt(np.mean(e_depth ** 2))
    print(f"synthetic: deflection RMS {rms_defl:.4f} mm, depth RMS {rms_depth:.4f} mm")
    assert rms_defl <= 0.1
    assert rms_depth <= 0.1
    assert res.path_curvature_per_mm() == pytest.approx(CURV, rel=0.1)
    df = res.to_pandas()
    assert list(df.columns) == ["frame", "time_s", "tip_depth_mm", "tip_deflection_mm", "tip_x_px",
                                "tip_y_px", "quality", "reason", "state", "tip_sigma_px"]


def test_clock_offset():
    rt = np.arange(0, 20, 0.002)
    rp = np.clip(5.0 * (rt - 2.0), 0, 60)
    tc = np.arange(0, 15, 0.05)
    depth = np.interp(tc + 0.37, rt, rp) + 4.0 + np.random.default_rng(0).normal(0, 0.05, tc.size)
    s = estimate_clock_offset(tc, depth, rt, rp)
    assert s.offset_s == pytest.approx(0.37, abs=0.01)
    assert s.depth_offset_mm == pytest.approx(4.0, abs=0.05)


def _board_views(tmp: Path, inner=(7, 5), sq_px=40) -> list[Path]:
    cols, rows = inner[0] + 1, inner[1] + 1
    board = np.full(((rows + 2) * sq_px, (cols + 2) * sq_px), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                board[(r + 1) * sq_px:(r + 2) * sq_px, (c + 1) * sq_px:(c + 2) * sq_px] = 0
    K = np.array([[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]])
    poses = [(0.0, 0.0, 0.0), (0.35, 0.0, 0.1), (0.0, 0.35, -0.1), (-0.3, 0.2, 0.0), (0.2, -0.3, 0.2)]
    mm_per_board_px = 10.0 / sq_px
    paths = []
    for k, (ax, ay, az) in enumerate(poses):
        R, _ = cv2.Rodrigues(np.array([ax, ay, az]))
        t = np.array([-45.0, -35.0, 320.0])
        # board pixel -> board mm -> camera -> image
        S = np.diag([mm_per_board_px, mm_per_board_px, 1.0]) @ np.array([[1, 0, -sq_px], [0, 1, -sq_px], [0, 0, 1.0]])
        Hb = K @ np.c_[R[:, 0], R[:, 1], t] @ S
        img = cv2.warpPerspective(board, Hb, (640, 480), flags=cv2.INTER_AREA, borderValue=255)
        p = tmp / f"board-{k:02d}.png"
        cv2.imwrite(str(p), cv2.GaussianBlur(img, (0, 0), 0.6))
        paths.append(p)
    return paths


def test_checkerboard_calibration(tmp_path):
    paths = _board_views(tmp_path)
    cal = calibrate_board(paths, (7, 5), 10.0, paths[0], max_error_px=1.0)
    assert cal.reprojection_error_px < 0.5
    assert 0.05 < cal.mm_per_px < 0.5
    cal.save(tmp_path / "cal.json")
    back = Calibration.load(tmp_path / "cal.json")
    assert np.allclose(back.homography, cal.homography)
    with pytest.raises(DatasetError, match="640x480"):
        back.check_image_size((1080, 1920), "frames.avi")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 200, np.uint8))
    with pytest.raises(DatasetError, match="blank.png"):
        calibrate_board(paths, (7, 5), 10.0, blank)
    with pytest.raises(DatasetError, match="only 1 of"):
        calibrate_board([paths[0]], (7, 5), 10.0, paths[0])


def test_scale_fallbacks(tmp_path):
    cal = scale_from_points((10, 10), (110, 10), 15.0, (640, 480))
    assert cal.mm_per_px == pytest.approx(0.15)
    yy, xx = np.mgrid[0:400, 0:500]
    grid = 180 - 60 * ((np.mod(xx, 12.5) < 1.5) | (np.mod(yy, 12.5) < 1.5))
    grid = cv2.GaussianBlur(grid.astype(np.float32), (0, 0), 0.8)
    g = scale_from_grid(grid, 2.0)
    assert g.info["period_px"] == pytest.approx(12.5, rel=0.01)
    assert g.mm_per_px == pytest.approx(2.0 / 12.5, rel=0.01)
    with pytest.raises(DatasetError, match="no regular grid"):
        scale_from_grid(np.random.default_rng(0).normal(100, 5, (300, 300)), 1.0, path="x.png")
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(DatasetError, match="bad.json"):
        Calibration.load(bad)


def test_track_folder_and_cli(tmp_path, rendered):
    frames, _, _ = rendered
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames[:12]):
        cv2.imwrite(str(folder / f"img{i}.png"), f)
    _calibration().save(tmp_path / "cal.json")
    from needle_id.commands import track as track_cmd

    p = argparse.ArgumentParser()
    track_cmd.add_parsers(p.add_subparsers())
    args = p.parse_args(["track", str(folder), "--out", str(tmp_path / "out"), "--axis", "+x",
                         "--calibration", str(tmp_path / "cal.json"), "--background", "leading"])
    assert args.func(args) == 0
    df = pd.read_csv(tmp_path / "out" / "tip_track.csv")
    assert len(df) == 12 and df["tip_x_px"].notna().sum() >= 8
    for name in ("contact_sheet.png", "deflection.png", "calibration.json", "track.json", "shapes.csv"):
        assert (tmp_path / "out" / name).is_file()


def test_bad_inputs(tmp_path, rendered):
    frames, _, _ = rendered
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="empty"):
        track(empty, tmp_path / "o1")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "a1.png"), frames[0])
    cv2.imwrite(str(mixed / "a2.png"), frames[1][:200, :300])
    with pytest.raises(DatasetError, match="a2.png"):
        track(mixed, tmp_path / "o2")
    assert not (tmp_path / "o2").exists()
    vid = tmp_path / "v.avi"
    wr = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"MJPG"), 10, (H_W[1], H_W[0]), False)
    for f in frames:
        wr.write(f)
    wr.release()
    data = vid.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match="cut.avi"):
        list(open_frame_source(cut))
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video" * 100)
    with pytest.raises(DatasetError, match="junk.avi"):
        open_frame_source(junk)
    Calibration.from_scale(0.1, (320, 240), "points").save(tmp_path / "small.json")
    with pytest.raises(DatasetError, match="small.json"):
        track(vid, tmp_path / "o3", calibration=tmp_path / "small.json")
