"""Tests of the command line (needle_id.cli), run in-process and once as a subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pandas as pd
import pytest

import needle_id
from needle_id.cli import main

REQUIRED_COLUMNS = ["time_s", "depth_mm", "tip_deflection_mm", "Fx_N", "Fy_N", "Mz_Nm"]


def _run(argv):
    """Exit code of ``main(argv)`` whether it returns a code or raises SystemExit."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code


def _simulate(out, *extra):
    return _run(["simulate", "--velocity", "10", "--depth", "30", "--out", out, *extra])


def _final_deflection(out: Path) -> float:
    return float(pd.read_csv(out / "simulation.csv")["tip_deflection_mm"].iloc[-1])


def _leftovers(parent: Path, name: str):
    return [p.name for p in parent.iterdir() if p.name.startswith(f".{name}.")]


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """One default ``simulate`` run shared by several tests."""
    out = tmp_path_factory.mktemp("cli") / "run"
    code = _simulate(out)
    return code, out


# ---------------------------------------------------------------------------
# simulate: outputs
# ---------------------------------------------------------------------------
def test_simulate_returns_zero_and_writes_three_files(default_run):
    code, out = default_run
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["simulation.csv", "simulation.json",
                                                     "simulation.png"]
    assert _leftovers(out.parent, out.name) == []


def test_simulate_csv(default_run):
    _, out = default_run
    df = pd.read_csv(out / "simulation.csv")
    for col in REQUIRED_COLUMNS:
        assert col in df.columns, col
    assert len(df) > 20        # adaptive steps (default): tens of output nodes over 30 mm
    assert df["depth_mm"].iloc[-1] == pytest.approx(30.0, abs=1e-9)
    assert df["depth_mm"].iloc[0] == 0.0
    assert df["time_s"].iloc[-1] == pytest.approx(3.0, abs=1e-9)
    assert np.all(np.diff(df["time_s"].to_numpy()) > 0)
    assert np.all(np.isfinite(df[REQUIRED_COLUMNS].to_numpy()))
    # the needle does bend
    assert abs(df["tip_deflection_mm"].iloc[-1]) > 0.1


def test_simulate_json(default_run):
    _, out = default_run
    meta = json.loads((out / "simulation.json").read_text())
    for key in ("step_mm", "package_version", "run_time_s", "settings"):
        assert key in meta, key
    assert meta["step_mm"] == pytest.approx(0.2, rel=1e-12)
    assert meta["package_version"] == needle_id.__version__
    assert meta["run_time_s"] > 0
    assert meta["settings"]["n_modes"] == 4
    assert meta["settings"]["step_m"] == pytest.approx(2e-4)
    assert meta["template"] is None
    assert meta["final_tip_deflection_mm"] == pytest.approx(_final_deflection(out), abs=1e-6)
    assert meta["inputs_cli"]["depth_mm"] == 30.0 and meta["inputs_cli"]["velocity_mm_s"] == 10.0


def test_simulate_png(default_run):
    _, out = default_run
    data = (out / "simulation.png").read_bytes()
    assert len(data) > 1000
    assert data[:8] == b"\x89PNG\r\n\x1a\n"


def test_simulate_prints_summary(tmp_path, capsys):
    assert _run(["simulate", "--velocity", "10", "--depth", "10", "--out", tmp_path / "o"]) == 0
    out = capsys.readouterr().out
    assert "final tip deflection" in out and str(tmp_path / "o") in out


def test_simulate_step_mm(tmp_path):
    out = tmp_path / "fine"
    assert _simulate(out, "--step-mm", "0.1") == 0
    meta = json.loads((out / "simulation.json").read_text())
    assert meta["step_mm"] == pytest.approx(0.1, rel=1e-12)
    assert meta["settings"]["step_m"] == pytest.approx(1e-4)


def test_simulate_modes(tmp_path):
    out = tmp_path / "m2"
    assert _simulate(out, "--modes", "2") == 0
    assert json.loads((out / "simulation.json").read_text())["settings"]["n_modes"] == 2


def test_simulate_rotations(tmp_path, default_run):
    out = tmp_path / "rot"
    assert _simulate(out, "--rotations", "10,20") == 0
    meta = json.loads((out / "simulation.json").read_text())
    np.testing.assert_allclose(meta["rotations"]["depths_m"], [0.01, 0.02])
    np.testing.assert_allclose(meta["rotations"]["event_times_s"], [1.0, 2.0])
    assert meta["inputs_cli"]["rotations_mm"] == [10.0, 20.0]
    df = pd.read_csv(out / "simulation.csv")
    assert df["depth_mm"].iloc[-1] == pytest.approx(30.0, abs=1e-9)
    # two rotations change the final deflection
    assert _final_deflection(out) != pytest.approx(_final_deflection(default_run[1]), abs=1e-3)


def test_simulate_template(tmp_path, default_run):
    out = tmp_path / "tpl"
    assert _simulate(out, "--template") == 0
    meta = json.loads((out / "simulation.json").read_text())
    assert meta["template"]["stiffness_N_m"] == pytest.approx(1e8)
    assert meta["template"]["distance_m"] == pytest.approx(0.005)
    assert meta["inputs_cli"]["template"] is True
    assert _final_deflection(out) != pytest.approx(_final_deflection(default_run[1]), abs=1e-6)


def test_simulate_replaces_existing_output(tmp_path):
    out = tmp_path / "again"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    assert _run(["simulate", "--velocity", "10", "--depth", "10", "--out", out]) == 0
    assert not (out / "stale.txt").exists()
    assert (out / "simulation.csv").is_file()
    assert _leftovers(tmp_path, "again") == []


# ---------------------------------------------------------------------------
# simulate: bad input
# ---------------------------------------------------------------------------
NEEDLE_ID_ERRORS = {
    "depth beyond needle": (["--depth", "250"], "needle length"),
    "rotation beyond depth": (["--depth", "30", "--rotations", "50"], "outside the insertion"),
    "implausible force": (["--depth", "30", "--tissue", "gelatin-table1"], "plausible range"),
    "template too deep": (["--depth", "180", "--template"], "template"),
    "velocity at V_l": (["--depth", "30", "--velocity", "145"], "V_l"),
    "step too large": (["--depth", "30", "--step-mm", "20"], "step_m"),
    "rotations not increasing": (["--depth", "30", "--rotations", "20,10"], "strictly increasing"),
}
ARGPARSE_ERRORS = {
    "modes 9": ["--depth", "30", "--modes", "9"],
    "modes 0": ["--depth", "30", "--modes", "0"],
    "velocity -1": ["--depth", "30", "--velocity", "-1"],
    "velocity 0": ["--depth", "30", "--velocity", "0"],
    "depth abc": ["--depth", "abc"],
    "rotations abc": ["--depth", "30", "--rotations", "a,b"],
    "unknown tissue": ["--depth", "30", "--tissue", "jelly"],
}


def _simulate_args(extra, out):
    # a --velocity in ``extra`` overrides the default one (argparse keeps the last)
    return ["simulate", "--velocity", "10", *extra, "--out", out]


@pytest.mark.parametrize("extra,needle", NEEDLE_ID_ERRORS.values(), ids=NEEDLE_ID_ERRORS.keys())
def test_simulate_bad_input_returns_nonzero_with_one_line(tmp_path, capsys, extra, needle):
    out = tmp_path / "fresh"
    code = _run(_simulate_args(extra, out))
    assert code not in (0, None)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("needle-id: error:")
    assert needle in lines[0]
    # atomic writing: nothing is left behind
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("extra", ARGPARSE_ERRORS.values(), ids=ARGPARSE_ERRORS.keys())
def test_simulate_argparse_errors_exit_2(tmp_path, capsys, extra):
    out = tmp_path / "fresh"
    with pytest.raises(SystemExit) as exc:
        main(_simulate_args(extra, str(out)))
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists()


def test_modes_error_message_names_range(capsys, tmp_path):
    assert _run(_simulate_args(["--depth", "30", "--modes", "9"], tmp_path / "x")) == 2
    assert "1..8" in capsys.readouterr().err


def test_failed_run_keeps_previous_result(tmp_path, capsys):
    out = tmp_path / "keep"
    assert _run(["simulate", "--velocity", "10", "--depth", "10", "--out", out]) == 0
    before = (out / "simulation.csv").read_bytes()
    assert _run(["simulate", "--velocity", "10", "--depth", "250", "--out", out]) == 2
    assert (out / "simulation.csv").read_bytes() == before
    assert _leftovers(tmp_path, "keep") == []


def test_subprocess_exit_code_and_single_stderr_line(tmp_path):
    out = tmp_path / "sub"
    proc = subprocess.run(
        [sys.executable, "-m", "needle_id.cli", "simulate", "--velocity", "10", "--depth", "250",
         "--out", str(out)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
        env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode != 0
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("needle-id: error:")
    assert "needle length" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not out.exists()


# ---------------------------------------------------------------------------
# known bugs (see the report of the test author); remove the marker when fixed
# ---------------------------------------------------------------------------
def test_out_below_a_regular_file_gives_clean_error(tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("")
    assert _run(["simulate", "--velocity", "10", "--depth", "10", "--out", blocker / "sub"]) == 2
    assert capsys.readouterr().err.startswith("needle-id: error:")


def test_out_on_a_regular_file_leaves_no_hidden_leftover(tmp_path):
    target = tmp_path / "afile"
    target.write_text("user data")
    _run(["simulate", "--velocity", "10", "--depth", "10", "--out", target])
    assert _leftovers(tmp_path, "afile") == []


# ---------------------------------------------------------------------------
# help, version, presets
# ---------------------------------------------------------------------------
def test_main_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("simulate", "convergence", "presets"):
        assert cmd in out, cmd


@pytest.mark.parametrize("cmd", ["simulate", "convergence"])
def test_subcommand_help(capsys, cmd):
    with pytest.raises(SystemExit) as exc:
        main([cmd, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"needle-id {cmd}" in out
    for opt in ("--velocity", "--depth", "--out", "--rotations", "--template", "--modes",
                "--step-mm", "--tissue", "--needle"):
        assert opt in out, opt


def test_presets_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["presets", "--help"])
    assert exc.value.code == 0
    assert "needle-id presets" in capsys.readouterr().out


def test_no_command_is_an_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert needle_id.__version__ in capsys.readouterr().out


def test_presets_lists_names(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    assert "brachytherapy-18G" in out and "nitinol-wire" in out
    for t in ("gelatin", "plastisol", "beef", "gelatin-table1"):
        assert t in out
    # the radius-derived section of the 18G needle is printed
    assert "4.615e-07" in out


def test_presets_emit_no_warnings(recwarn, capsys):
    assert main(["presets"]) == 0
    assert not [w for w in recwarn if issubclass(w.category, UserWarning)]


# ---------------------------------------------------------------------------
# convergence
# ---------------------------------------------------------------------------
def test_convergence(tmp_path):
    out = tmp_path / "conv"
    assert _run(["convergence", "--velocity", "40", "--depth", "20", "--out", out]) == 0
    steps = pd.read_csv(out / "step_convergence.csv")
    modes = pd.read_csv(out / "mode_convergence.csv")
    assert len(steps) >= 3
    assert "final_tip_deflection_mm" in steps.columns and "step_mm" in steps.columns
    assert np.all(np.diff(steps["step_mm"]) < 0)
    # the default step is converged to < 0.05 mm against the finest one
    row = steps.loc[np.isclose(steps["step_mm"], 0.2)]
    assert len(row) == 1 and abs(float(row["error_vs_finest_mm"].iloc[0])) < 0.05
    assert len(modes) == 8
    assert modes["n_modes"].tolist() == list(range(1, 9))
    assert np.all(np.isfinite(modes["final_tip_deflection_mm"]))
    png = (out / "convergence.png").read_bytes()
    assert len(png) > 1000 and png[:4] == b"\x89PNG"
    assert _leftovers(tmp_path, "conv") == []


def test_convergence_bad_input_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "conv"
    assert _run(["convergence", "--velocity", "40", "--depth", "250", "--out", out]) == 2
    assert capsys.readouterr().err.startswith("needle-id: error:")
    assert not out.exists()


def test_simulate_is_adaptive_by_default_and_fixed_on_request(tmp_path, default_run):
    """Adaptive steps by default (fewer steps), ``--stepping fixed`` the graded grid; same deflection."""
    meta = json.loads((default_run[1] / "simulation.json").read_text())
    assert meta["stepping"] == "adaptive" and meta["inputs_cli"]["stepping"] == "adaptive"
    out = tmp_path / "fixed"
    assert _simulate(out, "--stepping", "fixed") == 0
    fixed = json.loads((out / "simulation.json").read_text())
    assert fixed["stepping"] == "fixed" and fixed["settings"]["stepping"] == "fixed"
    assert meta["n_steps"] < fixed["n_steps"]
    assert _final_deflection(out) == pytest.approx(_final_deflection(default_run[1]), abs=0.01)
