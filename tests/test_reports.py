"""Report tables (paper's Tables I, III, IV) and their text formats."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from needle_id.identify.problem import DeflectionMeasurement, InsertionCondition
from needle_id.model import bicycle_deflection
from needle_id.reports import ConditionPrediction, table1, table3, table4, to_latex, to_markdown


def _meas(name, kappa, rot=(), noise=0.0, seed=0):
    c = InsertionCondition(name, 0.005, 0.14, rot)
    d = np.linspace(0.001, 0.14, 140)
    rng = np.random.default_rng(seed)
    base = bicycle_deflection(d, kappa, rot)
    reps = [(d, base + rng.normal(0, noise, d.size) + off) for off in (-1e-4, 0.0, 1e-4)]
    return DeflectionMeasurement.from_repeats(c, reps)


def test_table3_numbers():
    m = _meas("a", 1.0)
    sim = m.deflection_m + 2e-4 * np.sin(np.linspace(0, 3, m.depth_m.size))
    t = table3([ConditionPrediction(m, sim, "validation")])
    row = t.iloc[0]
    assert row["w_exp(l) [mm]"] == pytest.approx(1e3 * m.deflection_m[-1])
    assert row["w_sim(l) [mm]"] == pytest.approx(1e3 * sim[-1])
    assert row["e_max [mm]"] == pytest.approx(0.2, rel=1e-3)
    assert row["sigma(l) [mm]"] == pytest.approx(0.1, rel=1e-6)
    assert row["RMSE [mm]"] == pytest.approx(1e3 * np.sqrt(np.mean((sim - m.deflection_m) ** 2)))


def test_table4_bicycle_fits_each_condition():
    ms = [_meas("plain", 0.9), _meas("rot40", 1.1, (0.04,))]
    t = table4(ms)
    assert t["kappa [1/m]"].to_numpy() == pytest.approx([0.9, 1.1], rel=1e-6)
    assert np.all(t["bicycle RMSE [mm]"] < 1e-6)


def test_table1_keeps_not_identifiable_as_text():
    t = table1([dict(tissue="liver", V_l_m_s="not identifiable", K_I0_Pa_sqrt_m=3000.0,
                     E_Pa=20e3, deflection_rmse_m=2e-4)])
    assert t.loc[0, "V_l [m/s]"] == "not identifiable"
    assert t.loc[0, "E [kPa]"] == pytest.approx(20.0)
    assert t.loc[0, "deflection RMSE [mm]"] == pytest.approx(0.2)


def test_markdown_and_latex():
    df = pd.DataFrame({"a_b": [1.23456789, None], "c": ["x&y", True]})
    md = to_markdown(df)
    assert md.splitlines()[0] == "| a_b | c |"
    assert "1.235" in md and "–" in md
    tex = to_latex(df, caption="T", label="tab:t")
    assert r"a\_b" in tex and r"x\&y" in tex and r"\toprule" in tex and r"\label{tab:t}" in tex
