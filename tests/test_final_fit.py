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
