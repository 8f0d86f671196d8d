"""`needle-id track` on an insertion experiment of a dataset (issue 5 interface)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from needle_id.cli import main

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo-gelatin"
pytestmark = pytest.mark.skipif(not (DEMO / "manifest.toml").exists(), reason="demo dataset not present")


def test_track_experiment_of_a_dataset(tmp_path, capsys):
    out = tmp_path / "t"
    assert main(["track", str(DEMO), "--experiment", "ins-v50-r1", "--out", str(out)]) == 0
    df = pd.read_csv(out / "tip_track.csv")
    assert {"frame", "time_s", "tip_depth_mm", "tip_deflection_mm", "quality", "reason"} <= set(df.columns)
    assert df.tip_depth_mm.max() == pytest.approx(140.0, abs=0.5)
    assert (out / "calibration.json").exists() and (out / "contact_sheet.png").exists()
    assert "tracked" in capsys.readouterr().out


@pytest.mark.parametrize("args,msg", [([], "give --experiment"), (["--experiment", "relax-d05"], "not an insertion"),
                                      (["--experiment", "nope"], "nope")])
def test_track_dataset_bad_experiment(tmp_path, capsys, args, msg):
    assert main(["track", str(DEMO), *args, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("needle-id: error:") and msg in err
    assert not (tmp_path / "x").exists()
