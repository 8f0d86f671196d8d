"""Benchmark of the final fit on the bundled demo dataset (issues 6 and 12).

Runs the upstream stages once (in a temporary folder, or in ``--cache DIR`` so
that later runs reuse them), then times the final-fit stage alone (start scan,
K_s and C_s through the simulator, multi-start, sandwich and profile
intervals, cutting propagation, convergence guard) and prints its wall time,
simulator calls, the parameters with standard errors and intervals, the RMSE
and the peak RSS of this process.  ``--compare`` then refits the same problem
with the older numerics (fixed steps, lmfit's finite-difference Jacobian
across separate runs) in the same process, so the speed-up is a ratio of one
run and the results can be compared against their standard errors.

Target (issue 12): final fit <= 5 s on this 2-core machine (quiet).  Last
line: ``final_fit_s=<number>``.

Run: ``nice -n 10 python benchmarks/bench_final_fit.py [--cache DIR] [--compare]``
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import shutil
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import needle_id.identify.final_stage as final_stage
from needle_id.data import open_dataset
from needle_id.pipeline import run_stages
from needle_id.pipeline.config import load_pipeline
from needle_id.pipeline.stages import build_stages

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo-gelatin"


def describe(fit: Any) -> list[str]:
    """Parameter, RMSE and numerics lines of a TissueFit."""
    lines = []
    for n in fit.names:
        lo, hi = fit.intervals[n] or (float("nan"), float("nan"))
        prof = fit.profile_intervals.get(n)
        lines.append(f"  {n}: {fit.values[n]:.6g} +- {fit.stderr[n]:.4g}, 95 % [{lo:.6g}, {hi:.6g}]"
                     + (f", profile [{prof[0]:.6g}, {prof[1]:.6g}]" if prof else ""))
    lines.append(f"  RMSE {1e3 * fit.rmse_m:.5f} mm, {len(fit.starts)} start(s), numerics {fit.numerics}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=None, help="keep the upstream stages here (reused next time)")
    ap.add_argument("--compare", action="store_true",
                    help="also refit with fixed steps and finite differences (the pre-issue-12 numerics)")
    ap.add_argument("--modes", type=int, default=None, help="override the pipeline's fit.n_modes (e.g. 8)")
    args = ap.parse_args()
    captured: dict[str, Any] = {}
    original = final_stage.run_final_fit

    def capture(*a: Any, **k: Any) -> Any:
        captured.update(args=a, kwargs=k)
        res = original(*a, **k)
        captured["fit"] = res[0]
        return res

    final_stage.run_final_fit = capture          # the stage imports it at call time
    import needle_id.identify.problem as problem_mod

    sim = problem_mod.simulate
    n_stage_calls = [0]

    def counted(*a: Any, **k: Any) -> Any:       # every simulation of the stage: scan, fits, forces, intervals
        n_stage_calls[0] += 1
        return sim(*a, **k)

    problem_mod.simulate = counted
    ds, cfg = open_dataset(DEMO), load_pipeline()
    if args.modes is not None:
        cfg = dataclasses.replace(cfg, n_modes=args.modes)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.cache or Path(tmp)
        stages = build_stages(ds, cfg, root)
        upstream = [s for s in stages if s.name not in ("final-fit", "validation")]
        t0 = time.perf_counter()
        run_stages(upstream, root)
        t_up = time.perf_counter() - t0
        fit_stage = [s for s in stages if s.name == "final-fit"]
        shutil.rmtree(root / "stages" / "final-fit", ignore_errors=True)     # time it, never reuse it
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        n_stage_calls[0] = 0
        t0 = time.perf_counter()
        out = run_stages(upstream + fit_stage, root, force=False)["final-fit"]
        wall = time.perf_counter() - t0
    final_stage.run_final_fit = original
    problem_mod.simulate = sim
    if out.status not in ("done", "cached"):
        raise SystemExit(f"final fit failed: {out.message}")
    if out.status == "cached":
        raise SystemExit(f"the final fit was cached in {root}: remove its stages/final-fit folder to time it")
    fit = captured["fit"]
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    print(f"upstream stages (friction, relaxation, cutting, camera, {len(upstream) - 4} tracking): {t_up:.1f} s")
    print(f"final fit: {wall:.2f} s wall ({fit.fit_time_s:.2f} s in fit_tissue), "
          f"{n_stage_calls[0]} simulator calls in the stage ({fit.n_calls} in the reported fit), "
          f"n = {cfg.n_modes} modes, {cfg.n_starts} starts, "
          f"profile intervals {'on' if cfg.profile_intervals else 'off'}")
    print("\n".join(describe(fit)))
    print(f"peak RSS of this process: {rss:.0f} MB ({rss0:.0f} MB before the final fit)")
    if args.compare and captured:
        kw = dict(captured["kwargs"])
        results = {}
        for label, opts in (("new (adaptive, frozen-grid Jacobian)", {}),
                            ("old (fixed steps, finite differences)",
                             dict(stepping="model", jacobian="finite-difference"))):
            fit_fn = final_stage.fit_tissue
            final_stage.fit_tissue = lambda *a, _f=fit_fn, _o=opts, **k: _f(*a, **{**k, **_o})
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0 = time.perf_counter()
                    f, _ = original(*captured["args"], **kw)
                    results[label] = (time.perf_counter() - t0, f)
            finally:
                final_stage.fit_tissue = fit_fn
        print("same problem, one process, back to back:")
        for label, (secs, f) in results.items():
            print(f"{label}: {secs:.2f} s, {f.n_calls} simulator calls")
            print("\n".join(describe(f)))
        (t_new, new), (t_old, old) = results.values()
        print(f"speed-up {t_old / t_new:.1f}x; shift of the optimum in standard errors: "
              + ", ".join(f"{n}: {(new.values[n] - old.values[n]) / old.stderr[n]:+.3f}" for n in new.names))
    print(f"final_fit_s={wall:.2f}")


if __name__ == "__main__":
    main()
