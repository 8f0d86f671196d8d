"""Tests of the ex-vivo human liver dataset adapter (de Jong & Dankelman 2017).

The real-data tests read ``../shared/real/liver-axial-force`` (next to the repository)
and are skipped when it is absent.  The detector tests on synthetic signals always run.

Tolerances are set from the data (all 39 trials, measured with the default detector):
insertion velocity 5.035-5.050 mm/s, retraction -4.961 to -4.942 mm/s, plateau depth
85.32-85.39 mm except Data14 (84.49 mm), hold 60.8-61.5 s (liver 1) and 55.9-56.3 s
(liver 2), hold force falling from 0.61-1.44 N to 0.19-0.76 N, mean retraction force
-1.13 to -0.59 N.
"""

from __future__ import annotations

import hashlib
import shutil
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from needle_id.data.adapters.liver import (
    LiverExperiment,
    LiverPhases,
    PhaseDetection,
    detect_phases,
    open_liver_dataset,
)
from needle_id.errors import DatasetError, DataWarning, NeedleIdError, ParameterError

pytestmark = pytest.mark.realdata

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "real" / "liver-axial-force"
needs_real = pytest.mark.skipif(
    not REAL.is_dir(),
    reason=f"real liver dataset not found at {REAL} (see ../shared/real/README.md)")

CRUISE_MM_S = 5.0


# ---------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------
@pytest.fixture(scope="session")
def dataset():
    if not REAL.is_dir():
        pytest.skip(f"real liver dataset not found at {REAL}")
    return open_liver_dataset(REAL)


@pytest.fixture(scope="session")
def summary(dataset) -> pd.DataFrame:
    """Phases and force statistics of all 39 sampled trials (read once per session)."""
    rows = []
    for tr in dataset:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ph = tr.phases()
            ex = tr.experiments()
        hold, ret = ex["relaxation"], ex["friction"]
        n = 1000  # 1 s at 1 kHz
        rows.append({
            "name": tr.name, "liver": tr.liver, "phases": ph,
            "ins_v_mm_s": ph.insertion.velocity_m_s * 1e3,
            "ret_v_mm_s": ph.retraction.velocity_m_s * 1e3,
            "depth_mm": ph.max_depth_m * 1e3,
            "hold_s": ph.hold.duration_s,
            "hold_F_start": float(np.mean(hold.force_N[:n])),
            "hold_F_end": float(np.mean(hold.force_N[-n:])),
            "ret_F_mean": float(np.mean(ret.force_N)),
            "experiments": ex,
            "warnings": [str(w.message) for w in caught],
        })
    return pd.DataFrame(rows).set_index("name")


def _tree_state(folder: Path) -> dict[str, tuple[str, int]]:
    state = {".": ("", folder.stat().st_mtime_ns)}
    for p in sorted(folder.rglob("*")):
        digest = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else ""
        state[str(p.relative_to(folder))] = (digest, p.stat().st_mtime_ns)
    return state


# ---------------------------------------------------------------------------
# listing and metadata
# ---------------------------------------------------------------------------
@needs_real
def test_lists_39_sampled_trials_and_4_digitised(dataset):
    sampled = dataset.trials()
    assert len(dataset) == 39 and len(list(dataset)) == 39
    assert [t.name for t in sampled] == [f"Data{i}" for i in range(39)]
    assert all(t.liver == (1 if t.index <= 19 else 2) for t in sampled)
    digitised = dataset.trials("digitised")
    assert [t.name for t in digitised] == ["Data39", "Data40", "Data41", "Data42"]
    assert all(t.kind == "digitised" and t.liver is None for t in digitised)
    assert len(dataset.trials("all")) == 43
    for t in sampled:
        m = t.metadata
        assert m is not None
        assert (m.needle_gauge, m.tip_type, m.sampling_frequency_Hz) == (18, "Trocar", 1000.0)
        assert "Liver" in m.tissue and m.source_doi == "10.1016/j.dib.2017.01.018"


@needs_real
def test_trial_lookup(dataset):
    assert dataset.trial("Data5") is dataset.trial(5)
    with pytest.raises(DatasetError, match="Data99"):
        dataset.trial("Data99")
    with pytest.raises(ParameterError):
        dataset.trials("bogus")  # type: ignore[arg-type]


@needs_real
def test_load_columns_and_units(dataset):
    df = dataset.trial("Data0").load()
    assert list(df.columns) == ["time_s", "position_mm", "force_N"]
    assert len(df) == 100001
    assert df.time_s.iloc[0] == 0.0 and df.time_s.iloc[-1] == pytest.approx(100.0)
    # the column is millimetres although the upstream README says metres
    assert 85.0 < df.position_mm.max() < 85.5
    assert df.notna().all().all()
    df.loc[0, "force_N"] = 99.0  # the frame is a copy: the cached arrays are not touched
    assert dataset.trial("Data0").load().force_N.iloc[0] == 0.0


def test_missing_root_is_a_dataset_error(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        open_liver_dataset(tmp_path / "nope")


# ---------------------------------------------------------------------------
# phases over all 39 trials
# ---------------------------------------------------------------------------
@needs_real
def test_three_phases_in_order(summary):
    for name, ph in summary.phases.items():
        assert isinstance(ph, LiverPhases)
        i, h, r = ph.insertion, ph.hold, ph.retraction
        assert 0.0 <= i.start_s < i.end_s == h.start_s < h.end_s == r.start_s < r.end_s, name
        assert i.start_index < i.end_index == h.start_index < h.end_index == r.start_index
        assert i.end_m > i.start_m and r.end_m < r.start_m, name
        assert not ph.retraction_truncated, name
        # insertion ~17 s (85 mm at 5 mm/s, plus the deceleration tail), retraction likewise
        assert 16.5 < i.duration_s < 18.5 and 16.5 < r.duration_s < 18.5, name


@needs_real
def test_no_data_warnings_on_the_real_trials(summary):
    assert summary.warnings.map(len).sum() == 0, summary.warnings[summary.warnings.map(len) > 0]
    assert all(ph.extra_motions == 0 for ph in summary.phases)


@needs_real
def test_insertion_and_retraction_velocity(summary):
    # brief: 5 mm/s within 10 %; the data: 5.035..5.050 and -4.961..-4.942 mm/s,
    # so the tighter 2 % bound holds with margin
    assert np.allclose(summary.ins_v_mm_s, CRUISE_MM_S, rtol=0.02)
    assert np.allclose(summary.ret_v_mm_s, -CRUISE_MM_S, rtol=0.02)
    assert summary.ins_v_mm_s.std() < 0.02 and summary.ret_v_mm_s.std() < 0.02
    for ph in summary.phases:
        assert abs(ph.hold.velocity_m_s) < 1e-6
        assert ph.cruise_speed_m_s == pytest.approx(5e-3, rel=0.02)


@needs_real
def test_max_depth_about_85_mm(summary):
    depth = summary.depth_mm
    # 85.32..85.39 mm; Data14 plateaus at 84.49 mm (its record also ends at -0.40 mm,
    # an offset of ~0.85 mm in the stage zero)
    assert depth.between(84.3, 85.5).all()
    assert depth.drop("Data14").between(85.3, 85.4).all()
    assert depth["Data14"] == pytest.approx(84.49, abs=0.02)


@needs_real
def test_hold_duration(summary):
    # plateau from the stage stop to the retraction start: ~61 s (liver 1), ~56 s (liver 2)
    hold = summary.hold_s
    assert hold.between(54.0, 63.0).all()
    assert hold[summary.liver == 1].between(60.5, 62.0).all()
    assert hold[summary.liver == 2].between(55.5, 56.5).all()


@needs_real
def test_hold_force_relaxes(summary):
    assert (summary.hold_F_end < summary.hold_F_start).all()
    assert (summary.hold_F_end / summary.hold_F_start).max() < 0.75
    assert (summary.hold_F_end > 0).all()


@needs_real
def test_retraction_force_negative(summary):
    assert (summary.ret_F_mean < 0).all()
    assert summary.ret_F_mean.between(-1.5, -0.4).all()


@needs_real
def test_experiments(summary):
    for name, ex in summary.experiments.items():
        ph = summary.phases[name]
        assert set(ex) == {"cutting", "relaxation", "friction"}
        for kind, phase in (("cutting", ph.insertion), ("relaxation", ph.hold),
                            ("friction", ph.retraction)):
            e = ex[kind]
            assert isinstance(e, LiverExperiment)
            assert e.kind == kind and e.phase == phase.name and e.trial == name
            n = phase.end_index - phase.start_index + 1
            assert e.time_s.shape == e.position_m.shape == e.force_N.shape == (n,)
            assert e.velocity_m_s == phase.velocity_m_s
            assert e.time_s[0] == phase.start_s and e.time_s[-1] == phase.end_s
            for a in (e.time_s, e.position_m, e.force_N):
                assert not a.flags.writeable
        assert ex["cutting"].position_m.max() < 0.0860  # SI: metres
        assert ex["cutting"].velocity_m_s > 0 > ex["friction"].velocity_m_s


@needs_real
def test_experiment_accepts_phase_or_kind(dataset):
    tr = dataset.trial("Data1")
    assert tr.experiment("retraction").kind == "friction"
    assert tr.experiment("friction").phase == "retraction"
    with pytest.raises(ParameterError):
        tr.experiment("puncture")
    with pytest.raises(ValueError):  # read-only
        tr.experiment("hold").force_N[0] = 0.0
    df = tr.phases().to_pandas()
    assert list(df.index) == ["insertion", "hold", "retraction"]
    assert {"start_s", "end_s", "duration_s", "start_m", "end_m", "velocity_m_s",
            "max_depth_m"} <= set(df.columns)


# ---------------------------------------------------------------------------
# digitised traces
# ---------------------------------------------------------------------------
@needs_real
def test_digitised_traces_never_crash(dataset):
    for tr in dataset.trials("digitised"):
        assert tr.metadata is not None, tr.problem
        traces = tr.load_traces()
        assert traces and all(len(df) > 10 for df in traces.values())
        with pytest.raises(DatasetError, match="digitised"):
            tr.load()
        with pytest.raises(DatasetError, match="digitised"):
            tr.phases()
    okamura = dataset.trial("Data39").load_traces()["depth_force.csv"]
    assert list(okamura.columns) == ["displacement", "force"]
    assert list(dataset.trial("Data40").load_traces()) == ["time_displacement.csv",
                                                          "time_force.csv"]


# ---------------------------------------------------------------------------
# read-only
# ---------------------------------------------------------------------------
@needs_real
def test_adapter_never_writes():
    folder = REAL / "Data3"
    before = _tree_state(folder)
    root_before = sorted(p.name for p in REAL.iterdir())
    ds = open_liver_dataset(REAL)
    tr = ds.trial("Data3")
    tr.load()
    tr.phases().to_pandas()
    tr.experiments()
    ds.trial("Data41").load_traces()
    assert _tree_state(folder) == before
    assert sorted(p.name for p in REAL.iterdir()) == root_before


# ---------------------------------------------------------------------------
# broken copies
# ---------------------------------------------------------------------------
def _broken_copy(tmp_path: Path, n_lines: int = 3000) -> Path:
    """Copy the first ``n_lines`` rows of Data0 (writable) into ``tmp_path/liver/Data0``."""
    dst = tmp_path / "liver" / "Data0"
    dst.mkdir(parents=True)
    src = REAL / "Data0"
    shutil.copyfile(src / "Data0.json", dst / "Data0.json")
    for name in ("time_force.csv", "time_displacement.csv"):
        with open(src / name, encoding="ascii") as fh:
            lines = [next(fh) for _ in range(n_lines)]
        (dst / name).write_text("".join(lines), encoding="ascii")
    return dst


def _edit_line(path: Path, line: int, text: str) -> None:
    lines = path.read_text(encoding="ascii").splitlines(keepends=True)
    lines[line - 1] = text + "\n"
    path.write_text("".join(lines), encoding="ascii")


@needs_real
@pytest.mark.parametrize("case, file, pattern", [
    ("nan", "time_force.csv", r"line 101: missing or non-finite value"),
    ("empty_cell", "time_displacement.csv", r"line 50: missing or non-finite value"),
    ("text", "time_force.csv", r"line 7: non-numeric"),
    ("non_monotonic", "time_displacement.csv", r"line 201: time is not strictly increasing"),
    ("mismatched_time", "time_force.csv", r"line 301: time .* differs"),
    ("missing_rows", "time_force.csv", r"rows"),
    ("missing_force", "time_force.csv", r"file is missing"),
    ("missing_displacement", "time_displacement.csv", r"file is missing"),
])
def test_broken_copy_raises_dataset_error_naming_the_file(tmp_path, case, file, pattern):
    folder = _broken_copy(tmp_path)
    f, x = folder / "time_force.csv", folder / "time_displacement.csv"
    if case == "nan":
        _edit_line(f, 101, "0.1,NaN")
    elif case == "empty_cell":
        _edit_line(x, 50, "0.049,")
    elif case == "text":
        _edit_line(f, 7, "0.006,abc")
    elif case == "non_monotonic":
        _edit_line(x, 201, "0.1,20.0")
    elif case == "mismatched_time":
        _edit_line(f, 301, "0.3004,0.5")
    elif case == "missing_rows":
        f.write_text("".join(f.read_text().splitlines(keepends=True)[:-10]))
    elif case == "missing_force":
        f.unlink()
    elif case == "missing_displacement":
        x.unlink()
    tr = open_liver_dataset(folder.parent).trial("Data0")
    with pytest.raises(DatasetError, match=pattern) as info:
        tr.load()
    assert file in str(info.value)
    assert Path(info.value.path).name == file
    assert isinstance(info.value, NeedleIdError)


@needs_real
def test_broken_json_is_a_dataset_error(tmp_path):
    folder = _broken_copy(tmp_path, n_lines=10)
    (folder / "Data0.json").write_text("{ not json")
    with pytest.raises(DatasetError, match="Data0.json"):
        open_liver_dataset(folder.parent)


# ---------------------------------------------------------------------------
# detector on synthetic signals (no real data needed)
# ---------------------------------------------------------------------------
def _synthetic(noise_mm: float = 0.02, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Insert 85 mm at 5 mm/s from t=1 s, hold until t=75 s, retract; 1 kHz, 100 s."""
    t = np.arange(100_001) * 1e-3
    v, depth = 5.0, 85.0
    t1 = 1.0 + depth / v
    x = np.clip((t - 1.0) * v, 0.0, depth)
    x = np.where(t > 75.0, np.clip(depth - (t - 75.0) * v, 0.0, depth), x)
    rng = np.random.default_rng(seed)
    x = x + rng.normal(0.0, noise_mm, t.size)
    x = np.round(x / 0.005) * 0.005  # encoder quantisation
    x[[5_000, 40_000, 80_000]] += 2.0  # single-sample encoder glitches
    assert t1 == 18.0
    return t, x


def test_detector_on_noisy_trapezoid():
    t, x = _synthetic()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # glitches must not trigger a DataWarning
        ph = detect_phases(t, x, trial="synthetic")
    assert ph.insertion.start_s == pytest.approx(1.0, abs=0.15)
    assert ph.insertion.end_s == pytest.approx(18.0, abs=0.15)
    assert ph.retraction.start_s == pytest.approx(75.0, abs=0.15)
    assert ph.retraction.end_s == pytest.approx(92.0, abs=0.15)
    assert ph.hold.duration_s == pytest.approx(57.0, abs=0.3)
    assert ph.insertion.velocity_m_s == pytest.approx(5e-3, rel=0.01)
    assert ph.retraction.velocity_m_s == pytest.approx(-5e-3, rel=0.01)
    assert ph.max_depth_m == pytest.approx(0.085, abs=1e-5)
    assert ph.extra_motions == 0


def test_detector_ignores_a_short_move_and_needs_a_retraction():
    t, x = _synthetic(noise_mm=0.0)
    x2 = x.copy()
    x2[95_000:95_500] += np.linspace(0.0, 2.5, 500)  # 0.5 s forward jog after retraction
    ph = detect_phases(t, x2)
    assert ph.retraction.end_s == pytest.approx(92.0, abs=0.15)
    with pytest.raises(DatasetError, match="no retraction"):
        detect_phases(t[:70_000], x[:70_000], source="synthetic.csv")
    with pytest.raises(DatasetError, match="never moves"):
        detect_phases(t, np.zeros_like(t))
    with pytest.raises(ParameterError):
        PhaseDetection(exit_fraction=0.6, enter_fraction=0.5)


def test_detector_warns_on_motion_during_the_hold():
    t, x = _synthetic(noise_mm=0.0)
    x2 = x.copy()
    jog = np.zeros_like(x)
    jog[40_000:42_000] = np.linspace(0.0, -10.0, 2_000)  # 2 s backward jog, then stays
    x2 = x2 + np.where(np.arange(x.size) < 75_000, jog, 0.0)
    x2[42_000:75_000] -= 10.0
    with pytest.warns(DataWarning) as rec:
        detect_phases(t, x2, source="jog.csv")
    assert any("during the hold" in str(w.message) for w in rec)
