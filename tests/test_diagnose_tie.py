"""The tie test of two held-out-equivalent candidates holds its level on smooth repeat noise.

The pure-noise model of ``tests/test_diagnose_replicate.py`` with two nested one-parameter
candidates (a common smooth shape added to the base) and the diagnosis' tie pipeline
(``needle_id.diagnose.attribution``): ``chosen`` is the one with the smaller delta-BIC (at
equal ``dk`` the larger replicate ``T^2`` against the base), then ``_apart_p(chosen, other)``,
the calibration deviance test (``heldout_test`` on the calibration blocks of ``chosen``
against ``other``) Fisher-combined with the held-out test of ``chosen`` against ``other``,
with the other's prediction error through its Jacobian or, where that is not available,
taken as exact; the diagnosis doubles the p for the selection on every path (``_selected_p``).  ``benchmarks/tie_level.py``
measures the same over 8000 trials; docs/diagnosis.md, section 3.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import test_diagnose_replicate as model

from needle_id.diagnose.attribution import _selected_p
from needle_id.diagnose.replicate import Block, combined_p, heldout_test, replicate_test

X = model.X
_B = X ** 1.5


def _orth(v: np.ndarray, *basis: np.ndarray) -> np.ndarray:
    """``v`` made orthogonal to ``basis`` on the grid, unit norm."""
    q = np.linalg.qr(np.column_stack(basis))[0]
    v = v - q @ (q.T @ v)
    return v / np.linalg.norm(v)


def _pairs() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The candidate pairs (shape a, shape b), both orthogonal to the base shape ``x^1.5``, a's peak 1."""
    # symmetric: a, b = n +- 0.6 m, m orthogonal to x^1.5 and to the repeats' smooth bends (x, x^2): the
    # reflection m -> -m swaps a and b and leaves the base, the noise and n (the "equal" effect) unchanged,
    # so under both nulls the two candidates are exchangeable (the BIC's pick a fair coin)
    n = _orth(X ** 2, _B)
    m = _orth(np.sin(2 * np.pi * X), _B, X, X ** 2)
    a, b = n + 0.6 * m, n - 0.6 * m
    sym = (a / np.abs(a).max(), b / np.abs(a).max())
    # step: x^2 against a smooth step at 60 % of the depth (a "layer"), each peak 1; not exchangeable (the
    # bends' noise lies 3x more along a)
    a, b = _orth(X ** 2, _B), _orth(1.0 / (1.0 + np.exp(-(X - 0.6) / 0.05)), _B)
    return {"symmetric": sym, "step": (a / np.abs(a).max(), b / np.abs(b).max())}


PAIRS = _pairs()


def equal_effect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The effect both candidates explain equally, ``a/|a| + b/|b|`` at peak 1: orthogonal to the base shape, it
    leaves the base scale unmoved and each candidate's misfit the same vector in every condition."""
    v = a / np.linalg.norm(a) + b / np.linalg.norm(b)
    return v / np.abs(v).max()


def _data(rng: np.random.Generator, effect: np.ndarray | None):
    """Calibration and held-out (x0, repeats) of the pure-noise model, ``effect`` added to every repeat."""
    cal = model._dataset(rng)
    held = model._dataset(rng, 0.0, model.N_HELD, first=model.N_COND)
    if effect is not None:
        cal = [(x0, r + effect) for x0, r in cal]
        held = [(x0, r + effect) for x0, r in held]
    return cal, held


def _fit(cal, shape: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """(coefficients, shape) of the base (one common scale) plus a common ``shape`` term, on the means."""
    y = np.concatenate([r.mean(axis=0) for _, r in cal])
    a = np.concatenate([x0 for x0, _ in cal])[:, None]
    if shape is not None:
        a = np.hstack([a, np.tile(shape, len(cal))[:, None]])
    return np.linalg.lstsq(a, y, rcond=None)[0], shape


def _pred(fit, x0: np.ndarray) -> np.ndarray:
    beta, shape = fit
    return beta[0] * x0 + (beta[1] * shape if shape is not None else 0.0)


def _blocks(data, x, y) -> list[list[Block]]:
    """Blocks of fit ``x`` against the reference ``y``, with the reference's (exact) Jacobian."""
    out = []
    for x0, rep in data:
        mean = rep.mean(axis=0)
        jac = x0[:, None] if y[1] is None else np.column_stack([x0, y[1]])
        out.append([Block(1.0, mean - _pred(y, x0), _pred(x, x0) - _pred(y, x0), rep - mean, jac)])
    return out


def tie_trial(rng: np.random.Generator, pair: tuple[np.ndarray, np.ndarray], effect: np.ndarray | None,
              decision: bool = True) -> dict[str, float]:
    """One draw of the tie pipeline.  Keys: ``p`` (the tie p as the diagnosis computes it, the held-out half with
    the other's prediction error), ``p_exact`` (the other's prediction taken as exact, before the selection's
    doubling), ``p_cal``, ``p_ho`` (the halves), ``p_cal_jac`` (the calibration half with the other's refit
    error through its Jacobian), ``both_sig`` (both candidates pass the decision test at 1 %; only with
    ``decision``), ``chose_a``, ``cal_better`` (the pick is the better by the calibration deviance)."""
    cal, held = _data(rng, effect)
    base = _fit(cal, None)
    fa, fb = _fit(cal, pair[0]), _fit(cal, pair[1])
    rt = [replicate_test(_blocks(cal, f, base), 1) for f in (fa, fb)]
    both = float("nan")
    if decision:
        ps = [combined_p(r.p, heldout_test(_blocks(held, f, base), _blocks(cal, f, base)).p)
              for r, f in zip(rt, (fa, fb))]
        both = float(max(ps) < 0.01)
    chose_a = rt[0].t2 >= rt[1].t2                     # the smaller delta-BIC = dk log N - T^2 at equal dk
    chosen, other = (fa, fb) if chose_a else (fb, fa)
    cb = _blocks(cal, chosen, other)
    ct = heldout_test(cb)
    hb = _blocks(held, chosen, other)
    hj, hx = heldout_test(hb, cb), heldout_test(hb)
    assert hj.reference_variance is not None and hx.reference_variance is None
    return dict(p=combined_p(ct.p, hj.p), p_exact=combined_p(ct.p, hx.p), p_cal=ct.p, p_ho=hj.p,
                p_cal_jac=heldout_test(cb, cb).p, both_sig=both, chose_a=float(chose_a),
                cal_better=float(ct.gain > 0))


def test_selected_p_doubles_and_caps():
    assert _selected_p(None) is None
    assert _selected_p(0.004) == pytest.approx(0.008)
    assert _selected_p(0.7) == 1.0
    # the Bonferroni bound it stands for: the smaller of two exchangeable one-sided p-values, doubled, holds alpha
    rng = np.random.default_rng(2)
    z = rng.normal(size=20000)
    p_min = np.minimum(stats.norm.sf(z), stats.norm.cdf(z))
    assert np.mean(p_min < 0.05) > 0.09                                   # selected one-sided: twice its level
    assert abs(np.mean(np.array([_selected_p(p) for p in p_min]) < 0.05) - 0.05) < 0.006


def test_tie_test_holds_its_level_when_both_candidates_explain_equally():
    # the symmetric pair under the "equal" null (both candidates explain the same effect equally, exchangeable),
    # 5 repeats.  Measured over 8000 trials (benchmarks/tie_level.py), at 5 % / 1 %: the one-sided tie test (the
    # diagnosis' before it doubled on every path) 4.25 / 0.45 %, doubled (the diagnosis' now) 2.04 / 0.19 %; its calibration half alone 7.7 / 0.96 % (selected: the BIC picks the calibration
    # better one in 75 %); with the other's held-out prediction taken as exact 7.35 / 1.34 %, doubled 3.74 / 0.47 %.
    # Binomial sd over 1200 trials: 0.63 % at 5 %, so 6.3 % (2 sd) separates the liberal ones from the others
    old, model.N_REP = model.N_REP, 5
    try:
        rng = np.random.default_rng(41)
        a, b = PAIRS["symmetric"]
        t = [tie_trial(rng, (a, b), 0.02 * equal_effect(a, b), decision=False) for _ in range(1200)]
    finally:
        model.N_REP = old
    p = np.array([x["p"] for x in t])
    p_exact = np.array([x["p_exact"] for x in t])
    p_cal = np.array([x["p_cal"] for x in t])
    assert np.mean(p < 0.05) <= 0.063, np.mean(p < 0.05)
    assert np.mean(p < 0.01) <= 0.016, np.mean(p < 0.01)
    assert np.mean(np.array([_selected_p(x) for x in p]) < 0.05) <= 0.035      # the diagnosis' (doubled): ~2 %
    exact_new = np.array([_selected_p(x) for x in p_exact])
    assert np.mean(exact_new < 0.05) <= 0.063, np.mean(exact_new < 0.05)
    assert np.mean(np.array([_selected_p(x) for x in p_cal]) < 0.05) <= 0.063
    # the mechanism the doubling guards against: the selected one-sided p without the other's prediction error
    assert np.mean(p_exact < 0.05) > 0.055, np.mean(p_exact < 0.05)
    assert np.mean(p_cal < 0.05) > 0.055, np.mean(p_cal < 0.05)
