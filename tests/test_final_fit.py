"""Fitting K_s and C_s through the simulator (no inverse crime: truth n = 8, fine step, noise)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from needle_id.identify.final_fit import fit_tissue
from needle_id.identify.problem import (DeflectionMeasurement, DeflectionProblem, InsertionCondition,
                                        TissueModel)
from needle_id.model import SimulationSettings
from needle_id.params import tissue_preset

NOISE_M = 0.05e-3


@pytest.fixture(scope="module")
def truth():
    return dataclasses.replace(tissue_preset("gelatin"), K_I0_Pa_sqrt_m=6000.0)


def _measurements(needle, truth, seed, velocities=(0.01, 0.02, 0.05), repeats=3, depth=0.14):
    rig = TissueModel(needle, truth, settings=SimulationSettings(n_modes=8, step_m=5e-5))
    rng = np.random.default_rng(seed)
    out = []
    for v in velocities:
        c = InsertionCondition(f"v{1e3 * v:g}", v, depth)
        r = rig.run([truth.stiffness_Ks_N_m2, truth.damping_Cs_Ns_m2], c)
        d = np.arange(1e-3, depth + 1e-9, 5e-4)
        reps = [(d, r.tip_deflection_at_depth(d) + rng.normal(0, NOISE_M, d.size)) for _ in range(repeats)]
        out.append(DeflectionMeasurement.from_repeats(c, reps))
    return tuple(out)


def test_measurement_from_repeats_averages_on_a_common_grid():
    c = InsertionCondition("a", 0.01, 0.1)
    d1, d2 = np.linspace(0, 0.1, 50), np.linspace(0.001, 0.099, 70)
    m = DeflectionMeasurement.from_repeats(c, [(d1, 2 * d1), (d2, 2 * d2 + 1e-3)])
    assert m.n_repeats == 2
    assert m.depth_m[0] >= 2e-3 and m.depth_m[-1] <= 0.099 + 1e-12
    assert np.allclose(m.deflection_m, 2 * m.depth_m + 0.5e-3)
    assert np.allclose(m.std_m, np.sqrt(2) * 0.5e-3)


def test_fit_recovers_truth_within_5_percent(needle, truth):
    meas = _measurements(needle, truth, seed=3)
    start = dataclasses.replace(truth, stiffness_Ks_N_m2=1.0e5, damping_Cs_Ns_m2=2.0e4)
    model = TissueModel(needle, start, settings=SimulationSettings(n_modes=6))
    fit = fit_tissue(DeflectionProblem(model, meas),
                     start=dict(stiffness_Ks_N_m2=1.0e5, damping_Cs_Ns_m2=2.0e4),
                     bounds=dict(stiffness_Ks_N_m2=(3e4, 6e5), damping_Cs_Ns_m2=(1e3, 1e5)),
                     n_starts=2, profile_intervals=False)
    assert fit.values["stiffness_Ks_N_m2"] == pytest.approx(truth.stiffness_Ks_N_m2, rel=0.05)
    assert fit.values["damping_Cs_Ns_m2"] == pytest.approx(truth.damping_Cs_Ns_m2, rel=0.05)
    # residual RMSE near the noise of the mean of 3 repeats (plus the n = 6 vs 8 model error)
    assert fit.rmse_m < 3 * NOISE_M
    assert fit.guard["converged"]
    assert fit.n_calls > 0 and fit.fit_time_s > 0
    # both starts end at the same optimum
    opt = fit.starts[["opt_K_s", "opt_C_s"]].to_numpy()
    assert np.ptp(opt[:, 0]) / opt[0, 0] < 1e-3
    table = fit.to_pandas()
    assert list(table["parameter"]) == ["stiffness_Ks_N_m2", "damping_Cs_Ns_m2"]
    assert list(table["symbol"]) == ["K_s", "C_s"]
    assert {"value", "stderr", "ci95_low", "ci95_high", "unit", "identifiable", "method", "note"} <= set(table)
    assert np.all(table["stderr"] > 0)
    assert fit.uncertainty["df"] == 6 and all(fit.identifiable.values())
    assert fit.on_bound == ()
    # lmfit's own result stays reachable: its chi-square is the cost of the best start
    mr = fit.minimizer_result
    assert mr.chisqr == pytest.approx(fit.starts["cost"].min(), rel=1e-9)
    stats = fit.to_dict()["lmfit"]
    assert stats["aic"] == pytest.approx(mr.aic) and stats["bic"] > stats["aic"]
    assert stats["nvarys"] == 2 and "[[Fit Statistics]]" in stats["fit_report"]


def test_four_modes_are_biased_against_a_mode_converged_truth(needle, truth):
    """A documented finding: the paper's n = 4 underestimates K_s by about 10 % here."""
    meas = _measurements(needle, truth, seed=4, velocities=(0.01, 0.05), repeats=1)
    model = TissueModel(needle, truth, settings=SimulationSettings(n_modes=4))
    fit = fit_tissue(DeflectionProblem(model, meas),
                     start=dict(stiffness_Ks_N_m2=1.2e5, damping_Cs_Ns_m2=1e4),
                     bounds=dict(stiffness_Ks_N_m2=(3e4, 6e5), damping_Cs_Ns_m2=(1e3, 1e5)),
                     n_starts=1, profile_intervals=False)
    assert fit.values["stiffness_Ks_N_m2"] < 0.95 * truth.stiffness_Ks_N_m2


@pytest.mark.slow
def test_profile_intervals_cover_truth(needle, truth):
    meas = _measurements(needle, truth, seed=5, velocities=(0.01, 0.05), repeats=2)
    model = TissueModel(needle, truth, settings=SimulationSettings(n_modes=8))
    fit = fit_tissue(DeflectionProblem(model, meas),
                     start=dict(stiffness_Ks_N_m2=1.2e5, damping_Cs_Ns_m2=1e4),
                     bounds=dict(stiffness_Ks_N_m2=(3e4, 6e5), damping_Cs_Ns_m2=(1e3, 1e5)),
                     n_starts=1, profile_intervals=True)
    for name, true in (("stiffness_Ks_N_m2", truth.stiffness_Ks_N_m2),
                       ("damping_Cs_Ns_m2", truth.damping_Cs_Ns_m2)):
        lo, hi = fit.intervals[name]
        assert fit.profile_intervals[name] is not None
        assert lo < fit.values[name] < hi
        assert lo <= true * 1.01 and hi >= true * 0.99


def test_bad_fit_inputs(needle, truth):
    from needle_id.errors import ParameterError

    with pytest.raises(ParameterError, match="free parameters"):
        TissueModel(needle, truth, free=("youngs_modulus_Pa",))
    model = TissueModel(needle, truth)
    meas = (DeflectionMeasurement.from_repeats(InsertionCondition("a", 0.01, 0.02),
                                               [(np.linspace(0, 0.02, 20), np.zeros(20))]),)
    with pytest.raises(ParameterError, match="start"):
        fit_tissue(DeflectionProblem(model, meas), start={}, bounds={})
    with pytest.raises(ParameterError, match="lower <= start <= upper"):
        fit_tissue(DeflectionProblem(model, meas), start=dict(stiffness_Ks_N_m2=1.0, damping_Cs_Ns_m2=1.0),
                   bounds=dict(stiffness_Ks_N_m2=(3e4, 6e5), damping_Cs_Ns_m2=(1e3, 1e5)))


# ---------------------------------------------------------------------------
# frozen-grid Jacobian and adaptive stepping (issue 12)
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_problem(needle, truth):
    """Two conditions, two repeats, 100 mm: data from n = 8 at a 0.05 mm fixed step plus noise."""
    return _measurements(needle, truth, seed=11, velocities=(0.01, 0.05), repeats=2, depth=0.1)


def test_grid_jacobian_matches_finite_differences_of_fine_fixed_runs(needle, truth, small_problem):
    """The frozen-grid Jacobian (adaptive grids) against central differences (5 %) of independent
    0.05 mm fixed-step runs, in log parameters, at a point away from the optimum."""
    from needle_id.identify.problem_grid import GridObjective

    settings = SimulationSettings(n_modes=4, stepping="adaptive")
    vals = [1.3e5, 1.2e4]
    obj = GridObjective(DeflectionProblem(TissueModel(needle, truth, settings=settings), small_problem))
    obj.freeze(vals)
    assert all(n < 400 for n in obj.n_steps)            # adaptive grids, not the 500-step fixed grid
    central = obj.curve_jacobian(vals, central=True)
    forward = obj.curve_jacobian(vals)
    fine = TissueModel(needle, truth, settings=SimulationSettings(n_modes=4, step_m=5e-5))
    for k, m in enumerate(small_problem):
        for i in range(2):
            up, dn = list(vals), list(vals)
            up[i] *= 1.05
            dn[i] /= 1.05
            want = (fine.simulate(up, m.condition, m.depth_m)
                    - fine.simulate(dn, m.condition, m.depth_m)) / (2 * np.log(1.05))
            scale = np.abs(want).max()
            assert scale > 1e-5                          # the column is not trivially small
            assert np.abs(central[k][:, i] - want).max() < 0.02 * scale
            assert np.abs(forward[k][:, i] - central[k][:, i]).max() < 1e-3 * scale
    # lmfit's Dfun: rows are residuals, only the varying columns (profile likelihood fixes one)
    from needle_id.identify.problem_grid import log_parameters

    p = log_parameters(("stiffness_Ks_N_m2", "damping_Cs_Ns_m2"),
                       dict(stiffness_Ks_N_m2=vals[0], damping_Cs_Ns_m2=vals[1]),
                       dict(stiffness_Ks_N_m2=(1e3, 1e7), damping_Cs_Ns_m2=(1.0, 1e6)))
    assert obj.lmfit_jacobian(p).shape == (sum(m.depth_m.size for m in small_problem), 2)
    p["p0"].vary = False
    np.testing.assert_allclose(obj.lmfit_jacobian(p)[:, 0], np.concatenate([f[:, 1] for f in forward]))


def test_grid_path_reaches_the_finite_difference_optimum(needle, truth, small_problem):
    """Adaptive steps + frozen-grid Jacobian and fixed steps + lmfit's finite differences find the same
    optimum (well within the standard errors), intervals and RMSE."""
    kw = dict(start=dict(stiffness_Ks_N_m2=1.0e5, damping_Cs_Ns_m2=2.0e4),
              bounds=dict(stiffness_Ks_N_m2=(3e4, 6e5), damping_Cs_Ns_m2=(1e3, 1e5)), n_starts=1)
    fits = {}
    for path, opt in (("fd", dict(stepping="model", jacobian="finite-difference")), ("grid", {})):
        model = TissueModel(needle, truth, settings=SimulationSettings(n_modes=4))
        fits[path] = fit_tissue(DeflectionProblem(model, small_problem), **kw, **opt)
    fd, gr = fits["fd"], fits["grid"]
    assert gr.numerics["stepping"] == "adaptive" and gr.numerics["jacobian"] == "grid"
    assert fd.numerics["stepping"] == "fixed" and gr.starts["grid_rounds"].iloc[0] >= 2
    for n in fd.names:
        assert abs(gr.values[n] - fd.values[n]) < 0.2 * fd.stderr[n]      # measured: 0.05 and 0.003
        assert gr.stderr[n] == pytest.approx(fd.stderr[n], rel=0.05)
        for a, b in zip(gr.intervals[n], fd.intervals[n]):
            assert abs(a - b) < 0.05 * (fd.intervals[n][1] - fd.intervals[n][0])
    assert gr.rmse_m == pytest.approx(fd.rmse_m, rel=0.02)
    assert gr.guard["converged"] and fd.guard["converged"]


def test_extra_starts_skipped_only_when_the_scan_brackets_the_optimum(needle, truth, small_problem):
    import pandas as pd

    from needle_id.identify.starts import StartScan

    names = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")
    bounds = dict(stiffness_Ks_N_m2=(3e4, 6e5), damping_Cs_Ns_m2=(1e3, 1e5))

    def scan(lo, hi, edge=()):
        grid = pd.DataFrame([dict(stage="refine", stiffness_Ks_N_m2=k, damping_Cs_Ns_m2=c, rmse_m=1e-4)
                             for k in (lo[0], hi[0]) for c in (lo[1], hi[1])])
        return StartScan(start=dict(stiffness_Ks_N_m2=1.2e5, damping_Cs_Ns_m2=1.2e4), bounds=bounds,
                         grid=grid, rmse_m=1e-4, edge=edge, n_calls=0)

    model = TissueModel(needle, truth, settings=SimulationSettings(n_modes=4))
    problem = DeflectionProblem(model, small_problem)
    inside = fit_tissue(problem, scan=scan((5e4, 3e3), (4e5, 5e4)), start=scan((1, 1), (2, 2)).start,
                        bounds=bounds, n_starts=3)
    assert len(inside.starts) == 1 and "extra start(s) skipped" in inside.message
    # the scan's cell misses the optimum in C_s, or its best lies on the box edge: all starts run
    outside = fit_tissue(problem, scan=scan((5e4, 3e3), (4e5, 5e3)), start=inside.start, bounds=bounds,
                         n_starts=2)
    edge = fit_tissue(problem, scan=scan((5e4, 3e3), (4e5, 5e4), edge=names[:1]), start=inside.start,
                      bounds=bounds, n_starts=2)
    assert len(outside.starts) == 2 and len(edge.starts) == 2
    assert "skipped" not in outside.message


def test_grid_profile_intervals_match_lmfit_conf_interval(needle, truth, small_problem):
    """The warm-started profile likelihood gives lmfit's F-test intervals on the same frozen grids
    (to well within lmfit's own root tolerance) from far fewer simulator runs."""
    import lmfit

    from needle_id.identify.problem_grid import fit_from_start
    from needle_id.identify.problem_profile import profile_intervals

    names = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")
    bounds = dict(stiffness_Ks_N_m2=(3e4, 6e5), damping_Cs_Ns_m2=(1e3, 1e5))
    model = TissueModel(needle, truth, settings=SimulationSettings(n_modes=4, stepping="adaptive"))
    out = fit_from_start(DeflectionProblem(model, small_problem), names,
                         dict(stiffness_Ks_N_m2=1.0e5, damping_Cs_Ns_m2=2.0e4), bounds)
    best = [out.result.params[f"p{i}"].value for i in range(2)]
    c0 = model.n_calls
    ref = lmfit.conf_interval(out.minimizer, out.result, sigmas=[0.95])
    c1 = model.n_calls
    got, _ = profile_intervals(out.objective, best, [tuple(np.log(bounds[n])) for n in names])
    c2 = model.n_calls
    for i in range(2):
        want = [v for p, v in ref[f"p{i}"] if p == 0.95]
        assert want[0] < best[i] < want[1]
        np.testing.assert_allclose(got[i], want, rtol=0, atol=3e-4)      # log units: 0.03 %
    assert c2 - c1 < (c1 - c0) / 2
    # a bound inside the interval leaves it open
    tight = [tuple(np.log(bounds[names[0]])), (best[1] - 1e-3, np.log(1e5))]
    assert profile_intervals(out.objective, best, tight)[0][1] is None
