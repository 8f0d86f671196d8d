"""Tracker accuracy on virtual-rig frames with known truth (the bundled demo dataset)."""

from __future__ import annotations

import tomllib
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1] / "datasets" / "demo-gelatin"
pytestmark = pytest.mark.skipif(not (ROOT / "manifest.toml").exists(), reason="demo dataset not present")


@pytest.fixture(scope="module")
def rig():
    from needle_id.data import open_dataset
    from needle_id.data.rig import load_truth
    from needle_id.data.rig.protocol import experiment_specs
    from needle_id.tracking.calibration import calibrate_board

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(ROOT)
        truth = load_truth(ROOT / "truth.toml")
    seed = tomllib.loads((ROOT / "truth.toml").read_text())["seed"]
    cal = ds.calibration()
    s = cal.settings
    calib = calibrate_board(cal.images(), tuple(s["inner_corners"]), s["square_mm"], cal.plane_image())
    return ds, truth, seed, {sp.id: sp for sp in experiment_specs(truth)}, calib


def _errors(rig, exp_id, tmp_path):
    from needle_id.data.rig.camera import Camera
    from needle_id.data.rig.synth import _tip_plane_mm, simulate_experiment, trial_tissue
    from needle_id.tracking import track

    ds, truth, seed, specs, calib = rig
    _, _, res, _ = simulate_experiment(truth, specs[exp_id], trial_tissue(truth, seed, exp_id))
    cam = ds.manifest.camera
    track(ds.experiment(exp_id), tmp_path / exp_id, calibration=calib, entry_mm=cam.entry_point_mm,
          direction=cam.insertion_direction)
    df = pd.read_csv(tmp_path / exp_id / "tip_track.csv")
    found = df.dropna(subset=["tip_x_px"])
    found = found[found.tip_depth_mm > 2.0]
    t_daq = found.time_s.to_numpy() - truth.camera.clock_offset_s
    px_true = Camera.from_truth(truth.camera).project(_tip_plane_mm(truth, res, t_daq))
    px_err = np.c_[found.tip_x_px, found.tip_y_px] - px_true
    w_true = 1e3 * res.tip_deflection_at_depth(1e-3 * found.tip_depth_mm.to_numpy())
    return df, px_err, found.tip_deflection_mm.to_numpy() - w_true, res


def test_calibration_of_the_rig_camera(rig):
    calib = rig[4]
    assert calib.reprojection_error_px < 0.5
    assert calib.mm_per_px == pytest.approx(0.141, rel=0.03)


def _summary(exp_id, px_err, w_err):
    rms_px = float(np.sqrt(np.mean((px_err**2).sum(axis=1))))
    rms_mm = float(np.sqrt(np.mean(w_err**2)))
    print(f"{exp_id}: tip error {rms_px:.3f} px RMS (along {np.sqrt(np.mean(px_err[:, 0]**2)):.3f}, "
          f"across {np.sqrt(np.mean(px_err[:, 1]**2)):.3f}), deflection error {rms_mm:.4f} mm RMS")
    return rms_px, rms_mm


@pytest.mark.slow
@pytest.mark.parametrize("exp_id", ["ins-v05-r1", "ins-v50-r1", "ins-v05-rot40-80-r1"])
def test_tip_error_on_rig_frames(rig, exp_id, tmp_path):
    df, px_err, w_err, res = _errors(rig, exp_id, tmp_path)
    assert df.tip_x_px.notna().mean() > 0.9
    rms_px, rms_mm = _summary(exp_id, px_err, w_err)
    assert rms_px <= 0.5
    assert rms_mm <= 0.1


@pytest.mark.slow
def test_template_insertion_is_tracked(rig, tmp_path):
    """The needle is in view from the first frame (template in front): auto background falls back.

    The template edge and the needle stub between template and gel are in view from frame 0;
    every tracked frame is compared with the true tip projected at the same time (the last
    frames are taken during the rest after the insertion, not at the final depth only).
    """
    df, px_err, w_err, res = _errors(rig, "ins-v05-tpl-r1", tmp_path)
    assert df.tip_x_px.notna().mean() > 0.9
    rms_px, rms_mm = _summary("ins-v05-tpl-r1", px_err, w_err)
    assert rms_px <= 0.5
    assert rms_mm <= 0.1
