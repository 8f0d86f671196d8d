"""Localisation ("where") on synthetic residual tables with known structure."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from needle_id.diagnose.localise import noise_floor_gap, residual_map, slice_stats
from needle_id.diagnose.structure import autocorrelation, cross_correlation, effective_sample_size, residual_structure
from needle_id.diagnose.summary import plain_summary
from needle_id.diagnose.table import bevel_sign, distance_after_rotation, make_residual_table
from needle_id.errors import ParameterError

DEPTH = np.arange(3e-3, 140e-3, 1e-3)


def _table(resid_of, sigma=1e-4, seed=0, conds=None):
    rng = np.random.default_rng(seed)
    conds = conds or [("v10", 0.01, (), "calibration"), ("v20", 0.02, (), "calibration"),
                      ("v05", 0.005, (), "validation"), ("v05-rot40", 0.005, (0.04,), "validation"),
                      ("v05-rot40-80", 0.005, (0.04, 0.08), "validation"), ("v30", 0.03, (), "validation")]
    rows = []
    for name, v, rot, role in conds:
        sim = 0.1 * DEPTH**1.5
        r = resid_of(DEPTH, v, rot, rng)
        rows.append(pd.DataFrame(dict(condition=name, role=role, depth_m=DEPTH, measured_m=sim + r, simulated_m=sim,
                                      sigma_m=sigma, velocity_m_s=v, rotation_depths_m=[rot] * DEPTH.size,
                                      template=False)))
    return make_residual_table(pd.concat(rows, ignore_index=True))


def test_post_rotation_offset_is_located_after_rotations():
    off = 6e-4

    def r(d, v, rot, rng):
        a = distance_after_rotation(d, rot)
        return np.where(np.isfinite(a), off, 0.0) + 2e-5 * rng.standard_normal(d.size)

    t = _table(r, sigma=2e-4)
    s = slice_stats(t, "after_rotation").set_index("slice")
    for k in ("0-10 mm after", "10-30 mm after", ">30 mm after"):
        assert s.loc[k, "bias_m"] == pytest.approx(off, rel=0.05)
    assert abs(s.loc["no rotation", "bias_m"]) < 1e-5
    assert abs(s.loc["before 1st rotation", "bias_m"]) < 1e-5
    g = noise_floor_gap(t).set_index("condition")
    assert g.loc["v05-rot40", "is_gap"] and not g.loc["v05", "is_gap"]
    st = residual_structure(t)
    assert st.ccf_peak["bevel_sign"]["significant"]
    txt = plain_summary(t, noise_floor_gap(t), st, pd.DataFrame(), pd.DataFrame(), None)
    assert "after rotations the measured deflection exceeds the model by 0.60 mm" in txt.lower()
    assert "3.0x the repeat spread" in txt


def test_depth_growing_bias_is_reported_as_growing_with_depth():
    def r(d, v, rot, rng):
        return 5e-3 * d + 1e-5 * rng.standard_normal(d.size)     # 0.7 mm at 140 mm

    t = _table(r, sigma=1e-4)
    dw = slice_stats(t, "depth_window")
    assert np.all(np.diff(dw["rmse_m"].to_numpy()[:-1]) > 0)
    st = residual_structure(t)
    assert st.ccf_peak["depth"]["significant"] and st.ccf_peak["depth"]["ccf"] > 0.9
    assert not st.white
    assert st.velocity_correlation["p"] > 0.05             # same bias at every velocity
    txt = plain_summary(t, noise_floor_gap(t), st, pd.DataFrame(), pd.DataFrame(), None)
    assert "grows with depth" in txt and "faster than the repeat spread" in txt
    assert "independent of velocity" in txt
    m = residual_map(t, 0.02)
    assert m.shape[1] == 6 and m.iloc[-1].mean() > m.iloc[0].mean()


def test_white_noise_passes_whiteness_and_is_no_gap():
    def r(d, v, rot, rng):
        return 5e-5 * rng.standard_normal(d.size)

    t = _table(r, sigma=1e-4, seed=3)
    st = residual_structure(t)
    assert st.white, st.fraction_outside
    assert not st.ccf_peak["depth"]["significant"]
    g = noise_floor_gap(t)
    assert not g["is_gap"].any()
    txt = plain_summary(t, g, st, pd.DataFrame(), pd.DataFrame(), None)
    assert "inside the noise floor in every condition, so there is no gap to explain" in txt
    assert "Residuals are white" in txt


def test_velocity_following_bias_is_detected():
    def r(d, v, rot, rng):
        return 0.02 * v + 1e-5 * rng.standard_normal(d.size)

    t = _table(r)
    st = residual_structure(t)
    assert st.velocity_correlation["r"] > 0.99 and st.velocity_correlation["p"] < 0.01
    v = slice_stats(t, "velocity").set_index("slice")
    assert v.loc["30 mm/s", "bias_m"] == pytest.approx(6e-4, rel=0.01)


def test_correlation_helpers_analytic():
    x = np.sin(np.linspace(0, 20, 400))
    a = autocorrelation(x, 5)
    assert a[0] == pytest.approx(1.0) and a[1] > 0.9
    u = np.r_[np.zeros(200), np.ones(200)]
    c = cross_correlation(np.roll(u, 3), u, 5)        # residual follows the input 3 samples later
    assert int(np.argmax(c)) - 5 == 3
    rng = np.random.default_rng(0)
    assert effective_sample_size(rng.standard_normal(1000)) == pytest.approx(1000, rel=0.15)
    assert effective_sample_size(np.cumsum(rng.standard_normal(1000))) < 50
    assert list(bevel_sign(np.array([0.01, 0.05, 0.09]), (0.04, 0.08))) == [1, -1, 1]


def test_residual_table_rejects_bad_input():
    good = dict(condition="a", role="calibration", depth_m=[0.01], measured_m=[0.0], simulated_m=[0.0],
                sigma_m=[0.0], velocity_m_s=[0.01], rotation_depths_m=[()], template=[False])
    with pytest.raises(ParameterError, match="missing column"):
        make_residual_table({k: v for k, v in good.items() if k != "sigma_m"})
    with pytest.raises(ParameterError, match="unknown role"):
        make_residual_table({**good, "role": "train"})
    with pytest.raises(ParameterError, match="non-finite"):
        make_residual_table({**good, "measured_m": [np.nan]})


def test_summary_without_repeat_spread_says_so_instead_of_dividing_by_zero():
    # single repeats: sigma(l) = 0 everywhere; the summary must still be written
    def r(d, v, rot, rng):
        after = np.zeros_like(d, dtype=bool)
        for z in rot:
            after |= d > z
        return np.where(after, 6e-4, 0.0) + 1e-5 * rng.standard_normal(d.size)

    t = _table(r, sigma=0.0)
    txt = plain_summary(t, noise_floor_gap(t), residual_structure(t), pd.DataFrame(), pd.DataFrame(), None)
    assert "no repeat spread there to judge it by" in txt


def test_the_summary_of_a_tie_states_the_designs_assumption_and_asks_for_a_pilot_where_noise_is_extrapolated():
    """The plain-language summary gives a tie's separating experiment with its assumption (one of the two fits
    is the truth; optimistic otherwise: benchmarks/design_power.py) and, for extrapolated noise, a pilot."""
    from types import SimpleNamespace

    from needle_id.diagnose.design import DesignCondition, SeparatingDesign
    from needle_id.identify.problem import InsertionCondition

    def r(d, v, rot, rng):
        return 1e-5 * rng.standard_normal(d.size)

    t = _table(r, sigma=1e-4)
    st = residual_structure(t)

    def att(extrapolated: bool):
        b = DesignCondition(InsertionCondition("v05-rot30", 0.005, 0.1, (0.03,)), "variant", 7e-4, 3e-4, 1.1, 4.2,
                            4.0, "repeats", "deflection", 2, repeats_held=2, extrapolated=extrapolated)
        return SimpleNamespace(best_single="torsion_lag", tied=("tissue_layer",), best_pair=None,
                               stats={"torsion_lag": dict(gap_closed=0.5, p=1e-3, delta_bic=-30.0)},
                               designs=(SeparatingDesign("torsion_lag", "tissue_layer", 0.005, 0.8, b),))

    txt = plain_summary(t, noise_floor_gap(t), st, pd.DataFrame(), pd.DataFrame(), att(False))
    assert "2 insertions of" in txt and "if one of the two is the truth" in txt and "4.2 noise units" in txt
    assert "optimistic for a truth of another form" in txt and "pilot" not in txt
    txt = plain_summary(t, noise_floor_gap(t), st, pd.DataFrame(), pd.DataFrame(), att(True))
    assert "the noise there is extrapolated: run a pilot of 2-3 insertions first" in txt
