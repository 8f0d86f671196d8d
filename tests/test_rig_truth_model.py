"""Pluggable truth model of the virtual rig: a foreign model renders a dataset the chain reads.

The foreign model here is deliberately *not* needle-id's physics: a kinematic
(bicycle-type) needle whose inserted part follows a cut path of constant
curvature (sign flipped at each rotation), rigid outside the tissue, with a
strain-stiffening lateral law at the base, a constant cutting force and Coulomb
friction.  The rig must write its F/T loads and draw its shape exactly as it
does for the simulator, and the loaders, validator and tracker must read the result.
"""

from __future__ import annotations

import tomllib
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from needle_id.data.rig import load_truth, synthesize_dataset
from needle_id.data.rig.truth_model import TruthModelInput, TruthModelOutput
from needle_id.errors import ParameterError

CURV = 2.0          # path curvature [1/m]


def _path(depth: np.ndarray, rot_depths: np.ndarray, sign0: float, kappa: float) -> np.ndarray:
    """Lateral path p(d) of a constant-curvature cut whose sign flips at each rotation depth."""
    sign = sign0 * (-1.0) ** np.searchsorted(np.sort(rot_depths), depth, side="right")
    dd = np.diff(depth, prepend=depth[0])
    slope = np.cumsum(kappa * sign * dd)
    return np.cumsum(slope * dd)


def kinematic_needle(inp: TruthModelInput) -> TruthModelOutput:
    """Foreign truth model (the protocol's callable): kinematic arc path, stiffening base spring."""
    par = inp.parameters
    kappa = float(par.get("curvature_1_m", CURV))
    k1 = float(par.get("lateral_k_N_m", 500.0))
    w0 = float(par.get("lateral_w0_m", 1e-4))
    f_cut = float(par.get("cutting_N", 0.6))
    mu = float(par.get("friction_N_m", 4.0))
    prof = inp.profile
    l = inp.needle.length_m
    T = prof.duration_s
    t = np.linspace(0.0, T, int(T * 400) + 2)
    X = prof.position(t)
    V = np.gradient(X, t)
    rot_t = inp.rotations.event_times_s(prof)
    rot_d = prof.position(rot_t) if rot_t.size else np.zeros(0)
    dgrid = np.linspace(0.0, max(prof.max_depth_m, 1e-6), 2001)
    p = _path(dgrid, rot_d, float(inp.rotations.initial_sign), 0.0 if inp.kind == "cutting" else kappa)
    x = np.linspace(0.0, l, 121)
    d_of_x = x[None, :] - l + X[:, None]                      # tissue depth of each needle point
    w = np.where(d_of_x > 0.0, np.interp(np.clip(d_of_x, 0.0, None), dgrid, p), 0.0)
    w_tip = w[:, -1]
    cutting = np.where((V > 1e-6) & (X >= np.maximum.accumulate(X) - 1e-9) & (X > 0), f_cut, 0.0)
    friction = mu * np.clip(X, 0.0, None) * np.tanh(V / 1e-3)
    Fx = cutting + friction + inp.carrier.mass_kg * prof.acceleration(t)
    Fy = -k1 * w_tip * (1.0 + (w_tip / w0) ** 2)          # strain-stiffening base law
    return TruthModelOutput(time_s=t, x_m=x, deflection_m=w, Fx_N=Fx, Fy_N=Fy, Mz_Nm=Fy * l,
                            cutting_axial_N=cutting)


def not_an_output(inp: TruthModelInput) -> dict:
    return {"time_s": [0.0]}


TRUTH = """
name = "foreign"
[model]
callable = "{callable}"
[model.parameters]
curvature_1_m = {kappa}
[protocol]
insertion_depth_mm = 30.0
pre_s = 0.8
post_s = 0.3
[protocol.friction]
trials = 1
duration_s = 4.0
amplitude_mm = 4.0
mean_depth_mm = 12.0
[protocol.cutting]
velocities_mm_s = [20.0]
trials = 1
depth_mm = 15.0
[protocol.relaxation]
depths_mm = [5.0]
hold_s = 1.0
[[protocol.insertions]]
velocity_mm_s = 20.0
rotations_mm = [15.0]
repeats = 1
[board]
n_poses = 6
"""


def _truth_text(fn: str = "kinematic_needle") -> str:
    return TRUTH.format(callable=f"{__name__}:{fn}", kappa=CURV)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> dict:
    base = tmp_path_factory.mktemp("foreign")
    path = base / "foreign.toml"
    path.write_text(_truth_text())
    return {"truth": path, "root": synthesize_dataset(path, base / "ds", seed=3)}


def _ins_truth(truth):
    """The foreign model's insertion, re-run: (output, profile input)."""
    from needle_id.data.rig.protocol import experiment_specs
    from needle_id.data.rig.synth import simulate_experiment, trial_tissue

    spec = next(s for s in experiment_specs(truth) if s.kind == "insertion")
    plan, prof, run, _ = simulate_experiment(truth, spec, trial_tissue(truth, 3, spec.id))
    return spec, plan, run


def test_truth_names_the_model_and_reads_back(foreign) -> None:
    written = tomllib.loads((foreign["root"] / "truth.toml").read_text())
    assert written["model"]["callable"].endswith(":kinematic_needle")
    assert written["model"]["parameters"]["curvature_1_m"] == CURV
    assert load_truth(foreign["root"] / "truth.toml") == load_truth(foreign["truth"])
    assert "kinematic" not in (foreign["root"] / "manifest.toml").read_text()


def test_dataset_validates_and_loads(foreign) -> None:
    from needle_id.data import open_dataset
    from needle_id.data.validation import validate_dataset

    report = validate_dataset(foreign["root"])
    assert report.ok, report.format()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(foreign["root"])
    kinds = {e.kind for e in ds.experiments()}
    assert {"friction", "cutting", "insertion", "relaxation", "calibration"} <= kinds


def test_ft_record_carries_the_foreign_loads(foreign) -> None:
    truth = load_truth(foreign["truth"])
    spec, plan, run = _ins_truth(truth)
    ft = pd.read_csv(foreign["root"] / spec.files["ft"])
    # stiffening base law Fy = -k w (1 + (w/w0)^2), far from anything the simulator would give
    fy_true = np.interp(ft.time_s, run.time_s, run.Fy_N)
    assert np.abs(fy_true).max() > 0.02
    assert np.sqrt(np.mean((ft.Fy_N - fy_true) ** 2)) < 0.05
    moving = (ft.time_s > 1.2) & (ft.time_s < 2.0)
    fx_model = np.interp(ft.time_s[moving], run.time_s, run.Fx_N)
    assert np.median(ft.Fx_N[moving] - fx_model) == pytest.approx(0.0, abs=0.05)
    # the camera-free chain: tip path of the foreign model = the analytic arc
    d = np.linspace(0.0, 0.015, 31)
    assert np.allclose(run.tip_deflection_at_depth(d), 0.5 * CURV * d**2, rtol=0.02, atol=1e-7)


@pytest.mark.slow
def test_tracker_reads_the_foreign_frames(foreign, tmp_path) -> None:
    from needle_id.data import open_dataset
    from needle_id.tracking import track
    from needle_id.tracking.calibration import calibrate_board

    truth = load_truth(foreign["truth"])
    spec, plan, run = _ins_truth(truth)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(foreign["root"])
    cal = ds.calibration()
    s = cal.settings
    calib = calibrate_board(cal.images(), tuple(s["inner_corners"]), s["square_mm"], cal.plane_image())
    cam = ds.manifest.camera
    track(ds.experiment(spec.id), tmp_path / spec.id, calibration=calib, entry_mm=cam.entry_point_mm,
          direction=cam.insertion_direction)
    df = pd.read_csv(tmp_path / spec.id / "tip_track.csv").dropna(subset=["tip_x_px"])
    df = df[df.tip_depth_mm > 3.0]
    assert len(df) > 10
    w_true = 1e3 * run.tip_deflection_at_depth(1e-3 * df.tip_depth_mm.to_numpy())
    assert np.abs(w_true).max() > 0.1                       # the arc is visible (0.1-0.3 mm)
    assert np.sqrt(np.mean((df.tip_deflection_mm.to_numpy() - w_true) ** 2)) < 0.1


def test_bad_callables_are_clear_errors(tmp_path: Path) -> None:
    for spec, msg in (("no_colon", "module:function"), ("nonexistent_mod_xyz:f", "cannot import"),
                      (f"{__name__}:missing_fn", "has no")):
        p = tmp_path / "t.toml"
        p.write_text(f'[model]\ncallable = "{spec}"\n')
        with pytest.raises(ParameterError, match=msg):
            load_truth(p)
    p = tmp_path / "bad.toml"
    p.write_text(_truth_text("not_an_output"))
    with pytest.raises(ParameterError, match="expected needle_id.data.rig.truth_model.TruthModelOutput"):
        synthesize_dataset(p, tmp_path / "out", seed=1)
