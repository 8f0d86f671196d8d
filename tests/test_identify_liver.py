"""Tests of the liver analysis (needle_id.identify.liver) on the 39 ex-vivo human liver trials.

The real-data tests read ``../shared/real/liver-axial-force`` and are skipped when it is
absent; the synthetic puncture-detector tests always run.

Ranges are set from the data (all 39 trials, default settings): friction per unit
length 7.0-15.7 N/m (median 11 N/m); 1-13 punctures per trial (median 8 in liver 1,
4 in liver 2; 251 in total); SLS RMSE below Kelvin-Voigt in 39/39 holds.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from _real import REAL as _REAL_ROOT

from needle_id.identify.liver import (
    QUANTITIES,
    PunctureDetector,
    analyse_liver,
    detect_punctures,
)

REAL = _REAL_ROOT / "liver-axial-force"
needs_real = pytest.mark.skipif(
    not REAL.is_dir(),
    reason=f"real liver dataset not found at {REAL} (see ../shared/real/README.md)")


# ---------------------------------------------------------------------------
# synthetic puncture detector
# ---------------------------------------------------------------------------
def _trace(seed: int = 1):
    """1 kHz, 10 s: rising baseline + noise; three known drops and one too small."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, 10, 1e-3)
    x = 5e-3 * t
    f = 0.3 + 8.0 * x                      # friction-like rise
    truth = [(2.0, 0.30), (5.0, 0.10), (7.5, 0.60)]  # (time of the peak, drop)
    for tp, drop in truth:
        load = (t > tp - 0.6) & (t <= tp)
        f[load] += drop * (t[load] - (tp - 0.6)) / 0.6   # build-up before the puncture
        fall = (t > tp) & (t <= tp + 0.05)
        f[fall] += drop * (1 - (t[fall] - tp) / 0.05)    # drops within 50 ms
    bump = (t > 3.5) & (t <= 3.52)
    f[bump] += 0.02                                       # below the threshold
    f += rng.normal(0.0, 0.008, t.size)
    f[rng.integers(0, t.size, 30)] += rng.choice([-0.1, 0.1], 30)  # isolated spikes
    return t, x, f, truth


def test_detector_finds_known_drops():
    t, x, f, truth = _trace()
    p = detect_punctures(t, f, x)
    assert len(p) == len(truth), p
    for (tp, drop), (_, r) in zip(truth, p.iterrows()):
        assert abs(r.time_s - tp) < 0.02
        assert r.drop_N == pytest.approx(drop, rel=0.15, abs=0.02)
        assert r.depth_mm == pytest.approx(5.0 * tp, abs=0.1)
        assert r.drop_duration_s <= 0.2
    assert p.attrs["threshold_N"] >= 0.05


def test_detector_mask_and_threshold():
    t, x, f, _ = _trace(2)
    assert len(detect_punctures(t, f, x, mask=t < 6.0)) == 2
    assert len(detect_punctures(t, f, x, detector=PunctureDetector(min_drop_N=0.2))) == 2
    smooth = 0.3 + 0.1 * t + np.random.default_rng(3).normal(0, 0.008, t.size)
    assert len(detect_punctures(t, smooth)) == 0


# ---------------------------------------------------------------------------
# real data
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def analysis(tmp_path_factory):
    if not REAL.is_dir():
        pytest.skip(f"real liver dataset not found at {REAL}")
    out = tmp_path_factory.mktemp("liver") / "out"
    return analyse_liver(REAL, out), out




@pytest.mark.realdata
@needs_real
def test_all_trials_analysed(analysis):
    res, out = analysis
    df = res.to_pandas()
    assert len(df) == 39
    assert (df["status"] == "ok").all(), df.loc[df["status"] != "ok", "reason"].to_dict()
    assert res.failures().empty
    for name in ("trials.csv", "punctures.csv", "summary.csv", "summary.md", "report.md",
                 "parameters.json", "summary_boxplots.png", "example_trial.png", "punctures.png"):
        assert (out / name).is_file(), name
    assert len(pd.read_csv(out / "trials.csv")) == 39


@pytest.mark.realdata
@needs_real
def test_friction_per_length_plausible(analysis):
    df = analysis[0].to_pandas()
    q = df["friction_N_per_m"]
    assert (q > 5.0).all() and (q < 20.0).all(), q.describe()   # measured 7.0-15.7 N/m
    assert 9.0 < q.median() < 13.0
    assert (df["friction_rmse_N"] < 0.2).all()


@pytest.mark.realdata
@needs_real
def test_punctures_counted(analysis):
    res = analysis[0]
    n = res.to_pandas()["n_punctures"]
    assert (n >= 1).sum() >= 35            # measured: 39/39, 1..13 per trial
    assert n.max() <= 20
    p = res.punctures()
    assert len(p) == n.sum()
    assert (p["drop_N"] >= 0.05).all()
    assert p["depth_mm"].between(0, 86).all()


@pytest.mark.realdata
@needs_real
def test_relaxation_sls_beats_kv(analysis):
    df = analysis[0].to_pandas()
    better = int((df["sls_rmse_N"] < df["kv_rmse_N"]).sum())
    assert better >= 35                    # measured 39/39
    assert (df["sls_tau_s"] > 0).all()
    assert df["relaxed_fraction"].between(0, 1).all()


@pytest.mark.realdata
@needs_real
def test_not_identifiable_and_summary(analysis):
    res, out = analysis
    names = {p.name: p for p in res.not_identifiable}
    for key in ("limiting_crack_speed_m_s", "crack_exponent_m"):
        assert names[key].value is None and not names[key].identifiable
    doc = json.loads((out / "parameters.json").read_text())
    for key in ("limiting_crack_speed_m_s", "crack_exponent_m"):
        assert doc["not_identifiable"][key]["value"] is None
    assert len(doc["provenance"]["inputs"]) == 39 * 3
    assert "not identifiable" in (out / "summary.md").read_text()
    s = res.summary()
    assert list(s.index) == [1, 2]
    for q in QUANTITIES:
        for suffix in ("median", "iqr", "q25", "q75"):
            assert f"{q}_{suffix}" in s.columns
    assert (s["n_ok"] == [20, 19]).all()
    assert np.isfinite(s["friction_N_per_m_median"]).all()
    assert (s["friction_N_per_m_iqr"] >= 0).all()
    assert list(res.summary(None).index) == ["all"]


@pytest.mark.realdata
@needs_real
def test_broken_trial_recorded(tmp_path):
    root = tmp_path / "liver"
    for name in ("Data0", "Data1", "Data2", "Data20"):
        shutil.copytree(REAL / name, root / name)
    # Data1: a non-numeric force value; Data2: invalid JSON metadata
    lines = (root / "Data1" / "time_force.csv").read_text().splitlines()
    lines[500] = "0.5,abc"
    (root / "Data1" / "time_force.csv").write_text("\n".join(lines) + "\n")
    (root / "Data2" / "Data2.json").write_text("{not json")
    res = analyse_liver(root, tmp_path / "out")
    df = res.to_pandas()
    assert df.loc["Data1", "status"] == "failed" and "non-numeric" in df.loc["Data1", "reason"]
    assert df.loc["Data2", "status"] == "failed" and "JSON" in df.loc["Data2", "reason"]
    assert (df.loc[["Data0", "Data20"], "status"] == "ok").all()
    s = res.summary()
    assert s.loc[1, "n_ok"] == 1 and s.loc[1, "n_failed"] == 2 and s.loc[2, "n_ok"] == 1
    assert math.isfinite(s.loc[1, "friction_N_per_m_median"])
    assert "Data1" in (tmp_path / "out" / "report.md").read_text()
