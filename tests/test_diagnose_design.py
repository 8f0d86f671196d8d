"""The separating experiment of a tie (needle_id.diagnose.design).

A design must pick the condition where the two fits differ (cases with a known
answer: an effect acting only in the template, one acting only after rotations),
its noncentrality must be the held-out deviance gain's over its noise (checked
against the analytic value for a known noise covariance and by the rejection rate
of the real held-out test at the predicted number of insertions), and the repeats
formula must give the power it promises.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats

from needle_id.diagnose import CATALOGUE
from needle_id.diagnose.attribution import CandidateResult
from needle_id.diagnose.design import (_score, design_menu, noise_model, repeats_needed, separating_design)
from needle_id.diagnose.model_adapter import ExtendedModel, ModelSpec
from needle_id.diagnose.replicate import Block, heldout_test
from needle_id.identify.problem import DeflectionMeasurement, InsertionCondition
from needle_id.model import SimulationSettings
from needle_id.params import needle_preset, template_preset, tissue_preset

FREE = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")


def _spec() -> ModelSpec:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        needle = needle_preset("brachytherapy-18G")
    return ModelSpec(needle, tissue_preset("gelatin"), FREE,
                     SimulationSettings(n_modes=4, step_m=5e-4, stepping="fixed"), template_preset())


def _recorded(spec: ModelSpec, conds, seed: int = 0, noise_m: float = 2e-5, effects=(), ev=None):
    rng = np.random.default_rng(seed)
    grid = np.arange(3e-3, 0.059, 1e-3)
    model = ExtendedModel(spec, effects)
    vals = [getattr(spec.tissue, f) for f in FREE]
    out = []
    for c in conds:
        w = model.predict(vals, ev or {}, c, grid)
        # smooth per-insertion scatter (a whole curve bends) plus white tracking noise
        reps = [(grid, w * (1 + 0.03 * rng.standard_normal()) + noise_m * rng.standard_normal(grid.size))
                for _ in range(4)]
        out.append(DeflectionMeasurement.from_repeats(c, reps, 1e-3, 3e-3))
    return out


@pytest.mark.parametrize("effect, params, kind", [
    ("template_clearance", {"template_clearance_m": 3e-4}, "template"),
    ("torsion_lag", {"rotation_span_m": 0.004, "rotation_delay_m": 0.008}, "rotation"),
])
def test_the_design_picks_the_condition_where_the_fits_differ(effect, params, kind):
    spec = _spec()
    rec = (InsertionCondition("v10", 0.010, 0.06), InsertionCondition("v20", 0.020, 0.06),
           InsertionCondition("v05-rot30", 0.005, 0.06, (0.03,)), InsertionCondition("v10-tpl", 0.010, 0.06, (), True))
    values = {f: getattr(spec.tissue, f) for f in FREE}
    # the recorded insertions are made by x (the truth): their held-out gain favours x where the two differ
    meas = _recorded(spec, rec, effects=(CATALOGUE[effect],), ev=params)
    pred = {n: {m.condition.name: ExtendedModel(spec, e).predict(list(values.values()), ev, m.condition, m.depth_m)
                for m in meas} for n, e, ev in ((effect, (CATALOGUE[effect],), params), ("base", (), {}))}
    x = CandidateResult(effect, (effect,), "ok", values={**values, **params}, predictions=pred[effect])
    y = CandidateResult("base", (), "ok", values=dict(values), predictions=pred["base"])
    noise = noise_model(meas)
    menu = design_menu([m.condition for m in meas], {c.name: "calibration" for c in rec})
    assert any(c.template for c, o in menu if o == "variant") and any(c.rotation_depths_m for c, o in menu
                                                                      if o == "variant")
    assert all(c.depth_m <= 0.06 for c, _ in menu)       # never deeper than recorded
    d = separating_design(spec, {effect: CATALOGUE[effect]}, x, y, noise, menu, alpha=0.01)
    assert d.best is not None and d.message == ""
    assert len(d.scored) == len(menu)
    if kind == "template":
        assert d.best.condition.template
    else:
        assert d.best.condition.rotation_depths_m
    # where the effect cannot act, the two fits predict the same: no number of insertions separates them
    blind = [s for s in d.scored if not (s.condition.template if kind == "template" else s.condition.rotation_depths_m)]
    assert blind and all(s.max_difference_m < 1e-9 and s.repeats is None for s in blind)
    assert d.best.max_difference_m > 1e-5 and d.best.repeats >= 2
    assert d.best.noise == "repeats"
    # the recorded conditions where they differ: the recorded gain favours the truth, within its noise (sd 1) of
    # what the design expects of the truth; variants have no recorded insertions
    acting = [s for s in d.scored if s.origin != "variant" and s not in blind]
    assert acting and all(s.recorded_z is not None and s.recorded_z > 0
                          and abs(s.recorded_z - s.expected_z) < 4.0 for s in acting), acting
    assert all(s.recorded_z is None for s in d.scored if s.origin == "variant")
    txt = d.sentence()
    assert d.best.condition.label in txt and f"{d.best.repeats} insertions" in txt
    js = d.to_dict()
    assert js["best"]["repeats"] == d.best.repeats and js["best"]["label"] == d.best.condition.label


def test_repeats_needed_gives_the_power_it_promises():
    for delta in (0.05, 0.3, 1.0, 2.5):
        for alpha in (0.01, 0.05):
            n = repeats_needed(delta, alpha, 0.8)
            power = lambda k: stats.norm.sf(stats.norm.isf(alpha) - math.sqrt(k) * delta)  # noqa: E731
            assert power(n) >= 0.8 - 1e-12
            if n > 2:
                assert power(n - 1) < 0.8
    assert repeats_needed(0.0, 0.01) is None and repeats_needed(10.0, 0.01) == 2


def test_noncentrality_is_the_heldout_gain_over_its_repeat_noise():
    # a known noise covariance: two smooth shapes scattered per insertion plus white noise
    rng = np.random.default_rng(4)
    grid = np.linspace(0.0, 0.1, 60)
    f1, f2 = np.sin(np.pi * grid / 0.1), grid / 0.1
    s1, s2, sw = 4e-5, 3e-5, 2e-5
    delta = 6e-5 * (grid / 0.1) ** 2          # the two fits' difference, smooth as the scatter

    def draw(m: int) -> np.ndarray:
        return (s1 * rng.standard_normal((m, 1)) * f1 + s2 * rng.standard_normal((m, 1)) * f2
                + sw * rng.standard_normal((m, grid.size)))

    cond = InsertionCondition("c", 0.01, 0.1)
    reps = draw(2000)
    meas = DeflectionMeasurement(cond, grid, reps.mean(0), reps.std(0, ddof=1), reps.shape[0], reps)
    noise = noise_model([meas], neff_ratio={"deflection": 0.1})
    d1, white, how, top, v1_est = _score(noise, cond, {"deflection": delta}, {"deflection": grid})[0]
    v1 = s1 ** 2 * (f1 @ delta) ** 2 + s2 ** 2 * (f2 @ delta) ** 2 + sw ** 2 * (delta @ delta)
    assert how == "repeats" and top == "deflection"
    assert v1_est == pytest.approx(v1, rel=0.12)
    assert d1 == pytest.approx((delta @ delta) / (2 * math.sqrt(v1)), rel=0.06)
    # the white model, even with n_eff = n / 10, over-counts the information in a smooth difference (the
    # replicate test's reason, needle_id.diagnose.replicate): it would promise too few insertions
    assert white > 1.3 * d1
    # the real held-out test at the predicted number of insertions rejects "Y predicts no worse" about 80 % of
    # the time (a little less: it uses Student's t on its estimated variance, the design the normal law)
    n = repeats_needed(d1, 0.01)
    assert 8 <= n <= 60, n
    hits = 0
    trials = 400
    for _ in range(trials):
        e = draw(n)
        r0 = delta + e.mean(0)                    # the other fit's residual when the chosen one is the truth
        ht = heldout_test([[Block(1.0, r0, delta, e - e.mean(0))]])
        hits += ht.p < 0.01
    assert 0.68 <= hits / trials <= 0.88, hits / trials


def test_no_repeats_falls_back_on_the_white_neff_model():
    grid = np.linspace(0.0, 0.1, 40)
    cond = InsertionCondition("c", 0.01, 0.1)
    one = DeflectionMeasurement(cond, grid, np.zeros_like(grid), np.zeros_like(grid), 1, np.zeros((1, grid.size)))
    two = DeflectionMeasurement(InsertionCondition("d", 0.02, 0.1), grid, np.zeros_like(grid),
                                np.full(grid.size, 1e-4), 2, np.zeros((2, grid.size)))
    noise = noise_model([one, two], neff_ratio={"deflection": 0.25})
    delta = np.full(grid.size, 5e-5)
    d1, white, how, _, _ = _score(noise, cond, {"deflection": delta}, {"deflection": grid})[0]
    # sigma 1e-4 pooled over the repeated condition; V1 = sigma^2 |Delta|^2 / (n_eff / n)
    assert how == "white n_eff"
    assert d1 == white == pytest.approx((delta @ delta) / (2 * 1e-4 * math.sqrt(delta @ delta / 0.25)))


def _ks_pair():
    """Two fits that differ only in K_s (5 %), and recorded straight insertions at 10 and 20 mm/s (4 repeats)."""
    spec = _spec()
    rec = (InsertionCondition("v10", 0.010, 0.06), InsertionCondition("v20", 0.020, 0.06))
    meas = _recorded(spec, rec)
    values = {f: getattr(spec.tissue, f) for f in FREE}
    x = CandidateResult("base", (), "ok", values=dict(values))
    y = CandidateResult("stiffer", (), "ok", values={**values, FREE[0]: 1.05 * values[FREE[0]]})
    return spec, meas, values, x, y, noise_model(meas)


def test_a_difference_the_wrong_fit_can_refit_away_needs_the_calibration_anchor():
    # two fits that differ only in K_s (5 %): held at their values any straight condition separates them; when
    # the wrong one may refit K_s and C_s on the new insertions (linearised) with nothing holding it (a zero
    # anchor) the difference is refitted away; the calibration insertions' anchor keeps part of it
    from needle_id.diagnose.design import anchor_matrix
    from needle_id.diagnose.model_adapter import prediction_jacobian

    spec, meas, values, x, y, noise = _ks_pair()
    menu = [(c, "variant") for c in (InsertionCondition("v05", 0.005, 0.06), InsertionCondition("v50", 0.05, 0.06))]
    held = separating_design(spec, {}, x, y, noise, menu)
    assert held.best is not None and all(s.refit_noncentrality is None for s in held.scored)
    free = separating_design(spec, {}, x, y, noise, menu, anchor=np.zeros((2, 2)))
    assert free.best is None and all(s.repeats is None and s.repeats_held is not None for s in free.scored)
    jd, _ = prediction_jacobian(spec, [], values, meas)
    anchored = separating_design(spec, {}, x, y, noise, menu,
                                 anchor=anchor_matrix(noise, [(m.n_repeats, {"deflection": jd[m.condition.name]})
                                                              for m in meas]))
    assert anchored.best is not None
    for a, h in zip(sorted(anchored.scored, key=lambda s: s.condition.name),
                    sorted(held.scored, key=lambda s: s.condition.name)):
        assert a.repeats is None or a.repeats >= h.repeats        # the refit only takes difference away here


def test_extrapolated_is_a_velocity_outside_the_recorded_ones_of_its_kind():
    from needle_id.diagnose.design import is_extrapolated as extrapolated

    rec = (InsertionCondition("v10", 0.010, 0.06), InsertionCondition("v30", 0.030, 0.06),
           InsertionCondition("v05-rot30", 0.005, 0.06, (0.03,)), InsertionCondition("v20-rot30", 0.020, 0.06, (0.03,)))
    assert not extrapolated(InsertionCondition("v20", 0.020, 0.06), rec)           # inside 10-30 mm/s
    assert not extrapolated(InsertionCondition("v30", 0.030, 0.05), rec)           # at the edge
    assert extrapolated(InsertionCondition("v50", 0.050, 0.06), rec)               # beyond
    assert not extrapolated(InsertionCondition("v10-rot40", 0.010, 0.06, (0.04,)), rec)
    assert extrapolated(InsertionCondition("v50-rot40", 0.050, 0.06, (0.04,)), rec)  # rotations only at 5-20
    assert extrapolated(InsertionCondition("v10-tpl", 0.010, 0.06, (), True), rec)   # no template recorded


def test_a_condition_the_recorded_noise_backs_ranks_before_an_extrapolated_one_and_the_count_fits_both_uses():
    # two fits differing in K_s (5 %): recorded straight insertions at 10 and 20 mm/s; a variant inside that range
    # is the design whenever it separates within max_repeats, even where one outside needs fewer insertions, and
    # an extrapolated best (nothing inside on the menu) asks for a pilot; with an anchor the count is the larger of
    # the held-out and the refitted ones
    from needle_id.diagnose.design import anchor_matrix
    from needle_id.diagnose.model_adapter import prediction_jacobian

    spec, meas, values, x, y, noise = _ks_pair()
    inside, outside = InsertionCondition("v15", 0.015, 0.06), InsertionCondition("v05", 0.005, 0.06)
    both = separating_design(spec, {}, x, y, noise, [(outside, "variant"), (inside, "variant")])
    by = {s.condition.name: s for s in both.scored}
    assert by["v05"].extrapolated and not by["v15"].extrapolated
    assert by["v15"].repeats is not None and both.best.condition.name == "v15", both.scored
    assert "pilot" not in both.sentence() and "if one of the two fits is the truth" in both.sentence()
    alone = separating_design(spec, {}, x, y, noise, [(outside, "variant")])
    assert alone.best is not None and alone.best.extrapolated
    assert "extrapolated" in alone.sentence() and "pilot of 2-3 insertions" in alone.sentence()
    assert alone.to_dict()["best"]["extrapolated"] is True
    jd, _ = prediction_jacobian(spec, [], values, meas)
    anchored = separating_design(spec, {}, x, y, noise, [(outside, "variant"), (inside, "variant")],
                                 anchor=anchor_matrix(noise, [(m.n_repeats, {"deflection": jd[m.condition.name]})
                                                              for m in meas]))
    for s in anchored.scored:
        if s.repeats_refit is not None and s.repeats_held is not None:
            assert s.repeats == max(s.repeats_held, s.repeats_refit)
        else:
            assert s.repeats is None


def test_the_count_is_the_larger_of_held_and_refit_and_an_over_limit_condition_is_no_design(monkeypatch):
    # a refit that needs fewer insertions than the held-out use (it can raise delta1: pre_curvature ~ sls_springs
    # on the harness) does not lower the count; an in-envelope condition needing more than max_repeats is no
    # design, so an extrapolated one within the limit is the best (was: the over-limit one sorted first, best None)
    from needle_id.diagnose import design as dz
    from needle_id.diagnose.design import anchor_matrix
    from needle_id.diagnose.model_adapter import prediction_jacobian

    spec, meas, values, x, y, noise = _ks_pair()
    inside, outside = InsertionCondition("v15", 0.015, 0.06), InsertionCondition("v05", 0.005, 0.06)
    menu = [(outside, "variant"), (inside, "variant")]
    jd, _ = prediction_jacobian(spec, [], values, meas)
    anchor = anchor_matrix(noise, [(m.n_repeats, {"deflection": jd[m.condition.name]}) for m in meas])
    monkeypatch.setattr(dz, "_refit_repeats", lambda *a, **k: (2, 9.9))
    d = separating_design(spec, {}, x, y, noise, menu, anchor=anchor)
    for s in d.scored:
        assert s.repeats_refit == 2 and s.repeats_held is not None and s.repeats_held > 2
        assert s.repeats == s.repeats_held
    held = separating_design(spec, {}, x, y, noise, menu)
    n_in = next(s.repeats for s in held.scored if s.condition.name == "v15")
    n_out = next(s.repeats for s in held.scored if s.condition.name == "v05")
    assert n_in > n_out, (n_in, n_out)           # the extrapolated one needs fewer here
    capped = separating_design(spec, {}, x, y, noise, menu, max_repeats=n_in - 1)
    by = {s.condition.name: s for s in capped.scored}
    assert by["v15"].repeats is None and by["v05"].repeats == n_out
    assert capped.best is not None and capped.best.condition.name == "v05" and capped.best.extrapolated
