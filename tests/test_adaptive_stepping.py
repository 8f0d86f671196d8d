"""The adaptive stepping (the default) against fine fixed steps, and the options/solver split."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from needle_id.errors import ParameterError
from needle_id.model import (InsertionProfile, ModelOptions, RotationSchedule, SimulationSettings,
                             SolverSettings, simulate)
from needle_id.params import template_preset, tissue_preset

#: issue 12: the default must stay within these of a fine fixed step [m]
FINAL_TOL_M, ALONG_TOL_M = 0.01e-3, 0.02e-3

V5 = 0.005

CASES = {
    "rotations": dict(profile=InsertionProfile.constant_velocity(V5, 0.14),
                      rotations=RotationSchedule.at_depths_mm(30, 60, 90)),
    "template": dict(profile=InsertionProfile.constant_velocity(V5, 0.1), template=template_preset()),
    "velocity changes": dict(profile=InsertionProfile.piecewise([(4.0, V5), (1.0, 0.02), (6.0, 0.002),
                                                                 (2.0, 0.01)])),
    "pause and retraction": dict(profile=InsertionProfile.piecewise(
        [(8.0, V5), (2.0, 0.0), (2.0, -V5), (1.0, 0.0), (5.0, V5)]),
        rotations=RotationSchedule(times_s=(9.0,))),
    "literal entry, 40 mm/s": dict(profile=InsertionProfile.constant_velocity(0.04, 0.14),
                                   options=ModelOptions(entry="literal")),
}


def _errors(r, ref) -> tuple[float, float]:
    """Final and largest tip-deflection difference, compared in time (profiles can go back)."""
    w = np.interp(ref.time_s, r.time_s, r.tip_deflection_m)
    return abs(r.final_tip_deflection_m - ref.final_tip_deflection_m), float(np.abs(w - ref.tip_deflection_m).max())


@pytest.mark.parametrize("name", list(CASES))
def test_default_adaptive_stepping_meets_its_accuracy(needle, gelatin, name):
    kw = dict(CASES[name])
    options = kw.pop("options", None)
    ref = simulate(needle, gelatin, options=options,
                   solver=SolverSettings(stepping="fixed", step_m=2.5e-5), **kw)
    r = simulate(needle, gelatin, options=options, **kw)
    final, along = _errors(r, ref)
    assert abs(ref.final_tip_deflection_m) > 0.2e-3
    assert final < FINAL_TOL_M
    assert along < ALONG_TOL_M
    assert r.info["stepping"] == "adaptive"
    assert r.info["n_steps"] < ref.info["n_steps"] / 4     # far fewer steps than the reference
    # a tighter tolerance stays well inside (near the reference's own error for literal entry)
    tight = simulate(needle, gelatin, options=options, solver=SolverSettings(tolerance_m=1e-9), **kw)
    tight_final, tight_along = _errors(tight, ref)
    assert tight_final < 0.5 * FINAL_TOL_M and tight_along < 0.5 * ALONG_TOL_M


def test_steps_end_on_events(needle, gelatin):
    """Rotations and velocity changes are step nodes; cutting stops exactly in the old path."""
    kw = CASES["pause and retraction"]
    r = simulate(needle, gelatin, **kw)
    for t_ev in (8.0, 9.0, 10.0, 12.0, 13.0, 15.0):     # 15 s: back at 40 mm, uncut tissue
        assert np.min(np.abs(r.time_s - t_ev)) < 1e-9
    t = r.time_s
    assert np.all(r.cutting_transverse_N[(t > 8.0) & (t < 15.0 - 1e-9)] == 0.0)
    assert np.all(r.cutting_transverse_N[t > 15.0 + 1e-6] != 0.0)
    assert r.path_depth_m.max() == pytest.approx(0.055, abs=1e-9)


def test_tolerance_is_followed_and_step_halving_tightens_it(needle, gelatin):
    prof = InsertionProfile.constant_velocity(V5, 0.14)
    ref = simulate(needle, gelatin, prof, solver=SolverSettings(stepping="fixed", step_m=2.5e-5))
    errs, steps = [], []
    for tol in (1e-6, 1e-7, 1e-8):
        r = simulate(needle, gelatin, prof, solver=SolverSettings(tolerance_m=tol))
        errs.append(_errors(r, ref)[1])
        steps.append(r.info["n_steps"])
    assert steps[0] < steps[1] < steps[2]
    assert errs[2] < errs[0]
    base = SimulationSettings(stepping="adaptive")
    assert base.refined(2.0).split()[1].effective_tolerance_m == pytest.approx(
        base.split()[1].effective_tolerance_m / 8)
    a = simulate(needle, gelatin, prof, settings=base)
    b = simulate(needle, gelatin, prof, settings=dataclasses.replace(base, step_m=base.step_m / 2))
    assert abs(a.final_tip_deflection_m - b.final_tip_deflection_m) < 0.01e-3
    assert b.info["n_steps"] > a.info["n_steps"]


def test_options_and_solver_split(needle, gelatin):
    prof = InsertionProfile.constant_velocity(0.02, 0.1)
    flat = SimulationSettings(n_modes=3, entry="literal", damping_frame="material", step_m=3e-4)
    opts, sol = flat.split()
    assert opts == ModelOptions(entry="literal", damping_frame="material")
    assert sol == SolverSettings(n_modes=3, step_m=3e-4, stepping="fixed")   # the compat default
    assert SimulationSettings().split()[1].stepping == "fixed"
    assert SimulationSettings.combine(opts, sol) == flat
    a = simulate(needle, gelatin, prof, settings=flat)
    b = simulate(needle, gelatin, prof, options=opts, solver=sol)
    np.testing.assert_array_equal(a.tip_deflection_m, b.tip_deflection_m)
    assert b.info["options"]["damping_frame"] == "material" and b.info["solver"]["n_modes"] == 3
    with pytest.raises(ParameterError, match="not both"):
        simulate(needle, gelatin, prof, settings=flat, options=opts)
    with pytest.raises(ParameterError, match="stepping"):
        SolverSettings(stepping="rk4")
    with pytest.raises(ParameterError, match="tolerance"):
        SimulationSettings(tolerance_m=-1.0)


def test_adaptive_rejects_an_unreachable_tolerance(needle):
    with pytest.raises(ParameterError, match="did not finish"):
        simulate(needle, tissue_preset("gelatin"), InsertionProfile.constant_velocity(V5, 0.02),
                 solver=SolverSettings(tolerance_m=1e-30, step_m=1e-2))


@pytest.mark.slow
def test_adaptive_at_rig_settings_is_as_accurate_as_the_rigs_fixed_step(needle, gelatin):
    """8 modes, step_m = 0.05 mm (the virtual rig's truth settings), rotations at 40 and 80 mm."""
    prof = InsertionProfile.constant_velocity(V5, 0.14)
    rot = RotationSchedule.at_depths_mm(40, 80)
    ref = simulate(needle, gelatin, prof, rotations=rot,
                   solver=SolverSettings(n_modes=8, stepping="fixed", step_m=1.25e-5))
    d = ref.depth_m[1:]
    errs = {}
    for stepping in ("fixed", "adaptive"):
        r = simulate(needle, gelatin, prof, rotations=rot,
                     settings=SimulationSettings(n_modes=8, step_m=5e-5, stepping=stepping))
        errs[stepping] = (abs(r.final_tip_deflection_m - ref.final_tip_deflection_m),
                          np.abs(r.tip_deflection_at_depth(d) - ref.tip_deflection_m[1:]).max())
    assert errs["adaptive"][0] <= errs["fixed"][0] + 1e-9
    assert errs["adaptive"][1] <= errs["fixed"][1] + 1e-9
