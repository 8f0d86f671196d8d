"""Benchmark of the forward simulator (issues 2 and 12).

Cases (brachytherapy needle in gelatin, 4 modes, 140 mm unless said):
reference (5 mm/s), rotations at 40 and 80 mm, template (100 mm, the deepest
the template allows), 50 mm/s.  For each case and for the default adaptive
stepping and the old fixed 0.2 mm step it prints the steps (output intervals and
step solves), the error against a 16x finer fixed step (0.0125 mm) at the end
and anywhere along the depth, and the median run time after warm-up.  Then the
time of 100 runs with K_s, C_s drawn in [0.5, 2] x preset (what a fit needs).
Last line: ``simulate_140mm_median_ms=<number>`` (default settings, reference case).

Timings on a shared machine are noisy: compare the medians and ratios of one run.

Run: ``python benchmarks/bench_simulator.py``
"""

from __future__ import annotations

import statistics
import time
import warnings
from dataclasses import replace

import numpy as np

from needle_id.model import InsertionProfile, RotationSchedule, SolverSettings, simulate
from needle_id.params import needle_preset, template_preset, tissue_preset

PAPER_TIME_S = 0.28


def _cases():
    p140 = InsertionProfile.constant_velocity(0.005, 0.140)
    return {
        "reference": dict(profile=p140),
        "rotations": dict(profile=p140, rotations=RotationSchedule.at_depths_mm(40, 80)),
        "template": dict(profile=InsertionProfile.constant_velocity(0.005, 0.100), template=template_preset()),
        "50 mm/s": dict(profile=InsertionProfile.constant_velocity(0.050, 0.140)),
    }


def _times(fn, repeats: int) -> tuple[float, float]:
    """Median and minimum wall time after warm-up [s]."""
    for _ in range(2):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts)


def _errors(r, ref) -> tuple[float, float]:
    """Final-tip and max-along-depth differences [mm]."""
    d = ref.depth_m[1:]
    along = np.abs(r.tip_deflection_at_depth(d) - ref.tip_deflection_m[1:]).max()
    return 1e3 * abs(r.final_tip_deflection_m - ref.final_tip_deflection_m), 1e3 * along


def main(repeats: int = 21, fit_runs: int = 100) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        needle = needle_preset("brachytherapy-18G")
    tissue = tissue_preset("gelatin")
    solvers = {"adaptive (default)": SolverSettings(),
               "fixed 0.2 mm (old default)": SolverSettings(stepping="fixed")}
    fine = SolverSettings(stepping="fixed", step_m=0.2e-3 / 16)
    print(f"{'case':10s} {'solver':27s} {'nodes':>6s} {'solves':>6s} {'final err':>10s} "
          f"{'max err':>9s} {'median':>9s} {'min':>8s}")
    medians = {}
    for name, kw in _cases().items():
        ref = simulate(needle, tissue, solver=fine, **kw)
        for sname, sol in solvers.items():
            r = simulate(needle, tissue, solver=sol, **kw)
            e_end, e_any = _errors(r, ref)
            med, low = _times(lambda: simulate(needle, tissue, solver=sol, **kw), repeats)
            medians[(name, sname)] = med
            print(f"{name:10s} {sname:27s} {r.info['n_steps']:6d} {r.info['step_solves']:6d} "
                  f"{e_end:8.5f}mm {e_any:7.5f}mm {1e3 * med:7.3f}ms {1e3 * low:6.3f}ms")
        print(f"{'':10s} 16x finer reference: final tip {1e3 * ref.final_tip_deflection_m:.5f} mm, "
              f"{ref.info['n_steps']} steps")
    a = medians[("reference", "adaptive (default)")]
    b = medians[("reference", "fixed 0.2 mm (old default)")]
    print(f"reference case: adaptive {1e3 * a:.3f} ms vs fixed {1e3 * b:.3f} ms (ratio {a / b:.3f}); "
          f"{PAPER_TIME_S / a:.0f}x faster than the paper's {PAPER_TIME_S} s")
    profile = _cases()["reference"]["profile"]
    rng = np.random.default_rng(2)
    ks = tissue.stiffness_Ks_N_m2 * rng.uniform(0.5, 2.0, fit_runs)
    cs = tissue.damping_Cs_Ns_m2 * rng.uniform(0.5, 2.0, fit_runs)
    t0 = time.perf_counter()
    finals = [simulate(needle, replace(tissue, stiffness_Ks_N_m2=k, damping_Cs_Ns_m2=c),
                       profile).final_tip_deflection_m for k, c in zip(ks, cs)]
    total = time.perf_counter() - t0
    print(f"{fit_runs} runs with K_s, C_s drawn in [0.5, 2] x preset (default solver): {total:.3f} s "
          f"({1e3 * total / fit_runs:.2f} ms per run; final deflection {1e3 * min(finals):.2f}.."
          f"{1e3 * max(finals):.2f} mm)")
    print(f"simulate_140mm_median_ms={1e3 * a:.3f}")


if __name__ == "__main__":
    main()
