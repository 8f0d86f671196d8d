"""Tests of the parameter dataclasses, the literature presets and SimulationSettings."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from needle_id.errors import (
    ImplausibleForceError,
    ImplausibleForceWarning,
    NeedleIdError,
    ParameterError,
    PresetWarning,
)
from needle_id.model import SimulationSettings
from needle_id.model.forces import check_cutting_force, cutting_force_N
from needle_id.params import (
    CarrierParams,
    LuGreParams,
    NeedleParams,
    TemplateParams,
    TissueParams,
    carrier_preset,
    needle_preset,
    needle_preset_names,
    template_preset,
    tissue_preset,
    tissue_preset_names,
)

# ---------------------------------------------------------------------------
# valid base parameter sets (no printed A / I, so no PresetWarning)
# ---------------------------------------------------------------------------
NEEDLE_KW = dict(name="test-needle", youngs_modulus_Pa=200e9, length_m=0.2, density_kg_m3=8030.0,
                 outer_radius_m=0.63e-3, inner_radius_m=0.5e-3, bevel_angle_deg=20.0)
TISSUE_KW = dict(name="test-tissue", stiffness_Ks_N_m2=1.583e5, damping_Cs_Ns_m2=8.569e3,
                 youngs_modulus_Pa=59.9e3, poisson_ratio=0.49, limiting_crack_speed_m_s=0.145,
                 K_I0_Pa_sqrt_m=2707.0, crack_exponent_m=1.117)
LUGRE_KW = dict(coulomb_N_m=1.5, static_N_m=2.0, stribeck_velocity_m_s=2e-3, viscous_Ns_m2=30.0,
                bristle_stiffness_N_m2=2e4, bristle_damping_Ns_m2=50.0)
TEMPLATE_KW = dict(stiffness_N_m=1e8, length_m=0.02, distance_m=0.005)
CARRIER_KW = dict(mass_kg=0.045)

CLASSES = {
    "needle": (NeedleParams, NEEDLE_KW),
    "tissue": (TissueParams, TISSUE_KW),
    "friction": (LuGreParams, LUGRE_KW),
    "template": (TemplateParams, TEMPLATE_KW),
    "carrier": (CarrierParams, CARRIER_KW),
}

# (owner, field): fields that must be > 0
POSITIVE_FIELDS = [
    ("needle", "youngs_modulus_Pa"),
    ("needle", "length_m"),
    ("needle", "density_kg_m3"),
    ("needle", "outer_radius_m"),
    ("needle", "cutting_width_m"),
    ("tissue", "stiffness_Ks_N_m2"),
    ("tissue", "youngs_modulus_Pa"),
    ("tissue", "limiting_crack_speed_m_s"),
    ("tissue", "crack_exponent_m"),
    ("friction", "stribeck_velocity_m_s"),
    ("friction", "bristle_stiffness_N_m2"),
    ("template", "stiffness_N_m"),
    ("template", "length_m"),
]
# fields that must be >= 0 (zero is a legal value)
NONNEGATIVE_FIELDS = [
    ("needle", "inner_radius_m"),
    ("tissue", "damping_Cs_Ns_m2"),
    ("tissue", "K_I0_Pa_sqrt_m"),
    ("friction", "viscous_Ns_m2"),
    ("friction", "bristle_damping_Ns_m2"),
    ("template", "distance_m"),
    ("carrier", "mass_kg"),
]
# coulomb/static are >= 0 but coupled (static >= coulomb); tested separately below
NON_FINITE = [math.nan, math.inf, -math.inf]


def _build(owner: str, **changes):
    cls, kw = CLASSES[owner]
    return cls(**{**kw, **changes})


def _ids(fields):
    return [f"{o}.{n}" for o, n in fields]


# ---------------------------------------------------------------------------
# range checks
# ---------------------------------------------------------------------------
def test_base_parameter_sets_are_valid():
    for owner in CLASSES:
        obj = _build(owner)
        assert dataclasses.is_dataclass(obj)


@pytest.mark.parametrize("owner,name", POSITIVE_FIELDS, ids=_ids(POSITIVE_FIELDS))
@pytest.mark.parametrize("bad", [0.0, -1.0, -1e-9] + NON_FINITE, ids=repr)
def test_positive_fields_reject_bad_values(owner, name, bad):
    with pytest.raises(ParameterError) as exc:
        _build(owner, **{name: bad})
    msg = str(exc.value)
    assert f"{owner}.{name}" in msg
    assert "> 0" in msg and "finite" in msg


@pytest.mark.parametrize("owner,name", NONNEGATIVE_FIELDS, ids=_ids(NONNEGATIVE_FIELDS))
@pytest.mark.parametrize("bad", [-1.0, -1e-12] + NON_FINITE, ids=repr)
def test_nonnegative_fields_reject_bad_values(owner, name, bad):
    with pytest.raises(ParameterError) as exc:
        _build(owner, **{name: bad})
    msg = str(exc.value)
    assert f"{owner}.{name}" in msg
    assert ">= 0" in msg and "finite" in msg


@pytest.mark.parametrize("owner,name", NONNEGATIVE_FIELDS, ids=_ids(NONNEGATIVE_FIELDS))
def test_nonnegative_fields_accept_zero(owner, name):
    obj = _build(owner, **{name: 0.0})
    assert getattr(obj, name) == 0.0


@pytest.mark.parametrize("name", ["coulomb_N_m", "static_N_m"])
@pytest.mark.parametrize("bad", [-1.0] + NON_FINITE, ids=repr)
def test_friction_levels_reject_bad_values(name, bad):
    with pytest.raises(ParameterError, match=rf"friction\.{name}"):
        _build("friction", **{name: bad})


def test_parameter_error_is_a_value_error_and_needle_id_error():
    with pytest.raises(ValueError):
        _build("needle", length_m=-1.0)
    with pytest.raises(NeedleIdError):
        _build("needle", length_m=-1.0)


@pytest.mark.parametrize("inner", [0.63e-3, 0.7e-3])
def test_inner_radius_not_smaller_than_outer_is_rejected(inner):
    with pytest.raises(ParameterError) as exc:
        _build("needle", inner_radius_m=inner)
    msg = str(exc.value)
    assert "needle.inner_radius_m" in msg and "outer_radius_m" in msg


def test_solid_wire_inner_radius_zero_is_allowed():
    n = _build("needle", inner_radius_m=0.0)
    assert n.area_m2 == pytest.approx(math.pi * 0.63e-3**2)


@pytest.mark.parametrize("angle", [0.0, 90.0, -5.0, 120.0, math.nan])
def test_bevel_angle_range(angle):
    with pytest.raises(ParameterError) as exc:
        _build("needle", bevel_angle_deg=angle)
    msg = str(exc.value)
    assert "needle.bevel_angle_deg" in msg and "(0, 90)" in msg


@pytest.mark.parametrize("nu", [0.5, 0.6, -0.01, math.nan, math.inf])
def test_poisson_ratio_outside_half_open_interval_rejected(nu):
    with pytest.raises(ParameterError) as exc:
        _build("tissue", poisson_ratio=nu)
    msg = str(exc.value)
    assert "tissue.poisson_ratio" in msg and "[0, 0.5)" in msg


@pytest.mark.parametrize("nu", [0.0, 0.3, 0.499])
def test_poisson_ratio_inside_interval_accepted(nu):
    t = _build("tissue", poisson_ratio=nu)
    assert t.plane_strain_modulus_Pa == pytest.approx(59.9e3 / (1 - nu**2))


def test_static_below_coulomb_friction_rejected():
    with pytest.raises(ParameterError) as exc:
        _build("friction", coulomb_N_m=2.0, static_N_m=1.5)
    msg = str(exc.value)
    assert "friction.static_N_m" in msg and "coulomb_N_m" in msg


def test_static_equal_to_coulomb_friction_accepted():
    p = _build("friction", coulomb_N_m=2.0, static_N_m=2.0)
    assert not p.is_zero
    assert LuGreParams.none().is_zero


def test_printed_section_values_must_be_positive():
    with pytest.raises(ParameterError, match="printed A"):
        _build("needle", printed_area_m2=-1.0)


# ---------------------------------------------------------------------------
# frozen dataclasses
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("owner,field_name", [
    ("needle", "length_m"), ("tissue", "stiffness_Ks_N_m2"), ("friction", "coulomb_N_m"),
    ("template", "distance_m"), ("carrier", "mass_kg"),
])
def test_parameter_sets_are_frozen(owner, field_name):
    obj = _build(owner)
    before = getattr(obj, field_name)
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(obj, field_name, 1.0)
    assert getattr(obj, field_name) == before


def test_settings_are_frozen():
    s = SimulationSettings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.n_modes = 2  # type: ignore[misc]
    assert s.n_modes == 4


def test_presets_are_frozen():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PresetWarning)
        n = needle_preset("brachytherapy-18G")
    with pytest.raises(dataclasses.FrozenInstanceError):
        n.youngs_modulus_Pa = 1.0  # type: ignore[misc]
    t = tissue_preset("gelatin")
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.K_I0_Pa_sqrt_m = 1.0  # type: ignore[misc]


# ---------------------------------------------------------------------------
# derived section values and preset warnings
# ---------------------------------------------------------------------------
def _quiet_needle(name: str) -> NeedleParams:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PresetWarning)
        return needle_preset(name)


def test_brachytherapy_section_from_radii():
    n = _quiet_needle("brachytherapy-18G")
    assert n.area_m2 == pytest.approx(math.pi * (0.63e-3**2 - 0.5e-3**2), rel=1e-12)
    assert n.area_m2 == pytest.approx(4.615e-7, rel=1e-3)
    assert n.second_moment_m4 == pytest.approx(7.464e-14, rel=1e-3)
    # the printed (inconsistent) values are kept only for comparison
    assert n.printed_area_m2 == 4.81e-7 and n.printed_second_moment_m4 == 7.75e-14
    assert n.bending_stiffness_Nm2 == pytest.approx(200e9 * 7.464e-14, rel=1e-3)
    assert n.mass_per_length_kg_m == pytest.approx(8030.0 * 4.615e-7, rel=1e-3)


def test_nitinol_wire_second_moment_is_pi_r4_over_4():
    n = _quiet_needle("nitinol-wire")
    assert n.second_moment_m4 == pytest.approx(math.pi * 0.5e-3**4 / 4.0, rel=1e-12)
    assert n.second_moment_m4 == pytest.approx(4.909e-14, rel=1e-3)
    assert n.area_m2 == pytest.approx(math.pi * 0.5e-3**2, rel=1e-12)
    assert n.length_m == 0.18


def test_cutting_width_defaults_to_outer_diameter():
    n = _quiet_needle("brachytherapy-18G")
    assert n.effective_cutting_width_m == pytest.approx(1.26e-3)
    assert n.bevel_length_m == pytest.approx(1.26e-3 / math.tan(math.radians(20.0)))
    assert _build("needle", cutting_width_m=1e-3).effective_cutting_width_m == 1e-3


def test_brachytherapy_preset_warns_with_printed_values():
    with pytest.warns(PresetWarning) as rec:
        needle_preset("brachytherapy-18G")
    msgs = [str(w.message) for w in rec if issubclass(w.category, PresetWarning)]
    assert any("4.81e-07" in m and "printed A" in m for m in msgs), msgs
    assert any("7.75e-14" in m and "printed I" in m for m in msgs), msgs
    assert any("4.615e-07" in m for m in msgs), msgs


def test_nitinol_preset_warns_with_printed_value():
    with pytest.warns(PresetWarning, match=r"printed I = 1\.962e-13") as rec:
        needle_preset("nitinol-wire")
    assert any("4.909e-14" in str(w.message) for w in rec)


@pytest.mark.parametrize("name", needle_preset_names())
def test_every_needle_preset_warns(name):
    with pytest.warns(PresetWarning, match=name):
        needle_preset(name)


def test_consistent_printed_values_do_not_warn():
    n0 = _build("needle")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        n = _build("needle", printed_area_m2=n0.area_m2 * 1.01,
                   printed_second_moment_m4=n0.second_moment_m4 * 0.99)
    assert n.area_m2 == n0.area_m2


def test_gelatin_table1_preset_warns():
    with pytest.warns(PresetWarning, match="gelatin-table1"):
        t = tissue_preset("gelatin-table1")
    assert t.K_I0_Pa_sqrt_m == 2.707e6


def test_scaled_tissue_preset_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = tissue_preset("gelatin")
    assert t.K_I0_Pa_sqrt_m == 2707.0


def _all_presets():
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PresetWarning)
        out += [needle_preset(n) for n in needle_preset_names()]
        out += [tissue_preset(n) for n in tissue_preset_names()]
    out += [template_preset(), carrier_preset()]
    return out


def test_preset_name_lists():
    assert set(needle_preset_names()) == {"brachytherapy-18G", "nitinol-wire"}
    names = set(tissue_preset_names())
    for base in ("gelatin", "plastisol", "beef"):
        assert base in names and f"{base}-table1" in names


@pytest.mark.parametrize("preset", _all_presets(), ids=lambda p: getattr(p, "name", type(p).__name__))
def test_every_preset_cites_the_paper(preset):
    assert "Khadem" in preset.source
    assert "Table" in preset.source


@pytest.mark.parametrize("name", ["gelatin", "plastisol", "beef"])
def test_scaled_tissue_notes_say_not_from_paper(name):
    assert "NOT from the paper" in tissue_preset(name).notes


def test_table1_notes_say_as_printed():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PresetWarning)
        t = tissue_preset("gelatin-table1")
    assert "As printed" in t.notes
    assert "NOT from the paper" not in t.notes


def test_template_and_carrier_preset_values():
    t = template_preset()
    assert t.stiffness_N_m == 1e8 and t.length_m == 0.02 and t.distance_m == 0.005
    assert t.distributed_stiffness_N_m2 == pytest.approx(5e9)
    assert carrier_preset().mass_kg == 0.045


def test_unknown_needle_preset_lists_valid_names():
    with pytest.raises(ParameterError) as exc:
        needle_preset("no-such-needle")
    msg = str(exc.value)
    assert "no-such-needle" in msg
    for name in needle_preset_names():
        assert name in msg


@pytest.mark.parametrize("bad", ["no-such-tissue", "no-such-table1", "Gelatin", ""])
def test_unknown_tissue_preset_lists_valid_names(bad):
    with pytest.raises(ParameterError) as exc:
        tissue_preset(bad)
    msg = str(exc.value)
    assert repr(bad) in msg
    for name in tissue_preset_names():
        assert name in msg


# ---------------------------------------------------------------------------
# cutting force (needle-id scale) and plausibility check
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("tissue,expected", [("gelatin", 0.1228), ("plastisol", 0.0959)])
def test_cutting_force_reference_numbers(tissue, expected):
    n = _quiet_needle("brachytherapy-18G")
    f = cutting_force_N(5e-3, tissue_preset(tissue), n)
    assert float(f) == pytest.approx(expected, abs=5e-4)


def test_cutting_force_by_hand_and_symmetric_in_velocity():
    n = _quiet_needle("brachytherapy-18G")
    t = tissue_preset("gelatin")
    v = np.array([0.0, 5e-3, -5e-3, 0.1])
    kid = 2707.0 / (1.0 - (np.abs(v) / 0.145) ** 1.117)
    expected = 1.26e-3 * kid**2 / (59.9e3 / (1 - 0.49**2))
    assert cutting_force_N(v, t, n) == pytest.approx(expected, rel=1e-12)
    # grows with speed
    f = cutting_force_N(np.array([1e-3, 1e-2, 1e-1]), t, n)
    assert np.all(np.diff(f) > 0)


@pytest.mark.parametrize("v", [0.145, 0.2, -0.145, np.array([0.01, 0.15])],
                         ids=["V_l", "above", "negative V_l", "array"])
def test_cutting_force_at_or_above_limiting_crack_speed_raises(v):
    n = _quiet_needle("brachytherapy-18G")
    with pytest.raises(ParameterError, match="V_l"):
        cutting_force_N(v, tissue_preset("gelatin"), n)


def _table1_gelatin():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PresetWarning)
        return tissue_preset("gelatin-table1")


def test_check_cutting_force_refuses_table1_forces():
    n = _quiet_needle("brachytherapy-18G")
    t = _table1_gelatin()
    f = cutting_force_N(np.array([1e-3, 5e-3, 1e-2]), t, n)
    assert f.min() > 1e4  # the printed K_I0 gives ~1e5 N
    with pytest.raises(ImplausibleForceError) as exc:
        check_cutting_force(f, t)
    msg = str(exc.value)
    assert "gelatin-table1" in msg and "allow_implausible_force" in msg


def test_check_cutting_force_allow_only_warns():
    n = _quiet_needle("brachytherapy-18G")
    t = _table1_gelatin()
    f = cutting_force_N(np.array([5e-3]), t, n)
    with pytest.warns(ImplausibleForceWarning, match="gelatin-table1"):
        check_cutting_force(f, t, allow=True)  # must not raise


def test_check_cutting_force_accepts_plausible_and_rejects_tiny():
    n = _quiet_needle("brachytherapy-18G")
    t = tissue_preset("gelatin")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_cutting_force(cutting_force_N(np.array([1e-3, 5e-3, 5e-2]), t, n), t)
        check_cutting_force(np.array([]), t)
    with pytest.raises(ImplausibleForceError):
        check_cutting_force(np.array([1e-4]), t)
    with pytest.raises(ImplausibleForceError):
        check_cutting_force(np.array([0.1, 25.0]), t)


# ---------------------------------------------------------------------------
# SimulationSettings
# ---------------------------------------------------------------------------
def test_default_settings():
    s = SimulationSettings()
    assert s.n_modes == 4 and s.step_m == pytest.approx(2e-4)
    assert (s.entry, s.tip_force, s.damping_frame) == ("ramped", "resolved", "body")


@pytest.mark.parametrize("n", [0, 9, -1, 4.0, "4"])
def test_settings_reject_bad_mode_count(n):
    with pytest.raises(ParameterError) as exc:
        SimulationSettings(n_modes=n)
    msg = str(exc.value)
    assert "n_modes" in msg and "1..8" in msg


@pytest.mark.parametrize("n", [1, 8])
def test_settings_accept_mode_count_limits(n):
    assert SimulationSettings(n_modes=n).n_modes == n


@pytest.mark.parametrize("field_name,bad", [
    ("entry", "linear"), ("entry", ""), ("entry", "Ramped"),
    ("tip_force", "fixed"), ("tip_force", "Follower"),
    ("damping_frame", "lab"), ("damping_frame", "Body"),
])
def test_settings_reject_bad_strings(field_name, bad):
    with pytest.raises(ParameterError) as exc:
        SimulationSettings(**{field_name: bad})
    msg = str(exc.value)
    # the message names the physics option (ModelOptions) and the rejected value
    assert f"options.{field_name}" in msg and repr(bad) in msg


@pytest.mark.parametrize("field_name,value", [
    ("entry", "literal"), ("tip_force", "follower"), ("damping_frame", "material"),
])
def test_settings_accept_documented_strings(field_name, value):
    assert getattr(SimulationSettings(**{field_name: value}), field_name) == value


@pytest.mark.parametrize("kw", [
    dict(step_m=0.0), dict(step_m=-1e-4), dict(step_m=0.02), dict(step_m=math.nan), dict(step_m=math.inf),
    dict(grading_first_fraction=0.0), dict(grading_first_fraction=1.5),
    dict(grading_growth=1.0), dict(quadrature_points=1), dict(quadrature_points=9),
    dict(table_step_m=0.0), dict(table_step_m=2e-3),
], ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()))
def test_settings_reject_bad_numbers(kw):
    with pytest.raises(ParameterError, match=next(iter(kw))):
        SimulationSettings(**kw)


def test_settings_refined():
    s = SimulationSettings(step_m=4e-4).refined(2.0)
    assert s.step_m == pytest.approx(2e-4)
    assert s.n_modes == 4


# ---------------------------------------------------------------------------
# known validation gaps (see the report of the test author); remove the marker when fixed
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("n", [0, -3])
def test_settings_reject_non_positive_slope_iterations(n):
    with pytest.raises(ParameterError, match="max_slope_iterations"):
        SimulationSettings(max_slope_iterations=n)


@pytest.mark.parametrize("g", [math.nan, math.inf])
def test_carrier_rejects_non_finite_gravity(g):
    with pytest.raises(ParameterError, match="carrier.gravity_m_s2"):
        CarrierParams(gravity_m_s2=g)
