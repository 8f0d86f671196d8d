"""The candidate-effect catalogue: null-value equivalence, forms, names."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from needle_id.diagnose.effects import CATALOGUE, get_effects, implemented_effects, pending_effects
from needle_id.diagnose.model_adapter import ExtendedModel, ModelSpec
from needle_id.errors import ParameterError
from needle_id.identify.problem import InsertionCondition
from needle_id.model import SimulationSettings
from needle_id.params import needle_preset, template_preset, tissue_preset

FREE = ("stiffness_Ks_N_m2", "damping_Cs_Ns_m2")


@pytest.fixture(scope="module")
def spec() -> ModelSpec:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        n = needle_preset("brachytherapy-18G")
    return ModelSpec(n, tissue_preset("gelatin"), FREE, SimulationSettings(n_modes=4, step_m=5e-4),
                     template=template_preset())


CONDS = (InsertionCondition("v20-rot30", 0.02, 0.06, (0.03,)), InsertionCondition("v05-tpl", 0.005, 0.06, (), True))
GRID = np.arange(3e-3, 0.06, 1e-3)


def _vals(spec):
    return [getattr(spec.tissue, f) for f in FREE]


@pytest.mark.parametrize("name", [e.name for e in implemented_effects()])
def test_null_value_reproduces_the_base_model_exactly(spec, name):
    e = CATALOGUE[name]
    base, ext = ExtendedModel(spec), ExtendedModel(spec, (e,))
    for c in CONDS:
        a = base.predict(_vals(spec), {}, c, GRID)
        b = ext.predict(_vals(spec), e.null_values, c, GRID)
        assert np.array_equal(a, b), name


@pytest.mark.parametrize("name", [e.name for e in implemented_effects()])
def test_away_from_null_the_effect_changes_the_prediction(spec, name):
    e = CATALOGUE[name]
    vals = {p.name: (p.choices[0] if p.discrete else p.null + 0.5 * (p.bounds[1] - p.null)) for p in e.parameters}
    change = 0.0
    for c in CONDS:        # template_clearance acts only with the template
        a = ExtendedModel(spec).predict(_vals(spec), {}, c, GRID)
        b = ExtendedModel(spec, (e,)).predict(_vals(spec), vals, c, GRID)
        change = max(change, np.max(np.abs(a - b)))
    assert change > 1e-7, name


def test_measurement_transforms_have_their_analytic_form(spec):
    c = CONDS[0]
    base = ExtendedModel(spec)
    sim = base.simulate(_vals(spec), {}, c)
    w = lambda d: sim.tip_deflection_at_depth(d)          # noqa: E731
    s = ExtendedModel(spec, (CATALOGUE["camera_scale"],)).predict(_vals(spec), {"camera_scale_error": 0.04}, c, GRID)
    np.testing.assert_allclose(s, 1.04 * w(GRID / 1.04), atol=1e-9)
    tau = 0.1
    k = ExtendedModel(spec, (CATALOGUE["clock_offset"],)).predict(_vals(spec), {"clock_offset_s": tau}, c, GRID)
    inside = GRID > 3e-3 + 0.02 * tau + 1e-3
    np.testing.assert_allclose(k[inside], w(GRID[inside] - 0.02 * tau), atol=1e-9)
    th = 0.01
    r = ExtendedModel(spec, (CATALOGUE["camera_rotation"],)).predict(_vals(spec), {"camera_rotation_rad": th}, c, GRID)
    np.testing.assert_allclose(r, w(GRID) + th * GRID, atol=2e-6)   # small-angle form w + theta d


def test_catalogue_covers_the_classes_and_every_effect_is_well_formed():
    assert {"camera_scale", "camera_rotation", "clock_offset", "mode_count", "follower_tip_force",
            "material_damping", "insertion_friction", "torsion_lag", "tissue_gradient", "tissue_layer",
            "pre_curvature", "template_clearance", "strain_stiffening", "sls_springs"} == {
                e.name for e in implemented_effects()}
    assert not pending_effects()
    for e in CATALOGUE.values():
        assert 1 <= len(e.parameters) <= 3
        assert e.reference.startswith("docs/diagnosis.md#")
        for p in e.parameters:
            assert p.bounds[0] <= p.null <= p.bounds[1] and p.unit
        if not e.implemented:
            assert e.planned_form


def test_effect_names_unknown_and_pending():
    with pytest.raises(ParameterError, match="unknown effect.*'bogus'.*camera_scale"):
        get_effects("camera_scale,bogus")
    eff, msgs = get_effects("camera_scale,sls_springs")
    assert [e.name for e in eff] == ["camera_scale", "sls_springs"] and msgs == []
    assert len(get_effects(None)[0]) == len(implemented_effects())
