"""Experiment-design advice for K_s and C_s (identify/tissue_design.py).

Unit tests on a linear model with per-trial random parameters (the exact covariance of
least squares on the condition means is known), the advice text, and one slow test that
the advice's predicted half-width matches what a denser protocol achieves on the rig.
"""

from __future__ import annotations

import numpy as np
import pytest

from needle_id.errors import ParameterError
from needle_id.identify.tissue_design import (predict_protocol, rel_half_width, tissue_design_lines,
                                               trial_scatter)

SIGMA = np.array([[0.04**2, -0.3 * 0.04 * 0.05], [-0.3 * 0.04 * 0.05, 0.05**2]])


def _jacobians(velocities=(0.01, 0.02, 0.05), n_pts=60):
    """Curve Jacobians of a toy deflection law: K_s shapes the curve like depth^2, C_s like V depth^1.5."""
    x = np.linspace(0.003, 0.1, n_pts)
    return [np.column_stack([-(x / 0.1) ** 2, -(v / 0.05) * (x / 0.1) ** 1.5]) * 1e-3 for v in velocities]


def _trials(rng, Js, n, sigma=SIGMA, noise=1e-6):
    """Repeats of every condition: per-trial log parameters ~ N(0, sigma) plus white noise."""
    L = np.linalg.cholesky(sigma)
    return [np.array([J @ (L @ rng.standard_normal(2)) + noise * rng.standard_normal(J.shape[0]) for _ in range(n)])
            for J in Js]


def _ols(Js, curves):
    J = np.vstack(Js)
    y = np.concatenate([c.mean(axis=0) for c in curves])
    return np.linalg.lstsq(J, y, rcond=None)[0]


def test_trial_scatter_recovers_the_per_trial_covariance():
    rng = np.random.default_rng(3)
    Js = _jacobians()
    reps = _trials(rng, Js, 4000)
    # K_s and C_s shape every curve alike (as on the rig): the combination each velocity does not
    # see converges slowly, hence many repeats here
    S = trial_scatter(Js, [r - r.mean(axis=0) for r in reps])
    assert np.allclose(np.sqrt(np.diag(S)), np.sqrt(np.diag(SIGMA)), rtol=0.15)
    assert S[0, 1] / np.sqrt(S[0, 0] * S[1, 1]) == pytest.approx(-0.3, abs=0.2)


def test_predicted_covariance_matches_monte_carlo_of_the_fit():
    rng = np.random.default_rng(5)
    Js = _jacobians()
    n = 4
    est = np.array([_ols(Js, _trials(rng, Js, n)) for _ in range(3000)])
    pred = predict_protocol(Js, [n] * 3, SIGMA)
    assert np.allclose(est.std(axis=0), pred["sd_log"], rtol=0.1)
    assert np.all((pred["df_eff"] >= 1) & (pred["df_eff"] <= 3 * (n - 1)))
    # identical conditions: the Welch-Satterthwaite degrees of freedom are all of them
    same = predict_protocol([Js[0]] * 3, [n] * 3, SIGMA)
    assert same["df_eff"] == pytest.approx([3 * (n - 1)] * 2)


def test_half_width_falls_as_one_over_sqrt_repeats_and_a_new_velocity_helps():
    Js = _jacobians()
    a = predict_protocol(Js, [25] * 3, SIGMA)
    b = predict_protocol(Js, [100] * 3, SIGMA)
    assert b["sd_log"] == pytest.approx(a["sd_log"] / 2, rel=1e-9)
    # the t quantile shrinks too: with 3 repeats the half-width is more than sd x 1.96 x sqrt(n ratio)
    c = predict_protocol(Js, [3] * 3, SIGMA)
    assert np.all(c["rel_half_width"] > np.sinh(1.96 * c["sd_log"]) * 1.2)
    wider = predict_protocol(_jacobians((0.002, 0.01, 0.02, 0.05)), [25] * 4, SIGMA)
    assert np.all(wider["sd_log"] < a["sd_log"])


def test_force_error_per_condition_sets_a_floor_that_repeats_do_not_remove():
    Js = _jacobians()
    sens = [0.3 * J[:, 0] for J in Js]      # a force error moves the curve like K_s does
    big = predict_protocol(Js, [10**6] * 3, SIGMA, force_sensitivity=sens, force_rel_sd=0.01)
    A_inv = np.linalg.inv(sum(J.T @ J for J in Js))
    floor = sum(np.outer(A_inv @ J.T @ (0.01 * s), A_inv @ J.T @ (0.01 * s)) for J, s in zip(Js, sens))
    assert big["covariance"] == pytest.approx(floor + predict_protocol(Js, [10**6] * 3, SIGMA)["covariance"])
    assert big["sd_log"][0] > 0.002


def test_rel_half_width_is_the_benchmarks_measure():
    sd, df = 0.1, 8
    from scipy import stats

    q = stats.t.ppf(0.975, df)
    lo, hi = np.exp(-q * sd), np.exp(q * sd)
    assert float(rel_half_width(np.array([sd]), np.array([df]))[0]) == pytest.approx((hi - lo) / 2)


def test_bad_input_is_refused():
    Js = _jacobians()
    with pytest.raises(ParameterError):
        predict_protocol(Js, [3, 3], SIGMA)
    with pytest.raises(ParameterError):
        predict_protocol(Js, [3, 0, 3], SIGMA)
    with pytest.raises(ParameterError):
        trial_scatter(Js, [np.zeros((1, J.shape[0])) for J in Js])


def _design(met=False):
    opt = lambda label, v, n, hw, ok: dict(label=label, velocities_mm_s=v, repeats=[n] * len(v),  # noqa: E731
                                           n_insertions=n * len(v), rel_half_width=hw, df_eff=[10, 10],
                                           reaches_target=ok, floor_rel_half_width=[0.01, 0.02])
    return dict(parameters=["K_s", "C_s"], target=0.05, trial_sd=[0.04, 0.05], trial_corr=-0.2,
                current=dict(velocities_mm_s=[10.0, 20.0, 50.0], repeats=[3, 3, 3],
                             fit_rel_half_width=[0.04, 0.045] if met else [0.2, 0.15],
                             model_rel_half_width=[0.19, 0.16], df_eff=[3, 4]),
                options=[opt("more repeats of the calibration conditions", [10.0, 20.0, 50.0], 30, [0.05, 0.04], True),
                         opt("add 5 mm/s", [10.0, 20.0, 50.0, 5.0], 12, [0.048, 0.05], True),
                         opt("add 2 mm/s", [10.0, 20.0, 50.0, 2.0], 60, [0.06, 0.07], False)],
                recommended=1, max_velocity_mm_s=60.0)


def test_advice_lines_name_the_recommended_experiment_and_how_to_add_it():
    lines = tissue_design_lines(_design())
    text = "\n".join(lines)
    assert "target 5 %: not met" in lines[0]
    rec = [ln for ln in lines if "recommended" in ln]
    assert len(rec) == 1 and rec[0].startswith("add 5 mm/s: 12 repeats")
    assert "[calibration] velocities_mm_s" in text and "(add 5)" in text
    assert "target not reached with 60 repeats" in text
    assert tissue_design_lines(_design(met=True)) == tissue_design_lines(_design(met=True))[:1]
    assert "met" in tissue_design_lines(_design(met=True))[0]


@pytest.mark.slow
def test_predicted_half_width_matches_a_denser_protocol_on_the_rig():
    """The advice from 3 x 3 rig insertions predicts the half-widths 3 x 9 insertions achieve.

    family-06's tip curves from the rig (per-trial K_s, C_s, K_I0 and friction scatter,
    tracking noise), every upstream parameter at the truth and the rig's modes (the
    reference fit of the recovery benchmark), each condition at its measured cutting
    force. The prediction rests on the per-trial scatter 6 degrees of freedom show, and
    the achieved half-width is itself an estimate from 24: stated factor 1.5 either way
    (when written: K_s predicted 9.5 %, achieved 8.1 %; C_s 13.6 %, 14.2 %; from 20.6 %
    and 21.9 % with 3 repeats).
    """
    import dataclasses
    import warnings

    from needle_id.data.rig.family import phantom_family
    from needle_id.data.rig.truth import truth_from_dict
    from needle_id.identify.final_fit import fit_tissue
    from needle_id.identify.insertion_force import attach_insertion_forces
    from needle_id.identify.problem import DeflectionProblem, TissueModel
    from needle_id.identify.recovery import _insertion_measurements
    from needle_id.identify.tissue_design import tissue_design
    from needle_id.model import SimulationSettings

    d = phantom_family(12)[5]
    vel = (10.0, 20.0, 50.0)

    def fit(repeats: int):
        t = truth_from_dict(dict(d, protocol=dict(d["protocol"], insertions=[
            dict(velocity_mm_s=v, repeats=repeats) for v in vel])))
        meas, records = _insertion_measurements(t, 1005)
        tp = t.tissue_params()
        truth = {"stiffness_Ks_N_m2": tp.stiffness_Ks_N_m2, "damping_Cs_Ns_m2": tp.damping_Cs_Ns_m2}
        model = TissueModel(t.needle_params(), dataclasses.replace(tp, stiffness_Ks_N_m2=1e5, damping_Cs_Ns_m2=1e4),
                            template=t.template_params(),
                            settings=SimulationSettings(n_modes=t.simulation.n_modes, step_m=2e-4))
        prob, _ = attach_insertion_forces(DeflectionProblem(model, tuple(meas)), records, list(truth.values()))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f = fit_tissue(prob, start=truth, bounds={k: (v / 10, v * 10) for k, v in truth.items()}, n_starts=1)
        return f, prob

    f3, p3 = fit(3)
    adv = tissue_design(f3, p3, candidate_velocities_mm_s=(), protocols=[dict(velocities_mm_s=vel, repeats=9)])
    pred = adv["predicted"][0]["rel_half_width"]
    deep = [o for o in adv["options"] if o.get("depth_mm")]
    assert len(deep) == 1 and deep[0]["depth_mm"] > 140 and all(0 < h < 1 for h in deep[0]["rel_half_width"])
    f9, _ = fit(9)
    for i, n in enumerate(f9.names):
        lo, hi = f9.intervals[n]
        achieved = (hi - lo) / 2 / f9.values[n]
        assert 1 / 1.5 < achieved / pred[i] < 1.5, (n, achieved, pred[i])     # 0.85, 1.05 when written
        # and the dense protocol is better than the sparse one, as predicted
        lo3, hi3 = f3.intervals[n]
        assert achieved < (hi3 - lo3) / 2 / f3.values[n]


def test_dense_insertions_replace_the_calibration_runs_and_keep_the_held_out_ones():
    from needle_id.data.rig.family import small_protocol
    from needle_id.identify.recovery import dense_insertions

    runs = dense_insertions(small_protocol(), (5.0, 10.0, 20.0, 30.0), 10)
    plain = {r["velocity_mm_s"]: r["repeats"] for r in runs if not r.get("rotations_mm")}
    assert plain == {5.0: 10, 10.0: 10, 20.0: 10, 30.0: 10, 50.0: 3}     # 50 mm/s kept as it was
    assert [r for r in runs if r.get("rotations_mm")] == [dict(velocity_mm_s=5.0, rotations_mm=[50.0], repeats=2)]
    with pytest.raises(ParameterError):
        dense_insertions(small_protocol(), (10.0,), 1)


def test_pipeline_design_target_is_read_and_checked(tmp_path):
    from needle_id.errors import DatasetError
    from needle_id.pipeline.config import DEFAULT_PIPELINE, load_pipeline

    assert load_pipeline().design_target == 0.05
    text = DEFAULT_PIPELINE.read_text()
    for value, ok in (("0.1", True), ("1.5", False)):
        p = tmp_path / f"p{value}.toml"
        p.write_text(text.replace("design_target = 0.05", f"design_target = {value}"))
        if ok:
            assert load_pipeline(p).design_target == pytest.approx(float(value))
        else:
            with pytest.raises(DatasetError, match="design_target"):
                load_pipeline(p)


def test_advice_for_deeper_insertions_says_how_deep():
    d = _design()
    d["options"].append(dict(d["options"][0], label="the calibration insertions to 150 mm", depth_mm=150.0,
                             n_insertions=9, repeats=[3, 3, 3]))
    d["recommended"] = 3
    last = tissue_design_lines(d)[-1]
    assert "to 150 mm" in last and "insertion_depth_mm" in last


def test_an_untested_condition_has_the_fits_force_sensitivity():
    """The design advice's force sensitivity of a new condition is the sandwich's for a measured one.

    Both are d curve / d log F at the cutting law's force; and the central difference agrees with
    a five times wider one (the curve is nearly linear in the force: 4e-7 apart when written).
    """
    import dataclasses

    from needle_id.identify.problem import DeflectionMeasurement, DeflectionProblem, InsertionCondition, TissueModel
    from needle_id.identify.sandwich_terms import condition_force_sensitivity, force_sensitivity
    from needle_id.identify.tissue_design import _new_condition_terms
    from needle_id.model import SimulationSettings
    from needle_id.model.forces import cutting_force_N
    from needle_id.params import needle_preset, tissue_preset

    needle, tissue = needle_preset("brachytherapy-18G"), tissue_preset("gelatin")
    model = TissueModel(needle, tissue, settings=SimulationSettings(n_modes=4, step_m=4e-4))
    vals = [tissue.stiffness_Ks_N_m2, tissue.damping_Cs_Ns_m2]
    d = np.linspace(5e-3, 0.06, 12)
    tpl = InsertionCondition("c", 0.02, 0.06)
    f = float(cutting_force_N(0.02, tissue, needle))
    cond = dataclasses.replace(tpl, cutting_force_N=f)
    w = model.simulate(vals, cond, d)
    m = DeflectionMeasurement(cond, d, w, np.zeros_like(d), 2, np.array([w, w]), trial_force_N=np.array([f, f]))
    measured = force_sensitivity(DeflectionProblem(model, (m,)), m, vals)
    _, new = _new_condition_terms(DeflectionProblem(model, (m,)), vals, tpl, d, 0.02, with_force=True)
    np.testing.assert_allclose(new, measured, rtol=1e-12, atol=0.0)
    assert np.max(np.abs(measured)) > 1e-4                       # the force matters: 1.3 mm per log unit
    wide = condition_force_sensitivity(model, cond, vals, d, h=0.1)
    np.testing.assert_allclose(measured, wide, rtol=1e-3, atol=1e-4 * np.max(np.abs(measured)))
    with pytest.raises(ParameterError, match="cutting_force_N"):
        condition_force_sensitivity(model, tpl, vals, d)
