"""A candidate that rescales an upstream-identified value (insertion_friction) against that stage's uncertainty.

The decision rule must not call the upstream stage's own error an unmodelled effect: a fitted
friction scale within the friction stage's uncertainty is not significant, one beyond the
combined uncertainty is (docs/diagnosis.md, section 3, "Decision rule").  No simulator runs here.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from needle_id.diagnose import CATALOGUE, Effect, EffectParameter
from needle_id.diagnose.attribution import CandidateResult
from needle_id.diagnose.decision import UpstreamCheck, compare
from needle_id.diagnose.fitdir import fx_window as upstream_fx_window
from needle_id.diagnose.fitdir import upstream_uncertainty
from needle_id.diagnose.model_adapter import ExtendedModel, ModelSpec
from needle_id.diagnose.upstream import (CuttingLevel, FrictionLevel, excess_covariance, model_axial_at_rest_N,
                                         transverse_share_N, upstream_rel_sd)
from needle_id.errors import ParameterError
from needle_id.identify.cutting import axial_cutting_force_N
from needle_id.identify.chain import vl_from_u
from needle_id.identify.problem import InsertionCondition
from needle_id.identify.trial_friction import ONE_TRIAL_NOTE, friction_interval_sd
from needle_id.model import SimulationSettings
from needle_id.params import needle_preset, tissue_preset

FLOORS = {"h1": (1e-5, 50), "h2": (1e-5, 50)}


def _cand(name: str, effects: tuple[str, ...], heldout_rmse: float, rss: float, k: int) -> CandidateResult:
    per = {c: dict(role="validation", rmse_m=heldout_rmse, final_error_m=heldout_rmse) for c in FLOORS}
    return CandidateResult(name=name, effects=effects, status="ok", values={"friction_scale": 1.0},
                           k=k, n_points=200, rss_m2=rss, per_condition=per, heldout_rmse_m=heldout_rmse)


def _decide(upstream: tuple[UpstreamCheck, ...]) -> dict:
    base = _cand("base", (), 5e-5, 200 * (5e-5) ** 2, 2)
    cand = _cand("insertion_friction", ("insertion_friction",), 1.1e-5, 200 * (1.1e-5) ** 2, 3)
    # both repeat-based tests strongly for the candidate: without the upstream check it explains the gap
    rep = lambda c, r, q: SimpleNamespace(p=1e-8, t2=60.0, dof=10.0)   # noqa: E731
    hold = lambda c, r: SimpleNamespace(p=1e-6, t=8.0, dof=10.0, variance=1.0)       # noqa: E731
    return compare(cand, base, 20.0, FLOORS, 0.2, 0.01, (), None, rep, hold, 9, upstream)


def _check(value: float, upstream_sd: float | None, own_sd: float = 0.01) -> UpstreamCheck:
    return UpstreamCheck("friction_scale", "friction", value, 1.0, own_sd, upstream_sd, "test")


def test_scale_within_the_upstream_uncertainty_is_not_an_effect():
    assert _decide(())["significant"]                         # the rule as before: explained
    inside = _decide((_check(1.07, 0.08),))                   # z = 0.07 / hypot(0.01, 0.08) = 0.87
    assert not inside["significant"]
    assert "within the friction stage's uncertainty" in inside["reason"]
    assert inside["upstream_p"] == pytest.approx(2 * (1 - 0.5 * (1 + math.erf(0.07 / math.hypot(0.01, 0.08)
                                                                             / math.sqrt(2)))), rel=1e-9)
    outside = _decide((_check(1.30, 0.08),))                  # z = 3.7: beyond the combined uncertainty
    assert outside["significant"] and outside["upstream_p"] < 0.01
    # the candidate's own uncertainty counts too: 1.2 +- 0.05 upstream is significant alone, not with +- 0.06 own
    assert _decide((_check(1.2, 0.05, own_sd=0.0),))["significant"]
    assert not _decide((_check(1.2, 0.05, own_sd=0.06),))["significant"]


def test_unknown_own_uncertainty_is_not_taken_as_zero():
    # 1.2 +- 0.05 upstream would be significant with an exact own value; an unknown own sd refuses instead
    for own in (None, math.inf, math.nan):
        d = _decide((_check(1.2, 0.05, own_sd=own),))
        assert not d["significant"] and "no finite own uncertainty" in d["reason"]


def test_unknown_upstream_uncertainty_keeps_the_rule_with_a_caveat():
    d = _decide((_check(1.07, None),))
    assert d["significant"] and d["upstream_p"] is None
    assert "as if it were exact" in d["caveat"]


def _table(c=3.5, se_c=0.006, v=15.0, se_v=0.8, rho=-0.5, one_trial=True):
    note = ONE_TRIAL_NOTE if one_trial else "mean of 3 friction trials"
    return dict(parameters=dict(coulomb_N_m=dict(value=c, stderr=se_c, note=note),
                                viscous_Ns_m2=dict(value=v, stderr=se_v, note=note)),
                correlation=dict(names=["coulomb_N_m", "viscous_Ns_m2"], matrix=[[1.0, rho], [rho, 1.0]]))


def test_friction_level_uncertainty_limits():
    between = dict(n=21.0, rel_sd=0.03)
    # one trial, nothing to show its trial-to-trial scatter: its noise error alone is not the uncertainty
    assert FrictionLevel.from_stage(_table(), None) is None
    # only the common trial-to-trial factor: the relative sd of q(V) is that factor at every velocity
    lvl = FrictionLevel.from_stage(_table(se_c=0.0, se_v=0.0), between)
    assert lvl.rel_sd([0.005, 0.05]) == pytest.approx(0.03, rel=1e-12)
    # a between-trial sd truncated to 0 (the slopes' noise explains the whole spread) is not a proven 0:
    # the raw spread bounds it
    lvl0 = FrictionLevel.from_stage(_table(se_c=0.0, se_v=0.0), dict(n=4.0, rel_sd=0.0, raw_rel_sd=0.02))
    assert lvl0.rel_sd([0.005, 0.05]) == pytest.approx(0.02, rel=1e-12)
    # at V = 0 the level is F_C: the same sd as the fit report's Coulomb interval (friction_interval_sd),
    # with the excess of a disagreeing cutting-trial line included
    between_line = dict(between, coulomb_N_m=3.9, coulomb_se_N_m=0.06, viscous_Ns_m2=14.0, viscous_se_Ns_m2=1.5)
    lvl = FrictionLevel.from_stage(_table(), between_line)
    sd_c = friction_interval_sd(3.5, 0.006, between_line, "coulomb_N_m")
    assert 3.5 * lvl.rel_sd(0.0) == pytest.approx(sd_c, rel=1e-9)
    assert sd_c > 0.3 > 0.006                                     # the line's disagreement dominates
    # noise only (several trials): q = F_C + s2 V with the fit's correlation
    lvl = FrictionLevel.from_stage(_table(one_trial=False), between_line)
    v = 0.02
    var = 0.006**2 + v**2 * 0.8**2 + 2 * v * (-0.5) * 0.006 * 0.8
    assert lvl.rel_sd(v) == pytest.approx(math.sqrt(var) / (3.5 + 15.0 * v), rel=1e-9)
    assert lvl.scatter_rel_sd == 0.0 and lvl.excess_sd == (0.0, 0.0)
    # over several velocities: the sd of the least-squares scale of q (weights q^2), not above their RMS
    q = np.array([3.5 + 15.0 * 0.01, 3.5 + 15.0 * 0.03])
    a = q / (q @ q)
    g = np.array([[1.0, 0.01], [1.0, 0.03]])
    assert lvl.rel_sd([0.01, 0.03]) == pytest.approx(math.sqrt(a @ g @ lvl.level_cov() @ g.T @ a), rel=1e-12)
    assert lvl.rel_sd([0.01, 0.03]) <= math.sqrt(np.mean([lvl.rel_sd(0.01) ** 2, lvl.rel_sd(0.03) ** 2]))


def test_fit_folder_stages_give_the_friction_uncertainty():
    stages = {"friction": dict(lugre={}, rmse_N=0.01, table=_table()),
              "cutting": dict(friction_between_trials=dict(n=21.0, rel_sd=0.03))}
    up = upstream_uncertainty(stages)
    assert isinstance(up["friction"], FrictionLevel)
    sd, src = upstream_rel_sd(up, "friction", [0.01, 0.02])
    assert 0.03 < sd < 0.04 and "cutting trials" in src
    assert "cutting law's uncertainty" in src and "not known" in src
    # with the base model and the Fx window the cutting stage's law and covariance come along
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        needle = needle_preset("brachytherapy-18G")
    t = tissue_preset("gelatin")
    spec = ModelSpec(needle, t, ("stiffness_Ks_N_m2",), SimulationSettings())
    cut = dict(best_fit=dict(K_I0_Pa_sqrt_m=t.K_I0_Pa_sqrt_m, limiting_crack_speed_m_s=t.limiting_crack_speed_m_s,
                             crack_exponent_m=t.crack_exponent_m),
               covariance_internal=np.diag([(0.01 * t.K_I0_Pa_sqrt_m) ** 2, 0.04, 0.01]).tolist(), vmax_m_s=0.05,
               friction_between_trials=dict(n=21.0, rel_sd=0.03))
    window = upstream_fx_window([0.1, 0.1, 0.12])              # the median depth, 3 mm from either end
    assert window == (3e-3, pytest.approx(0.097))
    up2 = upstream_uncertainty(dict(stages, cutting=cut), spec, window)["friction"]
    assert up2.cutting is not None and up2.cutting.axial_N_at_rest == pytest.approx(
        model_axial_at_rest_N(t, needle)) and up2.fx_window_m == window
    sd2, src2 = upstream_rel_sd({"friction": up2}, "friction", [0.01, 0.02])
    assert sd2 > sd and sd2 == pytest.approx(math.hypot(up2.friction_sd([0.01, 0.02]), up2.cutting_sd([0.01, 0.02])))
    assert "cutting law's standard error" in src2 and "3-97 mm" in src2
    # no covariance (a fallback cutting fit) or no window: left out, and said so
    nocov = upstream_uncertainty(dict(stages, cutting=dict(cut, covariance_internal=None)), spec, window)
    assert nocov["friction"].cutting is None and "not known" in nocov["friction"].source
    assert upstream_uncertainty(dict(stages, cutting=cut), spec, None)["friction"].cutting is None
    assert upstream_fx_window([]) is None
    assert upstream_uncertainty({"friction": stages["friction"], "cutting": None}) == {}
    assert upstream_uncertainty({}) == {}
    assert upstream_rel_sd({}, "friction", [0.01]) == (None, "the friction stage's uncertainty is not known")


def test_insertion_friction_declares_its_upstream_stage():
    assert CATALOGUE["insertion_friction"].upstream == "friction"
    assert not any(e.upstream for n, e in CATALOGUE.items() if n != "insertion_friction")
    two = (EffectParameter("a", "1", (0.0, 2.0), 1.0, "a"), EffectParameter("b", "1", (0.0, 2.0), 1.0, "b"))
    with pytest.raises(ParameterError, match="exactly one continuous parameter"):
        Effect("x", "test", "two scales", two, "docs", upstream="friction")


# ---- the excess as one covariance; the projection onto k; the cutting law's part ---------------------------

LINE = dict(n=21.0, rel_sd=0.03, coulomb_N_m=3.9, coulomb_se_N_m=0.06, viscous_Ns_m2=14.0, viscous_se_Ns_m2=1.5,
            line_corr=-0.9)


def _old_rel_sd(lvl: FrictionLevel, v: float) -> float:
    """The independent-excess formula of the last session, at one velocity."""
    (c00, c01), (_, c11) = lvl.noise_cov
    q = lvl.coulomb_N_m + lvl.viscous_Ns_m2 * v
    ex_c, ex_v = lvl.excess_sd
    var = c00 + 2 * v * c01 + v**2 * c11 + (lvl.scatter_rel_sd * q) ** 2 + ex_c**2 + (v * ex_v) ** 2
    return math.sqrt(var) / q


def test_excess_covariance_is_positive_semidefinite():
    rng = np.random.default_rng(4)
    for _ in range(500):
        d = rng.normal(0, 1, 2) * rng.choice([0.01, 1.0, 100.0], 2)
        ex = np.abs(d) * rng.uniform(0, 1, 2)                    # an excess never exceeds its disagreement
        noise = ((0.0, float(rng.normal(0, 1) * abs(d[0] * d[1]))), (0.0, 0.0))
        c = np.array(excess_covariance(tuple(d), noise, tuple(ex)))
        assert np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() >= -1e-12 * max(1.0, c.max())
        assert np.allclose(np.diag(c), ex**2)                    # the diagonal is the per-level excess
    # one excess zero: nothing to correlate
    assert excess_covariance((1.0, 2.0), ((0, 0.0), (0, 0)), (0.5, 0.0)) == ((0.25, 0.0), (0.0, 0.0))
    # the moment estimate d_C d_v - noise_Cv over ex_C ex_v, inside [-1, 1]: kept
    c = excess_covariance((1.0, -1.0), ((0, -0.5), (0, 0)), (0.8, 0.9))
    assert c[0][1] == pytest.approx(-0.5) and c[0][1] / (0.8 * 0.9) == pytest.approx(-0.5 / 0.72)


def test_uncorrelated_excess_reduces_to_the_independent_result():
    lvl = FrictionLevel.from_stage(_table(), LINE)
    assert lvl.excess_sd[0] > 0.3 and lvl.excess_sd[1] == 0.0    # viscous: inside the errors, no excess
    # make the viscous disagreement large too, with d_C d_v equal to the off-diagonal noise: correlation 0
    se_c, se_v, rho = 0.006, 0.8, -0.5
    noise_cv = rho * se_c * se_v + 0.03**2 * 3.5 * 15.0 + LINE["line_corr"] * LINE["coulomb_se_N_m"] * LINE[
        "viscous_se_Ns_m2"]
    d_c = 3.5 - LINE["coulomb_N_m"]
    line0 = dict(LINE, viscous_Ns_m2=15.0 - noise_cv / d_c)
    assert abs(15.0 - line0["viscous_Ns_m2"]) < 1.0               # a real, but small, viscous disagreement
    line0 = dict(line0, viscous_Ns_m2=15.0 - 5.0)               # d_v = 5 with d_C d_v != noise: correlated
    lvl_c = FrictionLevel.from_stage(_table(), line0)
    assert lvl_c.excess_sd[1] > 4.0 and lvl_c.excess_cov[0][1] != 0.0
    # zero the correlation in that same level: every velocity gives the old independent formula back
    lvl_0 = dataclasses.replace(lvl_c, excess_cov=((lvl_c.excess_cov[0][0], 0.0), (0.0, lvl_c.excess_cov[1][1])))
    for v in (0.0, 0.005, 0.02, 0.05):
        assert lvl_0.rel_sd(v) == pytest.approx(_old_rel_sd(lvl_0, v), rel=1e-12)
    # and from_stage itself returns correlation 0 when d_C d_v equals the noise's off-diagonal
    line_z = dict(LINE, viscous_Ns_m2=15.0 - noise_cv / d_c, viscous_se_Ns_m2=1e-3)
    lvl_z = FrictionLevel.from_stage(_table(), line_z)
    assert lvl_z.excess_cov[0][1] == pytest.approx(0.0, abs=1e-12)
    assert lvl_z.rel_sd(0.02) == pytest.approx(_old_rel_sd(lvl_z, 0.02), rel=1e-12)


def test_the_excess_correlation_is_the_sign_of_the_disagreement_whatever_the_line_correlation():
    """With both excesses positive the moment estimate always clips to +-1 with the sign of ``d_C d_v``
    (``excess_covariance``'s docstring), so the cutting trials' line correlation ``line_corr`` cannot change
    the level: a cutting stage stored before it existed (absent, read as 0) gives the same sd."""
    rng = np.random.default_rng(11)
    n_both = 0
    for _ in range(2000):
        line = dict(LINE, rel_sd=float(rng.uniform(0, 0.15)), coulomb_N_m=float(3.5 + rng.normal(0, 1)),
                    viscous_Ns_m2=float(15 + rng.normal(0, 8)), coulomb_se_N_m=float(rng.uniform(0.01, 1)),
                    viscous_se_Ns_m2=float(rng.uniform(0.2, 8)))
        old = {k: v for k, v in line.items() if k != "line_corr"}
        with warnings.catch_warnings():
            warnings.simplefilter("error")          # an old stage is read without a warning: nothing to warn of
            lv = [FrictionLevel.from_stage(_table(), x) for x in (old, dict(old, line_corr=-1.0),
                                                                   dict(old, line_corr=float(rng.uniform(-1, 1))),
                                                                   dict(old, line_corr=1.0))]
        ex_c, ex_v = lv[0].excess_sd
        d = (3.5 - line["coulomb_N_m"]) * (15.0 - line["viscous_Ns_m2"])
        if ex_c > 1e-6 and ex_v > 1e-6:
            n_both += 1
            assert lv[0].excess_cov[0][1] == pytest.approx(math.copysign(ex_c * ex_v, d), rel=1e-9)
        for x in lv[1:]:
            assert x.excess_cov[0][1] == pytest.approx(lv[0].excess_cov[0][1], rel=1e-9, abs=1e-6)  # ~0: an excess ~0
            assert x.rel_sd([0.005, 0.02, 0.05]) == pytest.approx(lv[0].rel_sd([0.005, 0.02, 0.05]), rel=1e-7)
    assert n_both > 300                                             # the property was exercised
    # excess_covariance itself: any positive semi-definite noise consistent with the excesses gives sign(d_C d_v)
    for _ in range(2000):
        dd = rng.normal(0, 1, 2)
        a = rng.normal(0, 1, (2, 3))
        noise = a @ a.T * rng.uniform(0.01, 0.99) * min(dd[0] ** 2, dd[1] ** 2) / max(np.diag(a @ a.T))
        ex = np.sqrt(dd**2 - np.diag(noise))
        c = excess_covariance(tuple(dd), tuple(map(tuple, noise)), tuple(ex))
        assert c[0][1] == pytest.approx(math.copysign(ex[0] * ex[1], dd[0] * dd[1]), rel=1e-9)


def test_crossing_lines_disagree_little_where_they_cross():
    # the cutting trials' line: higher Coulomb, lower viscous (a tilt of the same data): d_C < 0 < d_v
    line = dict(LINE, coulomb_N_m=4.1, viscous_Ns_m2=-5.0, coulomb_se_N_m=0.01, viscous_se_Ns_m2=0.2,
                line_corr=0.0)
    lvl = FrictionLevel.from_stage(_table(), line)
    ex_c, ex_v = lvl.excess_sd
    assert lvl.excess_cov[0][1] == pytest.approx(-ex_c * ex_v, rel=1e-12)       # one disagreement: rho = -1
    v_cross = ex_c / ex_v                                    # the excess (ex_C - V ex_v)^2 vanishes there
    assert 0.02 < v_cross < 0.04
    no_ex = dataclasses.replace(lvl, excess_cov=((0.0, 0.0), (0.0, 0.0)))
    assert lvl.q_cov(v_cross)[0, 0] == pytest.approx(no_ex.q_cov(v_cross)[0, 0], rel=1e-9)
    # where the independent excesses claimed ex_C^2 + V^2 ex_v^2
    indep = dataclasses.replace(lvl, excess_cov=((ex_c**2, 0.0), (0.0, ex_v**2)))
    assert indep.rel_sd(v_cross) > 3 * lvl.rel_sd(v_cross)
    assert lvl.rel_sd(0.0) == pytest.approx(indep.rel_sd(0.0), rel=1e-12)      # at V = 0 only F_C's


def _fx_lstsq_k(lvl: FrictionLevel, v: np.ndarray, grid: np.ndarray, e_q: np.ndarray, df: np.ndarray) -> float:
    """k of the least-squares fit of Fx = F + k q L to data made with q - e_q and F + dF (all conditions
    on one grid, one weight)."""
    q = lvl.q_N_m(v)
    A = np.concatenate([q_i * grid for q_i in q])
    y = np.concatenate([df_i + (q_i - e_i) * grid for q_i, e_i, df_i in zip(q, e_q, df)])
    return float(A @ y / (A @ A))


def test_projection_onto_k_is_the_refits_least_squares_scale():
    lvl = FrictionLevel.from_stage(_table(), LINE)
    v = np.array([0.01, 0.02, 0.05, 0.005, 0.02, 0.01])     # the harness' calibration velocities
    grid = np.arange(3e-3, 0.097 + 1e-12, 1e-3)
    q = lvl.q_N_m(v)
    # friction part: the k the least squares fits, linear in the level errors; its sd through the covariance
    basis = np.array([[_fx_lstsq_k(lvl, v, grid, e_c + e_v * v, 0 * v) - 1.0 for e_c, e_v in ((1e-3, 0), (0, 1e-2))]])
    J = basis / np.array([1e-3, 1e-2])
    assert lvl.friction_sd(v) == pytest.approx(math.sqrt((J @ lvl.level_cov() @ J.T).item()), rel=1e-9)
    # one velocity: the relative sd of q(V) itself (the old figure); several: at most the RMS of those
    assert lvl.friction_sd(0.02) == pytest.approx(math.sqrt(lvl.q_cov(0.02)[0, 0]) / q[1], rel=1e-12)
    assert lvl.friction_sd(v) <= math.sqrt(np.mean([lvl.friction_sd(x) ** 2 for x in v])) + 1e-15
    # cutting part: a cutting force low by dF at every velocity moves k by lever * sum q dF / sum q^2
    cl = CuttingLevel(2000.0, 0.3, 1.2, ((100.0**2, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), 0.05, 0.2)
    lvc = lvl.with_cutting(cl, (3e-3, 0.097))
    df = 0.01 * cl.axial_N(v)
    k_ls = _fx_lstsq_k(lvc, v, grid, 0 * v, df)
    lever = lvc.window_lever_1_m()
    assert k_ls - 1 == pytest.approx(lever * float(q @ df) / float(q @ q), rel=1e-2)   # grid vs continuous L
    # K_I0 alone: dF/F = 2 dK/K at every velocity, so sd(k) = lever sum q F 2 sd_K/K / sum q^2
    want = lever * float(q @ cl.axial_N(v)) * 2 * 100.0 / 2000.0 / float(q @ q)
    assert lvc.cutting_sd(v) == pytest.approx(want, rel=1e-12)
    assert lvc.rel_sd(v) == pytest.approx(math.hypot(lvc.friction_sd(v), want), rel=1e-12)
    # the law's error reaches k only through Fx and only where the law sets the force: not fitted in Fx, no
    # cutting part; a condition with a measured force drops out of the sum (the others keep their weights)
    assert lvc.rel_sd(v, False) == lvc.friction_sd(v)
    assert lvc.cutting_sd(v, [False] * v.size) == 0.0 and lvc.rel_sd(v, [True] * v.size) == lvc.rel_sd(v)
    law = np.array([True, False, True, True, False, True])
    a = q / float(q @ q)
    want_m = lever * float((a * law) @ cl.axial_N(v)) * 2 * 100.0 / 2000.0
    assert lvc.cutting_sd(v, law) == pytest.approx(want_m, rel=1e-12) and want_m < want
    assert lvc.cutting_sd([0.01, 0.3], [True, False]) < math.inf       # the singular one is measured
    sd_off, src_off = upstream_rel_sd({"friction": lvc}, "friction", v, False)
    assert sd_off == lvc.friction_sd(v) and "not fitted in Fx" in src_off
    assert "measured cutting force" in upstream_rel_sd({"friction": lvc}, "friction", v, list(law))[1]
    sd, src = upstream_rel_sd({"friction": lvc}, "friction", v)
    assert sd == lvc.rel_sd(v) and "cutting law" in src and "0.0" in src
    assert "not known: left out" in upstream_rel_sd({"friction": lvl}, "friction", v)[1]
    # at the law's limiting crack speed the cutting force is singular: not a finite sd, and the check says so
    assert lvc.cutting_sd([0.01, 0.3]) == math.inf
    assert upstream_rel_sd({"friction": lvc}, "friction", [0.01, 0.3]) == (
        None, "the friction stage's uncertainty is not finite")


def test_cutting_log_gradient_against_finite_differences():
    geom = dict(youngs_modulus_Pa=5e4, poisson_ratio=0.45, cutting_width_m=1e-3, bevel_angle_deg=25.0)
    k0, vmax, u, m = 2500.0, 0.05, 0.7, 1.4
    cl = CuttingLevel(k0, vl_from_u(u, vmax), m, ((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)), vmax,
                      float(axial_cutting_force_N(0.0, k0, 1.0, 1.0, **geom)))
    v = np.array([0.005, 0.02, 0.05])
    assert np.allclose(cl.axial_N(v), axial_cutting_force_N(v, k0, cl.limiting_crack_speed_m_s, m, **geom),
                       rtol=1e-12)
    x0 = np.array([k0, u, m])
    for j, h in enumerate((1e-3 * k0, 1e-6, 1e-6)):
        xp, xm = x0.copy(), x0.copy()
        xp[j] += h
        xm[j] -= h
        lf = [np.log(axial_cutting_force_N(v, x[0], vl_from_u(x[1], vmax), x[2], **geom)) for x in (xp, xm)]
        assert np.allclose(cl.log_gradient(v)[:, j], (lf[0] - lf[1]) / (2 * h), rtol=1e-6, atol=1e-12)


def _dk_through_the_simulator(bevel_deg: float) -> tuple[float, float, float]:
    """``(dk simulated, dk projected, dk projected with the transverse share)`` for a cutting force 2 % higher
    in the data than in the model."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        needle = dataclasses.replace(needle_preset("brachytherapy-18G"), bevel_angle_deg=bevel_deg)
    tissue = tissue_preset("gelatin")
    settings = SimulationSettings(n_modes=2, step_m=1e-3, stepping="fixed")
    spec = ModelSpec(needle, tissue, ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2"), settings)
    true = dataclasses.replace(spec, tissue=dataclasses.replace(tissue, K_I0_Pa_sqrt_m=tissue.K_I0_Pa_sqrt_m * 1.01))
    vals = [tissue.stiffness_Ks_N_m2, tissue.damping_Cs_Ns_m2]
    fx_model = ExtendedModel(spec, (CATALOGUE["insertion_friction"],))
    fx_true = ExtendedModel(true, (CATALOGUE["insertion_friction"],))
    depth, velocities = 0.04, (0.005, 0.02)
    # a fine grid: the projection's window is continuous in L (on a 1 mm grid mean(L^2) is 1.1 % larger here,
    # which read dk_sim 1.1 % low)
    grid = np.arange(3e-3, depth - 3e-3 + 1e-12, 1e-4)
    h = 0.05
    a, r, shares = [], [], []
    for v in velocities:
        c = InsertionCondition(f"v{v}", v, depth)
        f0 = fx_model.predict_stream(vals, {"friction_scale": 1.0}, c, "Fx_N", grid)
        shares.append(transverse_share_N(fx_model.simulate(vals, {"friction_scale": 1.0}, c), (3e-3, depth - 3e-3)))
        a.append((fx_model.predict_stream(vals, {"friction_scale": 1.0 + h}, c, "Fx_N", grid) - f0) / h)
        r.append(fx_true.predict_stream(vals, {"friction_scale": 1.0}, c, "Fx_N", grid) - f0)
    a, r = np.concatenate(a), np.concatenate(r)
    dk_sim = float(a @ r / (a @ a))         # the least-squares k of the model's Fx (finite differences in k)
    # the same through the projection: F_ax of the model, K_I0 one internal coordinate, dF/F = 2 dK/K
    cl = CuttingLevel(tissue.K_I0_Pa_sqrt_m, tissue.limiting_crack_speed_m_s, tissue.crack_exponent_m,
                      (((0.01 * tissue.K_I0_Pa_sqrt_m) ** 2, 0, 0), (0, 0, 0), (0, 0, 0)), 0.05,
                      model_axial_at_rest_N(tissue, needle))
    lvl = FrictionLevel(tissue.friction.coulomb_N_m, tissue.friction.viscous_Ns_m2, ((0, 0), (0, 0)), 0.0,
                        ((0, 0), (0, 0)), "test", cl, (3e-3, depth - 3e-3))
    v = np.array(velocities)
    q = lvl.q_N_m(v)
    dk_proj = lvl.window_lever_1_m() * float(q @ (cl.axial_N(v) * (1.01**2 - 1))) / float(q @ q)
    # the sd of the projection at sd(K_I0) = 1 %: that dk over 2.01 / 2 (linear in the coordinates)
    assert lvl.cutting_sd(v) == pytest.approx(dk_proj * 0.02 / (1.01**2 - 1), rel=1e-9)
    # with the transverse share: F_ax + T in the projection (T = 2 mean(L F_eta w') / mean(L) of the model's run)
    sd_t = lvl.cutting_sd(v, None, shares)
    assert sd_t > lvl.cutting_sd(v) and lvl.cutting_sd(v, None, [0.0, 0.0]) == lvl.cutting_sd(v)
    return dk_sim, dk_proj, sd_t / lvl.cutting_sd(v) * dk_proj


def test_cutting_error_projects_onto_k_through_the_simulator():
    """A cutting force 2 % higher in the data than in the model: the friction scale the least squares fits
    on the simulated Fx is the projected dk (K_s held: the refit's Fx alone)."""
    # a steep bevel: the transverse cutting force's share of the base's axial force (F_eta w'(l)) is small
    dk_sim, dk_proj, dk_t = _dk_through_the_simulator(70.0)
    assert dk_sim > 0.003                                      # the data's larger cutting force raises k
    assert dk_sim == pytest.approx(dk_proj, rel=0.02)
    assert dk_sim == pytest.approx(dk_t, rel=2e-3)            # with the share: to the grid (0.1 %); 0.3 % without
    # the 20 degree bevel: F_eta w'(l) = cot(alpha) w'(l) F_ax adds up to ~3 % of F_ax to the base's axial
    # force and grows with the cutting force twice over (F_eta and w'(l)); without it the projection reads low
    dk_sim, dk_proj, dk_t = _dk_through_the_simulator(20.0)
    assert dk_proj < dk_sim < 1.08 * dk_proj
    assert dk_sim == pytest.approx(dk_t, rel=2e-3)            # 4.8 % low without the share


def test_transverse_share_is_the_weighted_mean_of_the_simulated_tip_force_share():
    """``transverse_share_N``: 2 mean(L F_eta w'(l)) / mean(L) over the window, read at the first arrival."""
    depth = np.array([0.0, 0.01, 0.02, 0.02, 0.015, 0.03, 0.04])     # a retraction: its samples are skipped
    run = SimpleNamespace(depth_m=depth, cutting_transverse_N=np.full(depth.size, 0.5),
                          tip_slope_rad=np.array([0.0, 0.01, 0.02, 9.0, 9.0, 0.03, 0.04]))
    # F_eta w' = 0.5 * L (rad per m: w' = L) on the forward samples: 2 mean(0.5 L^2) / mean(L) over [a, b]
    a, b = 0.005, 0.035
    want = 2 * 0.5 * ((b**3 - a**3) / (3 * (b - a))) / ((a + b) / 2)
    assert transverse_share_N(run, (a, b)) == pytest.approx(want, rel=2e-3)        # a 401-point window grid
    assert transverse_share_N(SimpleNamespace(depth_m=depth, cutting_transverse_N=np.zeros(depth.size),
                                              tip_slope_rad=run.tip_slope_rad), (a, b)) == 0.0
    with pytest.raises(ValueError, match="Fx window"):
        transverse_share_N(run, (0.02, 0.01))
    lvl = FrictionLevel(3.5, 15.0, ((0, 0), (0, 0)), 0.0, ((0, 0), (0, 0)), "test",
                        CuttingLevel(2000.0, 0.3, 1.2, ((1e4, 0, 0), (0, 0, 0), (0, 0, 0)), 0.05, 0.2), (a, b))
    with pytest.raises(ValueError, match="transverse shares"):
        lvl.cutting_sd([0.01, 0.02], None, [0.01])
    # the share adds to F_ax in the projection: dF/F times (F_ax + T)
    f_ax = float(lvl.cutting.axial_N(0.01)[0])
    assert lvl.cutting_sd([0.01], None, [0.02]) == pytest.approx(lvl.cutting_sd([0.01]) * (f_ax + 0.02) / f_ax,
                                                                 rel=1e-12)
    src = upstream_rel_sd({"friction": lvl}, "friction", [0.01], True, [0.02])[1]
    assert "with the transverse cutting force's share" in src
    assert "without the transverse" in upstream_rel_sd({"friction": lvl}, "friction", [0.01])[1]
