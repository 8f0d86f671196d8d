"""LuGre friction identification on synthetic friction tests (forward law + rig-like noise)."""

from __future__ import annotations

import json

import matplotlib
import numpy as np
import pytest

from needle_id.errors import ParameterError
from needle_id.identify import fit_lugre
from needle_id.model.forces import lugre_response
from needle_id.params import LuGreParams

matplotlib.use("Agg")

TRUTH = LuGreParams(coulomb_N_m=1.5, static_N_m=2.0, stribeck_velocity_m_s=2e-3,
                    viscous_Ns_m2=30.0, bristle_stiffness_N_m2=2e4, bristle_damping_Ns_m2=50.0)
MASS = 0.045


def friction_test(seed: int, fs: float = 500.0, duration: float = 250.0):
    """Paper protocol: 10 mm sinusoid about 60 mm depth, 0.05 -> 0.2 Hz chirp over 250 s."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / fs)
    f0, f1 = 0.05, 0.2
    x = 0.06 + 0.01 * np.sin(2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * duration)))
    q = lugre_response(t, t, np.diff(x) / np.diff(t), TRUTH)
    acc = np.gradient(np.gradient(x, t), t)
    force = 0.05 + x * q + MASS * acc + rng.normal(0.0, 0.01, t.size)   # F/T noise 0.01 N
    xq = np.round(x / 1e-6) * 1e-6                                        # 1 um encoder
    return t, xq, force, xq


def test_recovers_coulomb_viscous_and_bristle_stiffness():
    fit = fit_lugre(*friction_test(1), carrier_mass_kg=MASS)
    p = fit.lugre_params()
    assert isinstance(p, LuGreParams)
    assert p.coulomb_N_m == pytest.approx(1.5, rel=0.05)
    assert p.viscous_Ns_m2 == pytest.approx(30.0, rel=0.05)
    assert p.bristle_stiffness_N_m2 == pytest.approx(2e4, rel=0.1)
    assert fit["offset_N"].value == pytest.approx(0.05, abs=1e-3)
    assert 0.009 < fit.rmse < 0.012          # the time-series fit is at the noise level
    assert fit.n_reversal_windows > 40
    # the joint fit of the whole record (issue 11g) identifies the bristle damping, which the
    # separate pre-sliding windows could not (50 N s/m^2 was below their noise)
    assert fit["bristle_damping_Ns_m2"].identifiable and fit["bristle_damping_Ns_m2"].covers(50.0)
    assert fit["static_N_m"].covers(2.0)
    json.dumps(fit.to_dict())
    assert set(fit.to_pandas()["parameter"]) >= {"coulomb_N_m", "viscous_Ns_m2", "bristle_stiffness_N_m2"}
    assert fit.plot() is not None


def test_known_offset_is_held_fixed():
    fit = fit_lugre(*friction_test(2, fs=250.0), carrier_mass_kg=MASS, offset_N=0.05)
    assert not fit["offset_N"].vary
    assert fit["coulomb_N_m"].value == pytest.approx(1.5, rel=0.05)


@pytest.mark.parametrize("case", ["length", "nan", "short", "still", "nonuniform"])
def test_bad_inputs(case):
    t, x, f, L = friction_test(3, fs=100.0, duration=60.0)
    if case == "length":
        args, msg = (t, x, f[:-1], L), "same length"
    elif case == "nan":
        f = f.copy()
        f[10] = np.nan
        args, msg = (t, x, f, L), "NaN"
    elif case == "short":
        args, msg = (t[:50], x[:50], f[:50], L[:50]), "at least"
    elif case == "still":
        args, msg = (t, np.full_like(x, 0.06), f, L), "does not move"
    else:
        t = t.copy()
        t[100:] += 0.5
        args, msg = (t, x, f, L), "not uniform"
    with pytest.raises(ParameterError, match=msg):
        fit_lugre(*args)


@pytest.mark.slow
def test_uncertainty_covers_truth_in_most_seeds():
    covered = {"coulomb_N_m": 0, "viscous_Ns_m2": 0, "static_N_m": 0}
    for seed in range(10):
        fit = fit_lugre(*friction_test(100 + seed, fs=250.0, duration=125.0), carrier_mass_kg=MASS)
        covered["coulomb_N_m"] += fit["coulomb_N_m"].covers(1.5)
        covered["viscous_Ns_m2"] += fit["viscous_Ns_m2"].covers(30.0)
        covered["static_N_m"] += fit["static_N_m"].covers(2.0)       # issue 11g: was biased low
    print(f"friction 2-sigma coverage over 10 seeds: {covered}")
    assert all(c >= 7 for c in covered.values()), covered


def fine_friction_test(seed: int, truth: LuGreParams, fs: float = 500.0, duration: float = 60.0,
                       fine: int = 10):
    """The friction test of the rig's small protocol (10 mm about 50 mm, 0.05 -> 0.2 Hz over
    ``duration``), its LuGre force integrated on a ``fine`` times finer grid than the record's
    samples (finer numerics than the fit's piecewise-linear record)."""
    rng = np.random.default_rng(seed)
    tf = np.arange(0.0, duration, 1.0 / (fine * fs))
    f0, f1 = 0.05, 0.2
    xf = 0.05 + 0.01 * np.cos(2 * np.pi * (f0 * tf + (f1 - f0) * tf**2 / (2 * duration)))
    t = tf[::fine]
    q = lugre_response(t, tf, np.diff(xf) / np.diff(tf), truth)
    x = xf[::fine]
    acc = np.gradient(np.gradient(x, t), t)
    force = 0.02 + x * q + MASS * acc + rng.normal(0.0, 0.01, t.size)   # F/T noise 0.01 N
    xq = np.round(x / 1e-6) * 1e-6                                        # 1 um encoder
    return t, xq, force, xq


@pytest.mark.parametrize("truth", [TRUTH, LuGreParams(coulomb_N_m=2.3, static_N_m=3.4, stribeck_velocity_m_s=3e-3,
                                                      viscous_Ns_m2=15.0, bristle_stiffness_N_m2=1.2e4,
                                                      bristle_damping_Ns_m2=30.0)],
                         ids=["gelatin", "stiff-stribeck"])
def test_static_level_is_not_biased_by_the_bristle_lag(truth):
    """Issue 11g: near every reversal the bristle state lags the Stribeck curve (its relaxation
    length g / sigma0 is ~0.1 mm, the Stribeck range is crossed within a few of them at 0.2 Hz);
    the steady map took those samples for steady friction and read the static level 5-10 % low,
    outside its interval. The joint fit with the bristle ODE recovers it."""
    rec = fine_friction_test(7, truth)
    fit = fit_lugre(*rec, carrier_mass_kg=MASS)
    st = fit["static_N_m"]
    assert st.value == pytest.approx(truth.static_N_m, rel=0.02)
    assert abs(st.value - truth.static_N_m) <= 1.96 * st.stderr
    assert fit["coulomb_N_m"].value == pytest.approx(truth.coulomb_N_m, rel=0.01)
    assert fit["viscous_Ns_m2"].value == pytest.approx(truth.viscous_Ns_m2, rel=0.05)
    # the separate steady / pre-sliding stages (the start values) carry the bias
    old = fit_lugre(*rec, carrier_mass_kg=MASS, dynamic=False)
    assert old["static_N_m"].value < 0.97 * truth.static_N_m
