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


def test_diagnose_passes_the_friction_stage_uncertainty_to_the_decision_rule(tmp_path, monkeypatch):
    """The fit folder's friction and cutting stages reach ``attribute(upstream=...)``; without them a message
    says that insertion_friction is tested against the friction test's value as if it were exact."""
    import json

    import needle_id.diagnose.api as api
    from needle_id.diagnose.upstream import FrictionLevel
    from needle_id.identify.trial_friction import ONE_TRIAL_NOTE
    from needle_id.params import tissue_preset
    from needle_id.pipeline.results import encode_result
    from needle_id.pipeline.stage_results import CuttingResult, FrictionResult

    seen = []

    def fake_attribute(*args, **kw):
        seen.append(kw.get("upstream"))
        raise RuntimeError("stop after the inputs")

    monkeypatch.setattr(api, "attribute", fake_attribute)
    fit = _fake_fit(tmp_path / "fit")
    d = api.diagnose(DEMO, fit, "insertion_friction", workers=1)
    assert seen == [{}]
    assert any("as if it were exact" in m for m in d.messages)
    note = ONE_TRIAL_NOTE
    table = dict(parameters=dict(coulomb_N_m=dict(value=1.5, stderr=0.004, note=note),
                                 viscous_Ns_m2=dict(value=30.0, stderr=0.5, note=note)),
                 correlation=dict(names=["coulomb_N_m", "viscous_Ns_m2"], matrix=[[1.0, -0.6], [-0.6, 1.0]]))
    for name, res in (("friction", FrictionResult(tissue_preset("gelatin").friction, 0.01, table)),
                      ("cutting", CuttingResult({}, {}, 0.01, 6e4, "manifest",
                                                friction_between_trials=dict(n=21.0, rel_sd=0.03)))):
        (fit / "stages" / name).mkdir()
        (fit / "stages" / name / "stage.json").write_text(json.dumps(dict(result=encode_result(res))))
    d = api.diagnose(DEMO, fit, "insertion_friction", workers=1)
    up = seen[-1]["friction"]
    assert isinstance(up, FrictionLevel) and up.scatter_rel_sd == 0.03
    assert 0.03 < up.rel_sd([0.01, 0.02, 0.05]) < 0.035
    assert not any("as if it were exact" in m for m in d.messages)
