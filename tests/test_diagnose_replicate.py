"""The replicate test of a nested candidate holds its level on noise that is smooth along depth.

Pure-noise synthetic data: the base model is right, every repeat carries white noise plus a
smooth random bend (the per-insertion tissue scatter of the rig), and the candidate adds a
smooth regressor that is not in the truth.  The known-variance likelihood-ratio test with
AR(1) n_eff (the joint score's) rejects far above its level there; the replicate test must
stay near it, and still find a candidate that is in the truth.  The same holds for the
held-out test (the candidate's prediction change on held-out conditions against their own
repeats) and for the decision rule's Fisher combination of the two.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from needle_id.diagnose.replicate import Block, combined_p, heldout_test, replicate_test
from needle_id.diagnose.structure import effective_sample_size
from needle_id.errors import ParameterError

X = np.linspace(0.0, 1.0, 97)
N_COND, N_REP = 6, 4
N_HELD = 4      # held-out conditions (the harness: 6 calibration, 4 held out, 4 repeats; was 3)


def _dataset(rng: np.random.Generator, effect: float = 0.0, n_cond: int = N_COND, first: int = 0):
    """Per condition: base regressor, mean curve and repeats (truth: base 1.0 x c, plus ``effect`` x^2)."""
    out = []
    for c in range(first, first + n_cond):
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


def _decision_p(rng: np.random.Generator, effect: float = 0.0, reference_error: bool = True):
    """(calibration replicate p, held-out p, combined p) of the x^2 candidate on one synthetic dataset.

    ``reference_error``: the held-out test with the reference's prediction error (the base fit's exact
    Jacobian, its regressor ``x0``), as the diagnosis runs it; False: the reference taken as exact."""
    cal, held = _dataset(rng, effect), _dataset(rng, effect, N_HELD, first=N_COND)
    y = np.concatenate([r.mean(axis=0) for _, r in cal])
    a0 = np.concatenate([x0 for x0, _ in cal])[:, None]
    a1 = np.hstack([a0, np.tile(X ** 2, N_COND)[:, None]])
    b0, b1 = np.linalg.lstsq(a0, y, rcond=None)[0], np.linalg.lstsq(a1, y, rcond=None)[0]
    r0, r1 = (y - a0 @ b0).reshape(N_COND, -1), (y - a1 @ b1).reshape(N_COND, -1)
    blocks = [[Block(1.0, r0[c], r0[c] - r1[c], rep - rep.mean(axis=0), x0[:, None])]
              for c, (x0, rep) in enumerate(cal)]
    p_cal = replicate_test(blocks, 1).p
    hb = []
    for x0, rep in held:
        p0, p1 = b0[0] * x0, b1[0] * x0 + b1[1] * X ** 2
        hb.append([Block(1.0, rep.mean(axis=0) - p0, p1 - p0, rep - rep.mean(axis=0), x0[:, None])])
    ht = heldout_test(hb, blocks if reference_error else None)
    assert (ht.reference_variance is not None) == reference_error
    p_ho = ht.p
    return p_cal, p_ho, combined_p(p_cal, p_ho)


def test_decision_rule_level_and_power_on_smooth_repeat_noise():
    rng = np.random.default_rng(13)
    p = np.array([_decision_p(rng) for _ in range(400)])
    # binomial sd over 400 trials: 1.1 % at 5 %, 0.5 % at 1 %; the held-out test is one-sided.
    # Measured over 8000 trials (benchmarks/decision_level.py; sd 0.24 % at 5 %, 0.11 % at 1 %), at 3 / 4 / 5
    # repeats: calibration 4.1 / 4.3 / 4.4 % at 5 %, 0.71 / 0.85 / 0.80 % at 1 % (6.6 % at 5 % at 3 repeats with
    # sum(m_c - 1) dof instead of Satterthwaite's); held out, with the reference's prediction error in its
    # variance, 2.1 / 2.1 / 2.2 % at 5 % and 0.26 / 0.35 / 0.45 % at 1 % (was 7.7 / 8.1 / 8.2 % and 2.3 / 3.0 /
    # 3.4 % with the reference taken as exact); combined 1.6 / 1.8 / 1.8 % at 5 %, 0.16 / 0.19 / 0.27 % at 1 %
    # (was 4.6 / 5.3 / 5.5 %, 0.96 / 1.23 / 1.81 %).  Conservative: the reference-error part is the
    # unconditional variance of the reference's error, and the candidate's change u is correlated with it
    # (the -u.u of the gain takes part of it back).  The lower bounds were 2 % for the held-out and the combined
    # test at 5 % (a level near nominal); with the reference error both are ~2 % at 5 %, so they are now 0.5 %
    # (not degenerate); the upper bounds are kept
    assert 0.005 <= np.mean(p[:, 1] < 0.05) <= 0.10, np.mean(p[:, 1] < 0.05)
    assert 0.005 <= np.mean(p[:, 2] < 0.05) <= 0.085, np.mean(p[:, 2] < 0.05)
    assert np.mean(p[:, 2] < 0.01) <= 0.025, np.mean(p[:, 2] < 0.01)
    rng = np.random.default_rng(14)
    pe = np.array([_decision_p(rng, effect=0.5) for _ in range(100)])
    assert np.mean(pe[:, 2] < 0.01) > 0.9, np.mean(pe[:, 2] < 0.01)


@pytest.mark.parametrize("n_rep", [4, 5])
def test_heldout_test_holds_its_level_with_the_reference_error(n_rep):
    # the held-out test taking the reference's held-out prediction as exact rejected 3.0 / 3.4 % at 1 % and
    # 8.1 / 8.2 % at 5 % at 4 / 5 repeats (8000 trials): a candidate whose refit corrects the reference's own
    # calibration error "predicts better" under the null.  With that error in the variance it is at or below
    # nominal.  Binomial sd over 1500 trials: 0.26 % at 1 %, 0.56 % at 5 %, so 2 % and 6.5 % separate the two
    global N_REP
    old, N_REP = N_REP, n_rep
    try:
        rng = np.random.default_rng(21)
        p = np.array([_decision_p(rng)[1] for _ in range(1500)])
        rng = np.random.default_rng(21)
        p_exact = np.array([_decision_p(rng, reference_error=False)[1] for _ in range(300)])
    finally:
        N_REP = old
    assert np.mean(p < 0.01) <= 0.02, np.mean(p < 0.01)
    assert np.mean(p < 0.05) <= 0.065, np.mean(p < 0.05)
    # the same draws, reference taken as exact: liberal (the mechanism the test guards against)
    assert np.mean(p_exact < 0.05) > 0.05, np.mean(p_exact < 0.05)


def test_heldout_test_without_jacobian_falls_back():
    # a block without the reference's Jacobian: the reference is taken as exact, and the result says so
    rng = np.random.default_rng(3)
    d = rng.normal(size=(4, 5))
    h = [[Block(1.0, np.ones(5), 0.1 * np.ones(5), d - d.mean(axis=0), np.ones((5, 1)))]]
    c = [[Block(1.0, np.ones(5), np.ones(5), d - d.mean(axis=0))]]
    assert heldout_test(h, c).reference_variance is None
    assert heldout_test(h, c).variance == heldout_test(h).variance
    c = [[Block(1.0, np.ones(5), np.ones(5), d - d.mean(axis=0), np.ones((5, 1)))]]
    full = heldout_test(h, c)
    assert full.reference_variance > 0 and full.variance > heldout_test(h).variance
    with pytest.raises(ParameterError):
        heldout_test(h, [[Block(1.0, np.ones(5), np.ones(5), d, np.ones((5, 2)))]])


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
