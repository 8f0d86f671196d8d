"""Agreement with the independent reference implementation of MODEL-NOTES.

Same inputs and modelling choices as stated there: Table II needle with A, I
from the radii, n = 4, nu = 0.49, K_I0 = 2707 (gelatin) / 1524 (plastisol)
Pa sqrt(m), no friction, no template, body-frame damping, tip force resolved as
in point 3, constant velocity to 140 mm.  Tolerance 0.05 mm.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from needle_id.model import InsertionProfile, ModelOptions, RotationSchedule, SimulationSettings, simulate

from conftest import frictionless

# (tissue, v [mm/s], rotations [mm], entry, tip at 70 mm, final tip) [mm]
CASES = [
    ("gelatin", 5, (), "literal", 12.34, 17.93),
    ("gelatin", 40, (), "literal", 4.33, 6.57),
    ("gelatin", 5, (40,), "literal", 11.86, 15.60),
    ("gelatin", 5, (40, 80), "literal", 11.86, 16.60),
    ("gelatin", 5, (), "ramped", 1.715, 3.513),
    ("gelatin", 40, (), "ramped", 1.569, 3.222),
    ("gelatin", 5, (40,), "ramped", 1.235, 1.186),
    ("gelatin", 5, (40, 80), "ramped", 1.235, 2.183),
    ("plastisol", 5, (), "ramped", 0.845, 1.583),
]


@pytest.mark.parametrize("tissue,v,rot,entry,at70,final", CASES)
def test_reference_case(needle, tissue, v, rot, entry, at70, final):
    r = simulate(needle, frictionless(tissue), InsertionProfile.constant_velocity(1e-3 * v, 0.14),
                 rotations=RotationSchedule.at_depths_mm(*rot), options=ModelOptions(entry=entry))
    assert 1e3 * r.tip_deflection_at_depth(0.07) == pytest.approx(at70, abs=0.05)
    assert 1e3 * r.final_tip_deflection_m == pytest.approx(final, abs=0.05)
    # the fixed 0.2 mm grid (the compatibility default) agrees with the adaptive default
    f = simulate(needle, frictionless(tissue), InsertionProfile.constant_velocity(1e-3 * v, 0.14),
                 rotations=RotationSchedule.at_depths_mm(*rot), settings=SimulationSettings(entry=entry))
    assert f.info["stepping"] == "fixed" and r.info["stepping"] == "adaptive"
    assert abs(f.final_tip_deflection_m - r.final_tip_deflection_m) < 0.01e-3


@pytest.mark.parametrize("v,rot,final", [(5, (), 17.05), (5, (40,), 5.72), (5, (40, 80), 10.59),
                                         (50, (), 16.81)])
def test_usable_cutting_scale_cases(needle, v, rot, final):
    """MODEL-NOTES: ramped, K_I0 = 6000 Pa sqrt(m); reference trusted to about 0.01 mm."""
    tis = dataclasses.replace(frictionless("gelatin"), K_I0_Pa_sqrt_m=6000.0)
    r = simulate(needle, tis, InsertionProfile.constant_velocity(1e-3 * v, 0.14),
                 rotations=RotationSchedule.at_depths_mm(*rot))
    assert 1e3 * r.final_tip_deflection_m == pytest.approx(final, abs=0.05)


def test_reference_cutting_forces(needle):
    from needle_id.model import cutting_force_N

    assert float(cutting_force_N(0.005, frictionless("gelatin"), needle)) == pytest.approx(0.1228, abs=2e-4)
    assert float(cutting_force_N(0.04, frictionless("gelatin"), needle)) == pytest.approx(0.2013, abs=2e-4)
    assert float(cutting_force_N(0.005, frictionless("plastisol"), needle)) == pytest.approx(0.0959, abs=2e-4)
    tis = dataclasses.replace(frictionless("gelatin"), K_I0_Pa_sqrt_m=6000.0)
    assert float(cutting_force_N(0.005, tis, needle)) == pytest.approx(0.60, abs=0.005)
    assert float(cutting_force_N(0.05, tis, needle)) == pytest.approx(1.19, abs=0.005)


def test_rotation_reverses_the_path_only_with_ramped_entry(needle):
    """The qualitative finding of MODEL-NOTES: literal entry makes rotations nearly ineffective."""
    prof = InsertionProfile.constant_velocity(0.005, 0.14)
    rot = RotationSchedule.at_depths_mm(40)
    out = {}
    for entry in ("literal", "ramped"):
        s = SimulationSettings(entry=entry)
        plain = simulate(needle, frictionless("gelatin"), prof, settings=s)
        turned = simulate(needle, frictionless("gelatin"), prof, rotations=rot, settings=s)
        out[entry] = turned.final_tip_deflection_m / plain.final_tip_deflection_m
    assert out["literal"] > 0.8
    assert out["ramped"] < 0.4
    assert np.isfinite(list(out.values())).all()
