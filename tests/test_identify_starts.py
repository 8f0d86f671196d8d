"""Data-driven starts and bounds, bound flags, design advice and the held-out misfit check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from needle_id.identify.checks import collect_warnings, misfit_flags, misfit_message, repeat_spread_mm
from needle_id.identify.design import cutting_design, design_advice_lines
from needle_id.identify.final_fit import fit_tissue
from needle_id.identify.problem import (DeflectionMeasurement, DeflectionProblem, InsertionCondition,
                                        TissueModel)
from needle_id.identify.starts import SCAN_RANGES, on_bound, scan_start
from needle_id.model import SimulationSettings
from needle_id.params import tissue_preset

#: A stiff, weakly damped phantom: the gelatin K_s/E rule would start K_s at 2.6 E = 1.6e5.
TRUE_KS, TRUE_CS = 4.0e5, 3.0e3


@pytest.fixture(scope="module")
def stiff(needle):
    truth = dataclasses.replace(tissue_preset("gelatin"), K_I0_Pa_sqrt_m=6000.0,
                                stiffness_Ks_N_m2=TRUE_KS, damping_Cs_Ns_m2=TRUE_CS)
    rig = TissueModel(needle, truth, settings=SimulationSettings(n_modes=6, step_m=2e-4))
    rng = np.random.default_rng(7)
    meas = []
    for v in (0.01, 0.05):
        c = InsertionCondition(f"v{1e3 * v:g}", v, 0.08)
        d = np.arange(1e-3, 0.08 + 1e-9, 1e-3)
        w = rig.simulate([TRUE_KS, TRUE_CS], c, d)
        meas.append(DeflectionMeasurement.from_repeats(
            c, [(d, w * (1 + rng.normal(0, 0.02)) + rng.normal(0, 3e-5, d.size)) for _ in range(3)]))
    start = dataclasses.replace(truth, stiffness_Ks_N_m2=1e5, damping_Cs_Ns_m2=1e4)
    model = TissueModel(needle, start, settings=SimulationSettings(n_modes=4, step_m=4e-4))
    return DeflectionProblem(model, tuple(meas))


def test_scan_finds_a_start_near_the_truth_of_a_non_gelatin_phantom(stiff):
    scan = scan_start(stiff, n_grid=7, n_refine=3)
    assert scan.bounds["stiffness_Ks_N_m2"] == SCAN_RANGES["stiffness_Ks_N_m2"]
    assert 0.5 < scan.start["stiffness_Ks_N_m2"] / TRUE_KS < 2.0
    assert scan.edge == ()
    assert len(scan.grid) == 7 * 7 + 3 * 3
    # 2 conditions per point; refined points that coincide with coarse ones are not simulated again
    pts = scan.grid[["stiffness_Ks_N_m2", "damping_Cs_Ns_m2"]].drop_duplicates()
    assert scan.n_calls == 2 * len(pts) < 2 * len(scan.grid)
    again = scan.grid[scan.grid.duplicated(["stiffness_Ks_N_m2", "damping_Cs_Ns_m2"], keep=False)]
    assert (again.groupby(["stiffness_Ks_N_m2", "damping_Cs_Ns_m2"])["rmse_m"].nunique() == 1).all()
    # the scanned box holds every phantom of the documented family with a factor 10 to spare
    from needle_id.data.rig.family import RANGES
    for n in ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2"):
        assert SCAN_RANGES[n][0] * 10 <= RANGES[n][0] and RANGES[n][1] * 10 <= SCAN_RANGES[n][1]


def test_fit_from_the_scan_and_a_loud_bound(stiff):
    fit = fit_tissue(stiff, n_starts=1)
    assert fit.values["stiffness_Ks_N_m2"] == pytest.approx(TRUE_KS, rel=0.1)
    assert "scan" in fit.start_rule
    lo, hi = fit.intervals["stiffness_Ks_N_m2"]
    assert lo < fit.values["stiffness_Ks_N_m2"] < hi
    # bounds that exclude the truth: the fit ends on the bound and says so
    with pytest.warns(RuntimeWarning, match="BOUND"):
        bad = fit_tissue(stiff, start=dict(stiffness_Ks_N_m2=1e5, damping_Cs_Ns_m2=1e4),
                         bounds=dict(stiffness_Ks_N_m2=(5e4, 2e5), damping_Cs_Ns_m2=(1e3, 1e5)), n_starts=1)
    assert "stiffness_Ks_N_m2" in bad.on_bound
    assert not bad.identifiable["stiffness_Ks_N_m2"]
    row = bad.to_pandas().set_index("parameter").loc["stiffness_Ks_N_m2"]
    assert bool(row["on_bound"]) and "BOUND" in row["note"] and not row["identifiable"]
    assert bad.to_dict()["on_bound"] == ["stiffness_Ks_N_m2"]


def test_on_bound():
    assert on_bound(1.0, (1.0, 10.0)) and on_bound(10.0, (1.0, 10.0))
    assert not on_bound(3.0, (1.0, 10.0))


def test_design_advice_sees_the_extrapolation_and_what_fixes_it():
    v = np.array([5, 9, 13, 16, 20, 24, 28, 32, 36, 40]) * 1e-3
    vl, m = 0.30, 0.8
    F = 0.2 / (1 - (v / vl) ** m) ** 2
    d = cutting_design(v, F, np.full(v.size, 0.004), np.full(v.size, 3), vl, m, 0.05)
    assert d["extrapolation"]
    assert d["current"]["corr_V_l_m"] < -0.9
    assert "V_l" in d["weak"]
    assert d["add_1p5x"]["rel_sd_V_l"] < d["add_fastest"]["rel_sd_V_l"] < d["current"]["rel_sd_V_l"]
    assert d["add_fastest"]["rel_sd_F_at_fastest"] < d["current"]["rel_sd_F_at_fastest"]
    text = "\n".join(design_advice_lines(d))
    assert "extrapolated" in text and "75 mm/s" in text and "velocities_mm_s" in text


def test_misfit_flags_name_the_conditions():
    rows = [dict(condition="a", role="validation", **{"RMSE [mm]": 0.5}),
            dict(condition="b", role="validation", **{"RMSE [mm]": 0.1}),
            dict(condition="c", role="calibration", **{"RMSE [mm]": 0.9})]
    spread = {"a": 0.2, "b": 0.2, "c": 0.2}
    flags = misfit_flags(rows, spread)
    assert [f["condition"] for f in flags] == ["a"] and flags[0]["ratio"] == pytest.approx(2.5)
    msg = misfit_message(flags)
    assert "a (RMSE 0.5 mm" in msg and "needle-id diagnose" in msg
    assert misfit_message([]) == ""
    assert repeat_spread_mm([1e-4, 1e-4]) == pytest.approx(0.1)
    assert np.isnan(repeat_spread_mm([0.0, 0.0]))
    w = collect_warnings(dict(final_fit_warnings=["K_s on a bound"], repeat_spread_mm=spread),
                         dict(table3=rows), dict(estimates={"crack_exponent_m": dict(identifiable=False)}))
    assert any("K_s on a bound" in x for x in w) and any("crack_exponent_m" in x for x in w)
    assert any("does not explain" in x for x in w)
    # with the held-out condition's own measured force (validation stage), the message gives it too
    w2 = collect_warnings(dict(repeat_spread_mm=spread), dict(table3=rows, heldout_measured_force=[
        dict(condition="a", rmse_measured_force_mm=0.1)]))
    assert any("a (RMSE 0.5 mm" in x and "0.1 mm = 0.5 x with its own measured cutting force" in x for x in w2)


def test_pooled_spread_floors_a_pair_that_agrees_by_chance():
    from needle_id.identify.checks import pooled_spread_mm

    d = np.linspace(0.003, 0.1, 98)
    a = DeflectionMeasurement.from_repeats(InsertionCondition("a", 0.01, 0.1),
                                           [(d, 0.1 * d), (d, 0.1 * d * 1.04), (d, 0.1 * d * 0.96)])
    b = DeflectionMeasurement.from_repeats(InsertionCondition("b", 0.005, 0.1),
                                           [(d, 0.1 * d), (d, 0.1 * d * 1.001)])
    s = pooled_spread_mm([a, b])
    assert s["a"] == pytest.approx(repeat_spread_mm(a.std_m))
    assert s["b"] > 10 * repeat_spread_mm(b.std_m)          # floored by the pooled relative spread
