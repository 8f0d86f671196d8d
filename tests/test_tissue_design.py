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
