"""The report's friction standard errors include the trial-to-trial scatter the cutting trials show (issue 9)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from needle_id.identify.trial_friction import ONE_TRIAL_NOTE, friction_interval_sd
from needle_id.params import LuGreParams
from needle_id.pipeline.stage_results import CuttingResult, FrictionResult
from needle_id.reports.fit_report import parameter_records

LUGRE = LuGreParams(coulomb_N_m=1.0, static_N_m=1.4, stribeck_velocity_m_s=0.002, viscous_Ns_m2=20.0,
                    bristle_stiffness_N_m2=2e4, bristle_damping_Ns_m2=50.0)
TABLE = {"parameters": {k: {"stderr": 0.005 * v, "ci95": [0.99 * v, 1.01 * v], "identifiable": True,
                            "note": ONE_TRIAL_NOTE}
                        for k, v in vars(LUGRE).items()}}


def _outcomes(between):
    done = lambda r: SimpleNamespace(status="done", result=r)     # noqa: E731
    cut = CuttingResult({}, {}, 0.01, 3e4, "relaxation", friction_between_trials=between)
    return {"friction": done(FrictionResult(LUGRE, 0.01, TABLE)), "cutting": done(cut)}


def _rows(between):
    return {r["parameter"]: r for r in parameter_records(_outcomes(between))}


def test_without_cutting_scatter_the_friction_fit_is_reported_as_it_is():
    rows = _rows(None)
    assert rows["coulomb_N_m"]["stderr"] == pytest.approx(0.005)
    assert rows["coulomb_N_m"]["note"].startswith("one friction trial")


def test_cutting_trials_scatter_widens_the_friction_errors():
    # 8 % trial-to-trial scatter and a cutting-trial line 10 % above the friction test's Coulomb value
    between = {"n": 30.0, "rel_sd": 0.08, "coulomb_N_m": 1.1, "coulomb_se_N_m": 0.02,
               "viscous_Ns_m2": 21.0, "viscous_se_Ns_m2": 1.0}
    rows = _rows(between)
    c = rows["coulomb_N_m"]
    expect = math.sqrt(0.005**2 + 0.08**2 + (0.1**2 - 0.005**2 - 0.08**2 - 0.02**2))
    assert c["stderr"] == pytest.approx(expect)
    assert c["stderr"] == pytest.approx(friction_interval_sd(1.0, 0.005, between, "coulomb_N_m"))
    assert c["ci95"][0] < 1.0 - 1.9 * expect and c["ci95"][1] > 1.1        # covers the cutting trials' line
    assert "30 cutting trials" in c["note"] and "one friction trial" not in c["note"]
    # the static level has no line of its own: it takes the Coulomb level's relative excess (one
    # friction trial's draw is a common factor of all its levels; issue 11g)
    excess_rel2 = 0.1**2 - 0.005**2 - 0.08**2 - 0.02**2
    assert rows["static_N_m"]["stderr"] == pytest.approx(1.4 * math.sqrt(0.005**2 + 0.08**2 + excess_rel2))
    # parameters the cutting trials do not see keep the friction test's own error
    assert rows["stribeck_velocity_m_s"]["stderr"] == pytest.approx(0.005 * 0.002)
