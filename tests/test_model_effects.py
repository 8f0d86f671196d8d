"""Model extensions (``ModelOptions`` effect fields): null values, limits, physics.

Each extension must be the base model at its null value (its code path is
then not taken at all) and, where the code path *is* taken at parameter values
that cannot matter, agree with the base model to round-off.  Beyond that each
has a physics check: an exact equivalence, a limit, a sign/monotonicity or a
linearity expectation.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from needle_id.errors import ParameterError
from needle_id.model import (InsertionProfile, ModelOptions, RotationSchedule, SimulationSettings,
                             SolverSettings, simulate)
from needle_id.params import needle_preset, template_preset, tissue_preset

STEPPINGS = ("adaptive", "fixed")


@pytest.fixture(scope="module")
def setup():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        needle = needle_preset("brachytherapy-18G")
    return needle, tissue_preset("gelatin"), InsertionProfile.constant_velocity(0.005, 0.10)


def _run(setup, stepping="adaptive", step_m=2e-4, tissue=None, **kw):
    needle, tis, prof = setup
    extra = {k: kw.pop(k) for k in ("rotations", "template") if k in kw}
    return simulate(needle, tissue or tis, prof, options=ModelOptions(**kw),
                    solver=SolverSettings(stepping=stepping, step_m=step_m), **extra)


def _tip(r) -> float:
    return 1e3 * r.final_tip_deflection_m


# ---- null values ------------------------------------------------------------------------------

NULLS = dict(template_clearance_m=0.0, rotation_delay_m=0.0, rotation_span_m=0.0,
             stiffness_gradient_1_m=0.0, layer_depth_m=0.07, layer_ratio=1.0,
             pre_curvature_1_m=0.0, base_angle_rad=0.0, stiffening_1_m2=0.0, sls_tau_s=5.0, sls_ratio=0.0)


@pytest.mark.parametrize("stepping", STEPPINGS)
def test_null_values_give_the_base_model_exactly(setup, stepping):
    extra = dict(rotations=RotationSchedule.at_depths_mm(40), template=template_preset())
    base = _run(setup, stepping, **extra)
    ext = _run(setup, stepping, **extra, **NULLS)
    np.testing.assert_array_equal(ext.time_s, base.time_s)
    np.testing.assert_array_equal(ext.tip_deflection_m, base.tip_deflection_m)
    np.testing.assert_array_equal(ext.Fy_N, base.Fy_N)
    np.testing.assert_array_equal(ext.Mz_Nm, base.Mz_Nm)


def test_flat_settings_carry_the_options():
    s = SimulationSettings(template_clearance_m=1e-4, layer_ratio=2.0, rotation_span_m=0.005)
    o, _ = s.split()
    assert (o.template_clearance_m, o.layer_ratio, o.rotation_span_m) == (1e-4, 2.0, 0.005)
    assert SimulationSettings.combine(o, SolverSettings()).layer_ratio == 2.0
    with pytest.raises(ParameterError, match="layer_ratio"):
        ModelOptions(layer_ratio=0.0)
    with pytest.raises(ParameterError, match="template_clearance_m"):
        ModelOptions(template_clearance_m=-1e-4)


# ---- template clearance -----------------------------------------------------------------------

@pytest.mark.parametrize("stepping", STEPPINGS)
def test_clearance_larger_than_any_deflection_is_no_template(setup, stepping):
    free = _run(setup, stepping)
    loose = _run(setup, stepping, template=template_preset(), template_clearance_m=1e-3)
    assert abs(_tip(loose) - _tip(free)) < 1e-9
    assert np.max(np.abs(loose.Fy_N - free.Fy_N)) < 1e-12


def test_clearance_interpolates_between_template_and_free_needle(setup):
    tpl = _run(setup, template=template_preset())
    free = _run(setup)
    # c -> 0 recovers the linear template (the dead-band integral is a quadrature, hence ~1e-6 mm)
    assert abs(_tip(_run(setup, template=template_preset(), template_clearance_m=1e-12)) - _tip(tpl)) < 1e-5
    tips = [_tip(_run(setup, template=template_preset(), template_clearance_m=c)) for c in (1e-8, 1e-6, 1e-4)]
    assert _tip(tpl) < tips[0] < tips[1] < tips[2] < _tip(free)


def test_clearance_step_convergence(setup):
    kw = dict(template=template_preset(), template_clearance_m=1e-6)
    coarse = _tip(_run(setup, "fixed", 2e-4, **kw))
    fine = _tip(_run(setup, "fixed", 5e-5, **kw))
    adaptive = _tip(_run(setup, **kw))
    assert abs(coarse - fine) < 1e-4
    assert abs(adaptive - fine) < 1e-3


def test_clearance_base_forces_converge_and_recover_the_linear_template(setup):
    """The base forces of the dead band: c -> 0 gives the linear template's, and they converge under step
    refinement also where the active set does not settle in a step (an edge node flipping in and out of
    contact at the onset of contact; re-evaluating the dead band at the step end there gave spikes of
    250-1350 N at the 0.2-0.4 mm steps for a 20 um clearance, against a true |Fy| of 0.02 N)."""
    needle, tis, _ = setup
    prof = InsertionProfile.constant_velocity(0.01, 0.06)

    def run(step_m, **kw):
        return simulate(needle, tis, prof, template=template_preset(), options=ModelOptions(**kw),
                        solver=SolverSettings(stepping="fixed", step_m=step_m))

    lin, near0 = run(2e-4), run(2e-4, template_clearance_m=1e-12)
    assert np.max(np.abs(near0.Fy_N - lin.Fy_N)) < 1e-5          # quadrature of the dead band vs the table
    assert np.max(np.abs(near0.Mz_Nm - lin.Mz_Nm)) < 1e-7
    fine = run(5e-5, template_clearance_m=2e-5)
    err = {}
    for step in (4e-4, 2e-4):
        r = run(step, template_clearance_m=2e-5)
        err[step] = (np.max(np.abs(r.Fy_N - np.interp(r.depth_m, fine.depth_m, fine.Fy_N))),
                     np.max(np.abs(r.Mz_Nm - np.interp(r.depth_m, fine.depth_m, fine.Mz_Nm))))
    # measured: 0.071 / 0.019 N and 3.8e-3 / 1.0e-3 N m, at a few nodes in 3-14 mm (the contact onset)
    assert err[4e-4][0] < 0.1 and err[4e-4][1] < 5e-3, err
    assert err[2e-4][0] < 0.5 * err[4e-4][0] and err[2e-4][1] < 0.5 * err[4e-4][1], err


# ---- torsion lag ------------------------------------------------------------------------------

@pytest.mark.parametrize("stepping", STEPPINGS)
def test_rotation_delay_equals_a_later_instant_rotation(setup, stepping):
    late = _run(setup, stepping, rotations=RotationSchedule.at_depths_mm(45))
    lag = _run(setup, stepping, rotations=RotationSchedule.at_depths_mm(40), rotation_delay_m=0.005)
    assert abs(_tip(lag) - _tip(late)) < 2e-3
    d = np.linspace(0.0, 0.1, 41)
    assert np.max(np.abs(lag.tip_deflection_at_depth(d) - late.tip_deflection_at_depth(d))) < 5e-6


def test_rotation_span_ramps_the_transverse_force(setup):
    rot = RotationSchedule.at_depths_mm(40)
    instant = _run(setup, rotations=rot)
    tiny = _run(setup, rotations=rot, rotation_span_m=1e-6)
    assert abs(_tip(tiny) - _tip(instant)) < 1e-3
    r = _run(setup, rotations=rot, rotation_span_m=0.01)
    f = r.cutting_transverse_N
    fc = f[r.depth_m < 0.039].max()
    mid = np.interp(0.045, r.depth_m, f)
    assert abs(mid) < 0.05 * fc                      # cos(pi/2) = 0 at the middle of the turn
    assert np.interp(0.0425, r.depth_m, f) == pytest.approx(fc * np.cos(np.pi / 4), rel=2e-2)
    assert np.interp(0.06, r.depth_m, f) == pytest.approx(-fc, rel=1e-6)
    # the span ends are step ends of the adaptive stepper
    for d in (0.04, 0.05):
        assert np.min(np.abs(r.depth_m - d)) < 1e-9
    tips = [_tip(_run(setup, rotations=rot, rotation_span_m=s)) for s in (0.002, 0.005, 0.01)]
    assert _tip(instant) < tips[0] < tips[1] < tips[2]


# ---- depth-varying tissue ---------------------------------------------------------------------

@pytest.mark.parametrize("stepping", STEPPINGS)
def test_layer_at_the_surface_scales_Ks_and_deep_layer_is_base(setup, stepping):
    _, tis, _ = setup
    stiff = _run(setup, stepping, tissue=dataclasses.replace(tis, stiffness_Ks_N_m2=2 * tis.stiffness_Ks_N_m2))
    layer = _run(setup, stepping, layer_depth_m=0.0, layer_ratio=2.0)
    assert abs(_tip(layer) - _tip(stiff)) < 1e-9
    assert np.max(np.abs(layer.Fy_N - stiff.Fy_N)) < 1e-9
    assert np.max(np.abs(layer.Mz_Nm - stiff.Mz_Nm)) < 1e-10
    base = _run(setup, stepping)
    deep = _run(setup, stepping, layer_depth_m=0.2, layer_ratio=3.0)
    assert abs(_tip(deep) - _tip(base)) < 1e-9
    assert np.max(np.abs(deep.Fy_N - base.Fy_N)) < 1e-9


def test_gradient_and_layer_directions(setup):
    base = _tip(_run(setup))
    assert _tip(_run(setup, stiffness_gradient_1_m=5.0)) < base < _tip(_run(setup, stiffness_gradient_1_m=-5.0))
    assert _tip(_run(setup, layer_depth_m=0.05, layer_ratio=3.0)) < base
    assert _tip(_run(setup, layer_depth_m=0.05, layer_ratio=0.5)) > base
    # a layer acts only once the tip is below it (the base on the layer run's fixed grid: identical to
    # round-off before it)
    r = _run(setup, "fixed", layer_depth_m=0.05, layer_ratio=3.0)
    needle, tis, prof = setup
    b = simulate(needle, tis, prof, solver=SolverSettings(stepping="fixed", step_m=2e-4), time_grid=r.time_s)
    before = r.depth_m <= 0.05
    assert np.max(np.abs(r.tip_deflection_m[before] - b.tip_deflection_m[before])) < 1e-12
    assert abs(r.final_tip_deflection_m - b.final_tip_deflection_m) > 1e-5
    # the layer depth is a step end of the adaptive stepper and a node of the fixed grid
    for stepping in STEPPINGS:
        assert np.min(np.abs(_run(setup, stepping, layer_depth_m=0.05, layer_ratio=3.0).depth_m - 0.05)) < 1e-9


def test_fixed_step_sensitivity_to_the_layer_depth_matches_adaptive(setup):
    # the stiffness jumps at the interface: inside a fixed step the response depended on where in the step it
    # fell, so at a 0.4 mm step d(final tip)/d(layer depth) was 17x the converged (adaptive) value and the
    # misfit was rugged in the depth at the step's scale (a gradient refit of the depth stayed at its start).
    # With the interface a node of the fixed grid the sensitivity is the converged one
    def slope(stepping, step_m):
        t = [_tip(_run(setup, stepping, step_m=step_m, layer_depth_m=d, layer_ratio=2.0)) for d in (0.045, 0.0452)]
        return (t[1] - t[0]) / 2e-4
    ref = slope("adaptive", 2e-4)
    assert abs(ref) > 0
    assert abs(slope("fixed", 4e-4) - ref) < 0.1 * abs(ref)


def test_gradient_lies_between_its_bounding_uniform_tissues(setup):
    # on [0, 0.1 m] 1 <= exp(g d) <= exp(0.1 g): the gradient run lies between K_s and K_s exp(0.1 g)
    g = 4.0
    r = _tip(_run(setup, stiffness_gradient_1_m=g))
    base = _tip(_run(setup))
    upper = _tip(_run(setup, layer_depth_m=0.0, layer_ratio=float(np.exp(g * 0.1))))
    assert upper < r < base


# ---- strain-stiffening springs ----------------------------------------------------------------

def test_stiffening_is_linear_for_small_b_and_monotone(setup):
    base = _tip(_run(setup))
    d1, d2 = (_tip(_run(setup, stiffening_1_m2=b)) - base for b in (1e2, 1e3))
    assert d1 < 0 and d2 == pytest.approx(10 * d1, rel=2e-2)
    tips = [_tip(_run(setup, stiffening_1_m2=b)) for b in (1e4, 1e5, 1e6)]
    assert base > tips[0] > tips[1] > tips[2]


def test_stiffening_lies_between_bounding_linear_springs(setup):
    """K_s <= K_s (1 + b u^2) <= K_s (1 + b u_max^2): the run lies between the two linear tissues."""
    needle, _, _ = setup
    b = 1e6
    base = _run(setup)
    from needle_id.model.modes import mode_set
    m = mode_set(4, needle.length_m)
    umax = 0.0
    for k in range(1, base.depth_m.size, 4):
        X = base.depth_m[k]
        d = np.linspace(0.0, X, 200)
        w = m.W(needle.length_m - X + d) @ base.phi[k]
        ref = np.interp(d, np.concatenate([[0.0], base.path_depth_m]), np.concatenate([[0.0], base.path_deflection_m]))
        umax = max(umax, np.abs(w - ref).max())
    r = _tip(_run(setup, stiffening_1_m2=b))
    upper = _tip(_run(setup, layer_depth_m=0.0, layer_ratio=1.0 + b * umax**2))
    assert upper < r < _tip(base)


def test_stiffening_step_convergence(setup):
    kw = dict(stiffening_1_m2=1e6)
    coarse = _tip(_run(setup, "fixed", 2e-4, **kw))
    fine = _tip(_run(setup, "fixed", 5e-5, **kw))
    assert abs(coarse - fine) < 2e-4
    assert abs(_tip(_run(setup, **kw)) - fine) < 5e-4


# ---- pre-curvature and base angle -------------------------------------------------------------

def test_pre_curvature_rest_state_and_linearity(setup):
    needle, _, _ = setup
    k = 0.05
    r0, rp, rm, r2 = (_run(setup, pre_curvature_1_m=v) for v in (0.0, k, -k, 2 * k))
    # at rest in the rest shape: tip at kappa l^2 / 2 (Galerkin, 4 modes), no base load
    assert rp.tip_deflection_m[0] == pytest.approx(k * needle.length_m**2 / 2, rel=1e-2)
    assert abs(rp.Fy_N[0]) < 1e-9 and abs(rp.Mz_Nm[0]) < 1e-10
    # the deflection change is linear in kappa (up to the slope terms of the tip load)
    dp, dm, d2 = (_tip(r) - _tip(r0) for r in (rp, rm, r2))
    assert dp > 0 > dm
    assert dp == pytest.approx(-dm, rel=1e-2)
    assert d2 == pytest.approx(2 * dp, rel=1e-2)


def test_base_angle_sign_and_linearity(setup):
    t = 0.005
    r0, rp, rm = (_tip(_run(setup, base_angle_rad=v)) for v in (0.0, t, -t))
    assert rp - r0 > 0 > rm - r0
    assert rp - r0 == pytest.approx(r0 - rm, rel=1e-2)


def test_base_angle_straight_needle_analytic(setup):
    """A stiff needle with no cutting load: the shaft is pushed by K_s theta (l - x) from the side."""
    needle, tis, _ = setup
    prof = InsertionProfile.constant_velocity(0.005, 0.05)
    soft = dataclasses.replace(tis, K_I0_Pa_sqrt_m=1e-3, damping_Cs_Ns_m2=1.0)
    theta = 0.01
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = simulate(needle, soft, prof, options=ModelOptions(base_angle_rad=theta, allow_implausible_force=True),
                     solver=SolverSettings(stepping="fixed"))
    # the lateral tissue load on the needle is K_s theta X^2 / 2 minus the spring reaction; the
    # carrier must balance it: |Fy| <= K_s theta X^2 / 2 and of the opposite sign
    X = r.depth_m[-1]
    bound = tis.stiffness_Ks_N_m2 * theta * X**2 / 2
    assert 0 < -r.Fy_N[-1] < bound


# ---- the virtual rig's [effects] table ------------------------------------------------------

def test_rig_effects_table_parses_validates_and_reaches_the_simulator():
    from needle_id.data.rig.protocol import experiment_specs
    from needle_id.data.rig.synth import simulate_experiment, trial_tissue
    from needle_id.data.rig.truth import truth_from_dict, truth_to_dict
    from needle_id.diagnose.effects import CATALOGUE

    plain = truth_from_dict({"simulation": {"n_modes": 4, "step_m": 2e-4}})
    assert plain.effects.options() == {} and "effects" not in truth_to_dict(plain)
    layered = truth_from_dict({"simulation": {"n_modes": 4, "step_m": 2e-4},
                               "effects": {"layer_depth_m": 0.03, "layer_ratio": 2.5}})
    assert layered.effects.options() == {"layer_depth_m": 0.03, "layer_ratio": 2.5}
    assert truth_to_dict(layered)["effects"]["layer_ratio"] == 2.5
    # the table's names are the catalogue's parameter names
    names = {p.name for e in CATALOGUE.values() if e.implemented for p in e.parameters}
    assert set(truth_to_dict(layered)["effects"]) <= names
    with pytest.raises(ParameterError, match=r"\[effects\].*layer_ratio"):
        truth_from_dict({"effects": {"layer_ratio": -1.0}})
    with pytest.raises(ParameterError):
        truth_from_dict({"effects": {"bogus": 1.0}})
    spec = next(s for s in experiment_specs(plain) if s.kind == "insertion" and not s.settings.get("rotations_mm"))
    tis = trial_tissue(plain, 1, spec.id)
    res0 = simulate_experiment(plain, spec, tis)[2]
    res1 = simulate_experiment(layered, spec, tis)[2]
    assert res1.info["options"]["layer_ratio"] == 2.5
    assert abs(res1.final_tip_deflection_m) < abs(res0.final_tip_deflection_m)   # stiffer below 30 mm


# ---- standard-linear-solid path springs ---------------------------------------------------------

@pytest.mark.parametrize("stepping", STEPPINGS)
def test_sls_with_a_vanishing_ratio_is_the_base_model_to_roundoff(setup, stepping):
    base = _run(setup, stepping)
    tiny = _run(setup, stepping, sls_tau_s=2.0, sls_ratio=1e-12)      # the SLS code path is taken
    # adaptive steps may move by round-off (the error estimate sees the 1e-12 change)
    np.testing.assert_allclose(tiny.time_s, base.time_s, rtol=1e-9, atol=0)
    assert np.abs(tiny.tip_deflection_m - base.tip_deflection_m).max() < 1e-12
    assert np.abs(tiny.Fy_N - base.Fy_N).max() < 1e-12
    assert np.abs(tiny.Mz_Nm - base.Mz_Nm).max() < 1e-12


def test_sls_long_and_short_relaxation_time_limits(setup):
    needle, tis, prof = setup
    r = 0.3
    base = _run(setup)
    # tau >> insertion time (20 s): the Maxwell arm never relaxes, the springs stay K_s
    slow = _run(setup, sls_tau_s=1e5, sls_ratio=r)
    rel = abs(_tip(slow) - _tip(base)) / _tip(base)
    assert 0 < rel < r * 20.0 / 1e5
    assert _tip(slow) > _tip(base)                      # a softer spring deflects more
    # tau -> 0: the arm is always relaxed, the springs are (1 - r) K_s; the gap shrinks like tau
    soft = dataclasses.replace(tis, stiffness_Ks_N_m2=(1 - r) * tis.stiffness_Ks_N_m2)
    ref = _run(setup, tissue=soft)
    gaps = [abs(_tip(_run(setup, sls_tau_s=tau, sls_ratio=r)) - _tip(ref)) for tau in (1e-2, 1e-3)]
    assert gaps[1] < 0.2 * gaps[0] and gaps[1] < 2e-3 * _tip(ref)
    fast = _run(setup, sls_tau_s=1e-4, sls_ratio=r)         # carrier loads: the Maxwell moments V0, V1
    assert fast.Fy_N[-1] == pytest.approx(ref.Fy_N[-1], rel=2e-3)
    assert fast.Mz_Nm[-1] == pytest.approx(ref.Mz_Nm[-1], rel=2e-3)
    assert abs(fast.Fy_N[-1] - base.Fy_N[-1]) > 0.1 * abs(base.Fy_N[-1])


def test_sls_hold_relaxation_follows_the_modal_equations_to_the_relaxed_state(setup):
    """Insert 100 mm, then hold: the needle relaxes as M phi'' + C_s A phi' + (K + K_s A) phi = K_s g
    + r K_s f, tau f' = A phi - g - f (exact in the hold), to the state of springs (1 - r) K_s."""
    from scipy.linalg import expm

    from needle_id.model.tables import galerkin_tables, hermite_eval, mass_stiffness
    from needle_id.params import LuGreParams

    needle, tis, _ = setup
    tis = dataclasses.replace(tis, friction=LuGreParams())
    tau, r, X = 2.0, 0.4, 0.1
    prof = InsertionProfile.from_samples([0.0, 5.0, 50.0], [0.0, X, X])
    res = simulate(needle, tis, prof, options=ModelOptions(sls_tau_s=tau, sls_ratio=r),
                   solver=SolverSettings(stepping="fixed", step_m=1e-4))
    n, l = res.modes.n, res.modes.length_m
    Ks, Cs = tis.stiffness_Ks_N_m2, tis.damping_Cs_Ns_m2
    M, K = mass_stiffness(needle.mass_per_length_kg_m, needle.bending_stiffness_Nm2, res.modes)
    T = galerkin_tables(n, l)
    A = hermite_eval(T.A, T.dA, T.step_m, np.array(X))
    d = np.linspace(0.0, X, 20001)
    p = np.interp(d, np.r_[0.0, res.path_depth_m], np.r_[0.0, res.path_deflection_m])
    g = np.trapezoid(p[:, None] * res.modes.W(d + l - X), d, axis=0)
    k1 = int(np.searchsorted(res.time_s, 5.5))
    t1 = res.time_s[k1]
    ph, dph, ddph = res.phi[k1], res.dphi[k1], res.ddphi[k1]
    f1 = np.linalg.solve(r * Ks * np.eye(n), M @ ddph + Cs * A @ dph + (K + Ks * A) @ ph - Ks * g)
    Mi = np.linalg.inv(M)
    Z, I = np.zeros((n, n)), np.eye(n)
    J = np.block([[Z, I, Z], [-Mi @ (K + Ks * A), -Cs * Mi @ A, r * Ks * Mi], [A / tau, Z, -I / tau]])
    c = np.r_[np.zeros(n), Ks * Mi @ g, -g / tau]
    y_inf = np.linalg.solve(J, -c)
    later = res.time_s >= t1
    tip_pred = [np.sum((y_inf + expm(J * (t - t1)) @ (np.r_[ph, dph, f1] - y_inf))[:n])
                for t in res.time_s[later][::50]]
    tip_sim = res.tip_deflection_m[later][::50]
    # the relaxed state: springs (1 - r) K_s against the same cut path
    phi_inf = np.linalg.solve(K + (1 - r) * Ks * A, (1 - r) * Ks * g)
    np.testing.assert_allclose(y_inf[:n], phi_inf, rtol=1e-9, atol=1e-15)
    amp = abs(tip_sim[0] - phi_inf.sum())
    # without the cutting force the springs hold only what the needle's own spring-back leaves
    # (the path was cut by the needle): the hold moves the tip by a few um
    assert amp > 2e-6
    err = np.abs(np.array(tip_pred) - tip_sim).max()
    assert err < 1e-3 * amp, (err, amp)
    # the slowest relaxation rate is (1 - r lambda)/tau, lambda < 1 the tissue share of the modal
    # stiffness, so about tau / (1 - r) = 3.3 s here: 45 s later the needle is relaxed
    assert abs(res.final_tip_deflection_m - phi_inf.sum()) < 1e-3 * amp


def test_sls_options_are_checked(setup):
    needle, tis, _ = setup
    with pytest.raises(ParameterError, match="sls_tau_s"):
        ModelOptions(sls_ratio=0.3)
    with pytest.raises(ParameterError, match="sls_ratio"):
        ModelOptions(sls_tau_s=1.0, sls_ratio=1.5)
    with pytest.raises(ParameterError, match="not implemented together with layer_ratio"):
        ModelOptions(sls_tau_s=1.0, sls_ratio=0.3, layer_ratio=2.0)
    back = InsertionProfile.from_samples([0.0, 4.0, 6.0], [0.0, 0.02, 0.01])
    from needle_id.errors import ProfileError
    with pytest.raises(ProfileError, match="never retracts"):
        simulate(needle, tis, back, options=ModelOptions(sls_tau_s=1.0, sls_ratio=0.3))
    # a sampled profile whose hold carries round-off (-1.4e-14 m/s) is no retraction
    t = np.array([0.0, 1.0, 3.0])
    x = np.array([0.0, 0.01, 0.01 - 2.8e-14])
    hold = InsertionProfile.from_samples(t, x)
    assert hold.segment_velocity_m_s.min() < 0
    simulate(needle, tis, hold, options=ModelOptions(sls_tau_s=1.0, sls_ratio=0.3))


def test_sls_converges_under_step_refinement(setup):
    kw = dict(sls_tau_s=1.0, sls_ratio=0.3, rotations=RotationSchedule.at_depths_mm(40))
    fine = _run(setup, "fixed", step_m=5e-5, **kw)
    for stepping, step in (("fixed", 2e-4), ("adaptive", 2e-4)):
        r = _run(setup, stepping, step_m=step, **kw)
        d = fine.depth_m[1:]
        # as the base model (benchmarks/bench_simulator.py): final tip < 1e-4 mm, along the path
        # < 5e-3 mm (the adaptive output nodes near the rotation)
        assert abs(_tip(r) - _tip(fine)) < 1e-4, stepping
        assert 1e3 * np.abs(r.tip_deflection_at_depth(d) - fine.tip_deflection_m[1:]).max() < 5e-3, stepping
    assert abs(_tip(fine) - _tip(_run(setup, rotations=kw["rotations"]))) > 2e-3   # 30x the error above


def test_rig_effects_table_takes_the_sls_springs():
    from needle_id.data.rig.truth import truth_from_dict, truth_to_dict

    t = truth_from_dict({"effects": {"sls_tau_s": 2.0, "sls_ratio": 0.3}})
    assert t.effects.options() == {"sls_tau_s": 2.0, "sls_ratio": 0.3}
    assert truth_to_dict(t)["effects"]["sls_ratio"] == 0.3
    with pytest.raises(ParameterError, match=r"\[effects\].*sls_tau_s"):
        truth_from_dict({"effects": {"sls_ratio": 0.3}})
    # every kind renders: the friction test (back and forth) without the SLS springs
    from needle_id.data.rig.protocol import experiment_specs
    from needle_id.data.rig.synth import simulate_experiment, trial_tissue

    small = truth_from_dict({"simulation": {"n_modes": 4, "step_m": 2e-4},
                             "effects": {"sls_tau_s": 2.0, "sls_ratio": 0.3},
                             "protocol": {"insertion_depth_mm": 30.0,
                                          "friction": {"duration_s": 4.0, "amplitude_mm": 4.0,
                                                       "mean_depth_mm": 12.0},
                                          "cutting": {"velocities_mm_s": [20.0], "trials": 1, "depth_mm": 15.0},
                                          "insertions": [{"velocity_mm_s": 20.0, "repeats": 1}]}})
    got = {}
    for spec in experiment_specs(small):
        if spec.kind in ("friction", "cutting", "insertion"):
            res = simulate_experiment(small, spec, trial_tissue(small, 1, spec.id))[2]
            got[spec.kind] = res.info["options"]["sls_ratio"]
    assert got == {"friction": 0.0, "cutting": 0.3, "insertion": 0.3}


def test_sls_catalogue_hook_is_identity_at_null_and_floors_tau():
    from needle_id.diagnose.effects import CATALOGUE, SLS_MIN_TAU_S

    e = CATALOGUE["sls_springs"]
    s = SimulationSettings(n_modes=4)
    assert e.implemented and e.settings(e.null_values, s) is s
    assert e.settings({"sls_tau_s": 7.0, "sls_ratio": 0.0}, s) is s          # ratio 0: tau is ignored
    on = e.settings({"sls_tau_s": 0.0, "sls_ratio": 0.3}, s)
    assert (on.sls_tau_s, on.sls_ratio) == (SLS_MIN_TAU_S, 0.3)
    assert e.settings({"sls_tau_s": 2.0, "sls_ratio": 0.3}, s).sls_tau_s == 2.0
    off = e.settings({"sls_tau_s": 2.0, "sls_ratio": 0.0}, on)
    assert off.sls_ratio == 0.0 and off.split()[0] == s.split()[0]
