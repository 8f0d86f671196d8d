"""Several friction trials: run_friction combines them all (issue 9), not only the first."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from needle_id.identify import fit_lugre
from needle_id.identify.runners import combine_friction_fits

from test_identify_friction import MASS, friction_test


def test_combined_friction_is_the_trial_mean_with_the_between_trial_error():
    fits = [fit_lugre(*friction_test(s, fs=250.0, duration=125.0), carrier_mass_kg=MASS) for s in (11, 12)]
    # a second trial of a phantom whose friction is 6 % higher (trial-to-trial scatter)
    p1 = tuple(dataclasses.replace(p, value=p.value * 1.06) if p.value is not None and p.name in
               ("coulomb_N_m", "viscous_Ns_m2") else p for p in fits[1].parameters)
    fits[1] = dataclasses.replace(fits[1], parameters=p1)
    comb = combine_friction_fits(fits)
    one = combine_friction_fits(fits[:1])          # one trial: same numbers, an honest note
    for p, q in zip(one.parameters, fits[0].parameters):
        assert (p.value, p.stderr, p.ci95, p.identifiable) == (q.value, q.stderr, q.ci95, q.identifiable)
        if q.value is not None and q.identifiable:
            assert "one friction trial" in p.note and "trial-to-trial scatter" in p.note
        else:
            assert p.note == q.note
    for name in ("coulomb_N_m", "viscous_Ns_m2"):
        a, b = (next(p for p in f.parameters if p.name == name) for f in fits)
        c = next(p for p in comb.parameters if p.name == name)
        assert c.value == pytest.approx(0.5 * (a.value + b.value))
        between = abs(a.value - b.value) / math.sqrt(2) / math.sqrt(2)     # sd (ddof 1) / sqrt(n)
        assert c.stderr >= between * (1 - 1e-12)
        assert c.stderr >= math.sqrt((a.stderr**2 + b.stderr**2) / 2 / 2) * (1 - 1e-12)
        assert "mean of 2 friction trials" in c.note
    lp = comb.lugre_params()
    assert lp.coulomb_N_m == pytest.approx(np.mean([f.lugre_params().coulomb_N_m for f in fits]), rel=1e-9)
