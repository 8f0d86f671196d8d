"""The replicate test of a nested candidate holds its level on noise that is smooth along depth.

Pure-noise synthetic data: the base model is right, every repeat carries white noise plus a
smooth random bend (the per-insertion tissue scatter of the rig), and the candidate adds a
smooth regressor that is not in the truth.  The known-variance likelihood-ratio test with
AR(1) n_eff (the joint score's) rejects far above its level there; the replicate test must
stay near it, and still find a candidate that is in the truth.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from needle_id.diagnose.replicate import Block, replicate_test
from needle_id.diagnose.structure import effective_sample_size
from needle_id.errors import ParameterError

X = np.linspace(0.0, 1.0, 97)
N_COND, N_REP = 6, 3


def _dataset(rng: np.random.Generator, effect: float = 0.0):
    """Per condition: base regressor, mean curve and repeats (truth: base 1.0 x c, plus ``effect`` x^2)."""
    out = []
    for c in range(N_COND):
        x0 = (1 + 0.3 * c) * X ** 1.5
        truth = x0 + effect * X ** 2
        reps = truth + rng.normal(0, 0.1, (N_REP, 1)) * X ** 2 + rng.normal(0, 0.1, (N_REP, 1)) * X \
            + rng.normal(0, 0.03, (N_REP, X.size))
        out.append((x0, reps))
    return out


def _fits(data):
    """Residuals of the base (one scale over all conditions) and of base + a common x^2 term."""
    y = np.concatenate([r.mean(axis=0) for _, r in data])
    a0 = np.concatenate([x0 for x0, _ in data])[:, None]
    a1 = np.hstack([a0, np.tile(X ** 2, N_COND)[:, None]])
    r0 = y - a0 @ np.linalg.lstsq(a0, y, rcond=None)[0]
    r1 = y - a1 @ np.linalg.lstsq(a1, y, rcond=None)[0]
    return r0.reshape(N_COND, -1), r1.reshape(N_COND, -1)


def _p_values(data):
    r0, r1 = _fits(data)
    blocks = [[Block(1.0, r0[c], r0[c] - r1[c], rep - rep.mean(axis=0))] for c, (_, rep) in enumerate(data)]
    p_rep = replicate_test(blocks, 1).p
    sig2 = np.mean([rep.std(axis=0, ddof=1) ** 2 for _, rep in data])
    n_eff = sum(effective_sample_size(r) for r in r0)
    lr = n_eff / r0.size * (np.sum(r0 ** 2) - np.sum(r1 ** 2)) / sig2
    return p_rep, float(stats.chi2.sf(lr, 1))


def test_false_positive_rate_near_nominal_on_smooth_repeat_noise():
    rng = np.random.default_rng(11)
    p = np.array([_p_values(_dataset(rng)) for _ in range(400)])
    rate_rep, rate_known = np.mean(p[:, 0] < 0.05), np.mean(p[:, 1] < 0.05)
    # binomial sd at 5 % over 400 trials: 1.1 %; the known-variance test is the mechanism of none-b4
    assert 0.02 <= rate_rep <= 0.085, rate_rep
    assert rate_known > 0.3, rate_known


def test_finds_an_effect_that_is_there():
    rng = np.random.default_rng(12)
    p = np.array([_p_values(_dataset(rng, effect=1.0))[0] for _ in range(50)])
    assert np.mean(p < 0.01) > 0.9


def test_no_degrees_of_freedom_or_bad_shapes():
    b = Block(1.0, np.ones(5), np.ones(5), np.zeros((1, 5)))
    assert replicate_test([[b]], 1) is None                # one repeat: no repeat noise to test against
    with pytest.raises(ParameterError):
        replicate_test([[Block(1.0, np.ones(5), np.ones(4), np.zeros((3, 5)))]], 1)
    with pytest.raises(ParameterError):
        replicate_test([[b]], 0)
