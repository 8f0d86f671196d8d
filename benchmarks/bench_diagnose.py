"""Speed of a full-catalogue diagnosis on the bundled demo dataset (issue 11, "Speed").

    nice -n 10 python benchmarks/bench_diagnose.py [--fit DIR] [--workers 2] [--joint-streams]

Reuses a finished ``needle-id fit`` of ``datasets/demo-gelatin`` in ``--fit``
(default ``reports/demo-gelatin``); when there is none it runs the fit there
first (not timed: the diagnosis reuses the fit's stages, it never re-runs them).
Then it times ``needle_id.diagnose`` with every implemented candidate (the base
refit, every single candidate, forward selection of a second effect, the
localisation and the base-force stream) and prints the wall time, the number of
simulator calls and the per-candidate share.  Last line: ``diagnose_s=<number>``.
Target: at most 10 minutes on the 2-core machine (goal: 3).  ``--joint-streams``: the
candidates are scored jointly on the depth stream and the base forces as well
(``diagnose(..., joint_streams=True)``, docs/diagnosis.md section 3).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from needle_id.diagnose import diagnose, implemented_effects  # noqa: E402

DEMO = ROOT / "datasets" / "demo-gelatin"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", default=str(ROOT / "reports" / "demo-gelatin"), help="needle-id fit output folder")
    ap.add_argument("--workers", type=int, default=2, help="processes for the candidate refits")
    ap.add_argument("--joint-streams", action="store_true", help="score on the depth stream and base forces too")
    args = ap.parse_args(argv)
    fit = Path(args.fit)
    if not (fit / "stages" / "final-fit" / "stage.json").exists():
        from needle_id.pipeline.fit import run_fit

        t0 = time.perf_counter()
        print(f"no finished fit in {fit}: running 'needle-id fit' first (not part of the timing)", flush=True)
        run_fit(DEMO, None, fit, progress=False)
        print(f"fit: {time.perf_counter() - t0:.0f} s", flush=True)
    effects = implemented_effects()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = diagnose(DEMO, fit, [e.name for e in effects], workers=args.workers, joint_streams=args.joint_streams)
    wall = time.perf_counter() - t0
    a = d.attribution
    print(f"diagnosis of {d.dataset}: {len(effects)} candidates ({', '.join(e.name for e in effects)}), "
          f"{args.workers} worker processes")
    if a is not None:
        print("| candidate | simulator calls | s (in its worker) |")
        print("|---|---|---|")
        for c in (a.base, *a.singles, *a.pairs):
            print(f"| {c.name} | {c.n_calls} | {c.seconds:.1f} |")
        print(f"| reference Jacobians (held-out and apart tests) | {a.jacobian_calls} | |")
        listed = sum(c.n_calls for c in (a.base, *a.singles, *a.pairs)) + a.jacobian_calls
        if a.designs:
            listed += sum(z.n_calls for z in a.designs)
            print(f"| separating designs | {sum(z.n_calls for z in a.designs)} | |")
        # the rest of the total: the localisation (the fitted base once per condition), the preliminary base
        # refit that the joint streams discard, a failed design's simulations
        print(f"| localisation, discarded preliminary refit, failed designs | {d.n_calls - listed} | |")
        print(f"best single: {a.best_single}; best pair: {a.best_pair}")
        if a.streams:
            print("joint streams: base held-out gap in noise units "
                  + ", ".join(f"{k} {v:.2f}" for k, v in a.stream_gaps.items()))
    print(f"wall time {wall:.1f} s, {d.n_calls} simulator calls")
    print(f"diagnose_s={wall:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
