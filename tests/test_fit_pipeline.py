"""End to end: `needle-id fit` on virtual-rig datasets (issue 6)."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import pytest

from needle_id.cli import main

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "datasets" / "demo-gelatin"

TINY = """
name = "tiny-gelatin"
[tissue]
preset = "gelatin"
K_I0_Pa_sqrt_m = 6000.0
[protocol]
insertion_depth_mm = 30.0
pre_s = 0.8
post_s = 0.3
[protocol.friction]
trials = 1
duration_s = 30.0
amplitude_mm = 5.0
mean_depth_mm = 15.0
[protocol.cutting]
velocities_mm_s = [5.0, 15.0, 25.0, 40.0]
trials = 1
depth_mm = 15.0
[protocol.relaxation]
depths_mm = [5.0]
hold_s = 5.0
[[protocol.insertions]]
velocity_mm_s = 10.0
repeats = 1
[[protocol.insertions]]
velocity_mm_s = 50.0
repeats = 1
[[protocol.insertions]]
velocity_mm_s = 10.0
rotations_mm = [15.0]
repeats = 1
[board]
n_poses = 4
"""

PIPE = """
schema = "needle-id pipeline 1"
name = "tiny"
[calibration]
velocities_mm_s = [10.0, 50.0]
[fit]
n_modes = 4
n_starts = 1
profile_intervals = false
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from needle_id.data.rig import synthesize_dataset

    base = tmp_path_factory.mktemp("fit")
    (base / "tiny.toml").write_text(TINY)
    (base / "pipe.toml").write_text(PIPE)
    ds = synthesize_dataset(base / "tiny.toml", base / "ds", seed=5)
    return base, ds


def test_fit_writes_report_and_reuses_stages(tiny, capsys):
    base, ds = tiny
    out = base / "rep"
    assert main(["fit", str(ds), "--pipeline", str(base / "pipe.toml"), "--out", str(out), "--quiet"]) == 0
    for name in ("report.md", "report.html", "params.json", "provenance.json", "table1.csv", "table1.md",
                 "table1.tex", "table3.csv", "table3.md", "table3.tex", "table4.csv"):
        assert (out / name).stat().st_size > 0, name
    params = json.loads((out / "params.json").read_text())
    names = {p["parameter"] for p in params["parameters"]}
    assert {"stiffness_Ks_N_m2", "damping_Cs_Ns_m2", "K_I0_Pa_sqrt_m", "coulomb_N_m"} <= names
    assert all("obtained" in p for p in params["parameters"])
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["package_version"] and len(prov["inputs"]) > 10
    assert "truth.toml" not in " ".join(prov["inputs"])          # no pipeline reads the truth
    assert "<img src=\"data:image/png;base64," in (out / "report.html").read_text()
    import re

    calls = re.search(r"(\d+) simulator calls in [\d.]+ s \((\d+) in the whole stage", (out / "report.md").read_text())
    assert calls and int(calls[2]) >= int(calls[1]) > 0       # the stage's count holds the reported fit's
    capsys.readouterr()
    assert main(["fit", str(ds), "--pipeline", str(base / "pipe.toml"), "--out", str(out), "--quiet"]) == 0
    assert "stage(s) reused" in capsys.readouterr().out
    stages = json.loads((out / "params.json").read_text())["stages"]
    assert set(stages.values()) == {"cached"}


def test_measurements_are_reused_on_the_same_bytes_only(tiny, tmp_path, monkeypatch, capsys):
    """The validation stage reuses the final fit's measurements when the track files, robot logs
    and manifest are byte-identical (issue 12); an edited track file is measured again."""
    import numpy as np

    from needle_id.data import open_dataset
    from needle_id.pipeline import insertions
    from needle_id.pipeline.config import load_pipeline
    from needle_id.pipeline.results import decode_result
    import needle_id.pipeline.stage_results  # noqa: F401  (registers the result types)

    base, ds_dir = tiny
    out = base / "rep"
    if not (out / "stages" / "final-fit" / "stage.json").exists():
        assert main(["fit", str(ds_dir), "--pipeline", str(base / "pipe.toml"), "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    stages = tmp_path / "stages"
    shutil.copytree(out / "stages", stages)
    up = {p.parent.name: decode_result(json.loads(p.read_text())["result"]) for p in stages.glob("track-*/stage.json")}
    ds, cfg = open_dataset(ds_dir), load_pipeline(base / "pipe.toml")
    file_of = lambda stage, rel: stages / stage / rel  # noqa: E731
    from collections import OrderedDict

    monkeypatch.setattr(insertions, "_MEASURED", OrderedDict())   # (the fit above filled it)
    calls = []
    measure = insertions._measure
    monkeypatch.setattr(insertions, "_measure", lambda *a: calls.append(1) or measure(*a))
    first = insertions.measurements(ds, up, cfg, file_of)
    again = insertions.measurements(ds, up, cfg, file_of)
    assert len(calls) == 1
    for a, b in zip(first.items, again.items, strict=True):
        assert a is not b and a.condition == b.condition and np.array_equal(a.deflection_m, b.deflection_m)
    again.items[0].deflection_m[...] = 0.0                    # a caller's edit does not reach the next one
    assert np.array_equal(insertions.measurements(ds, up, cfg, file_of).items[0].deflection_m,
                          first.items[0].deflection_m)
    track = stages / next(iter(up)) / next(iter(up.values())).tip_track
    lines = track.read_text().splitlines()
    track.write_text("\n".join(lines[:-1]) + "\n")             # one frame fewer
    insertions.measurements(ds, up, cfg, file_of)
    assert len(calls) == 2
    # with the tracking stages' content keys (which cover the track files and robot logs) only the
    # manifest is hashed, and a changed key is a different measurement
    import importlib

    provenance = importlib.import_module("needle_id.io.provenance")   # (needle_id.io.provenance is also a function)
    keys = {n: json.loads((stages / n / "stage.json").read_text())["key"] for n in up}
    hashed = []
    sha = provenance.file_sha256
    monkeypatch.setattr(provenance, "file_sha256", lambda p: hashed.append(p) or sha(p))
    insertions.measurements(ds, up, cfg, file_of, keys)
    insertions.measurements(ds, up, cfg, file_of, keys)
    assert len(calls) == 3 and len(hashed) == 2                  # one new measurement; the manifest, twice
    insertions.measurements(ds, up, cfg, file_of, {**keys, next(iter(keys)): "0" * 64})
    assert len(calls) == 4


def test_unreadable_record_stops_before_tracking_and_keeps_the_good_report(tiny, tmp_path, capsys):
    """Dataset validation runs first: a broken friction record stops the run before any
    video is tracked, names the file, and the previous good report stays in place."""
    base, ds = tiny
    out = base / "rep"               # the good report of test_fit_writes_report_and_reuses_stages
    if not (out / "params.json").exists():
        assert main(["fit", str(ds), "--pipeline", str(base / "pipe.toml"), "--out", str(out), "--quiet"]) == 0
    good = (out / "params.json").read_text()
    broken = tmp_path / "broken"
    shutil.copytree(ds, broken)
    f = next((broken / "friction").glob("*_ft.csv.gz"))
    f.write_bytes(b"not a csv")
    capsys.readouterr()
    code = main(["fit", str(broken), "--pipeline", str(base / "pipe.toml"), "--out", str(out), "--quiet"])
    cap = capsys.readouterr()
    assert code == 2
    assert "dataset validation" in cap.err and f.name in cap.err
    assert "previous report" in cap.out and "last-failed" in cap.out
    assert (out / "params.json").read_text() == good                  # the good report is kept
    failed = json.loads((out / "last-failed" / "params.json").read_text())
    assert failed["parameters"] == [] and f.name in " ".join(failed["warnings"])
    assert set(failed["stages"]) == {"dataset-check"}                # nothing was tracked
    assert "INVALID" in (out / "last-failed" / "dataset-check.txt").read_text()
    # the next successful run replaces the report and removes last-failed
    assert main(["fit", str(ds), "--pipeline", str(base / "pipe.toml"), "--out", str(out), "--quiet"]) == 0
    assert not (out / "last-failed").exists()
    assert not list(out.glob(".*tmp*")) and not list((out / "stages").glob(".*tmp*"))


def test_failing_stage_is_named_and_dependents_say_which_upstream(tiny, tmp_path, capsys):
    base, ds = tiny
    pipe = tmp_path / "pipe.toml"
    pipe.write_text(PIPE.replace("velocities_mm_s = [10.0, 50.0]", "velocities_mm_s = [33.0]"))
    code = main(["fit", str(ds), "--pipeline", str(pipe), "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert "stage 'final-fit' failed" in err and "33.0" in err
    assert "stage 'validation' skipped: upstream stage(s) final-fit (failed)" in err
    stages = json.loads((tmp_path / "r" / "last-failed" / "params.json").read_text())["stages"]
    assert stages["final-fit"] == "failed" and stages["validation"] == "skipped"
    assert stages["friction"] == "done" and all(v == "done" for k, v in stages.items() if k.startswith("track-"))
    assert not (tmp_path / "r" / "params.json").exists()             # no report claims a result


def test_unreadable_video_drops_out_of_its_condition(tiny, tmp_path, capsys):
    """One broken video: its insertion leaves its condition with a warning; a condition
    left without any repeat stops the fit and names it."""
    base, ds = tiny
    m = tomllib.loads((ds / "manifest.toml").read_text())
    ins = [e for e in m["experiments"] if e.get("kind") == "insertion"] if "experiments" in m else None
    if not ins:
        pytest.skip("manifest layout without an experiments array")
    broken = tmp_path / "b"
    shutil.copytree(ds, broken)
    # duplicate the 10 mm/s repeat so its condition has two, then break the copy's video
    from needle_id.io.toml import format_value

    first = next(e for e in ins if float(e["settings"]["velocity_mm_s"]) == 10.0
                 and not e["settings"].get("rotations_mm"))
    folder = Path(first["files"]["frames"]).parent
    shutil.copytree(broken / folder, broken / f"{folder}-dup")
    files = {k: v.replace(f"{folder}/", f"{folder}-dup/") for k, v in first["files"].items()}
    entry = (f'\n[[experiments]]\nid = "{first["id"]}-dup"\nkind = "insertion"\n'
             f"files = {format_value(files)}\nsettings = {format_value(dict(first['settings'], repeat=9))}\n")
    (broken / "manifest.toml").write_text((broken / "manifest.toml").read_text() + entry)
    vid = broken / files["frames"]
    if vid.is_file():
        vid.write_bytes(b"\0" * 100)
    else:
        shutil.rmtree(vid)
    code = main(["fit", str(broken), "--pipeline", str(base / "pipe.toml"), "--out", str(tmp_path / "r"), "--quiet"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert f"insertion '{first['id']}-dup' left out of its condition" in cap.err
    params = json.loads((tmp_path / "r" / "params.json").read_text())
    assert first["id"] + "-dup" in params["final_fit"]["dropped"]
    assert "Warnings" in (tmp_path / "r" / "report.md").read_text()
    # the only repeat of a condition broken: the fit stops and names the condition
    other = next(e for e in ins if float(e["settings"]["velocity_mm_s"]) == 50.0)
    v2 = broken / other["files"]["frames"]
    if v2.is_file():
        v2.write_bytes(b"\0" * 100)
    else:
        shutil.rmtree(v2)
    code = main(["fit", str(broken), "--pipeline", str(base / "pipe.toml"), "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "no usable repeat" in err and "v50" in err


def test_invalid_pipeline_file_is_a_clear_error(tiny, tmp_path, capsys):
    base, ds = tiny
    bad = tmp_path / "bad.toml"
    bad.write_text(PIPE.replace("n_modes = 4", "n_modes = 12"))
    assert main(["fit", str(ds), "--pipeline", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "fit.n_modes" in capsys.readouterr().err
    bad.write_text(PIPE + "\n[extra]\nx = 1\n")
    assert main(["fit", str(ds), "--pipeline", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "unknown top-level key" in capsys.readouterr().err


def test_table1_across_datasets(tiny, tmp_path, capsys):
    base, ds = tiny
    out = tmp_path / "t1"
    assert main(["report", "table1", str(ds), "--reports", str(base / "rep_t1"), "--out", str(out)]) == 2
    assert "run 'needle-id fit" in capsys.readouterr().err
    assert main(["fit", str(ds), "--pipeline", str(base / "pipe.toml"), "--out",
                 str(base / "rep_t1" / "tiny-gelatin"), "--quiet"]) == 0
    assert main(["report", "table1", str(ds), str(ds), "--reports", str(base / "rep_t1"), "--out", str(out)]) == 0
    text = (out / "table1.md").read_text()
    assert text.count("tiny-gelatin") == 2 and "K_s" in text
    assert (out / "table1.tex").read_text().startswith("\\begin{table}")


@pytest.mark.slow
@pytest.mark.skipif(not (DEMO / "manifest.toml").exists(), reason="demo dataset not present")
def test_demo_dataset_recovers_truth(tmp_path):
    """The bundled rig dataset (n = 8, 0.05 mm steps, noise, per-trial scatter) through the
    paper protocol (n = 8): K_s and C_s within 5 % and validation RMSE within the repeat spread."""
    out = tmp_path / "demo"
    assert main(["fit", str(DEMO), "--out", str(out), "--quiet"]) == 0
    truth = tomllib.loads((DEMO / "truth.toml").read_text())["tissue"]
    params = {p["parameter"]: p for p in json.loads((out / "params.json").read_text())["parameters"]}
    assert params["stiffness_Ks_N_m2"]["value"] == pytest.approx(truth["stiffness_Ks_N_m2"], rel=0.05)
    assert params["damping_Cs_Ns_m2"]["value"] == pytest.approx(truth["damping_Cs_Ns_m2"], rel=0.05)
    assert params["limiting_crack_speed_m_s"]["value"] == pytest.approx(truth["limiting_crack_speed_m_s"], rel=0.1)
    for k in ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2"):      # honest intervals cover the truth (issue 9)
        lo, hi = params[k]["ci95"]
        assert lo <= truth[k] <= hi
    import pandas as pd

    t3 = pd.read_csv(out / "table3.csv")
    val = t3[t3.role == "validation"]
    assert len(val) >= 7
    rmse = float((val["RMSE [mm]"] ** 2).mean() ** 0.5)
    assert rmse < float(t3["sigma(l) [mm]"].mean())


def test_pipeline_model_table_sets_model_options(tmp_path):
    from needle_id.errors import DatasetError
    from needle_id.pipeline.config import MODEL_OPTIONS, load_pipeline

    p = tmp_path / "p.toml"
    p.write_text(PIPE + '\n[model]\ntip_force = "follower"\ndamping_frame = "material"\nentry = "literal"\n')
    cfg = load_pipeline(p)
    s = cfg.simulation_settings()
    assert (s.tip_force, s.damping_frame, s.entry, s.n_modes) == ("follower", "material", "literal", 4)
    assert cfg.as_settings()["model"]                       # part of the cache key
    for bad, msg in (("tip_forse = \"follower\"", "unknown model option model.tip_forse"),
                     ("n_modes = 5", "set fit.n_modes"), ("damping_frame = \"lab\"", "damping_frame")):
        p.write_text(PIPE + f"\n[model]\n{bad}\n")
        with pytest.raises(DatasetError, match=msg):
            load_pipeline(p)
    assert "entry" in MODEL_OPTIONS and "tip_force" in MODEL_OPTIONS
    p.write_text(PIPE.replace("[fit]", '[fit]\nentry = "ramped"') + '\n[model]\nentry = "literal"\n')
    with pytest.raises(DatasetError, match="both"):
        load_pipeline(p)


@pytest.mark.skipif(not (DEMO / "manifest.toml").exists(), reason="demo dataset not present")
def test_pipeline_cutting_table_sets_the_friction_removal(tmp_path, monkeypatch):
    """[cutting] friction_removal: checked, in the cutting stage's cache key, passed to run_cutting."""
    from types import SimpleNamespace

    import needle_id.identify
    from needle_id.data import open_dataset
    from needle_id.errors import DatasetError
    from needle_id.pipeline.config import load_pipeline
    from needle_id.pipeline.runner import StageContext
    from needle_id.pipeline.stages import build_stages

    p = tmp_path / "p.toml"
    p.write_text(PIPE)
    default = load_pipeline(p)
    assert default.cutting_friction_removal == "intercept" == load_pipeline().cutting_friction_removal
    p.write_text(PIPE + '\n[cutting]\nfriction_removal = "lugre"\n')
    lugre = load_pipeline(p)
    assert lugre.cutting_friction_removal == "lugre"
    for bad, msg in (('friction_removal = "none"', r"cutting.friction_removal = 'none': must be one of"),
                     ("friction_removal = 1", "cutting.friction_removal"), ("removal = \"lugre\"", "cutting.removal")):
        p.write_text(PIPE + f"\n[cutting]\n{bad}\n")
        with pytest.raises(DatasetError, match=msg) as exc:
            load_pipeline(p)
        assert "p.toml" in str(exc.value)
    ds = open_dataset(DEMO)
    cut = {c.cutting_friction_removal: next(s for s in build_stages(ds, c) if s.name == "cutting")
           for c in (default, lugre)}
    assert cut["intercept"].settings != cut["lugre"].settings          # part of the stage's cache key
    seen = {}

    def fake_run_cutting(*args, **kw):
        seen.update(kw)
        raise RuntimeError("stop")

    monkeypatch.setattr(needle_id.identify, "run_cutting", fake_run_cutting)
    up = {"friction": SimpleNamespace(lugre=None), "relaxation": SimpleNamespace(E_long_time_Pa=6e4)}
    with pytest.raises(RuntimeError, match="stop"):
        cut["lugre"].func(StageContext("cutting", cut["lugre"].settings, up, tmp_path))
    assert seen["friction_removal"] == "lugre"


def test_python_api_fit_in_memory(tiny, tmp_path):
    """needle_id.fit: parameters with intervals in one table layout, tables, plot, report."""
    import needle_id
    from needle_id.identify._fitresult import PARAMETER_COLUMNS

    base, ds = tiny
    res = needle_id.fit(ds, pipeline=base / "pipe.toml", out=base / "rep")      # reuses the CLI's cache
    assert res.ok and res.stages_dir == base / "rep" / "stages"
    df = res.parameters
    assert list(df.columns) == list(PARAMETER_COLUMNS)
    assert {"stiffness_Ks_N_m2", "damping_Cs_Ns_m2", "coulomb_N_m"} <= set(df["parameter"])
    assert res.values["stiffness_Ks_N_m2"] == pytest.approx(
        float(df.loc[df.parameter == "stiffness_Ks_N_m2", "value"].iloc[0]))
    assert set(res.tables) == {"table1", "table3", "table4", "base_forces"} and len(res.tables["table3"]) == 3
    fig = res.plot()
    assert len([a for a in fig.axes if a.get_visible()]) == 3
    out = res.report(tmp_path / "report")
    assert (out / "report.md").exists() and (out / "figures").is_dir()
    assert res.final_fit.tissue.stiffness_Ks_N_m2 == res.values["stiffness_Ks_N_m2"]
    from needle_id.identify import run_friction
    from needle_id.data import open_dataset

    fr = run_friction(open_dataset(ds))                                   # in memory, no folder
    assert list(fr.to_pandas().columns) == list(PARAMETER_COLUMNS)


def test_missing_dataset_folder_is_named_as_such(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "nowhere: no such file or folder" in err and "manifest" not in err


MINI = """
name = "mini-three-cutting-velocities"
[protocol]
insertion_depth_mm = 40.0
pre_s = 1.0
post_s = 0.3
[protocol.friction]
trials = 1
duration_s = 20.0
amplitude_mm = 4.0
mean_depth_mm = 20.0
[protocol.cutting]
velocities_mm_s = [5.0, 20.0, 50.0]
trials = 2
depth_mm = 20.0
[protocol.relaxation]
depths_mm = [5.0]
hold_s = 5.0
[[protocol.insertions]]
velocity_mm_s = 10.0
repeats = 2
[[protocol.insertions]]
velocity_mm_s = 20.0
repeats = 2
[[protocol.insertions]]
velocity_mm_s = 50.0
repeats = 2
[[protocol.insertions]]
velocity_mm_s = 30.0
repeats = 2
[board]
n_poses = 4
"""


@pytest.mark.slow
def test_a_protocol_too_small_for_the_cutting_model_still_fits_and_says_what_it_cannot_back(tmp_path, capsys):
    """Three cutting velocities (V_l, m not identifiable: velocity-independent fallback, V_l = inf) and
    short, shallow insertions: the default pipeline runs to the end, every reported interval of K_s and
    C_s either covers the rig's truth or the parameter is flagged, and the advice names the fix."""
    from needle_id.data.rig import synthesize_dataset

    (tmp_path / "mini.toml").write_text(MINI)
    ds = synthesize_dataset(tmp_path / "mini.toml", tmp_path / "ds", seed=1)
    truth = tomllib.loads((ds / "truth.toml").read_text())["tissue"]
    assert main(["fit", str(ds), "--out", str(tmp_path / "rep"), "--workers", "1", "--quiet"]) == 0
    params = json.loads((tmp_path / "rep" / "params.json").read_text())
    rec = {r["parameter"]: r for r in params["parameters"]}
    for k in ("limiting_crack_speed_m_s", "crack_exponent_m"):
        assert rec[k]["identifiable"] is False
    for k in ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2"):
        lo, hi = rec[k]["ci95"]
        assert rec[k]["identifiable"] is False or lo <= truth[k] <= hi, (k, rec[k], truth[k])
    err = capsys.readouterr().err
    assert "too few to identify V_l" in (tmp_path / "rep" / "report.md").read_text() + err
