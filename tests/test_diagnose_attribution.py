"""Attribution ("which") and "how far" on synthetic data whose effect is withheld.

The truth is simulated with half the step of the fitted model (no inverse
crime), a different K_s and C_s, three noisy repeats, and -- where a test
withholds one -- a camera scale error and a clock offset applied to the
simulated tip path.  The diagnosis is run blind on it.
"""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest

from needle_id.diagnose import CATALOGUE, Effect, EffectParameter, run_diagnosis, write_diagnosis
from needle_id.diagnose.attribution import heldout_gap
from needle_id.diagnose.model_adapter import ExtendedModel, ModelSpec
from needle_id.identify.problem import DeflectionMeasurement, InsertionCondition
from needle_id.model import SimulationSettings
from needle_id.params import needle_preset, tissue_preset

FREE = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")
CAL = (InsertionCondition("v10", 0.010, 0.06), InsertionCondition("v20", 0.020, 0.06),
       InsertionCondition("v40", 0.040, 0.06))
VAL = (InsertionCondition("v05", 0.005, 0.06), InsertionCondition("v30", 0.030, 0.06),
       InsertionCondition("v05-rot30", 0.005, 0.06, (0.03,)), InsertionCondition("v20-rot25", 0.020, 0.06, (0.025,)))


def synth(truth_effects: dict[str, dict[str, float]], seed: int = 0, noise_m: float = 5e-6):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        needle = needle_preset("brachytherapy-18G")
    tissue = tissue_preset("gelatin")
    true_tissue = dataclasses.replace(tissue, stiffness_Ks_N_m2=1.15 * tissue.stiffness_Ks_N_m2,
                                      damping_Cs_Ns_m2=0.9 * tissue.damping_Cs_Ns_m2)
    # fixed stepping: the 0.5 mm model is then within ~1 um of the finer truth numerics, well below the 5 um noise,
    # so the test isolates the withheld effects (adaptive stepping at step_m = 0.5 mm has a 15x looser tolerance)
    truth = ModelSpec(needle, true_tissue, FREE, SimulationSettings(n_modes=4, step_m=2.5e-4, stepping="fixed"))
    fitted = ModelSpec(needle, tissue, FREE, SimulationSettings(n_modes=4, step_m=5e-4, stepping="fixed"))
    eff = tuple(CATALOGUE[n] for n in truth_effects)
    ev = {k: v for d in truth_effects.values() for k, v in d.items()}
    tm = ExtendedModel(truth, eff)
    rng = np.random.default_rng(seed)
    grid = np.arange(3e-3, 0.059, 1e-3)
    meas = []
    for c in CAL + VAL:
        w = tm.predict([getattr(true_tissue, f) for f in FREE], ev, c, grid)
        meas.append(DeflectionMeasurement.from_repeats(
            c, [(grid, w + noise_m * rng.standard_normal(grid.size)) for _ in range(3)], 1e-3, 3e-3))
    roles = {c.name: "calibration" for c in CAL} | {c.name: "validation" for c in VAL}
    values = {f: getattr(tissue, f) for f in FREE}
    bounds = {f: (v / 3, v * 3) for f, v in values.items()}
    return fitted, values, bounds, meas, roles


@pytest.mark.slow
@pytest.mark.parametrize("scale, tau, seed", [(0.04, 0.01, 0), (-0.03, -0.012, 5)])
def test_withheld_camera_scale_and_clock_offset_are_attributed(tmp_path, scale, tau, seed):
    spec, values, bounds, meas, roles = synth({"camera_scale": {"camera_scale_error": scale},
                                               "clock_offset": {"clock_offset_s": tau}}, seed=seed)
    effects = [CATALOGUE[n] for n in ("camera_scale", "camera_rotation", "clock_offset", "insertion_friction",
                                      "follower_tip_force")]
    d = run_diagnosis(spec, values, bounds, meas, roles, effects, workers=2, name="withheld")
    a = d.attribution
    rank = d.to_pandas()
    assert a.singles[0].name == "camera_scale", rank
    assert a.best_single == "camera_scale"
    c = a.get("camera_scale")
    lo, hi = c.intervals["camera_scale_error"]
    assert abs(c.values["camera_scale_error"] - scale) < 0.01
    floors = {m.condition.name: (float(np.sqrt(np.mean(m.std_m**2))), m.depth_m.size)
              for m in meas if roles[m.condition.name] == "validation"}
    if heldout_gap(c, floors) > 0.5 * a.heldout_gap_m:   # much of the gap left: the clock offset must be found
        assert a.best_pair == "camera_scale+clock_offset", rank
    else:                                                # little left: a second effect may or may not be claimed
        assert a.best_pair in (None, "camera_scale+clock_offset")
    p = a.get("camera_scale+clock_offset")
    assert p is not None and p.status == "ok"
    assert abs(p.values["clock_offset_s"] - tau) < 0.005 and abs(p.values["camera_scale_error"] - scale) < 0.005
    lo, hi = p.intervals["camera_scale_error"]
    assert lo < scale < hi
    overall = d.howfar.set_index("condition").loc["overall"]
    best = overall["pair_closed_pct"] if a.best_pair else overall["single_closed_pct"]
    assert best > 70, d.howfar
    assert "camera_scale explains the gap best" in d.summary
    files = write_diagnosis(d, tmp_path / "diag")
    js = json.loads(files["json"].read_text())
    assert js["which"]["best_single"] == "camera_scale"
    htm = files["html"].read_text()
    assert "data:image/png;base64," in htm and "src='figures/" not in htm


def test_no_effect_reports_nothing_significant():
    spec, values, bounds, meas, roles = synth({}, seed=1)
    d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"], CATALOGUE["clock_offset"]],
                      workers=1, n_second=1)
    assert d.attribution.best_single is None, d.to_pandas()
    assert "Not explained by the catalogue" in d.summary
    # the held-out test carried the base's prediction error (its Jacobian on every condition) in its variance
    for n in ("camera_scale", "clock_offset"):
        assert d.attribution.stats[n]["heldout_reference_variance"] > 0, d.attribution.stats[n]


def test_prediction_jacobian_matches_central_differences():
    # the forward differences of the reference's predictions (K_s, C_s in log, an effect parameter in units of
    # its typical value) against central differences at a 4x smaller step: the same sensitivities
    from needle_id.diagnose.model_adapter import prediction_jacobian

    spec, values, bounds, meas, roles = synth({}, seed=2)
    eff = [CATALOGUE["clock_offset"]]
    vals = {**values, "clock_offset_s": 0.004}
    ms = [m for m in meas if m.condition.name in ("v10", "v05-rot30")]
    jd, js = prediction_jacobian(spec, eff, vals, ms)
    assert js == {}
    model = ExtendedModel(spec, eff)
    p_ = eff[0].parameters[0]
    for m in ms:
        j = jd[m.condition.name]
        assert j.shape == (m.depth_m.size, 3)
        for i in range(3):
            h = 2.5e-4
            col = []
            for sgn in (1, -1):
                v = dict(vals)
                if i < 2:
                    v[FREE[i]] = vals[FREE[i]] * np.exp(sgn * h)
                else:
                    v[p_.name] = vals[p_.name] + sgn * h * p_.typical
                col.append(model.predict([v[f] for f in FREE], v, m.condition, m.depth_m))
            c = (col[0] - col[1]) / (2 * h)
            assert np.max(np.abs(j[:, i] - c)) < 0.05 * np.max(np.abs(c)) + 1e-9, (m.condition.name, i)


def _boom(values, velocity, curve):
    raise RuntimeError("synthetic failure")


def test_failing_candidate_and_missing_holdout_are_reported_others_still_run():
    spec, values, bounds, meas, roles = synth({}, seed=2)
    bad = Effect("broken", "test", "raises", (EffectParameter("x", "1", (-1.0, 1.0), 0.0, "x"),), "docs/diagnosis.md#x",
                 observe=_boom)
    d = run_diagnosis(spec, values, bounds, meas[:4], {**{m.condition.name: roles[m.condition.name] for m in meas[:4]}},
                      [bad, CATALOGUE["camera_scale"]], workers=1, n_second=0)
    names = {c.name: c.status for c in d.attribution.singles}
    assert names == {"broken": "failed", "camera_scale": "ok"}
    assert any("candidate 'broken' failed: RuntimeError: synthetic failure" in m for m in d.messages)
    # every condition calibrates: attribution is skipped with a clear message, localisation still there
    d2 = run_diagnosis(spec, values, bounds, meas, {m.condition.name: "calibration" for m in meas},
                       [CATALOGUE["camera_scale"]], workers=1)
    assert d2.attribution is None and d2.howfar is None
    assert "no held-out insertions" in d2.summary and len(d2.gaps) == len(meas)


def _wiggle_observe(values, velocity_m_s, curve):
    # a measurement effect whose misfit has many local minima away from its null (a = 0: the identity)
    a = float(values["wiggle"])
    return curve[0], curve[1] + 1e-4 * np.sin(a * curve[0] / 1e-3)


def test_flat_null_candidate_is_refitted_from_a_start_off_the_base_optimum():
    """Deflection-only scoring, start off the optimum (the tissue preset; truth K_s x1.15, C_s x0.9).

    refit only *evaluates* a candidate whose null is flat (it is the base model there) and refits it from
    its second start; the better of the two is kept.  That is right only when the start is the base optimum:
    before attribute always refitted the base first, a candidate whose second start fits worse came back
    with the unrefitted start, worse than the (refitted) base model it nests.
    """
    from needle_id.diagnose.attribution import attribute

    spec, values, bounds, meas, roles = synth({}, seed=3)
    wiggle = Effect("wiggle", "test", "w + 0.1 mm sin(a d / 1 mm)",
                    (EffectParameter("wiggle", "1", (0.0, 60.0), 0.0, "frequency", 1.0, second_start=50.0),),
                    "", observe=_wiggle_observe)
    a = attribute(spec, [wiggle], meas, roles, values, bounds, workers=1)
    c = a.get("wiggle")
    assert c.status == "ok"
    assert c.values["stiffness_Ks_N_m2"] != values["stiffness_Ks_N_m2"]
    assert c.rss_m2 <= a.base.rss_m2 * (1 + 1e-9), (c.rss_m2, a.base.rss_m2, c.values)


def test_candidates_on_a_dask_executor_give_the_in_process_answer():
    """`needle-id diagnose` sends the candidate fits to a Dask cluster (``Client.get_executor``)."""
    distributed = pytest.importorskip("distributed")
    from needle_id.diagnose.attribution import attribute

    spec, values, bounds, meas, roles = synth({"camera_scale": {"camera_scale_error": 0.04}}, seed=2)
    effects = [CATALOGUE["camera_scale"], CATALOGUE["clock_offset"]]
    ref = attribute(spec, effects, meas, roles, values, bounds, workers=1, n_second=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                      dashboard_address=None) as lc, distributed.Client(lc) as client:
            a = attribute(spec, effects, meas, roles, values, bounds, workers=client.get_executor(pure=False),
                          n_second=0)
    assert [c.name for c in a.singles] == [c.name for c in ref.singles]
    assert a.best_single == ref.best_single == "camera_scale"
    for c, r in zip(a.singles, ref.singles):
        assert c.values == pytest.approx(r.values, rel=1e-12)


def test_candidates_the_data_cannot_tell_apart_are_reported_as_a_tie(tmp_path, monkeypatch):
    # two names for the same effect: both explain the withheld camera scale, fit and predict identically, so the
    # tie-break on calibration BIC is a coin flip; the answer must name both ("the data cannot tell them apart")
    spec, values, bounds, meas, roles = synth({"camera_scale": {"camera_scale_error": 0.04}}, seed=3)
    twin = dataclasses.replace(CATALOGUE["camera_scale"], name="camera_scale_twin")
    # every simulator run of the diagnosis counted at the simulator itself (in process: workers=1)
    from needle_id.identify.problem import TissueModel

    runs = [0]
    run0 = TissueModel.run

    def counting_run(self, *args, **kw):
        runs[0] += 1
        return run0(self, *args, **kw)

    monkeypatch.setattr(TissueModel, "run", counting_run)
    d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"], twin], workers=1, n_second=0)
    monkeypatch.setattr(TissueModel, "run", run0)
    a = d.attribution
    # the reported total is every simulation: the refits, the reference Jacobians (the base's, the tied
    # candidate's in the apart test, the best single's) and the separating design (the Jacobians were left out)
    assert a.jacobian_calls > 0 and d.n_calls == runs[0], (d.n_calls, runs[0], a.jacobian_calls)
    assert d.n_calls - a.n_calls == len(meas)           # the localisation: the fitted base once per condition
    assert {a.best_single, *a.tied} == {"camera_scale", "camera_scale_twin"}, d.to_pandas()
    other = a.tied[0]
    # identical predictions: no difference to test (None), else not significant
    assert a.stats[other]["apart_from"] == a.best_single
    assert a.stats[other]["apart_p"] is None or a.stats[other]["apart_p"] >= 0.01
    assert "cannot tell it apart from" in d.summary
    assert any("the data cannot tell" in m for m in d.messages)
    # the separating experiment of the tie: the twins predict the same everywhere, so no condition of the menu
    # (recorded ones, velocities, rotation depths) separates them; the report, the summary and the json say so
    assert len(a.designs) == 1 and (a.designs[0].chosen, a.designs[0].other) == (a.best_single, other)
    assert a.designs[0].best is None and len(a.designs[0].scored) >= len(meas)
    assert all(x.max_difference_m == 0.0 for x in a.designs[0].scored)
    assert any("no condition of the menu" in m for m in d.messages)
    assert f"no condition of the menu tells {other} from it" in d.summary
    js = json.loads(json.dumps(d.to_dict(), default=float))
    sd = js["which"]["separating_designs"]
    assert len(sd) == 1 and sd[0]["other"] == other and sd[0]["best"] is None and sd[0]["scored"]
    files = write_diagnosis(d, tmp_path / "diag")
    md = files["md"].read_text()
    assert "## Separating experiment for the tie" in md and "no condition of the menu" in md
    assert json.loads(files["json"].read_text())["which"]["separating_designs"][0]["other"] == other
    # a clear winner is not tied: the clock offset does not explain a pure scale error as well, and there is no
    # separating experiment to suggest
    d2 = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"], CATALOGUE["clock_offset"]],
                       workers=1, n_second=0)
    assert d2.attribution.best_single == "camera_scale" and d2.attribution.tied == (), d2.to_pandas()
    assert d2.attribution.designs == () and d2.to_dict()["which"]["separating_designs"] == []
    assert not any("to tell" in m or "no condition of the menu" in m for m in d2.messages)



def _design_stage(monkeypatch):
    """A two-condition stage for ``_tie_designs`` with its noise model and menu stubbed: (spec, measurements,
    roles, candidates ``chosen``, ``bad``, ``good``)."""
    from types import SimpleNamespace

    from needle_id.diagnose import attribution as att
    from needle_id.diagnose.attribution import CandidateResult

    spec = ModelSpec(None, None, FREE, SimulationSettings())
    meas = [SimpleNamespace(condition=SimpleNamespace(name=n), depth_m=np.arange(3.0), n_repeats=3)
            for n in ("c1", "h1")]
    roles = {"c1": "calibration", "h1": "validation"}
    cands = {n: CandidateResult(n, (n,), "ok") for n in ("chosen", "bad", "good")}
    monkeypatch.setattr(att, "noise_model", lambda *a, **k: "noise")
    monkeypatch.setattr(att, "design_menu", lambda *a, **k: [("menu", "recorded")])
    return spec, meas, roles, cands

def test_tie_design_reports_numerical_failures_and_lets_programming_errors_through(monkeypatch):
    """``_tie_designs``: a failure a design can really meet (a singular noise projection, a simulation's
    ValueError, a floating-point error) leaves the tie standing with a message naming the pair (the other tied
    candidate still gets its design); a programming error (TypeError, AttributeError, KeyError) propagates."""
    from types import SimpleNamespace

    from needle_id.diagnose import attribution as att
    from needle_id.errors import ProfileError

    spec, meas, roles, cands = _design_stage(monkeypatch)

    def run(fail: BaseException) -> list[str]:
        def design(spec_, by_name, chosen, c, *a, **k):
            if c.name == "bad":
                raise fail
            return SimpleNamespace(sentence=lambda: f"design for {c.name}")

        monkeypatch.setattr(att, "separating_design", design)
        msgs: list[str] = []
        out = att._tie_designs(spec, {}, cands["chosen"], cands["chosen"], [cands["bad"], cands["good"]], meas,
                               roles, (), {}, 1.0, {}, 0.01, msgs)
        assert len(out) == 1 and msgs[-1] == "design for good", msgs
        return msgs

    for exc in (np.linalg.LinAlgError("singular noise projection"), ProfileError("the profile never moves"),
                FloatingPointError("overflow in the power"), ValueError("no repeats")):
        msgs = run(exc)
        assert msgs[0] == f"no separating experiment for 'chosen' ~ 'bad': {type(exc).__name__}: {exc}", msgs
    for exc in (TypeError("unsupported operand"), AttributeError("no attribute 'sigma'"), KeyError("deflection")):
        with pytest.raises(type(exc)):
            run(exc)
    # the noise model or the menu failing: no design for the tie, and the message says which step failed
    monkeypatch.setattr(att, "noise_model", lambda *a, **k: (_ for _ in ()).throw(ValueError("no repeat spread")))
    msgs = []
    assert att._tie_designs(spec, {}, cands["chosen"], cands["chosen"], [cands["good"]], meas, roles, (), {}, 1.0,
                            {}, 0.01, msgs) == []
    assert msgs == ["no separating experiment for the tie: its noise model or menu failed: ValueError: "
                    "no repeat spread"], msgs
    monkeypatch.setattr(att, "noise_model", lambda *a, **k: (_ for _ in ()).throw(KeyError("Fx_N")))
    with pytest.raises(KeyError):
        att._tie_designs(spec, {}, cands["chosen"], cands["chosen"], [cands["good"]], meas, roles, (), {}, 1.0, {},
                         0.01, [])


@pytest.mark.parametrize("p_one_sided, tied", [(0.004, False), (0.006, True)])
def test_tie_test_p_is_doubled_for_the_selection_on_the_default_path(monkeypatch, p_one_sided, tied):
    """The chosen candidate is the better of the pair by the same data (the pairwise tests' smaller one-sided
    p, their exact tie by the BIC), so the tie test's one-sided p is doubled (``min(1, 2 p)``) on every path,
    here the default one (the other's Jacobian available): a
    one-sided 0.004 is 0.008 (told apart at 1 %), 0.006 is 0.012 (a tie).  The Fisher combination of the two
    halves is replaced by a constant so that only the selection step is tested; the decision rule's own
    combination (``decision.compare``) is not touched."""
    from needle_id.diagnose import attribution as att

    spec, values, bounds, meas, roles = synth({"camera_scale": {"camera_scale_error": 0.04}}, seed=3)
    twin = dataclasses.replace(CATALOGUE["camera_scale"], name="camera_scale_twin")
    seen: list[tuple[float | None, ...]] = []

    def fixed(*ps):
        # the first ordering tested gets the p under test, the reverse one no evidence (0.5)
        seen.append(ps)
        return p_one_sided if len(seen) == 1 else 0.5

    monkeypatch.setattr(att, "combined_p", fixed)
    d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"], twin], workers=1, n_second=0)
    a = d.attribution
    other = next(n for n in ("camera_scale", "camera_scale_twin") if n != a.best_single)
    # one one-sided test per ordering of the pair (the choice among held-out-equivalent candidates is made by
    # them: the one with the smaller p); was one, chosen (by the BIC) against the other
    assert len(seen) == 2
    assert a.stats[other]["apart_p_reverse"] == pytest.approx(1.0)
    assert a.stats[other]["apart_p"] == pytest.approx(2 * p_one_sided)
    assert (other in a.tied) is tied, (a.tied, a.stats[other]["apart_p"])
    # the other's Jacobian was there (the default path): no fallback message
    assert not any("take its prediction as exact" in m for m in d.messages)


def _bic_against_test(monkeypatch, bic_pick: str, p_by_order: dict[tuple[str, str], float]):
    """Stubs for ``attribute``: ``bic_pick``'s delta-BIC 5 lower than the decision rule's, and the tie test's
    Fisher combination replaced by ``p_by_order[(x, y)]`` for the pair ``_apart_p(x, y)`` tests (the last
    ``candidate_blocks`` of ``_apart_p`` is its held-out half, ``x`` against ``y``).  Returns the ordered pairs
    tested."""
    from needle_id.diagnose import attribution as att

    compare0, blocks0 = att.compare, att.candidate_blocks
    last: list[tuple[str, str]] = []
    tested: list[tuple[str, str]] = []

    def compare(c, *a, **k):
        st = compare0(c, *a, **k)
        if c.name == bic_pick:
            st["delta_bic"] -= 5.0
        return st

    def blocks(c, ref, *a, **k):
        last[:] = [(c.name, ref.name)]
        return blocks0(c, ref, *a, **k)

    def fixed(*ps):
        tested.append(last[0])
        return p_by_order[last[0]]

    monkeypatch.setattr(att, "compare", compare)
    monkeypatch.setattr(att, "candidate_blocks", blocks)
    monkeypatch.setattr(att, "combined_p", fixed)
    return tested


def test_choice_among_held_out_equivalent_candidates_follows_the_pairwise_test_not_the_bic(monkeypatch):
    """Two held-out-equivalent candidates where the BIC takes one and the pairwise tests the other: the
    chosen one is the test's (the one-sided p that it fits and predicts better, 0.001, against 0.3 the other
    way), told apart at 1 % (doubled 0.002), and the message says the BIC would have taken the other.  (Before,
    the BIC's pick was chosen and its doubled p 0.6 made a tie.)  Each candidate's Jacobian once."""
    spec, values, bounds, meas, roles = synth({"camera_scale": {"camera_scale_error": 0.04}}, seed=3)
    twin = dataclasses.replace(CATALOGUE["camera_scale"], name="camera_scale_twin")
    tested = _bic_against_test(monkeypatch, "camera_scale_twin", {("camera_scale", "camera_scale_twin"): 0.001,
                                                                  ("camera_scale_twin", "camera_scale"): 0.3})
    from needle_id.diagnose import attribution as att

    jac = []
    wj0 = att.prediction_jacobian

    def counted(spec_, effs, *a, **k):
        jac.append(tuple(e.name for e in effs))
        return wj0(spec_, effs, *a, **k)

    monkeypatch.setattr(att, "prediction_jacobian", counted)
    d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"], twin], workers=1, n_second=0)
    a = d.attribution
    assert a.stats["camera_scale_twin"]["delta_bic"] < a.stats["camera_scale"]["delta_bic"]     # the BIC's pick
    assert a.best_single == "camera_scale" and a.tied == (), (a.best_single, a.tied, d.messages)
    assert sorted(tested) == [("camera_scale", "camera_scale_twin"), ("camera_scale_twin", "camera_scale")]
    assert a.stats["camera_scale_twin"]["apart_from"] == "camera_scale"
    assert a.stats["camera_scale_twin"]["apart_p"] == pytest.approx(0.002)
    assert a.stats["camera_scale_twin"]["apart_p_reverse"] == pytest.approx(0.6)
    why = [m for m in d.messages if "pairwise tests put best" in m]
    assert len(why) == 1 and "at most 0.001" in why[0] and "BIC on the calibration insertions would take " \
        "'camera_scale_twin'" in why[0], d.messages
    # the Jacobians: the base's, then each of the pair's once (the best single's reused for the second step)
    assert sorted(jac) == [(), ("camera_scale",), ("camera_scale_twin",)], jac


def test_a_single_held_out_equivalent_candidate_is_chosen_without_a_pairwise_test(monkeypatch):
    """One candidate in ``near`` (a clear winner): no pairwise test runs, no tie, no message about the choice;
    the best single is the first-ranked as before."""
    spec, values, bounds, meas, roles = synth({"camera_scale": {"camera_scale_error": 0.04}}, seed=3)
    tested = _bic_against_test(monkeypatch, "clock_offset", {})
    d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"], CATALOGUE["clock_offset"]],
                      workers=1, n_second=0)
    a = d.attribution
    assert tested == [] and a.best_single == "camera_scale" and a.tied == (), (tested, a.best_single, a.tied)
    assert a.singles[0].name == "camera_scale"
    assert not any("apart_p" in st for st in a.stats.values())
    assert not any("about equally" in m or "pairwise tests" in m for m in d.messages), d.messages


def test_tie_designs_count_the_simulations_of_a_failed_design(monkeypatch):
    """``_tie_designs`` adds every design's simulations to its ``calls`` accumulator, those of a design that
    failed half-way too (they share the candidates' models)."""
    from types import SimpleNamespace

    from needle_id.diagnose import attribution as att

    spec, meas, roles, cands = _design_stage(monkeypatch)

    levels: list[float] = []

    def design(spec_, by_name, chosen, c, *a, models=None, **k):
        levels.append(k["alpha"])
        for n in (chosen.name, c.name):
            models.setdefault(n, SimpleNamespace(n_calls=0)).n_calls += 5    # 5 simulations per fit and design
        if c.name == "bad":
            raise ValueError("the menu condition failed to simulate")
        return SimpleNamespace(sentence=lambda: f"design for {c.name}")

    monkeypatch.setattr(att, "separating_design", design)
    calls, msgs = [0], []
    out = att._tie_designs(spec, {}, cands["chosen"], cands["chosen"], [cands["bad"], cands["good"]], meas, roles,
                           (), {}, 1.0, {}, 0.01, msgs, calls)
    assert len(out) == 1 and calls[0] == 20, (calls, msgs)
    # the tie test doubles its one-sided p: at 1 % it tells a pair apart at a one-sided 0.5 %, the designs' level
    assert levels == [pytest.approx(0.005)] * 2, levels


def test_a_failed_reference_jacobian_falls_back_with_a_message_and_a_programming_error_propagates(monkeypatch):
    """``with_jacobian``: a Jacobian that fails the way a simulation can (needle-id's ProfileError, a ValueError,
    a floating-point error) leaves the held-out tests taking the reference's prediction as exact, and the
    diagnosis says so; a programming error (TypeError) is not swallowed into that message."""
    from needle_id.diagnose import attribution as att
    from needle_id.errors import ProfileError

    spec, values, bounds, meas, roles = synth({"camera_scale": {"camera_scale_error": 0.04}}, seed=3)

    def failing(exc: BaseException):
        def jac(*a, **k):
            raise exc
        return jac

    for exc in (ProfileError("the profile never moves"), FloatingPointError("overflow")):
        monkeypatch.setattr(att, "prediction_jacobian", failing(exc))
        d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"]], workers=1, n_second=0)
        msg = [m for m in d.messages if "take its prediction as exact" in m]
        assert msg and f"its Jacobian failed ({type(exc).__name__}: {exc})" in msg[0], d.messages
        assert not d.attribution.base.jacobian
    monkeypatch.setattr(att, "prediction_jacobian", failing(TypeError("unsupported operand")))
    with pytest.raises(TypeError, match="unsupported operand"):
        att.attribute(spec, [CATALOGUE["camera_scale"]], meas, roles, values, bounds, workers=1, n_second=0)
    # the report's own guard (needle_id.diagnose.api) then names it as the attribution's failure
    d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"]], workers=1, n_second=0)
    assert "Attribution failed: TypeError: unsupported operand" in d.messages, d.messages
    assert d.attribution is None and not any("take its prediction as exact" in m for m in d.messages)


def test_both_orderings_told_apart_is_a_contradiction_kept_tied(monkeypatch):
    """When the one-sided tests of both orderings say "told apart" (0.004 each, 0.008 doubled, below 1 %), the
    two halves (or the pairs with a third candidate) point opposite ways: no pick is backed, so the pair is
    kept tied and a message says why (on the old code: told apart, the BIC's pick reported alone)."""
    from needle_id.diagnose import attribution as att

    spec, values, bounds, meas, roles = synth({"camera_scale": {"camera_scale_error": 0.04}}, seed=3)
    twin = dataclasses.replace(CATALOGUE["camera_scale"], name="camera_scale_twin")
    monkeypatch.setattr(att, "combined_p", lambda *ps: 0.004)
    d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"], twin], workers=1, n_second=0)
    a = d.attribution
    other = next(n for n in ("camera_scale", "camera_scale_twin") if n != a.best_single)
    assert a.stats[other]["apart_p"] == pytest.approx(0.008) and a.stats[other]["apart_p_reverse"] == pytest.approx(0.008)
    assert a.tied == (other,)
    assert any("contradict each other" in m for m in d.messages), d.messages
