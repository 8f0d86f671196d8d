"""The one frame reader (needle_id.data.frames), the end model and the per-frame states."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from needle_id.data import FrameSource as DataFrameSource
from needle_id.data.frames import FrameSource
from needle_id.errors import DatasetError
from needle_id.tracking import STATES, FrameTip, TrackingWarning, open_frame_source, state_counts, track
from needle_id.tracking.tipmodel import cross_blur, fit_end_local, ramp_profile


def test_one_reader_for_data_and_tracking(tmp_path):
    for i in (1, 2, 10, 11, 3):
        img = np.full((40, 50), 10 * i, np.uint8)
        cv2.imwrite(str(tmp_path / f"img{i}.png"), img)
    assert DataFrameSource is FrameSource
    src = open_frame_source(tmp_path)
    assert isinstance(src, FrameSource)
    assert [f.name for f in src.files] == ["img1.png", "img2.png", "img3.png", "img10.png", "img11.png"]
    assert [int(g[0, 0]) for _, g in src] == [10, 20, 30, 100, 110]
    assert src.shape == (40, 50) and len(src) == 5 and not src.is_video


def _video(path, n=12):
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48), False)
    for i in range(n):
        wr.write(np.full((48, 64), 20 * (i % 10), np.uint8))
    wr.release()


def test_damaged_input_is_a_named_error(tmp_path):
    vid = tmp_path / "v.avi"
    _video(vid)
    assert len(list(FrameSource(vid))) == len(FrameSource(vid)) == 12
    cut = tmp_path / "cut.avi"
    data = vid.read_bytes()
    cut.write_bytes(data[: int(0.8 * len(data))])
    with pytest.raises(DatasetError, match="cut.avi") as info:
        list(FrameSource(cut))
    assert "truncated" in str(info.value) or "cannot open" in str(info.value)
    folder = tmp_path / "f"
    folder.mkdir()
    cv2.imwrite(str(folder / "a1.png"), np.zeros((20, 20), np.uint8))
    (folder / "a2.png").write_bytes(b"not a png" * 10)
    with pytest.raises(DatasetError, match="a2.png"):
        list(FrameSource(folder))
    with pytest.raises(DatasetError, match="single image"):
        FrameSource(folder / "a1.png")


def test_states_and_quality():
    t = FrameTip(0, np.nan, np.nan, 0.0, "tip contrast at noise level", state="implausible")
    assert not t.found and t.state == "implausible"
    assert FrameTip(1, 3.0, 4.0, 0.5, "").found
    with pytest.raises(ValueError):
        FrameTip(2, np.nan, np.nan, 0.0, "x", state="maybe")
    c = state_counts([t, FrameTip(1, 3.0, 4.0, 0.5, "")])
    assert list(c) == list(STATES) and c["found"] == 1 and c["implausible"] == 1 and c["lost"] == 0


@pytest.mark.parametrize("taper", [0.0, 6.0, 25.0])
def test_end_model_recovers_sharp_and_fading_ends(taper):
    """Noisy profiles made by another route (sampled ramp, blurred by a discrete kernel).

    The shaft level and the level ahead are estimated from the profile itself (far behind and
    far ahead of the end), as the tracker does; only the window around the fall is fitted.
    """
    rng = np.random.default_rng(3)
    fine = np.arange(-40, 100, 0.05)
    errs, sds, tapers, vis = [], [], [], []
    for _ in range(40):
        e = 30.0 + rng.uniform(-1, 1)
        u = np.clip((e - fine) / taper, 0, 1) if taper else (fine < e).astype(float)
        k = np.exp(-0.5 * (np.arange(-200, 201) * 0.05 / 1.3) ** 2)
        ub = np.convolve(u, k / k.sum(), mode="same")
        x = np.arange(-20, 60, 1.0)
        p = 80.0 * np.interp(x, fine, ub) + 4.0 + rng.normal(0, 2.0, x.size)
        level, zero = np.median(p[x < e - taper - 6]), np.median(p[x > e + 6])
        half = x[np.argmax(p < 0.5 * (level + zero))]
        win = (x >= half - taper - 2) & (x <= e + 10)
        f = fit_end_local(x[win], p[win], level, zero, 1.3, half - 2, e + 6, sample_px=1.0, fraction=0.15)
        errs.append(f.end - e)
        sds.append(f.sd)
        tapers.append(f.taper)
        vis.append(f.visible - (e - 0.15 * taper))
        assert f.visible == pytest.approx(f.end - 0.15 * f.taper)
    errs = np.array(errs)
    assert abs(np.mean(errs)) < 0.35
    assert np.std(errs) < 0.8
    assert np.median(tapers) == pytest.approx(taper, abs=0.25 * taper + 0.5)
    if taper == 0.0:  # noise alone does not grow a fade
        assert np.mean(np.array(tapers) == 0.0) >= 0.9
    # the standard error (of the visible end e - 0.15 L) is of the right size (not a coverage
    # proof: 40 draws)
    assert abs(np.mean(vis)) < 0.35
    assert 0.3 < np.std(vis) / np.median(sds) < 3.0


def test_cross_blur():
    x = np.arange(-12, 12.01, 0.5)
    fine = np.arange(-20, 20, 0.01)
    box = (np.abs(fine) < 3.0).astype(float)
    k = np.exp(-0.5 * (np.arange(-400, 401) * 0.01 / 1.5) ** 2)
    prof = np.interp(x, fine, np.convolve(box, k / k.sum(), mode="same")) * 50 + 3
    assert cross_blur(x, prof, 6.0) == pytest.approx(1.5, abs=0.25)
    assert ramp_profile(np.array([0.0, 100.0]), 50.0, 10.0, 1.0) == pytest.approx([1.0, 0.0], abs=1e-6)


def test_static_edge_is_flagged_and_cli_exits_3(tmp_path, capsys):
    """A dark stub that never advances is no needle: implausible frames, a warning, exit code 3."""
    from needle_id.cli import main

    rng = np.random.default_rng(0)
    folder = tmp_path / "static"
    folder.mkdir()
    for i in range(12):
        img = np.full((240, 320), 170.0) + rng.normal(0, 2, (240, 320))
        cv2.line(img, (160, 0), (162, 60), 60, 5, cv2.LINE_AA)  # same stub in every frame
        cv2.imwrite(str(folder / f"f{i}.png"), np.clip(img, 0, 255).astype(np.uint8))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = track(folder, tmp_path / "out")
    assert res.info["states"]["found"] == 0
    assert res.info["states"]["implausible"] >= 10
    assert any(issubclass(x.category, TrackingWarning) and "does not advance" in str(x.message) for x in w)
    assert main(["track", str(folder), "--out", str(tmp_path / "cli")]) == 3
    out = capsys.readouterr()
    assert "implausible: " in out.out and "does not advance" in out.err


def test_list_images_natural_order_like_the_frame_source(tmp_path):
    """Calibration folders (``list_images``) and frame folders (``FrameSource``) share one order."""
    from needle_id.data.loaders import list_images

    for name in ("img10.png", "img2.png", "IMG3.jpg", "img1.png", "img11.tif"):
        cv2.imwrite(str(tmp_path / name), np.full((8, 8), 100, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    names = [p.name for p in list_images(tmp_path)]
    assert names == ["img1.png", "img2.png", "IMG3.jpg", "img10.png", "img11.tif"]  # not img10 before img2
    assert names == [p.name for p in FrameSource(tmp_path).files]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="no images"):
        list_images(empty)


def test_ambiguous_axis_is_said_and_names_the_flag(tmp_path, capsys):
    """Two equally advancing needles (from the top and from the left): no axis is better evidenced.

    ``track`` warns that the axis is ambiguous and names both ``--axis`` flags; the command
    line prints the same warning on stderr.
    """
    from needle_id.cli import main

    rng = np.random.default_rng(1)
    folder = tmp_path / "two"
    folder.mkdir()
    for i in range(14):
        img = np.full((240, 320), 170.0) + rng.normal(0, 2, (240, 320))
        d = 30 + 12 * i
        cv2.line(img, (100, 0), (100, min(d, 230)), 60, 5, cv2.LINE_AA)  # along +y
        cv2.line(img, (0, 180), (min(d, 300), 180), 60, 5, cv2.LINE_AA)  # along +x, same advance
        cv2.imwrite(str(folder / f"f{i}.png"), np.clip(img, 0, 255).astype(np.uint8))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = track(folder, tmp_path / "out")
    msgs = [str(x.message) for x in w if issubclass(x.category, TrackingWarning)]
    amb = [m for m in msgs if "axis ambiguous" in m]
    assert amb, msgs
    assert "--axis +y" in amb[0] and "--axis +x" in amb[0]
    ev = {e["axis"]: e["score"] for e in res.info["axis_evidence"]}
    assert min(ev["+x"], ev["+y"]) >= 0.6 * max(ev.values())
    assert main(["track", str(folder), "--out", str(tmp_path / "cli")]) == 0
    err = capsys.readouterr().err
    assert "needle-id: warning:" in err and "axis ambiguous" in err and "--axis" in err
    # with the flag given there is nothing to decide and no warning
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = track(folder, tmp_path / "given", axis="+y")
    assert res.info["axis"] == "+y" and res.info["axis_source"] == "given"
    assert not any("ambiguous" in str(x.message) for x in w)


@pytest.mark.parametrize("mode", ["none", "leading"])
def test_region_of_interest_response_is_the_full_frame_one(mode):
    """While tracking only a box is reduced and normalised: inside it the line response is that of
    the whole frame (the illumination blur's reach is included around the box; without that margin
    the bright panel beside the box shifts the response by ~4 %)."""
    from needle_id.tracking import TipTracker, TrackerSettings

    rng = np.random.default_rng(5)
    h, w = 960, 1440  # downsampling factor 2
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    bg = 150 + 40 * np.sin(xx / 300) * np.cos(yy / 200)
    bg[:, 830:900] += 90  # a bright panel beside the box, within the reach of the illumination blur
    frame = bg + rng.normal(0, 3, (h, w))
    cv2.line(frame, (700, 0), (760, 600), 60, 6, cv2.LINE_AA)
    gray = np.clip(frame, 0, 255).astype(np.uint8)
    tr = TipTracker((h, w), TrackerSettings(axis="+y", background=mode))
    tr.mode = mode
    if mode == "leading":
        tr.bg.update(tr._response(np.clip(bg, 0, 255).astype(np.uint8))[0])
    box = (0, 320, 330, 400)  # working pixels (r0, r1, c0, c1) around the needle
    _, full, _ = tr._response(gray)
    _, roi, _ = tr._response(gray, box)
    inner = (slice(box[0], box[1]), slice(box[2], box[3]))
    scale = float(full[inner].max())
    assert scale > 0
    print(f"{mode}: max |ROI - full| / max = {np.max(np.abs(roi[inner] - full[inner])) / scale:.4f}")
    assert np.max(np.abs(roi[inner] - full[inner])) < 0.02 * scale
    assert not roi[:, :250].any()  # nothing computed far outside the box
