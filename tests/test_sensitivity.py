"""Sensitivities of the tip deflection to K_s and C_s, and the frozen time grid."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from needle_id.errors import ParameterError
from needle_id.model import (InsertionProfile, RotationSchedule, SolverSettings, simulate,
                             simulate_sensitivities)

V5 = 0.005


def test_time_grid_replays_an_adaptive_run(needle, gelatin):
    prof = InsertionProfile.constant_velocity(V5, 0.1)
    rot = RotationSchedule.at_depths_mm(50)
    a = simulate(needle, gelatin, prof, rotations=rot)
    b = simulate(needle, gelatin, prof, rotations=rot, time_grid=a.time_s)
    assert b.info["stepping"] == "grid"
    np.testing.assert_allclose(b.tip_deflection_m, a.tip_deflection_m, rtol=0, atol=1e-12)
    with pytest.raises(ParameterError, match="time_grid"):
        simulate(needle, gelatin, prof, time_grid=a.time_s[:-1])


@pytest.mark.parametrize("rot", [(), (40,)])
def test_sensitivities_match_finite_differences_of_fine_fixed_runs(needle, gelatin, rot):
    """Independent check: central differences (5 %) of 0.05 mm fixed-step runs, compared along the depth."""
    prof = InsertionProfile.constant_velocity(V5, 0.12)
    rs = RotationSchedule.at_depths_mm(*rot)
    sens = simulate_sensitivities(needle, gelatin, prof, rotations=rs)
    fine = SolverSettings(stepping="fixed", step_m=5e-5)
    depths = np.linspace(0.01, 0.12, 23)
    w, dks, dcs = sens.at_depth(depths)
    for name, got in (("stiffness_Ks_N_m2", dks), ("damping_Cs_Ns_m2", dcs)):
        p = getattr(gelatin, name)
        up, dn = (simulate(needle, dataclasses.replace(gelatin, **{name: p * f}), prof, rotations=rs,
                           solver=fine).tip_deflection_at_depth(depths) for f in (1.05, 0.95))
        want = (up - dn) / (0.1 * p)
        scale = np.abs(want).max()
        assert scale * p > 1e-5                 # a 100 % change would move the tip by > 0.01 mm
        assert np.abs(got - want).max() < 0.03 * scale
    ref = simulate(needle, gelatin, prof, rotations=rs, solver=fine).tip_deflection_at_depth(depths)
    assert np.abs(w - ref).max() < 0.01e-3


def test_frozen_grid_derivative_does_not_depend_on_the_step(needle, gelatin):
    """On the frozen grid the simulator is smooth in K_s: 1e-6 and 1e-3 relative steps agree.
    (Separate adaptive runs at K_s and 1.01 K_s take different numbers of steps.)"""
    prof = InsertionProfile.constant_velocity(V5, 0.1)
    p = gelatin.stiffness_Ks_N_m2
    a = simulate_sensitivities(needle, gelatin, prof, rel_step=1e-6).d_tip_d_Ks[-1]
    b = simulate_sensitivities(needle, gelatin, prof, rel_step=1e-3).d_tip_d_Ks[-1]
    assert a == pytest.approx(b, rel=1e-4)
    with pytest.raises(ParameterError, match="rel_step"):
        simulate_sensitivities(needle, gelatin, prof, rel_step=0.5)
    n = [simulate(needle, dataclasses.replace(gelatin, stiffness_Ks_N_m2=p * f), prof).info["n_steps"]
         for f in (0.99, 1.01)]
    assert n[0] != n[1]


def test_grid_derivatives_forward_central_and_other_fields(needle, gelatin):
    """On one frozen grid: forward differences (from the given base run) agree with central ones,
    and any positive tissue field can be differentiated (K_I0 here)."""
    from needle_id.model.sensitivity import grid_derivatives

    prof = InsertionProfile.constant_velocity(V5, 0.08)
    base = simulate(needle, gelatin, prof)
    names = ("stiffness_Ks_N_m2", "K_I0_Pa_sqrt_m")
    cen = grid_derivatives(needle, gelatin, prof, names, base.time_s)
    fwd = grid_derivatives(needle, gelatin, prof, names, base.time_s, central=False, rel_step=1e-5, base=base)
    for c, f, n in zip(cen, fwd, names):
        scale = np.abs(c).max() * getattr(gelatin, n)
        assert scale > 1e-5                                   # a 100 % change moves the tip > 0.01 mm
        assert np.abs(f - c).max() * getattr(gelatin, n) < 1e-3 * scale
    with pytest.raises(ParameterError, match="positive"):
        grid_derivatives(needle, dataclasses.replace(gelatin, damping_Cs_Ns_m2=0.0), prof,
                         ("damping_Cs_Ns_m2",), base.time_s)
