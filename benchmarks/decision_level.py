"""Level and power of the diagnosis' decision test on pure noise, against the repeats per condition.

    nice -n 10 python benchmarks/decision_level.py [--repeats 3,4,5] [--trials 8000]

The pure-noise model of ``tests/test_diagnose_replicate.py`` (6 calibration and 4 held-out
conditions, each repeat bent by a random smooth curve plus white noise, the base model right,
a smooth candidate not in the truth), with ``--repeats`` repeats per condition.  Printed per
count: the rejection rate of the calibration replicate test, the held-out test and their
Fisher combination (the decision test) at 5 % and 1 %, and the decision test's power at 1 %
for a candidate of 0.2 and 0.5 in the truth.  The binomial sd of a rate ``a`` over ``n``
trials is ``sqrt(a (1 - a) / n)`` (0.11 % at 1 % over 8000).

The held-out test is run twice: as the diagnosis runs it, with the *reference's prediction
error* in its variance (``needle_id.diagnose.replicate.heldout_test`` with the calibration
blocks and the reference's Jacobian, here exact: the base fit's one regressor), and, for
comparison, without (``reference exact``: the reference's held-out prediction taken as exact
given the calibration insertions, liberal the more repeat dof it has; what the diagnosis did
before, and still does where the Jacobian is not available).  docs/diagnosis.md, section 3.
About 1 minute for 3 counts x 8000 trials.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import test_diagnose_replicate as model  # noqa: E402  (the pure-noise model of the level test)

from needle_id.diagnose.replicate import Block, combined_p, heldout_test, replicate_test  # noqa: E402


def trial(rng: np.random.Generator, effect: float = 0.0) -> tuple[float, float, float, float, float]:
    """(calibration p, held-out p and decision p with the reference taken as exact, the same with its error)."""
    cal = model._dataset(rng, effect)
    held = model._dataset(rng, effect, model.N_HELD, first=model.N_COND)
    y = np.concatenate([r.mean(axis=0) for _, r in cal])
    a0 = np.concatenate([x0 for x0, _ in cal])[:, None]
    a1 = np.hstack([a0, np.tile(model.X ** 2, model.N_COND)[:, None]])
    b0, b1 = np.linalg.lstsq(a0, y, rcond=None)[0], np.linalg.lstsq(a1, y, rcond=None)[0]
    r0, r1 = (y - a0 @ b0).reshape(model.N_COND, -1), (y - a1 @ b1).reshape(model.N_COND, -1)
    # the reference's (base) sensitivity to its one free parameter, the scale b0: its regressor x0 per condition
    cb = [[Block(1.0, r0[c], r0[c] - r1[c], rep - rep.mean(axis=0), x0[:, None])] for c, (x0, rep) in enumerate(cal)]
    p_cal = replicate_test(cb, 1).p
    hb = []
    for x0, rep in held:
        p0, p1 = b0[0] * x0, b1[0] * x0 + b1[1] * model.X ** 2
        hb.append([Block(1.0, rep.mean(axis=0) - p0, p1 - p0, rep - rep.mean(axis=0), x0[:, None])])
    ht, hr = heldout_test(hb), heldout_test(hb, cb)
    assert hr.reference_variance is not None
    return p_cal, ht.p, combined_p(p_cal, ht.p), hr.p, combined_p(p_cal, hr.p)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", default="3,4,5", help="comma-separated repeats per condition")
    ap.add_argument("--trials", type=int, default=8000, help="pure-noise trials per count")
    args = ap.parse_args(argv)
    print("| repeats | calibration 5 % / 1 % | held out, reference exact | decision, reference exact "
          "| its power 0.2 / 0.5 at 1 % | held out | decision | power 0.2 / 0.5 at 1 % |")
    print("|---|---|---|---|---|---|---|---|")
    for n_rep in (int(x) for x in args.repeats.split(",")):
        model.N_REP = n_rep
        rng = np.random.default_rng(13)
        p = np.array([trial(rng) for _ in range(args.trials)])
        rng = np.random.default_rng(15)
        pw = np.array([trial(rng, 0.2) for _ in range(300)])
        rng = np.random.default_rng(14)
        pe = np.array([trial(rng, 0.5) for _ in range(200)])

        def rate(col: int, a: float, x: np.ndarray = p) -> str:
            return f"{100 * np.mean(x[:, col] < a):.2f}"

        print(f"| {n_rep} | {rate(0, .05)} / {rate(0, .01)} | {rate(1, .05)} / {rate(1, .01)} | "
              f"{rate(2, .05)} / {rate(2, .01)} | {rate(2, .01, pw)} / {rate(2, .01, pe)} | "
              f"{rate(3, .05)} / {rate(3, .01)} | {rate(4, .05)} / {rate(4, .01)} | {rate(4, .01, pw)} / "
              f"{rate(4, .01, pe)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
