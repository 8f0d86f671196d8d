"""The tie test of two held-out-equivalent candidates holds its level on smooth repeat noise.

The pure-noise model of ``tests/test_diagnose_replicate.py`` with two nested one-parameter
candidates (a common smooth shape added to the base) and the diagnosis' tie pipeline
(``needle_id.diagnose.attribution``): both orderings' ``_apart_p(x, y)``, the calibration
deviance test (``heldout_test`` on the calibration blocks of ``x`` against ``y``)
Fisher-combined with the held-out test of ``x`` against ``y``, with ``y``'s prediction error
through its Jacobian or, where that is not available, taken as exact; ``chosen`` is the order
with the smaller one-sided p (``_choose_among``; was: the smaller delta-BIC, at equal ``dk``
the larger replicate ``T^2`` against the base, kept as ``*_bic`` for comparison), and the
diagnosis doubles its p for the choice on every path (``_selected_p``).
``benchmarks/tie_level.py`` measures the same over 8000 trials; docs/diagnosis.md, section 3.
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


def _ordered(cal, held, x, y) -> dict[str, float]:
    """The one-sided tests of ``x`` better than ``y`` (``y`` with its Jacobian), as ``attribution._apart_p``."""
    cb = _blocks(cal, x, y)
    ct = heldout_test(cb)
    hb = _blocks(held, x, y)
    hj, hx = heldout_test(hb, cb), heldout_test(hb)
    assert hj.reference_variance is not None and hx.reference_variance is None
    return dict(p=combined_p(ct.p, hj.p), p_exact=combined_p(ct.p, hx.p), p_cal=ct.p, p_ho=hj.p,
                p_cal_jac=heldout_test(cb, cb).p, gain=ct.gain)


def _one(p: float | None) -> float:
    return 1.0 if p is None or not np.isfinite(p) else float(p)


def tie_trial(rng: np.random.Generator, pair: tuple[np.ndarray, np.ndarray], effect: np.ndarray | None,
              decision: bool = True) -> dict[str, float]:
    """One draw of the tie pipeline, both orderings of the pair tested (``attribution._choose_among``).

    The diagnosis' choice (now): the order with the smaller one-sided p (``max_y p_xy`` minimised over two
    candidates; exact ties by the BIC), made on each path by that path's own p.  Keys: ``p`` (the tie p of
    that choice as the diagnosis computes it, one-sided before the doubling, the held-out half with the
    other's prediction error), ``p_exact`` (the other's prediction taken as exact, the order chosen by these
    p), ``p_cal`` (the calibration half alone, chosen by it), ``p_ho``, ``p_cal_jac`` (the held-out half and
    the calibration half with the other's refit error through its Jacobian, in the order of ``p``),
    ``chose_a``; the same with the suffix ``_bic`` for the BIC's choice (before: the smaller delta-BIC, the
    larger replicate ``T^2``); ``both_sig`` (both candidates pass the decision test at 1 %; only with
    ``decision``), ``cal_better`` (the BIC's pick is the better by the calibration deviance), ``agree`` (the
    two choices agree)."""
    cal, held = _data(rng, effect)
    base = _fit(cal, None)
    fa, fb = _fit(cal, pair[0]), _fit(cal, pair[1])
    rt = [replicate_test(_blocks(cal, f, base), 1) for f in (fa, fb)]
    both = float("nan")
    if decision:
        ps = [combined_p(r.p, heldout_test(_blocks(held, f, base), _blocks(cal, f, base)).p)
              for r, f in zip(rt, (fa, fb))]
        both = float(max(ps) < 0.01)
    ab, ba = _ordered(cal, held, fa, fb), _ordered(cal, held, fb, fa)
    bic_a = rt[0].t2 >= rt[1].t2                       # the smaller delta-BIC = dk log N - T^2 at equal dk
    out = dict(both_sig=both, chose_a_bic=float(bic_a), cal_better=float((ab if bic_a else ba)["gain"] > 0))
    for k in ("p", "p_exact", "p_cal", "p_ho", "p_cal_jac"):
        out[k + "_bic"] = (ab if bic_a else ba)[k]
    for k in ("p", "p_exact", "p_cal"):
        pa, pb = _one(ab[k]), _one(ba[k])
        test_a = pa < pb or (pa == pb and bic_a)         # the smaller one-sided p; exact ties by the BIC
        out[k] = min(pa, pb)
        if k == "p":
            out["chose_a"] = float(test_a)
            out["agree"] = float(test_a == bic_a)
            out["p_ho"], out["p_cal_jac"] = (ab if test_a else ba)["p_ho"], (ab if test_a else ba)["p_cal_jac"]
    return out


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
    # 5 repeats.  Measured over 8000 trials (benchmarks/tie_level.py), at 5 % / 1 %, the order picked by the BIC
    # (before): the one-sided tie test 4.25 / 0.45 %, doubled 2.04 / 0.19 %; its calibration half alone 7.7 /
    # 0.96 % (selected: the BIC picks the calibration better one in 75 %); with the other's held-out prediction
    # taken as exact 7.35 / 1.34 %, doubled 3.74 / 0.47 %.  The diagnosis now picks the order by the tests' own
    # smaller one-sided p and doubles it (the two-sided test): held to the same bounds as the BIC's doubled p.
    # Binomial sd over 1200 trials: 0.63 % at 5 %, so 6.3 % (2 sd) separates the liberal ones from the others
    old, model.N_REP = model.N_REP, 5
    try:
        rng = np.random.default_rng(41)
        a, b = PAIRS["symmetric"]
        t = [tie_trial(rng, (a, b), 0.02 * equal_effect(a, b), decision=False) for _ in range(1200)]
    finally:
        model.N_REP = old

    def col(k: str) -> np.ndarray:
        return np.array([x[k] for x in t])

    def doubled(k: str) -> np.ndarray:
        return np.array([_selected_p(x) for x in col(k)])

    # the BIC's order (before): the one-sided test held its level on this exchangeable pair
    assert np.mean(col("p_bic") < 0.05) <= 0.063, np.mean(col("p_bic") < 0.05)
    assert np.mean(col("p_bic") < 0.01) <= 0.016, np.mean(col("p_bic") < 0.01)
    assert np.mean(doubled("p_bic") < 0.05) <= 0.035                            # ~2 %
    # the diagnosis' now: the order by the tests, doubled (~2 %), and its fallbacks
    assert np.mean(doubled("p") < 0.05) <= 0.035, np.mean(doubled("p") < 0.05)
    assert np.mean(doubled("p") < 0.01) <= 0.016, np.mean(doubled("p") < 0.01)
    assert np.mean(doubled("p_exact") < 0.05) <= 0.063, np.mean(doubled("p_exact") < 0.05)
    assert np.mean(doubled("p_cal") < 0.05) <= 0.063, np.mean(doubled("p_cal") < 0.05)
    for k in ("p_exact_bic", "p_cal_bic"):
        assert np.mean(doubled(k) < 0.05) <= 0.063, (k, np.mean(doubled(k) < 0.05))
    # the mechanism the doubling guards against: the selected one-sided p without the other's prediction error
    assert np.mean(col("p_exact_bic") < 0.05) > 0.055, np.mean(col("p_exact_bic") < 0.05)
    assert np.mean(col("p_cal_bic") < 0.05) > 0.055, np.mean(col("p_cal_bic") < 0.05)
    # the test's order is its own smaller one-sided p: never above the BIC order's
    assert np.all(col("p") <= col("p_bic") + 1e-15)
