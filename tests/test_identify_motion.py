"""The insertion stage's finite acceleration in the fit conditions (issue 9)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_id.data.rig.sensors import encoder_columns, trapezoid_moves
from needle_id.data.rig.truth import EncoderTruth
from needle_id.errors import ParameterError
from needle_id.identify.problem import (
    InsertionCondition,
    TissueModel,
    stage_acceleration_m_s2,
    trapezoid_profile,
)
from needle_id.model import SimulationSettings
from needle_id.params import needle_preset, tissue_preset


def test_trapezoid_profile_kinematics():
    v, d, a = 0.05, 0.1, 1.0
    p = trapezoid_profile(v, d, a)
    assert p.duration_s == pytest.approx(d / v + v / a, rel=1e-12)      # cruise time + one ramp
    assert p.max_speed_m_s == pytest.approx(v, rel=0.03)
    assert p.position_m[-1] == d and p.position_m[0] == 0.0
    t = np.linspace(0.0, v / a, 11)
    np.testing.assert_allclose(p.position(t), 0.5 * a * t**2, atol=0.5 * a * (1e-3) ** 2)
    tri = trapezoid_profile(1.0, 0.01, 1.0)                             # never reaches 1 m/s
    assert tri.duration_s == pytest.approx(2 * math.sqrt(0.01), rel=1e-9)
    with pytest.raises(ParameterError):
        trapezoid_profile(0.01, 0.1, 0.0)
    with pytest.raises(ParameterError, match="acceleration"):
        InsertionCondition("x", 0.01, 0.1, acceleration_m_s2=-1.0)
    assert InsertionCondition("x", 0.01, 0.1).profile().time_s.size == 2   # default: constant velocity


@pytest.mark.parametrize("v", [0.01, 0.02, 0.05])
def test_stage_acceleration_from_an_encoder_log(v):
    plan = trapezoid_moves([(0.4, 0.1, v), (0.3, 0.1, 0.0)], 1.0)
    log = encoder_columns(np.random.default_rng(7), plan, np.array([]), EncoderTruth())
    a = stage_acceleration_m_s2(log["time_s"], 1e-3 * log["position_mm"])
    assert a == pytest.approx(1.0, rel=0.15 if v < 0.02 else 0.05)


def test_stage_acceleration_of_a_step_start_is_infinite_and_bad_logs_raise():
    t = np.arange(0.0, 3.0, 2e-3)
    x = np.clip(0.03 * (t - 0.5), 0.0, 0.06)
    assert stage_acceleration_m_s2(t, x) == math.inf
    with pytest.raises(ParameterError):
        stage_acceleration_m_s2(t, np.zeros_like(t))
    with pytest.raises(ParameterError):
        stage_acceleration_m_s2(t[:5], x[:5])


def test_finite_acceleration_tends_to_the_constant_velocity_curve():
    """Analytic limit: as the ramp gets shorter the deflection curve tends to the step start."""
    needle, tissue = needle_preset("brachytherapy-18G"), tissue_preset("gelatin")
    m = TissueModel(needle, tissue, settings=SimulationSettings(n_modes=4, step_m=4e-4))
    d = np.linspace(5e-3, 0.06, 12)
    vals = [tissue.stiffness_Ks_N_m2, tissue.damping_Cs_Ns_m2]
    ref = m.simulate(vals, InsertionCondition("c", 0.04, 0.06), d)
    err = [float(np.max(np.abs(m.simulate(vals, InsertionCondition("a", 0.04, 0.06, acceleration_m_s2=a), d) - ref)))
           for a in (0.5, 5.0, 50.0)]
    assert err[0] > err[1] > err[2]
    assert err[2] < 0.2 * err[0]
