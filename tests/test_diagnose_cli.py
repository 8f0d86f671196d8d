"""``needle-id diagnose``: bad input gets a clear message."""

from __future__ import annotations

from pathlib import Path

import pytest

from needle_id.cli import main

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo-gelatin"


def test_unknown_effect_name_is_a_clear_error(tmp_path, capsys):
    rc = main(["diagnose", str(DEMO), "--fit", str(tmp_path), "--effects", "camera_scale,warp_drive", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown effect(s) ['warp_drive']" in err and "camera_scale" in err


def test_missing_fit_output_says_to_run_fit(tmp_path, capsys):
    rc = main(["diagnose", str(DEMO), "--fit", str(tmp_path / "nofit"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "no finished 'needle-id fit' output" in err and "needle-id fit" in err and "--run-fit" in err


def test_help_lists_the_command(capsys):
    with pytest.raises(SystemExit):
        main(["diagnose", "--help"])
    out = capsys.readouterr().out
    assert "--effects" in out and "--workers" in out and "--fit" in out


def _fake_fit(root: Path, mismatch: bool = False) -> Path:
    """A minimal 'needle-id fit' output for the demo dataset: track stages with smooth tip paths and a final fit.

    The tip paths are a synthetic curve (not the demo's tracking), enough to exercise the adapter end to end.
    """
    import json

    import numpy as np
    import pandas as pd

    from needle_id.data import open_dataset
    from needle_id.params import tissue_preset
    from needle_id.pipeline.insertions import condition_of
    from needle_id.pipeline.results import encode_result
    from needle_id.pipeline.stage_results import FinalFitResult, TrackResult

    ds = open_dataset(DEMO)
    st = root / "stages"
    conds = {}
    for k, exp in enumerate(ds.experiments(kind="insertion")):
        c = condition_of(exp)
        conds[c.name] = c
        d = np.linspace(0, 140, 300)
        w = 1e-3 * (1 + 0.01 * k % 3) * d**1.6
        f = st / f"track-{exp.id}"
        (f / "track").mkdir(parents=True)
        pd.DataFrame(dict(tip_depth_mm=d, tip_deflection_mm=w)).to_csv(f / "track" / "tip_track.csv", index=False)
        tr = TrackResult(exp.id, 300, 300, "track/tip_track.csv")
        (f / "stage.json").write_text(json.dumps(dict(result=encode_result(tr))))
    t = tissue_preset("gelatin")
    free = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")
    params = [dict(field=n, lower_bound=getattr(t, n) / 3, upper_bound=getattr(t, n) * 3) for n in free]
    cal = [n for n, c in conds.items() if not c.rotation_depths_m and not c.template
           and round(1e3 * c.velocity_m_s) in (10, 20, 50)]
    ff = st / "final-fit"
    ff.mkdir()
    res = FinalFitResult(fit=dict(parameters=params), values={n: getattr(t, n) for n in free},
                         stderr={n: None for n in free}, intervals={n: None for n in free}, tissue=t,
                         calibration_conditions=cal, conditions=[])
    (ff / "stage.json").write_text(json.dumps(dict(result=encode_result(res))))
    if mismatch:
        pd.DataFrame(dict(condition=[cal[0]], depth_mm=[3.0], mean_mm=[0.0], std_mm=[0.0], n_repeats=[3])).to_csv(
            ff / "measured_deflection.csv", index=False)
    return root


def test_diagnose_end_to_end_on_a_fit_folder(tmp_path, capsys):
    import json

    fit = _fake_fit(tmp_path / "fit")
    pipe = Path(__file__).resolve().parents[1] / "pipelines" / "paper-protocol.toml"
    coarse = tmp_path / "coarse.toml"      # coarse numerics keep the test fast
    coarse.write_text(pipe.read_text().replace("n_modes = 8", "n_modes = 3").replace("step_mm = 0.2", "step_mm = 1.0"))
    rc = main(["diagnose", str(DEMO), "--fit", str(fit), "--effects", "camera_scale", "--workers", "1",
               "--pipeline", str(coarse), "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "held-out insertions the model misses" in cap.out and "camera_scale" in cap.out
    out = fit / "diagnosis"
    js = json.loads((out / "diagnosis.json").read_text())
    roles = {g["condition"]: g["role"] for g in js["where"]["gaps"]}
    assert roles["v10"] == "calibration" and roles["v05-rot40"] == "validation"
    assert {f["stream"] for f in js["where"]["forces"]} == {"Fx_N", "Fy_N", "Mz_Nm"}
    assert [c["name"] for c in js["which"]["candidates"]] == ["base", "camera_scale"]
    assert (out / "diagnosis.md").read_text().startswith("# Sim-to-real gap diagnosis: demo-gelatin")
    assert any(p.name.startswith("overlay_") for p in (out / "figures").iterdir())


def test_fit_made_from_other_data_is_detected(tmp_path, capsys):
    fit = _fake_fit(tmp_path / "fit", mismatch=True)
    rc = main(["diagnose", str(DEMO), "--fit", str(fit), "--effects", "camera_scale", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "does not match the fit's measured_deflection.csv" in err


def test_package_is_callable_as_diagnose(tmp_path):
    import needle_id
    import needle_id.diagnose as nd
    from needle_id.errors import DatasetError

    assert callable(needle_id.diagnose) and hasattr(nd, "effects")
    with pytest.raises(DatasetError, match="no finished 'needle-id fit' output"):
        needle_id.diagnose(DEMO, tmp_path / "none")


def test_joint_streams_flag_reaches_the_diagnosis(monkeypatch, capsys):
    import needle_id.diagnose as dg

    seen = {}

    class _Stop(Exception):
        pass

    def fake(*args, **kw):
        seen.update(kw)
        raise _Stop

    monkeypatch.setattr(dg, "diagnose", fake)
    for argv, want in ((["--joint-streams"], True), ([], False)):
        with pytest.raises(_Stop):
            main(["diagnose", str(DEMO), "--quiet", *argv])
        assert seen["joint_streams"] is want
