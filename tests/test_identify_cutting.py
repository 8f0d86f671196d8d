"""Cutting-force identification on synthetic constant-velocity trials."""

from __future__ import annotations

import json
import math
import warnings

import matplotlib
import numpy as np
import pytest

from needle_id.errors import ParameterError
from needle_id.identify.cutting import (
    CuttingTrial,
    axial_cutting_force_N,
    cutting_force_from_trials,
    fit_cutting,
)
from needle_id.model.forces import (
    cutting_components_N,
    cutting_force_N,
    entry_factor,
    lugre_response,
)
from needle_id.params import LuGreParams, NeedleParams, TissueParams

matplotlib.use("Agg")

FRICTION = LuGreParams(coulomb_N_m=1.5, static_N_m=2.0, stribeck_velocity_m_s=2e-3,
                       viscous_Ns_m2=30.0, bristle_stiffness_N_m2=2e4, bristle_damping_Ns_m2=50.0)
TISSUE = TissueParams("gelatin-truth", 1.583e5, 8.569e3, 59.9e3, 0.49, 0.145, 6000.0, 1.117,
                      friction=FRICTION)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    NEEDLE = NeedleParams("shortened-18G", 200e9, 0.06, 8000.0, 0.63e-3, 0.4e-3, 20.0,
                          cutting_width_m=1.26e-3)
GEOM = (59.9e3, 0.49, 1.26e-3, 20.0)
TRUTH = {"K_I0_Pa_sqrt_m": 6000.0, "limiting_crack_speed_m_s": 0.145, "crack_exponent_m": 1.117}


def trial(v: float, seed: int, depth: float = 0.04, fs: float = 500.0, spread: float = 0.005,
          friction: LuGreParams = FRICTION) -> CuttingTrial:
    """Rest, 50 ms acceleration, constant v to ``depth``; ramped bevel entry; LuGre friction.

    ``spread`` is the trial-to-trial scatter of the cutting force (0: none, and no draw for it).
    """
    rng = np.random.default_rng(seed)
    ta = 0.05
    t = np.arange(0.0, 0.3 + depth / v + ta + 0.3, 1.0 / fs)
    tt = t - 0.3
    x = np.minimum(np.where(tt < 0, 0.0, np.where(tt < ta, 0.5 * v / ta * tt**2,
                                                    0.5 * v * ta + v * (tt - ta))), depth)
    q = lugre_response(t, t, np.diff(x) / np.diff(t), friction)
    f_ax = cutting_components_N(cutting_force_N(v, TISSUE, NEEDLE), NEEDLE)[0]
    if spread:
        f_ax = f_ax * math.exp(rng.normal(0.0, spread))               # trial-to-trial scatter
    force = (0.03 + x * q + f_ax * entry_factor(x, NEEDLE.bevel_length_m, "ramped")
             + rng.normal(0.0, 0.01, t.size))
    return CuttingTrial(t, np.round(x / 1e-6) * 1e-6, force, v, label=f"v{1e3 * v:g}-s{seed}")


def trials(seed: int, n_vel: int = 12, **kw) -> list[CuttingTrial]:
    vs = np.linspace(5e-3, 40e-3, n_vel)
    return [trial(v, 1000 * seed + 10 * i + k, **kw) for i, v in enumerate(vs) for k in range(3)]


def test_axial_model_is_sin_alpha_times_forward_magnitude():
    v = np.linspace(0.0, 0.1, 7)
    expect = cutting_components_N(cutting_force_N(v, TISSUE, NEEDLE), NEEDLE)[0]
    got = axial_cutting_force_N(v, 6000.0, 0.145, 1.117, youngs_modulus_Pa=59.9e3, poisson_ratio=0.49,
                                cutting_width_m=1.26e-3, bevel_angle_deg=20.0)
    np.testing.assert_allclose(got, expect, rtol=1e-12)


@pytest.mark.parametrize("friction, removal", [(FRICTION, "lugre"), (None, "intercept")],
                         ids=["lugre", "intercept"])
def test_recovers_cutting_parameters(friction, removal):
    data = cutting_force_from_trials(trials(0), friction, friction_removal=removal)
    assert data.velocity_m_s.size == 12 and np.all(data.n_trials == 3)
    fit = fit_cutting(data, *GEOM)
    assert fit.value("K_I0_Pa_sqrt_m") == pytest.approx(6000.0, rel=0.05)
    assert fit.value("limiting_crack_speed_m_s") == pytest.approx(0.145, rel=0.05)
    assert fit.value("crack_exponent_m") == pytest.approx(1.117, rel=0.10)
    assert fit.value("limiting_crack_speed_m_s") > data.velocity_m_s.max()
    assert all(fit.identifiable.values())
    lo, hi = fit["limiting_crack_speed_m_s"].ci95
    assert lo < 0.145 < hi
    assert fit.rmse < 0.01
    assert abs(fit.correlation[1, 2]) > 0.9        # V_l and m trade off strongly
    json.dumps(fit.to_dict())
    assert fit.plot() is not None


def test_single_velocity_is_not_identifiable():
    data = cutting_force_from_trials([trial(0.01, k) for k in range(3)], FRICTION)
    fit = fit_cutting(data, *GEOM)
    for name in ("limiting_crack_speed_m_s", "crack_exponent_m"):
        assert not fit[name].identifiable and fit[name].value is None
        assert "not identifiable" in fit[name].note
        with pytest.raises(ParameterError, match="not identifiable"):
            fit.value(name)
    assert fit.to_dict()["parameters"]["crack_exponent_m"]["value"] is None


def test_narrow_low_velocity_range_flags_vl():
    """5..8 mm/s with 2 % scatter: K_ID hardly changes, so V_l cannot be pinned down."""
    vs = np.linspace(5e-3, 8e-3, 5)
    tr = [trial(v, 10 * i + k, spread=0.02) for i, v in enumerate(vs) for k in range(3)]
    fit = fit_cutting(cutting_force_from_trials(tr, FRICTION), *GEOM)
    assert not fit["limiting_crack_speed_m_s"].identifiable
    assert fit["limiting_crack_speed_m_s"].value is None


def test_bad_trials_give_clear_errors():
    good = trial(0.01, 1)
    short = trial(0.02, 2, depth=0.006)
    with pytest.raises(ParameterError, match="too short|no steady window"):
        cutting_force_from_trials([good, short], FRICTION)
    f = good.axial_force_N.copy()
    f[5] = np.nan
    with pytest.raises(ParameterError, match="NaN"):
        cutting_force_from_trials([CuttingTrial(good.time_s, good.position_m, f, 0.01)], FRICTION)
    with pytest.raises(ParameterError, match="same length"):
        cutting_force_from_trials([CuttingTrial(good.time_s, good.position_m[:-3],
                                                good.axial_force_N, 0.01)], FRICTION)
    with pytest.raises(ParameterError, match="no trials"):
        cutting_force_from_trials([], FRICTION)


@pytest.mark.slow
def test_uncertainty_covers_truth_in_most_seeds():
    covered = dict.fromkeys(TRUTH, 0)
    for seed in range(10):
        fit = fit_cutting(cutting_force_from_trials(trials(100 + seed, n_vel=10), FRICTION), *GEOM)
        for name, truth in TRUTH.items():
            covered[name] += fit[name].covers(truth)
    print(f"cutting 2-sigma coverage over 10 seeds: {covered}")
    assert all(c >= 7 for c in covered.values()), covered


def test_youngs_modulus_uncertainty_widens_k_i0_only():
    data = cutting_force_from_trials(trials(0), FRICTION)
    a, b = fit_cutting(data, *GEOM), fit_cutting(data, *GEOM, youngs_modulus_rel_sd=0.10)
    ka, kb = a["K_I0_Pa_sqrt_m"], b["K_I0_Pa_sqrt_m"]
    assert kb.value == ka.value
    assert kb.stderr == pytest.approx(math.hypot(ka.stderr, 0.05 * ka.value), rel=1e-9)
    assert kb.ci95[0] < ka.ci95[0] and kb.ci95[1] > ka.ci95[1]
    assert math.log(kb.ci95[1] / kb.value) >= 1.96 * 0.05 - 1e-12
    np.testing.assert_allclose(b.covariance_internal, a.covariance_internal)   # the force is unchanged
    assert b["limiting_crack_speed_m_s"].ci95 == a["limiting_crack_speed_m_s"].ci95


def test_friction_between_trials_sees_the_trial_scatter_and_the_steady_law():
    from needle_id.identify.trial_friction import friction_between_trials, friction_interval_sd

    rng = np.random.default_rng(3)
    rel = 0.05
    trs = []
    for i, v in enumerate(np.linspace(10e-3, 40e-3, 6)):
        for k in range(4):
            f = 1.0 + rel * rng.standard_normal()
            trs.append(trial_with_friction(v, 100 * i + k, f))
    data = cutting_force_from_trials(trs, FRICTION)
    s = friction_between_trials(data, FRICTION)
    assert s is not None and s["n"] == 24
    assert s["mean_ratio"] == pytest.approx(1.0, abs=0.04)
    assert 0.5 * rel < s["rel_sd"] < 1.6 * rel
    assert s["viscous_Ns_m2"] == pytest.approx(30.0, abs=3 * s["viscous_se_Ns_m2"] + 1.0)
    assert s["coulomb_N_m"] == pytest.approx(1.5, abs=3 * s["coulomb_se_N_m"] + 0.05)
    # intercept and slope of a line fitted at positive velocities: correlation -mean(V) / sqrt(mean(V^2))
    vp = np.array([t["plateau_velocity_m_s"] for t in data.trials])
    assert s["line_corr"] == pytest.approx(-vp.mean() / math.sqrt(np.mean(vp**2)), rel=1e-9)
    assert -1.0 < s["line_corr"] < -0.8
    # interval sd: noise se, then the between-trial scatter, then an unexplained disagreement
    assert friction_interval_sd(1.5, 0.01, None, "coulomb_N_m") == pytest.approx(0.01)
    sd = friction_interval_sd(1.5, 0.01, s, "coulomb_N_m")
    assert sd >= math.hypot(0.01, s["rel_sd"] * 1.5) - 1e-12
    far = friction_interval_sd(3.0, 0.01, s, "coulomb_N_m")
    assert far > 0.9 * abs(3.0 - s["coulomb_N_m"])
    assert friction_between_trials(cutting_force_from_trials(trs[:2], FRICTION), FRICTION) is None


def trial_with_friction(v: float, seed: int, level: float) -> CuttingTrial:
    """:func:`trial` with the friction of this trial scaled by ``level`` and no cutting scatter."""
    import dataclasses

    fr = dataclasses.replace(FRICTION, coulomb_N_m=level * FRICTION.coulomb_N_m,
                             static_N_m=level * FRICTION.static_N_m, viscous_Ns_m2=level * FRICTION.viscous_Ns_m2)
    return trial(v, seed, spread=0.0, friction=fr)


# ---- issue 9: honest cutting intervals (profile likelihood with the trial scatter) --------------

def _scatter_data(rng: np.random.Generator, K: float, V_l: float, m: float, velocities_m_s: np.ndarray,
                  n_trials: int = 3, k_rel: float = 0.02, noise_rel: float = 0.005):
    """Per-velocity means of trials that each draw their own K_I0 (the rig's and real tissue's scatter)."""
    from needle_id.identify.cutting import CuttingData

    mean, std, rows = [], [], []
    for v in velocities_m_s:
        f = np.array([float(axial_cutting_force_N(v, K * (1 + k_rel * rng.standard_normal()), V_l, m,
                                                  youngs_modulus_Pa=GEOM[0], poisson_ratio=GEOM[1],
                                                  cutting_width_m=GEOM[2], bevel_angle_deg=GEOM[3]))
                      * (1 + noise_rel * rng.standard_normal()) for _ in range(n_trials)])
        mean.append(f.mean())
        std.append(f.std(ddof=1))
        rows += [dict(velocity_setting_m_s=float(v), plateau_velocity_m_s=float(v), cutting_force_N=float(x))
                 for x in f]
    return CuttingData(np.asarray(velocities_m_s, float), np.array(mean), np.array(std),
                       np.full(len(mean), n_trials), tuple(rows), "synthetic")


def test_cutting_intervals_cover_the_truth_over_a_family_with_trial_scatter():
    """Slow, soft-phantom-like and fast crack laws, paper velocities 5-40 mm/s, 2 % K_I0 per trial.

    Every 95 % interval (closed or one-sided) must cover the truth in >= 90 % of the datasets,
    and a flagged parameter must carry an interval, never a narrow wrong number.
    """
    family = [(4000.0, 0.08, 1.5), (4800.0, 0.11, 1.35), (6000.0, 0.145, 1.117), (7000.0, 0.4, 0.7)]
    vel = np.array([5.0, 9.0, 13.0, 16.0, 20.0, 24.0, 28.0, 32.0, 36.0, 40.0]) * 1e-3
    rng = np.random.default_rng(2026)
    covered = dict.fromkeys(TRUTH, 0)
    n = 0
    for K, V_l, m in family:
        truth = {"K_I0_Pa_sqrt_m": K, "limiting_crack_speed_m_s": V_l, "crack_exponent_m": m}
        for _ in range(6):
            fit = fit_cutting(_scatter_data(rng, K, V_l, m, vel), *GEOM)
            n += 1
            for name, t in truth.items():
                lo, hi = fit[name].ci95
                assert lo is not None and hi is not None and lo < hi
                covered[name] += lo <= t <= hi
    print(f"cutting 95 % profile coverage over {n} datasets: {covered}")
    assert all(c >= 0.9 * n for c in covered.values()), covered


def test_open_profile_is_reported_one_sided_and_not_identifiable():
    """5-8 mm/s cannot see a crack speed of 1 m/s: V_l's profile is open above, the bound named."""
    from needle_id.reports.fit_report import _interval_text

    fit = fit_cutting(_scatter_data(np.random.default_rng(3), 6000.0, 1.0, 1.0, np.linspace(5e-3, 8e-3, 5)),
                      *GEOM)
    p = fit["limiting_crack_speed_m_s"]
    assert not p.identifiable and p.value is None
    lo, hi = p.ci95
    assert hi == math.inf and 8e-3 <= lo < 1.0
    assert "open above" in p.note and "one-sided" in p.note and "V_l >" in p.note
    assert _interval_text([lo, None]).startswith("> ")
    # K_I0 stays determined (the force level), with a closed interval around the truth
    assert fit["K_I0_Pa_sqrt_m"].identifiable and fit["K_I0_Pa_sqrt_m"].covers(6000.0)


def test_report_shows_the_cutting_interval_and_the_open_end():
    from types import SimpleNamespace

    from needle_id.pipeline.stage_results import CuttingResult
    from needle_id.reports.fit_report import parameter_records

    est = {"K_I0_Pa_sqrt_m": dict(value=6000.0, stderr=50.0, identifiable=True, note="", ci95=[5900.0, 6100.0]),
           "limiting_crack_speed_m_s": dict(value=None, stderr=None, identifiable=False,
                                            note="not identifiable: open above", ci95=[0.05, None])}
    cut = CuttingResult({}, est, 0.01, 3e4, "relaxation")
    rows = {r["parameter"]: r for r in parameter_records({"cutting": SimpleNamespace(status="done", result=cut)})}
    assert rows["K_I0_Pa_sqrt_m"]["ci95"] == [5900.0, 6100.0]
    assert rows["limiting_crack_speed_m_s"]["ci95"] == [0.05, None]
    assert not rows["limiting_crack_speed_m_s"]["identifiable"]


def test_intercept_friction_removal_ignores_the_friction_test():
    """With friction_removal='intercept' a wrong friction fit changes nothing but the reference slope."""
    tr = trials(4, n_vel=5)
    wrong = LuGreParams(coulomb_N_m=3.0, static_N_m=4.0, stribeck_velocity_m_s=2e-3, viscous_Ns_m2=60.0,
                        bristle_stiffness_N_m2=2e4, bristle_damping_Ns_m2=50.0)
    a = cutting_force_from_trials(tr, FRICTION, friction_removal="intercept")
    b = cutting_force_from_trials(tr, wrong, friction_removal="intercept")
    c = cutting_force_from_trials(tr, None)
    np.testing.assert_allclose(a.mean_N, b.mean_N, rtol=1e-12)
    np.testing.assert_allclose(a.mean_N, c.mean_N, rtol=1e-12)
    assert a.friction_method == "intercept at zero inserted length"
    assert b.trials[0]["friction_model_N_m"] == pytest.approx(2 * a.trials[0]["friction_model_N_m"], rel=0.05)
    # subtracting the wrong friction law biases the force
    d = cutting_force_from_trials(tr, wrong, friction_removal="lugre")
    assert np.all(d.mean_N < a.mean_N - 0.01)
    assert d.friction_method == "steady LuGre x inserted length"
    # the default is the intercept, as the cutting stage's (run_cutting, the pipeline's [cutting])
    e = cutting_force_from_trials(tr, wrong)
    np.testing.assert_allclose(e.mean_N, a.mean_N, rtol=1e-12)
    assert e.friction_method == a.friction_method
    with pytest.raises(ParameterError, match="friction_removal"):
        cutting_force_from_trials(tr, FRICTION, friction_removal="nope")


def test_profile_interval_is_open_at_a_limit_the_estimate_already_passes():
    """An estimate outside the plausible range gives an open end there, not an end below the estimate."""
    from needle_id.identify.cutting_profile import profile_interval

    x = np.linspace(0.0, 1.0, 8)
    y = 2.0 + 3.0 * x

    def res(p):
        return p[0] + p[1] * x - y
    pi = profile_interval(res, np.array([2.0, 3.0]), 1, 0.1, (np.array([-10.0, -10.0]), np.array([10.0, 10.0])),
                          (0.0, 2.5), threshold=0.01)
    assert pi.open_high and pi.high == 3.0 and not pi.open_low and pi.low < 3.0
    # linear model: the profile interval is the exact +- sqrt(threshold / Sxx') half-width
    pi = profile_interval(res, np.array([2.0, 3.0]), 1, 0.1, (np.array([-10.0, -10.0]), np.array([10.0, 10.0])),
                          (-10.0, 10.0), threshold=0.01)
    sxx = float(np.sum((x - x.mean()) ** 2))
    assert pi.high - 3.0 == pytest.approx(math.sqrt(0.01 / sxx), rel=1e-3)
    assert 3.0 - pi.low == pytest.approx(math.sqrt(0.01 / sxx), rel=1e-3)


def test_crack_speed_coordinate_round_trips_and_cannot_overflow():
    """V_l = V_max (1 + e^u), the one transform of the cutting fit and the propagated nuisance."""
    from needle_id.identify.chain import cutting_nuisance, u_from_vl, vl_from_u

    assert vl_from_u(0.0, 0.04) == pytest.approx(0.08, rel=1e-15)
    for vl in (0.0401, 0.145, 3.0):
        assert vl_from_u(u_from_vl(vl, 0.04), 0.04) == pytest.approx(vl, rel=1e-12)
    assert u_from_vl(0.145, 0.04) == pytest.approx(math.log(0.145 / 0.04 - 1.0), rel=1e-15)
    assert math.isfinite(vl_from_u(1e4, 0.04)) and vl_from_u(1e4, 0.04) == vl_from_u(700.0, 0.04)
    assert math.isfinite(u_from_vl(0.04, 0.04))           # V_l at V_max: very negative, not an error
    # the nuisance's coordinates give back the cutting fit's V_l
    nu = cutting_nuisance({"covariance_internal": np.eye(3).tolist(), "vmax_m_s": 0.04,
                           "best_fit": {"K_I0_Pa_sqrt_m": 6000.0, "limiting_crack_speed_m_s": 0.145,
                                        "crack_exponent_m": 1.117}})
    assert nu.tissue(TISSUE, nu.z).limiting_crack_speed_m_s == pytest.approx(0.145, rel=1e-12)


def test_steady_window_helpers():
    """The longest run (first of equals) and the sensor offset at rest before the motion."""
    from needle_id.identify._fitresult import _longest_run, _pre_motion_offset

    assert _longest_run(np.array([0, 1, 1, 0, 1, 1, 1, 0, 1, 1, 1], bool)) == (4, 7)
    assert _longest_run(np.ones(4, bool)) == (0, 4) and _longest_run(np.zeros(4, bool)) is None
    n = 100
    x = np.r_[np.zeros(30), np.linspace(0.0, 0.01, n - 30)]
    v = np.r_[np.zeros(30), np.full(n - 30, 0.01)]
    F = np.r_[np.full(30, 0.07), np.ones(n - 30)]
    assert _pre_motion_offset(F, v, x, 0.01, v > 0.005) == (pytest.approx(0.07), True)
    assert _pre_motion_offset(F[10:], v[10:], x[10:], 0.01, v[10:] > 0.005) == (pytest.approx(0.07), True)
    assert _pre_motion_offset(F[11:], v[11:], x[11:], 0.01, v[11:] > 0.005) == (0.0, False)   # 19 at rest
