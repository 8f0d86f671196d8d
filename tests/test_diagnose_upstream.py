"""A candidate that rescales an upstream-identified value (insertion_friction) against that stage's uncertainty.

The decision rule must not call the upstream stage's own error an unmodelled effect: a fitted
friction scale within the friction stage's uncertainty is not significant, one beyond the
combined uncertainty is (docs/diagnosis.md, section 3, "Decision rule").  No simulator runs here.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from needle_id.diagnose import CATALOGUE, Effect, EffectParameter
from needle_id.diagnose.attribution import CandidateResult
from needle_id.diagnose.decision import UpstreamCheck, compare
from needle_id.diagnose.fitdir import upstream_uncertainty
from needle_id.diagnose.upstream import FrictionLevel, upstream_rel_sd
from needle_id.errors import ParameterError
from needle_id.identify.trial_friction import ONE_TRIAL_NOTE, friction_interval_sd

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
    # RMS over the velocities
    assert lvl.rel_sd([0.01, 0.03]) == pytest.approx(math.sqrt(np.mean([lvl.rel_sd(0.01) ** 2,
                                                                        lvl.rel_sd(0.03) ** 2])), rel=1e-12)


def test_fit_folder_stages_give_the_friction_uncertainty():
    stages = {"friction": dict(lugre={}, rmse_N=0.01, table=_table()),
              "cutting": dict(friction_between_trials=dict(n=21.0, rel_sd=0.03))}
    up = upstream_uncertainty(stages)
    assert isinstance(up["friction"], FrictionLevel)
    sd, src = upstream_rel_sd(up, "friction", [0.01, 0.02])
    assert 0.03 < sd < 0.04 and "cutting trials" in src
    assert upstream_uncertainty({"friction": stages["friction"], "cutting": None}) == {}
    assert upstream_uncertainty({}) == {}
    assert upstream_rel_sd({}, "friction", [0.01]) == (None, "the friction stage's uncertainty is not known")


def test_insertion_friction_declares_its_upstream_stage():
    assert CATALOGUE["insertion_friction"].upstream == "friction"
    assert not any(e.upstream for n, e in CATALOGUE.items() if n != "insertion_friction")
    two = (EffectParameter("a", "1", (0.0, 2.0), 1.0, "a"), EffectParameter("b", "1", (0.0, 2.0), 1.0, "b"))
    with pytest.raises(ParameterError, match="exactly one continuous parameter"):
        Effect("x", "test", "two scales", two, "docs", upstream="friction")
