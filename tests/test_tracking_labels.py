"""Tip tracking against tip positions labelled by eye on the real footage in ``../shared/real``.

Labels: ``tests/data/tip_labels.csv`` (procedure in ``docs/tracking.md``, "Labelled real
frames"); the frames themselves are read in place and never copied.  Every sequence is
tracked with the default settings (no ``--axis`` hint): the axis must come out right, no
needle may be reported before it enters, and the along-needle error is measured in both
directions of motion (advance and retraction of the video).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from _real import REAL  # tests/_real.py

LABELS = Path(__file__).resolve().parent / "data" / "tip_labels.csv"
pytestmark = [
    pytest.mark.realdata,
    pytest.mark.slow,  # ~100 s: every sequence tracked along the four axes
    pytest.mark.skipif(not (REAL / "phantom-frames").is_dir() or not (REAL / "gelatin-video").is_dir(),
                       reason=f"real recordings not found at {REAL} (see ../shared/real/README.md)"),
]
SEQUENCES = list(dict.fromkeys(pd.read_csv(LABELS).sequence)) if LABELS.exists() else []
EXPECTED_AXIS = {"gelatin-video/side_view.avi": "-x"}  # phantom sequences: +y (needle from the top)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    from needle_id.tracking import track

    out = {}
    for seq in SEQUENCES:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            res = track(REAL / seq, tmp_path_factory.mktemp("t") / "out")
        out[seq] = (res, [str(x.message) for x in w])
    return out


def _errors(res, labels: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for r in labels.itertuples():
        t = res.tips[r.frame]
        if r.state != "found":
            rows.append(dict(frame=r.frame, state=r.state, found=t.found, along=np.nan, across=np.nan,
                             direction="", sigma=np.nan, note=r.note))
            continue
        along = across = np.nan
        if t.found:
            sh = np.asarray(t.shape_xy)
            d = sh[-1] - sh[-4]
            d /= np.linalg.norm(d)
            e = np.array([t.x - r.x_px, t.y - r.y_px])
            along, across = float(e @ d), float(e @ np.array([-d[1], d[0]]))
        rows.append(dict(frame=r.frame, state=r.state, found=t.found, along=along, across=across,
                         direction=r.direction, sigma=t.sigma_px, note=r.note))
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def errors(tracked):
    lab = pd.read_csv(LABELS)
    return {seq: _errors(tracked[seq][0], g) for seq, g in lab.groupby("sequence", sort=False)}


@pytest.mark.parametrize("seq", SEQUENCES)
def test_default_settings_find_the_needle(tracked, errors, seq):
    """No axis hint: right axis, every labelled needle frame found, no phantom edge, no false positive."""
    res, notes = tracked[seq]
    assert res.info["axis"] == EXPECTED_AXIS.get(seq, "+y"), (seq, res.info["axis_evidence"])
    err = errors[seq]
    needle = err[err.state == "found"]
    assert needle.found.mean() >= 0.95, f"{seq}: detection rate {needle.found.mean():.2f}"
    none = err[err.state == "none"]
    assert not none.found.any(), f"{seq}: tip reported in {int(none.found.sum())} needle-free frames"
    counts = res.info["states"]
    assert counts["implausible"] <= 0.1 * len(res.tips), counts
    assert not any("does not advance" in n for n in notes), notes
    # the tip advances along the axis over the sequence (no static edge)
    found = res.found
    assert found.sum() >= 0.7 * (len(res.tips) - int(np.argmax(found)))
    print(f"{seq}: {counts}; along |err| median {np.nanmedian(np.abs(needle.along)):.2f} px")


def test_video_no_needle_yet_before_entry(tracked):
    res, _ = tracked["gelatin-video/side_view.avi"]
    first = int(np.argmax(res.found))
    assert 55 <= first <= 68, first
    assert all(t.state == "no needle yet" and t.reason for t in res.tips[:first])


def test_along_needle_error_against_labels(errors):
    """Median / 90th percentile of the along-needle error over all labelled needle frames.

    Measured (docs/tracking.md): median 0.79 px, 90th percentile 2.96 px (the issue's target:
    1 px / 3 px; 1.05 / 3.6 px on the axis of the raw frame, 2.3 / 7.0 px before the on-axis end
    model).  The bounds guard what is reached.
    """
    for seq, e in errors.items():
        a = np.abs(e.along.dropna().to_numpy())
        print(f"{seq}: along |error| median {np.median(a):.2f} px, p90 {np.percentile(a, 90):.2f} px, "
              f"signed median {np.median(e.along.dropna()):+.2f} px ({a.size} frames)")
    a = np.abs(pd.concat(errors.values()).along.dropna().to_numpy())
    med, p90 = float(np.median(a)), float(np.percentile(a, 90))
    print(f"along-needle |error|: median {med:.2f} px, p90 {p90:.2f} px over {a.size} frames")
    assert med <= 1.0
    assert p90 <= 3.2


#: the labelled sequences the end model's one constant (FADE_FRACTION) was chosen on; the others
#: (and the video's retraction) are held out
TUNED_ON = ("DC_0_feedbackfinal_alvo1", "DC_0_feedbackfinal_alvo3", "DC_25_feedbackfinal_alvo1",
            "DC_90_feedbackfinal_alvo1")


def test_held_out_labels(errors):
    """The error on labels the end model was not tuned on (3 phantom sequences, the retraction)."""
    held = [e for seq, e in errors.items() if seq.startswith("phantom") and not seq.endswith(TUNED_ON)]
    vid = errors["gelatin-video/side_view.avi"]
    held.append(vid[vid.direction == "retract"])
    a = np.abs(pd.concat(held).along.dropna().to_numpy())
    print(f"held-out along |error|: median {np.median(a):.2f} px, p90 {np.percentile(a, 90):.2f} px "
          f"over {a.size} frames")
    assert a.size >= 20
    assert np.median(a) <= 1.0  # measured 0.75
    assert np.percentile(a, 90) <= 3.2  # measured 2.81


def test_tip_sigma_covers_the_labels(errors):
    """``tip_sigma_px`` (fit error + where along a fade the end is seen) is an honest uncertainty.

    Measured: 1.96 sigma covers 89 % of the labels (91 % while the retraction's frame 282 had no
    end model and so no sigma; 88 % before the needle-free reference); the misses are mostly
    sharp-looking ends (sigma = the fit error only there) and frame 282.
    """
    e = pd.concat(errors.values())
    e = e[np.isfinite(e.along) & np.isfinite(e.sigma)]
    cover = float(np.mean(np.abs(e.along) <= 1.96 * e.sigma))
    print(f"1.96 tip_sigma_px covers {cover:.0%} of {len(e)} labels (median sigma {np.median(e.sigma):.2f} px)")
    assert len(e) >= 45
    assert 0.75 <= cover <= 0.99


@pytest.mark.parametrize("direction", ["advance", "retract"])
def test_video_error_in_both_directions(errors, direction):
    e = errors["gelatin-video/side_view.avi"]
    a = np.abs(e[e.direction == direction].along.dropna().to_numpy())
    print(f"video {direction}: along |error| median {np.median(a):.2f} px, p90 {np.percentile(a, 90):.2f} px")
    assert a.size >= 8
    assert np.median(a) <= 1.2  # measured 0.78 (advance) and 0.73 px (retraction)
    if direction == "retract":
        # the target holds during the retraction too (measured 2.74 px; 4.35 px while a
        # glint on the bevel made the end model refuse frames 280-282)
        assert np.percentile(a, 90) <= 3.0
    # every frame within 3.5 px but the one labelled "low confidence" (retraction frame 282: a glint
    # on the bevel over the target disc; 5.3 px short, 13 px before the glint was read as needle;
    # the label lies 3.8-6.5 px beyond its neighbours' labels moved with the shaft, docs/tracking.md)
    sure = e[(e.direction == direction) & ~e.note.fillna("").str.contains("low confidence")]
    assert np.abs(sure.along.dropna()).max() <= 3.5, sure  # measured max 3.3 (advance), 2.1 px (retraction)
    across = np.abs(e[e.direction == direction].across.dropna().to_numpy())
    assert np.median(across) <= 1.5
