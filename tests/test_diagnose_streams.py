"""Joint scoring over streams: the depth stream and the base forces beside the tip deflection.

The truth is simulated with half the step of the fitted model and another K_s, C_s,
three noisy repeats per condition.  The withheld effects are chosen so that the tip
deflection alone cannot attribute them (its noise is large against what they do to
it), while another stream can: a camera scale error in the depth stream (camera tip
depth against the robot's depth), a changed insertion friction in the base force Fx.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from needle_id.diagnose import CATALOGUE, run_diagnosis, write_diagnosis
from needle_id.diagnose.evidence import FORCE_STREAMS, StreamSeries
from needle_id.diagnose.model_adapter import ExtendedModel, ModelSpec
from needle_id.errors import ParameterError
from needle_id.identify.problem import DeflectionMeasurement, InsertionCondition
from needle_id.model import SimulationSettings
from needle_id.params import needle_preset, tissue_preset

FREE = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")
CAL = (InsertionCondition("v10", 0.010, 0.05), InsertionCondition("v30", 0.030, 0.05))
VAL = (InsertionCondition("v05", 0.005, 0.05), InsertionCondition("v20", 0.020, 0.05))
NOISE = {"deflection": 2e-4, "depth_error_m": 2e-5, "Fx_N": 5e-3, "Fy_N": 5e-3, "Mz_Nm": 5e-5}


def _needle():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return needle_preset("brachytherapy-18G")


def synth(truth_effects: dict[str, dict[str, float]], seed: int = 0):
    needle, tissue = _needle(), tissue_preset("gelatin")
    true_tissue = dataclasses.replace(tissue, stiffness_Ks_N_m2=1.1 * tissue.stiffness_Ks_N_m2)
    truth = ModelSpec(needle, true_tissue, FREE, SimulationSettings(n_modes=3, step_m=2.5e-4, stepping="fixed"))
    fitted = ModelSpec(needle, tissue, FREE, SimulationSettings(n_modes=3, step_m=5e-4, stepping="fixed"))
    eff = tuple(CATALOGUE[n] for n in truth_effects)
    ev = {k: v for d in truth_effects.values() for k, v in d.items()}
    tm = ExtendedModel(truth, eff)
    vals = [getattr(true_tissue, f) for f in FREE]
    rng = np.random.default_rng(seed)
    grid = np.arange(3e-3, 0.049, 1e-3)
    meas, streams = [], []
    for c in CAL + VAL:
        w = tm.predict(vals, ev, c, grid)
        meas.append(DeflectionMeasurement.from_repeats(
            c, [(grid, w + NOISE["deflection"] * rng.standard_normal(grid.size)) for _ in range(3)], 1e-3, 3e-3))
        for s in ("depth_error_m", *FORCE_STREAMS):
            v = tm.predict_stream(vals, ev, c, s, grid)
            streams.append(StreamSeries.from_repeats(
                s, c, [(grid, v + NOISE[s] * rng.standard_normal(grid.size)) for _ in range(3)], grid))
    roles = {c.name: "calibration" for c in CAL} | {c.name: "validation" for c in VAL}
    values = {f: getattr(tissue, f) for f in FREE}
    bounds = {f: (v / 3, v * 3) for f, v in values.items()}
    return fitted, values, bounds, meas, roles, streams


def test_depth_stream_of_the_measurement_effects_has_its_analytic_form():
    spec = ModelSpec(_needle(), tissue_preset("gelatin"), FREE, SimulationSettings(n_modes=2, step_m=1e-3,
                                                                                   stepping="fixed"))
    c = InsertionCondition("v20", 0.02, 0.03)
    vals = [spec.tissue.stiffness_Ks_N_m2, spec.tissue.damping_Cs_Ns_m2]
    g = np.arange(3e-3, 0.029, 1e-3)
    base = ExtendedModel(spec)
    assert np.all(base.predict_stream(vals, {}, c, "depth_error_m", g) == 0.0)      # the base: camera = robot
    res = base.simulate(vals, {}, c)
    assert np.allclose(base.predict_stream(vals, {}, c, "Fx_N", g), np.interp(g, res.depth_m, res.Fx_N))
    sc = ExtendedModel(spec, (CATALOGUE["camera_scale"],))
    # tracked depth (1 + s) d against the robot's d, placed at the tracker's depth: s / (1 + s) * depth
    assert np.allclose(sc.predict_stream(vals, {"camera_scale_error": 0.05}, c, "depth_error_m", g),
                       0.05 / 1.05 * g, atol=1e-9)
    ck = ExtendedModel(spec, (CATALOGUE["clock_offset"],))
    assert np.allclose(ck.predict_stream(vals, {"clock_offset_s": 0.1}, c, "depth_error_m", g), -0.02 * 0.1)
    # the force sensor does not see the camera
    assert np.allclose(sc.predict_stream(vals, {"camera_scale_error": 0.05}, c, "Fy_N", g),
                       base.predict_stream(vals, {}, c, "Fy_N", g))
    with pytest.raises(ParameterError, match="unknown stream"):
        StreamSeries("Fz_N", c, g, g, g, 1)


@pytest.fixture(scope="module")
def runs():
    effects = [CATALOGUE[n] for n in ("camera_scale", "clock_offset", "insertion_friction")]
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, truth in (("none", {}), ("scale", {"camera_scale": {"camera_scale_error": 0.03}}),
                            ("friction", {"insertion_friction": {"friction_scale": 2.0}})):
            spec, values, bounds, meas, roles, streams = synth(truth, seed=len(out))
            out[name] = {k: run_diagnosis(spec, values, bounds, meas, roles, effects, workers=1, n_second=0,
                                          streams=s).attribution
                         for k, s in (("joint", streams), ("deflection", ()))}
    return out


@pytest.mark.slow
def test_an_effect_seen_only_in_another_stream_is_attributed_jointly(runs):
    for name, effect in (("scale", "camera_scale"), ("friction", "insertion_friction")):
        j, d = runs[name]["joint"], runs[name]["deflection"]
        assert d.best_single is None, (name, d.stats)                  # the deflection alone cannot tell
        assert j.best_single == effect, (name, j.stats)
        assert j.singles[0].name == effect
        assert j.stats[effect]["gap_closed"] > 0.7, j.stats[effect]
        assert set(j.streams) == {"depth_error_m", *FORCE_STREAMS}
    v = runs["scale"]["joint"].get("camera_scale").values["camera_scale_error"]
    assert abs(v - 0.03) < 0.002
    v = runs["friction"]["joint"].get("insertion_friction").values["friction_scale"]
    assert abs(v - 2.0) < 0.1


@pytest.mark.slow
def test_no_effect_claims_nothing_on_the_joint_score(runs):
    j = runs["none"]["joint"]
    assert j.best_single is None, j.stats
    assert max(j.stream_gaps.values()) < 1.0, j.stream_gaps


@pytest.mark.slow
def test_joint_diagnosis_writes_its_streams_to_the_report(runs, tmp_path):
    import json

    spec, values, bounds, meas, roles, streams = synth({"camera_scale": {"camera_scale_error": 0.03}}, seed=1)
    d = run_diagnosis(spec, values, bounds, meas, roles, [CATALOGUE["camera_scale"]], workers=1, n_second=0,
                      streams=streams)
    js = json.loads(write_diagnosis(d, tmp_path / "diag")["json"].read_text())
    assert js["which"]["best_single"] == "camera_scale"
    assert set(js["which"]["streams"]) == {"depth_error_m", *FORCE_STREAMS}
    assert js["which"]["stream_gaps_noise_units"]["depth_error_m"] > 1.0


def test_sls_refit_leaves_its_flat_null_through_the_second_start():
    """At relaxing fraction 0 the SLS relaxation time has no gradient: a refit started only
    at the null stays there; the second start (docs/diagnosis.md) finds the withheld SLS
    springs (tau 1 s, 30 % of K_s) from the base torque and force streams."""
    import dataclasses as dc

    from needle_id.diagnose.model_adapter import refit

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        spec, values, bounds, meas, roles, streams = synth({"sls_springs": {"sls_tau_s": 1.0, "sls_ratio": 0.3}},
                                                           seed=3)
        cal = [m for m in meas if roles[m.condition.name] == "calibration"]
        cs = [s for s in streams if roles[s.condition.name] == "calibration"]
        w = {k: NOISE["deflection"] / v for k, v in NOISE.items() if k != "deflection"}
        e = CATALOGUE["sls_springs"]
        assert all(p.second_start is not None for p in e.parameters)
        null_only = dc.replace(e, parameters=tuple(dc.replace(p, second_start=None) for p in e.parameters))
        j0, _ = refit(spec, [null_only], cal, values, bounds, streams=cs, weights=w)
        j2, _ = refit(spec, [e], cal, values, bounds, streams=cs, weights=w)
    # both leave the null: the second start, or (without one) the restart one typical step inside the bounds
    # both parameters start on (sixth session); the null alone fits the torque far worse
    j00, _ = refit(spec, [null_only], cal, values, bounds, streams=cs, weights=w, max_nfev=1)
    for j in (j0, j2):
        assert j.stream_rss["Mz_Nm"] < 0.7 * j00.stream_rss["Mz_Nm"]
        assert abs(j.values["sls_tau_s"] - 1.0) < 0.3 and abs(j.values["sls_ratio"] - 0.3) < 0.08, j.values


def test_a_refit_started_on_its_null_bound_also_starts_inside(monkeypatch):
    """The trust-region-reflective method cannot leave a bound it starts on when the gradient
    points out of the box there (strain stiffening at b = 0, its lower bound): the refit also
    starts one typical step inside. Here the solver is made to stay wherever it starts on the
    bound (the worst case), and the withheld stiffening is still found from the inside start."""
    from needle_id.diagnose import model_adapter
    from needle_id.diagnose.model_adapter import refit

    real = model_adapter.least_squares
    starts = []

    def stuck_on_bounds(fun, x0, bounds, **kw):
        x0 = np.asarray(x0, float)
        starts.append(x0.copy())
        lo = np.asarray(bounds[0], float)
        if abs(x0[-1] - lo[-1]) < 1e-12:      # the effect parameter on its bound: the solver does not move it
            def fun_k(z):
                return fun(np.concatenate([z, x0[-1:]]))
            r = real(fun_k, x0[:-1], bounds=(bounds[0][:-1], bounds[1][:-1]), **kw)
            # strictly feasible and creeping off the bound, as the real solver does (5e-5 of a typical step
            # in the harness's strain-stiffening case)
            r.x = np.concatenate([r.x, x0[-1:] + 5e-5])
            return r
        return real(fun, x0, bounds=bounds, **kw)

    monkeypatch.setattr(model_adapter, "least_squares", stuck_on_bounds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        spec, values, bounds, meas, roles, _ = synth({"strain_stiffening": {"stiffening_1_m2": 3e5}}, seed=2)
        cal = [m for m in meas if roles[m.condition.name] == "calibration"]
        e = CATALOGUE["strain_stiffening"]
        assert e.parameters[0].null == e.parameters[0].bounds[0] and e.parameters[0].second_start is None
        fit, _ = refit(spec, [e], cal, values, bounds)
    assert len(starts) >= 2 and starts[-1][-1] > 0.5          # a second start, inside the bound
    # off the bound (this weak synthetic stiffening, 1 % of the deflection, is not pinned down: only that
    # the refit can leave its null is checked; the harness's strain_stiffening case checks the recovery)
    assert fit.values["stiffening_1_m2"] > 0, fit.values


def test_at_bounds_is_measured_in_the_parameters_typical_step_too(monkeypatch):
    """A parameter is "at a bound" within 1 % of its range *and* of its typical step: strain
    stiffening (range 0-1e6 /m^2, typical 1e4) ending at 7.5e3 is an effect, not its null (1 % of
    the range alone, 1e4, flagged it, as a 0.75 s SLS relaxation time was flagged in its 0-100 s
    range); at 50 /m^2 it is at the bound, and 7.5e3 below the upper (non-null) bound too."""
    from needle_id.diagnose import model_adapter
    from needle_id.diagnose.model_adapter import refit

    real = model_adapter.least_squares
    e = CATALOGUE["strain_stiffening"]
    typ = e.parameters[0].typical
    flagged = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        spec, values, bounds, meas, roles, _ = synth({}, seed=4)
        cal = [m for m in meas if roles[m.condition.name] == "calibration"][:2]
        for b in (7.5e3, 50.0, 1e6 - 7.5e3):
            def ends_at(fun, x0, bounds, b=b, **kw):
                r = real(fun, x0, bounds=bounds, **{**kw, "max_nfev": 1})
                r.x = np.concatenate([np.asarray(x0, float)[:-1], [b / typ]])
                r.fun = fun(r.x)
                r.cost = 0.5 * float(r.fun @ r.fun)
                return r

            monkeypatch.setattr(model_adapter, "least_squares", ends_at)
            fit, _ = refit(spec, [e], cal, values, bounds)
            assert fit.values["stiffening_1_m2"] == pytest.approx(b)
            flagged[b] = "stiffening_1_m2" in fit.at_bounds
    # the upper bound is not the null: held there within 1 % of the range (it disqualifies), as before
    assert flagged == {7.5e3: False, 50.0: True, 1e6 - 7.5e3: True}


def test_the_friction_checks_upstream_sd_carries_the_transverse_share_of_the_base_fx():
    """With Fx scored, insertion_friction's upstream check takes the cutting law's part with the transverse
    cutting force's share of each calibration insertion's Fx, from the base's own simulation at its fit
    (``upstream.transverse_share_N``), and the simulator-call total counts whatever that took."""
    from needle_id.diagnose.attribution import attribute
    from needle_id.diagnose.upstream import (CuttingLevel, FrictionLevel, model_axial_at_rest_N, transverse_share_N,
                                             upstream_rel_sd)

    spec, values, bounds, meas, roles, streams = synth({}, seed=4)
    t = spec.tissue
    cl = CuttingLevel(t.K_I0_Pa_sqrt_m, t.limiting_crack_speed_m_s, t.crack_exponent_m,
                      (((0.02 * t.K_I0_Pa_sqrt_m) ** 2, 0, 0), (0, 0, 0), (0, 0, 0)), 0.05,
                      model_axial_at_rest_N(t, spec.needle))
    win = (3e-3, 0.047)
    lvl = FrictionLevel(t.friction.coulomb_N_m, t.friction.viscous_Ns_m2, ((1e-4, 0), (0, 1e-2)), 0.0,
                        ((0, 0), (0, 0)), "test", cl, win)
    a = attribute(spec, [CATALOGUE["insertion_friction"]], meas, roles, values, bounds, workers=1, n_second=0,
                  streams=streams, upstream={"friction": lvl}, design_ties=False)
    (u,) = a.stats["insertion_friction"]["upstream"]
    assert "with the transverse cutting force's share of Fx" in u["source"], u
    base_vals = [a.base.values[f] for f in FREE]
    model = ExtendedModel(spec)
    cal = [m.condition for m in meas if roles[m.condition.name] == "calibration"]
    shares = [transverse_share_N(model.simulate(base_vals, {}, c), win) for c in cal]
    assert all(s > 0 for s in shares)
    v = [c.velocity_m_s for c in cal]
    want = upstream_rel_sd({"friction": lvl}, "friction", v, [True] * len(v), shares)[0]
    assert u["upstream_sd"] == pytest.approx(want, rel=1e-9)
    assert u["upstream_sd"] > upstream_rel_sd({"friction": lvl}, "friction", v, [True] * len(v))[0]
    # the shares are the base Jacobian's own simulations at its fit: no call beyond its 1 + 2 per condition
    assert a.best_single is None and a.jacobian_calls == (1 + len(FREE)) * len(meas), (a.best_single,
                                                                                     a.jacobian_calls)


def test_a_non_finite_transverse_share_falls_back_to_the_sd_without_it_and_says_so(monkeypatch):
    """A transverse share that is not finite (a base simulation whose tip slope or force is NaN) does not lose
    the friction check: its upstream sd is the one without the share (low by the share, as the message says)
    and the attribution runs to its end."""
    from needle_id.diagnose import attribution as att
    from needle_id.diagnose.upstream import CuttingLevel, FrictionLevel, model_axial_at_rest_N, upstream_rel_sd

    spec, values, bounds, meas, roles, streams = synth({}, seed=4)
    t = spec.tissue
    cl = CuttingLevel(t.K_I0_Pa_sqrt_m, t.limiting_crack_speed_m_s, t.crack_exponent_m,
                      (((0.02 * t.K_I0_Pa_sqrt_m) ** 2, 0, 0), (0, 0, 0), (0, 0, 0)), 0.05,
                      model_axial_at_rest_N(t, spec.needle))
    lvl = FrictionLevel(t.friction.coulomb_N_m, t.friction.viscous_Ns_m2, ((1e-4, 0), (0, 1e-2)), 0.0,
                        ((0, 0), (0, 0)), "test", cl, (3e-3, 0.047))
    monkeypatch.setattr(att, "transverse_share_N", lambda result, win: float("nan"))
    a = att.attribute(spec, [CATALOGUE["insertion_friction"]], meas, roles, values, bounds, workers=1,
                      n_second=0, streams=streams, upstream={"friction": lvl}, design_ties=False)
    msg = [m for m in a.messages if "leaves out the transverse cutting force's share" in m]
    assert len(msg) == 1 and "ValueError: a transverse share is not finite" in msg[0], a.messages
    (u,) = a.stats["insertion_friction"]["upstream"]
    assert "without the transverse cutting force's share of Fx" in u["source"], u
    v = [m.condition.velocity_m_s for m in meas if roles[m.condition.name] == "calibration"]
    assert u["upstream_sd"] == pytest.approx(upstream_rel_sd({"friction": lvl}, "friction", v, [True] * len(v))[0],
                                             rel=1e-9)
