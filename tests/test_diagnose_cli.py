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
