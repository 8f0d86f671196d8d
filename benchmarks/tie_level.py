"""Level and power of the diagnosis' tie test (chosen candidate told apart from another) on pure noise.

    nice -n 10 python benchmarks/tie_level.py [--repeats 4,5] [--trials 8000]

The pure-noise model of ``tests/test_diagnose_replicate.py`` (6 calibration and 4 held-out
conditions, each repeat bent by a random smooth curve plus white noise, the base a common
scale of ``(1 + 0.3 c) x^1.5``) with ``--repeats`` repeats per condition, and two nested
one-parameter candidates, each a common smooth shape added to the base: ``a`` (``x^2``) and
``b`` (a smooth step at 60 % of the depth, a "layer"), both made orthogonal to ``x^1.5`` on
the grid and scaled to a peak of 1 (so the base's scale is fitted the same with either, and
an effect in their span changes no condition's base fit).

The pipeline is the diagnosis' (``needle_id.diagnose.attribution``): each candidate's
decision test against the base (calibration replicate test, held-out test with the base's
Jacobian, Fisher-combined); of the two, ``chosen`` is the one with the smaller delta-BIC
(``dk log N - T^2``, equal ``dk``: the larger replicate ``T^2``); then the tie test
``_apart_p(chosen, other)``: a calibration deviance test (``heldout_test`` on the
calibration blocks of ``chosen`` against ``other``, the other's in-sample fit taken as
exact) and the held-out test of ``chosen`` against ``other`` (with the other's Jacobian,
``[x0, its shape]``, and the calibration blocks: its own prediction error counted; and,
for comparison, without: its prediction taken as exact), Fisher-combined.  "told apart" is
``p < alpha``.

Nulls (both candidates equally good, so any "told apart" is false):
``base``: the truth is the base, both candidates at their null;
``equal``: the truth is the base plus 0.5 x ``(a/|a| + b/|b|)`` scaled to a peak of 1, which
each candidate explains equally (the same misfit vector in every condition, calibration and
held out, the base's scale unmoved; only the noise each one's fit absorbs differs, O(sigma^2)).
Power: the truth is the base plus ``s a`` (``a`` right; ``s`` = 0.2, 0.5, the units of the
decision benchmark's effect): the rate of ``chosen = a`` and told apart at 1 %.

Printed per repeat count and column: the rate at 5 % / 1 % of the tie test as the diagnosis
computed it before (``old``: the one-sided p of "chosen better", although ``chosen`` is the
better of the two by the calibration data) and now (``new``: ``min(1, 2 p)``, the Bonferroni
bound over the two orderings, valid whatever picked the order;
``needle_id.diagnose.attribution._selected_p``).  ``equal | both sig.``: the same, over the
trials where both candidates pass the decision test at 1 % (where the diagnosis runs the tie
test).  Binomial sd of a rate ``a`` over ``n`` trials: ``sqrt(a (1 - a) / n)``, 0.24 % at
5 % and 0.11 % at 1 % over 8000.  docs/diagnosis.md, section 3 ("tie").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import test_diagnose_replicate as model  # noqa: E402  (the pure-noise model of the level test)

from needle_id.diagnose.attribution import _selected_p  # noqa: E402
from needle_id.diagnose.replicate import Block, combined_p, heldout_test, replicate_test  # noqa: E402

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
    # bends' noise lies 3x more along a), so the BIC's pick mostly goes by the noise, not by the draw
    a, b = _orth(X ** 2, _B), _orth(1.0 / (1.0 + np.exp(-(X - 0.6) / 0.05)), _B)
    return {"symmetric": sym, "step": (a / np.abs(a).max(), b / np.abs(b).max())}


PAIRS = _pairs()
SHAPE_A, SHAPE_B = PAIRS["symmetric"]


def _equal(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The effect both candidates explain equally: ``a/|a| + b/|b|``, peak 1."""
    v = a / np.linalg.norm(a) + b / np.linalg.norm(b)
    return v / np.abs(v).max()


def _data(rng: np.random.Generator, effect: np.ndarray | None):
    """Calibration and held-out (x0, repeats) of the pure-noise model, plus the effect ``effect`` in every repeat."""
    cal = model._dataset(rng)
    held = model._dataset(rng, 0.0, model.N_HELD, first=model.N_COND)
    if effect is not None:
        cal = [(x0, r + effect) for x0, r in cal]
        held = [(x0, r + effect) for x0, r in held]
    return cal, held


def _fit(cal, shape: np.ndarray | None):
    """Coefficients of the base (one common scale) plus a common ``shape`` term, least squares on the means."""
    y = np.concatenate([r.mean(axis=0) for _, r in cal])
    a = np.concatenate([x0 for x0, _ in cal])[:, None]
    if shape is not None:
        a = np.hstack([a, np.tile(shape, len(cal))[:, None]])
    return np.linalg.lstsq(a, y, rcond=None)[0]


def _pred(beta: np.ndarray, x0: np.ndarray, shape: np.ndarray | None) -> np.ndarray:
    return beta[0] * x0 + (beta[1] * shape if shape is not None else 0.0)


def _jac(x0: np.ndarray, shape: np.ndarray | None) -> np.ndarray:
    """A fit's sensitivity of its prediction to its free parameters (exact: the model is linear)."""
    return x0[:, None] if shape is None else np.column_stack([x0, shape])


def _blocks(data, x, y):
    """Blocks of fit ``x`` = (beta, shape) against the reference ``y``, with the reference's Jacobian."""
    out = []
    for x0, rep in data:
        mean = rep.mean(axis=0)
        px, py = _pred(x[0], x0, x[1]), _pred(y[0], x0, y[1])
        out.append([Block(1.0, mean - py, px - py, rep - mean, _jac(x0, y[1]))])
    return out


def _decision(cal, held, cand, base):
    """(decision p, replicate T^2) of ``cand`` against ``base``, as the decision rule."""
    cb = _blocks(cal, cand, base)
    rt = replicate_test(cb, 1)
    ht = heldout_test(_blocks(held, cand, base), cb)
    return combined_p(rt.p, ht.p), rt.t2


def trial(rng: np.random.Generator, effect: np.ndarray | None) -> tuple[float, ...]:
    """One draw: (tie p as the diagnosis computes it, the same with the other's held-out prediction taken as exact,
    both candidates significant at 1 %, chosen is a, the calibration half's gain > 0, the calibration half's p,
    the held-out half's p, the calibration half's p with the other's refit error through its Jacobian)."""
    cal, held = _data(rng, effect)
    base = (_fit(cal, None), None)
    fa, fb = (_fit(cal, SHAPE_A), SHAPE_A), (_fit(cal, SHAPE_B), SHAPE_B)
    (pa, ta), (pb, tb) = _decision(cal, held, fa, base), _decision(cal, held, fb, base)
    chosen, other = (fa, fb) if ta >= tb else (fb, fa)     # smaller delta-BIC = dk log N - T^2 at equal dk
    # the diagnosis' _apart_p: calibration half without the other's refit error, held-out half with and without
    cb = _blocks(cal, chosen, other)
    ct, ctj = heldout_test(cb), heldout_test(cb, cb)
    hb = _blocks(held, chosen, other)
    hj, hx = heldout_test(hb, cb), heldout_test(hb)
    return (combined_p(ct.p, hj.p), combined_p(ct.p, hx.p), float(max(pa, pb) < 0.01), float(ta >= tb),
            float(ct.gain > 0), ct.p, hj.p, ctj.p)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", default="4,5", help="comma-separated repeats per condition")
    ap.add_argument("--trials", type=int, default=8000, help="trials per null and count")
    ap.add_argument("--equal", default="0.2,0.5", help="comma-separated sizes of the 'equal' null's effect")
    ap.add_argument("--power", default="0.1,0.2,0.5", help="comma-separated sizes of candidate a in the power runs")
    ap.add_argument("--power-trials", type=int, default=400, help="trials per power case and count")
    ap.add_argument("--pair", choices=sorted(PAIRS), default="symmetric", help="the candidate pair")
    args = ap.parse_args(argv)
    global SHAPE_A, SHAPE_B
    SHAPE_A, SHAPE_B = PAIRS[args.pair]
    shape_equal = _equal(SHAPE_A, SHAPE_B)
    corr = SHAPE_A @ SHAPE_B / np.linalg.norm(SHAPE_A) / np.linalg.norm(SHAPE_B)
    print(f"pair {args.pair!r} (corr(a, b) {corr:.2f}), {args.trials} trials per row; rates in % at 5 % / 1 %")
    print("| repeats | null | both sig. | BIC pick = calibration-better | calibration half | held-out half "
          "| tie test, old | tie test, new | old, both sig. | new, both sig. | old, other exact | new, other exact "
          "| calibration half with the other's Jacobian |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")

    def one(p: np.ndarray) -> str:
        return f"{100 * np.mean(p < .05):.2f} / {100 * np.mean(p < .01):.2f}" if p.size else "-"

    def new(p: np.ndarray) -> np.ndarray:
        return np.array([_selected_p(x) for x in p])

    seed = 31
    for n_rep in (int(x) for x in args.repeats.split(",")):
        model.N_REP = n_rep
        nulls = [("base", None)] + [(f"equal {s_}", float(s_) * shape_equal) for s_ in args.equal.split(",")]
        for k, (name, eff) in enumerate(nulls):
            rng = np.random.default_rng(seed + k)
            p = np.array([trial(rng, eff) for _ in range(args.trials)])
            both = p[:, 2] > 0
            print(f"| {n_rep} | {name} | {100 * both.mean():.1f} | {100 * p[:, 4].mean():.1f} | {one(p[:, 5])} | "
                  f"{one(p[:, 6])} | {one(p[:, 0])} | {one(new(p[:, 0]))} | {one(p[both, 0])} | "
                  f"{one(new(p[both, 0]))} | {one(p[:, 1])} | {one(new(p[:, 1]))} | {one(p[:, 7])} |", flush=True)
    print()
    print(f"power: truth = base + s a, {args.power_trials} trials; chosen = a, and a told apart from b at 1 %")
    print("| repeats | s | chosen = a | told apart, new | told apart, old |")
    print("|---|---|---|---|---|")
    for n_rep in (int(x) for x in args.repeats.split(",")):
        model.N_REP = n_rep
        for k, s_ in enumerate(args.power.split(",")):
            rng = np.random.default_rng(61 + k)
            p = np.array([trial(rng, float(s_) * SHAPE_A) for _ in range(args.power_trials)])
            right = p[:, 3] > 0
            print(f"| {n_rep} | {s_} | {100 * right.mean():.1f} | {100 * np.mean(right & (new(p[:, 0]) < .01)):.1f} "
                  f"| {100 * np.mean(right & (p[:, 0] < .01)):.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
