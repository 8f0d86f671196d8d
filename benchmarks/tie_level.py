"""Level and power of the diagnosis' tie test (chosen candidate told apart from another) on pure noise.

    nice -n 10 python benchmarks/tie_level.py [--repeats 4,5] [--trials 8000] [--pair symmetric|step]

The pure-noise model of ``tests/test_diagnose_replicate.py`` (6 calibration and 4 held-out
conditions, each repeat bent by a random smooth curve along ``x`` and ``x^2`` plus white noise,
the base one common scale of ``(1 + 0.3 c) x^1.5``) with ``--repeats`` repeats per condition,
and two nested one-parameter candidates, each a common smooth shape added to the base, both
orthogonal to ``x^1.5`` on the grid (``tests/test_diagnose_tie.py``): ``symmetric`` (default),
``a, b = n +- 0.6 m`` with ``n`` from ``x^2`` and ``m`` from ``sin(2 pi x)`` orthogonal to the
repeats' bends, so that the reflection ``m -> -m`` swaps the two candidates and leaves the base,
the noise and the "equal" effect unchanged: under the nulls they are exchangeable, exactly;
``step``: ``x^2`` against a smooth step at 60 % of the depth, not exchangeable (the bends'
noise lies 3x more along ``x^2``: its coefficient is the noisier and its held-out prediction
the worse in expectation, so under its "equal" null of small size a "told apart" is partly
right).

The pipeline is a stand-in for the diagnosis' (``needle_id.diagnose.attribution``, mirrored with the library
functions by ``tests/test_diagnose_tie.py::tie_trial``): each candidate's decision test
against the base (``both sig.``: both pass it at 1 %, the stand-in for where the diagnosis runs
the tie test, which also asks for the gap closure, bounds and upstream checks); both orderings'
one-sided ``_apart_p(x, y)``: the calibration deviance test (``heldout_test`` on the calibration
blocks of ``x`` against ``y``; both in-sample fits taken as exact) Fisher-combined with the
held-out test of ``x`` against ``y`` (with ``y``'s prediction error through its Jacobian
``[x0, its shape]``, as the diagnosis runs it; ``other exact``: without, the diagnosis' fallback
where the Jacobian is not available; and ``calibration half alone``: the fallback without
held-out conditions).  ``chosen``: ``test pick`` (the diagnosis' now,
``attribution._choose_among``), the order with the smaller one-sided p, on each path by that
path's own p; ``BIC pick`` (before, kept for comparison), the smaller delta-BIC (``dk log N -
T^2`` at equal ``dk``: the larger replicate ``T^2``).  "Told apart" is ``min(1, 2 p) < alpha``
(``_selected_p``, the Bonferroni bound over the two orderings' one-sided tests, two different tests,
not the complements of one); ``BIC pick: one-sided`` is the undoubled p (the
diagnosis' before the eighth session).  ``calibration half with the other's Jacobian``:
``heldout_test(cal, cal)``, for comparison (it double-counts: at the least-squares optimum the
in-sample deviance does not move with the fitted parameters to first order).

Nulls (both candidates equally good, so a "told apart" is false): ``base`` (the truth is the
base, both candidates at their null) and ``equal s`` (the truth is the base plus ``s`` times
``a/|a| + b/|b|`` at peak 1: it leaves the base scale unmoved and each candidate's misfit the
same vector in every condition, calibration and held out).  Power: the truth is the base plus
``s a``; the rate of ``chosen = a`` (its complement the wrong pick), of ``chosen = a`` and told
apart at 1 %, and of the wrong pick told apart at 1 % (a confident wrong answer).  Binomial sd
of a rate ``a`` over ``n`` trials: ``sqrt(a (1 - a) / n)``, 0.24 % at 5 % and 0.11 % at 1 % over
8000.  About 4 minutes per repeat count (4 nulls x 8000 trials, both orderings, and the power
rows), one core under load (issue 11c; was about 4 minutes for both counts with one ordering).
docs/diagnosis.md, section 3 (the tie).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import test_diagnose_replicate as model  # noqa: E402  (the pure-noise model of the level tests)
import test_diagnose_tie as tie  # noqa: E402  (the candidate pairs and the tie pipeline)

from needle_id.diagnose.attribution import _selected_p  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", default="4,5", help="comma-separated repeats per condition")
    ap.add_argument("--trials", type=int, default=8000, help="trials per null and count")
    ap.add_argument("--equal", default="0.01,0.02,0.05", help="comma-separated sizes of the 'equal' null's effect")
    ap.add_argument("--power", default="0.02,0.05,0.2,0.5", help="comma-separated sizes of candidate a (power)")
    ap.add_argument("--power-trials", type=int, default=400, help="trials per power case and count")
    ap.add_argument("--pair", choices=sorted(tie.PAIRS), default="symmetric", help="the candidate pair")
    args = ap.parse_args(argv)
    a, b = tie.PAIRS[args.pair]
    shape_equal = tie.equal_effect(a, b)
    corr = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    print(f"pair {args.pair!r} (corr(a, b) {corr:.2f}), {args.trials} trials per row; rates in % at 5 % / 1 %; "
          f"'BIC -> test': the pair's order picked by the BIC (before) -> by the tests' smaller one-sided p (the "
          f"diagnosis' now), both doubled (_selected_p)")
    print("| repeats | null | both sig. | BIC pick = calibration-better | picks agree (BIC, test) "
          "| BIC pick: one-sided | BIC pick: doubled (before) | test pick: doubled (the diagnosis' now) "
          "| both sig.: doubled, BIC -> test | other exact: doubled, BIC -> test "
          "| calibration half alone: doubled, BIC -> test | held-out half alone (test pick) "
          "| calibration half with the other's Jacobian (test pick) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")

    def one(p: np.ndarray) -> str:
        return f"{100 * np.mean(p < .05):.2f} / {100 * np.mean(p < .01):.2f}" if p.size else "-"

    def new(p: np.ndarray) -> np.ndarray:
        return np.array([_selected_p(x) for x in p])

    def col(t: list[dict], k: str, mask: np.ndarray | None = None) -> np.ndarray:
        v = np.array([x[k] for x in t])
        return v if mask is None else v[mask]

    for n_rep in (int(x) for x in args.repeats.split(",")):
        model.N_REP = n_rep
        nulls = [("base", None)] + [(f"equal {s_}", float(s_) * shape_equal) for s_ in args.equal.split(",")]
        for k, (name, eff) in enumerate(nulls):
            rng = np.random.default_rng(31 + k)
            t = [tie.tie_trial(rng, (a, b), eff) for _ in range(args.trials)]
            both = col(t, "both_sig") > 0
            pb, p = col(t, "p_bic"), col(t, "p")
            print(f"| {n_rep} | {name} | {100 * both.mean():.1f} | {100 * col(t, 'cal_better').mean():.1f} | "
                  f"{100 * col(t, 'agree').mean():.1f} | {one(pb)} | {one(new(pb))} | {one(new(p))} | "
                  f"{one(new(pb[both]))} -> {one(new(p[both]))} (n {int(both.sum())}) | "
                  f"{one(new(col(t, 'p_exact_bic')))} -> {one(new(col(t, 'p_exact')))} | "
                  f"{one(new(col(t, 'p_cal_bic')))} -> {one(new(col(t, 'p_cal')))} | {one(col(t, 'p_ho'))} | "
                  f"{one(col(t, 'p_cal_jac'))} |", flush=True)
    print()
    print(f"power: truth = base + s a, {args.power_trials} trials; 'right': chosen = a, 'right, apart': and told "
          f"apart at 1 % (doubled), 'wrong, apart': chosen = b and told apart at 1 % (doubled); BIC -> test pick")
    print("| repeats | s | chosen = a: BIC -> test | right, apart: BIC -> test | wrong, apart: BIC -> test "
          "| BIC pick, one-sided: right, apart | other exact, doubled: right, apart BIC -> test |")
    print("|---|---|---|---|---|---|---|")
    for n_rep in (int(x) for x in args.repeats.split(",")):
        model.N_REP = n_rep
        for k, s_ in enumerate(args.power.split(",")):
            rng = np.random.default_rng(61 + k)
            t = [tie.tie_trial(rng, (a, b), float(s_) * a, decision=False) for _ in range(args.power_trials)]
            rb, rt = col(t, "chose_a_bic") > 0, col(t, "chose_a") > 0

            def pw(right: np.ndarray, x: np.ndarray) -> str:
                return f"{100 * np.mean(right & (x < .01)):.1f}"

            pb, p = new(col(t, "p_bic")), new(col(t, "p"))
            print(f"| {n_rep} | {s_} | {100 * rb.mean():.1f} -> {100 * rt.mean():.1f} | {pw(rb, pb)} -> {pw(rt, p)} | "
                  f"{pw(~rb, pb)} -> {pw(~rt, p)} | {pw(rb, col(t, 'p_bic'))} | "
                  f"{pw(rb, new(col(t, 'p_exact_bic')))} -> {pw(rt, new(col(t, 'p_exact')))} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
