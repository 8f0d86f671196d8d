"""Each insertion's own cutting force from its base Fx (issue 9, third pass)."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from needle_id.errors import ParameterError
from needle_id.identify.final_fit import _trial_deviations
from needle_id.identify.insertion_force import (InsertionForceRecord, attach_insertion_forces,
                                                insertion_cutting_force, tip_slope_from_curve)
from needle_id.identify.problem import DeflectionMeasurement, DeflectionProblem, InsertionCondition, TissueModel
from needle_id.model import SimulationSettings
from needle_id.model.forces import cutting_force_N
from needle_id.params import tissue_preset

ALPHA = math.radians(20.0)


def _ramp(v: float, depth: float, acc: float = 1.0, pre: float = 0.4, dt: float = 1e-3):
    ta = v / acc
    t_end = pre + ta + (depth - 0.5 * v * ta) / v
    t = np.arange(0.0, t_end + 0.3, dt)
    tau = np.clip(t - pre, 0.0, None)
    x = np.where(tau < ta, 0.5 * acc * tau**2, 0.5 * v * ta + v * (tau - ta))
    return t, np.clip(x, 0.0, depth)


def test_regression_recovers_force_and_friction_of_an_analytic_record():
    rng = np.random.default_rng(4)
    v, depth, F, q, lb = 0.02, 0.1, 0.8, 2.5, 3.5e-3
    t, x = _ramp(v, depth)
    psi = 30.0 * x**2                               # tip curve w = 10 x^3
    entry = np.clip(x / lb, 0.0, 1.0)
    fx = 0.013 + F * (math.sin(ALPHA) + math.cos(ALPHA) * psi) * entry + q * x + rng.normal(0, 0.01, t.size)
    d = np.arange(0.003, depth + 1e-12, 6e-4)
    w = 10.0 * d**3 + rng.normal(0, 3e-5, d.size)
    gd, sl = tip_slope_from_curve(d, w)
    assert np.allclose(np.interp([0.03, 0.05, 0.07], gd, sl), [0.027, 0.075, 0.147], atol=0.01)
    r = insertion_cutting_force(t, x, fx, v, gd, sl, bevel_angle_rad=ALPHA, bevel_length_m=lb)
    assert r["cutting_force_N"] == pytest.approx(F, rel=0.01)
    assert r["friction_N_m"] == pytest.approx(q, rel=0.02)
    assert r["offset_N"] == pytest.approx(0.013, abs=2e-3)
    assert r["cutting_force_se_N"] < 5e-3
    # without the slope term a line through the force would be far off (psi is not linear in depth)
    r0 = insertion_cutting_force(t, x, fx, v, gd, 0 * sl, bevel_angle_rad=ALPHA, bevel_length_m=lb)
    assert abs(r0["cutting_force_N"] / F - 1) > 0.1
    with pytest.raises(ParameterError, match="hardly moves"):
        insertion_cutting_force(t, 0 * x, fx, v, gd, sl, bevel_angle_rad=ALPHA, bevel_length_m=lb)


def test_condition_force_sets_the_cutting_force_at_its_velocity(needle):
    tis = dataclasses.replace(tissue_preset("gelatin"), K_I0_Pa_sqrt_m=6000.0)
    c = InsertionCondition("v20", 0.02, 0.1, cutting_force_N=0.77)
    assert float(cutting_force_N(0.02, c.tissue_for(tis, needle), needle)) == pytest.approx(0.77, rel=1e-12)
    assert InsertionCondition("v20", 0.02, 0.1).tissue_for(tis, needle) is tis
    for bad in (0.0, -1.0, math.inf, True):
        with pytest.raises(ParameterError, match="cutting_force_N"):
            InsertionCondition("v20", 0.02, 0.1, cutting_force_N=bad)


def test_a_condition_without_a_measured_force_equals_its_copy():
    import pickle

    c = InsertionCondition("v20", 0.02, 0.1, (0.05,), acceleration_m_s2=1.0)
    assert c.cutting_force_N is None
    back = pickle.loads(pickle.dumps(c))          # a worker process, a cache file
    assert back == c and hash(back) == hash(c) and {back: 1}[c] == 1
    # nan (the old sentinel) is taken as None: no NaN field to make a condition unequal to itself
    assert InsertionCondition("v20", 0.02, 0.1, (0.05,), acceleration_m_s2=1.0, cutting_force_N=math.nan) == c
    assert dataclasses.replace(c, cutting_force_N=0.5) != c
    with pytest.raises(ParameterError, match="cutting_force_N"):
        InsertionCondition("v20", 0.02, 0.1, cutting_force_N="0.5")


def _trial_records(needle, tissue, k_scale, v=0.02, depth=0.06, seed=0, rotations=()):
    """Simulated repeats whose K_I0 differ (as the rig's trials), with their base Fx records."""
    rng = np.random.default_rng(seed)
    rig = TissueModel(needle, tissue, settings=SimulationSettings(n_modes=6, step_m=1e-4))
    c = InsertionCondition("v20", v, depth, rotations, acceleration_m_s2=1.0)
    reps, recs, true_f = [], [], []
    for j, s in enumerate(k_scale):
        tj = dataclasses.replace(tissue, K_I0_Pa_sqrt_m=tissue.K_I0_Pa_sqrt_m * s)
        res = TissueModel(needle, tj, settings=rig.settings).run([tj.stiffness_Ks_N_m2, tj.damping_Cs_Ns_m2], c)
        t = np.arange(0.0, res.time_s[-1] + 0.4, 2e-3)         # 0.4 s at rest first: the tare
        x = np.interp(t - 0.4, res.time_s, res.depth_m, left=0.0)
        fx = np.interp(t - 0.4, res.time_s, res.Fx_N, left=0.0) + 0.01 + rng.normal(0, 0.01, t.size)
        d = np.arange(0.0, depth + 1e-12, 6e-4)
        reps.append((d, res.tip_deflection_at_depth(d) + rng.normal(0, 3e-5, d.size)))
        recs.append(InsertionForceRecord(t, x, fx, label=f"r{j}"))
        true_f.append(float(cutting_force_N(v, tj, needle)))
    return DeflectionMeasurement.from_repeats(c, reps, min_depth_m=3e-3), recs, np.array(true_f)


def test_attached_forces_match_each_simulated_trial_and_explain_its_scatter(needle):
    tis = dataclasses.replace(tissue_preset("gelatin"), K_I0_Pa_sqrt_m=6000.0)
    m, recs, true_f = _trial_records(needle, tis, (0.96, 1.0, 1.05))
    model = TissueModel(needle, tis, settings=SimulationSettings(n_modes=6, step_m=2e-4))
    # slope correction at parameters 30 % off (as a start scan may be)
    vals = [1.3 * tis.stiffness_Ks_N_m2, 0.7 * tis.damping_Cs_Ns_m2]
    prob, rows = attach_insertion_forces(DeflectionProblem(model, (m,)), {"v20": recs}, vals)
    got = prob.measurements[0]
    assert [r["used"] for r in rows] == [True] * 3
    assert np.allclose(got.trial_force_N, true_f, rtol=0.025)          # -0.8..-2.0 % here (60 mm)
    assert got.condition.cutting_force_N == pytest.approx(float(np.mean(got.trial_force_N)))
    # the sandwich's deviations: the force-explained part of the repeat scatter is removed
    truth_vals = [tis.stiffness_Ks_N_m2, tis.damping_Cs_Ns_m2]
    raw = _trial_deviations(DeflectionProblem(model, (m,)), m, truth_vals)
    corr = _trial_deviations(prob, got, truth_vals)
    assert np.sqrt(np.mean(corr**2)) < 0.15 * np.sqrt(np.mean(raw**2))
    # no records, or a count that does not match the repeats: the cutting law stays, with the reason
    p2, rows2 = attach_insertion_forces(DeflectionProblem(model, (m,)), {"v20": recs[:2]}, vals)
    assert p2.measurements[0].condition.cutting_force_N is None and not rows2[0]["used"]
    assert "2 force records for 3 repeats" in rows2[0]["reason"]


def test_heldout_rows_use_a_rotated_insertions_own_force_and_keep_the_law_prediction(needle):
    """A rotation flips the transverse cutting force in Fx; the slope correction carries that sign.
    Trials 8-12 % tougher than the law: the law's prediction misses by the force error, the
    measured-force simulation only by the numerics and the tracking noise."""
    from needle_id.identify.heldout_forces import heldout_force_rows

    tis = dataclasses.replace(tissue_preset("gelatin"), K_I0_Pa_sqrt_m=6000.0)
    m, recs, true_f = _trial_records(needle, tis, (1.08, 1.12), rotations=(0.03,))
    model = TissueModel(needle, tis, settings=SimulationSettings(n_modes=6, step_m=2e-4))
    vals = [tis.stiffness_Ks_N_m2, tis.damping_Cs_Ns_m2]
    # the final fit's default leaves rotated insertions to the law
    _, rows0 = attach_insertion_forces(DeflectionProblem(model, (m,)), {"v20": recs}, vals)
    assert not rows0[0]["used"] and "rotations" in rows0[0]["reason"]
    (row,) = heldout_force_rows(model, vals, (m,), {"v20": recs}, {"v20": 0.05})
    assert row["n_force_trials"] == 2
    # -0.5 % here; +1.2 % if the flipped transverse force were ignored after the rotation
    assert row["cutting_force_measured_N"] == pytest.approx(float(np.mean(true_f)), rel=0.01)
    assert row["cutting_force_measured_N"] > 1.15 * row["cutting_force_law_N"]
    assert row["rmse_measured_force_mm"] < 0.3 * row["rmse_law_mm"]
    assert row["ratio_law"] == pytest.approx(row["rmse_law_mm"] / 0.05)
    # without records: only the law's RMSE, with the reason
    (none,) = heldout_force_rows(model, vals, (m,), {}, None)
    assert none["rmse_measured_force_mm"] is None and none["reason"] == "no force records"


def test_final_fit_with_measured_forces_removes_the_trials_toughness_scatter(needle):
    """Three conditions whose trials cut with +6 %, -4 % and 0 % of the law's force (K_I0 x 1.03,
    0.98, 1): with each condition's measured force the final fit finds K_s, C_s of the simulated
    tissue (finer step, tracking noise); the law fit reads the force differences as C_s. The
    law fit is a point estimate only (its intervals are not made); the reported fit has them."""
    from needle_id.identify.final_stage import run_final_fit

    tis = dataclasses.replace(tissue_preset("gelatin"), K_I0_Pa_sqrt_m=6000.0)
    meas, recs = [], {}
    for k, (v, s) in enumerate(((0.01, 1.03), (0.02, 0.98), (0.04, 1.0))):
        m, r, _ = _trial_records(needle, tis, (s, s), v=v, seed=k)
        c = dataclasses.replace(m.condition, name=f"v{round(1e3 * v)}")
        meas.append(dataclasses.replace(m, condition=c))
        recs[c.name] = r
    model = TissueModel(needle, dataclasses.replace(tis, stiffness_Ks_N_m2=1e5, damping_Cs_Ns_m2=1e4),
                        settings=SimulationSettings(n_modes=6, step_m=2e-4))
    truth = {"stiffness_Ks_N_m2": tis.stiffness_Ks_N_m2, "damping_Cs_Ns_m2": tis.damping_Cs_Ns_m2}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        law, law_extra = run_final_fit(DeflectionProblem(model, tuple(meas)), {}, {}, {}, advise=False)
        fit, extra = run_final_fit(DeflectionProblem(model, tuple(meas)), {}, {}, {}, insertion_forces=recs)
    err = {n: fit.values[n] / truth[n] - 1 for n in truth}
    assert abs(err["stiffness_Ks_N_m2"]) < 0.01 and abs(err["damping_Cs_Ns_m2"]) < 0.02, err
    assert abs(law.values["damping_Cs_Ns_m2"] / truth["damping_Cs_Ns_m2"] - 1) > 3 * abs(err["damping_Cs_Ns_m2"])
    assert any("forces converged" in n for n in extra["uncertainty_notes"]), extra["uncertainty_notes"]
    assert set(extra["calibration_cutting_force_N"]) == {"v10", "v20", "v40"}
    # the design advice is made unless it is switched off
    assert extra["tissue_design"] is not None and extra["tissue_design_advice"]
    assert law_extra["tissue_design"] is None and law_extra["tissue_design_advice"] == []
    assert law.sandwich_parts                                   # it would have been made
    for n in truth:
        lo, hi = fit.intervals[n]
        assert lo < fit.values[n] < hi and fit.stderr[n] > 0
    assert fit.guard["converged"]
