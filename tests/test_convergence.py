"""Convergence of the simulator in step and mode count, and the delay-state cross-check."""

from __future__ import annotations

import numpy as np
import pytest

from needle_id.model import InsertionProfile, RotationSchedule, SimulationSettings, simulate
from needle_id.model.convergence import mode_convergence
from needle_id.model.delay_form import simulate_delay_form
from needle_id.params import tissue_preset

from conftest import frictionless


@pytest.mark.parametrize("tissue", ["gelatin", "plastisol"])
@pytest.mark.parametrize("v", [0.005, 0.04])
def test_halving_default_step_changes_final_deflection_little(needle, tissue, v):
    prof = InsertionProfile.constant_velocity(v, 0.14)
    base = SimulationSettings()
    a = simulate(needle, tissue_preset(tissue), prof, settings=base)
    b = simulate(needle, tissue_preset(tissue), prof, settings=base.refined(2.0))
    assert abs(a.final_tip_deflection_m - b.final_tip_deflection_m) < 0.05e-3


def test_coarse_steps_are_already_accurate(needle):
    """The collocation treatment of the fresh path converges fast: 8x the default step
    (1.6 mm) is within 0.01 mm of a 64x finer step, rotations included."""
    prof = InsertionProfile.constant_velocity(0.005, 0.14)
    rot = RotationSchedule.at_depths_mm(40, 80)
    t = tissue_preset("gelatin")
    coarse, fine = (simulate(needle, t, prof, rotations=rot,
                                        settings=SimulationSettings(step_m=h, stepping="fixed"))
                    for h in (1.6e-3, 2.5e-5))
    assert abs(fine.final_tip_deflection_m) > 1e-3
    assert abs(coarse.final_tip_deflection_m - fine.final_tip_deflection_m) < 0.01e-3
    assert np.abs(coarse.tip_deflection_at_depth(fine.depth_m[::50])
                  - fine.tip_deflection_m[::50]).max() < 0.02e-3


def test_literal_entry_converges_too(needle):
    prof = InsertionProfile.constant_velocity(0.005, 0.14)
    s = SimulationSettings(entry="literal")
    a = simulate(needle, frictionless("gelatin"), prof, settings=s)
    b = simulate(needle, frictionless("gelatin"), prof, settings=s.refined(2.0))
    assert abs(a.final_tip_deflection_m - b.final_tip_deflection_m) < 0.05e-3


def test_mode_table_converges_monotonically(needle):
    """Fig. 8b analogue: changes shrink with n (4 modes are not mode-converged to 0.05 mm)."""
    df = mode_convergence(needle, tissue_preset("gelatin"), InsertionProfile.constant_velocity(0.005, 0.14))
    assert list(df["n_modes"]) == list(range(1, 9))
    ch = df["change_mm"].to_numpy()[1:]
    assert np.all(ch > 0)
    assert np.all(np.diff(ch) < 0)
    assert ch[-1] < 0.05
    assert df["final_tip_deflection_mm"].iloc[-1] - df["final_tip_deflection_mm"].iloc[3] < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("rot", [(), (40,)])
def test_depth_stored_path_agrees_with_delay_state_form(needle, rot):
    """Two path representations and two integrators agree to 0.005 mm over the whole depth.

    The remaining difference is the delay form's adaptive-step tolerance (rtol 1e-6)
    and the depth path's step; both are below 0.002 mm here.
    """
    tis = tissue_preset("gelatin")
    rs = RotationSchedule.at_depths_mm(*rot)
    d = simulate_delay_form(needle, tis, 0.005, 0.07, rotations=rs, n_out=351)
    r = simulate(needle, tis, InsertionProfile.constant_velocity(0.005, 0.07), rotations=rs)
    w = np.interp(d["depth_m"], r.depth_m, r.tip_deflection_m)
    assert np.abs(w - d["tip_deflection_m"]).max() < 0.005e-3
    assert abs(d["tip_deflection_m"][-1]) > 0.5e-3
