"""The tracking stage's shortcuts change no result: the early stop of a hopeless
leading-background run, the directly formatted ``shapes.csv``, the OpenCV QA plot."""

from __future__ import annotations

import dataclasses
import json
import warnings

import cv2
import numpy as np
import pandas as pd
import pytest
from test_tracking_synthetic import _calibration, render

from needle_id.tracking import TrackerSettings, track, track_frames
from needle_id.tracking.driver import _track_frames, _write_shapes
from needle_id.tracking.qa import _nice_ticks, deflection_plot


class _Frames:
    """A video-like frame source that counts the frames it hands out."""

    is_video = True

    def __init__(self, frames: list[np.ndarray], counter: list[int]) -> None:
        self.frames, self.counter = frames, counter
        self.shape = frames[0].shape

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        for i, f in enumerate(self.frames):
            self.counter[0] += 1
            yield i, f


class _Insertion:
    """The parts of an insertion experiment :func:`track` uses."""

    def __init__(self, frames: list[np.ndarray]) -> None:
        self.frames, self.id, self.served = frames, "synthetic", [0]

    def open_frames(self) -> _Frames:
        return _Frames(self.frames, self.served)

    def frame_times(self) -> pd.DataFrame:
        return pd.DataFrame(dict(time_s=np.arange(len(self.frames)) / 10.0))

    def load_robot(self) -> pd.DataFrame:
        t = np.linspace(0.0, len(self.frames) / 10.0, 50)
        return pd.DataFrame(dict(time_s=t, position_mm=np.minimum(31.0 * t, 60.0)))


@pytest.fixture(scope="module")
def in_view():
    """Frames with the needle in view from the first frame on (a template in front of the phantom)."""
    frames, _, _ = render(n=30, seed=3)
    return frames[8:]


@pytest.fixture(scope="module")
def advancing():
    """Needle-free leading frames, then the needle advancing (tracked with the leading background)."""
    return render(n=24, seed=1)[0]


def _tracked(frames: list[np.ndarray], out, monkeypatch, stop: bool) -> tuple[dict, int]:
    """Files of :func:`track` with background ``auto`` (and frames served), with or without the stop."""
    from needle_id.tracking import driver

    with monkeypatch.context() as m:
        if not stop:
            full = driver._track_frames
            m.setattr(driver, "_track_frames", lambda src, st, n_sheet=18, give_up_below=None: full(src, st, n_sheet))
        exp = _Insertion(frames)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            track(exp, out, calibration=_calibration(), axis="+x")
    return {f: (out / f).read_bytes() for f in ("track.json", "tip_track.csv", "shapes.csv")}, exp.served[0]


@pytest.mark.parametrize("case", ["template", "no needle"])
def test_early_stop_changes_no_result(in_view, case, tmp_path, monkeypatch):
    """Needle in view from frame 0: the leading run stops at half the frames and the per-frame
    background wins; no needle at all: the retry finds no more, the stopped run is rerun in full."""
    rng = np.random.default_rng(5)
    frames = in_view if case == "template" else [
        np.clip(150 + rng.normal(0, 2, in_view[0].shape), 0, 255).astype(np.uint8) for _ in range(16)]
    ref, served_ref = _tracked(frames, tmp_path / "ref", monkeypatch, stop=False)
    got, served = _tracked(frames, tmp_path / "got", monkeypatch, stop=True)
    assert got == ref
    assert served_ref == 2 * len(frames)
    if case == "template":
        assert json.loads(got["track.json"])["background"] == "none"
        assert served < 2 * len(frames)          # the leading run stopped early
    else:
        assert json.loads(got["track.json"])["background"] == "leading"
        assert served > 2 * len(frames)          # stopped, retried, rerun in full


def test_stopped_run_bounds_the_complete_run(in_view):
    st = TrackerSettings(axis="+x", background="leading")
    full = track_frames(_Frames(in_view, [0]), st)[0]
    n_found = sum(t.found for t in full)
    assert n_found < 0.5 * len(in_view)
    for need in (0.5 * len(in_view), n_found + 1.0, n_found + 3.0):
        part, _, _, _, bound = _track_frames(_Frames(in_view, [0]), st, give_up_below=need)
        assert bound is not None and bound < need and n_found <= bound
        assert len(part) <= len(full) and [t.state for t in part] == [t.state for t in full[: len(part)]]
        if need == 0.5 * len(in_view):
            assert len(part) <= len(full) // 2 + 1
    # a need the complete run meets is never given up
    part, _, _, _, bound = _track_frames(_Frames(in_view, [0]), st, give_up_below=float(n_found))
    assert bound is None and len(part) == len(full)


def test_shapes_csv_is_what_pandas_writes(advancing, tmp_path):
    res = track(_Insertion(advancing), tmp_path / "out", calibration=_calibration(), axis="+x")
    rows = [(t.frame, k, *res.shapes_mm[j][k], *t.shape_xy[k]) for j, t in enumerate(res.tips)
            for k in range(len(res.shapes_mm[j]))]
    assert rows
    ref = pd.DataFrame(rows, columns=["frame", "sample", "depth_mm", "deflection_mm", "x_px", "y_px"]).to_csv(
        index=False, float_format="%.6g")
    assert (tmp_path / "out" / "shapes.csv").read_text() == ref
    # NaN, signed zero, large and tiny values, and an empty result
    tip = dataclasses.replace(res.tips[-1], shape_xy=np.array([[np.nan, -0.0], [1.23456789e7, 2.5e-9]]))
    odd = dataclasses.replace(res, tips=(tip,), shapes_mm=(np.array([[0.0, np.nan], [-1e-5, 123456.7]]),))
    _write_shapes(tmp_path / "odd.csv", odd)
    rows = [(tip.frame, k, *odd.shapes_mm[0][k], *tip.shape_xy[k]) for k in range(2)]
    ref = pd.DataFrame(rows, columns=["frame", "sample", "depth_mm", "deflection_mm", "x_px", "y_px"]).to_csv(
        index=False, float_format="%.6g")
    assert (tmp_path / "odd.csv").read_text() == ref
    _write_shapes(tmp_path / "empty.csv", dataclasses.replace(res, tips=(), shapes_mm=()))
    assert (tmp_path / "empty.csv").read_text() == "frame,sample,depth_mm,deflection_mm,x_px,y_px\n"


def test_deflection_plot(advancing, tmp_path):
    res = track(_Insertion(advancing), tmp_path / "out", calibration=_calibration(), axis="+x")
    deflection_plot(res, tmp_path / "d.png", title="synthetic")
    img = cv2.imread(str(tmp_path / "d.png"))
    assert img.shape == (440, 660, 3)
    assert res.found.sum() >= 15
    # the tip path is drawn in the quality colours inside the axes (not only black, grey and white)
    assert (np.ptp(img[:, :560].astype(int), axis=2) > 60).sum() > 200
    # no calibration: every depth is NaN, the plot is still written
    blank = dataclasses.replace(res, depth_mm=np.full(len(res.tips), np.nan),
                                deflection_mm=np.full(len(res.tips), np.nan), shapes_mm=tuple(
                                    np.zeros((0, 2)) for _ in res.tips))
    deflection_plot(blank, tmp_path / "blank.png")
    assert cv2.imread(str(tmp_path / "blank.png")).shape == (440, 660, 3)


@pytest.mark.parametrize("lo, hi", [(0.0, 140.0), (-13.2, 141.7), (2.71, 2.93), (-0.004, 0.019), (1e3, 1e3 + 7)])
def test_nice_ticks(lo, hi):
    t = _nice_ticks(lo, hi)
    assert 3 <= t.size <= 11 and t[0] >= lo - 1e-9 and t[-1] <= hi + 1e-9
    step = np.diff(t)
    np.testing.assert_allclose(step, step[0])
    m = step[0] / 10 ** np.floor(np.log10(step[0]))
    assert min(abs(m - v) for v in (1.0, 2.0, 2.5, 5.0, 10.0)) < 1e-9


def test_band_half_width_from_the_previous_frame_changes_no_tip(monkeypatch):
    """The sub-pixel tip's cross band starts at the previous frame's half width.

    A needle wider than announced (drawn 6 px, announced 2.5 px) made every frame widen its band in
    a second pass of resampling and edge stations; starting at the previous frame's width skips
    that pass.  The tips must be those of the two-pass rule (within 0.01 px) with about half the
    station passes.
    """
    import needle_id.tracking.tip as tip_mod
    import needle_id.tracking.tracker as tracker_mod
    from needle_id.tracking import TipTracker

    from test_tracking_glint import _render

    frames, _ = _render(False, seed=4, n=24)
    calls = [0]
    stations = tip_mod._stations

    def counted(*a, **k):
        calls[0] += 1
        return stations(*a, **k)

    monkeypatch.setattr(tip_mod, "_stations", counted)

    def run(hint: bool) -> tuple[np.ndarray, int]:
        calls[0] = 0
        refine = tip_mod.refine_tip
        if not hint:
            monkeypatch.setattr(tracker_mod, "refine_tip", lambda *a, **k: refine(*a, **{**k, "half_px": None}))
        tr = TipTracker(frames[0].shape, TrackerSettings(axis="+x", background="leading", needle_width_px=2.5))
        xy = np.array([[t.x, t.y] for t in (tr.process(i, f) for i, f in enumerate(frames))])
        monkeypatch.setattr(tracker_mod, "refine_tip", refine)
        return xy, calls[0]

    with_hint, n_hint = run(True)
    without, n_two = run(False)
    print(f"station passes {n_hint} with the previous frame's band, {n_two} without; "
          f"max tip difference {np.nanmax(np.abs(with_hint - without)):.4f} px")
    assert np.array_equal(np.isnan(with_hint), np.isnan(without))
    assert np.isfinite(with_hint).sum() >= 20
    assert np.nanmax(np.abs(with_hint - without)) <= 0.01
    assert n_two >= 1.8 * np.isfinite(with_hint[:, 0]).sum()  # the two-pass rule: 2 passes per frame
    assert n_hint <= 0.6 * n_two
