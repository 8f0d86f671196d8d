"""The simulator against analytic limits, symmetries and balance laws (issue 2)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import curve_fit

from needle_id.model import (InsertionProfile, RotationSchedule, SimulationSettings, beta_roots,
                             cutting_force_N, lugre_steady_N_m, simulate)
from needle_id.params import LuGreParams, NeedleParams, template_preset


V5 = 0.005


def _no_tissue(tissue, k_i0):
    """Tissue that only cuts: negligible spring, no damper, no friction."""
    return dataclasses.replace(tissue, stiffness_Ks_N_m2=1e-9, damping_Cs_Ns_m2=0.0,
                               K_I0_Pa_sqrt_m=k_i0, friction=LuGreParams.none())


def _square_bevel(needle):
    """Almost no axial cutting component, so the tip load is purely transverse."""
    return dataclasses.replace(needle, bevel_angle_deg=1e-4, cutting_width_m=2 * needle.outer_radius_m,
                               printed_area_m2=None, printed_second_moment_m4=None)


def test_static_tip_load_matches_cantilever_formula(needle, gelatin):
    """No tissue, constant tip load P: w(l) = P l^3 / (3 E I) within 0.5 %."""
    nd = _square_bevel(needle)
    tis = _no_tissue(gelatin, 600.0)           # F_c of a few mN: linear regime
    prof = InsertionProfile.constant_velocity(0.001, 0.002)
    # a coarse fixed step lets the L-stable scheme damp the free vibration to the static state
    # (the adaptive default resolves the undamped vibration instead, as it should)
    r = simulate(nd, tis, prof, settings=SimulationSettings(entry="literal", step_m=5e-5, stepping="fixed"))
    P = r.cutting_transverse_N[-1]
    static = P * nd.length_m**3 / (3 * nd.bending_stiffness_Nm2)
    assert P > 1e-3
    assert r.final_tip_deflection_m == pytest.approx(static, rel=5e-3)


def test_free_vibration_frequencies_from_time_history(needle, gelatin):
    """A suddenly applied tip load rings at the analytic first two frequencies (0.5 %)."""
    nd = _square_bevel(needle)
    tis = _no_tissue(gelatin, 600.0)
    prof = InsertionProfile.constant_velocity(0.001, 0.00025)   # 0.25 s, about 7 periods
    r = simulate(nd, tis, prof, settings=SimulationSettings(entry="literal", step_m=2e-8, n_modes=2,
                                                                stepping="fixed"))
    t, w = r.time_s, r.tip_deflection_m
    c = np.sqrt(nd.bending_stiffness_Nm2 / nd.mass_per_length_kg_m) / nd.length_m**2
    om = np.array(beta_roots(2)) ** 2 * c

    def model(t, a1, w1, a2, w2):
        return a1 * (1 - np.cos(w1 * t)) + a2 * (1 - np.cos(w2 * t))

    p, _ = curve_fit(model, t, w, p0=[w.mean(), om[0] * 1.01, w.mean() / 40, om[1] * 0.99])
    assert abs(p[1]) == pytest.approx(om[0], rel=5e-3)
    assert abs(p[3]) == pytest.approx(om[1], rel=5e-3)


def test_flipping_the_bevel_negates_everything_transverse(needle, gelatin):
    prof = InsertionProfile.constant_velocity(V5, 0.1)
    rot = RotationSchedule.at_depths_mm(40, 80)
    a = simulate(needle, gelatin, prof, rotations=rot)
    b = simulate(needle, gelatin, prof, rotations=rot.reversed())
    assert np.abs(a.tip_deflection_m).max() > 1e-3
    assert np.allclose(a.tip_deflection_m, -b.tip_deflection_m, rtol=1e-10, atol=1e-15)
    assert np.allclose(a.Fy_N, -b.Fy_N, rtol=1e-9, atol=1e-12)
    assert np.allclose(a.Mz_Nm, -b.Mz_Nm, rtol=1e-9, atol=1e-12)
    assert np.allclose(a.Fx_N, b.Fx_N, rtol=1e-9, atol=1e-12)   # axial force is even in the sign


def test_time_series_equals_constant_velocity(needle, gelatin):
    const = InsertionProfile.constant_velocity(V5, 0.08)
    t = np.arange(0, 16.0 + 1e-9, 1e-3)
    series = InsertionProfile.from_samples(t, V5 * t)
    rot = RotationSchedule.at_depths_mm(40)
    a = simulate(needle, gelatin, const, rotations=rot)
    b = simulate(needle, gelatin, series, rotations=rot)
    assert a.time_s.shape == b.time_s.shape
    assert np.abs(a.tip_deflection_m - b.tip_deflection_m).max() < 1e-9
    assert np.abs(a.Fx_N - b.Fx_N).max() < 1e-6


def test_entry_build_up_behaviours(needle, gelatin_nf):
    """Literal force swings the free needle out at entry; the bevel ramp does not (MODEL-NOTES)."""
    prof = InsertionProfile.constant_velocity(V5, 0.01)
    lit = simulate(needle, gelatin_nf, prof, settings=SimulationSettings(entry="literal"))
    ram = simulate(needle, gelatin_nf, prof, settings=SimulationSettings(entry="ramped"))
    assert lit.tip_deflection_at_depth(0.00025) == pytest.approx(7.06e-3, abs=0.05e-3)
    assert lit.tip_deflection_at_depth(0.001) == pytest.approx(7.43e-3, abs=0.05e-3)
    assert ram.tip_deflection_at_depth(0.005) == pytest.approx(0.65e-3, abs=0.05e-3)
    # the ramped force reaches its full value exactly at the bevel length
    lb = needle.bevel_length_m
    i = np.searchsorted(ram.depth_m, 0.5 * lb)
    full = lit.cutting_transverse_N[-1]
    assert ram.cutting_transverse_N[i] == pytest.approx(full * ram.depth_m[i] / lb, rel=1e-3)


def test_rigid_needle_axial_force_is_cutting_plus_friction(needle, gelatin):
    stiff = dataclasses.replace(needle, youngs_modulus_Pa=1e17, printed_area_m2=None,
                                printed_second_moment_m4=None)
    v, depth = 0.01, 0.06
    r = simulate(stiff, gelatin, InsertionProfile.constant_velocity(v, depth))
    assert np.abs(r.tip_deflection_m).max() < 1e-7   # vs ~3 mm for the real needle
    fc = float(cutting_force_N(v, gelatin, needle)) * np.sin(needle.bevel_angle_rad)
    fr = float(lugre_steady_N_m(v, gelatin.friction)) * depth
    assert r.Fx_N[-1] == pytest.approx(fc + fr, rel=1e-4)
    assert r.friction_N[-1] == pytest.approx(fr, rel=1e-4)


def _lateral_balance(r, needle, tissue, template):
    """Carrier lateral force from an independent quadrature over the needle shape (eq. 12b)."""
    l, X, T = needle.length_m, r.depth_m[-1], r.time_s[-1]
    x = np.linspace(l - X, l, 20001)
    w = r.shape(x, T)
    wdot = r.modes.W(x) @ r.dphi[-1]          # shape velocity (the last step can be long)
    p = np.interp(x - (l - X), r.path_depth_m, r.path_deflection_m, left=0.0)
    tissue_y = -np.trapezoid(tissue.stiffness_Ks_N_m2 * (w - p) + tissue.damping_Cs_Ns_m2 * wdot, x)
    tip_y = r.cutting_transverse_N[-1] - r.cutting_axial_N[-1] * r.tip_slope_rad[-1]
    templ_y = 0.0
    if template is not None:
        xt = np.linspace(l - X - template.distance_m - template.length_m, l - X - template.distance_m, 4001)
        templ_y = -template.distributed_stiffness_N_m2 * np.trapezoid(r.shape(xt, T), xt)
    return -(tip_y + tissue_y + templ_y), templ_y


def test_template_lowers_deflection_and_loads_the_carrier(needle, gelatin_nf):
    prof = InsertionProfile.constant_velocity(V5, 0.1)
    tpl = template_preset()
    # fixed steps: the independent quadrature below interpolates the stored path linearly
    # between step nodes, which needs the dense nodes of the 0.2 mm grid
    fixed = SimulationSettings(stepping="fixed")
    free = simulate(needle, gelatin_nf, prof, settings=fixed)
    held = simulate(needle, gelatin_nf, prof, template=tpl, settings=fixed)
    adaptive = simulate(needle, gelatin_nf, prof, template=tpl)
    assert adaptive.Fy_N[-1] == pytest.approx(held.Fy_N[-1], rel=1e-3)
    assert adaptive.Mz_Nm[-1] == pytest.approx(held.Mz_Nm[-1], rel=1e-3)
    assert abs(held.final_tip_deflection_m) < 0.9 * abs(free.final_tip_deflection_m)
    # the needle hardly moves inside the template
    xt = needle.length_m - 0.1 - tpl.distance_m - 0.5 * tpl.length_m
    assert abs(held.shape(xt)) < 1e-5
    fy_expected, templ_y = _lateral_balance(held, needle, gelatin_nf, tpl)
    assert abs(templ_y) > 0.2 * abs(held.Fy_N[-1])           # the template reaction matters ...
    assert held.Fy_N[-1] == pytest.approx(fy_expected, rel=0.02)  # ... and is in the carrier force
    fy_free, _ = _lateral_balance(free, needle, gelatin_nf, None)
    assert free.Fy_N[-1] == pytest.approx(fy_free, rel=0.02)


def test_cutting_stops_when_tip_is_in_its_own_path(needle, gelatin):
    """Pause, retraction and re-insertion: cutting only in fresh tissue, friction reverses."""
    prof = InsertionProfile.piecewise([(10.0, V5), (2.0, 0.0), (2.0, -V5), (4.0, V5)])
    r = simulate(needle, gelatin, prof)
    t = r.time_s
    assert r.path_depth_m.max() == pytest.approx(0.06, abs=1e-9)
    # 0-10 s in to 50 mm, pause, back to 40 mm, in again: uncut tissue from t = 16 s
    assert np.all(r.cutting_transverse_N[(t > 10.0) & (t < 15.999)] == 0.0)
    assert np.all(r.cutting_transverse_N[(t > 16.01)] > 0.0)
    assert np.all(r.cutting_transverse_N[(t > 1.0) & (t < 9.99)] > 0.0)
    retract = (t > 12.5) & (t < 14.0)
    assert np.all(r.friction_N[retract] < 0)
    assert np.all(r.Fx_N[retract] < 0)
    assert np.all(np.isfinite(r.tip_deflection_m))
    # during the re-insertion through the old path the tip follows that path closely
    back = (t > 14.5) & (t < 15.9)
    p_old = np.interp(r.depth_m[back], r.path_depth_m, r.path_deflection_m)
    assert np.abs(r.tip_deflection_m[back] - p_old).max() < 0.2e-3


def test_material_damping_extension_changes_the_answer(needle, gelatin_nf):
    prof = InsertionProfile.constant_velocity(0.02, 0.1)
    base = simulate(needle, gelatin_nf, prof)
    ext = simulate(needle, gelatin_nf, prof, settings=SimulationSettings(damping_frame="material"))
    assert ext.info["settings"]["damping_frame"] == "material"
    assert abs(ext.final_tip_deflection_m - base.final_tip_deflection_m) > 1e-5


def test_nitinol_wire_runs_and_bends_more(needle, gelatin):
    import warnings

    from needle_id.params import needle_preset

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        wire = needle_preset("nitinol-wire")
    prof = InsertionProfile.constant_velocity(V5, 0.12)
    a = simulate(wire, gelatin, prof)
    b = simulate(needle, gelatin, prof)
    assert isinstance(wire, NeedleParams)
    assert abs(a.final_tip_deflection_m) > abs(b.tip_deflection_at_depth(0.12))


def test_carrier_inertia_has_no_spikes_at_velocity_changes(needle, gelatin):
    """m_c a enters Fx with the profile's own acceleration: a ramp gives m_c a, a jump no spike."""
    from needle_id.params import CarrierParams

    t = np.linspace(0, 0.5, 501)                      # 0.5 s ramp to 10 mm/s at 20 mm/s^2, then cruise
    x = 0.5 * 0.02 * t**2
    t2 = np.concatenate([t, 0.5 + np.arange(1, 301) * 0.01])
    x2 = np.concatenate([x, x[-1] + 0.01 * np.arange(1, 301) * 0.01])
    prof = InsertionProfile.from_samples(t2, x2)
    heavy = CarrierParams(mass_kg=10.0)
    r = simulate(needle, gelatin, prof, carrier=heavy)
    light = simulate(needle, gelatin, prof, carrier=CarrierParams(mass_kg=0.0))
    inertia = r.Fx_N - light.Fx_N
    mid = (r.time_s > 0.05) & (r.time_s < 0.45)
    assert np.allclose(inertia[mid], 10.0 * 0.02, rtol=0.02)
    assert np.abs(inertia[r.time_s > 0.6]).max() < 1e-6
    assert np.abs(inertia).max() < 10.0 * 0.02 * 1.5
