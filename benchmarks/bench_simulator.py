"""Benchmark of the forward simulator (issue 2).

Times the paper's reference insertion -- brachytherapy needle in gelatin, 5 mm/s
to 140 mm, 4 modes, default settings -- after warm-up, and prints the median
and its ratio to the paper's 0.28 s; checks that the default step is converged
to 0.05 mm against a 4x finer step; and times 100 runs with different K_s, C_s
(what a fit needs).  Last line: ``simulate_140mm_median_ms=<number>``.

Run: ``python benchmarks/bench_simulator.py``
"""

from __future__ import annotations

import statistics
import time
import warnings
from dataclasses import replace

import numpy as np

from needle_id.model import InsertionProfile, SimulationSettings, simulate
from needle_id.params import needle_preset, tissue_preset

PAPER_TIME_S = 0.28


def main(repeats: int = 21, fit_runs: int = 100) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        needle = needle_preset("brachytherapy-18G")
    tissue = tissue_preset("gelatin")
    profile = InsertionProfile.constant_velocity(0.005, 0.140)
    settings = SimulationSettings()
    for _ in range(3):  # warm-up: JIT load, table cache
        ref = simulate(needle, tissue, profile, settings=settings)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        simulate(needle, tissue, profile, settings=settings)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    fine = simulate(needle, tissue, profile, settings=settings.refined(4.0))
    diff_mm = 1e3 * abs(fine.final_tip_deflection_m - ref.final_tip_deflection_m)
    print(f"default step {1e3 * settings.step_m:g} mm, {ref.info['n_steps']} steps, n = {settings.n_modes}")
    print(f"final tip deflection {1e3 * ref.final_tip_deflection_m:.4f} mm; 4x finer step "
          f"{1e3 * fine.final_tip_deflection_m:.4f} mm; difference {diff_mm:.5f} mm "
          f"({'converged' if diff_mm < 0.05 else 'NOT converged'} to 0.05 mm)")
    print(f"median of {repeats}: {1e3 * med:.2f} ms (min {1e3 * min(times):.2f}, max {1e3 * max(times):.2f}); "
          f"ratio to the paper's {PAPER_TIME_S} s: {med / PAPER_TIME_S:.4f} ({PAPER_TIME_S / med:.1f}x faster)")
    rng = np.random.default_rng(2)
    ks = tissue.stiffness_Ks_N_m2 * rng.uniform(0.5, 2.0, fit_runs)
    cs = tissue.damping_Cs_Ns_m2 * rng.uniform(0.5, 2.0, fit_runs)
    t0 = time.perf_counter()
    finals = [simulate(needle, replace(tissue, stiffness_Ks_N_m2=k, damping_Cs_Ns_m2=c), profile,
                       settings=settings).final_tip_deflection_m for k, c in zip(ks, cs)]
    total = time.perf_counter() - t0
    print(f"{fit_runs} runs with K_s, C_s drawn in [0.5, 2] x preset: {total:.3f} s "
          f"({1e3 * total / fit_runs:.2f} ms per run; final deflection {1e3 * min(finals):.2f}.."
          f"{1e3 * max(finals):.2f} mm)")
    print(f"simulate_140mm_median_ms={1e3 * med:.3f}")


if __name__ == "__main__":
    main()
